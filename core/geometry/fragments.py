"""The fragment bounding volume (FBV): an axis-aligned world box on the global voxel grid.

The global grid is aligned at the world origin: voxel ``c`` (int64 (3,)) is the grid
point ``c * voxel_size_m`` in world metres. A fragment's box bounds the view frusta of
its keyframes from the camera centre out to the depth range, and is snapped outwards
to whole voxels. Bounds are inclusive voxel indices ``lo <= c <= hi``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class FragmentBounds:
    """An axis-aligned box of voxels ``lo <= c <= hi`` (inclusive, int64) on the global grid."""

    lo: np.ndarray
    hi: np.ndarray
    voxel_size_m: float

    @property
    def shape(self) -> tuple[int, int, int]:
        """Voxels along x, y, z."""
        s = self.hi - self.lo + 1
        return int(s[0]), int(s[1]), int(s[2])

    @property
    def n_voxels(self) -> int:
        sx, sy, sz = self.shape
        return sx * sy * sz

    @property
    def min_m(self) -> np.ndarray:
        """World position of the lowest corner grid point, metres."""
        return self.lo.astype(np.float64) * self.voxel_size_m

    @property
    def max_m(self) -> np.ndarray:
        """World position of the highest corner grid point, metres."""
        return self.hi.astype(np.float64) * self.voxel_size_m

    def contains(self, coords: np.ndarray) -> np.ndarray:
        """(M,) bool: which voxel coords (M, 3) int lie inside the box."""
        c = np.asarray(coords).reshape(-1, 3)
        return np.all((c >= self.lo) & (c <= self.hi), axis=1)

    def to_dict(self) -> dict:
        return {"lo": self.lo.tolist(), "hi": self.hi.tolist(), "voxel_size_m": self.voxel_size_m}


def frustum_points_world(pose_c2w: np.ndarray, K: np.ndarray, width: int, height: int,
                         max_depth_m: float) -> np.ndarray:
    """(5, 3) world points spanning a camera's view frustum: its centre and the four image
    corners at z = ``max_depth_m`` (metres, OpenCV camera axes, K in pixels)."""
    K = np.asarray(K, dtype=np.float64)
    pose = np.asarray(pose_c2w, dtype=np.float64)
    corners_px = np.array([[0, 0], [width, 0], [0, height], [width, height]], dtype=np.float64)
    rays = np.stack([(corners_px[:, 0] - K[0, 2]) / K[0, 0],
                     (corners_px[:, 1] - K[1, 2]) / K[1, 1],
                     np.ones(4)], axis=1)
    far_cam = rays * max_depth_m
    pts_cam = np.vstack([np.zeros((1, 3)), far_cam])
    return pts_cam @ pose[:3, :3].T + pose[:3, 3]


def bounds_of_points(points_m: np.ndarray, voxel_size_m: float) -> FragmentBounds:
    """The smallest grid box (snapped outwards) containing the world points (N, 3) metres."""
    p = np.asarray(points_m, dtype=np.float64).reshape(-1, 3)
    if len(p) == 0 or not np.isfinite(p).all():
        raise ValueError("bounds need at least one finite point")
    lo = np.floor(p.min(axis=0) / voxel_size_m).astype(np.int64)
    hi = np.ceil(p.max(axis=0) / voxel_size_m).astype(np.int64)
    return FragmentBounds(lo=lo, hi=hi, voxel_size_m=float(voxel_size_m))


def fragment_bounds(poses_c2w: np.ndarray, Ks: list[np.ndarray] | np.ndarray, sizes_wh: list[tuple[int, int]],
                    max_depth_m: float, voxel_size_m: float) -> FragmentBounds:
    """The FBV of a fragment: the grid box bounding all keyframes' frusta up to ``max_depth_m``.

    poses_c2w: (N, 4, 4) camera-to-world; Ks: N 3x3 intrinsics; sizes_wh: N (width, height)
    in pixels of the images the Ks belong to.
    """
    poses = np.asarray(poses_c2w, dtype=np.float64).reshape(-1, 4, 4)
    if len(poses) == 0:
        raise ValueError("a fragment needs at least one keyframe")
    pts = [frustum_points_world(p, K, w, h, max_depth_m) for p, K, (w, h) in zip(poses, Ks, sizes_wh)]
    return bounds_of_points(np.vstack(pts), voxel_size_m)
