"""Plane reconstruction metrics: PlanarRecon's protocol with its known bugs fixed.

Everything here is a pure function of numpy arrays (world metres, z up).

Protocol (see DESIGN.md, "Metrics"):

* Both surfaces are sampled area-uniformly (``sample_surface``) and downsampled
  to one point per 2 cm voxel (``voxel_downsample``). PlanarRecon uses the GT
  mesh *vertices* because ScanNet meshes are dense; a synthetic mesh's vertex
  density is arbitrary (a wall can be two triangles), so the GT is sampled the
  same way as the prediction.
* The GT set is the planar GT surface only (plane id > 0), as in PlanarRecon,
  which evaluates against its planar ("squashed") GT mesh.
* Geometry: nearest-neighbour distances both ways, Acc / Comp / Prec / Recall / F.
* Segmentation: each GT point takes the label of its nearest predicted point
  (labels kept as int64, so plane ids >= 256 never wrap as the official uint8
  code did); RI, VOI (bits) and SC (symmetric covering) from the contingency
  table, never from O(N^2) pairs.
* Per plane (AirPlanes style): the 20 largest GT planes, each matched to the
  predicted plane with the smallest mean GT->pred point distance ("fidelity"),
  then the mean pred->GT distance of that matched plane ("accuracy"); distances
  clipped at 1 m; both averaged with the GT plane's point count as weight.

Observed GT (``gt_observed``, see ``visibility.py``): a synthetic GT mesh holds
the whole room, also surface the capture never saw, while ScanNet's GT (built from
the scan) holds only observed surface. When a boolean mask of the observed GT
points is given, the GT side is cropped like this (the prediction never is):

* the *completeness* side -- Comp, Recall, the segmentation (RI, VOI, SC) and the
  per-plane fidelity and ranking -- uses the OBSERVED GT points only, so surface
  nobody saw does not count as missed;
* the *accuracy* side -- Acc, Precision and the per-plane accuracy -- measures
  the prediction against the FULL GT, so a correct plane that extends over
  unobserved (but real) surface is not penalised; a prediction counts against
  precision only where it is far from any GT surface.

The GT scored against itself therefore stays perfect (precision against the
full GT = 1, recall against the observed GT = 1). The full-GT geometry and
segmentation numbers are kept in the result under ``full_gt``.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

DEFAULT_DENSITY_PER_M2 = 40_000.0  # 4 samples per cm^2: ~16 per 2 cm voxel face, so almost no empty voxels
DEFAULT_VOXEL_M = 0.02
DEFAULT_THRESHOLD_M = 0.05
DEFAULT_TOP_K = 20
DEFAULT_MAX_DIST_M = 1.0
_SAMPLE_CHUNK = 1_000_000


# --------------------------------------------------------------------------- sampling


def face_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F,) triangle areas in m^2 of ``faces`` (F, 3) indexing ``vertices`` (V, 3) metres."""
    if len(faces) == 0:
        return np.zeros(0, dtype=np.float64)
    tri = np.asarray(vertices, dtype=np.float64)[faces]
    return 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)


def plane_areas(vertices: np.ndarray, faces: np.ndarray, face_labels: np.ndarray) -> dict[int, float]:
    """Surface area (m^2) per label, summed over that label's triangles."""
    areas = face_areas(vertices, faces)
    labels, inverse = np.unique(np.asarray(face_labels, dtype=np.int64), return_inverse=True)
    sums = np.bincount(inverse.ravel(), weights=areas, minlength=len(labels))
    return {int(k): float(a) for k, a in zip(labels, sums)}


