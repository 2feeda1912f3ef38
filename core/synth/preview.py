"""A fast colour image without Blender: the ray-cast albedo under a headlight (pure numpy).

Not photo-real (no shadows, no indirect light, procedural textures approximated by
cell patterns), but textured and exactly aligned with the ground truth; meant for
tests and quick runs where bpy is missing or too slow.
"""

from __future__ import annotations

import numpy as np

from .materials import MaterialSpec, linear_to_srgb, srgb_to_linear
from .raycast import RaycastResult, RaycastScene


def _hash01(i: np.ndarray, j: np.ndarray, salt: int) -> np.ndarray:
    h = (i.astype(np.int64) * 73856093) ^ (j.astype(np.int64) * 19349663) ^ (salt * 83492791)
    h = (h ^ (h >> 13)) * 1274126177
    return ((h ^ (h >> 16)) & 0xFFFF).astype(np.float64) / 65535.0


def _albedo(spec: MaterialSpec, a: np.ndarray, b: np.ndarray, salt: int) -> np.ndarray:
    """(N, 3) linear albedo of ``spec`` at metric texture coordinates (a, b)."""
    ca, cb = np.asarray(spec.color_a), np.asarray(spec.color_b)
    if spec.kind in ("plain", "emission"):
        return np.broadcast_to(ca, (len(a), 3)).copy()
    if spec.kind == "image" and spec.image is not None:
        h, w = spec.image.shape[:2]
        u = np.mod(a * spec.scale, 1.0)
        v = np.mod(b * spec.scale, 1.0)
        px = spec.image[np.clip(((1 - v) * h).astype(int), 0, h - 1), np.clip((u * w).astype(int), 0, w - 1)]
        return srgb_to_linear(px / 255.0)
    i, j = np.floor(a * spec.scale), np.floor(b * spec.scale)
    if spec.kind in ("checker", "brick"):
        t = ((i + j) % 2).astype(np.float64)
    else:
        t = _hash01(i, j, salt) * spec.contrast
    return ca[None] * (1 - t[:, None]) + cb[None] * t[:, None]


def preview_color(layout, scene: RaycastScene, hit: RaycastResult, rays_world: np.ndarray,
                  pose: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 sRGB image of one ray-cast view."""
    h, w = hit.depth.shape
    c = pose[:3, 3]
    points = c + rays_world * hit.depth[..., None]
    lin = np.zeros((h * w, 3))
    pid = hit.plane_id.reshape(-1)
    pts = points.reshape(-1, 3)
    faces = layout.faces
    for k in np.unique(pid[pid > 0]):
        f = faces[int(k) - 1]
        sel = np.nonzero(pid == k)[0]
        rel = pts[sel] - f.origin
        a, b = rel @ f.e1, rel @ f.e2
        if f.uv_fit:
            lo, hi = f.outer.min(axis=0), f.outer.max(axis=0)
            a, b = (a - lo[0]) / (hi[0] - lo[0]), (b - lo[1]) / (hi[1] - lo[1])
        lin[sel] = _albedo(layout.materials[f.material], a, b, int(k))
    tri = hit.triangle.reshape(-1)
    for ci in np.unique(scene.tri_clutter[tri[tri >= 0]]) if (tri >= 0).any() else []:
        cl = layout.clutter[int(ci)]
        sel = np.nonzero((tri >= 0) & (scene.tri_clutter[np.maximum(tri, 0)] == ci))[0]
        p = pts[sel]
        lin[sel] = _albedo(layout.materials[cl.material], p[:, 0] + p[:, 2], p[:, 1] + p[:, 2], int(ci) + 7919)
    cos = hit.cos_incidence(rays_world).reshape(-1)
    dist = hit.depth.reshape(-1)
    shade = (0.3 + 0.7 * cos) * 2.0 ** float(layout.exposure) / (1.0 + 0.04 * dist ** 2)
    out = linear_to_srgb(np.clip(lin * shade[:, None] * 1.3, 0, 1))
    out[dist <= 0] = 0
    return np.clip(np.rint(out * 255), 0, 255).astype(np.uint8).reshape(h, w, 3)
