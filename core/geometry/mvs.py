"""RGB-only depth for the `mvs` geometry backend: plane-sweep multi-view stereo within one fragment.

For every keyframe (the reference) a few neighbouring keyframes with enough baseline are warped onto
it through families of planes (Collins 1996; Gallup et al. 2007, "Real-time plane-sweeping stereo with
multiple sweeping directions"):
  - fronto-parallel planes of the reference camera, sampled uniformly in inverse depth,
  - horizontal planes z = const of the z-up world (floor, tables, ceiling),
  - vertical planes along the two dominant wall directions (estimated per fragment from the keyframes'
    horizontal line segments, core/geometry/mvs_lines.py; else from the normals of the fronto-parallel
    pass and the sharpness of the point histograms; else the world axes).
The matching cost is 1 - ZNCC over a small window (box filters), aggregated over the neighbours as the
mean of the best k. Per pixel the best hypothesis over all families is refined with a parabola in
inverse depth; optionally (MvsConfig.fine_scale) also on images twice the working size: the pixel's
depth moved by +-1, 1/2, 1/4, 1/8 of its sweep step, the best of each three kept, a parabola through
the last three, the result averaged back onto the working grid. Pixels with weak texture, a high cost
or an ambiguous cost curve are dropped, and the survivors must agree with the depth maps of their
neighbours (multi-view geometric consistency).
Textureless surfaces therefore come back from the sweep as holes (depth 0), not as wrong depths; the
piecewise-planar densification (core/geometry/mvs_planar.py, mvs_layout.py) then fills uniform-colour
regions with planes fitted to their textured rims, propagated across shared edges, or the room's
bounding planes, each fill checked against the neighbour keyframes.

Units and frames: metres; depth along the camera z axis; poses 4x4 camera-to-world with OpenCV camera
axes in the z-up world. Pixel (row i, column j) has its centre at image coordinates (j + 0.5, i + 0.5).
"""

from __future__ import annotations

import math
import os
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Callable

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from ..errors import CancelledError, InputError
from .mvs_planar import (NeighbourView, PlanarFillConfig, apply_fills, colour_gain, cross_check_fills, propagate_fills,
                         propose_fills, segment_uniform_regions, snap_fill, wall_yaw_from_normals)
from .mvs_ceiling import CeilingEdgeConfig, ceiling_from_wall_tops
from .mvs_layout import layout_fills, layout_planes
from .mvs_lines import wall_yaw_from_lines
from .mvs_sweep import local_std, parabola_offset, pixel_rays, projection_terms, refine_argmin, sweep_costs


@dataclass
class MvsConfig:
    """Settings of the plane-sweep stereo. Units are in the names (m, deg, px; intensities 0-255)."""

    #: width of the internal working images, pixels (height keeps the aspect ratio); 0 = input size
    working_width_px: int = 160
    #: the depth maps come back at most this wide (height in proportion; intrinsics scale with the size,
    #: core/io/scannet.scale_intrinsics); 0 = the input size
    output_width_px: int = 0
    #: nearest depth hypothesis, metres (the farthest is the caller's max_depth_m)
    min_depth_m: float = 0.3
    #: most neighbouring keyframes matched against each reference
    max_neighbours: int = 3
    #: a neighbour needs at least this camera-centre distance from the reference, metres
    min_baseline_m: float = 0.04
    #: baselines up to this distance are preferred (longer is more precise), metres
    target_baseline_m: float = 0.25
    #: baselines longer than this score less, in proportion (a wide baseline's disparity steps between
    #: hypotheses span several pixels and its views differ more), metres; None = no such limit. Within
    #: a video's fragment the keyframes lie close together; a set of photos spans the whole room
    max_baseline_m: float | None = None
    #: largest angle between the optical axes of reference and neighbour, degrees
    max_view_angle_deg: float = 40.0
    #: a neighbour must see at least this fraction of the reference's view (sampled at 1 m and 2/3 max depth)
    min_view_overlap: float = 0.3
    #: fronto-parallel depth hypotheses (uniform in inverse depth)
    fronto_planes: int = 64
    #: hypotheses of each dominant-direction family (uniform in inverse plane distance)
    family_planes: int = 48
    #: sweep horizontal planes z = const
    sweep_horizontal: bool = True
    #: sweep vertical planes along the two dominant wall directions
    sweep_vertical: bool = True
    #: a dominant-direction family replaces the fronto-parallel result only if its cost is lower by this
    family_cost_margin: float = 0.02
    #: the wall direction (yaw of one wall normal about world z, degrees); None = estimate per fragment
    wall_yaw_deg: float | None = None
    #: estimate it from the keyframes' horizontal line segments (core/geometry/mvs_lines.py), falling back
    #: to the normals of the fronto-parallel stereo depth when the lines show no clear direction
    wall_yaw_from_lines: bool = True
    #: the room's wall direction from frames across the whole sequence (degrees; None = unknown), set by the
    #: pipeline: kept where the fragment's own lines support it, and used where they show no clear
    #: direction (instead of the stereo fallback)
    room_wall_yaw_deg: float | None = None
    #: ... "support": the fragment's line-yaw histogram at the room's direction, as a fraction of its peak
    room_yaw_min_support: float = 0.2
    #: the room's bounding planes found so far (world (normal, offset) pairs, n . X + d = 0), set by the
    #: pipeline from the map: candidates of the fragment's layout (core/geometry/mvs_layout.py) besides its
    #: own fills, so a wall the fragment sees too little of to fill is still where the map has it
    room_planes: tuple = ()
    #: a keyframe with no stereo neighbour in its own fragment (it turned on the spot) may match against
    #: the last this many keyframes of the previous fragment (``previous=``, with the depth maps computed
    #: for them there); 0 = the fragment's own keyframes only
    previous_keyframes: int = 3
    #: ZNCC window side, pixels at the working resolution (odd)
    window_px: int = 5
    #: views aggregated per pixel: the mean of the best k ZNCCs
    best_k_views: int = 2
    #: refine every pixel's depth at this multiple of the working resolution after the sweeps (1 = off):
    #: the sweep's minimum, moved by +-1, 1/2, 1/4 ... of its hypothesis step, scored on the finer images.
    #: 2 makes the depth more precise (a quarter less median error) for about 120 ms per keyframe; off by
    #: default because the planes of the synthetic rooms gain too little for sure (BENCHMARKS.md)
    fine_scale: int = 1
    #: levels of that refinement, and its ZNCC window (pixels at the fine resolution, odd)
    fine_levels: int = 4
    fine_window_px: int = 7
    #: hypotheses warped at once (memory / speed trade-off; small chunks stay in the CPU caches)
    chunk_planes: int = 2
    #: torch CPU threads during the call (restored afterwards); None = leave torch's setting. One thread is
    #: the robust choice on a small shared CPU: with two threads each short elementwise op waits for both
    #: cores, and any other busy process makes that several times slower than one thread
    torch_threads: int | None = 1
    #: reference keyframes swept at once, each in its own thread with its own torch ops (the sweeps of
    #: different references share nothing, so the depth maps are the same for any number); 0 = one per
    #: CPU core, at most 4. Only on the CPU: on CUDA the sweeps run one after the other
    sweep_workers: int = 0
    #: keep a pixel only if its aggregated cost 1 - ZNCC is at most this
    max_cost: float = 0.35
    #: ... and at most this fraction of the best cost outside +-2 hypotheses of its minimum (uniqueness)
    max_peak_ratio: float = 0.6
    #: ... and the intensity standard deviation of the reference window and of the 3x3 pixels around it
    #: is at least this (0-255 grey levels)
    min_intensity_std: float = 2.0
    #: relative depth tolerance of the multi-view geometric consistency check
    consistency_rel_tol: float = 0.015
    #: a pixel must agree with at least this many neighbours' depth maps (fewer if it has fewer)
    min_consistent_views: int = 1
    #: drop connected valid regions smaller than this many working-resolution pixels
    min_region_px: int = 12
    #: piecewise-planar densification of the holes (uniform-colour regions), core/geometry/mvs_planar.py
    planar_fill: PlanarFillConfig = field(default_factory=PlanarFillConfig)
    #: the ceiling's height from the walls' top edges where the layout finds none (core/geometry/mvs_ceiling.py)
    ceiling_edges: CeilingEdgeConfig = field(default_factory=CeilingEdgeConfig)


