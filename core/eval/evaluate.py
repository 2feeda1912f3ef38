"""One evaluation from paths: load, sample, crop the GT to what was observed, score.

This is what ``planarrecon eval`` runs, usable from other code (a benchmark, the
add-on) too. The GT samples and their observed mask depend only on the GT files
and the sampling / visibility settings, so they are kept in a small in-process
cache (nothing is written next to the GT, whose folder may be read-only).
"""

from __future__ import annotations

import time
from collections import OrderedDict
from pathlib import Path

import numpy as np

from ..errors import InputError
from .loading import LabelledMesh, load_ground_truth, load_prediction
from .metrics import (
    DEFAULT_DENSITY_PER_M2,
    DEFAULT_MAX_DIST_M,
    DEFAULT_THRESHOLD_M,
    DEFAULT_TOP_K,
    DEFAULT_VOXEL_M,
    evaluate_samples,
    evaluation_settings,
    plane_areas,
    sample_surface,
)
from .corners import corner_gaps
from .polygons import large_plane_report, polygon_stats
from .visibility import find_visibility_frames, frame_indices, observed_mask

CACHE_ENTRIES = 4
_gt_sample_cache: OrderedDict[tuple, tuple[np.ndarray, np.ndarray, dict[int, float]]] = OrderedDict()
_observed_cache: OrderedDict[tuple, np.ndarray] = OrderedDict()


def clear_cache() -> None:
    """Forget every cached GT sample set and observed mask."""
    _gt_sample_cache.clear()
    _observed_cache.clear()


def _remember(cache: OrderedDict, key: tuple, value) -> None:
    cache[key] = value
    cache.move_to_end(key)
    while len(cache) > CACHE_ENTRIES:
        cache.popitem(last=False)


def _file_key(path: Path) -> tuple:
    st = path.stat()
    return (str(path.resolve()), st.st_size, st.st_mtime_ns)


def sample_ground_truth(
    gt: LabelledMesh, density_per_m2: float, voxel_m: float, seed: int
) -> tuple[tuple | None, np.ndarray, np.ndarray, dict[int, float]]:
    """(cache key, points (N, 3) metres, labels (N,), plane areas m^2) of the planar GT mesh.

    Cached in-process by the mesh file (path, size, modification time) and the
    settings; the key is None (no caching) for a mesh that has no file.
    """
    key = None if gt.path is None else (_file_key(Path(gt.path)), float(density_per_m2), float(voxel_m), int(seed))
    if key is not None and key in _gt_sample_cache:
        _gt_sample_cache.move_to_end(key)
        points, labels, areas = _gt_sample_cache[key]
        return key, points, labels, areas
    points, labels = sample_surface(gt.vertices, gt.faces, gt.face_labels, density_per_m2, voxel_m, seed)
    areas = plane_areas(gt.vertices, gt.faces, gt.face_labels)
    points.setflags(write=False)  # shared through the cache
    labels.setflags(write=False)
    if key is not None:
        _remember(_gt_sample_cache, key, (points, labels, areas))
    return key, points, labels, areas