def voxel_downsample(
    points: np.ndarray, labels: np.ndarray, voxel_m: float = DEFAULT_VOXEL_M
) -> tuple[np.ndarray, np.ndarray]:
    """Keep one point per ``voxel_m`` voxel: the one nearest the voxel centre.

    Unlike Open3D's centroid, the kept point is a real surface sample with its own
    label (a centroid of a corner voxel would leave both planes and mix labels).
    Ties are broken by the input order, so the result is deterministic and the
    operation is associative (downsampling the union of downsampled chunks gives
    the same points as downsampling everything at once). Coordinates are rounded
    to 1 micrometre before binning so that a plane lying exactly on a voxel
    boundary (x = 2.0) is not split into two layers by float noise.
    Returns (M, 3) float64 points and (M,) int64 labels, sorted by voxel.
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    labels = np.asarray(labels, dtype=np.int64).reshape(-1)
    if len(points) == 0:
        return points.copy(), labels.copy()
    raw_cell = np.floor(np.round(points, 6) / voxel_m).astype(np.int64)
    centre_dist = np.linalg.norm(points - (raw_cell + 0.5) * voxel_m, axis=1)
    cell = raw_cell - raw_cell.min(axis=0)
    dims = cell.max(axis=0) + 1
    key = (cell[:, 0] * dims[1] + cell[:, 1]) * dims[2] + cell[:, 2]
    # one stable sort on (voxel, centre distance in 0.1 micrometre steps); input order breaks ties
    dist_steps = np.round(centre_dist * 1e7).astype(np.int64)
    shift = int(dist_steps.max()).bit_length()
    if int(key.max()).bit_length() + shift <= 62:
        order = np.argsort((key << shift) | dist_steps, kind="stable")
    else:  # a very large extent: fall back to the slower multi-key sort
        order = np.lexsort((np.arange(len(points)), dist_steps, key))
    sorted_key = key[order]
    first = np.ones(len(order), dtype=bool)
    first[1:] = sorted_key[1:] != sorted_key[:-1]
    keep = order[first]
    return points[keep], labels[keep]


def sample_surface(
    vertices: np.ndarray,
    faces: np.ndarray,
    face_labels: np.ndarray,
    density_per_m2: float = DEFAULT_DENSITY_PER_M2,
    voxel_m: float = DEFAULT_VOXEL_M,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """Sample a labelled triangle mesh area-uniformly, then keep one point per voxel.

    vertices (V, 3) metres, faces (F, 3) int, face_labels (F,) int plane ids.
    ``round(total_area * density_per_m2)`` samples are drawn (faces chosen with
    probability proportional to area, uniform barycentric position), with a
    fixed ``seed``, in chunks that are downsampled as they come, so memory stays
    bounded for large rooms. Returns (M, 3) float64 points and (M,) int64 labels.
    """
    vertices = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    face_labels = np.asarray(face_labels, dtype=np.int64).reshape(-1)
    areas = face_areas(vertices, faces)
    total = float(areas.sum())
    n_samples = int(round(total * density_per_m2))
    if len(faces) == 0 or n_samples == 0:
        return np.zeros((0, 3)), np.zeros(0, dtype=np.int64)
    cumulative = np.cumsum(areas)
    rng = np.random.default_rng(seed)
    kept_points, kept_labels = [], []
    for start in range(0, n_samples, _SAMPLE_CHUNK):
        n = min(_SAMPLE_CHUNK, n_samples - start)
        face = np.searchsorted(cumulative, rng.random(n) * cumulative[-1], side="right")
        face = np.minimum(face, len(faces) - 1)
        r1 = np.sqrt(rng.random(n))
        r2 = rng.random(n)
        tri = vertices[faces[face]]
        pts = (
            (1.0 - r1)[:, None] * tri[:, 0]
            + (r1 * (1.0 - r2))[:, None] * tri[:, 1]
            + (r1 * r2)[:, None] * tri[:, 2]
        )
        p, lab = voxel_downsample(pts, face_labels[face], voxel_m)
        kept_points.append(p)
        kept_labels.append(lab)
    if len(kept_points) == 1:
        return kept_points[0], kept_labels[0]
    return voxel_downsample(np.concatenate(kept_points), np.concatenate(kept_labels), voxel_m)


# --------------------------------------------------------------------------- geometry


def nearest_distances(query: np.ndarray, reference: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact 1-NN Euclidean distances (metres) and indices from ``query`` into ``reference``."""
    dist, idx = cKDTree(reference).query(query, k=1)
    return np.asarray(dist, dtype=np.float64), np.asarray(idx, dtype=np.int64)


