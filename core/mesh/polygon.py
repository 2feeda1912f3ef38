"""Small 2-D polygon helpers on numpy arrays (plane coordinates, metres).

A ring is a (K, 2) float64 array of vertices, implicitly closed (the last vertex is not repeated).
Convention: the outer ring is counter-clockwise, holes are clockwise, so the region is always on
the left of every edge.
"""

from __future__ import annotations

import math

import numpy as np


def _next(r: np.ndarray) -> np.ndarray:
    """Each vertex's successor (np.roll(r, -1, axis=0) without its overhead on short rings)."""
    return np.concatenate((r[1:], r[:1]))


def _prev(r: np.ndarray) -> np.ndarray:
    """Each vertex's predecessor (np.roll(r, 1, axis=0))."""
    return np.concatenate((r[-1:], r[:-1]))


def signed_area(ring: np.ndarray) -> float:
    """Shoelace area, positive for counter-clockwise rings (square metres)."""
    r = np.asarray(ring, float)
    if len(r) < 3:
        return 0.0
    x, y = r[:, 0], r[:, 1]
    return float(0.5 * (np.dot(x, _next(y)) - np.dot(_next(x), y)))


def oriented(ring: np.ndarray, ccw: bool) -> np.ndarray:
    """The ring with the requested orientation."""
    r = np.asarray(ring, float)
    return r if (signed_area(r) > 0) == ccw else r[::-1].copy()


def polygon_area(outer: np.ndarray, holes: list[np.ndarray]) -> float:
    """Area of a polygon with holes, square metres."""
    return abs(signed_area(outer)) - sum(abs(signed_area(h)) for h in holes)


def clean_ring(ring: np.ndarray, min_edge_m: float = 1e-6, collinear_sin: float = 1e-6) -> np.ndarray:
    """Drop repeated vertices and vertices whose two edges are collinear (sine of the turn below
    ``collinear_sin`` and the vertex not a reversal)."""
    r = np.asarray(ring, float)
    changed = True
    while changed and len(r) >= 3:
        changed = False
        nxt = _next(r)
        keep = np.linalg.norm(nxt - r, axis=1) > min_edge_m
        if not keep.all():
            r = r[keep]
            changed = True
            continue
        a, b = r - _prev(r), _next(r) - r
        la, lb = np.linalg.norm(a, axis=1), np.linalg.norm(b, axis=1)
        cross = (a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]) / (la * lb)
        dot = (a * b).sum(1)
        flat = (np.abs(cross) < collinear_sin) & (dot > 0)
        if flat.any():
            # remove one at a time (the flattest) so that neighbours are re-evaluated
            r = np.delete(r, int(np.argmin(np.where(flat, np.abs(cross), np.inf))), axis=0)
            changed = True
    return r


def without_spikes(ring: np.ndarray, sin_tol: float = 1e-4) -> np.ndarray:
    """The ring without the vertices where it turns back along its own line (a spike of no width:
    snapping flattens a notch between two edges on the same line into one). Removing one changes no
    area; each removal lets its neighbours be tested again (``clean_ring`` keeps such vertices)."""
    r = np.asarray(ring, float)
    while len(r) > 3:
        a, b = r - _prev(r), _next(r) - r
        la, lb = np.linalg.norm(a, axis=1), np.linalg.norm(b, axis=1)
        cross = (a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]) / np.maximum(la * lb, 1e-18)
        back = (np.abs(cross) < sin_tol) & ((a * b).sum(1) < 0)
        if not back.any():
            break
        r = clean_ring(np.delete(r, int(np.flatnonzero(back)[0]), axis=0), min_edge_m=1e-4, collinear_sin=sin_tol)
    return r


