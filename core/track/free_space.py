"""Support that no depth measured, overruled by the depth maps that later see through it.

The far-wall search (core.detect.far_walls) gives a wall beyond the depth sensor's reach the rays
without depth that meet it as support, and extends the floor and ceiling the same way. Where the
wall has a window recess or a doorway, those rays went into it, and the inferred support covers the
opening. Once the cameras come within reach, the depth maps measure the surface behind the opening:
a depth clearly beyond the inferred point along the same ray. ``seen_through`` finds those points;
``PlaneMap.drop_seen_through`` removes them from the map's support.

Units: metres; poses camera-to-world with OpenCV camera axes; depth maps hold z-depth (0 = none);
pixel (row i, column j) has its centre at (j + 0.5, i + 0.5).
"""

from __future__ import annotations

import numpy as np


def seen_through(points_m: np.ndarray, depths_m: list[np.ndarray], Ks: list[np.ndarray],
                 poses_c2w: list[np.ndarray], margin_m: float, rel_tol: float, min_views: int) -> np.ndarray:
    """(N,) bool: the world points that at least ``min_views`` depth maps see through, in more views
    than see them on a surface.

    A view sees through a point when its measured depth at the point's pixel lies beyond the point's
    z-depth z by more than margin_m + rel_tol * z, and sees it on a surface when the two agree within
    that. A view where something nearer stands in front of the point, with no depth there, or with the
    point outside the image or behind the camera, says nothing."""
    pts = np.asarray(points_m, np.float64).reshape(-1, 3)
    through = np.zeros(len(pts), np.int32)
    on_surface = np.zeros(len(pts), np.int32)
    for depth, K, T in zip(depths_m, Ks, poses_c2w):
        T = np.asarray(T, np.float64)
        cam = (pts - T[:3, 3]) @ T[:3, :3]                  # world -> camera: R^T (x - t)
        z = cam[:, 2]
        front = z > 0.1
        with np.errstate(divide="ignore", invalid="ignore"):
            col = np.floor(K[0, 0] * cam[:, 0] / z + K[0, 2]).astype(np.int64, copy=False)
            row = np.floor(K[1, 1] * cam[:, 1] / z + K[1, 2]).astype(np.int64, copy=False)
        h, w = depth.shape
        inside = front & (col >= 0) & (col < w) & (row >= 0) & (row < h)
        measured = np.zeros(len(pts))
        measured[inside] = np.nan_to_num(np.asarray(depth)[row[inside], col[inside]])
        has = measured > 0
        tol = margin_m + rel_tol * z
        through += (has & (measured > z + tol)).astype(np.int32)
        on_surface += (has & (np.abs(measured - z) <= tol)).astype(np.int32)
    return (through >= min_views) & (through > on_surface)