def geometry_from_distances(d_acc: np.ndarray, d_comp: np.ndarray, threshold_m: float) -> dict:
    """Acc, Comp, Chamfer (metres), Precision, Recall, F from NN distances (metres).

    ``d_acc``: pred -> GT distances; ``d_comp``: GT -> pred distances (non-empty).
    """
    precision = float(np.mean(d_acc < threshold_m))
    recall = float(np.mean(d_comp < threshold_m))
    fscore = 0.0 if precision + recall == 0 else 2 * precision * recall / (precision + recall)
    acc, comp = float(np.mean(d_acc)), float(np.mean(d_comp))
    return {
        "threshold_m": float(threshold_m), "acc_m": acc, "comp_m": comp, "chamfer_m": 0.5 * (acc + comp),
        "precision": precision, "recall": recall, "fscore": float(fscore),
    }


def _empty_geometry(threshold_m: float) -> dict:
    return {"threshold_m": float(threshold_m), "acc_m": None, "comp_m": None, "chamfer_m": None,
            "precision": 0.0, "recall": 0.0, "fscore": 0.0}


def geometry_metrics(
    pred_points: np.ndarray,
    gt_points: np.ndarray,
    threshold_m: float = DEFAULT_THRESHOLD_M,
    gt_observed: np.ndarray | None = None,
) -> dict:
    """Acc, Comp, Chamfer (metres), Precision, Recall, F-score at ``threshold_m``.

    Acc = mean d(pred -> gt), Comp = mean d(gt -> pred), Chamfer = (Acc + Comp) / 2,
    Prec = fraction of pred points within ``threshold_m`` (strictly less) of GT,
    Recall = the same for GT points, F = 2PR / (P + R) (0 when P + R = 0).
    ``gt_observed`` (N,) bool over ``gt_points``: Acc and Prec still use every GT
    point, Comp and Recall only the observed ones (see the module docstring).
    With no predicted points: P = R = F = 0 and the distances are None.
    """
    gt_points = np.asarray(gt_points, dtype=np.float64).reshape(-1, 3)
    pred_points = np.asarray(pred_points, dtype=np.float64).reshape(-1, 3)
    if len(gt_points) == 0:
        raise ValueError("geometry_metrics: the GT point set is empty")
    observed = _check_observed(gt_observed, len(gt_points))
    if len(pred_points) == 0:
        return _empty_geometry(threshold_m)
    d_acc, _ = nearest_distances(pred_points, gt_points)
    d_comp, _ = nearest_distances(gt_points if observed is None else gt_points[observed], pred_points)
    return geometry_from_distances(d_acc, d_comp, threshold_m)


def _check_observed(gt_observed: np.ndarray | None, n_gt: int) -> np.ndarray | None:
    if gt_observed is None:
        return None
    observed = np.asarray(gt_observed, dtype=bool).reshape(-1)
    if len(observed) != n_gt:
        raise ValueError(f"gt_observed has {len(observed)} entries for {n_gt} GT points")
    if not observed.any():
        raise ValueError("no GT point is observed: the observed GT is empty")
    return observed


# --------------------------------------------------------------------------- segmentation


def transfer_labels(gt_points: np.ndarray, pred_points: np.ndarray, pred_labels: np.ndarray) -> np.ndarray:
    """(N,) int64: for each GT point the label of its nearest predicted point (no distance limit)."""
    _, idx = nearest_distances(gt_points, pred_points)
    return np.asarray(pred_labels, dtype=np.int64)[idx]


