"""Snapping plane outlines to the intersection lines with their neighbours.

For every pair of planes that are far from parallel, the intersection line is expressed in each
plane's 2-D frame. An outline edge whose two ends lie within the snap distance of that line (a
shorter one where the edge lies beyond the line, through the neighbour: moving it back removes seen
support), that runs along it, and whose neighbour's outline reaches the same stretch of the line is
moved onto the line; the edges next to it are extended or trimmed to meet it, and whatever of the
outline is left beyond the line is clipped. Walls then meet the floor, the ceiling and each other along shared
lines, and corners become the exact triple points of three planes. A notch between two edges moved onto
the same line becomes a spike of no width there, and is dropped.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from .basis import PlaneBasis
from .polygon import (clean_ring, clip_ring_halfplane, distance_to_polygon, line_intersection, points_in_polygon,
                      polygon_is_valid, ring_is_simple, signed_area, without_spikes)

#: edges must run within this angle of the intersection line to snap, degrees
_EDGE_ANGLE_DEG = 20.0
#: how many points along an edge test whether the neighbour reaches it
_EDGE_SAMPLES = 7
#: ... and at least this fraction of them must lie within the snap distance of the neighbour's outline
#: (a wall beside a corner whose neighbour has a notch there, unseen behind furniture or in a stereo
#: hole, still meets it)
_MIN_REACH_FRACTION = 0.4
#: the snap distance never exceeds this fraction of the polygon's smaller extent
_MAX_SNAP_FRACTION = 0.25
#: an edge beyond a solid room surface's line by more than the through distance (up to the snap
#: distance) is moved back when the surface's polygon covers this fraction of the stretch beside it
#: (_edge_covered): no camera inside the room sees through a solid wall, so what lies behind it is an
#: overshoot of the support (a wall's support extended past a corner), not a recess behind an opening
_MIN_COVER_FRACTION = 0.9


@dataclass
class PlanePolygon:
    """A plane's polygon in its own 2-D frame: outer CCW ring and CW holes, metres."""

    plane_id: int
    basis: PlaneBasis
    outer: np.ndarray
    holes: list[np.ndarray] = field(default_factory=list)


def intersection_line_2d(target: PlanePolygon, other: PlanePolygon) -> tuple[np.ndarray, float] | None:
    """The line where ``other``'s plane cuts ``target``'s plane, in target's 2-D frame, as
    (unit normal (2,), offset) with normal . p + offset = signed in-plane distance, metres."""
    b, n_j = target.basis, other.basis.normal
    coef = np.array([n_j @ b.u_axis, n_j @ b.v_axis])
    norm = float(np.linalg.norm(coef))
    if norm < 1e-9:
        return None
    return coef / norm, float(n_j @ (b.origin - other.basis.origin)) / norm


def _min_extent(ring: np.ndarray) -> float:
    (_, _), (w, h), _ = cv2.minAreaRect(ring.astype(np.float32))
    return float(min(w, h))


def _edge_reaches(target: PlanePolygon, other: PlanePolygon, p0: np.ndarray, p1: np.ndarray,
                  normal: np.ndarray, offset: float, snap_m: float) -> bool:
    """Does ``other``'s polygon come within snap_m of the stretch of the line beside edge p0-p1 (for
    _MIN_REACH_FRACTION of it)?"""
    t = np.linspace(0.0, 1.0, _EDGE_SAMPLES)[:, None]
    pts = p0 + t * (p1 - p0)
    on_line = pts - (pts @ normal + offset)[:, None] * normal
    in_other = other.basis.to_2d(target.basis.to_3d(on_line))
    d = distance_to_polygon(in_other, other.outer, other.holes)
    return bool((d <= snap_m).mean() >= _MIN_REACH_FRACTION)


