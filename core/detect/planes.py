"""Fragment plane detection: cluster a fragment's surface points into plane instances.

Input: the surface points of one fragment volume (world metres, about one per surface voxel), their
(noisy) unit normals and confidence weights. Method, vectorised over points:

1. one point per voxel (means), PCA normals and surface variation over a k-NN ball;
2. seeds: connected components of the voxel adjacency graph (the 26-neighbourhood, widened to
   bridge one-voxel holes) restricted to flat points whose neighbours agree in normal and tangent
   plane;
3. rounds of: robust plane refit of every region at once (Huber, trimmed); splitting of regions
   that are not one plane (oriented-point RANSAC keeps the dominant plane, the rest is freed);
   merging of adjacent coplanar regions (when their union is still one plane); growth and
   competition of labels to adjacent points that fit a region's plane (distance and normal
   tests); splitting of disconnected parts; new seeds among free points;
4. filters: size (voxels, area), RMS residual, normal spread and curvature (how fast the point
   normals turn across the region: curved clutter such as spheres and cylinders is rejected, also
   when it was cut into narrow near-planar strips);
5. absorption: free points next to an accepted plane join it when they lie near it and the PCA
   normal of a wider neighbourhood agrees: far surfaces seen with noisy depth are rough at the
   voxel scale (their fine normals scatter by 20-40 degrees) but still flat at 15 cm;
6. a coarse pass: steps 1-4 again over the points no plane took, with only the PCA normals of that
   wider neighbourhood (looser seed variation and RMS limits), for such surfaces with no clean
   plane next to them (a window pane behind its reveals).

Every point belongs to at most one plane; separated coplanar surfaces stay separate planes because
labels only travel between adjacent voxels.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ..config import DetectConfig
from ..errors import InputError
from .normals import knn_neighbourhoods, pca_normals, pca_normals_at, voxel_downsample
from .refit import fit_label_planes_robust, planarity
from .region_growing import (absorb, adjacency_pairs, compact, components, grow, merge_coplanar,
                             neighbour_table, split_disconnected, split_nonplanar, strict_edges)


@dataclass
class FragmentPlane:
    """One plane detected in one fragment: ``normal . x + offset = 0``.

    normal:  (3,) float64 unit normal, on the observed (free-space) side of the surface.
    offset:  metres.
    points:  (N, 3) float32 world points of the plane (inliers, not projected).
    support: number of voxels of the plane.
    inferred: (N,) bool or None: the points placed on the plane along rays that measured no depth
             (core.detect.far_walls) rather than measured; None: every point was measured.
    """

    normal: np.ndarray
    offset: float
    points: np.ndarray
    support: int
    inferred: np.ndarray | None = None


def _check_inputs(points: np.ndarray, normals: np.ndarray, weights: np.ndarray, voxel_size_m: float):
    points = np.asarray(points)
    normals = np.asarray(normals)
    weights = np.asarray(weights)
    if points.ndim != 2 or points.shape[1] != 3:
        raise InputError(f"surface points must have shape (N, 3), got {points.shape}")
    if normals.shape != points.shape:
        raise InputError(f"normals must have the shape of the points {points.shape}, got {normals.shape}")
    if weights.shape != (len(points),):
        raise InputError(f"weights must have shape ({len(points)},), got {weights.shape}")
    if not (np.isfinite(voxel_size_m) and voxel_size_m > 0):
        raise InputError(f"voxel size must be a positive number of metres, got {voxel_size_m}")
    return points, normals, weights


def detect_fragment_planes(points: np.ndarray, normals: np.ndarray, weights: np.ndarray,
                           voxel_size_m: float, config: DetectConfig) -> list[FragmentPlane]:
    """Plane instances of one fragment, largest first.

    points (N, 3) float32 world metres; normals (N, 3) float32 unit (may be noisy or zero);
    weights (N,) float32 confidence (>= 0); voxel_size_m the volume's voxel size in metres.
    """
    points, normals, weights = _check_inputs(points, normals, weights, voxel_size_m)
    finite = np.isfinite(points).all(1) & np.isfinite(weights) & (weights > 0)
    nrm = np.where(np.isfinite(normals), normals, 0.0).astype(np.float64)
    idx_in = np.flatnonzero(finite)
    if len(idx_in) < max(3, config.min_voxels):
        return []
    p_world = points[idx_in].astype(np.float64)
    vc = voxel_downsample(p_world, nrm[idx_in], weights[idx_in].astype(np.float64), voxel_size_m)
    origin = vc.points.mean(0)
    x = vc.points - origin
    m = len(x)

    vs = float(voxel_size_m)
    nbr_idx, nbr_dist = knn_neighbourhoods(x, config.normal_neighbours, config.normal_radius_voxels * vs)
    pca_n, variation = pca_normals(x, nbr_idx, vc.normals)
    has_n = np.linalg.norm(vc.normals, axis=1) > 0.5
    in_n = np.where(has_n[:, None], vc.normals, pca_n) if config.trust_input_normals else pca_n
    r_adj = config.adjacency_radius_voxels * vs
    nbr_ok = (nbr_idx >= 0) & (nbr_dist <= r_adj)
    pi, pj = adjacency_pairs(nbr_idx, nbr_dist, r_adj)
    table = neighbour_table(nbr_idx, nbr_ok)
    flat = variation < config.seed_max_variation
    seed_edges = strict_edges(pi, pj, x, pca_n, flat, np.cos(np.radians(config.seed_angle_deg)),
                              config.seed_distance_m)
    w = vc.weights / max(float(vc.weights.mean()), 1e-12)
    cos_normal = np.cos(np.radians(config.normal_threshold_deg))
    cos_merge = np.cos(np.radians(config.merge_angle_deg))
    dist_thr = config.distance_threshold_m
    min_seed = max(3, config.min_seed_voxels)
    rng = np.random.default_rng(0)      # RANSAC splits: deterministic results for the same input

    def refit(lab: np.ndarray):
        n_lab = int(lab.max()) + 1 if (lab >= 0).any() else 0
        return fit_label_planes_robust(x, lab, w, n_lab, in_n, config.huber_scale_m, dist_thr)

    labels = components(m, pi, pj, seed_edges, flat, min_seed)
    for _ in range(max(1, config.refine_iterations)):
        if not (labels >= 0).any():
            break
        fit = refit(labels)
        split = split_nonplanar(labels, x, pca_n, in_n, flat, fit, config.split_distance_m, cos_normal,
                                config.split_min_inlier_fraction, min_seed, rng)
        if not np.array_equal(split, labels):
            labels = split
            fit = refit(labels)
        merged = merge_coplanar(labels, pi, pj, x, fit, cos_merge, config.merge_distance_m, min_contact=2)
        if not np.array_equal(merged, labels):
            labels = merged
            fit = refit(labels)
        plane_ok = fit.weight > 0
        labels = grow(labels, nbr_idx, nbr_ok, x, pca_n, in_n, flat, fit, plane_ok, dist_thr, cos_normal,
                      own_bonus_m=0.1 * config.huber_scale_m, steps=config.grow_steps, table=table)
        labels = split_disconnected(labels, pi, pj, min_seed)
        free = labels < 0
        fresh = components(m, pi, pj, seed_edges, flat & free, min_seed)
        if (fresh >= 0).any():
            n_lab = int(labels.max()) + 1 if (labels >= 0).any() else 0
            labels = np.where(fresh >= 0, fresh + n_lab, labels)
        labels = compact(labels)
    planes: list[FragmentPlane] = []
    accepted = np.zeros(0, bool)
    if (labels >= 0).any():
        fit = refit(labels)
        merged = merge_coplanar(labels, pi, pj, x, fit, cos_merge, config.merge_distance_m, min_contact=2)
        if not np.array_equal(merged, labels):
            labels = merged
            fit = refit(labels)
        accepted = _accepted(labels, fit, x, pca_n, flat, config, vs)
        if config.absorb_steps > 0 and accepted.any():
            # 5. absorption: rough surface (far, noisy depth) next to an accepted plane, whose fine normals
            # scatter too much to grow into, joins it by its wider-neighbourhood normal
            free = np.flatnonzero(labels < 0)
            coarse = in_n.copy()
            coarse[free] = pca_normals_at(x, free, config.absorb_normal_neighbours,
                                          config.absorb_normal_radius_voxels * vs, in_n[free])
            labels = absorb(labels, accepted, nbr_idx, nbr_ok, x, coarse, labels < 0, fit, dist_thr, cos_normal,
                            config.absorb_steps)
        planes = _collect(labels, accepted, fit, origin, vc, p_world, config)
    if config.coarse_pass and config.trust_input_normals:
        # 6. a second pass at a coarser scale over the points no plane took: far surfaces seen only
        # with noisy depth (a window pane behind its reveal) have no flat seed at the voxel scale
        # (also when the first pass found nothing: a fragment that saw only far, rough surfaces)
        taken = np.zeros(len(points), bool)
        point_label = labels[vc.inverse]
        if len(accepted):
            taken[idx_in] = (point_label >= 0) & accepted[np.maximum(point_label, 0)]
        rest = finite & ~taken
        if rest.sum() >= config.min_voxels:
            coarse_cfg = replace(config, coarse_pass=False, trust_input_normals=False,
                                 normal_neighbours=config.absorb_normal_neighbours,
                                 normal_radius_voxels=config.absorb_normal_radius_voxels,
                                 seed_max_variation=config.coarse_seed_max_variation,
                                 seed_distance_m=config.coarse_seed_distance_m,
                                 max_rms_m=config.coarse_max_rms_m, absorb_steps=0)
            more = detect_fragment_planes(points[rest], normals[rest], weights[rest], voxel_size_m, coarse_cfg)
            planes = sorted(planes + more, key=lambda fp: -fp.support)
    return planes


def _accepted(labels, fit, x, pca_n, flat, config: DetectConfig, vs: float) -> np.ndarray:
    """(L,) bool: the regions that pass the filters (size, area, RMS, curvature, normal spread)."""
    n_lab = int(labels.max()) + 1 if (labels >= 0).any() else 0
    ok = np.zeros(n_lab, bool)
    vox_order = np.argsort(labels, kind="stable")
    vox_starts = np.searchsorted(labels[vox_order], np.arange(n_lab + 1))
    cos_spread = np.cos(np.radians(config.max_normal_spread_deg))
    for lab in range(n_lab):
        members = vox_order[vox_starts[lab]:vox_starts[lab + 1]]
        if len(members) < config.min_voxels:
            continue
        n = fit.normals[lab]
        stats = planarity(x[members], pca_n[members], flat[members], n, float(fit.offsets[lab]), vs)
        ok[lab] = (stats.area_m2 >= config.min_area_m2 and stats.rms_m <= config.max_rms_m
                   and stats.curvature_per_m <= config.max_curvature_per_m
                   and np.median(np.abs(pca_n[members] @ n)) >= cos_spread)
    return ok


def _collect(labels, accepted, fit, origin, vc, p_world, config: DetectConfig) -> list[FragmentPlane]:
    """The accepted regions as FragmentPlanes (world frame, original input points)."""
    point_label = labels[vc.inverse]
    order = np.argsort(point_label, kind="stable")
    sorted_lab = point_label[order]
    starts = np.searchsorted(sorted_lab, np.arange(len(accepted) + 1))
    support = np.bincount(labels[labels >= 0], minlength=len(accepted))
    out: list[FragmentPlane] = []
    for lab in np.flatnonzero(accepted):
        n = fit.normals[lab]
        d = float(fit.offsets[lab])
        pts_idx = order[starts[lab]:starts[lab + 1]]
        pts = p_world[pts_idx]
        # the input points of the plane's voxels that are inliers of the plane
        res = (pts - origin) @ n + d
        pts = pts[np.abs(res) < config.distance_threshold_m]
        out.append(FragmentPlane(normal=n.astype(np.float64).copy(), offset=d - float(n @ origin),
                                 points=pts.astype(np.float32), support=int(support[lab])))
    out.sort(key=lambda fp: -fp.support)
    return out
