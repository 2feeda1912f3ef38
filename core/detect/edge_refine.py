"""Wall offsets from the edges where a wall meets the floor and the ceiling (RGB-only input).

A uniform (textureless) wall gives the stereo nothing to match and the photometric refinement
(photo_refine.py) no evidence: its offset comes from the planar fill and the room layout, and can
be 10-30 cm off. Its bottom and top edges, where it meets the floor and the ceiling, are visible
though, as a colour step in the images, and the floor's height is well measured (it is textured,
or seen at grazing angles by every keyframe). Here each such wall is moved along its normal to
where those edges, projected into the fragment's keyframes, show the strongest colour step:

1. the floor (the largest level up-facing plane at the lowest height of the fragment) and the
   ceiling (likewise, down-facing, at the highest); their heights are the medians of their points;
2. for every candidate offset (+-search_m in steps of step_m), the line where the shifted wall meets
   that height, sampled along the wall's support (every line_step_m); a far wall whose strongest
   step lies at the end of that range is searched again, by its ceiling edge alone, over the offsets
   that move that edge by up to ``search_px`` pixels in the keyframes (at most ``max_search_m``):
   its stereo offset can be farther off;
3. per keyframe that sees the line from the room side, the median colour difference between the
   pixels ``edge_offset_px`` to either side of the projected line (the wall side and the floor or
   ceiling side); the contrast is the sum over RGB of its absolute value, averaged over the views
   that see the line;
4. the wall moves to the peak (a parabola through its neighbours) only when the peak lies inside the
   search range, its contrast is at least ``min_contrast`` and ``min_ratio`` times the contrast at
   the current offset, and in most views (``min_same_share``) the wall just above the edge has the
   colour of the wall higher up (``high_m``): the edge of a sofa or a rug in front of the wall is
   no wall-floor edge.

5. the ceiling's height itself comes from coarse stereo or the layout and can be several centimetres
   off, which moves a far wall by ten or more through its ceiling edge (the edge's height error times
   the wall's distance over its height above the camera). So after the walls, the ceiling is moved
   to the height where the walls' top edges, at their refined offsets, show the strongest colour step
   (``refine_ceiling_height``), and when it moves the walls are refined again against it. A textured
   wall has colour steps at many heights, which can hide the top edge in the walls' sum; but its offset
   rests on its own texture, while a uniform wall's comes from these edges (and so from the ceiling's
   height). So when the sum shows no clear step, each textured wall with a clear step of its own votes
   for that height (``textured_walls_vote``); and when none does, the wall with the most support
   points among those with a clear step of their own decides (``best_supported_wall_height``): walls
   placed off their true offset see the edge at a wrong height and blur the sum. Neither moves the
   ceiling when that best-supported wall finds the current height about as good.

Only walls without photometric evidence are tried (the caller's ``skip``). Planes are
``normal . x + offset = 0`` with the normal on the observed side, world metres, z up; poses
camera-to-world with OpenCV camera axes; pixel (row i, column j) has its centre at image
coordinates (j + 0.5, i + 0.5).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ..config import EdgeRefineConfig
from ..geometry.mvs_ceiling import nan_median, wall_line_contrast
from .photo_refine import GrayViews, _project, _sample, prepare_views
from .planes import FragmentPlane


@dataclass
class EdgeRefinement:
    """What the edge refinement did to one plane.

    shift_m:   the offset change applied (0 when kept), metres; the plane moved by -shift_m along its normal.
    lines:     edges (floor, ceiling) that entered the contrast.
    contrast_before / contrast_after: the mean colour step (sum over RGB, 0-765) at the old / new offset.
    """

    shift_m: float
    lines: int = 0
    contrast_before: float = float("nan")
    contrast_after: float = float("nan")
    #: how far the edge moves in the keyframes per metre of offset at the peak (pixels; mean over views)
    px_per_m: float = float("nan")


def prepare_colour_views(colors: list[np.ndarray], Ks: list[np.ndarray], poses_c2w: list[np.ndarray],
                         max_width_px: int) -> list[GrayViews]:
    """One GrayViews per RGB channel (images at most ``max_width_px`` wide, area-averaged, lightly
    blurred), sharing the scaled intrinsics and the poses."""
    return [prepare_views([np.ascontiguousarray(np.asarray(c)[..., ch]) for c in colors], Ks, poses_c2w, max_width_px)
            for ch in range(3)]


def _level_plane(planes: list[FragmentPlane], up: bool, min_cos: float, band_m: float) -> FragmentPlane | None:
    """The floor (up=True: up-facing, lowest) or the ceiling (down-facing, highest): the plane with the
    most points among the level ones within band_m of the extreme height."""
    sign = 1.0 if up else -1.0
    level = [p for p in planes if sign * float(p.normal[2]) > min_cos and len(p.points)]
    if not level:
        return None
    heights = np.array([sign * float(np.median(p.points[:, 2])) for p in level])
    near = [p for p, z in zip(level, heights) if z <= heights.min() + band_m]
    return max(near, key=lambda p: len(p.points))


def _sample_rgb(views: list[GrayViews], uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """RGB (V, N, 3) at image coordinates uv (V, N, 2) of every view, and whether inside."""
    index = np.arange(len(views[0].images)).reshape(-1, 1)
    vals = [_sample(v.images, index, uv) for v in views]
    return np.stack([a for a, _ in vals], -1), vals[0][1]


def _edge_curve(views: list[GrayViews], normal: np.ndarray, offset: float, points: np.ndarray, height_m: float,
                up: float, shifts_m: np.ndarray, config: EdgeRefineConfig) -> tuple[np.ndarray, np.ndarray] | None:
    """Contrast (J,) of the wall's edge at height_m for each shift (0 where no view sees it), and the
    share of the views seeing it (J,) where the wall next to the edge has the colour of the wall farther up.
    up = +1 for the floor edge (the wall lies above it), -1 for the ceiling edge."""
    along = np.cross(normal, [0.0, 0.0, 1.0])
    along /= np.linalg.norm(along)
    t = points @ along
    lo, hi = np.percentile(t, [3.0, 97.0])
    ts = np.arange(lo, hi, config.line_step_m)
    if len(ts) < config.min_samples:
        return None
    flat = np.array([normal[0], normal[1], 0.0])
    z_axis = np.array([0.0, 0.0, 1.0])
    # the line of the plane n.x + offset + s = 0 at the height: base + t * along
    base = -(offset + shifts_m + normal[2] * height_m)[:, None] / (flat @ flat) * flat + height_m * z_axis   # (J, 3)
    line = base[:, None, :] + ts[None, :, None] * along                                                    # (J, T, 3)
    j, n_t = line.shape[:2]
    # per view, the edge's image direction and its normal there (towards the wall side)
    uv0, z0 = _project(views[0], line.reshape(-1, 3))
    uv_t, _ = _project(views[0], (line + 0.02 * along).reshape(-1, 3))
    uv_w, _ = _project(views[0], (line + up * 0.02 * z_axis).reshape(-1, 3))
    tangent = uv_t - uv0
    tangent /= np.maximum(np.linalg.norm(tangent, axis=-1, keepdims=True), 1e-9)
    side = uv_w - uv0
    side -= (side * tangent).sum(-1, keepdims=True) * tangent
    side /= np.maximum(np.linalg.norm(side, axis=-1, keepdims=True), 1e-9)
    uv_high, z_high = _project(views[0], (line + up * config.high_m * z_axis).reshape(-1, 3))
    rgb, ok = [], (z0 > 0.1) & (z_high > 0.1)
    for uv in (uv0 + config.edge_offset_px * side,      # the wall next to the edge
               uv0 - config.edge_offset_px * side,      # the floor (ceiling) next to it
               uv_high):                                # the wall farther from it
        vals, inside = _sample_rgb(views, uv)
        rgb.append(vals.reshape(len(uv), j, n_t, 3))
        ok = ok & inside
    ok = ok.reshape(len(uv0), j, n_t)
    centres = views[0].c2w[:, :3, 3]
    room_side = (centres @ normal)[:, None] + offset + shifts_m[None, :] > 0.05                             # (V, J)
    ok &= room_side[..., None]
    edge = np.where(ok[..., None], rgb[0] - rgb[1], np.nan)
    same = np.where(ok[..., None], rgb[0] - rgb[2], np.nan)
    counted = ok.sum(-1) >= config.min_samples                                                             # (V, J)
    if not counted.any():
        return None
    step = np.abs(nan_median(edge, axis=2)).sum(-1)          # (V, J); NaN rows: views that miss the line
    wall_step = np.abs(nan_median(same, axis=2)).sum(-1)
    n_views = np.maximum(counted.sum(0), 1)                  # an offset no view sees has contrast 0
    contrast = np.where(counted, step, 0.0).sum(0) / n_views
    same_share = (counted & (wall_step <= config.max_wall_colour_diff)).sum(0) / n_views
    # how far the edge moves in the images per metre of offset (V, J), across the line
    uv = uv0.reshape(len(uv0), j, n_t, 2)
    move = np.abs((np.diff(uv, axis=1) * side.reshape(len(uv0), j, n_t, 2)[:, :-1]).sum(-1)) / np.diff(shifts_m)[None, :, None]
    move = np.concatenate([move, move[:, -1:]], 1)
    px_per_m = nan_median(np.where(ok, move, np.nan), axis=2)                                              # (V, J)
    px_per_m = np.where(counted, np.nan_to_num(px_per_m), 0.0).sum(0) / n_views
    return contrast, same_share, px_per_m


def _parabola_peak(x: np.ndarray, y: np.ndarray, k: int) -> float:
    """Vertex of the parabola through samples k-1, k, k+1 (x evenly spaced) of a maximum."""
    a, b, c = y[k - 1], y[k], y[k + 1]
    den = a - 2 * b + c
    if not np.isfinite(den) or den >= -1e-12:
        return float(x[k])
    return float(x[k] + 0.5 * (a - c) / den * (x[1] - x[0]))


def _wall_curves(views: list[GrayViews], normal: np.ndarray, offset: float, points: np.ndarray,
                 levels: list[tuple[float | None, float]], shifts_m: np.ndarray,
                 config: EdgeRefineConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray, int] | None:
    """Contrast, same-colour share and pixels per metre (J,) of a wall's edges with the given
    (level height in metres, up) pairs for each shift (means over the edges that some view sees), and
    how many edges entered."""
    curves = []
    for height_m, up in levels:
        if height_m is None:
            continue
        r = _edge_curve(views, normal, offset, points, float(height_m), up, shifts_m, config)
        if r is not None:
            curves.append(r)
    if not curves:
        return None
    return (np.mean([c for c, _, _ in curves], 0), np.mean([s for _, s, _ in curves], 0),
            np.mean([m for _, _, m in curves], 0), len(curves))


def _plateau_centre(x: np.ndarray, y: np.ndarray, k: int, share: float) -> float:
    """Centre of the run of samples around the maximum k with y >= share * y[k]; the parabola vertex
    when share is 0 or the run reaches an end of x.

    The step between two pixels edge_offset_px to either side of a line is about as strong wherever the
    true edge lies between them: the curve has a flat top some pixels wide, whose highest sample is
    set by noise and shading; its centre is where the edge is."""
    if share <= 0.0:
        return _parabola_peak(x, y, k)
    above = y >= share * y[k]
    a = k
    while a > 0 and above[a - 1]:
        a -= 1
    b = k
    while b < len(y) - 1 and above[b + 1]:
        b += 1
    if a == 0 or b == len(y) - 1:
        return _parabola_peak(x, y, k)
    return 0.5 * float(x[a] + x[b])


def _is_wall(plane: FragmentPlane, config: EdgeRefineConfig) -> bool:
    """A plane the edge refinement moves: near vertical, with enough points."""
    return abs(float(plane.normal[2])) <= config.max_wall_abs_nz and len(plane.points) >= config.min_points


def refine_wall(plane: FragmentPlane, floor_z_m: float | None, ceiling_z_m: float | None,
                views: list[GrayViews], config: EdgeRefineConfig) -> tuple[FragmentPlane, EdgeRefinement]:
    """One wall moved along its normal to its strongest edges with the floor and the ceiling at the
    given heights (world z, metres; None: no such edge), or kept.

    The search spans +-search_m. When its strongest step lies at the end of that range and the edges
    move by less than search_px pixels in the keyframes over it (a far wall, whose stereo offset can be
    farther off), the ceiling edge alone is searched again over +-search_px pixels' worth of offset (at
    most max_search_m): along the floor, the foot of a cabinet or a rug in front of the wall makes
    steps of its own, while nothing usually stands in front of a wall's top edge."""
    n = np.asarray(plane.normal, np.float64)
    d = float(plane.offset)
    pts = np.asarray(plane.points, np.float64)
    kept = EdgeRefinement(0.0)
    if not _is_wall(plane, config) or len(views[0].images) < 1:
        return plane, kept
    shifts = np.arange(-config.search_m, config.search_m + 1e-9, config.step_m)
    found = _wall_curves(views, n, d, pts, [(floor_z_m, 1.0), (ceiling_z_m, -1.0)], shifts, config)
    if found is None:
        return plane, kept
    contrast, same_share, px_per_m, lines = found
    k = int(np.argmax(contrast))
    k0 = int(np.argmin(np.abs(shifts)))
    if (k < 2 or k > len(shifts) - 3) and ceiling_z_m is not None and px_per_m[k0] > 0:
        wider = min(config.max_search_m, config.search_px / float(px_per_m[k0]))
        if wider > config.search_m + config.step_m:
            wide_shifts = np.arange(-wider, wider + 1e-9, config.step_m)
            wide_shifts -= wide_shifts[int(np.argmin(np.abs(wide_shifts)))]   # keep an exact zero shift
            top = _wall_curves(views, n, d, pts, [(ceiling_z_m, -1.0)], wide_shifts, config)
            if top is not None:
                shifts, (contrast, same_share, px_per_m, lines) = wide_shifts, top
                k = int(np.argmax(contrast))
                k0 = int(np.argmin(np.abs(shifts)))
    report = EdgeRefinement(0.0, lines, float(contrast[k0]), float(contrast[k]), float(px_per_m[k]))
    inside = 2 <= k <= len(shifts) - 3
    if not (inside and contrast[k] >= config.min_contrast and contrast[k] >= config.min_ratio * contrast[k0]
            and same_share[k] >= config.min_same_share):
        return plane, report
    shift = _plateau_centre(shifts, contrast, k, config.plateau_share)
    report.shift_m = shift
    moved = replace(plane, offset=d + shift, points=(pts - shift * n).astype(np.float32))
    return moved, report


