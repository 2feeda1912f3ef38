"""Exact depth, plane-id and normal images of a layout by numpy ray casting.

One ray per pixel centre: pixel (col, row) is at image coordinates (col + 0.5, row + 0.5)
(the project's convention), ray direction K^-1 [u, v, 1] in camera axes (OpenCV), so the
ray parameter is the z-depth. Planar faces are intersected analytically (their plane,
then an even-odd point-in-polygon test in the face's 2D frame, holes included); clutter
triangles by a vectorised Moller-Trumbore test over each triangle's pixel bounding box.
Both are exact up to float64 rounding and use the same geometry the renderer meshes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .geometry import clip_polygon_near, points_in_polygon

NEAR_M = 0.02
_PAIR_CHUNK = 2_000_000


@dataclass
class RaycastScene:
    """The layout as arrays: planes (P) and clutter triangles (T), world metres."""

    plane_ids: np.ndarray       # (P,) int64, >= 1
    normals: np.ndarray         # (P, 3)
    offsets: np.ndarray         # (P,)
    origins: np.ndarray         # (P, 3)
    e1: np.ndarray              # (P, 3)
    e2: np.ndarray              # (P, 3)
    edges: list[np.ndarray]     # P x (E, 4) polygon edges in the face frame
    outlines: list[np.ndarray]  # P x (K, 3) outer boundary (for bounding boxes)
    tri: np.ndarray             # (T, 3, 3) clutter triangles
    tri_normals: np.ndarray     # (T, 3) unit, outward
    tri_clutter: np.ndarray     # (T,) index of the clutter object each triangle belongs to

    @classmethod
    def from_layout(cls, layout) -> "RaycastScene":
        faces = layout.faces
        if layout.clutter:
            tri = np.concatenate([c.vertices[c.faces] for c in layout.clutter], axis=0)
            tri_clutter = np.concatenate([np.full(len(c.faces), i) for i, c in enumerate(layout.clutter)])
        else:
            tri = np.zeros((0, 3, 3))
            tri_clutter = np.zeros(0, np.int64)
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]) if len(tri) else np.zeros((0, 3))
        n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
        return cls(
            plane_ids=np.array([f.id for f in faces], dtype=np.int64),
            normals=np.array([f.normal for f in faces]).reshape(-1, 3),
            offsets=np.array([f.offset for f in faces]),
            origins=np.array([f.origin for f in faces]).reshape(-1, 3),
            e1=np.array([f.e1 for f in faces]).reshape(-1, 3),
            e2=np.array([f.e2 for f in faces]).reshape(-1, 3),
            edges=[f.edges for f in faces],
            outlines=[f.polygon3d() for f in faces],
            tri=tri,
            tri_normals=n,
            tri_clutter=tri_clutter.astype(np.int64),
        )


@dataclass
class RaycastResult:
    """Per pixel: z-depth (metres, 0 = no hit), plane id (0 = clutter or nothing), unit normal in
    world axes facing the camera's side as built, and whether the hit was on a face's back side."""

    depth: np.ndarray      # (H, W) float64
    plane_id: np.ndarray   # (H, W) int64
    normal: np.ndarray     # (H, W, 3) float64
    backface: np.ndarray   # (H, W) bool
    hit_clutter: np.ndarray  # (H, W) bool
    triangle: np.ndarray   # (H, W) int64 clutter triangle index, -1 where no clutter was hit

    def cos_incidence(self, rays_world: np.ndarray) -> np.ndarray:
        """|cos| of the angle between each pixel's ray and the surface normal."""
        d = rays_world / np.linalg.norm(rays_world, axis=-1, keepdims=True)
        return np.abs(np.einsum("hwk,hwk->hw", d, self.normal))


def pixel_rays(K: np.ndarray, width: int, height: int) -> np.ndarray:
    """(H, W, 3) camera-frame ray directions with z = 1 through the pixel centres."""
    u = (np.arange(width) + 0.5 - K[0, 2]) / K[0, 0]
    v = (np.arange(height) + 0.5 - K[1, 2]) / K[1, 1]
    uu, vv = np.meshgrid(u, v)
    skew = K[0, 1] / K[0, 0]
    return np.stack([uu - skew * vv, vv, np.ones_like(uu)], axis=-1)