def _edge_covered(target: PlanePolygon, other: PlanePolygon, p0: np.ndarray, p1: np.ndarray,
                  normal: np.ndarray, offset: float, snap_m: float) -> bool:
    """Is ``other``'s polygon solid beside the stretch of the line next to edge p0-p1: for
    _MIN_COVER_FRACTION of the stretch, does it hold a point within snap_m of the line, straight into
    ``other``'s side (its outline may stop short of the line by up to the snap distance, but an
    opening there, such as a doorway in a wall, leaves the stretch uncovered)?"""
    line = intersection_line_2d(other, target)
    if line is None:
        return False
    t = (np.arange(_EDGE_SAMPLES)[:, None] + 0.5) / _EDGE_SAMPLES      # not the ends: corners may stick out
    pts = p0 + t * (p1 - p0)
    on_line = other.basis.to_2d(target.basis.to_3d(pts - (pts @ normal + offset)[:, None] * normal))
    n_other, off_other = line
    inward = n_other if other.outer.mean(axis=0) @ n_other + off_other >= 0 else -n_other
    steps = np.linspace(0.0, snap_m, 6)
    probes = (on_line[:, None, :] + steps[None, :, None] * inward).reshape(-1, 2)
    inside = points_in_polygon(probes, other.outer, other.holes).reshape(len(on_line), len(steps))
    return bool(inside.any(axis=1).mean() >= _MIN_COVER_FRACTION)


