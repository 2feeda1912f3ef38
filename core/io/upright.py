"""Up-axis estimation: the rotation that brings an input world into the engine's z-up world.

Cameras are OpenCV (x right, y down, z forward); poses are 4x4 camera-to-world. People hold
cameras upright (roll near 0), so each camera's x axis is horizontal whatever its pitch: the
up direction is the direction most perpendicular to all camera x axes. When the x axes barely
vary (the camera never turned), that direction is not determined and the mean image-up
direction (-y of the camera) is used instead, restricted to the plane perpendicular to x.
Given points or normals of the scene, the estimate is then refined by the dominant horizontal
planes (floor, ceiling, table tops): the cluster of normals nearest the camera-based up.

Only a rotation is ever applied (no translation, no scale): world_from_input = [[R, 0], [0, 1]].
"""

from __future__ import annotations

import math

import numpy as np

_Z = np.array([0.0, 0.0, 1.0])


def _unit(v: np.ndarray, axis: int = -1) -> np.ndarray:
    norm = np.linalg.norm(v, axis=axis, keepdims=True)
    return v / np.where(norm > 0, norm, 1.0)


def angle_between_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Angle between two 3-vectors in degrees (0..180)."""
    a = _unit(np.asarray(a, dtype=np.float64))
    b = _unit(np.asarray(b, dtype=np.float64))
    return math.degrees(math.atan2(np.linalg.norm(np.cross(a, b)), float(a @ b)))


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The minimal 3x3 rotation R with R @ unit(a) = unit(b) (rotation about unit(a x b)).

    Antiparallel vectors: a half turn about the axis perpendicular to ``a`` that lies closest to
    the world axis ``a`` is least aligned with."""
    a = _unit(np.asarray(a, dtype=np.float64).reshape(3))
    b = _unit(np.asarray(b, dtype=np.float64).reshape(3))
    cross = np.cross(a, b)
    sin_angle = float(np.linalg.norm(cross))
    cos_angle = float(a @ b)
    if sin_angle < 1e-12:
        if cos_angle > 0:
            return np.eye(3)
        helper = np.eye(3)[int(np.argmin(np.abs(a)))]
        axis = _unit(np.cross(a, helper))
        return 2.0 * np.outer(axis, axis) - np.eye(3)
    axis = cross / sin_angle
    angle = math.atan2(sin_angle, cos_angle)
    k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return np.eye(3) + math.sin(angle) * k + (1.0 - math.cos(angle)) * (k @ k)


def _valid_rotations(poses_c2w: np.ndarray) -> np.ndarray:
    poses = np.asarray(poses_c2w, dtype=np.float64).reshape(-1, 4, 4)
    finite = np.isfinite(poses).all(axis=(1, 2))
    return poses[finite, :3, :3]


