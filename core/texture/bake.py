"""Texture baking: every texel of every plane is projected into the keyframes and coloured from the
views that see it.

- Occlusion: each keyframe gets an exact plane-id and depth render of all plane meshes
  (core/texture/raster.py); a texel takes colour from a view only where its own plane is the
  front-most surface, sampling only that plane's pixels (no colour bleeds across silhouettes or
  plane edges: a table does not paint the floor under it), and, when the frame has sensor depth,
  only where the sensor saw the same surface (unmodelled objects in front of a wall do not paint
  the wall).
- Weights: (cos(view angle) / distance)^2 raised to ``blend_power`` (close, frontal views win),
  times the frame's relative sharpness (variance of the Laplacian), times a feather that fades
  to zero near the image border and near depth discontinuities, so seams between views blend.
- Exposure: per-view, per-channel gains from overlapping coarse texels (Brown & Lowe's gain
  compensation), solved before the blend.
- Texels no view saw (and the image margin) are filled by push-pull interpolation.

Texels are the texel centres of each plane's image on its plane (core/mesh/uv.py). They lie on the
plane, so their projection into a view is a homography of the texel grid: each (plane, view) pair is
one OpenCV perspective warp of the view's pixels of that plane (colour premultiplied by the plane's
pixel mask, so the bilinear taps that fall on other planes drop out) into the box of texels the view
can see. The exposure gains use the coarse texels' 3-D points, projected one by one.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np

from ..config import MeshConfig
from ..io.frames import Frame, FrameSequence
from ..planes import PlaneMesh
from ..mesh.uv import TextureLayout, texture_layout
from .raster import MeshFrame, clip_polygon, frustum_planes, mesh_frame, mesh_parts_2d, render_planes

log = logging.getLogger(__name__)

#: texels up to this many texels outside the polygon are baked too (clean filtering at edges)
_BAKE_MARGIN_PX = 2
#: coarse texel spacing for the exposure gains, metres
_GAIN_SPACING_M = 0.05
#: Brown & Lowe: intensity noise (0..255) and gain prior (wide: it only fixes the overall level,
#: a narrow one biases the relative gains towards 1)
_GAIN_SIGMA_N = 10.0
_GAIN_SIGMA_G = 1.0
#: the exposure gains are measured on frames scaled down to this width, pixels
_GAIN_IMAGE_WIDTH_PX = 320
#: depth jumps larger than this (metres, plus 2 % of the depth) count as discontinuities
_DEPTH_EDGE_M = 0.08


@dataclass
class _PlaneTexels:
    """Baking state of one plane: its layout, which texels to bake, the coarse texels' 3-D centres
    (for the exposure gains) and the blend's accumulators, one entry per texel of the layout."""

    layout: TextureLayout
    frame: MeshFrame
    mask: np.ndarray            # (H, W) bool: texels to bake
    rows: np.ndarray            # (C,) coarse texel rows, sorted
    cols: np.ndarray            # (C,) coarse texel columns
    points: np.ndarray          # (C, 3) float32 world metres of the coarse texels
    outer: np.ndarray           # (K, 3) convex ring around all parts' outlines, world metres
    sums: np.ndarray            # (H, W, 4) float32: weighted colour (RGB) and weight
    front_weight: float = 0.0
    back_weight: float = 0.0


def _ensure_uv_metric(mesh: PlaneMesh) -> None:
    """Meshes made elsewhere may lack plane coordinates: use the best-fit plane of the vertices."""
    if mesh.uv_metric is not None and len(mesh.uv_metric) == len(mesh.vertices):
        return
    from ..mesh.basis import plane_basis

    v = np.asarray(mesh.vertices, float)
    centre = v.mean(axis=0)
    normal = np.linalg.svd(v - centre, full_matrices=False)[2][2]
    f = np.asarray(mesh.faces)
    if len(f) and np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]).sum(axis=0) @ normal < 0:
        normal = -normal
    mesh.uv_metric = plane_basis(normal, -float(normal @ centre)).to_2d(v)