def snap_outer_ring(target: PlanePolygon, neighbours: list[PlanePolygon], snap_distance_m: float,
                    min_angle_deg: float = 30.0, max_vertices: int | None = None,
                    through_distance_m: float | None = None, solid_ids: frozenset = frozenset()) -> np.ndarray:
    """The target's outer ring with its edges snapped to the neighbours' intersection lines: edges
    short of a line (on the ring's side of it) within ``snap_distance_m``, edges beyond it (the
    outline runs through the neighbour) within ``through_distance_m`` (default: the same). Moving an
    edge back removes support the cameras saw (a wall that runs on into a recess behind its
    neighbour's plane), so that distance is the smaller one; except behind a neighbour in
    ``solid_ids`` (room surfaces with every camera in front of them) whose polygon covers the
    stretch beside the edge (_MIN_COVER_FRACTION): no camera saw what lies behind it, so edges
    there snap back from as far as ``snap_distance_m``. The clipping of what lies beyond a
    snapped line never takes the ring over ``max_vertices`` (nor over its own count, when that is
    more)."""
    ring = np.asarray(target.outer, float)
    n = len(ring)
    snap = min(snap_distance_m, _MAX_SNAP_FRACTION * _min_extent(ring))
    through = snap if through_distance_m is None else min(through_distance_m, snap)
    if n < 3 or snap <= 0:
        return ring
    centre = ring.mean(axis=0)
    cos_min = np.cos(np.radians(min_angle_deg))
    sin_edge = np.sin(np.radians(_EDGE_ANGLE_DEG))
    nxt = np.roll(ring, -1, axis=0)
    edge = nxt - ring
    edge_len = np.linalg.norm(edge, axis=1)
    best = [None] * n  # per edge: (mean distance, normal, offset, neighbour index, beyond the through distance)
    for j, other in enumerate(neighbours):
        if other.plane_id == target.plane_id or abs(other.basis.normal @ target.basis.normal) > cos_min:
            continue
        line = intersection_line_2d(target, other)
        if line is None:
            continue
        normal, offset = line
        s = ring @ normal + offset
        inside = 1.0 if centre @ normal + offset >= 0 else -1.0   # the ring's side of the line
        behind_m = snap if other.plane_id in solid_ids else through
        near = (s * inside >= -behind_m) & (s * inside <= snap)
        if not near.any():
            continue
        for k in np.flatnonzero(near & np.roll(near, -1)):
            if edge_len[k] < 1e-9 or abs(edge[k] @ normal) > sin_edge * edge_len[k]:
                continue
            dist = 0.5 * (abs(s[k]) + abs(s[(k + 1) % n]))
            if best[k] is not None and best[k][0] <= dist:
                continue
            deep = min(s[k] * inside, s[(k + 1) % n] * inside) < -through
            if deep and not _edge_covered(target, other, ring[k], nxt[k], normal, offset, snap):
                continue
            if _edge_reaches(target, other, ring[k], nxt[k], normal, offset, snap):
                best[k] = (dist, normal, offset, j, deep)
    if all(b is None for b in best):
        return ring
    # each edge as a line: (point, direction); snapped edges lie on the intersection line
    lines = []
    for k in range(n):
        if best[k] is None:
            lines.append((ring[k], edge[k], None))
        else:
            _, normal, offset, j, _ = best[k]
            d = np.array([-normal[1], normal[0]])
            d = d if d @ edge[k] > 0 else -d
            lines.append((ring[k] - (ring[k] @ normal + offset) * normal, d, j))
    out = np.empty_like(ring)
    for k in range(n):
        (pa, da, ja), (pb, db, jb) = lines[k - 1], lines[k]
        if ja is None and jb is None:
            out[k] = ring[k]
            continue
        x = None if ja is not None and ja == jb else line_intersection(pa, da, pb, db, min_sin=0.05)
        if x is None or np.linalg.norm(x - ring[k]) > 3.0 * snap:
            # keep the vertex, projected onto the snapped line(s) it belongs to
            _, normal, offset, _, _ = best[k] if jb is not None else best[k - 1]
            x = ring[k] - (ring[k] @ normal + offset) * normal
        out[k] = x
    # clip what is left beyond each line the outline was snapped to (only slivers within snap range;
    # within the through distance, unless an edge was moved back from farther behind a solid surface)
    snapped_length, deep_snapped = {}, set()
    for k in range(n):
        if best[k] is not None:
            snapped_length[best[k][3]] = snapped_length.get(best[k][3], 0.0) + edge_len[k]
            if best[k][4]:
                deep_snapped.add(best[k][3])
    for j, length in snapped_length.items():
        k = next(k for k in range(n) if best[k] is not None and best[k][3] == j)
        _, normal, offset, _, _ = best[k]
        centroid_side = np.sign(out.mean(axis=0) @ normal + offset) or 1.0
        clipped = clip_ring_halfplane(out, normal * centroid_side, offset * centroid_side)
        cap = max(n, max_vertices) if max_vertices is not None else len(clipped)
        behind_m = snap if j in deep_snapped else through
        if 3 <= len(clean_ring(clipped, min_edge_m=1e-4, collinear_sin=1e-4)) <= cap and \
                abs(signed_area(out)) - abs(signed_area(clipped)) <= behind_m * length:
            out = clipped
    out = without_spikes(clean_ring(out, min_edge_m=1e-4, collinear_sin=1e-4))
    area0 = abs(signed_area(ring))
    if (len(out) < 3 or signed_area(out) <= 0 or not ring_is_simple(out)
            or abs(signed_area(out) - area0) > 0.25 * area0):
        return ring
    return out


def snap_polygons(polygons: list[PlanePolygon], snap_distance_m: float,
                  min_angle_deg: float = 30.0, max_vertices: int | None = None,
                  through_distance_m: float | None = None, solid_ids: frozenset = frozenset()
                  ) -> list[PlanePolygon]:
    """Snap every polygon's outer ring against all others (tested against the unsnapped outlines,
    so the result does not depend on the order; ``max_vertices``, ``through_distance_m``,
    ``solid_ids``: see ``snap_outer_ring``). Holes that no longer fit are dropped."""
    result = []
    for target in polygons:
        outer = snap_outer_ring(target, polygons, snap_distance_m, min_angle_deg, max_vertices, through_distance_m,
                                solid_ids)
        holes = [h for h in target.holes if polygon_is_valid(outer, [h])]
        result.append(PlanePolygon(target.plane_id, target.basis, outer, holes))
    return result
