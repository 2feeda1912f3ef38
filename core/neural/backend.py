"""The ``neural`` geometry backend: the trained fragment network + mean-shift, as the pipeline calls it.

``NeuralBackend.detect(frames)`` runs the network on one fragment's keyframes (RGB and poses only;
depth is never used), decodes every occupied finest-level voxel into a plane (anchor normal +
residual, distance, centroid vote), clusters the voxels (:mod:`.cluster`) and returns the clusters
as ``core.detect.planes.FragmentPlane`` records in the world frame, ready for
``core.track.plane_map.PlaneMap.integrate``, plus the fragment's surface points (the voxels that
hold the surface, moved onto their predicted plane).

Ablations (the paper's Table 4 rows, chosen at inference as the paper does): ``variant=
"no_plane_branch"`` groups the voxels by their shifted positions alone and takes normals from the
geometry (PCA of the occupied voxels) instead of the plane head; ``"no_voting_branch"`` groups them
by normal and unshifted voxel position.

Weights: the file named by the environment variable ``PLANARRECON_NEURAL_WEIGHTS``, else the
shipped ``weights/planarrecon_neural.pt`` next to this module, when there is one.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from ..errors import InputError, PlanarReconError

ENV_WEIGHTS = "PLANARRECON_NEURAL_WEIGHTS"
#: the full model and the paper's two clustering ablations
VARIANTS = ("full", "no_plane_branch", "no_voting_branch")
SHIPPED_WEIGHTS = Path(__file__).resolve().parent / "weights" / "planarrecon_neural.pt"


def weights_path() -> Path | None:
    """The weights the backend would load, or None when there are none."""
    env = os.environ.get(ENV_WEIGHTS, "").strip()
    if env:
        p = Path(env).expanduser()
        if not p.is_file():
            raise InputError(f"{ENV_WEIGHTS} names a file that does not exist", p)
        return p
    return SHIPPED_WEIGHTS if SHIPPED_WEIGHTS.is_file() else None


def require_weights() -> Path:
    """``weights_path()``, or PlanarReconError saying how to get weights."""
    p = weights_path()
    if p is None:
        raise PlanarReconError("geometry backend 'neural' is not available yet: this build has no trained weights; "
                               f"train them with 'planarrecon train' and set {ENV_WEIGHTS} to the run's weights.pt, "
                               "or use --geometry depth (input with depth), mvs (RGB only) or auto")
    return p


@dataclass
class NeuralDetection:
    """One fragment's result. planes: FragmentPlane list (world, largest first). points (N, 3)
    float32 world metres: surface voxels moved onto their predicted plane; normals (N, 3) unit,
    towards the cameras; weights (N,) occupancy probability; labels (N,) index into planes or -1.
    voxels: voxels per level; timings_ms: 'network' and 'cluster'."""

    planes: list
    points: np.ndarray
    normals: np.ndarray
    weights: np.ndarray
    labels: np.ndarray
    voxels: list[int] = field(default_factory=list)
    timings_ms: dict[str, float] = field(default_factory=dict)


def _empty(voxels: list[int], timings: dict[str, float]) -> NeuralDetection:
    z3 = np.zeros((0, 3), np.float32)
    return NeuralDetection([], z3, z3.copy(), np.zeros(0, np.float32), np.zeros(0, np.int64), voxels, timings)


class NeuralBackend:
    """Fragment planes from RGB keyframes with a trained :class:`.model.PlanarReconNet`."""

    def __init__(self, weights: str | Path | None = None, device: str = "cpu", cluster_config=None,
                 min_plane_points: int = 30, inlier_distance_m: float = 0.05, model=None,
                 occupancy_threshold: float | None = None, variant: str = "full"):
        from .cluster import MeanShiftConfig
        from .train import load_model

        if variant not in VARIANTS:
            raise InputError(f"unknown neural variant {variant!r} (choose from {', '.join(VARIANTS)})")
        self.variant = variant
        self.device = torch.device(device)
        if model is None:
            path = Path(weights) if weights is not None else require_weights()
            model, self.info = load_model(path, self.device)
        else:
            self.info = {}
        self.model = model.to(self.device).eval()
        self.cluster_config = cluster_config or MeanShiftConfig()
        self.min_plane_points = int(min_plane_points)
        self.inlier_distance_m = float(inlier_distance_m)
        #: finest-level voxels with occupancy probability above this are surface candidates; training
        #: weights positives by 1.5 x N_neg / N_pos, which pushes probabilities up, so the weights file
        #: may carry a threshold chosen on validation fragments (info['occupancy_threshold'])
        self.occupancy_threshold = float(occupancy_threshold if occupancy_threshold is not None
                                         else self.info.get("occupancy_threshold", 0.5))

    def detect(self, frames: list, max_depth_m: float | None = None) -> NeuralDetection:
        """Planes of one fragment from its keyframes (core.io.frames.Frame: color, K_color, pose)."""
        if not frames:
            return _empty([], {})
        return self.detect_arrays([f.color for f in frames], np.stack([f.K_color for f in frames]),
                                  np.stack([f.pose for f in frames]), max_depth_m)

    @torch.no_grad()
    def detect_arrays(self, images, K: np.ndarray, poses_c2w: np.ndarray,
                      max_depth_m: float | None = None) -> NeuralDetection:
        """As ``detect`` from arrays: images V x (H, W, 3) uint8 RGB, K (V, 3, 3), poses (V, 4, 4) world."""
        from .model import N_LEVELS, decode_voxels, prepare_input

        cfg = self.model.config
        if max_depth_m is not None:
            cfg = replace(cfg, max_depth_m=float(max_depth_m))
        t0 = time.perf_counter()
        inp = prepare_input(images, K, poses_c2w, cfg).to(self.device)
        outputs = self.model(inp)
        voxels = [int(len(o.coords)) for o in outputs]
        t1 = time.perf_counter()
        timings = {"network": 1000.0 * (t1 - t0)}
        if len(outputs) < N_LEVELS:
            return _empty(voxels, timings)
        final = outputs[-1]
        dec = decode_voxels(final, self.model.anchors, cfg.distance_scale_m)
        occ = dec["prob"] > self.occupancy_threshold
        points, normals, dist, votes, cluster_normals = ablated_inputs(
            self.variant, final.centres[occ], dec["plane_point"][occ], dec["normal"][occ], dec["distance_m"][occ],
            dec["vote"][occ], final.voxel_m)
        det = planes_from_voxels(points, normals, dist, votes, dec["prob"][occ], final.voxel_m, inp.local_from_world,
                                 self.cluster_config, self.min_plane_points, self.inlier_distance_m,
                                 cluster_normals=cluster_normals)
        det.voxels = voxels
        timings["cluster"] = 1000.0 * (time.perf_counter() - t1)
        det.timings_ms = timings
        return det


def ablated_inputs(variant: str, centres: torch.Tensor, plane_points: torch.Tensor, normals: torch.Tensor,
                   distances_m: torch.Tensor, votes: torch.Tensor, voxel_m: float):
    """The clustering inputs of a variant (see ``VARIANTS``): (plane_points, normals, distances_m,
    votes, cluster_normals). Without the voting branch the votes are the voxel centres; without
    the plane branch the points are the voxel centres, the normals geometric (PCA), the distances
    unknown (None: measured to the cluster's fitted plane) and the grouping uses the votes alone."""
    if variant == "no_voting_branch":
        return plane_points, normals, distances_m, centres, True
    if variant == "no_plane_branch":
        return centres, geometric_normals(centres, voxel_m), None, votes, False
    return plane_points, normals, distances_m, votes, True


def geometric_normals(centres: torch.Tensor, voxel_m: float) -> torch.Tensor:
    """Unit normals (N, 3) of voxel centres (N, 3) (local metres, cameras near the origin) from
    the PCA of their 26 nearest neighbours within 3 voxels, turned towards the origin."""
    from ..detect.normals import pca_normals_at

    pts = centres.cpu().numpy().astype(np.float64)
    n = pca_normals_at(pts, np.arange(len(pts)), 26, 3.0 * voxel_m, -pts)
    return torch.as_tensor(n, dtype=centres.dtype, device=centres.device)


def planes_from_voxels(plane_points: torch.Tensor, normals: torch.Tensor, distances_m: torch.Tensor | None,
                       votes: torch.Tensor, probs: torch.Tensor, voxel_m: float, local_from_world: np.ndarray,
                       cluster_config=None, min_plane_points: int = 30,
                       inlier_distance_m: float = 0.05, cluster_normals: bool = True) -> NeuralDetection:
    """Cluster occupied voxels (local frame) into world-frame FragmentPlanes.

    plane_points (N, 3): voxel centres moved onto their predicted plane; normals (N, 3) unit;
    distances_m (N,) centre-to-plane; votes (N, 3) predicted plane centroids; probs (N,) occupancy
    probabilities; all local metres. A plane's points are its members whose voxel holds the surface
    (|distance| <= half the voxel diagonal) and that lie within ``inlier_distance_m`` of the
    cluster's plane; clusters with fewer than ``min_plane_points`` such points are dropped.
    ``cluster_normals=False`` groups by the votes alone (the normals still fit the planes);
    ``distances_m=None`` measures each voxel's distance to its cluster's plane instead (the
    points are moved onto it; unclustered voxels are no surface).
    """
    from ..detect.planes import FragmentPlane
    from .cluster import cluster_voxels, fit_cluster_planes

    if len(plane_points) == 0:
        return _empty([], {})
    labels = cluster_voxels(normals if cluster_normals else torch.zeros_like(normals), votes, probs,
                            cluster_config).cpu().numpy()
    pts_np = plane_points.cpu().numpy().astype(np.float64)
    n_np = normals.cpu().numpy().astype(np.float64)
    w_np = probs.cpu().numpy().astype(np.float64)
    n_l, d_l = fit_cluster_planes(pts_np, n_np, labels, w_np)
    if distances_m is None:                                             # distance to the cluster's plane
        dist_np = np.full(len(labels), np.inf)
        on = labels >= 0
        n_on = n_l[labels[on]]
        dist_np[on] = (pts_np[on] * n_on).sum(1) + d_l[labels[on]]
        pts_np[on] -= dist_np[on, None] * n_on
        surface = np.abs(dist_np) <= 0.5 * np.sqrt(3) * voxel_m
    else:
        surface = (distances_m.abs() <= 0.5 * np.sqrt(3) * voxel_m).cpu().numpy()
    L = np.asarray(local_from_world, np.float64)
    R, t = L[:3, :3], L[:3, 3]

    def to_world(p: np.ndarray) -> np.ndarray:
        return (p - t) @ R                                                  # x_w = R^T (x_l - t)

    planes, plane_of_cluster = [], np.full(len(n_l), -1, np.int64)
    for k in range(len(n_l)):                                               # per cluster, not per voxel
        p_k = pts_np[(labels == k) & surface]
        p_k = p_k[np.abs(p_k @ n_l[k] + d_l[k]) <= inlier_distance_m]
        if len(p_k) < min_plane_points:
            continue
        plane_of_cluster[k] = len(planes)
        planes.append(FragmentPlane(normal=R.T @ n_l[k], offset=float(d_l[k] + n_l[k] @ t),
                                    points=to_world(p_k).astype(np.float32), support=int(len(p_k))))
    order = np.argsort([-p.support for p in planes], kind="stable")
    rank = np.empty(len(planes), np.int64)
    rank[order] = np.arange(len(planes))
    lab = np.where(labels >= 0, plane_of_cluster[np.maximum(labels, 0)], -1) if len(n_l) else np.full(len(labels), -1)
    lab = np.where(lab >= 0, rank[np.maximum(lab, 0)], -1) if len(planes) else np.full(len(labels), -1)
    return NeuralDetection([planes[i] for i in order], to_world(pts_np[surface]).astype(np.float32),
                           (n_np[surface] @ R).astype(np.float32), w_np[surface].astype(np.float32),
                           lab[surface].astype(np.int64))
