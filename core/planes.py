"""Plane records shared by detection, tracking, meshing, export and the add-on."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

PLANE_LABELS = ("floor", "ceiling", "wall", "horizontal", "other")


@dataclass
class Plane:
    """One plane instance of the global map, in the engine's z-up metric world.

    The plane is ``normal . x + offset = 0`` with ``normal`` a unit vector.

    id:             stable id (>= 1) across the whole run; ids of merged planes disappear.
    normal:         (3,) float64 unit normal.
    offset:         float, metres.
    points:         (N, 3) float32 support points in world metres, projected onto the plane.
    support:        number of voxels / points that support the plane (fusion weight).
    label:          one of PLANE_LABELS.
    fragments_seen: indices of the fragments that observed this plane.
    """

    id: int
    normal: np.ndarray
    offset: float
    points: np.ndarray
    support: float = 0.0
    label: str = "other"
    fragments_seen: list[int] = field(default_factory=list)

    @property
    def centroid(self) -> np.ndarray:
        return self.points.mean(axis=0).astype(np.float64) if len(self.points) else np.zeros(3)


@dataclass
class PlaneMesh:
    """The low-poly polygon of one plane, ready for export or for Blender.

    vertices:  (V, 3) float64 world metres.
    faces:     (F, 3) int64 triangles, counter-clockwise seen from the normal side.
    uv:        (V, 2) float32 texture coordinates in [0, 1] (per plane image).
    uv_metric: (V, 2) float64 plane coordinates in metres (u, v axes of the plane).
    outline:   list of (K, 3) loops of the main (largest) part: the outer boundary first, then holes.
    more_outlines: the other parts of the plane (its support falls apart, e.g. a floor on both
               sides of a bed), each a list of loops like ``outline``; their triangles are in
               ``faces`` too.
    image:     optional HxWx3 uint8 RGB baked texture.
    """

    plane_id: int
    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray | None = None
    uv_metric: np.ndarray | None = None
    outline: list[np.ndarray] = field(default_factory=list)
    image: np.ndarray | None = None
    more_outlines: list[list[np.ndarray]] = field(default_factory=list)

    @property
    def part_outlines(self) -> list[list[np.ndarray]]:
        """Every part's loops (outer first, then holes), the main part first."""
        return ([self.outline] if self.outline else []) + list(self.more_outlines)

    @property
    def area(self) -> float:
        v = self.vertices
        if len(self.faces) == 0:
            return 0.0
        tri = v[self.faces]
        return float(0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum())
