"""Do neighbouring plane polygons meet at their corners? Gaps along the intersection lines.

The meshing target: walls meet the floor, the ceiling and each other without gaps. Measured on the
prediction's mesh alone (world metres): for every pair of predicted planes of at least
``min_area_m2`` that are more than ``min_angle_deg`` from parallel, the line where their planes
meet; each polygon's outline (its mesh's boundary edges, sampled every ``sample_m``) within
``near_m`` of that line is binned along it every ``bin_m``, and per bin its nearest distance to the
line is taken. Where both outlines run beside the line over at least ``min_shared_m`` of it, the
pair *meets* there; its gap is the larger of the two polygons' median distances over the shared
bins, and a pair with a gap over ``gap_m`` counts as a gap. A polygon that pokes through its
neighbour counts too (distances are unsigned). ``gap_area_m2`` sums shared length times gap.
"""

from __future__ import annotations

import numpy as np

from .polygons import boundary_edges, weld_by_position

MIN_AREA_M2 = 0.5


def _boundary_samples(vertices: np.ndarray, tri: np.ndarray, sample_m: float) -> np.ndarray:
    """(S, 3) points every ``sample_m`` (or closer) along the boundary edges (used by one triangle)
    of the triangles ``tri`` (F, 3) into ``vertices``."""
    edges = boundary_edges(tri)
    if not len(edges):
        return np.zeros((0, 3))
    a, b = vertices[edges[:, 0]], vertices[edges[:, 1]]
    steps = np.maximum(np.ceil(np.linalg.norm(b - a, axis=1) / sample_m).astype(np.int64), 1)
    edge_of = np.repeat(np.arange(len(edges)), steps + 1)
    t = np.concatenate([np.linspace(0.0, 1.0, s + 1) for s in steps])[:, None]
    return a[edge_of] * (1.0 - t) + b[edge_of] * t


def _plane_of(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares plane (unit normal, offset: n . x + d = 0) of (N, 3) points."""
    centre = points.mean(0)
    normal = np.linalg.svd(points - centre, full_matrices=False)[2][-1]
    return normal, -float(normal @ centre)


def _nearest_per_bin(samples: np.ndarray, on_line: np.ndarray, direction: np.ndarray, near_m: float,
                     bin_m: float) -> tuple[np.ndarray, np.ndarray]:
    """(bins (B,) int64, nearest distance in each (B,) metres): the ``samples`` (S, 3) within near_m
    of the line through ``on_line`` along unit ``direction``, binned every bin_m along it."""
    rel = samples - on_line
    along = rel @ direction
    dist = np.linalg.norm(rel - along[:, None] * direction, axis=1)
    near = dist <= near_m
    if not near.any():
        return np.zeros(0, np.int64), np.zeros(0)
    bins = np.floor(along[near] / bin_m).astype(np.int64)
    lo = int(bins.min())
    nearest = np.full(int(bins.max()) - lo + 1, np.inf)
    np.minimum.at(nearest, bins - lo, dist[near])
    kept = np.flatnonzero(np.isfinite(nearest))
    return kept + lo, nearest[kept]


def corner_gaps(vertices: np.ndarray, faces: np.ndarray, face_labels: np.ndarray, *,
                min_area_m2: float = MIN_AREA_M2, min_angle_deg: float = 60.0, near_m: float = 0.5,
                min_shared_m: float = 0.3, bin_m: float = 0.1, sample_m: float = 0.05,
                gap_m: float = 0.02) -> dict:
    """The pairs of predicted planes that meet along their intersection line, and those that leave
    a gap there (see the module docstring). ``faces`` (F, 3) into ``vertices`` (V, 3) world metres,
    ``face_labels`` (F,) the plane id of each face. Returns ``pairs`` (that meet), ``gaps`` (with a
    gap over gap_m), ``gap_area_m2`` and ``gaps_list`` ((id, id, shared m, gap m) per gap)."""
    vertices = np.asarray(vertices, np.float64).reshape(-1, 3)
    faces = np.asarray(faces, np.int64).reshape(-1, 3)
    face_labels = np.asarray(face_labels, np.int64).reshape(-1)
    vertices, position_of = weld_by_position(vertices)
    faces = position_of[faces]
    tri_area = 0.5 * np.linalg.norm(np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]],
                                             vertices[faces[:, 2]] - vertices[faces[:, 0]]), axis=1)
    planes = []
    for pid in np.unique(face_labels):
        mine = face_labels == pid
        if tri_area[mine].sum() < min_area_m2:
            continue
        tri = faces[mine]
        normal, offset = _plane_of(vertices[np.unique(tri)])
        planes.append((int(pid), normal, offset, _boundary_samples(vertices, tri, sample_m)))
    cos_max = np.cos(np.radians(min_angle_deg))
    pairs, gaps, area = 0, [], 0.0
    for i in range(len(planes)):
        for j in range(i + 1, len(planes)):
            (id_a, n_a, d_a, b_a), (id_b, n_b, d_b, b_b) = planes[i], planes[j]
            if abs(n_a @ n_b) > cos_max:
                continue
            direction = np.cross(n_a, n_b)
            direction /= np.linalg.norm(direction)
            on_line = np.linalg.solve(np.stack([n_a, n_b, direction]), [-d_a, -d_b, 0.0])

            bins_a, near_a = _nearest_per_bin(b_a, on_line, direction, near_m, bin_m)
            bins_b, near_b = _nearest_per_bin(b_b, on_line, direction, near_m, bin_m)
            shared, in_a, in_b = np.intersect1d(bins_a, bins_b, return_indices=True)
            if len(shared) * bin_m < min_shared_m:
                continue
            pairs += 1
            gap = max(float(np.median(near_a[in_a])), float(np.median(near_b[in_b])))
            if gap > gap_m:
                length = len(shared) * bin_m
                gaps.append((id_a, id_b, round(length, 2), round(gap, 3)))
                area += length * gap
    return {"pairs": pairs, "gaps": len(gaps), "gap_area_m2": round(area, 3), "gaps_list": gaps,
            "settings": {"min_area_m2": min_area_m2, "min_angle_deg": min_angle_deg, "near_m": near_m,
                         "min_shared_m": min_shared_m, "bin_m": bin_m, "gap_m": gap_m}}
