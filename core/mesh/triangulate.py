"""Constrained triangulation of a low-poly polygon with holes, without added vertices.

Holes are joined to the outer ring by bridges (shortest interior segments), the merged ring is
ear-clipped taking the best-shaped ear first, and Lawson edge flips then turn the result into the
constrained Delaunay triangulation (boundary and hole edges never flip), which maximises the
smallest angle for the given vertices. Meant for the few dozen vertices of a low-poly outline.
"""

from __future__ import annotations

import numpy as np

from .polygon import oriented, points_in_polygon, segments_intersect

_EPS = 1e-12


def _cross(o: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    return float((a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0]))


def _in_wedge(p: np.ndarray, prev: np.ndarray, nxt: np.ndarray, direction: np.ndarray) -> bool:
    """Is ``direction`` from vertex p inside the region's corner (prev, p, nxt) of a CCW ring?"""
    tb = np.arctan2(*(nxt - p)[::-1])
    ta = np.arctan2(*(prev - p)[::-1])
    td = np.arctan2(direction[1], direction[0])
    two_pi = 2 * np.pi
    return (td - tb) % two_pi < (ta - tb) % two_pi


def _bridge_holes(verts: np.ndarray, outer_idx: list[int], holes_idx: list[list[int]],
                  outer: np.ndarray, holes: list[np.ndarray]) -> list[int]:
    """One ring of vertex indices that visits the outer ring and every hole, joined by bridges."""
    ring = list(outer_idx)
    all_edges_a = np.concatenate([verts[r] for r in [outer_idx] + holes_idx])
    all_edges_b = np.concatenate([verts[np.roll(r, -1)] for r in [outer_idx] + holes_idx])
    bridges_a, bridges_b = [], []
    order = sorted(range(len(holes_idx)), key=lambda h: -verts[holes_idx[h]][:, 0].max())
    for h in order:
        hole = holes_idx[h]
        hv = verts[hole]
        rv = verts[ring]
        d = np.linalg.norm(hv[:, None, :] - rv[None, :, :], axis=-1)
        done = False
        for flat in np.argsort(d, axis=None):
            hi, ri = np.unravel_index(flat, d.shape)
            a, b = hv[hi], rv[ri]
            if np.linalg.norm(a - b) < _EPS:
                continue
            # the bridge must not cross any boundary edge or earlier bridge, except at its ends
            ea = np.concatenate([all_edges_a] + ([np.array(bridges_a)] if bridges_a else []))
            eb = np.concatenate([all_edges_b] + ([np.array(bridges_b)] if bridges_b else []))
            shares = (np.linalg.norm(ea - a, axis=1) < _EPS) | (np.linalg.norm(eb - a, axis=1) < _EPS) | \
                     (np.linalg.norm(ea - b, axis=1) < _EPS) | (np.linalg.norm(eb - b, axis=1) < _EPS)
            hit = segments_intersect(a[None], b[None], ea[~shares], eb[~shares])
            if hit.any():
                continue
            mid = 0.5 * (a + b)
            if not points_in_polygon(mid[None], outer, holes)[0]:
                continue
            # which occurrence of the ring vertex (it can appear twice after earlier bridges)
            target = ring[ri]
            positions = [i for i, v in enumerate(ring) if v == target]
            pos = next((i for i in positions
                        if _in_wedge(verts[target], verts[ring[i - 1]], verts[ring[(i + 1) % len(ring)]], a - b)),
                       None)
            if pos is None:
                continue
            loop = [hole[(hi + k) % len(hole)] for k in range(len(hole))] + [hole[hi]]
            ring = ring[:pos + 1] + loop + ring[pos:]
            bridges_a.append(a)
            bridges_b.append(b)
            done = True
            break
        if not done:
            raise ValueError("no bridge found from a hole to the outer boundary")
    return ring


