"""Walls beyond the depth sensor's range, found by their top edge in the colour images (RGB-D input;
and walls the RGB-only stereo leaves empty).

A depth sensor returns nothing past its working range (a phone's LiDAR about 5 m, a structured-light
camera 4-5 m), so in a room wider than that the far wall, and the floor and ceiling in front of it,
come back as a hole in every depth map: the depth backend alone never sees them. The colour images
do see them, and the room's ceiling and floor heights and its wall direction are known from the
near part. Per fragment and per horizontal room direction u (the wall's normal is -u, facing the
cameras):

1. the wall ``u . X = s`` for candidate distances s (steps of ``step_rel`` of the distance to the
   cameras) must be consistent with the depth maps: of the keyframe rays that meet it between floor
   and ceiling, it must hide (almost) none, and most of those that no furniture stops in front of it
   must have no depth (it lies beyond the sensor's reach there); a ray stopped by a known wall
   parallel to it counts against it (it would stand behind that wall, as behind a window in it).
   These counts come from per-ray intervals of s, so every candidate is tested at once
   (``_ray_counts``);
2. among the consistent candidates (scored coarsely first, then finely around the first clear peak),
   the nearest whose top edge (its line with the ceiling), projected into the keyframes where it is
   unmeasured, shows a clear colour step: at least ``min_contrast`` and
   ``min_ratio`` times the median step over the candidates, with the wall below the edge of the colour
   of the wall farther down (going outwards, the line moves from the ceiling down the wall's face, so
   the first clear step is the top edge, the later ones pictures and windows); where its foot (the
   line with the floor) is in view and unmeasured, it must show a step of ``min_foot_contrast`` too
   (the top edge of a window without depth in a wall has no foot); a known wall there (of the
   fragment or the map, within ``known_wall_m``) is that wall seen beyond the reach: it gains the
   depthless rays that meet it farther than the reach (``known_reach_share``: a depthless patch of
   its part within reach, such as a window, stays open), on the plane along the room's direction
   through its points, and the floor and ceiling reach out to it as in step 3;
3. a new wall gets the rays of the depthless pixels that meet it between floor and ceiling
   (within the measured room's extent along it, widened as far as its top edge still shows where no
   known side wall ends it: ``_edge_extent``; not through a known wall) as support points; a
   textured wall then moves to where the keyframes' patches of it agree best (core.detect.photo_refine,
   within ``photo_search_m``); and the floor and ceiling planes get the depthless rays that meet them
   in front of it, so they reach the wall. These points are flagged ``inferred``: the map lets later
   measured points replace them and later depth maps that see through them remove them
   (core.track.free_space).

The mvs backend runs the same search on its stereo depth maps (``FarWallConfig.for_stereo``): there
a hole is not a range limit but a surface the stereo could not match, such as a uniform wall or one
whose fine pattern its working resolution blurs away, so every hole ray meeting the wall supports it,
known walls are grown only when they were found so too (their measured points may be a few
centimetres off, which growing would spread) and the floor and ceiling are not extended (a hole may be
a uniform piece of furniture in front of the wall).

Units: metres; planes ``normal . x + offset = 0`` in the z-up world with the normal on the cameras'
side; poses camera-to-world with OpenCV camera axes; pixel (row i, column j) has its centre at
(j + 0.5, i + 0.5).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ..config import EdgeRefineConfig, FarWallConfig, PhotoRefineConfig
from ..geometry.mvs_ceiling import nan_median
from ..track.voxel_grid import pack, voxel_coords
from .edge_refine import _level_plane, _plateau_centre, prepare_colour_views
from .photo_refine import _project, _sample, prepare_views, refine_plane
from .planes import FragmentPlane


@dataclass
class DepthRays:
    """Sampled rays of a fragment's depth maps, in the world.

    origins: (N, 3) camera centres, metres.   dirs: (N, 3) ray directions scaled to unit camera z, so a
    point at z-depth z is origin + z * dir.   depth: (N,) measured z-depth, metres (0 = none)."""

    origins: np.ndarray
    dirs: np.ndarray
    depth: np.ndarray


def sample_rays(depths: list[np.ndarray], Ks: list[np.ndarray], poses_c2w: list[np.ndarray],
                stride_px: int) -> DepthRays:
    """Every ``stride_px``-th pixel of each depth map (metres, 0 = invalid) as a world ray."""
    origins, dirs, values = [], [], []
    for depth, K, T in zip(depths, Ks, poses_c2w):
        h, w = depth.shape
        v, u = np.mgrid[stride_px // 2:h:stride_px, stride_px // 2:w:stride_px]
        cam = np.stack([(u.ravel() + 0.5 - K[0, 2]) / K[0, 0], (v.ravel() + 0.5 - K[1, 2]) / K[1, 1],
                        np.ones(u.size)], 1)
        dirs.append(cam @ np.asarray(T, np.float64)[:3, :3].T)
        origins.append(np.broadcast_to(np.asarray(T, np.float64)[:3, 3], (u.size, 3)))
        values.append(np.asarray(depth, np.float64)[v.ravel(), u.ravel()])
    if not dirs:
        return DepthRays(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0))
    return DepthRays(np.concatenate(origins), np.concatenate(dirs), np.nan_to_num(np.concatenate(values)))


def _interval_counts(lo: np.ndarray, hi: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """For each grid value g (sorted), how many of the intervals [lo, hi) contain it (empty ones: none)."""
    keep = hi > lo
    start = np.searchsorted(grid, lo[keep], side="left")
    stop = np.searchsorted(grid, hi[keep], side="left")
    diff = np.zeros(len(grid) + 1)
    np.add.at(diff, start, 1.0)
    np.add.at(diff, stop, -1.0)
    return np.cumsum(diff)[:-1]


def _ray_counts(rays: DepthRays, u: np.ndarray, floor_z: float, ceiling_z: float, grid: np.ndarray,
                rel_tol: float, margin_m: float, on_parallel: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per candidate wall ``u . X = s`` (s in ``grid``, sorted), among the rays that meet it between floor
    and ceiling: (those with no depth, those whose depth lies on it within rel_tol, those whose depth lies
    behind it: the wall would hide them, those stopped in front of it by a wall parallel to it: the
    candidate stands behind a known wall there). ``on_parallel`` (N,) flags the rays whose measured
    point lies on such a wall. Rays stopped in front by anything else (furniture) count in none.

    A ray with direction r from o meets the wall at z-depth (s - u.o) / (u.r), at height o_z + that * r_z;
    both are linear in s, so each test is an interval of s per ray, and the counts over all candidates
    come from sorted interval ends.
    """
    a = rays.dirs @ u
    ok = a > 1e-3
    o, r, z_m, a = rays.origins[ok], rays.dirs[ok], rays.depth[ok], a[ok]
    base = o @ u
    lo_h, hi_h = floor_z + margin_m, ceiling_z - margin_m
    rz = r[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        s_at_lo = base + a * (lo_h - o[:, 2]) / rz
        s_at_hi = base + a * (hi_h - o[:, 2]) / rz
    rising, falling = rz > 1e-9, rz < -1e-9
    inside_level = (o[:, 2] > lo_h) & (o[:, 2] < hi_h)      # a level ray stays at the camera's height
    s_lo = np.where(rising, s_at_lo, np.where(falling, s_at_hi, np.where(inside_level, -np.inf, np.inf)))
    s_hi = np.where(rising, s_at_hi, np.where(falling, s_at_lo, np.where(inside_level, np.inf, -np.inf)))
    s_lo = np.maximum(s_lo, base)                           # in front of the camera only
    empty = z_m <= 0
    no_depth = _interval_counts(s_lo[empty], s_hi[empty], grid)
    m = ~empty
    # measured depth z_m against the wall's depth (s - base) / a: behind it by more than rel_tol when
    # s < base + a z_m / (1 + rel_tol), on it up to base + a z_m / (1 - rel_tol), in front of it beyond
    s_hide = base[m] + a[m] * z_m[m] / (1.0 + rel_tol)
    s_front = base[m] + a[m] * z_m[m] / (1.0 - rel_tol)
    hidden = _interval_counts(s_lo[m], np.minimum(s_hi[m], s_hide), grid)
    on_wall = _interval_counts(np.maximum(s_lo[m], s_hide), np.minimum(s_hi[m], s_front), grid)
    par = on_parallel[ok][m]
    behind_wall = _interval_counts(np.maximum(s_lo[m], s_front)[par], s_hi[m][par], grid)
    return no_depth, on_wall, hidden, behind_wall


def _wall_yaw(planes: list, max_abs_nz: float) -> float | None:
    """Yaw (radians) of the normal of the vertical plane with the most points, or None."""
    walls = [p for p in planes if abs(float(p.normal[2])) <= max_abs_nz and len(p.points)]
    if not walls:
        return None
    best = max(walls, key=lambda p: len(p.points))
    return float(np.arctan2(best.normal[1], best.normal[0]))


def _wall_extent(wall, slack_m: float) -> tuple[np.ndarray, float, float, float, float]:
    """(horizontal axis along the wall, its [lo, hi] and the height range [z_lo, z_hi] of the wall's
    points, widened by slack_m)."""
    n = np.asarray(wall.normal, np.float64)
    along = np.cross(n, [0.0, 0.0, 1.0])
    along /= max(np.linalg.norm(along), 1e-9)
    pts = np.asarray(wall.points, np.float64)
    t = pts @ along
    return along, float(t.min()) - slack_m, float(t.max()) + slack_m, float(pts[:, 2].min()) - slack_m, \
        float(pts[:, 2].max()) + slack_m


def _hits(rays: DepthRays, select: np.ndarray, normal: np.ndarray, offset: float, min_depth_m: float,
          walls: list = (), slack_m: float = 0.2) -> np.ndarray:
    """World points where the selected rays meet the plane normal . x + offset = 0 at a z-depth of at
    least min_depth_m, without passing through one of ``walls`` (vertical planes, within the extent of
    their points widened by slack_m) on the way: a depthless ray that a known wall stops sees nothing
    behind it."""
    o, r = rays.origins[select], rays.dirs[select]
    den = r @ normal
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = -(o @ normal + offset) / den
    ok = np.isfinite(lam) & (lam >= min_depth_m)
    o, r, lam = o[ok], r[ok], lam[ok]
    free = np.ones(len(lam), bool)
    for wall in walls:
        n_w = np.asarray(wall.normal, np.float64)
        if abs(float(n_w @ normal)) > 0.999 and abs(float(wall.offset) - offset * float(n_w @ normal)) < 1e-6:
            continue                                   # the plane itself
        along, t_lo, t_hi, z_lo, z_hi = _wall_extent(wall, slack_m)
        with np.errstate(divide="ignore", invalid="ignore"):
            lam_w = -(o @ n_w + float(wall.offset)) / (r @ n_w)
        x = o + np.nan_to_num(lam_w)[:, None] * r
        t = x @ along
        free &= ~((lam_w > 0) & (lam_w < lam - 0.05) & (t >= t_lo) & (t <= t_hi) & (x[:, 2] >= z_lo) & (x[:, 2] <= z_hi))
    return o[free] + lam[free, None] * r[free]


def _voxel_unique(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """One point per voxel_m cube (the first), float32."""
    if len(points) == 0:
        return points.astype(np.float32).reshape(0, 3)
    _, first = np.unique(pack(voxel_coords(points, voxel_m)), return_index=True)
    return points[np.sort(first)].astype(np.float32)


def _depth_under(depths: list[np.ndarray], depth_Ks: list[np.ndarray], views_K: np.ndarray,
                 uv: np.ndarray) -> np.ndarray:
    """Measured depth (V, N) metres under image points uv (V, N, 2) of the colour views (intrinsics
    views_K (V, 3, 3); each depth map shares its colour image's pose): 0 = none, -1 = outside the map."""
    out = np.full(uv.shape[:2], -1.0)
    for v, (depth, K_d) in enumerate(zip(depths, depth_Ks)):
        to_depth = np.asarray(K_d, np.float64) @ np.linalg.inv(views_K[v])
        p = uv[v] @ to_depth[:2, :2].T + to_depth[:2, 2]
        col, row = np.floor(p[:, 0]).astype(np.int64), np.floor(p[:, 1]).astype(np.int64)
        h, w = depth.shape
        ok = (col >= 0) & (col < w) & (row >= 0) & (row < h)
        out[v, ok] = np.maximum(np.nan_to_num(depth[row[ok], col[ok]]), 0.0)
    return out


def _level_depth(views_K: np.ndarray, c2w: np.ndarray, uv: np.ndarray, height_m: float) -> np.ndarray:
    """z-depth (V, N) at which the rays through image points uv (V, N, 2) meet the level plane z =
    height_m (inf where they do not, in front)."""
    rays = np.concatenate([uv, np.ones(uv.shape[:2] + (1,))], -1) @ np.linalg.inv(views_K).transpose(0, 2, 1)
    dz = np.einsum("vnk,vk->vn", rays, c2w[:, 2, :3])
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = (height_m - c2w[:, 2, 3][:, None]) / dz
    return np.where(np.isfinite(lam) & (lam > 0), lam, np.inf)


def _edge_contrast(views: list, depths: list[np.ndarray], depth_Ks: list[np.ndarray], u: np.ndarray,
                   ts: np.ndarray, s_grid: np.ndarray, level_z: float, wall_up: float,
                   config: FarWallConfig, per_point: bool = False):
    """Per candidate wall u . X = s (s_grid (J,)): the colour step across its line with a level plane at
    level_z (the ceiling: wall_up = -1, the wall lies below the line; the floor: +1) in the keyframes:
    the sum over RGB of the median over the line's points (every ``ts`` metres along the wall) of the
    difference between the pixels ``edge_offset_px`` to either side, averaged over the views that count
    at least ``min_samples`` points. A point counts in a view when the wall side has no depth there (it
    lies beyond the sensor's reach) and the level side none either or the level plane's (nothing
    nearer, such as a known wall around a window, stands in front). Also returned: the share of those
    views where the wall next to the edge has the colour of the wall ``wall_below_m`` farther from it,
    and how many views count at each candidate. With ``per_point``: only the step at each point of
    the line, the median over the views where it counts (J, T) (NaN where none)."""
    along = np.cross(-u, [0.0, 0.0, 1.0])
    z_axis = np.array([0.0, 0.0, 1.0])
    line = (s_grid[:, None, None] * u + ts[None, :, None] * along + level_z * z_axis).reshape(-1, 3)   # (J*T, 3)
    J, T_n = len(s_grid), len(ts)
    g = views[0]
    uv0, z0 = _project(g, line)
    uv_step, _ = _project(g, line + wall_up * 0.02 * z_axis)
    to_wall = uv_step - uv0
    to_wall /= np.maximum(np.linalg.norm(to_wall, axis=-1, keepdims=True), 1e-9)
    uv_far, z_far = _project(g, line + wall_up * config.wall_below_m * z_axis)
    uv_wall, uv_level = uv0 + config.edge_offset_px * to_wall, uv0 - config.edge_offset_px * to_wall
    depth_level = _depth_under(depths, depth_Ks, g.K, uv_level)
    level_at = _level_depth(g.K, g.c2w, uv_level, level_z)
    unmeasured = (_depth_under(depths, depth_Ks, g.K, uv_wall) == 0.0) & \
        ((depth_level == 0.0) | (np.abs(depth_level - level_at) <= config.depth_rel_tol * level_at))
    rgb, ok = [], unmeasured & (z0 > 0.1) & (z_far > 0.1)
    index = np.arange(len(g.images)).reshape(-1, 1)
    for uv in (uv_wall, uv_level, uv_far):
        vals = [_sample(v.images, index, uv) for v in views]
        rgb.append(np.stack([a for a, _ in vals], -1))
        ok &= vals[0][1]
    step = np.where(ok[..., None], np.abs(rgb[0] - rgb[1]), np.nan).reshape(len(g.images), J, T_n, 3)
    same = np.where(ok[..., None], np.abs(rgb[0] - rgb[2]), np.nan).reshape(len(g.images), J, T_n, 3)
    if per_point:
        with np.errstate(all="ignore"):
            return nan_median(step.sum(-1), axis=0)                                      # (J, T)
    counted = ok.reshape(len(g.images), J, T_n).sum(-1) >= config.min_samples                # (V, J)
    with np.errstate(all="ignore"):
        step_v = np.nan_to_num(nan_median(step, axis=2).sum(-1))
        same_v = np.nan_to_num(nan_median(same, axis=2).sum(-1), nan=np.inf)
    n_views = np.maximum(counted.sum(0), 1)
    contrast = np.where(counted, step_v, 0.0).sum(0) / n_views
    same_share = (counted & (same_v <= config.max_wall_colour_diff)).sum(0) / n_views
    return contrast, same_share, counted.sum(0)


def _edge_extent(views: list, depths: list[np.ndarray], depth_Ks: list[np.ndarray], u: np.ndarray, s: float,
                 ceiling_z: float, t_lo: float, t_hi: float, contrast: float, walls: list, config: FarWallConfig
                 ) -> tuple[float, float]:
    """[t_lo, t_hi] along the wall u . X = s widened to where its top edge still shows: the run of
    points (every line_step_m, up to edge_extent_m beyond either end) around [t_lo, t_hi] whose step,
    median-filtered over 5 points, is at least edge_extent_share of the wall's contrast. The room's
    measured extent stops short of a far wall's corner when the side wall there was never measured
    (an L-shaped room's far arm); the edge shows where the wall goes. An end where a known side wall
    (of ``walls``, perpendicular) stands within known_wall_m stays: past the corner the line runs close
    to that wall's own top edge in the images."""
    if config.edge_extent_m <= 0:
        return t_lo, t_hi
    along = np.cross(-u, [0.0, 0.0, 1.0])
    sides = [-float(w.offset) / float(np.asarray(w.normal) @ along) for w in walls
             if abs(float(np.asarray(w.normal) @ along)) >= config.parallel_min_cos]
    bounded_lo = any(abs(t - t_lo) <= config.known_wall_m for t in sides)
    bounded_hi = any(abs(t - t_hi) <= config.known_wall_m for t in sides)
    if bounded_lo and bounded_hi:
        return t_lo, t_hi
    ts = np.arange(t_lo - config.edge_extent_m, t_hi + config.edge_extent_m, config.line_step_m)
    steps = _edge_contrast(views, depths, depth_Ks, u, ts, np.array([s]), ceiling_z, -1.0, config, per_point=True)[0]
    k = 2
    padded = np.concatenate([np.full(k, np.nan), steps, np.full(k, np.nan)])
    with np.errstate(all="ignore"):
        smooth = nan_median(np.stack([padded[i:i + len(steps)] for i in range(2 * k + 1)]), axis=0)
    shows = np.nan_to_num(smooth) >= config.edge_extent_share * contrast
    inside = (ts >= t_lo) & (ts <= t_hi)
    lo_i, hi_i = int(np.argmax(inside)), len(ts) - 1 - int(np.argmax(inside[::-1]))
    while not bounded_lo and lo_i > 0 and shows[lo_i - 1]:
        lo_i -= 1
    while not bounded_hi and hi_i < len(ts) - 1 and shows[hi_i + 1]:
        hi_i += 1
    return min(t_lo, float(ts[lo_i])), max(t_hi, float(ts[hi_i]))


def _first_clear_peak(contrast: np.ndarray, same_share: np.ndarray, n_views: np.ndarray,
                      config: FarWallConfig) -> int | None:
    """The nearest candidate (index) whose top-edge step is clear, climbed to its local maximum.

    Going outwards, the projected line moves from the ceiling down the wall's face: the first clear step
    is the wall's top edge; the steps farther out are the pictures, windows and furniture on the wall.
    Clear: at least min_contrast and min_ratio times the median step of the candidates that some view
    sees, with the wall below the edge of one colour (same_share)."""
    seen = n_views > 0
    if seen.sum() < 3:
        return None
    threshold = max(config.min_contrast, config.min_ratio * float(np.median(contrast[seen])))
    clear = np.flatnonzero(seen & (contrast >= threshold) & (same_share >= config.min_same_share))
    if len(clear) == 0:
        return None
    j = int(clear[0])
    while j + 1 < len(contrast) and contrast[j + 1] >= contrast[j]:
        j += 1
    return j


def _edge_search(views: list, depths: list[np.ndarray], depth_Ks: list[np.ndarray], u: np.ndarray, ts: np.ndarray,
                 s_grid: np.ndarray, floor_z: float, ceiling_z: float, config: FarWallConfig
                 ) -> tuple[float, float, float] | None:
    """(s, the top edge's step there, the median step over the candidates) of the wall u . X = s among the
    consistent candidates ``s_grid`` (sorted), by its top edge and foot (see the module's step 2); None
    when none has a clear edge. Coarse candidates first (every ``coarse_every``-th, every other point
    along the line), then every one around the first clear peak among them."""
    coarse = s_grid[::config.coarse_every]
    contrast, same_share, n_views = _edge_contrast(views, depths, depth_Ks, u, ts[::2], coarse, ceiling_z, -1.0,
                                                   replace(config, min_samples=max(1, config.min_samples // 2)))
    j = _first_clear_peak(contrast, same_share, n_views, config)
    if j is None or j in (0, len(coarse) - 1):
        return None
    median = float(np.median(contrast[n_views > 0]))
    s_grid = s_grid[(s_grid >= coarse[j - 1]) & (s_grid <= coarse[j + 1])]
    contrast, same_share, n_views = _edge_contrast(views, depths, depth_Ks, u, ts, s_grid, ceiling_z, -1.0, config)
    j = int(np.argmax(np.where(n_views > 0, contrast, -1.0)))
    if contrast[j] < config.min_contrast or same_share[j] < config.min_same_share:
        return None
    # the wall stands on the floor: where its foot is in view and unmeasured, a step there too
    foot, _, foot_views = _edge_contrast(views, depths, depth_Ks, u, ts, s_grid[max(j - 2, 0):j + 3], floor_z, 1.0,
                                         config)
    if foot_views.max() > 0 and foot.max() < config.min_foot_contrast:
        return None
    return _plateau_centre(s_grid, contrast, j, config.plateau_share), float(contrast[j]), median


def _parallel_rays(rays: DepthRays, valid: np.ndarray, measured: np.ndarray, walls: list, normal: np.ndarray,
                   config: FarWallConfig) -> np.ndarray:
    """(N,) bool: the rays whose measured point lies on a known wall facing ``normal``'s way."""
    on_parallel = np.zeros(len(rays.depth), bool)
    for wall in walls:
        if float(np.asarray(wall.normal) @ normal) >= config.parallel_min_cos:
            on_parallel[valid] |= np.abs(measured @ np.asarray(wall.normal, np.float64) + float(wall.offset)) \
                <= config.parallel_tol_m
    return on_parallel


def _known_wall(walls: list, normal: np.ndarray, s: float, config: FarWallConfig):
    """The known wall facing ``normal``'s way nearest to normal . x + s = 0, if within known_wall_m; else None."""
    best, best_gap = None, config.known_wall_m
    for w in walls:
        cos = float(np.asarray(w.normal) @ normal)
        if cos >= config.parallel_min_cos:
            gap = abs(float(w.offset) / cos - s)
            if gap <= best_gap:
                best, best_gap = w, gap
    return best


def find_far_walls(fragment_planes: list[FragmentPlane], map_planes: list, colors: list[np.ndarray],
                   color_Ks: list[np.ndarray], depths: list[np.ndarray], depth_Ks: list[np.ndarray],
                   poses_c2w: list[np.ndarray], voxel_m: float, config: FarWallConfig,
                   edge_config: EdgeRefineConfig | None = None, inferred_map_ids: frozenset = frozenset()
                   ) -> tuple[list[FragmentPlane], list[dict]]:
    """The fragment's planes with the walls found beyond the depth range added (and the floor and
    ceiling extended to them), and one record per accepted wall (direction, distance beyond the
    cameras, contrast, points).

    ``map_planes`` (the global map's planes so far) stand in for a floor, ceiling or wall direction
    the fragment's own planes lack, and count as known walls. Nothing changes when the keyframes'
    depth maps have no large depthless area between floor and ceiling. ``inferred_map_ids``: the map
    planes whose support is mostly inferred; with ``extend_known`` off, such a known wall (and a
    fragment plane mostly inferred) is still extended: its place came from its top edge, as the new
    support's does, not from measured points a few centimetres off."""
    edge_config = edge_config or EdgeRefineConfig()
    if not config.enabled or not colors or len(colors) != len(depths) or any(np.ndim(c) != 3 for c in colors):
        return fragment_planes, []
    level_cfg = (edge_config.level_min_cos, edge_config.level_band_m)
    floor = _level_plane(fragment_planes, True, *level_cfg) or _level_plane(map_planes, True, *level_cfg)
    ceiling = _level_plane(fragment_planes, False, *level_cfg) or _level_plane(map_planes, False, *level_cfg)
    yaw = _wall_yaw(fragment_planes, edge_config.max_wall_abs_nz)
    if yaw is None:
        yaw = _wall_yaw(map_planes, edge_config.max_wall_abs_nz)
    if floor is None or ceiling is None or yaw is None:
        return fragment_planes, []
    floor_z = float(np.median(floor.points[:, 2]))
    ceiling_z = float(np.median(ceiling.points[:, 2]))
    if ceiling_z - floor_z < 2.0 * config.band_margin_m + 0.5:
        return fragment_planes, []

    rays = sample_rays(depths, depth_Ks, poses_c2w, config.ray_stride_px)
    valid = rays.depth > 0
    if valid.sum() < 100 or (~valid).mean() < config.min_empty_fraction:
        return fragment_planes, []
    measured = rays.origins[valid] + rays.depth[valid, None] * rays.dirs[valid]
    reach = float(np.percentile(rays.depth[valid], 99.0))      # the sensor's working range, as measured
    centres = np.stack([np.asarray(T, np.float64)[:3, 3] for T in poses_c2w])
    walls = [p for p in list(fragment_planes) + list(map_planes)
             if abs(float(p.normal[2])) <= edge_config.max_wall_abs_nz and len(p.points) >= config.min_points]
    inferred_walls = {id(p) for p in walls if getattr(p, "id", None) in inferred_map_ids
                      or (getattr(p, "inferred", None) is not None and float(np.mean(p.inferred)) > 0.5)}
    views = gray = None
    planes = list(fragment_planes)
    found: list[dict] = []
    for k in range(4):
        u = np.array([np.cos(yaw + k * np.pi / 2), np.sin(yaw + k * np.pi / 2), 0.0])
        normal = -u
        if np.count_nonzero(rays.dirs[~valid] @ u > 1e-3) < config.min_band_rays:
            continue                                        # no depthless view that way
        near = float((centres @ u).max())
        grid = near + config.min_distance_m * np.exp(
            np.arange(0.0, np.log(config.max_distance_m / config.min_distance_m), np.log1p(config.step_rel)))
        no_depth, on_wall, hidden, behind_wall = _ray_counts(
            rays, u, floor_z, ceiling_z, grid, config.depth_rel_tol, config.band_margin_m,
            _parallel_rays(rays, valid, measured, walls, normal, config))
        seen = no_depth + on_wall + hidden + behind_wall    # the rays that no furniture in front stops
        consistent = (no_depth >= config.min_band_rays) & (no_depth >= config.min_empty_share * seen) & \
                     (hidden <= config.max_hidden_share * seen)
        if consistent.sum() < 3:
            continue
        if views is None:
            views = prepare_colour_views(colors, color_Ks, poses_c2w, config.max_width_px)
        # the wall's extent along itself: that of the measured room (its side walls); the top edge is
        # searched along a line a little longer
        along = np.cross(normal, [0.0, 0.0, 1.0])
        room_lo, room_hi = np.percentile(measured @ along, [1.0, 99.0])
        ts = np.arange(room_lo - config.line_slack_m, room_hi + config.line_slack_m, config.line_step_m)
        edge = _edge_search(views, depths, depth_Ks, u, ts, grid[consistent], floor_z, ceiling_z, config)
        if edge is None:
            continue                  # no clear edge
        s, peak, median = edge
        t_lo, t_hi = room_lo - config.support_slack_m, room_hi + config.support_slack_m

        def support_on(n_w: np.ndarray, d_w: float, min_depth_m: float) -> np.ndarray:
            """Depthless rays meeting the wall n_w . x + d_w = 0 between floor and ceiling, within the
            room's extent, not through another known wall: one point per voxel."""
            hit = _hits(rays, ~valid, n_w, d_w, min_depth_m, walls)
            hit = hit[(hit[:, 2] > floor_z) & (hit[:, 2] < ceiling_z) & (hit @ along >= t_lo) & (hit @ along <= t_hi)]
            return _voxel_unique(hit, voxel_m)

        known = _known_wall(walls, normal, s, config)
        if known is not None and not (config.extend_known or id(known) in inferred_walls):
            continue                  # that wall, seen: nothing to add
        if known is not None:
            # a known wall seen beyond the sensor's reach: the rays that meet it farther than any measured
            # depth (not the depthless patches, such as a window, of the part within reach) extend it.
            # They meet it along the room's direction, where its points lie (median): a small patch
            # measured near the reach can be tilted by a degree or two, which would grow over metres
            s = float(np.median(np.asarray(known.points, np.float64) @ u))
            t_lo, t_hi = _edge_extent(views, depths, depth_Ks, u, s, ceiling_z, t_lo, t_hi, peak, walls, config)
            support = support_on(normal, s, config.known_reach_share * reach)
            if len(support) < config.min_points:
                continue
            i = next((i for i, p in enumerate(planes) if p is known), None)
            if i is None:            # the map's wall: the fragment has not measured it
                wall = FragmentPlane(normal=normal, offset=s, points=support, support=int(len(support)),
                                     inferred=np.ones(len(support), bool))
                planes.append(wall)
            else:
                wall = planes[i] = _with_inferred_points(known, support)
                walls = [wall if w is known else w for w in walls]
            found.append({"direction_deg": float((np.degrees(yaw) + 90.0 * k) % 360.0), "distance_m": s - near,
                          "contrast": peak, "median_contrast": median, "points": int(len(support)), "known": True})
            floor, ceiling, planes = _extend_levels(planes, floor, ceiling, rays, valid, walls if i is not None
                                                    else walls + [wall], u, s, along, t_lo, t_hi,
                                                    config.reach_share * reach, voxel_m)
            continue
        t_lo, t_hi = _edge_extent(views, depths, depth_Ks, u, s, ceiling_z, t_lo, t_hi, peak, walls, config)
        support = support_on(normal, s, config.reach_share * reach)
        if len(support) < config.min_points:
            continue
        wall = FragmentPlane(normal=normal, offset=s, points=support, support=int(len(support)),
                             inferred=np.ones(len(support), bool))
        if config.photo_search_m > 0:
            # a textured wall's own pixels place it more exactly than its top edge (one pixel of that edge
            # is several centimetres at these distances); a uniform one keeps the edge's offset
            if gray is None:
                gray = prepare_views(colors, color_Ks, poses_c2w, config.max_width_px)
            photo = replace(PhotoRefineConfig(), search_m=config.photo_search_m, min_gain=config.photo_min_gain,
                            min_agreement=config.photo_min_agreement)
            wall, _ = refine_plane(wall, gray, photo, np.random.default_rng(0))
            s = float(wall.offset)
        planes.append(wall)
        found.append({"direction_deg": float((np.degrees(yaw) + 90.0 * k) % 360.0), "distance_m": s - near,
                      "contrast": peak, "median_contrast": median, "points": int(len(support)), "known": False})
        if config.extend_levels:
            floor, ceiling, planes = _extend_levels(planes, floor, ceiling, rays, valid, walls + [wall], u, s, along,
                                                    t_lo, t_hi, config.reach_share * reach, voxel_m)
    return planes, found


def _with_inferred_points(plane: FragmentPlane, points: np.ndarray) -> FragmentPlane:
    """The plane with ``points`` (placed along depthless rays) added to its support, flagged inferred."""
    was = np.zeros(len(plane.points), bool) if plane.inferred is None else np.asarray(plane.inferred, bool)
    return replace(plane, points=np.concatenate([np.asarray(plane.points, np.float32), points]),
                   support=int(plane.support + len(points)), inferred=np.concatenate([was, np.ones(len(points), bool)]))


def _extend_levels(planes: list, floor, ceiling, rays: DepthRays, valid: np.ndarray, walls: list,
                   u: np.ndarray, s: float, along: np.ndarray, t_lo: float, t_hi: float, min_depth_m: float,
                   voxel_m: float):
    """The floor and the ceiling in front of the wall u . X = s: their depthless rays (at least
    min_depth_m deep, not through ``walls``, which hold that wall) up to it, within [t_lo, t_hi] along
    it, flagged inferred.
    Only the fragment's own floor and ceiling grow (not the map's). Returns (floor, ceiling, planes)."""
    for level in (floor, ceiling):
        i = next((i for i, p in enumerate(planes) if p is level), None)
        if i is None:            # the map's plane: the fragment did not see it
            continue
        n_l = np.asarray(level.normal, np.float64)
        pts = _hits(rays, ~valid, n_l, -float(np.median(level.points @ n_l)), min_depth_m, walls)
        pts = _voxel_unique(pts[(pts @ u < s) & (pts @ along >= t_lo) & (pts @ along <= t_hi)], voxel_m)
        if len(pts):
            planes[i] = _with_inferred_points(level, pts)
            floor, ceiling = (planes[i], ceiling) if level is floor else (floor, planes[i])
    return floor, ceiling, planes
