"""Plane-sweep cost volumes in torch (CPU or CUDA), used by core/geometry/mvs.py.

Pixel convention: pixel (row i, column j) has its centre at image coordinates (j + 0.5, i + 0.5), so a
K scaled by s maps exactly onto an image resized by s. Depths are metres along the camera z axis.
All images here are single-channel float32 at the working resolution.
"""

from __future__ import annotations

import cv2
import numpy as np
import torch
import torch.nn.functional as F


#: use OpenCV's box filter for CPU float32 tensors (False: torch's avg_pool2d everywhere, as on CUDA)
USE_OPENCV_BOX = True


def box_mean(x: torch.Tensor, window_px: int) -> torch.Tensor:
    """Mean over a window_px x window_px box around each pixel of (..., H, W) float32.

    On the CPU OpenCV's running-sum box filter (borders reflected), several times faster than torch's
    avg_pool2d; elsewhere avg_pool2d (borders: mean of the pixels inside)."""
    shape = x.shape
    if USE_OPENCV_BOX and x.device.type == "cpu" and x.dtype == torch.float32:
        src = x.detach().numpy()  # strided views are fine: every 2D slice must be contiguous
        if src.strides[-1] != 4 or src.strides[-2] != 4 * shape[-1]:
            src = np.ascontiguousarray(src)
        src = src.reshape((-1,) + shape[-2:]) if src.ndim != 3 else src
        out = np.empty((src.shape[0],) + shape[-2:], np.float32)
        for i in range(src.shape[0]):
            cv2.boxFilter(src[i], -1, (window_px, window_px), dst=out[i], normalize=True,
                          borderType=cv2.BORDER_REFLECT_101)
        return torch.from_numpy(out).reshape(shape)
    y = x.reshape(-1, 1, shape[-2], shape[-1])
    r = window_px // 2
    y = F.avg_pool2d(y, window_px, stride=1, padding=r, count_include_pad=False)
    return y.reshape(shape)


def best_k_mean(x: torch.Tensor, k: int) -> torch.Tensor:
    """Mean of the k largest values along dim 0."""
    V = x.shape[0]
    if k >= V:
        return x.mean(0)
    if V == 3 and k == 2:  # elementwise: much faster than reductions over a short leading dim on the CPU
        return (x[0] + x[1] + x[2] - torch.minimum(torch.minimum(x[0], x[1]), x[2])).mul_(0.5)
    if V == 2 and k == 1:
        return torch.maximum(x[0], x[1])
    return x.topk(k, dim=0).values.mean(0)


def local_std(gray: torch.Tensor, window_px: int) -> torch.Tensor:
    """Intensity standard deviation over a window_px x window_px window (gray in 0-255 units)."""
    mu = box_mean(gray, window_px)
    return (box_mean(gray * gray, window_px) - mu * mu).clamp_min(0.0).sqrt()


