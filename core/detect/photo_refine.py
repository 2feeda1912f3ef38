"""Photometric refinement of fragment plane offsets (RGB-only input).

The plane sweep of the mvs backend works on images 160 px wide, where a wall 5 m away moves by a
pixel or less between a fragment's keyframes when its depth changes by 20 cm; the fused surface of
such a wall, and the plane detected on it, can sit 10-30 cm off, and the map then keeps parallel
copies of the wall. A plane, unlike a pixel, has thousands of pixels of evidence. Here each fragment
plane is moved along its normal to where the keyframes (at up to ``max_width_px``) agree best:

1. up to ``max_points`` of the plane's support points, projected onto the plane;
2. per point a reference keyframe (the one that sees it at the finest resolution: largest
   |cos(incidence)| / depth) and a small patch of reference pixels around its projection;
3. for each candidate offset, the rays of those pixels meet the shifted plane; the 3D points are
   projected into the other keyframes and the patches compared by ZNCC (bilinear samples);
4. per point the mean of (1 - ZNCC) over the views that see it at every candidate, clipped to
   [0, 1]; per plane the mean over the textured points (reference patch contrast >= min_texture),
   which must be at least ``min_textured_share`` of the plane's points;
5. a coarse search over +-search_m, a fine one around its best, a parabola through the best three;
   the plane moves only when the best cost beats the current offset's by ``min_gain`` and most of
   the points (``min_agreement``) each prefer the new offset (a textureless wall, whose curve is
   flat, and a broad minimum of blurry texture keep the offset the stereo and the layout gave).

Planes are ``normal . x + offset = 0``, world metres; poses camera-to-world with OpenCV camera axes.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ..config import PhotoRefineConfig
from .planes import FragmentPlane


@dataclass
class PlaneRefinement:
    """What the refinement did to one plane.

    shift_m:   the offset change applied (0 when kept), metres; the plane moved by -shift_m along its normal.
    points:    textured points that entered the cost.
    cost_before / cost_after: the plane's photometric cost (mean clipped 1 - ZNCC) at the old / new offset.
    agreement: the share of those points whose own cost is lower at the best offset than at the old one.
    """

    shift_m: float
    points: int
    cost_before: float
    cost_after: float
    agreement: float = float("nan")


@dataclass
class GrayViews:
    """Keyframes prepared for patch sampling.

    images:  (V, H, W) float32 grey levels 0-255 (all keyframes resized to the same size).
    K:       (V, 3, 3) float64 intrinsics of those images, pixels.
    c2w:     (V, 4, 4) float64 camera-to-world poses.
    """

    images: np.ndarray
    K: np.ndarray
    c2w: np.ndarray


def prepare_views(colors: list[np.ndarray], Ks: list[np.ndarray], poses_c2w: list[np.ndarray],
                  max_width_px: int) -> GrayViews:
    """Grey images at most ``max_width_px`` wide (area-averaged, then a light blur against aliasing) and
    their scaled intrinsics. All keyframes of one capture share one image size."""
    import cv2

    h0, w0 = colors[0].shape[:2]
    scale = min(1.0, float(max_width_px) / float(w0))
    w, h = max(1, int(round(w0 * scale))), max(1, int(round(h0 * scale)))
    images, K_out = [], []
    for c, K in zip(colors, Ks):
        c = np.asarray(c)
        if c.shape[:2] != (h0, w0):
            c = cv2.resize(c, (w0, h0), interpolation=cv2.INTER_AREA)
        g = cv2.cvtColor(c, cv2.COLOR_RGB2GRAY) if c.ndim == 3 else c
        if (w, h) != (w0, h0):
            g = cv2.resize(g, (w, h), interpolation=cv2.INTER_AREA)
        images.append(cv2.GaussianBlur(g.astype(np.float32), (0, 0), 0.8))
        K = np.asarray(K, np.float64).copy()
        K[0, :] *= w / w0
        K[1, :] *= h / h0
        K_out.append(K)
    return GrayViews(np.stack(images), np.stack(K_out), np.stack([np.asarray(p, np.float64) for p in poses_c2w]))


def _inverse_intrinsics(K: np.ndarray) -> np.ndarray:
    """Inverses (V, 3, 3) of upper-triangular intrinsics (V, 3, 3) [[fx, s, cx], [0, fy, cy], [0, 0, 1]]."""
    fx, s, cx, fy, cy = K[:, 0, 0], K[:, 0, 1], K[:, 0, 2], K[:, 1, 1], K[:, 1, 2]
    inv = np.zeros_like(K, dtype=np.float64)
    inv[:, 0, 0] = 1.0 / fx
    inv[:, 0, 1] = -s / (fx * fy)
    inv[:, 0, 2] = (s * cy - cx * fy) / (fx * fy)
    inv[:, 1, 1] = 1.0 / fy
    inv[:, 1, 2] = -cy / fy
    inv[:, 2, 2] = 1.0
    return inv


def _project(views: GrayViews, x_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (V, N, 2) and camera depths (V, N) of world points (N, 3) in every view."""
    R = views.c2w[:, :3, :3]
    t = views.c2w[:, :3, 3]
    x_cam = np.matmul(x_world[None, :, :] - t[:, None, :], R)                     # rows of R^T (x - t)
    z = x_cam[..., 2]
    zs = np.where(np.abs(z) > 1e-9, z, 1e-9)
    u = views.K[:, None, 0, 0] * x_cam[..., 0] / zs + views.K[:, None, 0, 2]
    v = views.K[:, None, 1, 1] * x_cam[..., 1] / zs + views.K[:, None, 1, 2]
    return np.stack([u, v], -1), z