def _plane_texels(mesh: PlaneMesh, config: MeshConfig) -> _PlaneTexels:
    _ensure_uv_metric(mesh)
    fr = mesh_frame(mesh)
    layout = texture_layout(mesh.uv_metric, config.texel_size_m, config.max_texture_px, config.texture_padding_px)
    parts = mesh_parts_2d(mesh, fr)
    # one ring around every part (their convex hull): what a view must see for the plane to be in view
    outer = cv2.convexHull(np.concatenate([o for o, _ in parts]).astype(np.float32)).reshape(-1, 2).astype(float)
    mask = np.zeros((layout.height, layout.width), np.uint8)
    for part_outer, holes in parts:  # one fill per part: its holes cut only that part
        part = np.zeros_like(mask)
        polys = [np.round((layout.to_pixels(r) - 0.5) * 16).astype(np.int32) for r in [part_outer] + holes]
        cv2.fillPoly(part, polys, 1, lineType=cv2.LINE_8, shift=4)
        mask |= part
    if _BAKE_MARGIN_PX > 0:
        k = 2 * _BAKE_MARGIN_PX + 1
        mask = cv2.dilate(mask, np.ones((k, k), np.uint8))
    mask = mask.astype(bool)
    stride = max(1, int(round(_GAIN_SPACING_M / layout.texel_m)))
    coarse = np.zeros_like(mask)
    coarse[::stride, ::stride] = mask[::stride, ::stride]
    rows, cols = np.nonzero(coarse)  # row-major: sorted by row
    uc, vc = layout.texel_centres()
    pts2 = np.stack([uc[cols], vc[rows]], axis=1)
    points = (fr.origin + pts2[:, :1] * fr.u_axis + pts2[:, 1:] * fr.v_axis).astype(np.float32)
    H, W = mask.shape
    return _PlaneTexels(layout=layout, frame=fr, mask=mask, rows=rows.astype(np.int32), cols=cols.astype(np.int32),
                        points=points, outer=fr.origin + outer[:, :1] * fr.u_axis + outer[:, 1:] * fr.v_axis,
                        sums=np.zeros((H, W, 4), np.float32))


def _downscaled(frame: Frame, max_width_px: int) -> Frame:
    """The frame's colour image at most ``max_width_px`` wide, with its intrinsics scaled to match
    (depth and its intrinsics unchanged)."""
    h, w = frame.color.shape[:2]
    if w <= max_width_px:
        return frame
    s = max_width_px / w
    size = (max(1, int(round(w * s))), max(1, int(round(h * s))))
    K = np.asarray(frame.K_color, float).copy()
    K[0] *= size[0] / w
    K[1] *= size[1] / h
    return Frame(index=frame.index, name=frame.name, color=cv2.resize(frame.color, size, interpolation=cv2.INTER_AREA),
                 K_color=K, pose=frame.pose, depth_m=frame.depth_m,
                 K_depth=frame.K_depth if frame.K_depth is not None else np.asarray(frame.K_color, float))


def sharpness(color: np.ndarray) -> float:
    """Variance of the Laplacian of the grey image (higher = sharper)."""
    grey = cv2.cvtColor(color, cv2.COLOR_RGB2GRAY)
    return float(cv2.Laplacian(grey, cv2.CV_32F).var())


@dataclass
class _ViewContext:
    """What one keyframe offers to every plane."""

    frame: Frame
    R: np.ndarray
    c: np.ndarray
    index: np.ndarray           # (h, w) int32 front-most plane per pixel (-1 none)
    feather: np.ndarray | None  # (h, w) float32 in [0, 1]
    clip_planes: np.ndarray


