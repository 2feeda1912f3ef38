"""Room-layout fill for the holes the region and propagation stages of core/geometry/mvs_planar.py leave.

Uniform walls, floor and ceiling often merge into one colour region (soft shading, no edge between them),
and a region's own rim rarely fixes all of its planes. A fragment as a whole usually does: across its
keyframes the accepted planar fills include the floor, some walls and often the ceiling. Those along the
room's directions (world up and the two wall directions) are collected in the world frame and clustered
by offset, together with the room's planes the map already holds (walls, floors and ceilings of earlier
fragments: a wall this fragment sees too little of to fill stays where it was found); per direction
(+ and - of each axis) the room's bounding plane is the farthest cluster of some weight beyond all
cameras (the floor below them, the ceiling above, walls at least a margin away; furniture fronts and
tops, parallel to them, stand nearer). Seen from inside a
box-like room, the visible room surface along a ray is the nearest bounding plane it meets; that depth
fills the remaining holes of the uniform regions, one connected hole at a time, where
  - the depths around and in the hole support it: some lie on it, few behind it (a room surface hides
    nothing; furniture in front is fine),
  - and the neighbour keyframes agree (mvs_planar.check_fill: colour under the plane, free space).
The textured pixels the stereo left empty (a tiled floor: its repeating squares make the matching
ambiguous, and tiles too small to be regions of their own) are filled the same way, one connected hole of
them at a time, with two more tests: the colours agree best on the plane, not a little in front of or
behind it (mvs_planar.photo_optimum_offset, where one pixel of disparity is at most 10 cm), and each
pixel is kept only where its own colour agrees with a neighbour's.

Units: metres; poses 4x4 camera-to-world with OpenCV camera axes in the z-up world.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from .mvs_planar import (Fill, NeighbourView, PlanarFillConfig, _crop, _hides_little, check_fill, disparity_step_m,
                         photo_optimum_offset, plane_depth)


def _world_plane(fill: Fill, pose: np.ndarray) -> tuple[np.ndarray, float]:
    """The fill's plane n . X + d = 0 in the world frame."""
    R, t = pose[:3, :3], pose[:3, 3]
    n_w = R @ fill.normal_cam
    return n_w, float(fill.offset_m - n_w @ t)


def _point_peaks(coords: np.ndarray, bin_m: float, min_count: float) -> list[tuple[float, float]]:
    """Peaks (coordinate, count) of a 1D point histogram: bins that hold at least min_count points
    within +-1 bin and are local maxima; coordinates are the mean of the points there."""
    if len(coords) == 0:
        return []
    idx = np.floor((coords - coords.min()) / bin_m).astype(int)
    hist = np.bincount(idx).astype(float)
    near = hist + np.r_[0.0, hist[:-1]] + np.r_[hist[1:], 0.0]
    peaks = []
    for b in np.flatnonzero(near >= min_count):
        if near[b] >= near[max(0, b - 1)] and near[b] >= near[min(len(near) - 1, b + 1)]:
            sel = np.abs(idx - b) <= 1
            peaks.append((float(coords[sel].mean()), float(near[b])))
    return peaks


