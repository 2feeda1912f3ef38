"""Metric scale of a capture without one (an SfM model): from the cameras' height above the floor.

A COLMAP model (or a transforms.json made from one) has an arbitrary unit. Without sensor depth
or a scale from the user, the one metric fact nearly every hand-held capture holds is the
height at which the phone was held: people film rooms standing, the camera 1.2-1.7 m above the
floor. Once the world is upright (z up, see ``upright.py``), the floor is the lowest part of the
sparse points (walls, furniture and the floor itself all end there), so

    metres per unit = assumed camera height (m) / (median camera z - floor z)   (units)

The floor height is a low percentile of the points' z, not the minimum: SfM models hold a few
points below the floor (reflections in a glossy floor, mismatches). The estimate is as good as
the height prior, typically within 15-20 %: enough for 4 cm voxels and metric thresholds, not
for measuring the room; the sequence says so in its warnings, and ``scale=`` overrides it.
"""

from __future__ import annotations

import numpy as np

#: eye-to-chest height of a phone held by a standing person, metres
DEFAULT_CAMERA_HEIGHT_M = 1.5
#: the floor: this percentile of the sparse points' height
FLOOR_PERCENTILE = 1.0
#: the ceiling (reported, not used): this percentile
CEILING_PERCENTILE = 99.0
MIN_POINTS = 50


def scale_from_camera_height(
    points_up: np.ndarray,
    camera_centres_up: np.ndarray,
    *,
    camera_height_m: float = DEFAULT_CAMERA_HEIGHT_M,
    floor_percentile: float = FLOOR_PERCENTILE,
) -> tuple[float | None, dict]:
    """Metres per unit from the cameras' height above the floor.

    points_up: (N, 3) sparse scene points, camera_centres_up: (M, 3) camera centres, both in an
    upright (z-up) world in the capture's own units. Returns (metres per unit or None, report);
    None when there are fewer than ``MIN_POINTS`` finite points or no floor below the cameras
    (the report says why).
    """
    if not (np.isfinite(camera_height_m) and camera_height_m > 0):
        raise ValueError(f"camera height must be a positive number of metres, got {camera_height_m}")
    pts = np.asarray(points_up, dtype=np.float64).reshape(-1, 3)
    pts = pts[np.isfinite(pts).all(axis=1)]
    cams = np.asarray(camera_centres_up, dtype=np.float64).reshape(-1, 3)
    cams = cams[np.isfinite(cams).all(axis=1)]
    report: dict = {"method": "camera_height", "camera_height_m": float(camera_height_m), "points": int(len(pts))}
    if len(pts) < MIN_POINTS or len(cams) == 0:
        report["failed"] = f"{len(pts)} sparse point(s), at least {MIN_POINTS} needed"
        return None, report
    camera_z = float(np.median(cams[:, 2]))
    floor_z = float(np.percentile(pts[:, 2], floor_percentile))
    ceiling_z = float(np.percentile(pts[:, 2], CEILING_PERCENTILE))
    height_units = camera_z - floor_z
    spread_units = float(np.ptp(pts[:, 2]))
    report.update(camera_z=camera_z, floor_z=floor_z, camera_height_units=height_units)
    if not height_units > 1e-6 * max(spread_units, 1e-12):
        report["failed"] = "the cameras are not above the sparse points' floor"
        return None, report
    scale = camera_height_m / height_units
    report["scale_m_per_unit"] = float(scale)
    if ceiling_z > camera_z:
        report["room_height_m"] = float((ceiling_z - floor_z) * scale)
    return float(scale), report