def estimate_up_from_cameras(poses_c2w: np.ndarray, *, max_roll_deg: float = 15.0) -> tuple[np.ndarray, dict]:
    """Estimate the world's up direction (unit 3-vector, input world) from upright-held cameras.

    poses_c2w: (N, 4, 4) camera-to-world, OpenCV camera axes; non-finite poses are ignored.
    Frames whose roll relative to the estimate exceeds ``max_roll_deg`` are dropped and the
    estimate recomputed (a few rounds). Returns (up, info); info is JSON-serialisable.
    """
    rotations = _valid_rotations(poses_c2w)
    n_total = int(rotations.shape[0])
    if n_total == 0:
        return _Z.copy(), {"method": "none", "reason": "no finite poses", "frames_total": 0, "frames_used": 0}
    x_axes = _unit(rotations[:, :, 0])
    image_up = _unit(-rotations[:, :, 1])
    forward = _unit(rotations[:, :, 2])

    use = np.ones(n_total, dtype=bool)
    min_spread = math.sin(math.radians(5.0)) ** 2
    for _ in range(4):
        xs = x_axes[use]
        scatter = xs.T @ xs / len(xs)
        evals, evecs = np.linalg.eigh(scatter)  # ascending
        mean_up = image_up[use].mean(axis=0)
        if evals[1] >= max(10.0 * evals[0], min_spread):
            method = "camera_x_horizontal"
            up = evecs[:, 0].copy()
        else:
            # x axes nearly constant: up lies in the plane perpendicular to them; take the mean
            # image-up direction in that plane (biased by the cameras' mean pitch)
            method = "camera_image_up"
            dominant_x = evecs[:, 2]
            up = mean_up - (mean_up @ dominant_x) * dominant_x
            if np.linalg.norm(up) < 1e-6:
                up = evecs[:, 0].copy()
        up = _unit(up)
        side = float(mean_up @ up)
        if abs(side) < 0.1:  # cameras looking straight down or up: assume they look down
            side = -float(forward[use].mean(axis=0) @ up)
        if side < 0:
            up = -up
        roll_deg = np.degrees(np.arcsin(np.clip(np.abs(x_axes @ up), 0.0, 1.0)))
        new_use = roll_deg <= max_roll_deg
        if new_use.sum() < max(1, 0.5 * n_total) or np.array_equal(new_use, use):
            break
        use = new_use

    pitch_deg = np.degrees(np.arcsin(np.clip(forward[use] @ up, -1.0, 1.0)))
    info = {
        "method": method,
        "frames_total": n_total,
        "frames_used": int(use.sum()),
        "roll_median_deg": float(np.median(roll_deg[use])),
        "roll_max_deg": float(roll_deg[use].max()),
        "pitch_median_deg": float(np.median(pitch_deg)),
        # spread of the camera x axes across the horizontal plane (0 = the camera never turned)
        "x_axis_spread": float(math.sqrt(max(evals[1], 0.0))),
        "up_from_cameras": [float(v) for v in up],
    }
    return up, info


def estimate_normals(
    points: np.ndarray, *, k: int = 16, max_points: int = 20000, planarity: float = 0.05, seed: int = 0
) -> np.ndarray:
    """Unit normals (M, 3) of the planar neighbourhoods of a point cloud (sign arbitrary).

    points: (N, 3) in any metric or non-metric world. Uses at most ``max_points`` points (a fixed
    random subset); a neighbourhood of ``k`` points counts as planar when its smallest covariance
    eigenvalue is at most ``planarity`` times the middle one."""
    from scipy.spatial import cKDTree

    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    pts = pts[np.isfinite(pts).all(axis=1)]
    if len(pts) > max_points:
        pts = pts[np.random.default_rng(seed).choice(len(pts), max_points, replace=False)]
    if len(pts) < k:
        return np.zeros((0, 3))
    _, idx = cKDTree(pts).query(pts, k=k)
    neighbours = pts[idx]
    centred = neighbours - neighbours.mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", centred, centred) / k
    evals, evecs = np.linalg.eigh(cov)
    planar = evals[:, 0] <= planarity * np.maximum(evals[:, 1], 1e-300)
    return _unit(evecs[planar, :, 0])