def _triangle_quality(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> float:
    """Smallest angle of the triangle, radians."""
    def ang(p, q, r):
        u, v = q - p, r - p
        return np.arctan2(abs(u[0] * v[1] - u[1] * v[0]), u @ v)
    return float(min(ang(a, b, c), ang(b, c, a), ang(c, a, b)))


def _ear_clip(verts: np.ndarray, ring: list[int]) -> list[tuple[int, int, int]]:
    ring = list(ring)
    tris: list[tuple[int, int, int]] = []
    scale = max(float(np.ptp(verts, axis=0).max()), 1e-9)
    eps = 1e-12 * scale * scale

    def ear_score(i: int) -> float:
        m = len(ring)
        ia, ib, ic = ring[i - 1], ring[i], ring[(i + 1) % m]
        a, b, c = verts[ia], verts[ib], verts[ic]
        if _cross(a, b, c) <= eps:
            return -1.0
        others = np.array([v for v in ring if v not in (ia, ib, ic)], dtype=np.int64)
        if len(others):
            p = verts[others]
            # also skip other vertices sitting exactly on a corner (duplicates of the same point)
            on_corner = (np.linalg.norm(p - a, axis=1) < 1e-12 * scale) | \
                        (np.linalg.norm(p - b, axis=1) < 1e-12 * scale) | \
                        (np.linalg.norm(p - c, axis=1) < 1e-12 * scale)
            p = p[~on_corner]
            d1 = (b[0] - a[0]) * (p[:, 1] - a[1]) - (b[1] - a[1]) * (p[:, 0] - a[0])
            d2 = (c[0] - b[0]) * (p[:, 1] - b[1]) - (c[1] - b[1]) * (p[:, 0] - b[0])
            d3 = (a[0] - c[0]) * (p[:, 1] - c[1]) - (a[1] - c[1]) * (p[:, 0] - c[0])
            if ((d1 >= -eps) & (d2 >= -eps) & (d3 >= -eps)).any():
                return -1.0
        return _triangle_quality(a, b, c)

    scores = [ear_score(i) for i in range(len(ring))]
    while len(ring) > 3:
        i = int(np.argmax(scores))
        if scores[i] < 0:
            # numerically stuck: clip the most convex corner
            m = len(ring)
            conv = [_cross(verts[ring[k - 1]], verts[ring[k]], verts[ring[(k + 1) % m]]) for k in range(m)]
            i = int(np.argmax(conv))
        m = len(ring)
        tris.append((ring[i - 1], ring[i], ring[(i + 1) % m]))
        del ring[i]
        del scores[i]
        m -= 1
        for k in ((i - 1) % m, i % m):
            scores[k] = ear_score(k)
    if len(ring) == 3:
        tris.append((ring[0], ring[1], ring[2]))
    return tris


def _in_circle(a: np.ndarray, b: np.ndarray, c: np.ndarray, d: np.ndarray) -> float:
    """> 0 when d lies inside the circumcircle of the CCW triangle abc."""
    m = np.array([[a[0] - d[0], a[1] - d[1], (a[0] - d[0]) ** 2 + (a[1] - d[1]) ** 2],
                  [b[0] - d[0], b[1] - d[1], (b[0] - d[0]) ** 2 + (b[1] - d[1]) ** 2],
                  [c[0] - d[0], c[1] - d[1], (c[0] - d[0]) ** 2 + (c[1] - d[1]) ** 2]])
    return float(np.linalg.det(m))


def _lawson_flips(verts: np.ndarray, tris: list[tuple[int, int, int]], constrained: set[frozenset]) -> list:
    tris = [tuple(t) for t in tris]
    scale = max(float(np.ptp(verts, axis=0).max()), 1e-9)
    for _ in range(10 * len(tris) + 10):
        edge_map: dict[frozenset, list[tuple[int, int]]] = {}
        for t, (a, b, c) in enumerate(tris):
            for u, v, w in ((a, b, c), (b, c, a), (c, a, b)):
                edge_map.setdefault(frozenset((u, v)), []).append((t, w))
        flipped = False
        for e, sides in edge_map.items():
            if len(sides) != 2 or e in constrained:
                continue
            (t1, c), (t2, d) = sides
            a, b = (v for v in tris[t1] if v != c)
            # orient: (a, b, c) CCW in t1
            if tris[t1].index(a) != (tris[t1].index(c) + 1) % 3:
                a, b = b, a
            A, B, C, D = verts[a], verts[b], verts[c], verts[d]
            if _in_circle(A, B, C, D) <= 1e-12 * scale ** 4:
                continue
            # the quad a, d, b, c must be strictly convex for the flip to be valid
            if _cross(A, D, C) <= 0 or _cross(D, B, C) <= 0:
                continue
            tris[t1] = (a, d, c)
            tris[t2] = (d, b, c)
            flipped = True
            break
        if not flipped:
            break
    return tris


def triangulate_polygon(outer: np.ndarray, holes: list[np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Triangulate a simple polygon (outer ring + holes, (K, 2) metres, any orientation).

    Returns (vertices (V, 2) float64: the outer ring's vertices then each hole's, counter-clockwise
    outer / clockwise holes; faces (F, 3) int64, counter-clockwise). Uses only the given vertices."""
    outer = oriented(np.asarray(outer, float), ccw=True)
    holes = [oriented(np.asarray(h, float), ccw=False) for h in (holes or [])]
    verts = np.concatenate([outer] + holes) if holes else outer.copy()
    outer_idx = list(range(len(outer)))
    holes_idx, start = [], len(outer)
    for h in holes:
        holes_idx.append(list(range(start, start + len(h))))
        start += len(h)
    ring = _bridge_holes(verts, outer_idx, holes_idx, outer, holes) if holes else outer_idx
    tris = _ear_clip(verts, ring)
    constrained = set()
    for r in [outer_idx] + holes_idx:
        for k in range(len(r)):
            constrained.add(frozenset((r[k], r[(k + 1) % len(r)])))
    tris = _lawson_flips(verts, tris, constrained)
    faces = np.array(tris, dtype=np.int64).reshape(-1, 3)
    a, b, c = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    area2 = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    faces = faces[area2 > 0]
    return verts, faces
