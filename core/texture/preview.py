"""Textured renders of the plane meshes: previews and held-out-view quality checks."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from ..io.frames import FrameSequence
from ..planes import PlaneMesh
from .raster import mesh_frame, render_planes
from ..io.atomic import write_bytes_atomic


def _uv_from_plane(mesh: PlaneMesh) -> np.ndarray:
    """(2, 3) affine map plane coords (uv_metric) -> uv, fitted on the vertices (exact)."""
    uvm = np.asarray(mesh.uv_metric, float)
    A = np.c_[uvm, np.ones(len(uvm))]
    coef, *_ = np.linalg.lstsq(A, np.asarray(mesh.uv, float), rcond=None)
    return coef.T


def _bilinear(image: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear sample (N, 3) float32 of image at pixel coords (centres at +0.5), edge-clamped."""
    h, w = image.shape[:2]
    xf, yf = np.clip(x - 0.5, 0, w - 1), np.clip(y - 0.5, 0, h - 1)
    x0, y0 = np.floor(xf).astype(np.int64), np.floor(yf).astype(np.int64)
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    ax, ay = (xf - x0)[:, None], (yf - y0)[:, None]
    img = image.astype(np.float32)
    top = img[y0, x0] * (1 - ax) + img[y0, x1] * ax
    bot = img[y1, x0] * (1 - ax) + img[y1, x1] * ax
    return top * (1 - ay) + bot * ay


def render_textured(meshes: list[PlaneMesh], K: np.ndarray, pose: np.ndarray, width: int,
                    height: int, background: tuple[int, int, int] = (0, 0, 0)) -> tuple[np.ndarray, np.ndarray]:
    """Render the textured plane meshes from a camera (K pixels, pose camera-to-world, OpenCV axes).

    Returns (color (h, w, 3) uint8 RGB, mask (h, w) bool: pixels that show a plane). Meshes
    without an image are drawn mid grey."""
    render = render_planes(meshes, K, pose, width, height, [mesh_frame(m) for m in meshes], with_coords=True)
    color = np.empty((height, width, 3), np.uint8)
    color[:] = background
    for mi, mesh in enumerate(meshes):
        ys, xs = np.nonzero(render.index == mi)
        if len(ys) == 0:
            continue
        if mesh.image is None or mesh.uv is None:
            color[ys, xs] = 128
            continue
        M = _uv_from_plane(mesh)
        p2 = render.coords[ys, xs].astype(np.float64)
        uv = p2 @ M[:, :2].T + M[:, 2]
        h, w = mesh.image.shape[:2]
        col = _bilinear(mesh.image, uv[:, 0] * w, (1 - uv[:, 1]) * h)
        color[ys, xs] = np.clip(np.round(col), 0, 255).astype(np.uint8)
    return color, render.index >= 0


def masked_psnr(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> float:
    """PSNR (dB, peak 255) between two uint8 images over the pixels where mask is True."""
    m = np.asarray(mask, bool)
    if not m.any():
        return float("nan")
    diff = a.astype(np.float64)[m] - b.astype(np.float64)[m]
    mse = float((diff ** 2).mean())
    return float("inf") if mse == 0 else float(10 * np.log10(255.0 ** 2 / mse))


def exposure_matched(render: np.ndarray, frame: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The render with one gain per colour channel applied, the least-squares gains (3,) that best
    match ``frame`` over the masked pixels: a frame's own exposure and white balance (a phone's
    automatic exposure changes them from frame to frame), which no static texture can know."""
    m = np.asarray(mask, bool)
    out = render.copy()
    if not m.any():
        return out, np.ones(3)
    a = render[m].astype(np.float64)
    b = frame[m].astype(np.float64)
    gains = (a * b).sum(0) / np.maximum((a * a).sum(0), 1e-9)
    out[m] = np.clip(np.rint(a * gains), 0, 255).astype(np.uint8)
    return out, gains


def write_preview_png(meshes: list[PlaneMesh], sequence: FrameSequence, frame_index: int,
                      path: str | os.PathLike, side_by_side: bool = True) -> Path:
    """Render the textured meshes from frame ``frame_index``'s viewpoint and write a PNG (the
    frame itself on the left when ``side_by_side``). Written atomically; returns the path."""
    frame = sequence.frame(frame_index)
    h, w = frame.color.shape[:2]
    render, _ = render_textured(meshes, frame.K_color, frame.pose, w, h)
    image = np.concatenate([frame.color, render], axis=1) if side_by_side else render
    path = Path(path)
    ok, data = cv2.imencode(".png", cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    if not ok:
        raise RuntimeError(f"could not encode the preview of frame {frame_index}")
    write_bytes_atomic(path, data.tobytes())
    return path


def masked_ssim(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> float:
    """Mean SSIM (Wang et al. 2004: 11x11 Gaussian window, sigma 1.5, on grey levels 0-255) over
    the pixels where mask is True."""
    m = np.asarray(mask, bool)
    if not m.any():
        return float("nan")
    x = cv2.cvtColor(a, cv2.COLOR_RGB2GRAY).astype(np.float64)
    y = cv2.cvtColor(b, cv2.COLOR_RGB2GRAY).astype(np.float64)
    blur = lambda im: cv2.GaussianBlur(im, (11, 11), 1.5)  # noqa: E731
    mx, my = blur(x), blur(y)
    vx, vy, cxy = blur(x * x) - mx * mx, blur(y * y) - my * my, blur(x * y) - mx * my
    c1, c2 = (0.01 * 255) ** 2, (0.03 * 255) ** 2
    ssim = ((2 * mx * my + c1) * (2 * cxy + c2)) / ((mx * mx + my * my + c1) * (vx + vy + c2))
    return float(ssim[m].mean())


def held_out_texture_quality(meshes: list[PlaneMesh], sequence: FrameSequence, keyframe_indices: list[int],
                             max_frames: int = 10) -> dict:
    """PSNR / SSIM of the textured planes rendered into frames that were NOT keyframes, against those
    real frames, masked to the pixels the planes cover. Up to ``max_frames`` evenly spread frames.

    ``psnr_db`` compares the render as it is; ``psnr_exposure_db`` first matches the render's
    exposure to each frame with one gain per channel (:func:`exposure_matched`): the texture's
    error without the frame-to-frame exposure changes (and a view-dependent light's overall level)."""
    keys = set(int(i) for i in keyframe_indices)
    held = [i for i in range(len(sequence)) if i not in keys]
    if not held or not meshes:
        return {"frames": 0, "psnr_db": None, "psnr_exposure_db": None, "ssim": None}
    pick = [held[int(j)] for j in np.linspace(0, len(held) - 1, min(max_frames, len(held))).round()]
    psnrs, matched, ssims = [], [], []
    for i in dict.fromkeys(pick):
        frame = sequence.frame(i)
        h, w = frame.color.shape[:2]
        render, mask = render_textured(meshes, frame.K_color, frame.pose, w, h)
        if mask.mean() < 0.01:
            continue
        psnrs.append(masked_psnr(render, frame.color, mask))
        matched.append(masked_psnr(exposure_matched(render, frame.color, mask)[0], frame.color, mask))
        ssims.append(masked_ssim(render, frame.color, mask))
    if not psnrs:
        return {"frames": 0, "psnr_db": None, "psnr_exposure_db": None, "ssim": None}
    return {"frames": len(psnrs), "psnr_db": float(np.median(psnrs)),
            "psnr_exposure_db": float(np.median(matched)), "ssim": float(np.median(ssims))}
