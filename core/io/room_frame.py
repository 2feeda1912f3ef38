"""The room frame of a capture whose world means nothing (an SfM model: COLMAP, a transforms.json made
from one): once upright (``upright.py``) and metric (``metric_scale.py``), turn it about z so that the
room's walls run along x and y and the first camera looks along +y (the nearest of the four wall
directions), and move the origin to the floor below the first camera.

Every import of the same photos then lands in the same world (a COLMAP model and the transforms.json
made from it give the same poses), walls are aligned with the voxel grid of the fragment volumes,
and in Blender the room stands on the ground plane with its walls on the grid.

The wall direction comes from the photos' horizontal line segments (core/geometry/mvs_lines.py, as the
mvs backend's room direction): the sparse points of an SfM model sit mostly on textured furniture and
curtains, not on white walls. Photos whose lines show no clear direction: the first camera alone fixes
the turn (it looks exactly along +y). The floor is a low percentile of the sparse points' height.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

from .metric_scale import FLOOR_PERCENTILE

#: photos (spread evenly over the capture) whose line segments give the wall direction
WALL_DIRECTION_FRAMES = 16


def room_frame(points_w: np.ndarray | None, first_pose_c2w: np.ndarray,
               wall_yaw_deg: float | None) -> tuple[np.ndarray, dict]:
    """The 4x4 rigid transform (turn about z, then shift) of an upright metric world into the room frame.

    points_w: (N, 3) sparse scene points in that world (metres) or None; first_pose_c2w: the first
    kept camera (4x4, OpenCV axes); wall_yaw_deg: the azimuth of a wall normal in that world (degrees,
    any multiple of 90 apart is the same) or None. Returns (transform, JSON-serialisable info)."""
    pose = np.asarray(first_pose_c2w, dtype=np.float64)
    view = pose[:3, 2]
    view_azimuth = math.atan2(view[1], view[0])
    if wall_yaw_deg is None:
        turn = math.pi / 2 - view_azimuth                       # the first camera looks along +y
    else:
        turn = -math.radians(wall_yaw_deg)                      # walls along x and y ...
        quarter = round((math.pi / 2 - (view_azimuth + turn)) / (math.pi / 2))
        turn += quarter * math.pi / 2                           # ... and the first camera nearest +y
    R = Rotation.from_euler("z", turn).as_matrix()
    centre = R @ pose[:3, 3]
    floor_z = None
    if points_w is not None:
        pts = np.asarray(points_w, dtype=np.float64).reshape(-1, 3)
        pts = pts[np.isfinite(pts).all(axis=1)]
        if len(pts):
            z = float(np.percentile(pts[:, 2], FLOOR_PERCENTILE))
            floor_z = z if z < pose[2, 3] else None
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = [-centre[0], -centre[1], -(floor_z if floor_z is not None else 0.0)]
    info = {"wall_yaw_deg": wall_yaw_deg, "walls_aligned": wall_yaw_deg is not None,
            "turn_deg": math.degrees(turn), "floor_z_m": floor_z,
            "origin": "floor below the first camera" if floor_z is not None
            else "below the first camera at its own height (no floor in the points)"}
    return T, info