def _pixel_box(points_cam: np.ndarray, K: np.ndarray, width: int, height: int, near: float):
    """Pixel index ranges (c0, c1, r0, r1) inclusive whose centres can see the clipped polygon; None if none."""
    clipped = clip_polygon_near(points_cam, near)
    if len(clipped) == 0:
        return None
    u = K[0, 0] * clipped[:, 0] / clipped[:, 2] + K[0, 1] * clipped[:, 1] / clipped[:, 2] + K[0, 2]
    v = K[1, 1] * clipped[:, 1] / clipped[:, 2] + K[1, 2]
    c0 = max(0, int(np.ceil(u.min() - 0.5)) - 1)
    c1 = min(width - 1, int(np.floor(u.max() - 0.5)) + 1)
    r0 = max(0, int(np.ceil(v.min() - 0.5)) - 1)
    r1 = min(height - 1, int(np.floor(v.max() - 0.5)) + 1)
    if c0 > c1 or r0 > r1:
        return None
    return c0, c1, r0, r1


def raycast(scene: RaycastScene, K: np.ndarray, pose: np.ndarray, width: int, height: int,
            two_sided: bool = False, near: float = NEAR_M) -> RaycastResult:
    """Ray-cast one view. ``pose`` is 4x4 camera-to-world (OpenCV axes).

    two_sided=False skips faces whose back is towards the camera (they can never be the
    first hit in a closed scene); two_sided=True intersects them too and flags such hits
    in ``backface`` (used by tests to prove the scene is closed).
    """
    R, c = pose[:3, :3], pose[:3, 3]
    rays_cam = pixel_rays(K, width, height)
    rays = rays_cam @ R.T
    depth = np.full((height, width), np.inf)
    pid = np.zeros((height, width), np.int64)
    normal = np.zeros((height, width, 3))
    back = np.zeros((height, width), bool)
    clutter = np.zeros((height, width), bool)
    tri_hit = np.full((height, width), -1, np.int64)
    side = scene.normals @ c + scene.offsets  # > 0: the camera is on the visible side
    for k in range(len(scene.plane_ids)):
        if not two_sided and side[k] <= 0:
            continue
        box = _pixel_box((scene.outlines[k] - c) @ R, K, width, height, near)
        if box is None:
            continue
        c0, c1, r0, r1 = box
        d = rays[r0:r1 + 1, c0:c1 + 1]
        n = scene.normals[k]
        denom = d @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            t = -side[k] / denom
        cur = depth[r0:r1 + 1, c0:c1 + 1]
        cand = np.isfinite(t) & (t > near) & (t < cur)
        if not cand.any():
            continue
        rr, cc = np.nonzero(cand)
        tt = t[rr, cc]
        rel0 = c - scene.origins[k]
        dd = d[rr, cc]
        ab = np.stack([rel0 @ scene.e1[k] + tt * (dd @ scene.e1[k]), rel0 @ scene.e2[k] + tt * (dd @ scene.e2[k])], 1)
        inside = points_in_polygon(ab, scene.edges[k])
        if not inside.any():
            continue
        rr, cc, tt = rr[inside], cc[inside], tt[inside]
        cur[rr, cc] = tt
        pid[r0:r1 + 1, c0:c1 + 1][rr, cc] = scene.plane_ids[k]
        normal[r0:r1 + 1, c0:c1 + 1][rr, cc] = n
        back[r0:r1 + 1, c0:c1 + 1][rr, cc] = side[k] <= 0
    if len(scene.tri):
        _raycast_triangles(scene, K, R, c, rays, width, height, near, depth, pid, normal, back, clutter, tri_hit,
                           two_sided)
    depth[~np.isfinite(depth)] = 0.0
    return RaycastResult(depth, pid, normal, back, clutter, tri_hit)


