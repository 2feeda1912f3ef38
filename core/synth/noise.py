"""Sensor noise for the synthetic frames (pure numpy + OpenCV).

Depth, like a structured-light sensor (Kinect / Structure-class):
* axial Gaussian noise growing with depth, sigma(z) = a + b (z - 0.4)^2 metres
  (Nguyen et al. 2012), larger at grazing angles, partly spatially correlated;
* disparity quantisation: depth steps of z^2 / (f b) * subpixel (reference focal
  length and baseline of the projector-camera pair, not of the colour camera);
* holes: at grazing angles, on the far side of depth edges (projector shadow), in
  random clumps and single-pixel speckle, and outside the working range.
Colour: signal-dependent shot noise plus read noise, on 8-bit sRGB values.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass
class DepthNoiseModel:
    """Parameters of the depth noise (metres, pixels, degrees)."""

    sigma_a_m: float = 0.0012
    sigma_b_per_m: float = 0.0019
    correlated_fraction: float = 0.5
    focal_ref_px: float = 580.0
    baseline_m: float = 0.075
    subpixel: float = 1.0 / 8.0
    grazing_start_deg: float = 72.0
    grazing_end_deg: float = 86.0
    edge_jump_rel: float = 0.04
    clump_fraction: float = 0.004
    speckle_fraction: float = 0.002
    min_depth_m: float = 0.3
    max_depth_m: float = 5.0


def add_depth_noise(depth_m: np.ndarray, cos_incidence: np.ndarray, rng: np.random.Generator,
                    model: DepthNoiseModel = DepthNoiseModel()) -> np.ndarray:
    """Noisy (H, W) float32 depth in metres (0 = invalid) from exact depth and |cos| of the incidence angle."""
    z = np.asarray(depth_m, dtype=np.float64)
    valid = z > 0
    h, w = z.shape
    theta = np.degrees(np.arccos(np.clip(cos_incidence, 0.0, 1.0)))
    sigma = model.sigma_a_m + model.sigma_b_per_m * (z - 0.4) ** 2
    sigma *= 1.0 + 2.0 * np.clip((theta - 60.0) / 30.0, 0.0, 1.0) ** 2
    smooth = cv2.GaussianBlur(rng.normal(0, 1, (h, w)).astype(np.float32), (0, 0), 3.0)
    smooth /= max(float(smooth.std()), 1e-9)
    cf = model.correlated_fraction
    noise = np.sqrt(1 - cf ** 2) * rng.normal(0, 1, (h, w)) + cf * smooth
    zn = z + sigma * noise
    # disparity quantisation
    fb = model.focal_ref_px * model.baseline_m
    with np.errstate(divide="ignore", invalid="ignore"):
        disp = fb / zn
        disp_q = np.rint(disp / model.subpixel) * model.subpixel
        zq = np.where(disp_q > 0, fb / disp_q, 0.0)
    out = np.where(valid, zq, 0.0)
    drop = ~valid
    # grazing angles
    p_graze = np.clip((theta - model.grazing_start_deg) / (model.grazing_end_deg - model.grazing_start_deg), 0, 1)
    drop |= rng.uniform(size=(h, w)) < p_graze
    # depth edges: the far side of every jump loses 1-2 pixels
    zz = np.where(valid, z, 0.0)
    far_side = np.zeros((h, w), bool)
    jump = lambda a, b: (b > 0) & (a - b > model.edge_jump_rel * a)
    far_side[:, 1:] |= jump(zz[:, 1:], zz[:, :-1])
    far_side[:, :-1] |= jump(zz[:, :-1], zz[:, 1:])
    far_side[1:, :] |= jump(zz[1:, :], zz[:-1, :])
    far_side[:-1, :] |= jump(zz[:-1, :], zz[1:, :])
    grow = cv2.dilate(far_side.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    drop |= far_side | (grow & (rng.uniform(size=(h, w)) < 0.5))
    # clumps and speckle
    if model.clump_fraction > 0:
        cells = max(2, min(h, w) // 6)
        coarse = rng.uniform(size=(max(2, h * cells // max(h, w)), cells)).astype(np.float32)
        field = cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC)
        field += 0.15 * rng.normal(0, 1, (h, w)).astype(np.float32)
        drop |= field > np.quantile(field, 1 - model.clump_fraction)
    drop |= rng.uniform(size=(h, w)) < model.speckle_fraction
    drop |= (out < model.min_depth_m) | (out > model.max_depth_m)
    out[drop] = 0.0
    return out.astype(np.float32)


def add_rgb_noise(rgb: np.ndarray, rng: np.random.Generator, shot: float = 0.0006, read: float = 1.5 / 255.0,
                  blur_px: float = 0.0) -> np.ndarray:
    """Shot + read noise on an (H, W, 3) uint8 sRGB image (values in [0, 1]: var = shot * x + read^2)."""
    x = rgb.astype(np.float32) / 255.0
    if blur_px > 0:
        x = cv2.GaussianBlur(x, (0, 0), blur_px)
    sigma = np.sqrt(shot * x + read ** 2)
    x = x + sigma * rng.normal(0, 1, x.shape).astype(np.float32)
    return np.clip(np.rint(x * 255.0), 0, 255).astype(np.uint8)
