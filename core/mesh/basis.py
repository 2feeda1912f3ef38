"""A 2-D coordinate frame on each plane: world metres <-> plane metres (u, v).

The axes satisfy u x v = normal, so counter-clockwise in (u, v) is counter-clockwise seen from the
normal side. Walls get u horizontal and v pointing up (textures stay upright); floors and ceilings
get u along the world x axis projected onto the plane.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: |normal_z| above this counts as a horizontal plane (floor, ceiling, table top)
_HORIZONTAL_NZ = 0.9


@dataclass(frozen=True)
class PlaneBasis:
    """origin: (3,) the point of the plane nearest the world origin; u_axis, v_axis, normal: (3,)."""

    origin: np.ndarray
    u_axis: np.ndarray
    v_axis: np.ndarray
    normal: np.ndarray

    def to_2d(self, points_world: np.ndarray) -> np.ndarray:
        """(N, 3) world metres -> (N, 2) plane metres (the normal component is dropped)."""
        rel = np.asarray(points_world, float).reshape(-1, 3) - self.origin
        return np.stack([rel @ self.u_axis, rel @ self.v_axis], axis=1)

    def to_3d(self, points_2d: np.ndarray) -> np.ndarray:
        """(N, 2) plane metres -> (N, 3) world metres, on the plane."""
        p = np.asarray(points_2d, float).reshape(-1, 2)
        return self.origin + p[:, :1] * self.u_axis + p[:, 1:2] * self.v_axis


def plane_basis(normal: np.ndarray, offset: float) -> PlaneBasis:
    """The plane's frame for ``normal . x + offset = 0`` (normal need not be exactly unit)."""
    n = np.asarray(normal, float)
    length = float(np.linalg.norm(n))
    if not np.isfinite(length) or length < 1e-12:
        raise ValueError(f"plane normal {normal!r} has no direction")
    n = n / length
    offset = float(offset) / length
    z = np.array([0.0, 0.0, 1.0])
    if abs(n[2]) < _HORIZONTAL_NZ:
        u = np.cross(z, n)
    else:
        x = np.array([1.0, 0.0, 0.0])
        u = x - n * (n @ x)
    u /= np.linalg.norm(u)
    v = np.cross(n, u)
    return PlaneBasis(origin=-float(offset) * n, u_axis=u, v_axis=v, normal=n)