def pixel_rays(K: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """(3, H*W) camera rays K^-1 [u, v, 1] through the pixel centres (z component 1)."""
    dev, dt = K.device, K.dtype
    v, u = torch.meshgrid(torch.arange(height, device=dev, dtype=dt) + 0.5,
                          torch.arange(width, device=dev, dtype=dt) + 0.5, indexing="ij")
    pix = torch.stack([u.reshape(-1), v.reshape(-1), torch.ones(height * width, device=dev, dtype=dt)])
    return torch.linalg.inv(K) @ pix


def projection_terms(K_src: torch.Tensor, src_from_ref: torch.Tensor, rays_ref: torch.Tensor):
    """Terms (a, b) with homogeneous source pixel = a * depth + b for ref rays (3, P) at z-depth `depth`.

    a: (3, P) = K_src R rays, b: (3, 1) = K_src t, for src_from_ref = [R t] (4x4, ref camera to src camera)."""
    a = K_src @ (src_from_ref[:3, :3] @ rays_ref)
    b = K_src @ src_from_ref[:3, 3:4]
    return a, b


def sweep_costs(ref_gray: torch.Tensor, src_stack: torch.Tensor, proj_a: torch.Tensor, proj_b: torch.Tensor,
                depths: torch.Tensor, depth_ok: torch.Tensor | None, *, window_px: int, best_k: int,
                chunk: int) -> torch.Tensor:
    """Aggregated matching cost (1 - ZNCC, in [0, 2]) of every depth hypothesis at every ref pixel.

    ref_gray: (H, W) reference image (0-255). src_stack: (V, 1, Hs, Ws) neighbour images.
    proj_a: (V, 3, P), proj_b: (V, 3, 1) from projection_terms (P = H*W).
    depths: (D, P) or (D, 1) z-depth of each hypothesis at each ref pixel, metres.
    depth_ok: (D, P) bool or None: hypotheses that are in range at that pixel.
    The ZNCC is that of the window_px x window_px reference window and the warped neighbour window (box
    filters on the warped stack). Per pixel and hypothesis, views are aggregated as the mean of the best
    `best_k` ZNCCs; outside its image a view is zero-padded, so a window there is flat and scores ZNCC 0.
    Invalid hypotheses get cost 2. Returns (D, H, W)."""
    H, W = ref_gray.shape
    V, _, Hs, Ws = src_stack.shape
    D = depths.shape[0]
    dev, dt = ref_gray.device, ref_gray.dtype
    k = max(1, min(best_k, V))
    out = torch.empty(D, H, W, device=dev, dtype=dt)
    # projection straight into grid_sample coordinates: g = (2 u / Ws - 1, 2 v / Hs - 1) = (hx / hz, hy / hz)
    ax, ay, az = (2.0 * proj_a[:, 0] / Ws - proj_a[:, 2])[:, None], (2.0 * proj_a[:, 1] / Hs - proj_a[:, 2])[:, None], \
        proj_a[:, 2][:, None]  # (V, 1, P)
    bx, by, bz = (2.0 * proj_b[:, 0] / Ws - proj_b[:, 2])[:, None], (2.0 * proj_b[:, 1] / Hs - proj_b[:, 2])[:, None], \
        proj_b[:, 2][:, None]  # (V, 1, 1)
    grid = torch.empty(V, min(chunk, D), H * W, 2, device=dev, dtype=dt)
    invalid_cost = None if depth_ok is None else (~depth_ok).to(dt).mul_(2.0)
    mu_r = box_mean(ref_gray, window_px)
    var_r = (box_mean(ref_gray * ref_gray, window_px) - mu_r * mu_r).clamp_min(0.0)
    for d0 in range(0, D, chunk):
        d1 = min(D, d0 + chunk)
        c = d1 - d0
        dep = depths[d0:d1][None]  # (1, c, P or 1)
        g = grid[:, :c]
        inv_z = torch.addcmul(bz, az, dep).clamp_(min=1e-6).reciprocal_()  # behind the camera: far outside
        torch.mul(torch.addcmul(bx, ax, dep), inv_z, out=g[..., 0])
        torch.mul(torch.addcmul(by, ay, dep), inv_z, out=g[..., 1])
        # zero padding: a window wholly outside the image is flat and scores ZNCC 0
        S = F.grid_sample(src_stack, g.reshape(V, c * H, W, 2), mode="bilinear", padding_mode="zeros",
                          align_corners=False).reshape(V, c, H, W)
        mu_s = box_mean(S, window_px)
        # rounding leaves a flat window's variance slightly negative (a saturated patch: 255 everywhere),
        # and with a textured reference window var_s * var_r + 1 < 0 gave NaN, which wins the argmin
        var_s = torch.addcmul(box_mean(S * S, window_px), mu_s, mu_s, value=-1.0).clamp_min_(0.0)
        cov = torch.addcmul(box_mean(S * ref_gray, window_px), mu_s, mu_r, value=-1.0)
        # |zncc| < 1 up to rounding; the +1 (grey levels squared) keeps flat windows at zncc 0
        zncc = cov.mul_(var_s.mul_(var_r).add_(1.0).rsqrt_())
        cost = best_k_mean(zncc, k).neg_().add_(1.0)
        if depth_ok is not None:  # out-of-range hypotheses cost 2 (a float max: bool masking is slow on the CPU)
            cost = torch.maximum(cost, invalid_cost[d0:d1].reshape(c, H, W))
        out[d0:d1] = cost
    return out


def refine_argmin(costs: torch.Tensor, exclusion: int = 2):
    """Per pixel best hypothesis of a (D, H, W) cost volume with a parabola fit around it.

    Returns (index + subpixel offset (H, W) float, fitted minimum cost (H, W), second-best cost outside
    +-exclusion hypotheses of the minimum (H, W), at_border (H, W) bool: the minimum is the first or last
    hypothesis or next to an out-of-range one (cost 2))."""
    D = costs.shape[0]
    c0, idx = costs.min(0)
    im = (idx - 1).clamp_min(0)
    ip = (idx + 1).clamp_max(D - 1)
    cm = costs.gather(0, im[None])[0]
    cp = costs.gather(0, ip[None])[0]
    offset, fitted = parabola_offset(cm, c0, cp)
    # second best: blank the hypotheses around the minimum (scatter of 2*exclusion+1 slices), then amin
    near = idx[None] + torch.arange(-exclusion, exclusion + 1, device=costs.device)[:, None, None]
    second = costs.clone().scatter_(0, near.clamp_(0, D - 1), 2.0).amin(0)
    # a minimum next to the end of the valid range (the ends, or a neighbour out of the depth range: cost 2)
    at_border = (idx == 0) | (idx == D - 1) | (cm >= 1.999) | (cp >= 1.999)
    return idx.to(costs.dtype) + offset, fitted, second, at_border


def parabola_offset(cm: torch.Tensor, c0: torch.Tensor, cp: torch.Tensor):
    """Vertex of the parabola through (-1, cm), (0, c0), (1, cp): (offset in [-0.5, 0.5], fitted cost)."""
    denom = cm - 2.0 * c0 + cp
    ok = denom > 1e-6
    offset = torch.where(ok, 0.5 * (cm - cp) / torch.where(ok, denom, torch.ones_like(denom)),
                         torch.zeros_like(denom)).clamp(-0.5, 0.5)
    return offset, c0 - 0.25 * (cm - cp) * offset
