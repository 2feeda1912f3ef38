"""Dominant wall direction of a fragment from image line segments (vanishing directions).

Rooms are mostly Manhattan: the horizontal edges of walls, floor, ceiling, tiles, windows and furniture run
along two perpendicular horizontal directions. With the world's up axis known (z-up poses), every image
segment that is not vertical in 3D back-projects, if horizontal, to a unique world direction: the
intersection of its interpretation plane (through the camera centre and the segment) with the
horizontal plane. The yaws of those directions, folded modulo 90 degrees and weighted by segment length,
peak at the wall direction. Line segments exist even on textureless walls (their edges and corners), so
this works where stereo depth is sparse, and it needs no depth at all. Segments are found in each colour
channel: the edge between two surfaces of equal brightness but different colour (a painted wall against
a tiled floor) is invisible in a grey image.

Units: degrees for yaw (of a wall normal about world z, in [0, 90)); pixels for segments. Poses are 4x4
camera-to-world with OpenCV camera axes in the z-up world.
"""

from __future__ import annotations

import math
import os
from collections import deque
from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np


def horizontal_line_yaws(color: np.ndarray, K: np.ndarray, pose: np.ndarray, *, width_px: int = 320,
                         min_length_px: float = 8.0, vertical_tol_deg: float = 10.0) -> tuple[np.ndarray, np.ndarray]:
    """Yaws (degrees, [0, 90)) of the world directions of an image's line segments taken as horizontal,
    and the segments' lengths (pixels at the input size) as weights.

    color: HxWx3 uint8 RGB; K: its 3x3 intrinsics; pose: 4x4 camera-to-world. Segments come from OpenCV's
    LSD on each channel of a width_px-wide copy (an edge seen in several channels counts once per channel;
    segments shorter than min_length_px there are dropped); segments pointing at the vertical vanishing
    point (within vertical_tol_deg) are left out (vertical in 3D, they say nothing about the yaw)."""
    small = np.ascontiguousarray(color)
    if small.ndim == 2:
        small = small[..., None]
    scale = min(1.0, width_px / small.shape[1])
    if scale < 1.0:
        small = cv2.resize(small, (width_px, max(8, int(round(small.shape[0] * scale)))), interpolation=cv2.INTER_AREA)
        small = small.reshape(small.shape[:2] + (-1,))
    lsd = cv2.createLineSegmentDetector()
    found = [lsd.detect(np.ascontiguousarray(small[..., c]))[0] for c in range(small.shape[2])]
    found = [f.reshape(-1, 4) for f in found if f is not None and len(f)]
    if not found:
        return np.zeros(0), np.zeros(0)
    # LSD puts pixel centres at integer coordinates, this project at +0.5; then back to the input size
    seg = (np.concatenate(found).astype(np.float64) + 0.5) / scale
    a, b = seg[:, :2], seg[:, 2:]
    length = np.linalg.norm(b - a, axis=1)
    keep = length * scale >= min_length_px
    K_inv = np.linalg.inv(K)
    R = np.asarray(pose, float)[:3, :3]
    ra = np.c_[a, np.ones(len(a))] @ K_inv.T
    rb = np.c_[b, np.ones(len(b))] @ K_inv.T
    m_world = np.cross(ra, rb) @ R.T  # interpretation-plane normals in the world
    m_world /= np.maximum(np.linalg.norm(m_world, axis=1, keepdims=True), 1e-12)
    # vertical in 3D: the segment points at the image of the vertical vanishing point
    vz = K @ (R.T @ np.array([0.0, 0.0, 1.0]))
    mid = 0.5 * (a + b)
    direction = (b - a) / np.maximum(length[:, None], 1e-9)
    if abs(vz[2]) > 1e-9 * np.linalg.norm(vz):
        to_vp = vz[:2] / vz[2] - mid
    else:
        to_vp = np.repeat(vz[None, :2], len(mid), 0)
    to_vp /= np.maximum(np.linalg.norm(to_vp, axis=1, keepdims=True), 1e-9)
    keep &= np.abs((direction * to_vp).sum(1)) < math.cos(math.radians(vertical_tol_deg))
    d = np.cross(m_world, np.array([0.0, 0.0, 1.0]))  # the horizontal direction in the interpretation plane
    dn = np.linalg.norm(d, axis=1)
    keep &= dn > 0.5  # a plane nearly horizontal itself (a segment at the horizon) has no stable direction
    d = d[keep] / dn[keep, None]
    yaw = np.degrees(np.arctan2(d[:, 1], d[:, 0])) % 90.0
    return yaw, length[keep]


