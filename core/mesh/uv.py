"""Texture coordinates: a planar projection per plane at a metric texel size, and one atlas of all
planes (xatlas packing) for single-texture exports.

UV convention (OBJ, Blender): u to the right, v up, (0, 0) the bottom-left corner of the image;
image row 0 is the top. glTF's flipped v is handled by its writer.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class TextureLayout:
    """A plane's texture image on its 2-D frame. origin_m: plane coords (u, v) of the image's
    bottom-left corner; texel_m: metres per texel; width, height: pixels."""

    origin_m: tuple[float, float]
    texel_m: float
    width: int
    height: int

    def uv(self, points_2d: np.ndarray) -> np.ndarray:
        """(N, 2) plane metres -> (N, 2) float32 UVs in [0, 1] (v up)."""
        p = np.asarray(points_2d, float).reshape(-1, 2)
        u = (p[:, 0] - self.origin_m[0]) / (self.width * self.texel_m)
        v = (p[:, 1] - self.origin_m[1]) / (self.height * self.texel_m)
        return np.stack([u, v], axis=1).astype(np.float32)

    def texel_centres(self) -> tuple[np.ndarray, np.ndarray]:
        """Plane coords of the texel centres: u of each column (W,), v of each row (H,), row 0 on top."""
        u = self.origin_m[0] + (np.arange(self.width) + 0.5) * self.texel_m
        v = self.origin_m[1] + (self.height - np.arange(self.height) - 0.5) * self.texel_m
        return u, v

    def to_pixels(self, points_2d: np.ndarray) -> np.ndarray:
        """(N, 2) plane metres -> (N, 2) image pixel coords (x = column, y = row; pixel centres at +0.5)."""
        p = np.asarray(points_2d, float).reshape(-1, 2)
        x = (p[:, 0] - self.origin_m[0]) / self.texel_m
        y = self.height - (p[:, 1] - self.origin_m[1]) / self.texel_m
        return np.stack([x, y], axis=1)


def texture_layout(points_2d: np.ndarray, texel_size_m: float, max_texture_px: int,
                   padding_px: int = 2) -> TextureLayout:
    """The image that covers the polygon (its vertices ``points_2d``, plane metres) at
    ``texel_size_m`` per texel, coarser where the longer side would exceed ``max_texture_px``, with
    ``padding_px`` texels of margin on every side (for filtering and mip-maps)."""
    p = np.asarray(points_2d, float).reshape(-1, 2)
    lo, hi = p.min(axis=0), p.max(axis=0)
    extent = np.maximum(hi - lo, 1e-6)
    usable = max(int(max_texture_px) - 2 * padding_px, 1)
    texel = max(float(texel_size_m), float(extent.max()) / usable)
    w, h = (np.ceil(extent / texel - 1e-9).astype(int) + 2 * padding_px)
    # centre the polygon in the (rounded-up) image
    slack = np.array([w, h]) * texel - extent
    origin = lo - slack / 2
    return TextureLayout((float(origin[0]), float(origin[1])), texel, int(w), int(h))


@dataclass
class Atlas:
    """One texture for all planes. image: (H, W, 3) uint8 RGB; per plane (in input order):
    vertex_map (V',) indices into the plane mesh's vertices, faces (F, 3) into those, uv (V', 2)
    float32 in [0, 1] (v up)."""

    image: np.ndarray
    vertex_maps: list[np.ndarray]
    faces: list[np.ndarray]
    uvs: list[np.ndarray]


def _fill_colour(image: np.ndarray | None) -> np.ndarray:
    return np.full((8, 8, 3), 128, np.uint8) if image is None else image


def build_atlas(meshes: list, padding_px: int = 4, max_atlas_px: int = 8192) -> Atlas:
    """Pack every mesh's own texture (``mesh.image`` with ``mesh.uv``) into one atlas at the same
    texel density, with xatlas (one chart per plane, no rotation), and copy the texels over."""
    import xatlas

    if not meshes:
        return Atlas(image=np.full((1, 1, 3), 128, np.uint8), vertex_maps=[], faces=[], uvs=[])
    atlas = xatlas.Atlas()
    sizes = []
    for m in meshes:
        img = _fill_colour(m.image)
        h, w = img.shape[:2]
        sizes.append((w, h))
        texel = np.asarray(m.uv, float) * [w, h]  # texel units, v up
        pos = np.c_[texel, np.zeros(len(texel))].astype(np.float32)
        atlas.add_mesh(pos, np.asarray(m.faces, np.uint32), None, texel.astype(np.float32))
    chart_opts = xatlas.ChartOptions()
    chart_opts.use_input_mesh_uvs = True
    pack_opts = xatlas.PackOptions()
    pack_opts.rotate_charts = False
    pack_opts.rotate_charts_to_axis = False
    pack_opts.padding = int(padding_px)
    pack_opts.texels_per_unit = 1.0
    pack_opts.bilinear = True
    atlas.generate(chart_opts, pack_opts)
    AW, AH = int(atlas.width), int(atlas.height)
    image = np.zeros((AH, AW, 3), np.uint8)
    vmaps, faces, uvs = [], [], []
    dilate = np.ones((2 * max(1, padding_px // 2) + 1,) * 2, np.uint8)
    for i, m in enumerate(meshes):
        vmap, idx, uv = atlas.get_mesh(i)
        vmap, idx, uv = vmap.astype(np.int64), idx.astype(np.int64).reshape(-1, 3), uv.astype(np.float64)
        w, h = sizes[i]
        src_uv = np.asarray(m.uv, float)[vmap]
        src = np.stack([src_uv[:, 0] * w, (1 - src_uv[:, 1]) * h], axis=1)  # image pixel coords
        dst = np.stack([uv[:, 0] * AW, (1 - uv[:, 1]) * AH], axis=1)
        A = np.c_[src, np.ones(len(src))]
        M, *_ = np.linalg.lstsq(A, dst, rcond=None)
        M = M.T  # (2, 3): dst = M @ [x, y, 1]
        lin = M[:, :2]
        perm = np.round(lin)
        if np.abs(perm).sum() == 2 and abs(abs(np.linalg.det(perm)) - 1) < 1e-9 and np.abs(lin - perm).max() < 0.05:
            # xatlas only moved (and maybe mirrored / rounded the size of) the chart: keep the
            # plane's own texel scale and move it by whole texels, so texels copy over exactly
            t = np.round((dst - src @ perm.T).mean(axis=0))
            M = np.c_[perm, t]
            dst = src @ perm.T + t
            uv = np.stack([dst[:, 0] / AW, 1 - dst[:, 1] / AH], axis=1)
        warped = cv2.warpAffine(_fill_colour(m.image), M, (AW, AH), flags=cv2.INTER_LINEAR,
                                borderMode=cv2.BORDER_REPLICATE)
        mask = np.zeros((AH, AW), np.uint8)
        for tri in idx:
            cv2.fillConvexPoly(mask, np.round(dst[tri] * 16).astype(np.int32), 1, lineType=cv2.LINE_8, shift=4)
        mask = cv2.dilate(mask, dilate).astype(bool)
        image[mask] = warped[mask]
        vmaps.append(vmap)
        faces.append(idx)
        uvs.append(np.clip(uv, 0, 1).astype(np.float32))
    if max(AW, AH) > max_atlas_px:
        s = max_atlas_px / max(AW, AH)
        image = cv2.resize(image, (max(1, int(AW * s)), max(1, int(AH * s))), interpolation=cv2.INTER_AREA)
    return Atlas(image=image, vertex_maps=vmaps, faces=faces, uvs=uvs)