def layout_planes(fills: dict[int, list[Fill]], poses: dict[int, np.ndarray], axes_w: np.ndarray,
                  image_px: int, cfg: PlanarFillConfig,
                  points_w: np.ndarray | None = None,
                  known_planes_w=()) -> list[tuple[np.ndarray, float]]:
    """The room's bounding planes (world n . X + d = 0, n towards the cameras) seen by a fragment.

    fills: per keyframe its accepted fills; poses: per keyframe its camera-to-world pose; axes_w: (3, 3)
    world up and the two wall normals (rows); image_px: pixels of one working image (weights are filled
    pixels; a cluster needs cfg.layout_min_weight_fraction of one image); points_w: (N, 3) stereo points
    of the fragment, world frame: peaks of their coordinates along an axis are candidates too (a
    textured floor has stereo depth, not fills; not for the ceiling, which is rarely textured, while
    furniture tops and lamps below it are); known_planes_w: (normal, offset) world planes of the room
    found before (earlier fragments), candidates with just enough weight to count. Per axis the farthest
    candidate beyond the cameras on each side wins; the ceiling only from
    cfg.layout_min_ceiling_above_floor_m above the floor, where there is one (a door's soffit is no ceiling)."""
    if len(axes_w) < 1 or not fills:
        return []
    centres = np.array([poses[r][:3, 3] for r in fills])
    cos_snap = math.cos(math.radians(3.0))
    min_weight = cfg.layout_min_weight_fraction * image_px
    out = []
    for a_idx, axis in enumerate(axes_w):
        coords, weights = [], []
        for r, fl in fills.items():
            for f in fl:
                n_w, d_w = _world_plane(f, poses[r])
                c = float(n_w @ axis)
                if abs(c) < cos_snap:
                    continue
                coords.append(-d_w / c)  # the plane is axis . X = coord
                weights.append(len(f.pixels))
        cam = centres @ axis
        if points_w is not None and len(points_w):
            for c, count in _point_peaks(points_w @ axis, cfg.layout_cluster_m / 2.0, min_weight):
                if a_idx == 0 and c > cam.max():
                    continue  # stereo points above the cameras are furniture tops and lamps, not the ceiling
                coords.append(c)
                weights.append(count)
        for n_k, d_k in known_planes_w:
            c = float(np.asarray(n_k, float) @ axis)
            if abs(c) >= cos_snap:
                coords.append(-float(d_k) / c)
                weights.append(min_weight)
        if not coords:
            continue
        order = np.argsort(coords)
        s, wts = np.asarray(coords)[order], np.asarray(weights, float)[order]
        clusters = []  # (weighted mean coordinate, weight)
        start = 0
        for i in range(1, len(s) + 1):
            if i == len(s) or s[i] - s[i - 1] > cfg.layout_cluster_m:
                ws = wts[start:i]
                clusters.append((float(np.average(s[start:i], weights=ws)), float(ws.sum())))
                start = i
        is_up = a_idx == 0
        beyond_hi = cam.max() + (cfg.layout_ceiling_margin_m if is_up else cfg.layout_wall_margin_m)
        beyond_lo = cam.min() - (cfg.layout_floor_margin_m if is_up else cfg.layout_wall_margin_m)
        chosen = {}
        for side in (-1, +1):  # the floor before the ceiling, which must lie high enough above it
            cand = [c for c, wt in clusters if wt >= min_weight and (c > beyond_hi if side > 0 else c < beyond_lo)]
            if is_up and side > 0 and -1 in chosen:
                cand = [c for c in cand if c >= chosen[-1] + cfg.layout_min_ceiling_above_floor_m]
            if cand:
                # the farthest: furniture fronts and tops stand inside the room, parallel to its walls and floor
                chosen[side] = max(cand) if side > 0 else min(cand)
        for side in (+1, -1):
            if side in chosen:
                # normal towards the cameras: for the + side (beyond the cameras along +axis) it is -axis
                n = -axis * side
                out.append((n, float(-(n @ (axis * chosen[side])))))
    return out


#: a fill lies on a layout plane when their normals are this close (cos 5 deg)
_SAME_PLANE_COS = math.cos(math.radians(5.0))


def _colour_step(part: np.ndarray, on_rim: np.ndarray, rgb_crop: np.ndarray, ring_px: int) -> float:
    """Largest channel difference (0-255) between the mean colour of the rim pixels that lie on the plane
    (on_rim, (h, w) bool) and that of the hole's pixels (part, (h, w) bool) within ring_px of them: a
    surface running on into the hole is continuous there, a different surface in front shows a step.
    Local, so the slow shading across a real floor or ceiling does not count."""
    k = np.ones((2 * ring_px + 1, 2 * ring_px + 1), np.uint8)
    band = cv2.dilate(on_rim.astype(np.uint8), k).astype(bool) & part
    if not band.any() or not on_rim.any():
        return 0.0
    return float(np.abs(rgb_crop[band].mean(0) - rgb_crop[on_rim].mean(0)).max())