def wall_yaw_from_lines(colors: list[np.ndarray], Ks: list[np.ndarray], poses: list[np.ndarray], *,
                        min_peak_ratio: float = 8.0, min_weight_px: float = 400.0,
                        room_yaw_deg: float | None = None, min_room_support: float = 0.2,
                        workers: int = 1) -> tuple[float | None, float]:
    """Dominant wall yaw (degrees, [0, 90)) of keyframes from their horizontal line directions
    (dominant_yaw of every frame's horizontal_line_yaws; frames with a non-finite pose are skipped).

    ``room_yaw_deg``: the direction of the whole room (from frames across the sequence), kept wherever
    the keyframes' lines support it: where their histogram at it reaches ``min_room_support`` of its
    peak. A few keyframes see a turned table or crate as large as the walls they see; the room's
    direction gives way only where their lines do not show it at all (a wing of the room at another
    angle). ``workers``: threads for the frames' segments. Returns (yaw or None, the histogram's
    peak / median as in dominant_yaw)."""
    frames = [(color, np.asarray(K, float), np.asarray(T, float)) for color, K, T in zip(colors, Ks, poses)
              if np.all(np.isfinite(T))]
    if workers > 1 and len(frames) > 1:  # OpenCV's LSD releases the GIL
        with ThreadPoolExecutor(max_workers=workers, thread_name_prefix="planarrecon-lines") as pool:
            found = list(pool.map(lambda f: horizontal_line_yaws(*f), frames))
    else:
        found = [horizontal_line_yaws(*f) for f in frames]
    yaws, weights = [y for y, _ in found], [w for _, w in found]
    yaw, ratio = dominant_yaw(yaws, weights, min_peak_ratio=min_peak_ratio, min_weight_px=min_weight_px)
    if room_yaw_deg is not None and yaws and yaw_support(yaws, weights, room_yaw_deg) >= min_room_support:
        return float(room_yaw_deg) % 90.0, ratio
    return yaw, ratio


def _smoothed_histogram(yaw: np.ndarray, wt: np.ndarray) -> np.ndarray:
    """Length-weighted yaw histogram, 90 circular 1-degree bins, smoothed with a Gaussian of 1 bin."""
    hist = np.bincount(np.floor(yaw).astype(int) % 90, weights=wt, minlength=90)
    kernel = np.exp(-0.5 * (np.arange(-3, 4) / 1.0) ** 2)
    return np.array([np.dot(kernel, np.take(hist, np.arange(i - 3, i + 4), mode="wrap")) for i in range(90)])


def yaw_support(yaws: list[np.ndarray], weights: list[np.ndarray], yaw_deg: float) -> float:
    """The smoothed line-yaw histogram at yaw_deg as a fraction of its peak (0 without any lines)."""
    yaw, wt = np.concatenate(yaws), np.concatenate(weights)
    if wt.sum() <= 0:
        return 0.0
    smooth = _smoothed_histogram(yaw, wt)
    return float(smooth[int(math.floor(yaw_deg)) % 90] / max(smooth.max(), 1e-12))