def _view_context(frame: Frame, meshes: list[PlaneMesh], frames: list[MeshFrame], config: MeshConfig,
                  with_feather: bool) -> _ViewContext:
    h, w = frame.color.shape[:2]
    pose = np.asarray(frame.pose, float)
    render = render_planes(meshes, frame.K_color, pose, w, h, frames)
    feather = None
    if with_feather:
        depth = render.depth
        finite = np.where(np.isfinite(depth), depth, 1e3).astype(np.float32)
        k = np.ones((3, 3), np.uint8)
        jump = cv2.dilate(finite, k) - cv2.erode(finite, k)
        edges = jump > (_DEPTH_EDGE_M + 0.02 * finite)
        free = np.zeros((h + 2, w + 2), np.uint8)  # the image border counts as an edge
        free[1:-1, 1:-1] = (~edges).astype(np.uint8)
        dist = cv2.distanceTransform(free, cv2.DIST_L2, 3)[1:-1, 1:-1]
        ramp = max(1.0, config.feather_fraction * w)
        t = np.clip(dist / ramp, 0, 1)
        feather = (t * t * (3 - 2 * t) * 0.98 + 0.02).astype(np.float32)  # never exactly zero
    return _ViewContext(frame=frame, R=pose[:3, :3], c=pose[:3, 3], index=render.index, feather=feather,
                        clip_planes=frustum_planes(frame.K_color, w, h))


def _visible_part(p: _PlaneTexels, view: _ViewContext) -> np.ndarray | None:
    """The part of the plane's outer ring the view's frustum can see, in camera coordinates
    (K, 3), or None."""
    pc = (p.outer - view.c) @ view.R
    poly = clip_polygon(pc, view.clip_planes)
    return poly if len(poly) >= 3 else None


def _texture_box(p: _PlaneTexels, view: _ViewContext, poly_cam: np.ndarray) -> tuple[int, int, int, int]:
    """Texel rows r0:r1 and columns c0:c1 (clipped to the layout, maybe empty) around the texture
    image of a visible part ``poly_cam`` (camera coordinates), two texels wider on every side."""
    pix = p.layout.to_pixels(p.frame.to_2d(poly_cam @ view.R.T + view.c))
    c0 = max(int(np.floor(pix[:, 0].min())) - 2, 0)
    c1 = min(int(np.ceil(pix[:, 0].max())) + 3, p.layout.width)
    r0 = max(int(np.floor(pix[:, 1].min())) - 2, 0)
    r1 = min(int(np.ceil(pix[:, 1].max())) + 3, p.layout.height)
    return r0, r1, c0, c1


def _texels_in_view(p: _PlaneTexels, view: _ViewContext) -> np.ndarray:
    """Indices of the plane's coarse texels inside the texture box of the part of the plane the
    view's frustum can see (empty when none)."""
    poly = _visible_part(p, view)
    if poly is None:
        return np.zeros(0, np.int64)
    r0, r1, c0, c1 = _texture_box(p, view, poly)
    lo, hi = np.searchsorted(p.rows, r0, "left"), np.searchsorted(p.rows, r1, "left")
    idx = np.arange(lo, hi)
    cols = p.cols[lo:hi]
    return idx[(cols >= c0) & (cols < c1)]


def _sample_plane(image: np.ndarray, index: np.ndarray, plane: int, x: np.ndarray, y: np.ndarray):
    """Bilinear colours (N, 3) float32 at pixel coords (centres at +0.5) using only the pixels that
    show ``plane`` (no colour bleeds in from neighbouring planes). Returns (colours, ok): ok where
    at least half of the bilinear weight fell on the plane's own pixels."""
    h, w = index.shape
    flat_img = image.reshape(-1, image.shape[2])
    flat_idx = index.reshape(-1)
    xf, yf = np.clip(x - 0.5, 0, w - 1), np.clip(y - 0.5, 0, h - 1)
    x0, y0 = xf.astype(np.int64), yf.astype(np.int64)  # floor: both are >= 0
    ax, ay = (xf - x0).astype(np.float32), (yf - y0).astype(np.float32)
    dx = (x0 < w - 1).astype(np.int64)
    dy = (y0 < h - 1).astype(np.int64) * w
    base = y0 * w + x0
    colour = np.zeros((len(x), 3), np.float32)
    total = np.zeros(len(x), np.float32)
    for lin, wgt in ((base, (1 - ax) * (1 - ay)), (base + dx, ax * (1 - ay)),
                     (base + dy, (1 - ax) * ay), (base + dx + dy, ax * ay)):
        wgt = wgt * (flat_idx[lin] == plane)
        colour += flat_img[lin] * wgt[:, None]
        total += wgt
    ok = total >= 0.5
    colour[ok] /= total[ok, None]
    return colour, ok