@dataclass
class StereoView:
    """A keyframe of an earlier fragment lent to a fragment's stereo as a neighbour (never a reference):
    HxWx3 uint8 RGB (the fragment's size), 3x3 intrinsics of it (pixels), 4x4 camera-to-world pose, and
    the float32 depth (metres along camera z, 0 = invalid; any size of the same aspect) that the stereo
    gave it in its own fragment."""

    color: np.ndarray
    K: np.ndarray
    pose_c2w: np.ndarray
    depth_m: np.ndarray


@dataclass
class MvsResult:
    """Depth maps plus what the stereo decided on the way (for diagnostics and benchmarks)."""

    #: one float32 (H, W) depth map per keyframe at the input resolution (at most output_width_px wide),
    #: metres, 0 = invalid
    depth_maps: list[np.ndarray]
    #: per keyframe, the indices of the keyframes it was matched against (n, n + 1, ... for the lent
    #: keyframes of the previous fragment, n = the fragment's keyframes)
    neighbours: list[list[int]]
    #: yaw of the dominant wall normal (vertical sweeps, planar fill), degrees (None = unknown, not swept)
    wall_yaw_deg: float | None
    #: True when wall_yaw_deg was estimated (from the fragment, or the room's from the sequence), False when
    #: given or the fallback
    wall_yaw_estimated: bool
    #: wall-clock seconds per stage
    timings_s: dict[str, float] = field(default_factory=dict)
    #: per keyframe, what the planar densification did (regions, planes, accepted fills, filled pixels)
    fill_stats: dict[int, dict] = field(default_factory=dict)


def estimate_depth_maps(colors: list[np.ndarray], Ks: list[np.ndarray], poses: list[np.ndarray], *,
                        device: str = "cpu", max_depth_m: float = 3.0,
                        config: MvsConfig | None = None, previous: list[StereoView] = (),
                        cancel: Callable[[], bool] | None = None,
                        progress: Callable[[float], None] | None = None) -> list[np.ndarray]:
    """Per-keyframe depth from plane-sweep stereo against the other keyframes of the fragment.

    colors: HxWx3 uint8 RGB keyframes (one size for all); Ks: their 3x3 intrinsics (pixels);
    poses: 4x4 camera-to-world (OpenCV axes, z-up world, metres). Returns one float32 HxW depth map per
    keyframe (metres along camera z, 0 = invalid or filtered; at most ``config.output_width_px`` wide).
    A keyframe without a usable neighbour (a single keyframe, no baseline, a non-finite pose) gets an
    all-zero map. ``previous``: keyframes of
    the previous fragment, of which the last ``config.previous_keyframes`` are the neighbours of a
    keyframe that has none in its own fragment (a set of photos may turn on the spot for a whole
    fragment). ``cancel()`` is asked before each keyframe's sweeps and planar-fill steps; when it
    returns True the call raises CancelledError. ``progress(fraction)`` is told after each of those
    steps how much of the work is done (0-1, the stages weighted by their typical cost; from the
    sweep threads, one call at a time)."""
    return run_mvs(colors, Ks, poses, device=device, max_depth_m=max_depth_m, config=config,
                   previous=previous, cancel=cancel, progress=progress).depth_maps


# ----------------------------------------------------------------------------------------------------------
# input handling


def _validate(colors, Ks, poses) -> tuple[int, int]:
    if not (len(colors) == len(Ks) == len(poses)):
        raise InputError(f"mvs: got {len(colors)} images, {len(Ks)} intrinsics and {len(poses)} poses; "
                         "they must match one to one")
    size = None
    for i, (c, K, T) in enumerate(zip(colors, Ks, poses)):
        c = np.asarray(c)
        if c.ndim != 3 or c.shape[2] != 3 or c.dtype != np.uint8:
            raise InputError(f"mvs: keyframe {i}: image must be HxWx3 uint8 RGB, got {c.shape} {c.dtype}")
        if np.asarray(K).shape != (3, 3) or not np.all(np.isfinite(K)):
            raise InputError(f"mvs: keyframe {i}: intrinsics must be a finite 3x3 matrix")
        if np.asarray(T).shape != (4, 4):
            raise InputError(f"mvs: keyframe {i}: pose must be a 4x4 matrix, got {np.asarray(T).shape}")
        if size is None:
            size = c.shape[:2]
        elif c.shape[:2] != size:
            raise InputError(f"mvs: keyframe {i} is {c.shape[1]}x{c.shape[0]} but keyframe 0 is "
                             f"{size[1]}x{size[0]}; all keyframes must share one size")
    return size if size is not None else (0, 0)


