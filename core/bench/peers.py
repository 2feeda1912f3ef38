"""Peer plane detectors for the benchmark (Open3D), run on the same fused geometry as ours.

open3d-cpu is a benchmark-only dependency; it is imported inside the functions.
Each peer returns planes as ``core.planes.Plane`` records so that meshing and
evaluation are identical for every row of the benchmark table.
"""

from __future__ import annotations

import time

import numpy as np

from ..errors import PlanarReconError
from ..planes import Plane


def _open3d():
    try:
        import open3d as o3d  # noqa: PLC0415
    except ImportError as exc:  # pragma: no cover - depends on the machine
        raise PlanarReconError(
            f"the Open3D peers need open3d-cpu (pip install 'open3d-cpu==0.20.0'; on Debian also "
            f"apt-get install libusb-1.0-0): {exc}") from exc
    return o3d


def _plane_from_inliers(plane_id: int, pts: np.ndarray) -> Plane:
    """Least-squares plane through the inliers; support points projected onto it."""
    c = pts.mean(axis=0)
    _, _, vt = np.linalg.svd(pts - c, full_matrices=False)
    n = vt[2] / np.linalg.norm(vt[2])
    d = -float(n @ c)
    proj = pts - ((pts @ n + d)[:, None]) * n
    return Plane(id=plane_id, normal=n, offset=d, points=proj.astype(np.float32), support=float(len(pts)))


def sequential_ransac(points: np.ndarray, normals: np.ndarray, *, distance_m: float = 0.25,
                      angle_deg: float = 30.0, min_inliers: int = 200, max_planes: int = 100,
                      iterations: int = 1000, seed: int = 0) -> tuple[list[Plane], float]:
    """PlanarRecon's Seq-RANSAC baseline: repeated Open3D ``segment_plane``.

    Inliers must lie within ``distance_m`` of the plane and have normals within
    ``angle_deg`` of it; stops when a plane has fewer than ``min_inliers``.
    Returns (planes, seconds).
    """
    o3d = _open3d()
    o3d.utility.random.seed(seed)
    remaining = np.arange(len(points))
    cos_thr = np.cos(np.radians(angle_deg))
    planes: list[Plane] = []
    t0 = time.perf_counter()
    while len(remaining) >= min_inliers and len(planes) < max_planes:
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points[remaining].astype(np.float64)))
        model, inl = pcd.segment_plane(distance_threshold=distance_m, ransac_n=3, num_iterations=iterations)
        n = np.asarray(model[:3], float)
        n /= np.linalg.norm(n)
        inl = np.asarray(inl, dtype=np.int64)
        inl = inl[np.abs(normals[remaining[inl]] @ n) >= cos_thr]
        if len(inl) < min_inliers:
            break
        planes.append(_plane_from_inliers(len(planes) + 1, points[remaining[inl]]))
        remaining = np.delete(remaining, inl)
    return planes, time.perf_counter() - t0


def planar_patches(points: np.ndarray, normals: np.ndarray, *, min_points: int = 200) -> tuple[list[Plane], float]:
    """Open3D ``detect_planar_patches`` (Araujo & Oliveira 2020) with its defaults.

    Patches come back as oriented boxes; a point belongs to the first box that
    contains it. Returns (planes, seconds).
    """
    o3d = _open3d()
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
    pcd.normals = o3d.utility.Vector3dVector(normals.astype(np.float64))
    t0 = time.perf_counter()
    boxes = pcd.detect_planar_patches(min_num_points=min_points)
    taken = np.zeros(len(points), bool)
    planes: list[Plane] = []
    for box in boxes:
        idx = np.asarray(box.get_point_indices_within_bounding_box(pcd.points), dtype=np.int64)
        idx = idx[~taken[idx]] if len(idx) else idx
        if len(idx) < 3:
            continue
        taken[idx] = True
        planes.append(_plane_from_inliers(len(planes) + 1, points[idx]))
    return planes, time.perf_counter() - t0
