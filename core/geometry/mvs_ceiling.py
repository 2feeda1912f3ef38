"""The ceiling's height from the top edges of the walls (RGB only), for the mvs room layout.

A uniform ceiling has no stereo depth, and from a camera held at eye height it shows only as a strip
above the far walls, often too thin for a region of its own: the layout then has no ceiling plane, and
the rays above the walls run on to the walls behind them. The line where a wall meets the ceiling is
still a clear colour edge in the images (the ceiling's shade differs from the wall's), and it lies at
the same height on every wall. Per keyframe and per layout wall seen in it (its depths on the wall's
plane give the wall's extent along itself), the line of the wall at each candidate height is projected
into the keyframe and the colour step across it measured (median along the line of the difference
between the pixels just above and just below it, so that what spans less than half the wall, a door's
or a picture's top, does not count); the curves of all the walls and keyframes are averaged. The
ceiling is the highest height with a clear step (a local maximum of the curve, of a minimum contrast
and well above the curve's typical level): the tops of windows that span much of a wall are clear
steps too, but lower. The search starts well above the cameras, held at eye height, and 2.25 m above the layout's floor
where it has one, so that the tops of doors, windows and furniture seen against a wall (a bookshelf,
1.8-2.2 m) do not pass for the ceiling.
When the average has no clear step (a furniture front the layout took for a wall, seen in many
keyframes, dilutes it), walls whose own curves step clearly at one height, two of them at least, give
the ceiling.

Units: metres, world z up; poses camera-to-world with OpenCV camera axes; pixel centres at +0.5.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .mvs_planar import _bilinear_rgb


@dataclass
class CeilingEdgeConfig:
    """Settings of the ceiling search (units in the names; colours 0-255, summed over RGB)."""

    #: search at all (only used when the layout found no ceiling)
    enabled: bool = True
    #: candidate heights from the highest camera + min_above_camera_m to + max_above_camera_m, step_m apart
    #: (cameras at eye height, 1.4-1.7 m, under ceilings of 2.3 m and more; the tops of doors, 2.0-2.1 m,
    #: and of tall furniture stay below the range)
    min_above_camera_m: float = 0.7
    max_above_camera_m: float = 2.5
    #: and, where the layout has a floor, from at least this far above it: door and window tops reach
    #: 2.2 m (seen from a camera held low they lie 0.7 m above it), rooms are 2.3 m high and more
    min_above_floor_m: float = 2.25
    step_m: float = 0.01
    #: points along each wall's line every line_step_m; a wall counts in a keyframe with at least
    #: min_wall_px of its depths there and min_samples of its line's points inside the image
    line_step_m: float = 0.03
    min_wall_px: int = 30
    min_samples: int = 10
    #: the wall's depths: within this fraction of the depth from its plane
    wall_rel_tol: float = 0.04
    #: the step is measured between pixels this far above and below the projected line
    edge_offset_px: float = 2.0
    #: the peak: at least min_contrast, and min_ratio times the median of the curve
    min_contrast: float = 25.0
    min_ratio: float = 5.0
    #: when the average over all walls has no clear peak: walls whose own curves (over their keyframes)
    #: peak clearly (the same two tests) at heights within agree_m of each other, at least min_agreeing
    #: of them, give the ceiling
    agree_m: float = 0.03
    min_agreeing: int = 2
    #: when the average's peak and the best-seen wall with a clear step of its own disagree: that wall
    #: wins when it has at least dominance times the depths of the walls whose own steps agree with the
    #: average's (a far wall placed too far sees the true edge higher, and its few lines can outweigh)
    dominance: float = 4.0


def nan_median(values: np.ndarray, axis: int) -> np.ndarray:
    """np.nanmedian(values, axis) for float arrays (the same numbers; NaN where a slice is all NaN),
    by one sort: NaNs sort last, so the middle of each slice's valid values is found by its count.
    Several times faster than np.nanmedian on the small arrays of the edge curves."""
    s = np.sort(values, axis=axis)
    n = (~np.isnan(values)).sum(axis=axis, keepdims=True)
    lo = np.take_along_axis(s, np.maximum((n - 1) // 2, 0), axis)
    hi = np.take_along_axis(s, np.minimum(n // 2, values.shape[axis] - 1), axis)
    mid = (lo + hi) * values.dtype.type(0.5)
    return np.squeeze(np.where(n > 0, mid, np.nan), axis).astype(values.dtype, copy=False)


def wall_line_contrast(rgb: np.ndarray, K: np.ndarray, pose: np.ndarray, normal_w: np.ndarray, offset_w: float,
                       wall_points_w: np.ndarray, heights_m: np.ndarray, *, line_step_m: float, min_samples: int,
                       edge_offset_px: float) -> tuple[np.ndarray, np.ndarray] | None:
    """(contrast (Z,), counted (Z,) bool) of one wall's horizontal line in one keyframe at each height
    (world z, metres): the sum over RGB of the median step across the projected line between the pixels
    ``edge_offset_px`` above and below it, with points every ``line_step_m`` over the wall's extent
    (0 where fewer than ``min_samples`` points are inside); None when the wall is too short. K: the
    intrinsics of ``rgb`` (pixels); pose camera-to-world."""
    n = np.array([normal_w[0], normal_w[1], 0.0])
    n /= np.linalg.norm(n)
    along = np.cross(n, [0.0, 0.0, 1.0])
    t = wall_points_w @ along
    lo, hi = np.percentile(t, [3.0, 97.0])
    ts = np.arange(lo, hi, line_step_m)
    if len(ts) < min_samples:
        return None
    foot = -offset_w * n                                     # the wall's point at z = 0 nearest the origin
    line = foot + ts[None, :, None] * along + heights_m[:, None, None] * np.array([0.0, 0.0, 1.0])  # (Z, T, 3)
    R, c = pose[:3, :3], pose[:3, 3]
    h, w = rgb.shape[:2]

    def project(X):
        Xc = (X.reshape(-1, 3) - c) @ R
        z = Xc[:, 2]
        p = Xc @ K.T
        zs = np.where(z > 0.1, z, 1.0)
        return np.stack([p[:, 0] / zs, p[:, 1] / zs], 1), z > 0.1

    uv, ok = project(line)
    uv_up, _ = project(line + np.array([0.0, 0.0, 0.02]))
    up = uv_up - uv
    up /= np.maximum(np.linalg.norm(up, axis=1, keepdims=True), 1e-9)
    above_uv, under_uv = uv + edge_offset_px * up, uv - edge_offset_px * up
    m = edge_offset_px + 1.0
    for q in (above_uv, under_uv):
        ok &= (q[:, 0] >= m) & (q[:, 0] <= w - m) & (q[:, 1] >= m) & (q[:, 1] <= h - m)
    img = rgb.astype(np.float32, copy=False)           # the edge refinement passes float32 already
    step = _bilinear_rgb(img, above_uv[:, 0], above_uv[:, 1]) - _bilinear_rgb(img, under_uv[:, 0], under_uv[:, 1])
    Z, T = line.shape[:2]
    ok = ok.reshape(Z, T)
    counted = ok.sum(1) >= min_samples
    step = np.where(ok[..., None], step.reshape(Z, T, 3), np.nan)
    contrast = np.abs(nan_median(step, axis=1)).sum(1)      # NaN rows: heights whose line is outside
    return np.where(counted, contrast, 0.0), counted


def ceiling_from_wall_tops(walls_w: list[tuple[np.ndarray, float]], images: dict[int, np.ndarray],
                           Ks: dict[int, np.ndarray], poses: dict[int, np.ndarray],
                           points_w: dict[int, np.ndarray], cfg: CeilingEdgeConfig,
                           floor_z_m: float | None = None) -> tuple[float | None, dict]:
    """The ceiling's height (world z, metres) from the walls' top edges, or None when unclear.

    walls_w: the layout's walls (world normal, offset); images: per keyframe its RGB image (uint8) and
    Ks its intrinsics for that image; points_w: per keyframe the world points of its depths (N, 3), which
    give each wall's extent along itself; floor_z_m: the layout's floor height (world z), when it has
    one. Returns (height or None, stats: the walls' lines measured, the peak's contrast and its ratio
    to the curve's median)."""
    stats = {"ceiling_walls": 0, "ceiling_contrast": 0.0}
    if not cfg.enabled or not walls_w or not poses:
        return None, stats
    cam_top = max(float(p[2, 3]) for p in poses.values())
    heights = np.arange(cam_top + cfg.min_above_camera_m, cam_top + cfg.max_above_camera_m + 1e-9, cfg.step_m)
    if floor_z_m is not None:  # the floor's bound drops the lowest candidates (the grid stays where it was)
        heights = heights[heights >= float(floor_z_m) + cfg.min_above_floor_m]
    if len(heights) < 3:
        return None, stats
    wall_total = np.zeros((len(walls_w), len(heights)))
    wall_count = np.zeros((len(walls_w), len(heights)))
    wall_depths = np.zeros(len(walls_w))  # per wall, its depths over the keyframes that measured it
    for r, pose in poses.items():
        pts = points_w.get(r)
        if pts is None or len(pts) == 0:
            continue
        dist = np.linalg.norm(pts - pose[:3, 3], axis=1)
        for i, (n_w, d_w) in enumerate(walls_w):
            on = np.abs(pts @ n_w + d_w) <= cfg.wall_rel_tol * dist
            if on.sum() < cfg.min_wall_px:
                continue
            res = wall_line_contrast(images[r], Ks[r], pose, n_w, d_w, pts[on], heights, line_step_m=cfg.line_step_m,
                                     min_samples=cfg.min_samples, edge_offset_px=cfg.edge_offset_px)
            if res is None:
                continue
            wall_total[i] += res[0]
            wall_count[i] += res[1]
            wall_depths[i] += on.sum()
            stats["ceiling_walls"] += 1
    total, count = wall_total.sum(0), wall_count.sum(0)
    if not count.any():
        return None, stats
    k, contrast_k, ratio_k = _highest_clear_peak(total, count, cfg)
    stats.update(ceiling_contrast=contrast_k, ceiling_ratio=ratio_k)
    if k is None:
        height = _agreeing_walls_height(heights, wall_total, wall_count, cfg)
        stats["ceiling_agreeing_walls"] = height is not None
        return height, stats
    best = _dominant_wall_peak(k, wall_total, wall_count, wall_depths, cfg)
    stats["ceiling_dominant_wall"] = best is not None
    return float(heights[k if best is None else best]), stats


def _highest_clear_peak(total: np.ndarray, count: np.ndarray, cfg: CeilingEdgeConfig
                        ) -> tuple[int | None, float, float]:
    """(index of the highest clear peak of the averaged contrast total / count, or None; the contrast
    there, or at the maximum when there is none; its ratio to the curve's median). Clear: a local maximum
    of at least cfg.min_contrast and cfg.min_ratio times the median. The highest: window and door tops
    spanning much of a wall are strong edges too, but below the ceiling (above the ceiling's line the
    walls' lines fall on the ceiling itself)."""
    contrast = total / np.maximum(count, 1)
    typical = float(np.median(contrast[count > 0]))
    inner = np.arange(1, len(contrast) - 1)
    peak = (contrast[inner] >= contrast[inner - 1]) & (contrast[inner] >= contrast[inner + 1]) \
        & (contrast[inner] >= max(cfg.min_contrast, cfg.min_ratio * typical))
    k = int(inner[peak].max()) if peak.any() else int(np.argmax(contrast))
    found = k if peak.any() else None
    return found, float(contrast[k]), float(contrast[k] / max(typical, 1.0))


def _wall_peaks(wall_total: np.ndarray, wall_count: np.ndarray, cfg: CeilingEdgeConfig) -> dict[int, int]:
    """Per wall with a clear step of its own (its curve over the keyframes that see it), the index of
    its highest clear peak."""
    peaks = {}
    for i, (total, count) in enumerate(zip(wall_total, wall_count)):
        k = _highest_clear_peak(total, count, cfg)[0] if count.any() else None
        if k is not None:
            peaks[i] = k
    return peaks


def _dominant_wall_peak(k: int, wall_total: np.ndarray, wall_count: np.ndarray, wall_depths: np.ndarray,
                        cfg: CeilingEdgeConfig) -> int | None:
    """The index of the height the best-seen wall with a clear step of its own gives, when it disagrees
    with the average's peak ``k`` (by more than cfg.agree_m) and has cfg.dominance times the depths of
    the walls whose own steps agree with ``k``, and its line at ``k`` was inside a keyframe; else None.

    A wall placed off its true offset sees the true ceiling edge at a wrong height (higher when placed
    too far), and a far wall seen in many keyframes by a few depths each adds as many lines to the
    average as a near wall seen by thousands. The best-seen wall is the best-placed one, and when its
    line at the average's height was in view and showed no step there, the ceiling is not there. A wall
    seen only from close by, whose line that high was never in view, may step clearly at a band or the
    top of a wardrobe: it does not decide. A furniture front taken for a wall has no clear step of its
    own at the ceiling's heights, so it does not count."""
    peaks = _wall_peaks(wall_total, wall_count, cfg)
    if not peaks:
        return None
    window = max(int(round(cfg.agree_m / cfg.step_m)), 0)
    best = max(peaks, key=lambda i: wall_depths[i])
    if abs(peaks[best] - k) <= window:
        return None
    if wall_count[best, k] <= 0:
        return None  # that wall never saw its line at the average's height: it cannot gainsay it
    agreeing = sum(wall_depths[i] for i, kp in peaks.items() if abs(kp - k) <= window)
    return peaks[best] if wall_depths[best] >= cfg.dominance * agreeing else None


def _agreeing_walls_height(heights_m: np.ndarray, wall_total: np.ndarray, wall_count: np.ndarray,
                           cfg: CeilingEdgeConfig) -> float | None:
    """The ceiling's height where at least cfg.min_agreeing walls' own curves (wall_total / wall_count,
    (walls, Z), over the keyframes that see each wall) have their highest clear peaks within cfg.agree_m
    of each other, or None. The highest such group wins, at the peak of its walls' summed curve.

    The average over all walls is dragged down by a wall whose line runs elsewhere: a furniture front
    the layout took for a far wall projects its "top edge" onto the room's true edges at a wrong height
    in each keyframe, and keyframes that see it many times outweigh the real walls. Two walls whose top
    edges agree on a height on their own are hard to fool that way."""
    peaks = _wall_peaks(wall_total, wall_count, cfg)  # wall index -> index of its highest clear peak
    window = max(int(round(cfg.agree_m / cfg.step_m)), 0)
    for k in sorted(set(peaks.values()), reverse=True):
        agreeing = [i for i, kp in peaks.items() if abs(kp - k) <= window]
        if len(agreeing) >= cfg.min_agreeing:
            break
    else:
        return None
    summed = wall_total[agreeing].sum(0) / np.maximum(wall_count[agreeing].sum(0), 1)
    lo, hi = max(k - window, 0), min(k + window, len(heights_m) - 1)
    return float(heights_m[lo + int(np.argmax(summed[lo:hi + 1]))])