def _sample(images: np.ndarray, view: np.ndarray, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear grey levels of ``images`` (V, H, W) at image coordinates uv (..., 2) of the views ``view``
    (an int array broadcastable to uv's leading shape; pixel (row i, column j) has its centre at
    (j + 0.5, i + 0.5)); and whether each point lies inside its image."""
    _, h, w = images.shape
    u, v = uv[..., 0] - 0.5, uv[..., 1] - 0.5                        # image coordinates -> array positions
    inside = (u >= 0) & (v >= 0) & (u <= w - 1.001) & (v <= h - 1.001)
    u = np.clip(u, 0, w - 1.001)
    v = np.clip(v, 0, h - 1.001)
    u0, v0 = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
    fu, fv = (u - u0).astype(np.float32), (v - v0).astype(np.float32)
    flat = images.reshape(-1)
    base = np.asarray(view, np.int64) * (h * w) + v0 * w + u0
    top = flat[base] * (1 - fu) + flat[base + 1] * fu
    bottom = flat[base + w] * (1 - fu) + flat[base + w + 1] * fu
    return top * (1 - fv) + bottom * fv, inside


def _znormalise(patches: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Zero-mean unit-norm patches over the last axis, and their standard deviations."""
    c = patches - patches.mean(-1, keepdims=True)
    std = np.sqrt((c * c).mean(-1))
    return c / np.maximum(std, 1e-6)[..., None] / np.sqrt(patches.shape[-1]), std


def _patch_offsets(radius: int, step_px: float) -> np.ndarray:
    r = np.arange(-radius, radius + 1, dtype=np.float64) * step_px
    du, dv = np.meshgrid(r, r)
    return np.stack([du.ravel(), dv.ravel()], 1)                      # (P, 2)


def _plane_costs(views: GrayViews, ref: np.ndarray, ref_uv: np.ndarray, ref_patch: np.ndarray,
                 normal: np.ndarray, offset: float, shifts_m: np.ndarray, offsets_px: np.ndarray,
                 min_views: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-point photometric costs (J, U) of the plane at offsets ``offset + shifts_m`` (J,), from the
    reference patches ``ref_patch`` (M, P) (normalised) at pixels ref_uv (M, 2) of views ``ref`` (M,),
    for the U points that other views see at every offset (mask ``use`` (M,), returned too)."""
    m, p = ref_patch.shape
    pixel_to_ray = np.matmul(views.c2w[:, :3, :3], _inverse_intrinsics(views.K))     # (V, 3, 3) R K^-1
    centre = views.c2w[ref, :3, 3]                                    # (M, 3)
    pix = ref_uv[:, None, :] + offsets_px[None, :, :]                 # (M, P, 2)
    hom = np.concatenate([pix, np.ones((m, p, 1))], -1)
    rays = np.matmul(hom, pixel_to_ray[ref].transpose(0, 2, 1))       # world directions (M, P, 3)
    denom = rays @ normal                                             # (M, P)
    denom = np.where(np.abs(denom) > 1e-9, denom, 1e-9)
    base = centre @ normal                                            # (M,)
    t = -(base[None, :, None] + offset + shifts_m[:, None, None]) / denom[None]      # (J, M, P)
    j = len(shifts_m)
    # x = centre + t * ray in every view's camera frame: a + t * b (the rotations applied before the offsets)
    rot = views.c2w[:, :3, :3]
    a = np.matmul(centre[None] - views.c2w[:, None, :3, 3], rot)                  # (V, M, 3)
    b = np.matmul(rays.reshape(1, -1, 3), rot).reshape(len(rot), m, p, 3)        # (V, M, P, 3)
    t32 = t.astype(np.float32)[None, ..., None]
    cam = a.astype(np.float32)[:, None, :, None, :] + t32 * b.astype(np.float32)[:, None]   # (V, J, M, P, 3)
    z = cam[..., 2]
    zs = np.where(np.abs(z) > 1e-6, z, np.float32(1e-6))
    fx, fy = views.K[:, 0, 0].astype(np.float32), views.K[:, 1, 1].astype(np.float32)
    cx, cy = views.K[:, 0, 2].astype(np.float32), views.K[:, 1, 2].astype(np.float32)
    shape = (-1, 1, 1, 1)
    uv = np.stack([fx.reshape(shape) * cam[..., 0] / zs + cx.reshape(shape),
                   fy.reshape(shape) * cam[..., 1] / zs + cy.reshape(shape)], -1)   # (V, J, M, P, 2)
    v_count = len(views.images)
    vals, inside = _sample(views.images, np.arange(v_count).reshape(-1, 1, 1, 1), uv)   # (V, J, M, P)
    ok = (inside & (z > 0.05)).all(-1) & (t > 0).all(-1)[None]       # (V, J, M)
    ok &= np.arange(v_count)[:, None, None] != ref[None, None, :]
    ok = np.broadcast_to(ok.all(1, keepdims=True), ok.shape)         # the same views at every offset
    src, src_std = _znormalise(vals)
    ok = ok & (src_std > 1.0)
    ncc = np.einsum("vjmp,mp->vjm", src, ref_patch)
    cost = np.where(ok, np.clip(1.0 - ncc, 0.0, 1.0), 0.0).sum(0)
    n_views = ok.sum(0)                                               # (J, M)
    use = (n_views >= min_views).all(0)                               # points seen at every offset
    return cost[:, use] / np.maximum(n_views[:, use], 1), use


def _parabola_min(x: np.ndarray, y: np.ndarray, k: int) -> float:
    """Vertex of the parabola through the samples k-1, k, k+1 (x evenly spaced); x[k] at the ends."""
    if k <= 0 or k >= len(x) - 1:
        return float(x[k])
    a, b, c = y[k - 1], y[k], y[k + 1]
    den = a - 2 * b + c
    if not np.isfinite(den) or den <= 1e-12:
        return float(x[k])
    return float(x[k] + 0.5 * (a - c) / den * (x[1] - x[0]))


def refine_plane(plane: FragmentPlane, views: GrayViews, config: PhotoRefineConfig,
                 rng: np.random.Generator) -> tuple[FragmentPlane, PlaneRefinement]:
    """One plane moved along its normal to the photometrically best offset (or kept)."""
    kept = PlaneRefinement(0.0, 0, float("nan"), float("nan"))
    n = np.asarray(plane.normal, np.float64)
    d = float(plane.offset)
    pts = np.asarray(plane.points, np.float64)
    if len(pts) < config.min_points or len(views.images) < 2:
        return plane, kept
    if len(pts) > config.max_points:
        pts = pts[rng.choice(len(pts), config.max_points, replace=False)]
    on_plane = pts - (pts @ n + d)[:, None] * n
    # reference view per point: the finest sampling of the surface (|cos| / depth), inside with a margin
    uv, z = _project(views, on_plane)                                 # (V, N, 2), (V, N)
    _, h, w = views.images.shape
    margin = config.patch_radius * config.patch_step_px + 2.0
    inside = (uv[..., 0] >= margin) & (uv[..., 1] >= margin) & (uv[..., 0] <= w - 1 - margin) \
        & (uv[..., 1] <= h - 1 - margin) & (z > 0.1)
    centres = views.c2w[:, :3, 3]
    to_cam = centres[:, None, :] - on_plane[None]
    cos = np.abs(to_cam @ n) / np.maximum(np.linalg.norm(to_cam, axis=-1), 1e-9)
    score = np.where(inside & (cos > 0.2), cos / np.maximum(z, 1e-6), -1.0)
    ref = np.argmax(score, 0)
    seen = score[ref, np.arange(len(pts))] > 0
    if seen.sum() < config.min_points:
        return plane, kept
    ref, ref_uv = ref[seen], uv[ref[seen], np.flatnonzero(seen)]
    offsets_px = _patch_offsets(config.patch_radius, config.patch_step_px)
    ref_vals, _ = _sample(views.images, ref[:, None], ref_uv[:, None, :] + offsets_px[None])   # (M, P)
    ref_patch, ref_std = _znormalise(ref_vals)
    textured = ref_std >= config.min_texture
    if textured.sum() < max(config.min_points, config.min_textured_share * len(ref)):
        # mostly textureless: the few textured points may be something else (a picture, a shelf in
        # front of the wall that the planar fill laid onto it), not evidence for the wall itself
        return plane, kept
    ref, ref_uv, ref_patch = ref[textured], ref_uv[textured], ref_patch[textured]

    def costs(shifts):
        return _plane_costs(views, ref, ref_uv, ref_patch, n, d, shifts, offsets_px, config.min_views)

    coarse = np.arange(-config.search_m, config.search_m + 1e-9, config.coarse_step_m)
    pc_coarse, use = costs(coarse)
    if use.sum() < config.min_points:
        return plane, kept
    # the fine search uses the same points as the coarse one
    ref, ref_uv, ref_patch = ref[use], ref_uv[use], ref_patch[use]
    c_coarse = pc_coarse.mean(1)
    k = int(np.argmin(c_coarse))
    fine = coarse[k] + np.arange(-config.coarse_step_m, config.coarse_step_m + 1e-9, config.fine_step_m)
    # the fine offsets and the current one, on the points that every one of them sees
    pc_fine, use_fine = costs(np.append(fine, 0.0))
    if use_fine.sum() < config.min_points:
        return plane, kept
    c_fine = pc_fine[:-1].mean(1)
    kf = int(np.argmin(c_fine))
    shift = _parabola_min(fine, c_fine, kf)
    cost_now = float(pc_fine[-1].mean())
    cost_best = float(c_fine[kf])
    agree = float(np.mean(pc_fine[kf] < pc_fine[-1]))
    if cost_best > cost_now - config.min_gain or agree < config.min_agreement:
        return plane, PlaneRefinement(0.0, int(use_fine.sum()), cost_now, cost_best, agree)
    moved = replace(plane, offset=d + shift, points=(np.asarray(plane.points, np.float64) - shift * n).astype(np.float32))
    return moved, PlaneRefinement(shift, int(use_fine.sum()), cost_now, cost_best, agree)


def refine_plane_offsets(planes: list[FragmentPlane], views: GrayViews,
                         config: PhotoRefineConfig) -> tuple[list[FragmentPlane], list[PlaneRefinement]]:
    """Every plane of a fragment refined against the fragment's keyframes (deterministic)."""
    rng = np.random.default_rng(0)
    out, report = [], []
    for plane in planes:
        p, r = refine_plane(plane, views, config, rng)
        out.append(p)
        report.append(r)
    return out, report