def one_image_size(colors: list[np.ndarray], Ks: list[np.ndarray],
                   poses: list[np.ndarray]) -> tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray]]:
    """Photos of a set brought to one size (the stereo matches images of one size), the camera of each
    changed to match, so every pixel still sees the same ray.

    The most common size is the target. A photo of the other orientation (portrait among landscape) is
    turned a quarter turn clockwise, its camera rolled with it about the optical axis (pose times a
    rotation, fx / fy and the principal point swapped); what still differs is resized, with the
    intrinsics scaled along each axis. colors: HxWx3 uint8; Ks: 3x3 pixels; poses: 4x4 camera-to-world."""
    sizes = [c.shape[:2] for c in colors]
    if len(set(sizes)) <= 1:
        return list(colors), list(Ks), list(poses)
    H, W = max(set(sizes), key=sizes.count)
    roll = np.eye(4)
    roll[:3, :3] = [[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]  # new camera axes in the old frame
    out_c, out_K, out_T = [], [], []
    for color, K, T in zip(colors, Ks, poses):
        h, w = color.shape[:2]
        K, T = np.asarray(K, np.float64), np.asarray(T, np.float64)
        if (h, w) != (H, W) and (h > w) != (H > W):
            # clockwise: new pixel (u', v') = (h - v, u) in continuous pixel coordinates
            color = cv2.rotate(color, cv2.ROTATE_90_CLOCKWISE)
            K = np.array([[K[1, 1], 0.0, h - K[1, 2]], [0.0, K[0, 0], K[0, 2]], [0.0, 0.0, 1.0]])
            T = T @ roll
            h, w = w, h
        if (h, w) != (H, W):
            color = cv2.resize(color, (W, H), interpolation=cv2.INTER_AREA)
            K = np.diag([W / w, H / h, 1.0]) @ K
        out_c.append(np.ascontiguousarray(color))
        out_K.append(K)
        out_T.append(T)
    return out_c, out_K, out_T


def _working_size(height: int, width: int, working_width_px: int) -> tuple[int, int]:
    if working_width_px <= 0 or working_width_px >= width:
        return height, width
    return max(8, int(round(height * working_width_px / width))), working_width_px


def _gray_float(color: np.ndarray, height: int, width: int) -> np.ndarray:
    g = cv2.cvtColor(np.ascontiguousarray(color), cv2.COLOR_RGB2GRAY)
    if g.shape != (height, width):
        g = cv2.resize(g, (width, height), interpolation=cv2.INTER_AREA)
    return g.astype(np.float32)


# ----------------------------------------------------------------------------------------------------------
# neighbour selection (numpy; tiny)


def select_neighbours(Ks: list[np.ndarray], poses: list[np.ndarray], image_size_hw: tuple[int, int],
                      max_depth_m: float, config: MvsConfig) -> list[list[int]]:
    """For each keyframe, up to config.max_neighbours other keyframes with baseline and view overlap.

    Score = overlap fraction * min(baseline / target_baseline_m, 1) (* min(max_baseline_m / baseline, 1)),
    best first."""
    n = len(poses)
    H, W = image_size_hw
    ok_pose = [bool(np.all(np.isfinite(T))) for T in poses]
    gv, gu = np.meshgrid(np.linspace(0.1, 0.9, 6) * H, np.linspace(0.1, 0.9, 8) * W, indexing="ij")
    pix = np.stack([gu.ravel(), gv.ravel(), np.ones(gu.size)])
    out: list[list[int]] = []
    for r in range(n):
        if not ok_pose[r]:
            out.append([])
            continue
        rays = np.linalg.inv(Ks[r]) @ pix
        pts_cam = np.concatenate([rays * d for d in (1.0, max(1.0, 2.0 * max_depth_m / 3.0))], axis=1)
        pts_w = poses[r][:3, :3] @ pts_cam + poses[r][:3, 3:4]
        cands = []
        for s in range(n):
            if s == r or not ok_pose[s]:
                continue
            baseline = float(np.linalg.norm(poses[s][:3, 3] - poses[r][:3, 3]))
            cosang = float(np.clip(poses[s][:3, 2] @ poses[r][:3, 2], -1.0, 1.0))
            if baseline < config.min_baseline_m or math.degrees(math.acos(cosang)) > config.max_view_angle_deg:
                continue
            Rs, ts = poses[s][:3, :3], poses[s][:3, 3:4]
            p = Ks[s] @ (Rs.T @ (pts_w - ts))
            z = p[2]
            with np.errstate(divide="ignore", invalid="ignore"):
                u, v = p[0] / z, p[1] / z
            inside = (z > 1e-6) & (u >= 0) & (u <= W) & (v >= 0) & (v <= H)
            overlap = float(inside.mean())
            if overlap < config.min_view_overlap:
                continue
            score = overlap * min(baseline / config.target_baseline_m, 1.0)
            if config.max_baseline_m is not None:
                score *= min(config.max_baseline_m / baseline, 1.0)
            cands.append((score, s))
        cands.sort(key=lambda t: -t[0])
        out.append([s for _, s in cands[: config.max_neighbours]])
    return out


# ----------------------------------------------------------------------------------------------------------
# sweep families


@dataclass
class _Family:
    """Planes at inverse distances inv_m (D,) from the reference camera; hypothesis z-depth at pixel p is
    1 / (inv_m * scale(p)). scale = 1 for fronto-parallel planes, |n . ray| for planes of normal n."""

    inv_m: torch.Tensor
    scale: torch.Tensor  # (P,)
    fronto: bool


def _family(scale: torch.Tensor, n_planes: int, min_depth_m: float, max_depth_m: float,
            fronto: bool = False) -> _Family:
    inv = torch.linspace(1.0 / max_depth_m, 1.0 / min_depth_m, n_planes, device=scale.device, dtype=scale.dtype)
    return _Family(inv, scale, fronto)


def _family_depths(fam: _Family, min_depth_m: float, max_depth_m: float):
    s = fam.scale.clamp_min(1e-6)
    depth = 1.0 / (fam.inv_m[:, None] * s[None])  # (D, P)
    ok = (depth >= min_depth_m) & (depth <= max_depth_m)
    depth = torch.where(ok, depth, torch.full_like(depth, max_depth_m))
    return depth, ok


def _depth_from_index(fam: _Family, index: torch.Tensor) -> torch.Tensor:
    """z-depth (..., P) at fractional hypothesis index (..., P)."""
    step = (fam.inv_m[-1] - fam.inv_m[0]) / max(1, fam.inv_m.numel() - 1)
    inv = fam.inv_m[0] + index * step
    return 1.0 / (inv * fam.scale.clamp_min(1e-6)).clamp_min(1e-9)


@dataclass
class _Best:
    """Per-pixel best hypothesis of one reference over the families swept so far (all (P,))."""

    depth: torch.Tensor
    cost: torch.Tensor
    second: torch.Tensor
    border: torch.Tensor
    #: inverse-depth step between neighbouring hypotheses of the winning sweep at the pixel, 1/m
    step_inv: torch.Tensor


def _sweep_family(fam: _Family, ref: dict, srcs: dict, cfg: MvsConfig, min_d: float, max_d: float) -> _Best:
    depths, ok = _family_depths(fam, min_d, max_d)
    if fam.fronto:
        depths, ok = depths[:, :1], None  # fronto-parallel: one depth per plane
    costs = sweep_costs(ref["gray"], srcs["gray"], srcs["a"], srcs["b"], depths, ok,
                        window_px=cfg.window_px, best_k=cfg.best_k_views, chunk=cfg.chunk_planes)
    index, fitted, second, border = refine_argmin(costs)
    P = index.numel()
    step = (fam.inv_m[-1] - fam.inv_m[0]) / max(1, fam.inv_m.numel() - 1)
    return _Best(_depth_from_index(fam, index.reshape(P)), fitted.reshape(P), second.reshape(P),
                 border.reshape(P), step * fam.scale.clamp_min(1e-6))


def _refine_fine(inv0: torch.Tensor, step_inv: torch.Tensor, ref_gray: torch.Tensor, srcs: dict, cfg: MvsConfig,
                 min_d: float, max_d: float) -> torch.Tensor:
    """Per-pixel refinement of inverse depth (P,) (1/m) at the fine resolution: each level evaluates the
    pixel's depth moved by +-h steps of its sweep (step_inv (P,), 1/m; h = 1, 1/2, 1/4, ...), keeps the best
    of three, and a parabola through the final triple gives the result. Returns inverse depth (P,)."""
    def costs_at(inv: torch.Tensor) -> torch.Tensor:  # (k, P) -> (k, P)
        dep = 1.0 / inv.clamp_min(1e-9)
        ok = (dep >= min_d) & (dep <= max_d)
        return sweep_costs(ref_gray, srcs["gray"], srcs["a"], srcs["b"], dep.clamp(min_d, max_d), ok,
                           window_px=cfg.fine_window_px, best_k=cfg.best_k_views, chunk=2).reshape(inv.shape[0], -1)

    inv = inv0.clone()
    cost = costs_at(inv[None])[0]
    cost_m = torch.full_like(cost, 2.0)  # unknown until evaluated
    cost_p = torch.full_like(cost, 2.0)
    h = 2.0
    for _ in range(cfg.fine_levels):
        h *= 0.5
        c = costs_at(torch.stack([inv - h * step_inv, inv + h * step_inv]))
        down = c[0] < torch.minimum(cost, c[1])
        up = (c[1] < torch.minimum(cost, c[0])) & ~down
        new_m = torch.where(down, cost_m, torch.where(up, cost, c[0]))
        new_p = torch.where(up, cost_p, torch.where(down, cost, c[1]))
        inv = torch.where(down, inv - h * step_inv, torch.where(up, inv + h * step_inv, inv))
        cost = torch.where(down, c[0], torch.where(up, c[1], cost))
        cost_m, cost_p = new_m, new_p
    offset, _ = parabola_offset(cost_m, cost, cost_p)
    known = (cost_m < 1.999) & (cost_p < 1.999)
    return inv + torch.where(known, offset, torch.zeros_like(offset)) * h * step_inv


def _merge(a: _Best | None, b: _Best, margin: float = 0.0) -> _Best:
    """Per pixel the better of two sweeps; b must beat a's cost by `margin` to win."""
    if a is None:
        return b
    # a minimum at the end of its valid range is unreliable and never wins over a proper one
    take = ((b.cost < a.cost - margin) & ~b.border) | (a.border & ~b.border) | (a.border & (b.cost < a.cost))
    fields = ("depth", "cost", "second", "border", "step_inv")
    return _Best(*(torch.where(take, getattr(b, f), getattr(a, f)) for f in fields))


def _photometric_filter(best: _Best, ref_std: torch.Tensor, cfg: MvsConfig, min_d: float, max_d: float):
    good = ((best.cost <= cfg.max_cost) & (best.cost <= cfg.max_peak_ratio * best.second) & ~best.border
            & (ref_std.reshape(-1) >= cfg.min_intensity_std) & (best.depth >= min_d) & (best.depth <= max_d))
    return torch.where(good, best.depth, torch.zeros_like(best.depth))


# ----------------------------------------------------------------------------------------------------------
# dominant wall direction


def _world_points(depth: torch.Tensor, rays: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
    return (pose[:3, :3] @ (rays * depth[None])) + pose[:3, 3:4]  # (3, P)


def estimate_wall_yaw_deg(depths: list[torch.Tensor], rays: list[torch.Tensor], poses: list[torch.Tensor],
                          height: int, width: int, step_px: int = 3) -> tuple[float | None, int]:
    """Yaw (degrees, in [0, 90)) of the dominant vertical-surface normal, from depth-map normals.

    Normals come from finite differences over +-step_px; those within 25 degrees of horizontal vote, folded
    modulo 90 degrees (walls meet at right angles), in a circularly smoothed 1-degree histogram.
    Returns (yaw or None when fewer than 200 normals voted, number of votes)."""
    yaws = []
    s = step_px
    for d, ray, T in zip(depths, rays, poses):
        X = _world_points(d, ray, T).T.reshape(height, width, 3)
        valid = (d > 0).reshape(height, width)
        dx = X[s:-s, 2 * s:] - X[s:-s, : -2 * s]
        dy = X[2 * s:, s:-s] - X[: -2 * s, s:-s]
        ok = valid[s:-s, 2 * s:] & valid[s:-s, : -2 * s] & valid[2 * s:, s:-s] & valid[: -2 * s, s:-s]
        ok &= valid[s:-s, s:-s]
        n = torch.linalg.cross(dx, dy, dim=-1)
        norm = n.norm(dim=-1)
        ok &= norm > 1e-9
        n = n / norm.clamp_min(1e-12)[..., None]
        # reject normals across depth discontinuities: differences far longer than the local pixel footprint
        zc = d.reshape(height, width)[s:-s, s:-s]
        ok &= (dx.norm(dim=-1) < 0.2 * zc * s) & (dy.norm(dim=-1) < 0.2 * zc * s)
        ok &= n[..., 2].abs() < math.sin(math.radians(25.0))
        nn = n[ok]
        if nn.numel():
            yaws.append(torch.atan2(nn[:, 1], nn[:, 0]))
    if not yaws:
        return None, 0
    yaw = torch.cat(yaws).cpu().numpy()
    if yaw.size < 200:
        return None, int(yaw.size)
    folded = np.degrees(yaw) % 90.0
    hist = np.bincount(np.floor(folded).astype(int) % 90, minlength=90).astype(float)
    kernel = np.exp(-0.5 * (np.arange(-6, 7) / 2.5) ** 2)
    smooth = np.array([np.dot(kernel, np.take(hist, np.arange(i - 6, i + 7), mode="wrap")) for i in range(90)])
    peak = int(np.argmax(smooth))
    # refine: circular mean of the votes within +-8 degrees of the peak
    diff = (folded - (peak + 0.5) + 45.0) % 90.0 - 45.0
    near = np.abs(diff) < 8.0
    refined = (peak + 0.5 + float(np.mean(diff[near]))) % 90.0 if near.any() else peak + 0.5
    return float(refined), int(yaw.size)


def _yaw_sharpness(xy: torch.Tensor, cand_deg: torch.Tensor, bin_m: float) -> torch.Tensor:
    """Sum of squared bin counts of the point coordinates along the two axes turned by each candidate."""
    th = torch.deg2rad(cand_deg)
    c, s = torch.cos(th)[:, None], torch.sin(th)[:, None]
    coords = torch.stack([c * xy[0] + s * xy[1], -s * xy[0] + c * xy[1]])  # (2, C, N)
    idx = torch.floor(coords / bin_m).long()
    idx = idx - idx.amin(-1, keepdim=True)
    n_bins = int(idx.max()) + 1
    groups = torch.arange(2 * len(cand_deg), device=idx.device).reshape(2, len(cand_deg), 1)
    hist = torch.bincount((groups * n_bins + idx).reshape(-1), minlength=2 * len(cand_deg) * n_bins)
    hist = hist.reshape(2, len(cand_deg), n_bins).to(xy.dtype)
    return (hist * hist).sum(-1).sum(0)


def refine_wall_yaw_deg(points_w: torch.Tensor, yaw_deg: float, search_deg: float = 45.0, step_deg: float = 0.25,
                        bin_m: float = 0.02, max_points: int = 20000) -> float:
    """Refine a wall yaw with the point cloud itself: walls are planes, so when the axes are aligned with
    them the histograms of the horizontal coordinates along the two axes are sharpest (sum of squared
    bin counts). Normal-based estimates are biased towards the viewing direction by fronto-parallel
    stereo (by 10 degrees and more); this one is not. Searches +-search_deg around yaw_deg in 1-degree
    steps, then +-1.5 degrees around the best in step_deg steps. points_w: (3, N) world points, metres.
    Returns degrees in [0, 90)."""
    if points_w.shape[1] < 200:
        return yaw_deg
    if points_w.shape[1] > max_points:  # an even subsample is plenty for histograms of 2 cm bins
        points_w = points_w[:, torch.linspace(0, points_w.shape[1] - 1, max_points, device=points_w.device).long()]
    xy = points_w[:2] - points_w[:2].mean(1, keepdim=True)
    dev, dt = points_w.device, points_w.dtype
    coarse_step = max(step_deg, 1.0)
    cand = torch.arange(-search_deg, search_deg + 1e-9, coarse_step, device=dev, dtype=dt) + yaw_deg
    best = float(cand[int(torch.argmax(_yaw_sharpness(xy, cand, bin_m)))])
    if coarse_step > step_deg:
        cand = torch.arange(-1.5, 1.5 + 1e-9, step_deg, device=dev, dtype=dt) + best
        best = float(cand[int(torch.argmax(_yaw_sharpness(xy, cand, bin_m)))])
    return best % 90.0


# ----------------------------------------------------------------------------------------------------------
# geometric consistency and output


def _sample_depth(depth_hw: torch.Tensor, u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Depth map (H, W) at continuous pixel coords (P,): bilinear where all four taps are valid, else nearest."""
    H, W = depth_hw.shape
    grid = torch.stack([2 * u / W - 1, 2 * v / H - 1], -1).reshape(1, 1, -1, 2)
    valid = (depth_hw > 0).to(depth_hw.dtype)
    stack = torch.stack([depth_hw, valid])[None]
    bil = F.grid_sample(stack, grid, mode="bilinear", padding_mode="zeros", align_corners=False)[0, :, 0]
    near = F.grid_sample(depth_hw[None, None], grid, mode="nearest", padding_mode="zeros",
                         align_corners=False)[0, 0, 0]
    full = bil[1] > 0.999
    return torch.where(full, bil[0] / bil[1].clamp_min(1e-6), near)


def geometric_consistency(depths: list[torch.Tensor], Ks: list[torch.Tensor], poses: list[torch.Tensor],
                          rays: list[torch.Tensor], neighbours: list[list[int]], height: int, width: int,
                          rel_tol: float, min_views: int) -> list[torch.Tensor]:
    """Keep ref pixels whose 3D point, seen from a neighbour, lies within rel_tol (relative) of the
    neighbour's own depth estimate, for at least min(min_views, #neighbours) neighbours."""
    out = []
    for r, d in enumerate(depths):
        nbrs = neighbours[r]
        if not nbrs:
            out.append(torch.zeros_like(d))
            continue
        X = _world_points(d, rays[r], poses[r])
        agree = torch.zeros_like(d, dtype=torch.int32)
        for s in nbrs:
            Rs, ts = poses[s][:3, :3], poses[s][:3, 3:4]
            Xs = Rs.T @ (X - ts)
            z = Xs[2]
            p = Ks[s] @ Xs
            zs = torch.where(z > 1e-6, z, torch.ones_like(z))
            u, v = p[0] / zs, p[1] / zs
            inside = (z > 1e-6) & (u >= 0) & (u <= width) & (v >= 0) & (v <= height)
            ds = _sample_depth(depths[s].reshape(height, width), u.clamp(0, width), v.clamp(0, height))
            ok = inside & (ds > 0) & ((z - ds).abs() <= rel_tol * ds)
            agree += ok.to(torch.int32)
        need = max(1, min(min_views, len(nbrs)))
        out.append(torch.where((agree >= need) & (d > 0), d, torch.zeros_like(d)))
    return out


def _remove_small_regions(depth_hw: np.ndarray, min_region_px: int) -> np.ndarray:
    """Zero 4-connected valid regions smaller than min_region_px pixels (isolated specks)."""
    if min_region_px <= 1:
        return depth_hw
    valid = depth_hw > 0
    if not valid.any():
        return depth_hw
    n, labels, stats, _ = cv2.connectedComponentsWithStats(valid.astype(np.uint8), connectivity=4)
    small = stats[:, cv2.CC_STAT_AREA] < min_region_px
    small[0] = False
    out = depth_hw.copy()
    out[small[labels]] = 0
    return out


def upsample_depth(depth_hw: torch.Tensor, height: int, width: int, rel_tol: float = 0.03) -> torch.Tensor:
    """Working-resolution depth (h, w) -> (height, width): bilinear where the four taps are valid and agree
    within rel_tol, nearest elsewhere (0 stays invalid)."""
    h, w = depth_hw.shape
    if (h, w) == (height, width):
        return depth_hw
    d = depth_hw[None, None]
    valid = (d > 0).to(d.dtype)
    bil_d = F.interpolate(d * valid, size=(height, width), mode="bilinear", align_corners=False)
    bil_v = F.interpolate(valid, size=(height, width), mode="bilinear", align_corners=False)
    near = F.interpolate(d, size=(height, width), mode="nearest-exact")
    bil = bil_d / bil_v.clamp_min(1e-6)
    ok = (bil_v > 0.999) & ((bil - near).abs() <= rel_tol * near)
    return torch.where(ok, bil, near)[0, 0]


# ----------------------------------------------------------------------------------------------------------
# the driver


def run_mvs(colors: list[np.ndarray], Ks: list[np.ndarray], poses: list[np.ndarray], *, device: str = "cpu",
            max_depth_m: float = 3.0, config: MvsConfig | None = None,
            previous: list[StereoView] = (), cancel: Callable[[], bool] | None = None,
            progress: Callable[[float], None] | None = None) -> MvsResult:
    """estimate_depth_maps plus diagnostics (neighbours, wall yaw, per-stage timings)."""
    cfg = config or MvsConfig()
    threads_before = torch.get_num_threads()
    if cfg.torch_threads is not None and str(device).startswith("cpu"):
        torch.set_num_threads(max(1, int(cfg.torch_threads)))
    try:
        return _run_mvs(colors, Ks, poses, device=device, max_depth_m=max_depth_m, cfg=cfg, previous=previous,
                        steps=_Steps(cancel, progress))
    finally:
        if torch.get_num_threads() != threads_before:
            torch.set_num_threads(threads_before)


def _sweep_workers(cfg: MvsConfig, device: torch.device, n_refs: int) -> int:
    """Threads for the per-reference sweeps: cfg.sweep_workers (0 = CPU cores, at most 4), 1 on CUDA."""
    if device.type != "cpu":
        return 1
    wanted = int(cfg.sweep_workers) if cfg.sweep_workers > 0 else min(4, os.cpu_count() or 1)
    return max(1, min(wanted, n_refs))


def _step_weights(cfg: MvsConfig) -> dict[str, float]:
    """Rough relative cost of one keyframe's step per stage, for progress: a sweep costs about its
    number of depth hypotheses (measured: fronto and families on 36 photos at 640 px, 2 CPU cores);
    the four planar-fill loops together about 0.6 fronto sweeps (same run). The fine refinement's
    weight is a guess (it is off by default): a quarter of a fronto sweep per f x f more pixels."""
    families = cfg.family_planes * (int(cfg.sweep_horizontal) + 2 * int(cfg.sweep_vertical))
    weights = {"sweep_fronto": float(cfg.fronto_planes), "sweep_families": float(families),
               "sweep_fine": 0.25 * cfg.fronto_planes * cfg.fine_scale ** 2 if cfg.fine_scale > 1 else 0.0}
    if cfg.planar_fill.enabled:
        loops = ["fill_regions", "fill_propagate", "fill_check"] + (["fill_layout"] if cfg.planar_fill.layout else [])
        weights.update({loop: 0.6 * cfg.fronto_planes / len(loops) for loop in loops})
    return weights


class _Steps:
    """The stereo's units of work (one keyframe's step of one stage): ``cancel()`` is asked before each
    (CancelledError), ``progress(fraction done)`` told after each. ``plan(weights)`` sets the stages'
    relative costs per keyframe; the sweep threads call ``done`` one at a time (a lock)."""

    def __init__(self, cancel: Callable[[], bool] | None = None, progress: Callable[[float], None] | None = None):
        self.cancel, self.progress = cancel, progress
        self.weights: dict[str, float] = {}
        self.total = self.finished = 0.0
        self._lock = threading.Lock()

    def plan(self, weights: dict[str, float], n_refs: int) -> None:
        """Stage -> relative cost of one keyframe's step, for ``n_refs`` reference keyframes."""
        self.weights = dict(weights)
        self.total = n_refs * sum(self.weights.values())

    def check(self) -> None:
        if self.cancel is not None and self.cancel():
            raise CancelledError("mvs: cancelled")

    def done(self, stage: str) -> None:
        if self.progress is None or self.total <= 0:
            return
        with self._lock:
            self.finished += self.weights.get(stage, 0.0)
            self.progress(min(1.0, self.finished / self.total))


def _map_refs(fn, refs: list[int], workers: int, steps: _Steps, stage: str) -> dict:
    """{r: fn(r)} over the reference keyframes, in `workers` threads (torch and OpenCV release the GIL in
    their kernels; each call stays on one core as the caller set torch's intra-op threads); each call is
    one of ``steps``' units of ``stage``."""
    def checked(r: int):
        steps.check()
        out = fn(r)
        steps.done(stage)
        return out

    if workers <= 1:
        return {r: checked(r) for r in refs}
    with ThreadPoolExecutor(max_workers=workers, thread_name_prefix="planarrecon-sweep") as pool:
        return dict(zip(refs, pool.map(checked, refs)))


def _run_mvs(colors, Ks, poses, *, device: str, max_depth_m: float, cfg: MvsConfig,
             previous: list[StereoView] = (), steps: _Steps | None = None) -> MvsResult:
    t_start = time.perf_counter()
    steps = steps or _Steps()
    H0, W0 = _validate(colors, Ks, poses)
    n = len(colors)
    Ho, Wo = _working_size(H0, W0, cfg.output_width_px)
    zeros = [np.zeros((Ho, Wo), np.float32) for _ in range(n)]
    if n == 0:
        return MvsResult([], [], None, False, {})
    if not (max_depth_m > cfg.min_depth_m):
        raise InputError(f"mvs: max_depth_m ({max_depth_m}) must exceed min_depth_m ({cfg.min_depth_m})")
    # lent keyframes of the previous fragment follow the fragment's own (indices n, n + 1, ...): neighbours only
    lent = [v for v in list(previous)[-cfg.previous_keyframes:] if cfg.previous_keyframes > 0
            and np.asarray(v.color).shape[:2] == (H0, W0) and np.asarray(v.depth_m).ndim == 2]
    colors = list(colors) + [v.color for v in lent]
    Ks_in = [np.asarray(K, np.float64) for K in Ks] + [np.asarray(v.K, np.float64) for v in lent]
    poses_in = [np.asarray(T, np.float64) for T in poses] + [np.asarray(v.pose_c2w, np.float64) for v in lent]
    n_all = len(colors)
    h, w = _working_size(H0, W0, cfg.working_width_px)
    scale = np.diag([w / W0, h / H0, 1.0])
    Ks_w = [scale @ K for K in Ks_in]
    neighbours = select_neighbours(Ks_w[:n], poses_in[:n], (h, w), max_depth_m, cfg)
    if lent and not all(neighbours):
        # a keyframe without a neighbour of its own fragment (it turned on the spot) matches lent ones too
        with_lent = select_neighbours(Ks_w, poses_in, (h, w), max_depth_m, cfg)
        neighbours = [nb if nb else with_lent[r] for r, nb in enumerate(neighbours)]
    neighbours += [[] for _ in lent]
    lent_depth = {n + j: cv2.resize(np.asarray(v.depth_m, np.float32), (w, h), interpolation=cv2.INTER_NEAREST)
                  for j, v in enumerate(lent)}
    if not any(neighbours):
        return MvsResult(zeros, neighbours[:n], None, False, {"total": time.perf_counter() - t_start})

    dev = torch.device(device)
    dt = torch.float32
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    used = sorted({i for r, nb in enumerate(neighbours) if nb for i in [r, *nb]})
    gray = {i: torch.from_numpy(_gray_float(colors[i], h, w)).to(dev) for i in used}
    # texture must also be present right at the pixel (3x3), not only somewhere in its window: this
    # limits "edge fattening" of textured foreground into textureless background to about one pixel
    std = {i: torch.minimum(local_std(gray[i], cfg.window_px), local_std(gray[i], 3)) for i in used}
    Kt = [torch.tensor(K, dtype=dt, device=dev) for K in Ks_w]
    Tt = [torch.tensor(T if np.all(np.isfinite(T)) else np.eye(4), dtype=dt, device=dev) for T in poses_in]
    rays = [pixel_rays(K, h, w) for K in Kt]
    refs = [r for r in range(n) if neighbours[r]]
    srcs = {}
    for r in refs:
        nb = neighbours[r]
        # relative poses in float64: world coordinates may be large, the baselines small
        rel = [torch.tensor(np.linalg.inv(poses_in[s]) @ poses_in[r], dtype=dt, device=dev) for s in nb]
        ab = [projection_terms(Kt[s], src_from_ref, rays[r]) for s, src_from_ref in zip(nb, rel)]
        srcs[r] = {"gray": torch.stack([gray[s] for s in nb])[:, None],
                   "a": torch.stack([a for a, _ in ab]), "b": torch.stack([b for _, b in ab])}
    timings["prepare"] = time.perf_counter() - t0
    min_d, max_d = float(cfg.min_depth_m), float(max_depth_m)

    steps.plan(_step_weights(cfg), len(refs))

    # pass 1: fronto-parallel planes
    t0 = time.perf_counter()
    ones = torch.ones(h * w, device=dev, dtype=dt)
    workers = _sweep_workers(cfg, dev, len(refs))

    def sweep_fronto(r: int) -> _Best:
        fam = _family(ones, cfg.fronto_planes, min_d, max_d, fronto=True)
        return _sweep_family(fam, {"gray": gray[r]}, srcs[r], cfg, min_d, max_d)

    best: dict[int, _Best] = _map_refs(sweep_fronto, refs, workers, steps, "sweep_fronto")
    timings["sweep_fronto"] = time.perf_counter() - t0

    # dominant wall direction
    t0 = time.perf_counter()
    yaw_deg, yaw_estimated = cfg.wall_yaw_deg, False
    yaw_from_lines = False
    if yaw_deg is None and cfg.wall_yaw_from_lines:
        yaw_deg, _ = wall_yaw_from_lines([colors[r] for r in refs], [Ks_in[r] for r in refs],
                                         [poses_in[r] for r in refs], room_yaw_deg=cfg.room_wall_yaw_deg,
                                         min_room_support=cfg.room_yaw_min_support, workers=workers)
        yaw_estimated = yaw_from_lines = yaw_deg is not None
        if yaw_deg is None and cfg.room_wall_yaw_deg is not None:
            yaw_deg = float(cfg.room_wall_yaw_deg) % 90.0
            yaw_estimated = yaw_from_lines = True
    if yaw_deg is None and (cfg.sweep_vertical or cfg.planar_fill.enabled):
        fronto = [_photometric_filter(best[r], std[r], cfg, min_d, max_d) for r in refs]
        yaw_deg, _ = estimate_wall_yaw_deg(fronto, [rays[r] for r in refs], [Tt[r] for r in refs], h, w)
        yaw_estimated = yaw_deg is not None
        if yaw_estimated:
            pts = torch.cat([_world_points(d, rays[r], Tt[r])[:, d > 0] for d, r in zip(fronto, refs)], 1)
            yaw_deg = refine_wall_yaw_deg(pts, yaw_deg)
    if yaw_deg is None and cfg.sweep_vertical:
        yaw_deg = 0.0  # fall back to the world axes
    timings["wall_direction"] = time.perf_counter() - t0

    # pass 2: horizontal and vertical plane families
    t0 = time.perf_counter()
    normals_w = []
    if cfg.sweep_horizontal:
        normals_w.append((0.0, 0.0, 1.0))
    if yaw_deg is not None and cfg.sweep_vertical:
        a = math.radians(yaw_deg)
        normals_w += [(math.cos(a), math.sin(a), 0.0), (-math.sin(a), math.cos(a), 0.0)]

    def sweep_families(r: int) -> _Best:
        fams = None
        for nw in normals_w:
            n_cam = Tt[r][:3, :3].T @ torch.tensor(nw, dtype=dt, device=dev)
            scale_p = (n_cam @ rays[r]).abs()
            fam = _family(scale_p, cfg.family_planes, min_d, max_d)
            fams = _merge(fams, _sweep_family(fam, {"gray": gray[r]}, srcs[r], cfg, min_d, max_d))
        return best[r] if fams is None else _merge(best[r], fams, cfg.family_cost_margin)

    best = _map_refs(sweep_families, refs, workers, steps, "sweep_families")
    timings["sweep_families"] = time.perf_counter() - t0

    # refinement on finer images
    t0 = time.perf_counter()
    if cfg.fine_scale > 1:
        f = int(cfg.fine_scale)
        hf, wf = f * h, f * w
        Kf = [torch.tensor(np.diag([wf / W0, hf / H0, 1.0]) @ K, dtype=dt, device=dev) for K in Ks_in]
        gray_f = {i: torch.from_numpy(_gray_float(colors[i], hf, wf)).to(dev) for i in used}

        def refined(r: int) -> _Best:
            nb = neighbours[r]
            rays_f = pixel_rays(Kf[r], hf, wf)
            rel = [torch.tensor(np.linalg.inv(poses_in[s]) @ poses_in[r], dtype=dt, device=dev) for s in nb]
            ab = [projection_terms(Kf[s], src_from_ref, rays_f) for s, src_from_ref in zip(nb, rel)]
            srcs_f = {"gray": torch.stack([gray_f[s] for s in nb])[:, None],
                      "a": torch.stack([a for a, _ in ab]), "b": torch.stack([b for _, b in ab])}
            b = best[r]
            # each fine pixel starts from its coarse pixel's depth and step
            inv0 = F.interpolate((1.0 / b.depth.clamp_min(1e-6)).reshape(1, 1, h, w), scale_factor=f, mode="nearest")
            step = F.interpolate(b.step_inv.reshape(1, 1, h, w), scale_factor=f, mode="nearest")
            inv = _refine_fine(inv0.reshape(-1), step.reshape(-1), gray_f[r], srcs_f, cfg, min_d, max_d)
            inv = F.avg_pool2d(inv.reshape(1, 1, hf, wf), f).reshape(-1)  # back to the working grid
            return _Best(1.0 / inv.clamp_min(1e-9), b.cost, b.second, b.border, b.step_inv)

        best = _map_refs(refined, refs, workers, steps, "sweep_fine")
    timings["sweep_fine"] = time.perf_counter() - t0

    # filtering
    t0 = time.perf_counter()
    raw = [torch.zeros(h * w, device=dev, dtype=dt) for _ in range(n_all)]
    for r in refs:
        raw[r] = _photometric_filter(best[r], std[r], cfg, min_d, max_d)
    for i, d in lent_depth.items():
        raw[i] = torch.from_numpy(d.reshape(-1)).to(device=dev, dtype=dt)
    consistent = geometric_consistency(raw, Kt, Tt, rays, neighbours, h, w, cfg.consistency_rel_tol,
                                       cfg.min_consistent_views)
    sparse = {r: _remove_small_regions(consistent[r].reshape(h, w).cpu().numpy(), cfg.min_region_px)
              for r in refs}
    timings["filter"] = time.perf_counter() - t0

    # piecewise-planar densification of the holes
    t0 = time.perf_counter()
    dense = dict(sparse)
    fill_stats = {}
    if cfg.planar_fill.enabled:
        dense, fill_stats = _planar_fill(colors, sparse, neighbours, refs, Ks_w, poses_in, rays, yaw_deg,
                                         yaw_from_lines or cfg.wall_yaw_deg is not None, h, w, min_d, max_d,
                                         cfg.planar_fill, cfg.room_planes, lent_depth, cfg.ceiling_edges, steps)
    timings["planar_fill"] = time.perf_counter() - t0
    out = []
    for r in range(n):
        if not neighbours[r]:
            out.append(zeros[r])
            continue
        d = torch.from_numpy(dense[r]).to(dev)
        out.append(upsample_depth(d, Ho, Wo).cpu().numpy().astype(np.float32))
    timings["total"] = time.perf_counter() - t_start
    return MvsResult(out, neighbours[:n], yaw_deg, yaw_estimated, timings, fill_stats)


def _dominant_axes_world(yaw_deg: float | None) -> np.ndarray:
    """Unit room directions in the world: z, and the two wall normals when the wall yaw is known."""
    axes = [(0.0, 0.0, 1.0)]
    if yaw_deg is not None:
        a = math.radians(yaw_deg)
        axes += [(math.cos(a), math.sin(a), 0.0), (-math.sin(a), math.cos(a), 0.0)]
    return np.array(axes)


def _ceiling_from_edges(room, colors, sparse, fills, refs, Ks_w, poses, rays_np, w: int,
                        cfg: CeilingEdgeConfig) -> list[tuple[np.ndarray, float]]:
    """The ceiling plane [(normal (0, 0, -1), offset = height)] from the top edges of the layout's walls
    (core/geometry/mvs_ceiling.py), searched in the full-size keyframes; [] when unclear."""
    walls = [(n_w, d_w) for n_w, d_w in room if abs(n_w[2]) < 0.1]
    if not walls:
        return []
    images, Ks, points = {}, {}, {}
    for r in refs:
        images[r] = np.ascontiguousarray(colors[r])
        scale = images[r].shape[1] / w
        Ks[r] = np.diag([scale, scale, 1.0]) @ Ks_w[r]
        depth = apply_fills(sparse[r], fills[r]).reshape(-1)
        valid = depth > 0
        points[r] = (poses[r][:3, :3] @ (rays_np[r][:, valid] * depth[valid])).T + poses[r][:3, 3]
    floors = [-d_w for n_w, d_w in room if n_w[2] > 0.9]  # z = -offset for the normal (0, 0, 1)
    height, _ = ceiling_from_wall_tops(walls, images, Ks, {r: poses[r] for r in refs}, points, cfg,
                                       floor_z_m=min(floors) if floors else None)
    return [] if height is None else [(np.array([0.0, 0.0, -1.0]), float(height))]


def _planar_fill(colors, sparse: dict[int, np.ndarray], neighbours: list[list[int]], refs: list[int],
                 Ks_w: list[np.ndarray], poses: list[np.ndarray], rays: list[torch.Tensor],
                 yaw_deg: float | None, yaw_trusted: bool, h: int, w: int, min_d: float, max_d: float,
                 cfg: PlanarFillConfig, room_planes: tuple = (),
                 lent_depth: dict[int, np.ndarray] | None = None,
                 ceiling_cfg: CeilingEdgeConfig | None = None,
                 steps: _Steps | None = None) -> tuple[dict[int, np.ndarray], dict[int, dict]]:
    """Planar fills of every reference keyframe (core/geometry/mvs_planar.py): region planes from their
    rims with normals snapped to the dominant directions (when the wall yaw is not trusted, i.e. came
    from the stereo normals, it is first re-estimated from the vertical region planes), planes
    propagated across shared edges, then the fragment's room-bounding planes (core/geometry/mvs_layout.py)
    in what is left; each fill checked against the stereo neighbours (photometric, free space of their
    stereo depth), then against their filled maps. ``lent_depth``: the depth of neighbours lent by the
    previous fragment (the maps it gave them), by index. Each keyframe's step of each loop is one of
    ``steps``' units (cancel asked before, progress told after)."""
    steps = steps or _Steps()
    used = sorted({i for r in refs for i in [r, *neighbours[r]]})
    rgb = {i: cv2.resize(np.ascontiguousarray(colors[i]), (w, h), interpolation=cv2.INTER_AREA)
           if colors[i].shape[:2] != (h, w) else np.ascontiguousarray(colors[i]) for i in used}
    rgb_f = {i: rgb[i].astype(np.float32) for i in used}
    rays_np = {r: rays[r].cpu().numpy().astype(np.float64) for r in refs}
    zeros = np.zeros((h, w), np.float32)
    up_w = np.array([0.0, 0.0, 1.0])

    lent_depth = lent_depth or {}

    def views_of(r: int, depths: dict[int, np.ndarray]) -> list[NeighbourView]:
        return [NeighbourView(rgb_f[s], depths.get(s, lent_depth.get(s, zeros)), Ks_w[s], np.linalg.inv(poses[s]) @ poses[r],
                              np.ones(3, np.float32)) for s in neighbours[r]]

    fills, stats, labels, views = {}, {}, {}, {}
    axes_w = _dominant_axes_world(yaw_deg if yaw_trusted else None)
    for r in refs:  # region planes (without a trusted wall direction only horizontal normals snap)
        steps.check()
        views[r] = views_of(r, sparse)
        for view in views[r]:
            view.gain = colour_gain(rgb_f[r], sparse[r], rays_np[r], view, h, w)
        R = poses[r][:3, :3]
        labels[r], _ = segment_uniform_regions(rgb[r], cfg)
        fills[r], stats[r] = propose_fills(sparse[r], rgb[r], rays_np[r], views[r], cfg, min_depth_m=min_d,
                                           max_depth_m=max_d, up_cam=R.T @ up_w, axes_cam=axes_w @ R,
                                           seed=r, labels=labels[r])
        steps.done("fill_regions")
    fill_yaw = yaw_deg
    if not yaw_trusted:
        normals = [poses[r][:3, :3] @ f.normal_cam for r in refs for f in fills[r]]
        weights = [len(f.pixels) for r in refs for f in fills[r]]
        from_fills = wall_yaw_from_normals(np.array(normals).reshape(-1, 3), np.array(weights, float),
                                           min_weight=0.02 * h * w)
        fill_yaw = from_fills if from_fills is not None else yaw_deg
    axes_w = _dominant_axes_world(fill_yaw)
    for r in refs:  # snap, then propagate across the regions' shared edges
        steps.check()
        R = poses[r][:3, :3]
        axes_cam = axes_w @ R
        fills[r] = [snap_fill(f, rays_np[r], axes_cam, cfg, min_d, max_d) for f in fills[r]]
        more, st = propagate_fills(sparse[r], labels[r], fills[r], rgb[r], rays_np[r], views[r], cfg,
                                   min_depth_m=min_d, max_depth_m=max_d, up_cam=R.T @ up_w, axes_cam=axes_cam)
        fills[r] += more
        stats[r].update(st)
        stats[r]["wall_yaw_deg"] = fill_yaw
        steps.done("fill_propagate")
    if cfg.layout:  # the room's bounding planes over the whole fragment fill what is left
        pts = []
        for r in refs:
            valid = sparse[r].reshape(-1) > 0
            cam = rays_np[r][:, valid] * sparse[r].reshape(-1)[valid]
            pts.append((poses[r][:3, :3] @ cam).T + poses[r][:3, 3])
        room = layout_planes(fills, {r: poses[r] for r in refs}, axes_w, h * w, cfg,
                             points_w=np.concatenate(pts) if pts else None, known_planes_w=room_planes)
        n_found = len(room)
        if ceiling_cfg is not None and ceiling_cfg.enabled and not any(n_w[2] < -0.9 for n_w, _ in room):
            room += _ceiling_from_edges(room, colors, sparse, fills, refs, Ks_w, poses, rays_np, w, ceiling_cfg)
        for r in refs:
            steps.check()
            more, st = layout_fills(sparse[r], labels[r], fills[r], rgb[r], rays_np[r], views[r], poses[r], room,
                                    cfg, min_depth_m=min_d, max_depth_m=max_d, second=tuple(range(n_found, len(room))))
            fills[r] += more
            stats[r].update(st)
            steps.done("fill_layout")
    first = {r: apply_fills(sparse[r], fills[r]) for r in refs}
    dense = {}
    for r in refs:
        steps.check()
        kept = cross_check_fills(fills[r], rays_np[r], views_of(r, first), h, w, cfg)
        stats[r]["cross_checked"] = len(kept)
        dense[r] = apply_fills(sparse[r], kept)
        stats[r]["filled_px"] = int(((dense[r] > 0) & (sparse[r] <= 0)).sum())
        steps.done("fill_check")
    return dense, stats