def contingency(labels_a: np.ndarray, labels_b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sparse contingency table of two labelings of the same N items.

    Returns (rows, cols, counts): the non-zero cells n_ij, with rows indexing the
    sorted unique labels of ``a`` and cols those of ``b``. Labels are compared as
    int64, so no id ever wraps.
    """
    a = np.asarray(labels_a, dtype=np.int64).reshape(-1)
    b = np.asarray(labels_b, dtype=np.int64).reshape(-1)
    if a.shape != b.shape:
        raise ValueError(f"label arrays differ in length: {a.shape} vs {b.shape}")
    _, ia = np.unique(a, return_inverse=True)
    _, ib = np.unique(b, return_inverse=True)
    ia, ib = ia.ravel(), ib.ravel()
    nb = int(ib.max()) + 1 if len(ib) else 1
    cells, counts = np.unique(ia * nb + ib, return_counts=True)
    return cells // nb, cells % nb, counts.astype(np.int64)


def _pairs(n: np.ndarray) -> np.ndarray:
    n = np.asarray(n, dtype=np.float64)
    return n * (n - 1) / 2


def rand_index(gt_labels: np.ndarray, pred_labels: np.ndarray) -> float:
    """Unadjusted Rand index: agreeing pairs / all pairs (sklearn's ``rand_score``). 1 when N < 2."""
    rows, cols, n_ij = contingency(gt_labels, pred_labels)
    n = float(n_ij.sum())
    total = n * (n - 1) / 2
    if total == 0:
        return 1.0
    a = np.bincount(rows, weights=n_ij)
    b = np.bincount(cols, weights=n_ij)
    same_both = _pairs(n_ij).sum()
    agree = total - _pairs(a).sum() - _pairs(b).sum() + 2 * same_both
    return float(agree / total)


def variation_of_information(gt_labels: np.ndarray, pred_labels: np.ndarray) -> tuple[float, float, float]:
    """VOI in bits and its parts: (H(G|P) + H(P|G), H(G|P), H(P|G)), all log base 2."""
    rows, cols, n_ij = contingency(gt_labels, pred_labels)
    n = float(n_ij.sum())
    if n == 0:
        return 0.0, 0.0, 0.0
    p_ij = n_ij / n
    p_g = np.bincount(rows, weights=p_ij)[rows]
    p_p = np.bincount(cols, weights=p_ij)[cols]
    h_g_given_p = float(max(0.0, -np.sum(p_ij * np.log2(p_ij / p_p))))
    h_p_given_g = float(max(0.0, -np.sum(p_ij * np.log2(p_ij / p_g))))
    return h_g_given_p + h_p_given_g, h_g_given_p, h_p_given_g


def segmentation_covering(gt_labels: np.ndarray, pred_labels: np.ndarray) -> tuple[float, float, float]:
    """Symmetric segmentation covering: (SC, covering of GT by pred, covering of pred by GT).

    Covering of G by P = sum_i |G_i| max_j IoU(G_i, P_j) / N, and the other way
    round; SC is their mean (PlanarRecon's ``segm_cover_utils``). Every label is
    a region, including 0 if present.
    """
    rows, cols, n_ij = contingency(gt_labels, pred_labels)
    n = float(n_ij.sum())
    if n == 0:
        return 0.0, 0.0, 0.0
    size_g = np.bincount(rows, weights=n_ij)
    size_p = np.bincount(cols, weights=n_ij)
    iou = n_ij / (size_g[rows] + size_p[cols] - n_ij)
    best_for_g = np.zeros(len(size_g))
    np.maximum.at(best_for_g, rows, iou)
    best_for_p = np.zeros(len(size_p))
    np.maximum.at(best_for_p, cols, iou)
    cover_g = float(np.sum(size_g * best_for_g) / n)
    cover_p = float(np.sum(size_p * best_for_p) / n)
    return 0.5 * (cover_g + cover_p), cover_g, cover_p


def segmentation_metrics(gt_labels: np.ndarray, pred_labels: np.ndarray) -> dict:
    """RI, VOI (bits, with both conditional entropies) and SC (with both directions)."""
    voi, h_gp, h_pg = variation_of_information(gt_labels, pred_labels)
    sc, cover_g, cover_p = segmentation_covering(gt_labels, pred_labels)
    return {
        "ri": rand_index(gt_labels, pred_labels),
        "voi_bits": voi,
        "h_gt_given_pred_bits": h_gp,
        "h_pred_given_gt_bits": h_pg,
        "sc": sc,
        "sc_gt_covered_by_pred": cover_g,
        "sc_pred_covered_by_gt": cover_p,
    }


def empty_segmentation_metrics() -> dict:
    """Segmentation result for an empty prediction: SC = 0, RI and VOI undefined (None)."""
    return {
        "ri": None, "voi_bits": None, "h_gt_given_pred_bits": None, "h_pred_given_gt_bits": None,
        "sc": 0.0, "sc_gt_covered_by_pred": 0.0, "sc_pred_covered_by_gt": 0.0,
    }


# --------------------------------------------------------------------------- per plane


def _clipped_mean_distance(query: np.ndarray, tree: cKDTree, max_dist_m: float) -> float:
    dist, _ = tree.query(query, k=1, distance_upper_bound=max_dist_m)
    return float(np.mean(np.minimum(dist, max_dist_m)))


def per_plane_metrics(
    gt_points: np.ndarray,
    gt_labels: np.ndarray,
    pred_points: np.ndarray,
    pred_labels: np.ndarray,
    gt_plane_area_m2: dict[int, float] | None = None,
    top_k: int = DEFAULT_TOP_K,
    max_dist_m: float = DEFAULT_MAX_DIST_M,
    accuracy_gt_points: np.ndarray | None = None,
    accuracy_gt_labels: np.ndarray | None = None,
) -> dict:
    """AirPlanes-style planar metrics over the ``top_k`` largest GT planes.

    GT planes are ranked by ``gt_plane_area_m2`` (m^2) when given, else by point
    count; ties by id. For each, the match is the predicted plane with the
    smallest mean point-to-point distance from the GT plane's points to its points
    ("fidelity"); "accuracy" is the mean distance from the matched plane's points
    back to the GT plane's points -- to the points of that id in
    ``accuracy_gt_points`` / ``accuracy_gt_labels`` when given (the full GT when
    ``gt_points`` is the observed crop). Distances are clipped at ``max_dist_m``.
    fidelity_m / accuracy_m are means weighted by the GT plane's point count;
    planar_chamfer_m is their mean. With no prediction the distances are None.
    """
    gt_points = np.asarray(gt_points, dtype=np.float64).reshape(-1, 3)
    gt_labels = np.asarray(gt_labels, dtype=np.int64).reshape(-1)
    pred_points = np.asarray(pred_points, dtype=np.float64).reshape(-1, 3)
    pred_labels = np.asarray(pred_labels, dtype=np.int64).reshape(-1)
    if (accuracy_gt_points is None) != (accuracy_gt_labels is None):
        raise ValueError("give both accuracy_gt_points and accuracy_gt_labels, or neither")
    if accuracy_gt_points is not None:
        accuracy_gt_points = np.asarray(accuracy_gt_points, dtype=np.float64).reshape(-1, 3)
        accuracy_gt_labels = np.asarray(accuracy_gt_labels, dtype=np.int64).reshape(-1)

    ids, counts = np.unique(gt_labels, return_counts=True)
    size = counts.astype(np.float64)
    if gt_plane_area_m2 is not None:
        size = np.array([gt_plane_area_m2.get(int(i), 0.0) for i in ids])
    order = np.lexsort((ids, -size))[:top_k]
    result = {"top_k": int(top_k), "max_dist_m": float(max_dist_m), "n_planes": int(len(order))}
    if len(pred_points) == 0:
        result.update(fidelity_m=None, accuracy_m=None, planar_chamfer_m=None, planes=[])
        return result

    pred_ids = np.unique(pred_labels)
    pred_sets = [pred_points[pred_labels == j] for j in pred_ids]
    pred_trees = [cKDTree(p) for p in pred_sets]
    pred_lo = np.array([p.min(axis=0) for p in pred_sets])
    pred_hi = np.array([p.max(axis=0) for p in pred_sets])

    planes = []
    for k in order:
        gid = int(ids[k])
        g = gt_points[gt_labels == gid]
        # box-to-box gap: a plane farther than max_dist everywhere scores exactly max_dist
        gap = np.maximum(0.0, np.maximum(pred_lo - g.max(axis=0), g.min(axis=0) - pred_hi))
        near = np.flatnonzero(np.linalg.norm(gap, axis=1) < max_dist_m)
        fidelity = np.full(len(pred_ids), float(max_dist_m))
        for j in near:
            fidelity[j] = _clipped_mean_distance(g, pred_trees[j], max_dist_m)
        best = int(np.argmin(fidelity))  # first (lowest id) on ties
        g_ref = g if accuracy_gt_points is None else accuracy_gt_points[accuracy_gt_labels == gid]
        accuracy = _clipped_mean_distance(pred_sets[best], cKDTree(g_ref), max_dist_m)
        planes.append({
            "gt_id": gid,
            "gt_area_m2": None if gt_plane_area_m2 is None else float(gt_plane_area_m2.get(gid, 0.0)),
            "gt_points": int(len(g)),
            "pred_id": int(pred_ids[best]),
            "fidelity_m": float(fidelity[best]),
            "accuracy_m": accuracy,
        })
    weights = np.array([p["gt_points"] for p in planes], dtype=np.float64)
    fid = float(np.average([p["fidelity_m"] for p in planes], weights=weights))
    acc = float(np.average([p["accuracy_m"] for p in planes], weights=weights))
    result.update(fidelity_m=fid, accuracy_m=acc, planar_chamfer_m=0.5 * (fid + acc), planes=planes)
    return result


# --------------------------------------------------------------------------- whole evaluation


def evaluate_samples(
    pred_points: np.ndarray,
    pred_labels: np.ndarray,
    gt_points: np.ndarray,
    gt_labels: np.ndarray,
    gt_plane_area_m2: dict[int, float] | None = None,
    threshold_m: float = DEFAULT_THRESHOLD_M,
    top_k: int = DEFAULT_TOP_K,
    max_dist_m: float = DEFAULT_MAX_DIST_M,
    gt_observed: np.ndarray | None = None,
) -> dict:
    """All metrics from already sampled and downsampled point sets (metres, int labels).

    ``gt_points`` are the planar GT points only. An empty prediction gives a
    complete result with ``empty_prediction: True`` (F = P = R = SC = 0,
    distances / RI / VOI None) instead of failing.

    ``gt_observed`` (N,) bool over the GT points: evaluate against the observed GT
    (module docstring): Comp / Recall / segmentation / per-plane fidelity over the
    observed points, Acc / Precision / per-plane accuracy against all of them. The
    result then has ``gt_set: "observed"``, ``observed_fraction`` (observed share
    of the GT points) and ``full_gt`` (geometry and segmentation against every GT
    point, as without the mask). The per-plane ranking then uses each plane's
    observed area (its full area times the observed share of its samples), which
    is also what the per-plane entries report as ``gt_area_m2``. Without the
    mask: ``gt_set: "full"``.
    """
    pred_points = np.asarray(pred_points, dtype=np.float64).reshape(-1, 3)
    pred_labels = np.asarray(pred_labels, dtype=np.int64).reshape(-1)
    gt_points = np.asarray(gt_points, dtype=np.float64).reshape(-1, 3)
    gt_labels = np.asarray(gt_labels, dtype=np.int64).reshape(-1)
    if len(gt_points) == 0:
        raise ValueError("the GT has no planar surface to evaluate against")
    observed = _check_observed(gt_observed, len(gt_points))
    empty = len(pred_points) == 0
    if empty:
        geometry_full = _empty_geometry(threshold_m)
        geometry = _empty_geometry(threshold_m)
        segmentation_full = empty_segmentation_metrics()
        segmentation = empty_segmentation_metrics()
    else:
        d_acc, _ = nearest_distances(pred_points, gt_points)
        d_comp, nearest = nearest_distances(gt_points, pred_points)
        transferred = pred_labels[nearest]
        geometry_full = geometry_from_distances(d_acc, d_comp, threshold_m)
        segmentation_full = segmentation_metrics(gt_labels, transferred)
        if observed is None:
            geometry, segmentation = geometry_full, segmentation_full
        else:
            geometry = geometry_from_distances(d_acc, d_comp[observed], threshold_m)
            segmentation = segmentation_metrics(gt_labels[observed], transferred[observed])

    n_pred_planes = int(len(np.unique(pred_labels))) if not empty else 0
    n_gt_planes_full = int(len(np.unique(gt_labels)))
    if observed is None:
        per_plane = per_plane_metrics(
            gt_points, gt_labels, pred_points, pred_labels, gt_plane_area_m2, top_k, max_dist_m
        )
        return {
            "empty_prediction": bool(empty),
            "gt_set": "full",
            "observed_fraction": None,
            "geometry": geometry_full,
            "segmentation": segmentation_full,
            "per_plane": per_plane,
            "counts": {
                "pred_points": int(len(pred_points)),
                "gt_points": int(len(gt_points)),
                "pred_planes": n_pred_planes,
                "gt_planes": n_gt_planes_full,
            },
        }

    obs_points, obs_labels = gt_points[observed], gt_labels[observed]
    observed_area = None
    if gt_plane_area_m2 is not None:  # the observed part of each plane's area, from its share of the samples
        ids, n_full = np.unique(gt_labels, return_counts=True)
        n_obs = np.bincount(np.searchsorted(ids, obs_labels), minlength=len(ids))
        observed_area = {int(k): float(gt_plane_area_m2.get(int(k), 0.0)) * float(a) / float(b)
                         for k, a, b in zip(ids, n_obs, n_full) if a > 0}
    per_plane = per_plane_metrics(
        obs_points, obs_labels, pred_points, pred_labels, observed_area, top_k, max_dist_m,
        accuracy_gt_points=gt_points, accuracy_gt_labels=gt_labels,
    )
    return {
        "empty_prediction": bool(empty),
        "gt_set": "observed",
        "observed_fraction": float(np.mean(observed)),
        "geometry": geometry,
        "segmentation": segmentation,
        "per_plane": per_plane,
        "counts": {
            "pred_points": int(len(pred_points)),
            "gt_points": int(len(obs_points)),
            "pred_planes": n_pred_planes,
            "gt_planes": int(len(np.unique(obs_labels))),
            "gt_points_full": int(len(gt_points)),
            "gt_planes_full": n_gt_planes_full,
        },
        "full_gt": {"geometry": geometry_full, "segmentation": segmentation_full},
    }


def evaluation_settings(
    density_per_m2: float, voxel_m: float, threshold_m: float, top_k: int, max_dist_m: float, seed: int
) -> dict:
    """The ``settings`` block of a result."""
    return {
        "density_per_m2": float(density_per_m2), "voxel_m": float(voxel_m), "threshold_m": float(threshold_m),
        "top_k": int(top_k), "max_dist_m": float(max_dist_m), "seed": int(seed),
    }


def evaluate_meshes(
    pred_vertices: np.ndarray,
    pred_faces: np.ndarray,
    pred_face_labels: np.ndarray,
    gt_vertices: np.ndarray,
    gt_faces: np.ndarray,
    gt_face_labels: np.ndarray,
    density_per_m2: float = DEFAULT_DENSITY_PER_M2,
    voxel_m: float = DEFAULT_VOXEL_M,
    threshold_m: float = DEFAULT_THRESHOLD_M,
    top_k: int = DEFAULT_TOP_K,
    max_dist_m: float = DEFAULT_MAX_DIST_M,
    seed: int = 0,
) -> dict:
    """Sample both planar meshes (faces already restricted to planar ids) and evaluate.

    Both meshes are sampled with the same ``seed``, so a prediction that is the
    GT mesh itself scores exactly F = 1, SC = 1, VOI = 0.
    """
    gt_points, gt_labels = sample_surface(gt_vertices, gt_faces, gt_face_labels, density_per_m2, voxel_m, seed)
    pred_points, pred_labels = sample_surface(
        pred_vertices, pred_faces, pred_face_labels, density_per_m2, voxel_m, seed
    )
    result = evaluate_samples(
        pred_points, pred_labels, gt_points, gt_labels,
        plane_areas(gt_vertices, gt_faces, gt_face_labels), threshold_m, top_k, max_dist_m,
    )
    result["settings"] = evaluation_settings(density_per_m2, voxel_m, threshold_m, top_k, max_dist_m, seed)
    return result