def _top_edge_curves(walls: list[FragmentPlane], heights_m: np.ndarray, views: list[GrayViews],
                     config: EdgeRefineConfig) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per wall, (summed contrast (Z,), keyframes counted (Z,)) of its top edge at each height (world z,
    metres; mvs_ceiling.wall_line_contrast in every keyframe)."""
    rgb_views = [np.stack([v.images[i] for v in views], -1) for i in range(len(views[0].images))]
    curves = []
    for wall in walls:
        n = np.asarray(wall.normal, np.float64)
        pts = np.asarray(wall.points, np.float64)
        total, count = np.zeros(len(heights_m)), np.zeros(len(heights_m))
        for i, rgb in enumerate(rgb_views):
            res = wall_line_contrast(rgb, views[0].K[i], views[0].c2w[i], n, float(wall.offset), pts, heights_m,
                                     line_step_m=config.line_step_m, min_samples=config.min_samples,
                                     edge_offset_px=config.edge_offset_px)
            if res is not None:
                total += res[0]
                count += res[1]
        curves.append((total, count))
    return curves


def _clear_peak(contrast: np.ndarray, counted: np.ndarray, k0: int, config: EdgeRefineConfig) -> int | None:
    """Index of the strongest step of a top-edge contrast curve when it is clear (inside the range, at
    least ceiling_min_contrast and ceiling_min_ratio times the curve's median), else None; and, when
    k0 >= 0, at least ceiling_min_gain times the step at index k0 (the current height)."""
    if not counted.any():
        return None
    k = int(np.argmax(contrast))
    typical = float(np.median(contrast[counted]))
    if not (0 < k < len(contrast) - 1 and contrast[k] >= config.ceiling_min_contrast
            and contrast[k] >= config.ceiling_min_ratio * typical):
        return None
    if k0 >= 0 and contrast[k] < config.ceiling_min_gain * contrast[k0]:
        return None
    return k


def textured_walls_vote(heights_m: np.ndarray, curves: list[tuple[np.ndarray, np.ndarray]], n_points: list[int],
                        k0: int, config: EdgeRefineConfig) -> float | None:
    """The ceiling's height from the top edges of walls whose offsets rest on their own texture (the
    photometric refinement), or None.

    A uniform wall's offset comes from these very edges (and so from the ceiling's height: the two
    trade off along the line of sight), while a textured wall's does not; but a textured wall has steps
    everywhere, which hide its top edge in the sum over all walls. So each textured wall whose own curve
    has a clear step (the tests of the sum, ``_clear_peak``) votes for that height, weighted by the
    step's contrast times the wall's points; the weighted median wins when the textured walls' summed
    curve there is at least ceiling_min_gain times that at the current height (index k0)."""
    votes, weights = [], []
    for (total, count), n in zip(curves, n_points):
        counted = count > 0
        k = _clear_peak(total / np.maximum(count, 1), counted, -1, config)
        if k is not None:
            votes.append(float(heights_m[k]))
            weights.append(float(total[k] / count[k]) * n)
    if not votes:
        return None
    order = np.argsort(votes)
    cum = np.cumsum(np.asarray(weights)[order])
    height = float(np.asarray(votes)[order][int(np.searchsorted(cum, 0.5 * cum[-1]))])
    total = sum(t for t, _ in curves)
    count = sum(c for _, c in curves)
    summed = total / np.maximum(count, 1)
    k = int(np.argmin(np.abs(heights_m - height)))
    return height if summed[k] >= config.ceiling_min_gain * summed[k0] else None


def _best_supported_clear_wall(curves: list[tuple[np.ndarray, np.ndarray]], n_points: list[int],
                               config: EdgeRefineConfig) -> tuple[int, np.ndarray] | None:
    """(index of its clear step, its own curve) of the wall with the most points among those whose own
    top-edge curve has a clear step (``_clear_peak``), or None."""
    best = None
    for (total, count), n in zip(curves, n_points):
        own = total / np.maximum(count, 1)
        k = _clear_peak(own, count > 0, -1, config)
        if k is not None and (best is None or n > best[0]):
            best = (n, k, own)
    return None if best is None else (best[1], best[2])


def best_supported_wall_height(heights_m: np.ndarray, curves: list[tuple[np.ndarray, np.ndarray]],
                               n_points: list[int], k0: int, config: EdgeRefineConfig) -> float | None:
    """The ceiling's height from the top edge of the best-supported wall, or None.

    When the walls' summed curve shows no clear step, the walls often disagree: a wall placed off its
    true offset (a far wall the stereo put too near, two parallel walls merged into one plane, a
    furniture front taken for a wall) sees the real ceiling edge at a wrong height, higher or lower by
    the offset error times the edge's height above the camera over the distance, and blurs the sum.
    The wall with the most support points is the one most likely placed right, so among the walls
    whose own curve has a clear step (the tests of the sum, ``_clear_peak``), the one with the most
    points gives the height, when its own curve there is at least ceiling_min_gain times that at the
    current height (index k0)."""
    best = _best_supported_clear_wall(curves, n_points, config)
    if best is None:
        return None
    k, own = best
    return float(heights_m[k]) if own[k] >= config.ceiling_min_gain * own[k0] else None


def refine_ceiling_height(walls: list[FragmentPlane], ceiling_z_m: float, views: list[GrayViews],
                          config: EdgeRefineConfig, textured: list[bool] | None = None) -> float | None:
    """The ceiling's height (world z, metres) within +-ceiling_search_m of ``ceiling_z_m`` where the top
    edges of ``walls`` show the strongest colour step (sum over RGB of the median step across each
    wall's line, averaged over the walls and keyframes that see it), or None when that step is not clear
    (see EdgeRefineConfig) or nothing sees the lines. ``textured``: per wall, True when its offset
    rests on its own texture. When the sum shows no clear step: the height stays when the best-supported
    wall with a clear step of its own finds the current height about as good (its curve there over
    1 / ceiling_min_gain of its peak); else those textured walls vote (``textured_walls_vote``), and
    when they give nothing, that best-supported wall decides (``best_supported_wall_height``)."""
    if config.ceiling_search_m <= 0 or not walls:
        return None
    heights = ceiling_z_m + np.arange(-config.ceiling_search_m, config.ceiling_search_m + 1e-9, config.step_m)
    curves = _top_edge_curves(walls, heights, views, config)
    k0 = int(np.argmin(np.abs(heights - ceiling_z_m)))
    return ceiling_height_from_curves(heights, curves, [len(w.points) for w in walls], textured, k0, config)


def ceiling_height_from_curves(heights_m: np.ndarray, curves: list[tuple[np.ndarray, np.ndarray]],
                               n_points: list[int], textured: list[bool] | None, k0: int,
                               config: EdgeRefineConfig) -> float | None:
    """The decision of ``refine_ceiling_height`` from the walls' top-edge curves ((total, count) per
    wall over ``heights_m``), their support points and textured flags; k0: the current height's index."""
    total = sum(t for t, _ in curves)
    count = sum(c for _, c in curves)
    if not np.any(count):
        return None
    k = _clear_peak(total / np.maximum(count, 1), count > 0, k0, config)
    if k is not None:
        return float(heights_m[k])
    best = _best_supported_clear_wall(curves, n_points, config)
    if best is not None and best[1][best[0]] < config.ceiling_min_gain * best[1][k0]:
        return None  # the best-supported wall with a clear step finds the current height about as good
    height = None
    if textured is not None and any(textured):
        chosen = [i for i, t in enumerate(textured) if t]
        height = textured_walls_vote(heights_m, [curves[i] for i in chosen], [n_points[i] for i in chosen],
                                     k0, config)
    if height is None:
        height = best_supported_wall_height(heights_m, curves, n_points, k0, config)
    return height