def _observe(view: _ViewContext, image: np.ndarray, pts: np.ndarray, plane: int, normal: np.ndarray,
             config: MeshConfig):
    """Project texel points (T, 3) into a view and colour the ones it sees. Returns, for those:
    (indices into pts, colours (n, 3), x, y pixel coords, cosine of the view angle, distance
    metres, back (bool: seen from behind the plane's front side))."""
    frame = view.frame
    K = frame.K_color
    h, w = view.index.shape
    R, c = view.R.astype(np.float32), view.c.astype(np.float32)
    pc = (pts - c) @ R
    z = pc[:, 2]
    zs = np.maximum(z, 1e-3)
    x = K[0, 0] * pc[:, 0] / zs + K[0, 2]
    y = K[1, 1] * pc[:, 1] / zs + K[1, 2]
    idx = np.flatnonzero((z > 0.01) & (x >= 0) & (x < w) & (y >= 0) & (y < h))
    pc, z, x, y = pc[idx], z[idx], x[idx], y[idx]
    to_cam = c - pts[idx]
    dist = np.sqrt(np.einsum("ij,ij->i", to_cam, to_cam))
    side = to_cam @ normal.astype(np.float32)
    cos = np.abs(side) / np.maximum(dist, 1e-6)
    keep = cos >= config.min_view_cosine
    if frame.depth_m is not None:
        Ks = frame.K_depth if frame.K_depth is not None else K
        hs, ws = frame.depth_m.shape
        xs = np.clip((Ks[0, 0] * pc[:, 0] / z + Ks[0, 2]).astype(np.int64), 0, ws - 1)
        ys = np.clip((Ks[1, 1] * pc[:, 1] / z + Ks[1, 2]).astype(np.int64), 0, hs - 1)
        ds = frame.depth_m[ys, xs]
        tol = config.occlusion_tolerance_m + 0.02 * z
        keep &= (ds <= 0) | (np.abs(z - ds) <= tol)  # the sensor saw this surface, not another
    col, ok = _sample_plane(image, view.index, plane, x[keep], y[keep])
    sel = np.flatnonzero(keep)[ok]
    return idx[sel], col[ok], x[sel], y[sel], cos[sel], dist[sel], side[sel] < 0


def _texel_to_camera(p: _PlaneTexels, view: _ViewContext, r0: int, c0: int) -> tuple[np.ndarray, np.ndarray]:
    """(Q, Pw), both (3, 3): the camera coords of the centre of texel (r0 + i, c0 + j) are
    Q @ [j, i, 1], its world point (metres) is Pw @ [j, i, 1] (columns: the world step per texel
    column, per texel row, and texel (r0, c0)'s centre). Texels lie on the plane, so the projection
    of the texel grid into a view is a homography."""
    lay, fr = p.layout, p.frame
    t = lay.texel_m
    along_cols = t * fr.u_axis                       # world metres per texel column
    along_rows = -t * fr.v_axis                      # rows run down the image, v up
    u0 = lay.origin_m[0] + (c0 + 0.5) * t
    v0 = lay.origin_m[1] + (lay.height - r0 - 0.5) * t
    P0 = fr.origin + u0 * fr.u_axis + v0 * fr.v_axis
    Q_world = np.stack([along_cols, along_rows, P0 - view.c], axis=1)
    return view.R.T @ Q_world, np.stack([along_cols, along_rows, P0], axis=1)


def _pixel_homography(K: np.ndarray, Q: np.ndarray, x0: float = 0.0, y0: float = 0.0) -> np.ndarray:
    """The 3x3 map from texel offsets [j, i, 1] to OpenCV pixel coords (centres at integers) of an
    image crop whose corner pixel is (x0, y0), for intrinsics K (pixel centres at +0.5)."""
    Kc = np.array([[K[0, 0], 0.0, K[0, 2] - 0.5 - x0], [0.0, K[1, 1], K[1, 2] - 0.5 - y0], [0.0, 0.0, 1.0]])
    return Kc @ Q