def _segments(ring: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    r = np.asarray(ring, float)
    return r, _next(r)


def segments_intersect(a0: np.ndarray, a1: np.ndarray, b0: np.ndarray, b1: np.ndarray,
                       eps: float = 1e-12) -> np.ndarray:
    """Pairwise test of segments a (N) against b (M): (N, M) bool, True where they touch or cross."""
    a0, a1, b0, b1 = (np.asarray(x, float) for x in (a0, a1, b0, b1))

    def orient(p, q, r):
        return (q[..., 0] - p[..., 0]) * (r[..., 1] - p[..., 1]) - (q[..., 1] - p[..., 1]) * (r[..., 0] - p[..., 0])

    A0, A1 = a0[:, None, :], a1[:, None, :]
    B0, B1 = b0[None, :, :], b1[None, :, :]
    d1, d2 = orient(B0, B1, A0), orient(B0, B1, A1)
    d3, d4 = orient(A0, A1, B0), orient(A0, A1, B1)
    proper = (((d1 > eps) & (d2 < -eps)) | ((d1 < -eps) & (d2 > eps))) & \
             (((d3 > eps) & (d4 < -eps)) | ((d3 < -eps) & (d4 > eps)))

    def on_seg(p, q, r, d):  # r collinear with p-q and inside its box
        return (np.abs(d) <= eps) & (np.minimum(p[..., 0], q[..., 0]) - 1e-12 <= r[..., 0]) & \
            (r[..., 0] <= np.maximum(p[..., 0], q[..., 0]) + 1e-12) & \
            (np.minimum(p[..., 1], q[..., 1]) - 1e-12 <= r[..., 1]) & \
            (r[..., 1] <= np.maximum(p[..., 1], q[..., 1]) + 1e-12)

    touch = on_seg(B0, B1, A0, d1) | on_seg(B0, B1, A1, d2) | on_seg(A0, A1, B0, d3) | on_seg(A0, A1, B1, d4)
    return proper | touch


def ring_is_simple(ring: np.ndarray) -> bool:
    """True when no two non-adjacent edges of the ring touch and the ring has area."""
    r = np.asarray(ring, float)
    n = len(r)
    if n < 3 or abs(signed_area(r)) < 1e-12:
        return False
    p0, p1 = _segments(r)
    hit = segments_intersect(p0, p1, p0, p1)
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    adjacent = (i == j) | ((i + 1) % n == j) | ((j + 1) % n == i)
    return not bool((hit & ~adjacent).any())


def rings_intersect(a: np.ndarray, b: np.ndarray) -> bool:
    """True when any edge of ring a touches any edge of ring b."""
    a0, a1 = _segments(a)
    b0, b1 = _segments(b)
    return bool(segments_intersect(a0, a1, b0, b1).any())


def points_in_ring(points: np.ndarray, ring: np.ndarray) -> np.ndarray:
    """Even-odd point-in-polygon test, (N,) bool (points on the boundary: either)."""
    p = np.asarray(points, float).reshape(-1, 2)
    r0, r1 = _segments(ring)
    px, py = p[:, 0:1], p[:, 1:2]
    x0, y0, x1, y1 = r0[None, :, 0], r0[None, :, 1], r1[None, :, 0], r1[None, :, 1]
    straddle = (y0 > py) != (y1 > py)
    with np.errstate(divide="ignore", invalid="ignore"):
        xcross = x0 + (py - y0) * (x1 - x0) / (y1 - y0)
    return (straddle & (px < xcross)).sum(axis=1) % 2 == 1


def points_in_polygon(points: np.ndarray, outer: np.ndarray, holes: list[np.ndarray]) -> np.ndarray:
    """Inside the outer ring and outside every hole, (N,) bool."""
    inside = points_in_ring(points, outer)
    for h in holes:
        inside &= ~points_in_ring(points, h)
    return inside


def distance_to_rings(points: np.ndarray, rings: list[np.ndarray]) -> np.ndarray:
    """Distance from each point to the nearest edge of any ring, (N,) metres."""
    p = np.asarray(points, float).reshape(-1, 2)
    best = np.full(len(p), np.inf)
    px, py = p[:, 0:1], p[:, 1:2]
    for ring in rings:  # per coordinate, (N, S) arrays: no (N, S, 2) temporaries
        a, b = _segments(ring)
        ab = b - a
        L2 = np.maximum((ab ** 2).sum(1), 1e-18)
        ax, ay, abx, aby = a[:, 0], a[:, 1], ab[:, 0], ab[:, 1]
        t = np.clip(((px - ax) * abx + (py - ay) * aby) / L2, 0, 1)
        ex, ey = px - (ax + t * abx), py - (ay + t * aby)
        best = np.minimum(best, np.sqrt((ex * ex + ey * ey).min(axis=1)))
    return best


def distance_to_polygon(points: np.ndarray, outer: np.ndarray, holes: list[np.ndarray]) -> np.ndarray:
    """0 inside the polygon, else the distance to its boundary, (N,) metres."""
    d = distance_to_rings(points, [outer] + list(holes))
    return np.where(points_in_polygon(points, outer, holes), 0.0, d)


def polygon_is_valid(outer: np.ndarray, holes: list[np.ndarray]) -> bool:
    """Outer CCW and simple; every hole CW, simple, strictly inside the outer ring and disjoint from
    the other holes."""
    if len(outer) < 3 or signed_area(outer) <= 0 or not ring_is_simple(outer):
        return False
    for k, h in enumerate(holes):
        if len(h) < 3 or signed_area(h) >= 0 or not ring_is_simple(h):
            return False
        if rings_intersect(outer, h) or not points_in_ring(h, outer).all():
            return False
        for g in holes[:k]:
            if rings_intersect(g, h) or points_in_ring(h[:1], g).any() or points_in_ring(g[:1], h).any():
                return False
    return True


def line_intersection(p: np.ndarray, d: np.ndarray, q: np.ndarray, e: np.ndarray,
                      min_sin: float = 1e-9) -> np.ndarray | None:
    """Intersection of lines p + s d and q + t e, or None when (nearly) parallel."""
    dx, dy, ex, ey = float(d[0]), float(d[1]), float(e[0]), float(e[1])  # plain floats: called per vertex
    cross = dx * ey - dy * ex
    if abs(cross) < min_sin * math.hypot(dx, dy) * math.hypot(ex, ey):
        return None
    s = ((q[0] - p[0]) * ey - (q[1] - p[1]) * ex) / cross
    return p + s * d


def consecutive_intersections(points: np.ndarray, dirs: np.ndarray, min_sin: float = 1e-9) -> np.ndarray | None:
    """Vertex k of a closed ring of lines (point, direction): the intersection of line k - 1 and line k,
    (M, 2); None when any two consecutive lines are (nearly) parallel. line_intersection for all at once."""
    p, d = _prev(points), _prev(dirs)
    q, e = points, dirs
    cross = d[:, 0] * e[:, 1] - d[:, 1] * e[:, 0]
    if np.any(np.abs(cross) < min_sin * np.hypot(d[:, 0], d[:, 1]) * np.hypot(e[:, 0], e[:, 1])):
        return None
    s = ((q[:, 0] - p[:, 0]) * e[:, 1] - (q[:, 1] - p[:, 1]) * e[:, 0]) / cross
    return p + s[:, None] * d


def offset_ring(ring: np.ndarray, distance_m: float, max_miter: float = 3.0) -> np.ndarray:
    """Move every edge by ``distance_m`` to its right (outwards of the region for the CCW-outer /
    CW-hole convention) and re-join neighbours at their intersection (mitre, capped at
    ``max_miter`` times the distance)."""
    r = np.asarray(ring, float)
    if abs(distance_m) < 1e-12 or len(r) < 3:
        return r.copy()
    nxt = np.roll(r, -1, axis=0)
    d = nxt - r
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-15)
    right = np.stack([d[:, 1], -d[:, 0]], axis=1)
    out = np.empty_like(r)
    n = len(r)
    for k in range(n):  # vertex k joins edge k-1 and edge k
        a, b = (k - 1) % n, k
        pa, pb = r[a] + right[a] * distance_m, r[b] + right[b] * distance_m
        x = line_intersection(pa, d[a], pb, d[b], min_sin=1e-3)
        bis = right[a] + right[b]
        if x is None or np.linalg.norm(x - r[k]) > max_miter * abs(distance_m):
            nb = np.linalg.norm(bis)
            bis = bis / nb if nb > 1e-9 else right[b]
            x = r[k] + bis * distance_m
        out[k] = x
    return out


def clip_ring_halfplane(ring: np.ndarray, normal: np.ndarray, offset: float) -> np.ndarray:
    """Sutherland-Hodgman: keep the part of the ring where normal . p + offset >= 0."""
    r = np.asarray(ring, float)
    s = r @ normal + offset
    out = []
    n = len(r)
    for k in range(n):
        a, b = r[k], r[(k + 1) % n]
        sa, sb = s[k], s[(k + 1) % n]
        if sa >= 0:
            out.append(a)
        if (sa >= 0) != (sb >= 0):
            t = sa / (sa - sb)
            out.append(a + t * (b - a))
    return np.array(out, float).reshape(-1, 2)