def _raycast_triangles(scene, K, R, c, rays, width, height, near, depth, pid, normal, back, clutter, tri_hit,
                       two_sided):
    tri_cam = (scene.tri - c) @ R  # (T, 3, 3)
    facing = np.einsum("tk,tk->t", scene.tri_normals, c - scene.tri[:, 0]) > 0
    z = tri_cam[..., 2]
    keep = (z.max(axis=1) >= near) & (facing | two_sided)
    idx_all = np.nonzero(keep)[0]
    if len(idx_all) == 0:
        return
    zc = np.maximum(tri_cam[idx_all, :, 2], near)
    u = K[0, 0] * tri_cam[idx_all, :, 0] / zc + K[0, 1] * tri_cam[idx_all, :, 1] / zc + K[0, 2]
    v = K[1, 1] * tri_cam[idx_all, :, 1] / zc + K[1, 2]
    c0 = np.ceil(u.min(1) - 0.5).astype(np.int64) - 1
    c1 = np.floor(u.max(1) - 0.5).astype(np.int64) + 1
    r0 = np.ceil(v.min(1) - 0.5).astype(np.int64) - 1
    r1 = np.floor(v.max(1) - 0.5).astype(np.int64) + 1
    crossing = tri_cam[idx_all, :, 2].min(axis=1) < near  # partly behind the near plane: clip exactly
    for j in np.nonzero(crossing)[0]:
        box = _pixel_box(tri_cam[idx_all[j]], K, width, height, near)
        if box is None:
            c0[j], c1[j] = 0, -1
        else:
            c0[j], c1[j], r0[j], r1[j] = box
    c0, r0 = np.maximum(c0, 0), np.maximum(r0, 0)
    c1, r1 = np.minimum(c1, width - 1), np.minimum(r1, height - 1)
    w_box = np.maximum(c1 - c0 + 1, 0)
    h_box = np.maximum(r1 - r0 + 1, 0)
    counts = w_box * h_box
    ok = counts > 0
    idx_all, c0, r0, w_box, counts = idx_all[ok], c0[ok], r0[ok], w_box[ok], counts[ok]
    if len(idx_all) == 0:
        return
    flat_rays = rays.reshape(-1, 3)
    best_t = np.full(width * height, np.inf)
    best_tri = np.full(width * height, -1, np.int64)
    starts = np.concatenate([[0], np.cumsum(counts)])
    # chunks of triangles whose pixel pairs fit in memory
    chunk_bounds = np.searchsorted(starts, np.arange(0, starts[-1] + _PAIR_CHUNK, _PAIR_CHUNK))
    chunk_bounds = np.unique(np.clip(chunk_bounds, 0, len(idx_all)))
    if chunk_bounds[-1] != len(idx_all):
        chunk_bounds = np.append(chunk_bounds, len(idx_all))
    for a, b in zip(chunk_bounds[:-1], chunk_bounds[1:]):
        if b <= a:
            continue
        cnt = counts[a:b]
        which = np.repeat(np.arange(a, b), cnt)
        local = np.arange(cnt.sum()) - np.repeat(starts[a:b] - starts[a], cnt)
        col = c0[which] + local % w_box[which]
        row = r0[which] + local // w_box[which]
        pix = row * width + col
        T = scene.tri[idx_all[which]]
        d = flat_rays[pix]
        e1 = T[:, 1] - T[:, 0]
        e2 = T[:, 2] - T[:, 0]
        pvec = np.cross(d, e2)
        det = np.einsum("nk,nk->n", e1, pvec)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / det
            tvec = c - T[:, 0]
            bu = np.einsum("nk,nk->n", tvec, pvec) * inv
            qvec = np.cross(tvec, e1)
            bv = np.einsum("nk,nk->n", d, qvec) * inv
            t = np.einsum("nk,nk->n", e2, qvec) * inv
        hit = (np.abs(det) > 1e-18) & (bu >= 0) & (bv >= 0) & (bu + bv <= 1) & (t > near)
        if not hit.any():
            continue
        pix, t, tri_i = pix[hit], t[hit], idx_all[which[hit]]
        order = np.lexsort((t, pix))
        pix, t, tri_i = pix[order], t[order], tri_i[order]
        first = np.ones(len(pix), bool)
        first[1:] = pix[1:] != pix[:-1]
        pix, t, tri_i = pix[first], t[first], tri_i[first]
        better = t < best_t[pix]
        best_t[pix[better]] = t[better]
        best_tri[pix[better]] = tri_i[better]
    flat_depth = depth.reshape(-1)
    win = np.nonzero(best_t < flat_depth)[0]
    if len(win) == 0:
        return
    flat_depth[win] = best_t[win]
    pid.reshape(-1)[win] = 0
    n = scene.tri_normals[best_tri[win]]
    normal.reshape(-1, 3)[win] = n
    back.reshape(-1)[win] = np.einsum("nk,nk->n", n, c - scene.tri[best_tri[win], 0]) <= 0
    clutter.reshape(-1)[win] = True
    tri_hit.reshape(-1)[win] = best_tri[win]
