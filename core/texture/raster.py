"""A small renderer for plane meshes: which plane each pixel sees, at what depth and where on the
plane. Used for occlusion tests while baking and for textured previews.

Each mesh's triangles are clipped to the view frustum and filled with OpenCV to find candidate
pixels; every candidate's ray is then intersected with the plane exactly and kept only where the
hit lies inside the plane's polygon (pixel centres, exact coverage) and in front of what is
already there. Cameras: OpenCV axes, pose camera-to-world, K in pixels with pixel centres at +0.5.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..mesh.polygon import points_in_polygon

#: nearest depth drawn, metres
NEAR_M = 0.01
#: the frustum used for clipping is this many pixels larger than the image on each side
_CLIP_MARGIN_PX = 2.0


@dataclass(frozen=True)
class MeshFrame:
    """The 2-D frame a plane mesh's ``uv_metric`` lives in: world = origin + a*u_axis + b*v_axis.
    front: (3,) unit normal of the side its faces look to (counter-clockwise seen from there)."""

    origin: np.ndarray
    u_axis: np.ndarray
    v_axis: np.ndarray
    front: np.ndarray

    def to_2d(self, points_world: np.ndarray) -> np.ndarray:
        rel = np.asarray(points_world, float).reshape(-1, 3) - self.origin
        return np.stack([rel @ self.u_axis, rel @ self.v_axis], axis=1)


def mesh_frame(mesh) -> MeshFrame:
    """Recover the plane frame of a PlaneMesh from its vertices and ``uv_metric`` (exact for the
    affine map between them)."""
    uvm = np.asarray(mesh.uv_metric, float)
    A = np.c_[np.ones(len(uvm)), uvm]
    coef, *_ = np.linalg.lstsq(A, np.asarray(mesh.vertices, float), rcond=None)
    origin, u, v = coef[0], coef[1], coef[2]
    n = np.cross(u, v)
    n /= max(np.linalg.norm(n), 1e-12)
    f = np.asarray(mesh.faces)
    if len(f):
        a, b, c = uvm[f[:, 0]], uvm[f[:, 1]], uvm[f[:, 2]]
        area2 = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
        if area2.sum() < 0:
            n = -n
    return MeshFrame(origin=origin, u_axis=u, v_axis=v, front=n)


def mesh_rings_2d(mesh, frame: MeshFrame) -> tuple[np.ndarray, list[np.ndarray]]:
    """The mesh's main outline (outer, holes) in its 2-D frame."""
    return mesh_parts_2d(mesh, frame)[0]


def mesh_parts_2d(mesh, frame: MeshFrame) -> list[tuple[np.ndarray, list[np.ndarray]]]:
    """Every part's outline (outer, holes) in the mesh's 2-D frame, the main part first."""
    parts = []
    for loops in getattr(mesh, "part_outlines", [mesh.outline] if mesh.outline else []):
        rings = [frame.to_2d(r) for r in loops]
        if rings:
            parts.append((rings[0], rings[1:]))
    if not parts:  # no outline: fall back to the triangles' convex hull
        hull = cv2.convexHull(np.asarray(mesh.uv_metric, np.float32)).reshape(-1, 2).astype(float)
        parts = [(hull, [])]
    return parts


