"""Scoring the neural backend on held-out fragments, against ground truth and simple baselines.

Per fragment (GT from :class:`.data.FragmentTargets`: the observed plane-labelled surface points
within the depth range, one per 2 cm, world frame):

* geometry of the plane points: Acc / Comp / Precision / Recall / F-score at 5 cm
  (``core.eval.metrics.geometry_metrics``);
* plane segmentation: every GT point takes the label of its nearest predicted plane point;
  RI, VOI (bits), SC (``core.eval.metrics.segmentation_metrics``);
* per voxel (finest level, occupied by prediction and by GT, with a plane label): normal angle
  error (median, fraction under 15 degrees); occupancy precision / recall over the finest level's
  voxels.

Baselines on the same fragments: ``mvs`` (the project's plane-sweep stereo + TSDF + classical
plane detection, RGB only, as the pipeline runs it), and for segmentation, a single label for all
GT points (what predicting one big plane would score).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ..eval.metrics import geometry_metrics, segmentation_metrics, transfer_labels
from .data import Fragment, FragmentTargets, load_fragment


def gt_points_world(targets: FragmentTargets, local_from_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """GT surface points (N, 3) world metres and their plane ids (N,)."""
    L = np.asarray(local_from_world, np.float64)
    pts = (targets.points - L[:3, 3]) @ L[:3, :3]
    return pts, targets.table_ids[targets.point_row]


def score_planes(points: np.ndarray, labels: np.ndarray, gt_points: np.ndarray, gt_ids: np.ndarray) -> dict:
    """Geometry + segmentation of labelled predicted plane points (labels >= 0 are planes)."""
    keep = labels >= 0
    pts, lab = points[keep], labels[keep]
    out = {"n_planes": int(len(np.unique(lab))) if len(lab) else 0, "n_points": int(len(pts))}
    geo = geometry_metrics(pts, gt_points)
    out.update({k: geo[k] for k in ("acc_m", "comp_m", "precision", "recall", "fscore")})
    if len(pts):
        seg = segmentation_metrics(gt_ids, transfer_labels(gt_points, pts, lab))
        out.update({k: seg[k] for k in ("ri", "voi_bits", "sc")})
    else:
        out.update({"ri": None, "voi_bits": None, "sc": 0.0})
    return out


def single_label_baseline(gt_ids: np.ndarray) -> dict:
    """Segmentation scores of labelling every GT point the same."""
    seg = segmentation_metrics(gt_ids, np.zeros_like(gt_ids))
    return {k: seg[k] for k in ("ri", "voi_bits", "sc")}


@torch.no_grad()
def voxel_metrics(model, frag: Fragment) -> dict:
    """Finest-level occupancy precision/recall and normal errors, eval mode (no GT survivors)."""
    from .model import N_LEVELS, decode_voxels, prepare_input

    cfg = model.config
    inp = prepare_input(frag.images, frag.K, frag.poses, cfg)
    targets = FragmentTargets(frag, inp.local_from_world, model.anchors.cpu().numpy(), cfg.max_depth_m,
                              min_views=cfg.min_views)
    model.eval()
    outs = model(inp, targets)
    res = {"voxels": [int(len(o.coords)) for o in outs]}
    if len(outs) < N_LEVELS:
        return res
    o = outs[-1]
    dec = decode_voxels(o, model.anchors, cfg.distance_scale_m)
    pred = dec["prob"] > 0.5
    gt = o.targets["occupied"]
    tp = float((pred & gt).sum())
    res["occ_precision"] = tp / max(1.0, float(pred.sum()))
    res["occ_recall_of_reached"] = tp / max(1.0, float(gt.sum()))
    m = pred & gt & (o.targets["label"] >= 0)
    if bool(m.any()):
        cos = (dec["normal"][m] * o.targets["normal"][m]).sum(1).clamp(-1, 1)
        ang = torch.rad2deg(torch.acos(cos))
        res["normal_median_deg"] = float(ang.median())
        res["normal_under_15deg"] = float((ang < 15).float().mean())
        err = (dec["distance_m"][m] - o.targets["distance_m"][m]).abs()
        res["distance_median_err_m"] = float(err.median())
        verr = (dec["vote"][m] - (o.centres[m] + o.targets["offset_m"][m])).norm(dim=1)
        res["vote_median_err_m"] = float(verr.median())
        # trivial reference: the most common GT anchor for every voxel
        a = o.targets["anchor"][m]
        top = model.anchors[torch.bincount(a).argmax()]
        ang0 = torch.rad2deg(torch.acos((o.targets["normal"][m] @ top).clamp(-1, 1)))
        res["normal_median_deg_constant"] = float(ang0.median())
    return res


def neural_fragment_scores(backend, frag: Fragment) -> dict:
    """Plane scores of the neural backend on one fragment."""
    from .data import local_frame

    det = backend.detect_arrays(list(frag.images), frag.K, frag.poses)
    L = local_frame(frag.poses)
    targets = FragmentTargets(frag, L, backend.model.anchors.cpu().numpy(), backend.model.config.max_depth_m)
    gt_pts, gt_ids = gt_points_world(targets, L)
    out = score_planes(det.points, det.labels, gt_pts, gt_ids)
    out["ms_network"] = det.timings_ms.get("network", 0.0)
    out["ms_cluster"] = det.timings_ms.get("cluster", 0.0)
    return out


def mvs_fragment_scores(frag: Fragment, max_depth_m: float = 3.0, voxel_size_m: float = 0.04) -> dict:
    """Plane scores of the ``mvs`` backend's fragment stage (plane sweep, TSDF, detection) on one fragment."""
    import time

    from ..config import DetectConfig
    from ..detect.planes import detect_fragment_planes
    from ..geometry.fragments import fragment_bounds
    from ..geometry.mvs import estimate_depth_maps
    from ..geometry.surface import surface_points
    from ..geometry.tsdf import DepthView, integrate_tsdf
    from .data import local_frame

    t0 = time.perf_counter()
    depths = estimate_depth_maps(list(frag.images), list(frag.K), list(frag.poses), max_depth_m=max_depth_m)
    views = [DepthView(np.asarray(d, np.float32), k, p) for d, k, p in zip(depths, frag.K, frag.poses)]
    h, w = frag.images.shape[1:3]
    bounds = fragment_bounds(frag.poses, list(frag.K), [(w, h)] * len(views), max_depth_m, voxel_size_m)
    vol = integrate_tsdf(views, voxel_size_m, 3 * voxel_size_m, max_depth_m, bounds)
    pts, nrm, wts = surface_points(vol)
    planes = detect_fragment_planes(pts, nrm, wts, voxel_size_m, DetectConfig()) if len(pts) else []
    ms = 1000.0 * (time.perf_counter() - t0)
    if planes:
        p_all = np.concatenate([p.points for p in planes]).astype(np.float64)
        l_all = np.concatenate([np.full(len(p.points), k) for k, p in enumerate(planes)])
    else:
        p_all, l_all = np.zeros((0, 3)), np.zeros(0, np.int64)
    L = local_frame(frag.poses)
    from .data import anchor_normals

    targets = FragmentTargets(frag, L, anchor_normals(), max_depth_m)
    gt_pts, gt_ids = gt_points_world(targets, L)
    out = score_planes(p_all, l_all, gt_pts, gt_ids)
    out["ms_total"] = ms
    out.update({f"single_label_{k}": v for k, v in single_label_baseline(gt_ids).items()})
    return out