def refine_up_with_planes(
    up: np.ndarray,
    normals: np.ndarray,
    *,
    cones_deg: tuple[float, ...] = (15.0, 8.0, 4.0),
    min_support_fraction: float = 0.02,
    min_support: int = 20,
) -> tuple[np.ndarray, dict]:
    """Refine an up estimate by the scene's planes: up parallel to the normals of horizontal
    planes (floor, ceiling, table tops: the normal cluster nearest ``up``) and perpendicular to
    the normals of vertical ones (walls).

    normals: (M, 3), any sign, input world. In each round the normals within the cone (degrees)
    of +-up count as horizontal planes, those within the cone of the horizontal plane as walls;
    the new up minimises sum_h |n x u|^2 + sum_w (n . u)^2 and the cone shrinks. Returns
    (up, info); ``up`` comes back unchanged when fewer than max(min_support,
    min_support_fraction * M) normals fall in the cones, or when they do not fix the direction
    (e.g. only one wall and no floor)."""
    up = _unit(np.asarray(up, dtype=np.float64).reshape(3))
    n = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    n = n[np.isfinite(n).all(axis=1) & (np.linalg.norm(n, axis=1) > 0)]
    n = _unit(n)
    need = max(min_support, int(math.ceil(min_support_fraction * len(n))))
    info: dict = {"normals": int(len(n))}
    if len(n) == 0:
        info.update(refined=False, reason="no normals")
        return up, info
    current = up
    horizontal = vertical = 0
    for cone in cones_deg:
        cos_up = n @ current
        is_horizontal = np.abs(cos_up) >= math.cos(math.radians(cone))
        is_vertical = np.abs(cos_up) <= math.sin(math.radians(cone))
        horizontal, vertical = int(is_horizontal.sum()), int(is_vertical.sum())
        if horizontal + vertical < need:
            info.update(refined=False, horizontal=horizontal, vertical=vertical,
                        reason=f"only {horizontal + vertical} normals within {cone} deg of up or of "
                               f"the horizontal plane (need {need})")
            return up, info
        nh, nv = n[is_horizontal], n[is_vertical]
        cost = horizontal * np.eye(3) - nh.T @ nh + nv.T @ nv
        evals, evecs = np.linalg.eigh(cost)
        if evals[1] - evals[0] < 0.05 * (horizontal + vertical) * math.sin(math.radians(cone)) ** 2:
            info.update(refined=False, horizontal=horizontal, vertical=vertical,
                        reason="the planes do not fix the up direction")
            return up, info
        new = evecs[:, 0]
        current = new if new @ current >= 0 else -new
    info.update(refined=True, horizontal=horizontal, vertical=vertical,
                change_deg=angle_between_deg(up, current))
    return current, info


def estimate_world_from_input(
    poses_c2w: np.ndarray,
    points: np.ndarray | None = None,
    normals: np.ndarray | None = None,
    *,
    keep_within_deg: float = 10.0,
    max_roll_deg: float = 15.0,
) -> tuple[np.ndarray, dict]:
    """The 4x4 rotation taking the input world into a z-up world, and a JSON-serialisable info dict.

    poses_c2w: (N, 4, 4) camera-to-world in the input world (OpenCV camera axes).
    points / normals: optional scene samples in the input world; normals win when both are given,
    points alone get normals estimated from their neighbourhoods.
    When the estimated up is within ``keep_within_deg`` degrees of +z the world is left alone
    (identity, info["applied"] False); otherwise R is the minimal rotation taking up to +z.
    """
    up, info = estimate_up_from_cameras(poses_c2w, max_roll_deg=max_roll_deg)
    if normals is None and points is not None:
        normals = estimate_normals(points)
    if normals is not None and info["method"] != "none":
        up, plane_info = refine_up_with_planes(up, normals)
        info["planes"] = plane_info
        if plane_info["refined"]:
            info["method"] += "+planes"
    angle = angle_between_deg(up, _Z)
    world_from_input = np.eye(4)
    applied = angle > keep_within_deg
    if applied:
        world_from_input[:3, :3] = rotation_between(up, _Z)
    info.update(
        up_input=[float(v) for v in up],
        angle_to_z_deg=float(angle),
        keep_within_deg=float(keep_within_deg),
        applied=bool(applied),
    )
    return world_from_input, info


def apply_world_from_input(world_from_input: np.ndarray, poses_c2w: np.ndarray) -> np.ndarray:
    """(N, 4, 4) poses mapped into the engine world: world_from_input @ pose (non-finite stay non-finite)."""
    return np.einsum("ij,njk->nik", np.asarray(world_from_input, dtype=np.float64),
                     np.asarray(poses_c2w, dtype=np.float64).reshape(-1, 4, 4))