def dominant_yaw(yaws: list[np.ndarray], weights: list[np.ndarray], *, min_peak_ratio: float = 8.0,
                 min_weight_px: float = 400.0) -> tuple[float | None, float]:
    """The peak of line yaws (per frame, degrees in [0, 90)) weighted by segment length (pixels).

    The length-weighted yaw histogram (1-degree bins, circular, lightly smoothed) must peak at
    min_peak_ratio times its median and gather min_weight_px of segment length within +-3 degrees;
    the peak is refined by the weighted mean there. Returns (yaw or None, peak / median)."""
    if not yaws:
        return None, 0.0
    yaw, wt = np.concatenate(yaws), np.concatenate(weights)
    if wt.sum() <= 0:
        return None, 0.0
    smooth = _smoothed_histogram(yaw, wt)
    peak = int(np.argmax(smooth))
    ratio = float(smooth[peak] / max(np.median(smooth), 1e-9))
    diff = (yaw - (peak + 0.5) + 45.0) % 90.0 - 45.0
    near = np.abs(diff) < 3.0
    if ratio < min_peak_ratio or wt[near].sum() < min_weight_px:
        return None, ratio
    return float((peak + 0.5 + np.average(diff[near], weights=wt[near])) % 90.0), ratio


def sequence_line_yaws(sequence, n_frames: int, max_frames: int,
                       workers: int = 0) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """``horizontal_line_yaws`` of up to ``max_frames`` frames of a FrameSequence spread evenly over its
    first ``n_frames``: (yaws per frame, weights per frame). Frames are read one after the other while
    ``workers`` threads (0: one per CPU core, at most 4) find their segments (OpenCV's LSD releases the
    GIL), so at most 2 x workers + 1 frames are held at a time; frames that fail to load are skipped here
    (whoever reads them for real reports them). The result does not depend on ``workers``."""
    from ..errors import PlanarReconError

    yaws, weights = [], []
    if n_frames <= 0 or max_frames <= 0:
        return yaws, weights
    workers = int(workers) if workers > 0 else min(4, os.cpu_count() or 1)
    with ThreadPoolExecutor(max_workers=workers, thread_name_prefix="planarrecon-lines") as pool:
        pending = deque()

        def collect(limit: int) -> None:
            while len(pending) > limit:
                y, w = pending.popleft().result()
                yaws.append(y)
                weights.append(w)

        for i in np.unique(np.linspace(0, n_frames - 1, min(n_frames, max_frames)).round().astype(int)):
            try:
                f = sequence.frame(int(i))
            except PlanarReconError:
                continue
            if np.all(np.isfinite(f.pose)):
                pending.append(pool.submit(horizontal_line_yaws, f.color, np.asarray(f.K_color, float),
                                           np.asarray(f.pose, float)))
                collect(2 * workers)
        collect(0)
    return yaws, weights


def sequence_wall_yaw_deg(sequence, n_frames: int, max_frames: int) -> float | None:
    """The room's dominant wall direction (yaw of a wall normal about world z, degrees in [0, 90)) from the
    horizontal line segments of up to ``max_frames`` frames of a FrameSequence spread evenly over its first
    ``n_frames`` (``sequence_line_yaws``); None when they show no clear direction."""
    return dominant_yaw(*sequence_line_yaws(sequence, n_frames, max_frames))[0]


def refine_yaw_mean_shift(yaws: list[np.ndarray], weights: list[np.ndarray], start_deg: float,
                          window_deg: float = 3.0, iterations: int = 50) -> float:
    """The yaw mode (degrees, [0, 90)) nearest ``start_deg``: the weighted mean of the yaws within
    ``window_deg`` of the estimate (circularly, modulo 90), repeated until it stops moving. Unlike
    ``dominant_yaw``'s one-bin refinement it does not depend on where the histogram bins fall, so the
    same lines in a world turned about z give the same mode turned by the same angle."""
    yaw, wt = np.concatenate(yaws), np.concatenate(weights)
    est = float(start_deg)
    for _ in range(iterations):
        d = (yaw - est + 45.0) % 90.0 - 45.0
        near = np.abs(d) <= window_deg
        if wt[near].sum() <= 0:
            break
        step = float((d[near] * wt[near]).sum() / wt[near].sum())
        est = (est + step) % 90.0
        if abs(step) < 1e-10:
            break
    return est