def refine_wall_offsets(planes: list[FragmentPlane], views: list[GrayViews], config: EdgeRefineConfig,
                        skip: list[bool] | None = None) -> tuple[list[FragmentPlane], list[EdgeRefinement]]:
    """Every wall of a fragment (not in ``skip``) refined by its floor and ceiling edges; then the
    ceiling's height by the walls' top edges and, when it moved, the walls again (the ceiling's entry
    in the report then holds its offset change)."""
    floor = _level_plane(planes, True, config.level_min_cos, config.level_band_m)
    ceiling = _level_plane(planes, False, config.level_min_cos, config.level_band_m)
    floor_z = None if floor is None else float(np.median(floor.points[:, 2]))
    ceiling_z = None if ceiling is None else float(np.median(ceiling.points[:, 2]))
    out, report = _refined_walls(planes, floor_z, ceiling_z, views, config, skip)
    if ceiling is None:
        return out, report
    walls = [(p, bool(skip is not None and skip[i])) for i, p in enumerate(out) if _is_wall(p, config)]
    height = refine_ceiling_height([p for p, _ in walls], ceiling_z, views, config, [t for _, t in walls])
    if height is None or abs(height - ceiling_z) < 0.5 * config.step_m:
        return out, report
    i = next(k for k, p in enumerate(planes) if p is ceiling)
    lift = height - ceiling_z
    n = np.asarray(ceiling.normal, np.float64)
    moved = replace(ceiling, offset=float(ceiling.offset) - float(n[2]) * lift,
                    points=(np.asarray(ceiling.points, np.float64) + [0.0, 0.0, lift]).astype(np.float32))
    planes = [moved if k == i else p for k, p in enumerate(planes)]
    out, report = _refined_walls(planes, floor_z, height, views, config, skip)
    report[i] = EdgeRefinement(float(moved.offset) - float(ceiling.offset))
    return out, report


def _refined_walls(planes: list[FragmentPlane], floor_z: float | None, ceiling_z: float | None,
                   views: list[GrayViews], config: EdgeRefineConfig,
                   skip: list[bool] | None) -> tuple[list[FragmentPlane], list[EdgeRefinement]]:
    out, report = [], []
    for i, plane in enumerate(planes):
        if skip is not None and skip[i]:
            out.append(plane)
            report.append(EdgeRefinement(0.0))
            continue
        p, r = refine_wall(plane, floor_z, ceiling_z, views, config)
        out.append(p)
        report.append(r)
    return out, report