def layout_fills(depth: np.ndarray, labels: np.ndarray, fills: list[Fill], rgb: np.ndarray, rays: np.ndarray,
                 views: list[NeighbourView], pose: np.ndarray, planes_w: list[tuple[np.ndarray, float]],
                 cfg: PlanarFillConfig, *, min_depth_m: float, max_depth_m: float,
                 second: tuple[int, ...] = ()) -> tuple[list[Fill], dict]:
    """Fills from the room's bounding planes (layout_planes) for the remaining holes of one keyframe's
    uniform regions (labels > 0, no stereo depth, no fill yet) and, with cfg.layout_textured, of its
    textured pixels (labels 0): those only where one pixel of disparity resolves the plane to
    cfg.layout_textured_max_step_m and the colours agree best on the plane (photo_optimum_offset), and
    each pixel only where its own colour agrees with a neighbour's. The planes listed in ``second`` (indices
    into planes_w) are tested after the others' fills are in place: a ceiling found from the walls' top
    edges (core/geometry/mvs_ceiling.py) has those walls' fills for its rim. Returns (new fills, stats)."""
    h, w = depth.shape
    stats = {"layout_planes": len(planes_w), "layout": 0}
    if not planes_w:
        return [], stats
    R, t = pose[:3, :3], pose[:3, 3]
    planes_cam = [(R.T @ n, float(d + n @ t)) for n, d in planes_w]  # n_c = R^T n_w, d_c = d_w + n_w . t
    current = depth.reshape(-1).astype(np.float64).copy()
    fill_normal = np.zeros((h * w, 3))  # the normal (camera frame) of the fill a pixel's depth comes from
    for f in fills:
        current[f.pixels] = f.depth_m
        fill_normal[f.pixels] = f.normal_cam
    min_area = max(1.0, cfg.min_region_fraction * h * w)
    ring = cfg.support_ring_px
    k1 = np.ones((2 * ring + 1, 2 * ring + 1), np.uint8)
    rgb_f = rgb.astype(np.float32).reshape(-1, 3)
    current_hw = current.reshape(h, w)
    # floors and ceilings get the colour test below
    horizontal = [abs(float(n_w[2])) > 0.9 for n_w, _ in planes_w]
    # (plane, crop rows, crop cols, hole pixels' crop coordinates, their pixels and depths, region, colour
    # test, textured): the holes of uniform regions, then (cfg.layout_textured) those of the textured pixels
    parts = []
    uniform = labels.reshape(-1) > 0
    for textured in (False, True) if cfg.layout_textured else (False,):
        holes = (~uniform if textured else uniform) & (current <= 0)
        n, comp, cstats, _ = cv2.connectedComponentsWithStats(holes.reshape(h, w).astype(np.uint8),
                                                              connectivity=8 if textured else 4)
        for c in range(1, n):
            if cstats[c, cv2.CC_STAT_AREA] < min_area:
                continue
            rs, cs = _crop(*cstats[c, :4], 2 * ring + 2, h, w)
            hole = comp[rs, cs] == c
            yy, xx = np.nonzero(hole)
            px = (yy + rs.start) * w + (xx + cs.start)
            r_px = rays[:, px]
            depth_k = np.full((len(planes_cam), len(px)), np.inf)
            for k, (nc, dc) in enumerate(planes_cam):
                dz, cos = plane_depth(nc, dc, r_px)
                ok = (dz > 0) & (cos >= cfg.min_ray_cosine)
                depth_k[k, ok] = dz[ok]
            choice = np.argmin(depth_k, 0)
            dz = depth_k[choice, np.arange(len(px))]
            ok = np.isfinite(dz) & (dz >= min_depth_m) & (dz <= max_depth_m)
            label_px = labels.reshape(-1)[px]
            for k in np.unique(choice[ok]):
                in_k = ok & (choice == k)
                # a floor or ceiling takes each uniform region of the hole on its own: one hole can join the
                # floor's continuation and a uniform wall standing on it, whose rim on the floor is all floor.
                # Textured pixels need no colour test: each is checked against the neighbours on its own
                split = cfg.layout_max_colour_diff > 0 and horizontal[int(k)] and not textured
                for sel in ([in_k & (label_px == lab) for lab in np.unique(label_px[in_k])] if split else [in_k]):
                    if sel.sum() < min_area:
                        continue
                    if textured and disparity_step_m(planes_cam[int(k)][1], float(np.median(dz[sel])), views) \
                            > cfg.layout_textured_max_step_m:
                        continue
                    region = int(label_px[np.flatnonzero(sel)[0]] if split else label_px[0])
                    parts.append((int(k), rs, cs, yy[sel], xx[sel], px[sel], dz[sel], region, split, textured))
    new: list[Fill] = []
    for later in (False, True):
        if later:   # the planes tested after the others: their rims are the other planes' new fills
            for f in new:
                current[f.pixels] = f.depth_m
                fill_normal[f.pixels] = f.normal_cam
        for k, rs, cs, ys, xs, p_sel, d_sel, region, split, textured in parts:
            if (k in second) != later:
                continue
            nc, dc = planes_cam[k]
            # support: depths on the hole's rim lie on this plane (a wall's edge with the ceiling, ...)
            part = np.zeros((rs.stop - rs.start, cs.stop - cs.start), np.uint8)
            part[ys, xs] = 1
            rim = cv2.dilate(part, k1).astype(bool) & ~part.astype(bool)
            ry, rx = np.nonzero(rim)
            rim_px = (ry + rs.start) * w + (rx + cs.start)
            measured = current[rim_px] > 0
            ry, rx, rim_px = ry[measured], rx[measured], rim_px[measured]
            dr, _ = plane_depth(nc, dc, rays[:, rim_px])
            on = (dr > 0) & (np.abs(current[rim_px] - dr) <= cfg.rim_behind_rel_tol * np.maximum(dr, 1e-9))
            if on.sum() < cfg.layout_min_rim_support_px:
                continue
            box = np.flatnonzero(current_hw[rs, cs].reshape(-1) > 0)
            box = (box // (cs.stop - cs.start) + rs.start) * w + (box % (cs.stop - cs.start) + cs.start)
            if not _hides_little(nc, dc, box, current, rays, cfg):
                continue
            if split:                                    # the colour test of floors and ceilings
                colour_ref = on.copy()
                if later:
                    # a ceiling strip's rim is the walls' new fills, which meet the ceiling there and so lie
                    # within the depth tolerance of it: only stereo and fills on this plane give its colour
                    n_fill = fill_normal[rim_px]
                    colour_ref &= ~n_fill.any(1) | (np.abs(n_fill @ nc) >= _SAME_PLANE_COS)
                on_rim = np.zeros(part.shape, bool)
                on_rim[ry[colour_ref], rx[colour_ref]] = True
                if _colour_step(part.astype(bool), on_rim, rgb[rs, cs].astype(np.float32), ring) \
                        > cfg.layout_max_colour_diff:
                    continue
            points = (rays[:, p_sel] * d_sel).T
            if textured:
                vertex, _ = photo_optimum_offset(points, rgb_f[p_sel], views, h, w, dc)
                if abs(vertex) > cfg.layout_textured_max_offset:
                    continue
            accepted, keep, _ = check_fill(points, rgb_f[p_sel], views, h, w, cfg, per_pixel_photo=textured)
            if accepted and keep.any():
                new.append(Fill(p_sel[keep], d_sel[keep].astype(np.float32), nc, dc, region, "layout"))
    stats["layout"] = len(new)
    return new, stats