def clip_polygon(poly: np.ndarray, planes: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman in 3-D: keep where planes[:, :3] . p + planes[:, 3] >= 0 for all planes."""
    for pl in planes:
        if len(poly) == 0:
            break
        s = poly @ pl[:3] + pl[3]
        out = []
        for k in range(len(poly)):
            a, b, sa, sb = poly[k], poly[(k + 1) % len(poly)], s[k], s[(k + 1) % len(poly)]
            if sa >= 0:
                out.append(a)
            if (sa >= 0) != (sb >= 0):
                out.append(a + (sa / (sa - sb)) * (b - a))
        poly = np.array(out).reshape(-1, 3)
    return poly


def frustum_planes(K: np.ndarray, width: int, height: int) -> np.ndarray:
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    m = _CLIP_MARGIN_PX
    # x_pix = fx * X / Z + cx >= -m  <=>  fx X + (cx + m) Z >= 0, etc.
    return np.array([
        [0, 0, 1, -NEAR_M],
        [fx, 0, cx + m, 0],
        [-fx, 0, width + m - cx, 0],
        [0, fy, cy + m, 0],
        [0, -fy, height + m - cy, 0],
    ], float)


@dataclass
class PlaneRender:
    """depth: (h, w) float32 metres along the camera z axis (inf = no plane); index: (h, w) int32
    index into the mesh list (-1 = none); coords: (h, w, 2) float32 plane coords (metres, the
    mesh's uv_metric frame) of the hit, valid where index >= 0 (only when asked for);
    back: (M,) bool per mesh, the camera sees the back of that plane."""

    depth: np.ndarray
    index: np.ndarray
    coords: np.ndarray | None
    back: np.ndarray


def render_planes(meshes: list, K: np.ndarray, pose: np.ndarray, width: int, height: int,
                  frames: list[MeshFrame] | None = None, with_coords: bool = False) -> PlaneRender:
    """Ray-cast the plane meshes from a camera (pose camera-to-world, OpenCV axes)."""
    K = np.asarray(K, float)
    R, c = np.asarray(pose, float)[:3, :3], np.asarray(pose, float)[:3, 3]
    depth = np.full((height, width), np.inf, np.float32)
    index = np.full((height, width), -1, np.int32)
    back = np.zeros(len(meshes), bool)
    clip = frustum_planes(K, width, height)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    frames = frames or [mesh_frame(m) for m in meshes]
    erode_k = np.ones((3, 3), np.uint8)
    for mi, (mesh, fr) in enumerate(zip(meshes, frames)):
        if len(mesh.faces) == 0:
            continue
        vc = (np.asarray(mesh.vertices, float) - c) @ R  # camera coords
        if (vc[:, 2] < NEAR_M).all():
            continue
        n_c = fr.front @ R
        o_c = (fr.origin - c) @ R
        dist = float(o_c @ n_c)  # plane: n_c . X = dist
        if abs(dist) < 1e-9:
            continue  # the camera lies in the plane: it sees the plane edge-on
        back[mi] = dist > 0
        polys = []
        tris = np.asarray(mesh.faces)
        side = vc[tris] @ clip[:, :3].T + clip[:, 3]                      # (F, 3 corners, 5 planes)
        inside = (side >= 0).all(axis=(1, 2))      # the whole triangle in the frustum: nothing to clip
        outside = (side < 0).all(axis=1).any(axis=1)  # all corners beyond one plane: nothing left
        if inside.any():
            t3 = vc[tris[inside]]
            polys.extend(np.stack([fx * t3[..., 0] / t3[..., 2] + cx - 0.5,
                                   fy * t3[..., 1] / t3[..., 2] + cy - 0.5], axis=-1))
        for tri in tris[~inside & ~outside]:
            poly = clip_polygon(vc[tri], clip)
            if len(poly) >= 3:
                polys.append(np.stack([fx * poly[:, 0] / poly[:, 2] + cx - 0.5,
                                       fy * poly[:, 1] / poly[:, 2] + cy - 0.5], axis=1))
        if not polys:
            continue
        allp = np.concatenate(polys)
        x0 = int(np.clip(np.floor(allp[:, 0].min()) - 1, 0, width - 1))
        y0 = int(np.clip(np.floor(allp[:, 1].min()) - 1, 0, height - 1))
        x1 = int(np.clip(np.ceil(allp[:, 0].max()) + 2, 1, width))
        y1 = int(np.clip(np.ceil(allp[:, 1].max()) + 2, 1, height))
        if x1 <= x0 or y1 <= y0:
            continue
        sub = np.zeros((y1 - y0, x1 - x0), np.uint8)
        for px in polys:
            cv2.fillConvexPoly(sub, np.round((px - [x0, y0]) * 16).astype(np.int32), 1,
                               lineType=cv2.LINE_8, shift=4)
        # inverse depth is linear in the pixel coordinates: 1/t = (n_c . r) / dist
        xs = ((np.arange(x0, x1, dtype=np.float32) + 0.5 - cx) / fx)[None, :]
        ys = ((np.arange(y0, y1, dtype=np.float32) + 0.5 - cy) / fy)[:, None]
        inv_t = (n_c[0] * xs + n_c[1] * ys + n_c[2]) / dist
        with np.errstate(divide="ignore"):
            t = np.where(inv_t > 0, 1.0 / inv_t, np.inf).astype(np.float32)
        # pixels within a pixel of the filled area's edge get the exact pixel-centre test in
        # plane coords; the rest of the filled area is inside for sure
        grown = cv2.dilate(sub, erode_k)
        band = grown & ~cv2.erode(sub, erode_k, borderType=cv2.BORDER_CONSTANT, borderValue=0)
        sub = grown
        finite = np.isfinite(t)  # t is inf where the ray misses the plane
        by, bx = np.nonzero((band > 0) & finite)
        sub[(band > 0) & ~finite] = 0
        if len(by):
            p2 = _plane_coords(bx + x0, by + y0, t[by, bx], fx, fy, cx, cy, o_c, fr.u_axis @ R, fr.v_axis @ R)
            inside = np.zeros(len(p2), bool)
            for outer, holes in mesh_parts_2d(mesh, fr):
                inside |= points_in_polygon(p2, outer, holes)
            sub[by[~inside], bx[~inside]] = 0
        dsub = depth[y0:y1, x0:x1]
        closer = (sub > 0) & (t > NEAR_M) & (t < dsub)
        dsub[closer] = t[closer]
        index[y0:y1, x0:x1][closer] = mi
    coords = None
    if with_coords:
        coords = np.zeros((height, width, 2), np.float32)
        for mi, fr in enumerate(frames):
            ys, xs = np.nonzero(index == mi)
            if len(ys):
                o_c = (fr.origin - c) @ R
                coords[ys, xs] = _plane_coords(xs, ys, depth[ys, xs], fx, fy, cx, cy, o_c,
                                               fr.u_axis @ R, fr.v_axis @ R)
    return PlaneRender(depth=depth, index=index, coords=coords, back=back)


def _plane_coords(xs, ys, t, fx, fy, cx, cy, o_c, u_c, v_c) -> np.ndarray:
    """Plane coords (N, 2) of the hits at depth t of the rays through pixels (xs, ys)."""
    rays = np.stack([(xs + 0.5 - cx) / fx, (ys + 0.5 - cy) / fy, np.ones(len(xs))], axis=1)
    hit = rays * np.asarray(t, float)[:, None] - o_c
    return np.stack([hit @ u_c, hit @ v_c], axis=1)