def _mean(rows: list[dict]) -> dict:
    keys = sorted({k for r in rows for k, v in r.items() if isinstance(v, (int, float)) and not isinstance(v, bool)})
    out = {}
    for k in keys:
        vals = [r[k] for r in rows if isinstance(r.get(k), (int, float)) and r.get(k) is not None]
        if vals:
            out[k] = float(np.mean(vals))
    return out


def validation_metrics(model, files: list[Path]) -> dict:
    """Mean voxel and plane scores of a model over fragment files (eval mode; restores train mode)."""
    from .backend import NeuralBackend

    was_training = model.training
    backend = NeuralBackend(model=model)
    rows = []
    for f in files:
        frag = load_fragment(f)
        r = voxel_metrics(model, frag)
        r.update(neural_fragment_scores(backend, frag))
        r.pop("voxels", None)
        rows.append(r)
    model.train(was_training)
    return {k: round(v, 4) for k, v in _mean(rows).items()}


def oracle_detection(frag: Fragment, max_depth_m: float = 3.0, voxel_m: float = 0.04, cluster_config=None,
                     variant: str = "full"):
    """The decoding + clustering stage fed with ground truth: GT occupancy, normals, distances and
    centroid votes on the fragment's 4 cm grid (near the surface), clustered as ``variant`` (see
    ``backend.VARIANTS``). Returns (NeuralDetection, FragmentTargets, local_from_world)."""
    from .backend import ablated_inputs, planes_from_voxels
    from .data import anchor_normals, local_frame

    L = local_frame(frag.poses)
    targets = FragmentTargets(frag, L, anchor_normals(), max_depth_m)
    lo = np.floor(targets.points.min(0) / voxel_m) - 3
    hi = np.ceil(targets.points.max(0) / voxel_m) + 3
    axes = [np.arange(a, b) for a, b in zip(lo, hi)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    centres = torch.as_tensor((grid + 0.5) * voxel_m, dtype=torch.float32)
    d, _ = targets.tree.query(centres.numpy(), k=1, distance_upper_bound=4 * voxel_m)
    centres = centres[torch.as_tensor(np.isfinite(d))]
    gt = targets.at(centres, voxel_m)
    m = gt["occupied"] & (gt["label"] >= 0)
    c = centres[m]
    points, normals, dist, votes, cluster_normals = ablated_inputs(
        variant, c, c + gt["distance_m"][m, None] * gt["normal"][m], gt["normal"][m], gt["distance_m"][m],
        c + gt["offset_m"][m], voxel_m)
    det = planes_from_voxels(points, normals, dist, votes, torch.ones(int(m.sum())), voxel_m, L, cluster_config,
                             cluster_normals=cluster_normals)
    return det, targets, L


def oracle_fragment_scores(frag: Fragment, max_depth_m: float = 3.0, voxel_m: float = 0.04, cluster_config=None,
                           variant: str = "full") -> dict:
    """Upper bound of the decoding + clustering stage (``oracle_detection``), scored like the network."""
    det, targets, L = oracle_detection(frag, max_depth_m, voxel_m, cluster_config, variant)
    gt_pts, gt_ids = gt_points_world(targets, L)
    return score_planes(det.points, det.labels, gt_pts, gt_ids)


def evaluate_folder(weights: str | Path | None, folder: str | Path, limit: int | None = None,
                    with_mvs: bool = False, with_oracle: bool = False, log=print) -> dict:
    """Per-fragment and mean scores of the weights (and optionally the mvs baseline and the oracle)
    on the fragments (*.npz) of a folder. ``weights=None`` scores an untrained network (seed 0)."""
    import json

    from .backend import NeuralBackend
    from .data import list_fragment_files
    from .model import PlanarReconNet
    from .train import load_model

    files = list_fragment_files(folder)[:limit]
    if weights is None:
        torch.manual_seed(0)
        model = PlanarReconNet().eval()
    else:
        model, _ = load_model(weights)
    backend = NeuralBackend(model=model)
    rows: dict[str, list[dict]] = {"neural": [], "mvs": [], "oracle": [], "single_label": []}
    for f in files:
        frag = load_fragment(f)
        r = voxel_metrics(model, frag)
        r.pop("voxels", None)
        r.update(neural_fragment_scores(backend, frag))
        rows["neural"].append(r)
        line = {"fragment": f.name, "neural": {k: round(v, 3) for k, v in r.items() if isinstance(v, float)}}
        if with_mvs:
            m = mvs_fragment_scores(frag)
            rows["single_label"].append({k[len("single_label_"):]: v for k, v in m.items() if k.startswith("single_label_")})
            rows["mvs"].append({k: v for k, v in m.items() if not k.startswith("single_label_")})
            line["mvs"] = {k: round(v, 3) for k, v in rows["mvs"][-1].items() if isinstance(v, float)}
        if with_oracle:
            rows["oracle"].append(oracle_fragment_scores(frag))
        log(json.dumps(line))
    return {k: _mean(v) for k, v in rows.items() if v}


def main(argv: list[str] | None = None) -> int:
    """``python -m planarrecon_blender.core.neural.evaluate WEIGHTS|untrained FOLDER [--mvs] [--oracle]``."""
    import argparse
    import json

    ap = argparse.ArgumentParser(description="score neural backend weights on saved fragments")
    ap.add_argument("weights", help="weights.pt / last.pt, or 'untrained'")
    ap.add_argument("folder", help="folder of fragments (*.npz)")
    ap.add_argument("--limit", type=int, default=None)
    ap.add_argument("--mvs", action="store_true", help="also score the mvs backend's fragment stage")
    ap.add_argument("--oracle", action="store_true", help="also score clustering of ground-truth voxels")
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    res = evaluate_folder(None if a.weights == "untrained" else a.weights, a.folder, a.limit, a.mvs, a.oracle)
    print(json.dumps({k: {m: round(v, 4) for m, v in d.items()} for k, d in res.items()}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