def _power(x: np.ndarray, exponent: float) -> np.ndarray:
    """x ** exponent, by repeated squaring when the exponent is a small whole number (much faster)."""
    e = float(exponent)
    if not (e.is_integer() and 1 <= e <= 16):
        return np.power(x, np.float32(e))
    n, base, out = int(e), x, None
    while n:
        if n & 1:
            out = base.copy() if out is None else out * base
        n >>= 1
        if n:
            base = base * base
    return out


def _blend_view(p: _PlaneTexels, plane: int, view: _ViewContext, gain: np.ndarray, sharp_weight: float,
                config: MeshConfig) -> None:
    """Add one view's weighted colours to the plane's accumulators: the plane's texel box in view
    is warped out of the image by the plane's homography, using only the pixels that show this
    plane (a texel counts where at least half of its bilinear weight falls on them)."""
    poly = _visible_part(p, view)
    if poly is None:
        return
    r0, r1, c0, c1 = _texture_box(p, view, poly)
    if r1 <= r0 or c1 <= c0 or not p.mask[r0:r1, c0:c1].any():
        return
    frame = view.frame
    K = np.asarray(frame.K_color, float)
    h, w = view.index.shape
    # the image crop around the visible part (2 pixels wider): every pixel of the plane lies in it
    px = K[0, 0] * poly[:, 0] / poly[:, 2] + K[0, 2]
    py = K[1, 1] * poly[:, 1] / poly[:, 2] + K[1, 2]
    x0, x1 = max(int(np.floor(px.min())) - 2, 0), min(int(np.ceil(px.max())) + 3, w)
    y0, y1 = max(int(np.floor(py.min())) - 2, 0), min(int(np.ceil(py.max())) + 3, h)
    if x1 <= x0 or y1 <= y0:
        return
    own = (view.index[y0:y1, x0:x1] == plane).view(np.uint8)
    if not own.any():
        return
    crop = frame.color[y0:y1, x0:x1]
    rgbm = cv2.merge([cv2.bitwise_and(crop, crop, mask=own), own * np.uint8(255)]).astype(np.float32)
    Q, Pw = _texel_to_camera(p, view, r0, c0)
    size = (c1 - c0, r1 - r0)
    inverse = cv2.WARP_INVERSE_MAP
    sampled = cv2.warpPerspective(rgbm, _pixel_homography(K, Q, x0, y0), size, flags=cv2.INTER_LINEAR | inverse,
                                  borderMode=cv2.BORDER_REPLICATE)
    # the feather is 0 outside the image (and at least 0.02 inside): the in-image test
    feather = cv2.warpPerspective(view.feather, _pixel_homography(K, Q), size, flags=cv2.INTER_NEAREST | inverse,
                                  borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    jj = np.arange(size[0], dtype=np.float32)[None, :]
    ii = np.arange(size[1], dtype=np.float32)[:, None]
    # squared distance to the camera: |P0 - c + j a + i b|^2 (a, b: the texel steps, world metres)
    a, b, d0 = Pw[:, 0], Pw[:, 1], Pw[:, 2] - view.c
    dist2 = (jj * np.float32(2 * (d0 @ a)) + jj * jj * np.float32(a @ a)) + (
        np.float32(d0 @ d0) + ii * np.float32(2 * (d0 @ b)) + ii * ii * np.float32(b @ b))
    if abs(a @ b) > 1e-9 * (a @ a):  # the plane frame's axes are orthogonal; in case they are not
        dist2 = dist2 + np.float32(2 * (a @ b)) * jj * ii
    side = float((view.c - Pw[:, 2]) @ p.frame.front)               # the same for every texel of the plane
    m = sampled[..., 3] * np.float32(1 / 255)
    # cos(view angle) = |side| / distance
    valid = (side * side >= config.min_view_cosine ** 2 * dist2) & (feather > 0) & (m >= 0.5) & p.mask[r0:r1, c0:c1]
    z_corners = Q[2, 2] + Q[2, 0] * np.array([0, size[0] - 1])[:, None] + Q[2, 1] * np.array([0, size[1] - 1])[None, :]
    if z_corners.min() <= 0.01:  # depth along the camera axis is affine on the plane
        valid &= (Q[2, 0] * jj + Q[2, 1] * ii + Q[2, 2]) > 0.01
    if frame.depth_m is not None:  # the sensor saw this surface, not another in front of it
        z = Q[2, 0] * jj + Q[2, 1] * ii + Q[2, 2]
        Ks = np.asarray(frame.K_depth if frame.K_depth is not None else K, float)
        ds = cv2.warpPerspective(np.asarray(frame.depth_m, np.float32), _pixel_homography(Ks, Q), size,
                                 flags=cv2.INTER_NEAREST | inverse, borderMode=cv2.BORDER_REPLICATE)
        valid &= (ds <= 0) | (np.abs(z - ds) <= config.occlusion_tolerance_m + 0.02 * z)
    if not valid.any():
        return
    # (cos / max(distance, 5 cm))^2, raised to the blend power
    geom = np.float32(side * side) / (dist2 * np.maximum(dist2, np.float32(0.05 ** 2)))
    wgt = _power(geom, config.blend_power)
    wgt *= feather
    wgt *= np.float32(sharp_weight)
    wgt[~valid] = 0
    scale = wgt / np.maximum(m, np.float32(1e-6))   # colour = sampled RGB / sampled mask
    g = np.asarray(gain, np.float32)
    p.sums[r0:r1, c0:c1] += sampled * cv2.merge([scale * g[0], scale * g[1], scale * g[2], scale * np.float32(1 / 255)])
    if side < 0:
        p.back_weight += float(wgt.sum())
    else:
        p.front_weight += float(wgt.sum())


def solve_gains(colours: np.ndarray, seen: np.ndarray) -> np.ndarray:
    """Per-view, per-channel gains (V, 3) from coarse texel colours (V, T, 3) seen (V, T) by each
    view: minimise sum_ij N_ij ((g_i I_ij - g_j I_ji)^2 / sn^2 + (1 - g_i)^2 / sg^2) (Brown & Lowe)."""
    V = colours.shape[0]
    gains = np.ones((V, 3))
    if V < 2:
        return gains
    M = seen.astype(np.float64)
    N = M @ M.T
    np.fill_diagonal(N, 0)
    for ch in range(3):
        C = colours[..., ch].astype(np.float64) * M
        S = C @ M.T  # S[i, j] = sum over shared texels of view i's colour
        with np.errstate(divide="ignore", invalid="ignore"):
            I = np.where(N > 0, S / N, 0.0)
        A = np.zeros((V, V))
        sn2, sg2 = _GAIN_SIGMA_N ** 2, _GAIN_SIGMA_G ** 2
        A[np.diag_indices(V)] = (N * (I ** 2 / sn2 + 1 / sg2)).sum(axis=1)
        A -= N * I * I.T / sn2
        b = N.sum(axis=1) / sg2
        # views without overlaps keep gain 1
        lonely = N.sum(axis=1) == 0
        A[lonely] = 0
        A[lonely, lonely] = 1
        b[lonely] = 1
        gains[:, ch] = np.linalg.solve(A, b)
    return np.clip(gains, 0.5, 2.0)


def push_pull_fill(colour: np.ndarray, weight: np.ndarray) -> np.ndarray:
    """Fill where ``weight`` (H, W) is 0 by push-pull interpolation of ``colour`` (H, W, 3) float32."""
    h, w = weight.shape
    wgt = np.clip(weight, 0, 1).astype(np.float32)
    if wgt.max() <= 0:
        return np.full_like(colour, 128.0)
    if min(h, w) <= 1:
        mean = (colour * wgt[..., None]).sum((0, 1)) / wgt.sum()
        return np.where(wgt[..., None] > 0, colour, mean)
    ch, cw = max(1, (h + 1) // 2), max(1, (w + 1) // 2)
    pre = cv2.resize(colour * wgt[..., None], (cw, ch), interpolation=cv2.INTER_AREA)
    wc = cv2.resize(wgt, (cw, ch), interpolation=cv2.INTER_AREA)
    with np.errstate(divide="ignore", invalid="ignore"):
        cc = np.where(wc[..., None] > 0, pre / np.maximum(wc[..., None], 1e-12), 0).astype(np.float32)
    coarse = push_pull_fill(cc, np.clip(wc * 4, 0, 1))
    up = cv2.resize(coarse, (w, h), interpolation=cv2.INTER_LINEAR)
    return colour * wgt[..., None] + up * (1 - wgt[..., None])


def bake_textures(meshes: list[PlaneMesh], sequence: FrameSequence, keyframe_indices: list[int],
                  config: MeshConfig) -> None:
    """Fill ``mesh.image`` (H, W, 3 uint8 RGB) and ``mesh.uv`` of every mesh from the keyframes.

    Faces of a mesh that the views saw mostly from behind are flipped to face them."""
    if not meshes:
        return
    planes = [_plane_texels(m, config) for m in meshes]
    frames = [p.frame for p in planes]
    for m, p in zip(meshes, planes):
        m.uv = p.layout.uv(m.uv_metric)
    keys = [int(k) for k in keyframe_indices]
    # pass 1: sharpness and coarse colours for the exposure gains
    sharp = np.ones(len(keys))
    coarse_pos = []  # per plane: position of its first coarse texel in the stacked coarse arrays
    start = 0
    for p in planes:
        coarse_pos.append(start)
        start += len(p.rows)
    gains = np.ones((len(keys), 3))
    need_gains = config.exposure_compensation and len(keys) > 1 and start > 0
    if need_gains:
        C = np.zeros((len(keys), start, 3), np.uint8)
        S = np.zeros((len(keys), start), bool)
    for vi, k in enumerate(keys):
        frame = sequence.frame(k)
        sharp[vi] = sharpness(frame.color)
        if not need_gains:
            continue
        small = _downscaled(frame, _GAIN_IMAGE_WIDTH_PX)
        view = _view_context(small, meshes, frames, config, with_feather=False)
        blurred = cv2.GaussianBlur(small.color, (0, 0), 1.0)
        for pi, p in enumerate(planes):
            idx = _texels_in_view(p, view)
            if len(idx) == 0:
                continue
            seen, col, *_ = _observe(view, blurred, p.points[idx], pi, p.frame.front, config)
            ok = (col.max(axis=1) < 250) & (col.min(axis=1) > 5)  # no clipped pixels
            sel = coarse_pos[pi] + idx[seen][ok]
            C[vi, sel] = np.round(col[ok]).astype(np.uint8)
            S[vi, sel] = True
    if need_gains:
        gains = solve_gains(C, S)
        del C, S
    sharp_weight = np.clip(sharp / max(float(np.median(sharp)), 1e-9), 0.2, 1.0)
    # pass 2: blend
    for vi, k in enumerate(keys):
        frame = sequence.frame(k)
        view = _view_context(frame, meshes, frames, config, with_feather=True)
        for pi, p in enumerate(planes):
            _blend_view(p, pi, view, gains[vi], float(sharp_weight[vi]), config)
    for m, p in zip(meshes, planes):
        weight_sum = p.sums[..., 3]
        seen = (weight_sum > 0) & p.mask
        weight = seen.astype(np.float32)
        colour = np.zeros(p.sums.shape[:2] + (3,), np.float32)
        colour[seen] = p.sums[seen, :3] / weight_sum[seen, None]
        filled = push_pull_fill(colour, weight)
        m.image = np.clip(np.round(filled), 0, 255).astype(np.uint8)
        if p.back_weight > p.front_weight:
            m.faces = np.ascontiguousarray(np.asarray(m.faces)[:, ::-1])
        log.debug("plane %d: %dx%d texels, %.0f%% of those to bake seen", m.plane_id, p.layout.width,
                  p.layout.height, 100.0 * seen.sum() / max(int(p.mask.sum()), 1))