def evaluate_paths(
    pred_path: str | Path,
    gt_path: str | Path,
    *,
    observed_gt: bool = True,
    frame_stride: int = 1,
    max_depth_m: float | None = None,
    density_per_m2: float = DEFAULT_DENSITY_PER_M2,
    voxel_m: float = DEFAULT_VOXEL_M,
    threshold_m: float = DEFAULT_THRESHOLD_M,
    top_k: int = DEFAULT_TOP_K,
    max_dist_m: float = DEFAULT_MAX_DIST_M,
    seed: int = 0,
) -> dict:
    """Score the prediction at ``pred_path`` against the GT at ``gt_path`` (see ``loading``).

    With ``observed_gt`` (the default) and a GT scene that has gt/instance/ masks,
    poses and intrinsics, the GT is cropped to the points observed in every
    ``frame_stride``-th frame within ``max_depth_m`` (None = no limit); see
    ``metrics`` for which metrics use the crop. Otherwise the full GT is used.
    The result (JSON-serialisable) is ``evaluate_samples``'s plus ``settings``,
    ``pred_path``, ``gt_path``, ``gt_set_description`` (e.g. "observed GT (100
    frames)") and ``visibility`` (frames, observed points, seconds, cache use; or
    why the full GT was used).
    """
    gt = load_ground_truth(gt_path)
    pred = load_prediction(pred_path)
    gt_key, gt_points, gt_labels, areas = sample_ground_truth(gt, density_per_m2, voxel_m, seed)
    pred_points, pred_labels = sample_surface(
        pred.vertices, pred.faces, pred.face_labels, density_per_m2, voxel_m, seed
    )

    observed = None
    if not observed_gt:
        visibility = {"used": False, "reason": "full GT requested"}
        description = "full GT (--full-gt)"
    else:
        frames, reason = find_visibility_frames(gt.path)
        if frames is None:
            visibility = {"used": False, "reason": reason}
            description = f"full GT ({reason})"
        else:
            n_used = len(frame_indices(len(frames), frame_stride))
            key = None if gt_key is None else (gt_key, frames.signature(), int(frame_stride), max_depth_m)
            t0 = time.perf_counter()
            cached = key is not None and key in _observed_cache
            if cached:
                _observed_cache.move_to_end(key)
                observed = _observed_cache[key]
            else:
                observed = observed_mask(gt_points, gt_labels, frames, frame_stride, max_depth_m)
                observed.setflags(write=False)
                if key is not None:
                    _remember(_observed_cache, key, observed)
            seconds = time.perf_counter() - t0
            if not observed.any():
                raise InputError(
                    f"no GT surface point is observed in any of the {n_used} frames (do the poses and "
                    "intrinsics match the GT mesh?); use --full-gt to evaluate against the whole GT",
                    frames.mask_paths[0].parent,
                )
            visibility = {
                "used": True,
                "frames": n_used,
                "frames_available": len(frames),
                "frame_stride": int(frame_stride),
                "max_depth_m": None if max_depth_m is None else float(max_depth_m),
                "observed_points": int(observed.sum()),
                "gt_points_full": int(len(observed)),
                "skipped_invalid_pose": len(frames.skipped_invalid_pose),
                "masks_without_pose": len(frames.masks_without_pose),
                "seconds": round(seconds, 3),
                "cached": bool(cached),
            }
            description = f"observed GT ({n_used} frames)"

    result = evaluate_samples(
        pred_points, pred_labels, gt_points, gt_labels, areas, threshold_m, top_k, max_dist_m, gt_observed=observed
    )
    result["large_planes"] = _large_planes(pred, pred_points, pred_labels, gt_points, gt_labels, areas, observed,
                                           threshold_m)
    result["corner_gaps"] = corner_gaps(pred.vertices, pred.faces, pred.face_labels)
    result["settings"] = evaluation_settings(density_per_m2, voxel_m, threshold_m, top_k, max_dist_m, seed)
    result["pred_path"] = None if pred.path is None else str(pred.path)
    result["gt_path"] = str(gt.path)
    result["gt_set_description"] = description
    result["visibility"] = visibility
    return result


def observed_plane_areas(gt_labels: np.ndarray, areas_m2: dict[int, float], observed: np.ndarray | None) -> dict[int, float]:
    """Each GT plane's area (m^2) times the observed share of its samples (the full area without a mask)."""
    if observed is None:
        return dict(areas_m2)
    ids, n_full = np.unique(gt_labels, return_counts=True)
    n_obs = np.bincount(np.searchsorted(ids, gt_labels[observed]), minlength=len(ids))
    return {int(k): float(areas_m2.get(int(k), 0.0)) * float(a) / float(b) for k, a, b in zip(ids, n_obs, n_full) if a}


def _large_planes(pred: LabelledMesh, pred_points, pred_labels, gt_points, gt_labels, areas, observed, threshold_m):
    """``polygons.large_plane_report`` on the observed GT (or the full GT without a mask)."""
    points, labels = (gt_points, gt_labels) if observed is None else (gt_points[observed], gt_labels[observed])
    return large_plane_report(points, labels, observed_plane_areas(gt_labels, areas, observed), pred_points,
                              pred_labels, polygon_stats(pred.vertices, pred.faces, pred.face_labels),
                              threshold_m=threshold_m)
