"""Plane labels from orientation, height and area: floor, ceiling, wall, horizontal, other.

One rule for the whole project (the map labels its planes with it; ``io.export.label_planes`` is a
convenience over ``Plane`` records). World frame z up, metres; normals face the observed
(free-space) side, as every geometry backend gives them.
"""

from __future__ import annotations

import numpy as np

#: a floor (ceiling) is within this height of the lowest (highest) large up- (down-) facing plane, metres
FLOOR_CEILING_TOLERANCE_M = 0.15
#: a smaller down-facing plane (at least SMALL_CEILING_MIN_AREA_M2) is the ceiling when the room has no
#: large one, it is the highest, and it lies at least this far above the floor, metres: a uniform
#: ceiling seen from eye height often has little support (RGB-only stereo), while the undersides of
#: tables and shelves lie lower
SMALL_CEILING_MIN_ABOVE_FLOOR_M = 2.0
SMALL_CEILING_MIN_AREA_M2 = 0.1
#: the labels of the surfaces that bound the room (the others are furniture and fittings)
ROOM_SURFACE_LABELS = frozenset({"floor", "ceiling", "wall"})
#: the room's level surfaces: each is one continuous surface across the room
LEVEL_ROOM_LABELS = frozenset({"floor", "ceiling"})


def label_planes(normals: list[np.ndarray], offsets: list[float], areas_m2: list[float], *,
                 angle_deg: float = 20.0, min_area_m2: float = 0.5, wall_min_area_m2: float = 1.5) -> list[str]:
    """One label per plane ``normal . x + offset = 0``.

    horizontal / vertical: normal within ``angle_deg`` of +-z / of the xy plane. floor: facing up,
    within FLOOR_CEILING_TOLERANCE_M of the lowest up-facing plane of at least ``min_area_m2``;
    ceiling: facing down, likewise at the highest (or, when no down-facing plane is that large, the
    highest of at least SMALL_CEILING_MIN_AREA_M2 that lies SMALL_CEILING_MIN_ABOVE_FLOOR_M or more above
    the floor); wall: vertical with at least ``wall_min_area_m2``;
    horizontal: any other up- or down-facing plane; other: the rest.
    """
    if len(normals) == 0:
        return []
    n = np.stack([np.asarray(v, float) / np.linalg.norm(v) for v in normals])
    d = np.asarray(offsets, float)
    area = np.asarray(areas_m2, float)
    up = n[:, 2] > np.cos(np.radians(angle_deg))
    down = n[:, 2] < -np.cos(np.radians(angle_deg))
    vertical = np.abs(n[:, 2]) < np.sin(np.radians(angle_deg))
    with np.errstate(divide="ignore", invalid="ignore"):
        height = np.where(up | down, -d / n[:, 2], np.nan)  # z of a horizontal plane
    large = area >= min_area_m2
    labels = np.full(len(n), "other", dtype=object)
    labels[up | down] = "horizontal"
    floor_z = None
    if (up & large).any():
        floor_z = np.nanmin(height[up & large])
        labels[up & (height <= floor_z + FLOOR_CEILING_TOLERANCE_M)] = "floor"
    ceiling_like = down & large
    if not ceiling_like.any() and floor_z is not None:
        with np.errstate(invalid="ignore"):
            ceiling_like = down & (area >= SMALL_CEILING_MIN_AREA_M2) & (height >= floor_z + SMALL_CEILING_MIN_ABOVE_FLOOR_M)
    if ceiling_like.any():
        ceil_z = np.nanmax(height[ceiling_like])
        labels[down & (height >= ceil_z - FLOOR_CEILING_TOLERANCE_M)] = "ceiling"
    labels[vertical & (area >= wall_min_area_m2)] = "wall"
    return [str(x) for x in labels]
