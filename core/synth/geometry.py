"""Polygon and mesh helpers for the synthetic scenes (pure numpy).

A planar face is described in its own 2D frame: a point ``origin`` (3,) and two
orthonormal in-plane axes ``e1``, ``e2`` (3,) with ``e1 x e2`` = the face normal
(the side the face is seen from). 2D polygons are (K, 2) arrays in metres in that
frame; the outer boundary is counter-clockwise (seen from the normal side), holes
are clockwise. Meshing supports convex polygons without holes (fan) and
rectilinear polygons (every edge parallel to e1 or e2) with or without holes
(slab decomposition into rectangles); every face the generator builds is one of
the two.
"""

from __future__ import annotations

import numpy as np

_AXIS_TOL = 1e-9


def signed_area(poly2d: np.ndarray) -> float:
    """Shoelace area of a 2D polygon (m^2), positive when counter-clockwise."""
    p = np.asarray(poly2d, dtype=np.float64)
    x, y = p[:, 0], p[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


def orient(poly2d: np.ndarray, ccw: bool) -> np.ndarray:
    """The polygon with its vertex order set to counter-clockwise (ccw=True) or clockwise."""
    p = np.asarray(poly2d, dtype=np.float64)
    return p if (signed_area(p) > 0) == ccw else p[::-1].copy()


def polygon_area(outer: np.ndarray, holes: list[np.ndarray] = ()) -> float:
    """Area (m^2) of a polygon with holes."""
    return abs(signed_area(outer)) - sum(abs(signed_area(h)) for h in holes)


def polygon_centroid(outer: np.ndarray, holes: list[np.ndarray] = ()) -> np.ndarray:
    """Area centroid (2,) of a polygon with holes."""
    def moments(p):
        p = orient(p, True)
        x, y = p[:, 0], p[:, 1]
        xn, yn = np.roll(x, -1), np.roll(y, -1)
        cross = x * yn - xn * y
        a = 0.5 * cross.sum()
        return a, np.array([((x + xn) * cross).sum(), ((y + yn) * cross).sum()]) / 6.0
    a, m = moments(outer)
    for h in holes:
        ah, mh = moments(h)
        a, m = a - ah, m - mh
    return m / a


def polygon_edges(outer: np.ndarray, holes: list[np.ndarray] = ()) -> np.ndarray:
    """(E, 4) edges [x1, y1, x2, y2] of the outer boundary and all holes."""
    rows = []
    for p in [outer, *holes]:
        p = np.asarray(p, dtype=np.float64)
        q = np.roll(p, -1, axis=0)
        rows.append(np.concatenate([p, q], axis=1))
    return np.concatenate(rows, axis=0)


def points_in_polygon(points2d: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Even-odd inclusion of (M, 2) points in the polygon given by ``polygon_edges`` -> (M,) bool.

    Holes need no special treatment: the crossing parity handles them.
    """
    a = points2d[:, 0:1]
    b = points2d[:, 1:2]
    x1, y1, x2, y2 = (edges[None, :, k] for k in range(4))
    straddle = (y1 > b) != (y2 > b)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_cross = x1 + (b - y1) * (x2 - x1) / (y2 - y1)
    crossings = straddle & (a < x_cross)
    return (np.count_nonzero(crossings, axis=1) % 2) == 1


def is_convex(poly2d: np.ndarray) -> bool:
    """True when the (counter-clockwise) polygon is convex (collinear vertices allowed)."""
    p = orient(poly2d, True)
    d1 = np.roll(p, -1, axis=0) - p
    d2 = np.roll(d1, -1, axis=0)
    cross = d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]
    return bool(np.all(cross >= -1e-12))


def is_rectilinear(polys: list[np.ndarray]) -> bool:
    """True when every edge of every polygon is parallel to one of the 2D axes."""
    for p in polys:
        d = np.roll(p, -1, axis=0) - p
        if np.any((np.abs(d[:, 0]) > _AXIS_TOL) & (np.abs(d[:, 1]) > _AXIS_TOL)):
            return False
    return True


def _rectangles_of_rectilinear(outer: np.ndarray, holes: list[np.ndarray]) -> list[tuple[float, float, float, float]]:
    """Split a rectilinear polygon with holes into rectangles (x0, x1, y0, y1) by vertical slabs."""
    polys = [np.asarray(p, dtype=np.float64) for p in [outer, *holes]]
    xs = np.unique(np.concatenate([p[:, 0] for p in polys]))
    edges = polygon_edges(outer, holes)
    horizontal = edges[np.abs(edges[:, 1] - edges[:, 3]) <= _AXIS_TOL]
    lo_x = np.minimum(horizontal[:, 0], horizontal[:, 2])
    hi_x = np.maximum(horizontal[:, 0], horizontal[:, 2])
    rects: list[tuple[float, float, float, float]] = []
    open_runs: dict[tuple[float, float], float] = {}  # (y0, y1) -> x where the run started
    for x0, x1 in zip(xs[:-1], xs[1:]):
        xm = 0.5 * (x0 + x1)
        ys = np.sort(horizontal[(lo_x < xm) & (hi_x > xm), 1])
        runs = {(float(ys[k]), float(ys[k + 1])) for k in range(0, len(ys) - 1, 2) if ys[k + 1] > ys[k]}
        for run in list(open_runs):  # close runs that do not continue into this slab
            if run not in runs:
                rects.append((open_runs.pop(run), float(x0), run[0], run[1]))
        for run in runs:
            open_runs.setdefault(run, float(x0))
    for run, start in open_runs.items():
        rects.append((start, float(xs[-1]), run[0], run[1]))
    return rects


def triangulate(outer: np.ndarray, holes: list[np.ndarray] = ()) -> tuple[np.ndarray, np.ndarray]:
    """Triangles covering a face polygon exactly.

    Returns (V, 2) vertices and (T, 3) int64 triangles, counter-clockwise in 2D (so
    counter-clockwise seen from the face normal). Raises ValueError for shapes that
    are neither convex-without-holes nor rectilinear.
    """
    outer = orient(outer, True)
    holes = [orient(h, False) for h in holes]
    if not holes and is_convex(outer):
        n = len(outer)
        tris = np.stack([np.zeros(n - 2, np.int64), np.arange(1, n - 1), np.arange(2, n)], axis=1)
        return outer.copy(), tris
    if not is_rectilinear([outer, *holes]):
        raise ValueError("only convex polygons or rectilinear polygons (with holes) can be meshed")
    rects = _rectangles_of_rectilinear(outer, holes)
    verts = np.array([[[x0, y0], [x1, y0], [x1, y1], [x0, y1]] for x0, x1, y0, y1 in rects], dtype=np.float64)
    verts = verts.reshape(-1, 2)
    base = 4 * np.arange(len(rects))[:, None]
    tris = np.concatenate([base + np.array([0, 1, 2]), base + np.array([0, 2, 3])], axis=0)
    return verts, tris.astype(np.int64)


def to_3d(points2d: np.ndarray, origin: np.ndarray, e1: np.ndarray, e2: np.ndarray) -> np.ndarray:
    """(K, 2) face coordinates -> (K, 3) world points origin + a e1 + b e2."""
    p = np.asarray(points2d, dtype=np.float64)
    return origin[None, :] + p[:, 0:1] * e1[None, :] + p[:, 1:2] * e2[None, :]


def plane_basis(normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """In-plane axes (e1, e2) with e1 x e2 = normal: e2 points up for vertical planes."""
    n = np.asarray(normal, dtype=np.float64)
    n = n / np.linalg.norm(n)
    z = np.array([0.0, 0.0, 1.0])
    if abs(n[2]) > 0.999:
        e1 = np.array([1.0, 0.0, 0.0])
        e2 = np.cross(n, e1)
        e2 /= np.linalg.norm(e2)
        e1 = np.cross(e2, n)
        return e1, e2
    e1 = np.cross(z, n)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(n, e1)


def clip_polygon_near(points_cam: np.ndarray, near: float) -> np.ndarray:
    """Sutherland-Hodgman clip of a 3D polygon (camera frame) to z >= near; (K', 3), maybe empty."""
    out = []
    n = len(points_cam)
    for i in range(n):
        p, q = points_cam[i], points_cam[(i + 1) % n]
        p_in, q_in = p[2] >= near, q[2] >= near
        if p_in:
            out.append(p)
        if p_in != q_in:
            s = (near - p[2]) / (q[2] - p[2])
            out.append(p + s * (q - p))
    return np.array(out, dtype=np.float64).reshape(-1, 3)


def rotation_z(angle_rad: float) -> np.ndarray:
    """3x3 rotation about +z."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotation_axis_angle(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    """3x3 rotation about a unit axis (Rodrigues)."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle_rad) * K + (1 - np.cos(angle_rad)) * (K @ K)


def convex_polygons_overlap(a: np.ndarray, b: np.ndarray, margin: float = 0.0) -> bool:
    """Separating-axis test of two convex 2D polygons; they overlap when closer than ``margin``."""
    for poly in (a, b):
        d = np.roll(poly, -1, axis=0) - poly
        normals = np.stack([-d[:, 1], d[:, 0]], axis=1)
        normals /= np.linalg.norm(normals, axis=1, keepdims=True) + 1e-300
        pa, pb = a @ normals.T, b @ normals.T
        if np.any((pa.max(axis=0) + margin <= pb.min(axis=0)) | (pb.max(axis=0) + margin <= pa.min(axis=0))):
            return False
    return True


def oriented_rect(center: np.ndarray, half: np.ndarray, yaw_rad: float) -> np.ndarray:
    """(4, 2) counter-clockwise corners of a rectangle with half sizes (hx, hy) turned by yaw."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    R = np.array([[c, -s], [s, c]])
    corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], dtype=np.float64) * np.asarray(half, float)
    return corners @ R.T + np.asarray(center, float)


def circle_polygon(center: np.ndarray, radius: float, n: int = 12) -> np.ndarray:
    """(n, 2) counter-clockwise polygon circumscribing a circle."""
    ang = np.arange(n) * 2 * np.pi / n
    r = radius / np.cos(np.pi / n)
    return np.asarray(center, float) + r * np.stack([np.cos(ang), np.sin(ang)], axis=1)


def point_segment_distances(points: np.ndarray, segs: np.ndarray) -> np.ndarray:
    """(M, S) distances from (M, 2) points to (S, 4) segments [x1, y1, x2, y2]."""
    a = segs[None, :, 0:2]
    d = segs[None, :, 2:4] - a
    rel = points[:, None, :] - a
    t = np.clip(np.einsum("msk,msk->ms", rel, np.broadcast_to(d, rel.shape))
                / np.maximum((d ** 2).sum(-1), 1e-300), 0.0, 1.0)
    return np.linalg.norm(rel - t[..., None] * d, axis=-1)


def segment_distances(segs_a: np.ndarray, segs_b: np.ndarray) -> np.ndarray:
    """(A, B) distances between 2D segments (rows [x1, y1, x2, y2]); 0 where they cross."""
    d = np.minimum(
        np.minimum(point_segment_distances(segs_a[:, 0:2], segs_b), point_segment_distances(segs_a[:, 2:4], segs_b)),
        np.minimum(point_segment_distances(segs_b[:, 0:2], segs_a), point_segment_distances(segs_b[:, 2:4], segs_a)).T,
    )
    p, r = segs_a[:, None, 0:2], segs_a[:, None, 2:4] - segs_a[:, None, 0:2]
    q, s = segs_b[None, :, 0:2], segs_b[None, :, 2:4] - segs_b[None, :, 0:2]
    cross = lambda u, v: u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]
    rxs = cross(r, s)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = cross(q - p, s) / rxs
        u = cross(q - p, r) / rxs
    crossing = (np.abs(rxs) > 1e-15) & (t > 0) & (t < 1) & (u > 0) & (u < 1)
    return np.where(crossing, 0.0, d)
