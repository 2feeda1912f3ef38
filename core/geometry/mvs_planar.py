"""Piecewise-planar densification of plane-sweep depth maps (used by core/geometry/mvs.py).

Plane-sweep stereo keeps depth only where the image has texture, so uniformly coloured walls, floors and
ceilings come back as holes whose rims (the region's textured borders, corners, contacts with furniture)
do have depth. Per keyframe at the working resolution:
  1. regions of near-uniform colour (segment_uniform_regions): mean-shift filtering, Canny edges on its
     L*a*b* channels, 4-connected components of the non-edge pixels; only sizeable regions are densified;
  2. region planes (propose_fills): robust fits to the kept depths inside the region and on a thin ring
     around it, sequentially (a region may span several surfaces of one colour, e.g. two walls and the
     ceiling). With the world's up axis known, horizontal and vertical planes are fitted with that
     constraint; a plane needs enough inliers spread in two image directions (one edge, whose points are
     collinear, does not fix a plane); normals near a dominant room direction snap onto it, and planes off
     those directions must rest on the region's own texture. The fill covers the region's holes within
     the (slightly grown) convex hull of the plane's inliers; where several planes of a region compete,
     the nearest wins (room walls, floor and ceiling meet at concave edges: seen from inside, the nearest
     plane is the visible one);
  3. propagation (propagate_fills): the edge a remaining hole shares with a filled plane of another
     region is where the two planes meet (a ceiling's edge with a wall is a horizontal image line that
     stereo from sideways motion cannot match); the edge pixels' rays cut with the filled plane give points
     of the hole's plane, which is horizontal or vertical along the room's directions. Such a plane must
     hide nothing: depths in and around the hole may lie in front of it (furniture), few behind it;
  4. every fill is checked against the neighbour keyframes (check_fill): warped under the plane, the
     filled pixels must show the same colour in a neighbour (a colour difference, which works on uniform
     colour; per-view gains from the stereo matches), and must not hide what a neighbour's stereo saw
     behind them (free space); pixels that hide a neighbour's measurement are dropped in any case. After
     all keyframes are filled, fills that hide much of a neighbour's filled map are dropped
     (cross_check_fills).
core/geometry/mvs_layout.py adds a fragment-level stage between 3 and 4 (the room's bounding planes).

Units and frames: metres, camera z depth; poses 4x4 camera-to-world with OpenCV camera axes in the z-up
world; pixel (row i, column j) has its centre at image coordinates (j + 0.5, i + 0.5).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np


@dataclass
class PlanarFillConfig:
    """Settings of the piecewise-planar densification (units in the names; colours 0-255)."""

    #: densify at all
    enabled: bool = True
    #: mean-shift filtering: spatial radius, pixels, and colour radius (0-255) before the edges
    meanshift_spatial_px: int = 4
    meanshift_color: float = 12.0
    #: Canny thresholds on the filtered L*a*b* channels (0-255 units)
    canny_low: float = 10.0
    canny_high: float = 25.0
    #: smallest region densified, as a fraction of the image area
    min_region_fraction: float = 0.004
    #: depths this many pixels around a region also support its planes (the textured rim)
    support_ring_px: int = 2
    #: RANSAC hypotheses per plane
    ransac_hypotheses: int = 128
    #: at most this many support points are scored per hypothesis (an even subsample)
    ransac_max_points: int = 1500
    #: a point is an inlier within this distance of the plane, relative to its depth
    inlier_rel_tol: float = 0.015
    #: ... but at least this distance, metres
    inlier_min_m: float = 0.01
    #: after a plane is accepted, points within this multiple of the inlier distance count as explained
    explained_tol_factor: float = 3.0
    #: at most this many planes per region
    max_planes_per_region: int = 3
    #: a plane needs at least this many inliers ...
    min_inliers: int = 25
    #: ... and at least this fraction of the region's (remaining) support points
    min_inlier_fraction: float = 0.2
    #: ... spread along the minor image axis by at least this standard deviation, pixels
    min_spread_px: float = 3.0
    #: a plane of free orientation (not horizontal or vertical) needs this fraction of its inliers inside
    #: the region, not on its rim
    free_min_interior_fraction: float = 0.5
    #: ... and cover this fraction of their convex hull's pixels
    free_min_inlier_density: float = 0.15
    #: a region is left alone when a plane of another orientation (30 degrees or more apart) shares this
    #: fraction of the best plane's inliers
    ambiguity_ratio: float = 0.8
    #: snap a plane normal onto a dominant room direction within this angle, degrees (0 = never)
    snap_angle_deg: float = 8.0
    #: the fill reaches this many pixels beyond the convex hull of a plane's inliers
    hull_margin_px: int = 3
    #: do not fill where the ray meets the plane at a grazing angle (|cos| below this)
    min_ray_cosine: float = 0.12
    #: a filled pixel is photo-consistent when its mean absolute colour difference to a neighbour's warped
    #: pixel is at most this (0-255)
    photo_tol: float = 18.0
    #: a fill is kept when at least this fraction of its pixels seen by a neighbour is photo-consistent
    min_photo_fraction: float = 0.7
    #: a filled point hides a neighbour's measurement that lies farther by more than this, relative ...
    free_space_rel_tol: float = 0.03
    #: ... or by more than this disparity at the neighbour's baseline, pixels (stereo error grows with depth)
    free_space_disparity_px: float = 0.5
    #: a fill is dropped when more than this fraction of the neighbour measurements it meets lie behind it
    max_free_space_fraction: float = 0.15
    #: a fill needs at least this many pixels seen by some neighbour to be checked (else it is dropped)
    min_checked_px: int = 20
    #: the free-space fraction counts only with at least this many neighbour measurements met
    min_free_space_met: int = 10
    #: rounds of propagation from filled planes across shared edges into unfilled regions (0 = none)
    propagation_rounds: int = 2
    #: a propagated plane needs this many supporting edge points ...
    min_propagated_inliers: int = 12
    #: ... and this fraction of the edge points it may use
    min_propagated_inlier_fraction: float = 0.4
    #: ... spanning at least this 3D extent, relative to their depth
    min_propagated_span_rel: float = 0.15
    #: ... and with few depths in and around the hole behind it (a room surface hides nothing): at most
    #: this fraction of those on or behind it, or this many, farther than the plane by rim_behind_rel_tol
    max_rim_behind_fraction: float = 0.15
    max_rim_behind_px: int = 3
    rim_behind_rel_tol: float = 0.04
    #: room-layout stage (core/geometry/mvs_layout.py): the fragment's bounding planes fill what is left
    layout: bool = True
    #: planes within this distance along their axis form one cluster, metres
    layout_cluster_m: float = 0.05
    #: a bounding wall lies at least this far beyond every camera, metres; the ceiling above them by
    #: layout_ceiling_margin_m, the floor below them by layout_floor_margin_m
    layout_wall_margin_m: float = 0.3
    layout_ceiling_margin_m: float = 0.1
    layout_floor_margin_m: float = 0.3
    #: where the fragment has a floor, the ceiling lies at least this far above it, metres: door and
    #: window soffits reach 2.2 m (core/geometry/mvs_ceiling.py's bound), rooms are 2.3 m high and more
    layout_min_ceiling_above_floor_m: float = 2.25
    #: a bounding plane needs filled pixels of at least this fraction of one image, over the fragment
    layout_min_weight_fraction: float = 0.015
    #: a hole takes a bounding plane only with this many depths on its rim lying on the plane
    layout_min_rim_support_px: int = 8
    #: a floor or ceiling hole takes its bounding plane only when, along its rim on that plane, its colour
    #: goes on without a step: the mean colour of the hole's pixels within support_ring_px of the rim
    #: pixels that lie on the plane, against the mean of those rim pixels (largest channel difference,
    #: 0-255; 0 = no test). A uniform wall standing in front, whose rays run on to the floor behind it,
    #: shows a step where it stands on the floor; the slow shading across a real floor or ceiling does not
    #: count, being compared locally. Walls are exempt
    layout_max_colour_diff: float = 30.0
    #: the bounding planes also fill the holes among textured pixels (edges, regions too small to be
    #: segmented: a tiled or patterned floor, whose repeating texture the stereo finds ambiguous), each
    #: pixel kept only where its own colour agrees with a neighbour's through the plane
    layout_textured: bool = True
    #: ... and only when the colours agree best within this fraction of a pixel's disparity of the plane
    #: (photo_optimum_offset): a plane a few centimetres off still matches most pixels within photo_tol
    layout_textured_max_offset: float = 0.5
    #: ... where one pixel of disparity moves the plane by at most this, metres (farther, the colours
    #: cannot tell a recessed door or window from the wall around it)
    layout_textured_max_step_m: float = 0.10
    #: second check, against the neighbours' filled maps: a fill is dropped when more than this fraction
    #: of the neighbour depths it meets lie behind it
    max_cross_fraction: float = 0.2


@dataclass
class RegionPlane:
    """One accepted plane of a region: n . X + d = 0 in the reference camera frame (unit n, metres)."""

    normal_cam: np.ndarray
    offset_m: float
    inlier_pix: np.ndarray  # (M, 2) pixel centres (x, y) of the inliers


# ----------------------------------------------------------------------------------------------------------
# segmentation


def segment_uniform_regions(rgb: np.ndarray, cfg: PlanarFillConfig) -> tuple[np.ndarray, int]:
    """Regions of near-uniform colour of an RGB uint8 image (h, w, 3).

    Returns (labels (h, w) int32: 0 = edge or a region below min_region_fraction, 1..n = regions, n)."""
    h, w = rgb.shape[:2]
    filtered = cv2.pyrMeanShiftFiltering(np.ascontiguousarray(rgb), cfg.meanshift_spatial_px,
                                         cfg.meanshift_color, maxLevel=1)
    lab = cv2.cvtColor(filtered, cv2.COLOR_RGB2Lab)
    edges = np.zeros((h, w), bool)
    for c in range(3):
        edges |= cv2.Canny(np.ascontiguousarray(lab[..., c]), cfg.canny_low, cfg.canny_high, L2gradient=True) > 0
    n, labels, stats, _ = cv2.connectedComponentsWithStats((~edges).astype(np.uint8), connectivity=4)
    keep = stats[:, cv2.CC_STAT_AREA] >= max(1.0, cfg.min_region_fraction * h * w)
    keep[0] = False  # component 0 is the edge pixels
    new_id = np.zeros(n, np.int32)
    new_id[keep] = np.arange(1, int(keep.sum()) + 1, dtype=np.int32)
    return new_id[labels], int(keep.sum())


# ----------------------------------------------------------------------------------------------------------
# plane fitting


def _fit_plane_lsq(points: np.ndarray) -> tuple[np.ndarray, float]:
    c = points.mean(0)
    _, _, vt = np.linalg.svd(points - c, full_matrices=False)
    n = vt[-1]
    return n, float(-n @ c)


def _tolerance_m(points: np.ndarray, cfg: PlanarFillConfig) -> np.ndarray:
    return np.maximum(cfg.inlier_rel_tol * points[:, 2], cfg.inlier_min_m)


def _minor_spread_px(pix: np.ndarray) -> float:
    if len(pix) < 3:
        return 0.0
    cov = np.cov(pix.T)
    return float(math.sqrt(max(0.0, np.linalg.eigvalsh(cov)[0])))


def _inlier_density(pix: np.ndarray) -> float:
    """Inlier pixels per pixel of their convex hull (1 = every pixel of the hull is an inlier)."""
    if len(pix) < 3:
        return 0.0
    hull = cv2.convexHull(np.round(pix - 0.5).astype(np.float32).reshape(-1, 1, 2))
    return float(len(pix) / max(cv2.contourArea(hull) + 0.5 * cv2.arcLength(hull, True) + 1.0, 1.0))


def _snap_normal(n: np.ndarray, axes_cam: np.ndarray | None, max_deg: float) -> np.ndarray | None:
    """The dominant axis (with n's sign) within max_deg of n, or None."""
    if axes_cam is None or max_deg <= 0 or len(axes_cam) == 0:
        return None
    cos = axes_cam @ n
    k = int(np.argmax(np.abs(cos)))
    if abs(cos[k]) < math.cos(math.radians(max_deg)):
        return None
    return axes_cam[k] * np.sign(cos[k])


def _best_offset(offsets: np.ndarray, tol: np.ndarray) -> float:
    """The offset o_i with the most offsets within tol_i of it (a 1D mode search, O(N log N))."""
    order = np.argsort(offsets)
    o, t = offsets[order], tol[order]
    count = np.searchsorted(o, o + t, side="right") - np.searchsorted(o, o - t, side="left")
    return float(o[int(np.argmax(count))])


def _hypotheses(P: np.ndarray, tol: np.ndarray, up_cam: np.ndarray | None, free: bool, cfg: PlanarFillConfig,
                rng: np.random.Generator) -> list[tuple[str, np.ndarray, float]]:
    """Best plane (kind, unit normal, offset) of each family for camera-frame points P (N, 3):
    horizontal (normal = up, 1D mode of the offsets), vertical (normal perpendicular to up, 2-point
    RANSAC) and, when `free`, any plane (3-point RANSAC)."""
    out = []
    if len(P) > cfg.ransac_max_points:
        sub = np.linspace(0, len(P) - 1, cfg.ransac_max_points).astype(int)
        S, tol_s = P[sub], tol[sub]
    else:
        S, tol_s = P, tol
    M = cfg.ransac_hypotheses

    def best_of(n: np.ndarray, a: np.ndarray) -> tuple[np.ndarray, float] | None:
        norm = np.linalg.norm(n, axis=1)
        good = norm > 1e-9
        if not good.any():
            return None
        n = n[good] / norm[good, None]
        d = -(n * a[good]).sum(1)
        score = (np.abs(S @ n.T + d) <= tol_s[:, None]).sum(0)
        k = int(np.argmax(score))
        return n[k], float(d[k])

    if up_cam is not None:
        out.append(("horizontal", up_cam.copy(), _best_offset(-(P @ up_cam), tol)))
        pair = rng.integers(0, len(S), size=(M, 2))
        a, b = S[pair[:, 0]], S[pair[:, 1]]
        v = best_of(np.cross(b - a, up_cam[None]), a)
        if v is not None:
            out.append(("vertical", *v))
    if free or up_cam is None:
        tri = rng.integers(0, len(S), size=(M, 3))
        a, b, c = S[tri[:, 0]], S[tri[:, 1]], S[tri[:, 2]]
        f = best_of(np.cross(b - a, c - a), a)
        if f is not None:
            out.append(("free", *f))
    return out


def _refine(kind: str, n: np.ndarray, d: float, P: np.ndarray, tol: np.ndarray, up_cam: np.ndarray | None,
            axes_cam: np.ndarray | None, cfg: PlanarFillConfig) -> tuple[np.ndarray, float, np.ndarray]:
    """Least-squares refits on the inliers within the family's constraint, then snapping of the normal
    onto a dominant direction. Returns (normal, offset, inlier mask)."""
    inl = np.abs(P @ n + d) <= tol
    for _ in range(2):
        if inl.sum() < 3:
            break
        if kind == "horizontal":
            d = float(np.median(-(P[inl] @ n)))
        else:
            n_new, _ = _fit_plane_lsq(P[inl])
            if kind == "vertical":
                n_new = n_new - (n_new @ up_cam) * up_cam
                if np.linalg.norm(n_new) < 1e-6:
                    break
                n_new /= np.linalg.norm(n_new)
            n = n_new if n_new @ n >= 0 else -n_new
            d = float(np.median(-(P[inl] @ n)))
        inl = np.abs(P @ n + d) <= tol
    snapped = _snap_normal(n, axes_cam, cfg.snap_angle_deg)
    if snapped is not None and inl.sum() >= 3 and not np.allclose(snapped, n):
        ds = float(np.median(-(P[inl] @ snapped)))
        inl_s = np.abs(P @ snapped + ds) <= tol
        if inl_s.sum() >= 0.9 * inl.sum():
            n, d, inl = snapped, ds, inl_s
    return n, d, inl


def ransac_planes(points: np.ndarray, pix: np.ndarray, interior: np.ndarray, cfg: PlanarFillConfig,
                  rng: np.random.Generator, up_cam: np.ndarray | None = None,
                  axes_cam: np.ndarray | None = None) -> list[RegionPlane]:
    """Sequential robust fits: up to cfg.max_planes_per_region planes through camera-frame points (N, 3), m.

    pix: (N, 2) their pixel centres; interior: (N,) True for points inside the region (not its rim).
    up_cam: the world's up direction in the camera frame: horizontal and vertical planes are then fitted
    with that constraint (a rim of object silhouettes rarely fits one), other orientations (and, when
    axes_cam holds the wall directions, vertical planes off them) only when most of their inliers lie
    inside the region (its own texture). Each plane needs min_inliers inliers, at
    least min_inlier_fraction of the points still unexplained, spread by min_spread_px along the minor
    image axis (the points of one edge are collinear and do not fix a plane); an ambiguous choice (another
    orientation explains nearly as many points) ends the search. axes_cam: (A, 3) dominant directions
    (camera frame) the normals snap to."""
    planes: list[RegionPlane] = []
    remaining = np.arange(len(points))
    for _ in range(cfg.max_planes_per_region):
        if len(remaining) < max(3, cfg.min_inliers):
            break
        P = points[remaining]
        tol = _tolerance_m(P, cfg)
        free = int(interior[remaining].sum()) >= cfg.min_inliers
        fits = []
        for kind, n, d in _hypotheses(P, tol, up_cam, free, cfg, rng):
            n, d, inl = _refine(kind, n, d, P, tol, up_cam, axes_cam, cfg)
            n_in = int(inl.sum())
            # a plane off the room's directions (any orientation when only up is known, otherwise a plane
            # that did not snap onto a wall direction) must rest on the region's own texture: a rim of
            # silhouettes and edges often happens to fit some plane
            on_axis = axes_cam is not None and bool(np.any(np.abs(axes_cam @ n) > 1.0 - 1e-9))
            off_room = (kind == "free" or (axes_cam is not None and len(axes_cam) > 1)) and not on_axis
            if off_room and up_cam is not None:
                if interior[remaining][inl].sum() < cfg.free_min_interior_fraction * n_in:
                    continue
                # ... and cover it (textured), not lie on a few lines (two parallel edges fit a plane too)
                if _inlier_density(pix[remaining[inl]]) < cfg.free_min_inlier_density:
                    continue
            fits.append((n_in, kind, n, d, inl))
        if not fits:
            break
        fits.sort(key=lambda f: -f[0])
        n_in, kind, nb, db, inl = fits[0]
        if n_in < cfg.min_inliers or n_in < cfg.min_inlier_fraction * len(P):
            break
        # ambiguous: another orientation explains mostly the same points nearly as well (an edge line)
        rival = [f for f in fits[1:] if abs(f[2] @ nb) < math.cos(math.radians(30.0))
                 and (f[4] & inl).sum() >= cfg.ambiguity_ratio * n_in]
        if rival:
            break
        if _minor_spread_px(pix[remaining[inl]]) < cfg.min_spread_px:
            # a line of inliers (one edge) cannot fix a plane; drop them and look for another plane
            remaining = remaining[~inl]
            continue
        planes.append(RegionPlane(nb.astype(np.float64), db, pix[remaining[inl]]))
        # points a little beyond the inlier band are the same surface's noise, not another plane
        remaining = remaining[np.abs(P @ nb + db) > cfg.explained_tol_factor * tol]
    return planes


def plane_depth(normal_cam: np.ndarray, offset_m: float, rays: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """z-depth where rays (3, P) (z component 1) meet the plane n . X + d = 0, and |cos| of the angle
    between ray and normal. Depth is 0 where the ray misses the plane (parallel or behind the camera)."""
    denom = normal_cam @ rays
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = np.where(np.abs(denom) > 1e-9, -offset_m / denom, 0.0)
    depth = np.where(np.isfinite(depth) & (depth > 0), depth, 0.0)
    cos = np.abs(denom) / np.linalg.norm(rays, axis=0)
    return depth, cos


def _hull_mask(pix: np.ndarray, height: int, width: int, margin_px: int) -> np.ndarray:
    mask = np.zeros((height, width), np.uint8)
    hull = cv2.convexHull(np.round(pix - 0.5).astype(np.int32).reshape(-1, 1, 2))
    cv2.fillConvexPoly(mask, hull, 1)
    if margin_px > 0:
        k = 2 * margin_px + 1
        mask = cv2.dilate(mask, np.ones((k, k), np.uint8))
    return mask.astype(bool)


# ----------------------------------------------------------------------------------------------------------
# checks against the neighbours


@dataclass
class NeighbourView:
    """What the checks need of one neighbour keyframe, at the working resolution."""

    rgb: np.ndarray          # (h, w, 3) float32
    depth: np.ndarray        # (h, w) float32 stereo depth, 0 = none
    K: np.ndarray            # 3x3
    src_from_ref: np.ndarray  # 4x4: reference camera -> neighbour camera
    gain: np.ndarray         # (3,) neighbour colour * gain ~ reference colour

    @property
    def focal_baseline_px_m(self) -> float:
        """Focal length (pixels) times baseline (metres): disparity = this / depth."""
        return float(self.K[0, 0] * np.linalg.norm(self.src_from_ref[:3, 3]))


def _project(points_cam: np.ndarray, view: NeighbourView, height: int, width: int):
    R, t = view.src_from_ref[:3, :3], view.src_from_ref[:3, 3]
    Xs = points_cam @ R.T + t
    z = Xs[:, 2]
    zs = np.where(z > 1e-6, z, 1.0)
    p = Xs @ view.K.T
    u, v = p[:, 0] / zs, p[:, 1] / zs
    inside = (z > 1e-6) & (u >= 0.5) & (u <= width - 0.5) & (v >= 0.5) & (v <= height - 0.5)
    return u, v, z, inside


def _hidden_measurements(u: np.ndarray, v: np.ndarray, z: np.ndarray, view: NeighbourView, height: int,
                         width: int, cfg: PlanarFillConfig) -> tuple[np.ndarray, np.ndarray]:
    """(met, behind) of filled points projected into a neighbour at (u, v) (inside the image) with depth z
    there (metres): met where the nearest pixel has a measurement; behind where the point hides it, i.e.
    every measured pixel of the 2x2 cell around (u, v) lies farther than the free-space tolerance. The cell,
    not the nearest pixel alone: on a surface seen at a grazing angle (a ceiling strip above far walls)
    the depth changes by several percent from one pixel to the next, and a point that projects next to
    an edge would otherwise hide the measurement across it."""
    col = np.clip((u - 0.5).round().astype(int), 0, width - 1)
    row = np.clip((v - 0.5).round().astype(int), 0, height - 1)
    met = view.depth[row, col] > 0
    rel_tol = np.maximum(cfg.free_space_rel_tol, cfg.free_space_disparity_px * z / max(view.focal_baseline_px_m, 1e-9))
    far = z * (1.0 + rel_tol)
    c0 = np.clip(np.floor(u - 0.5).astype(int), 0, max(width - 2, 0))
    r0 = np.clip(np.floor(v - 0.5).astype(int), 0, max(height - 2, 0))
    behind = met.copy()
    for dr in (0, 1):
        for dc in (0, 1):
            ds = view.depth[np.minimum(r0 + dr, height - 1), np.minimum(c0 + dc, width - 1)]
            behind &= ~((ds > 0) & (ds <= far))
    return met, behind


def _bilinear_rgb(img: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """img (h, w, 3) at pixel coordinates (u, v) (pixel centres at +0.5), bilinear; (N, 3)."""
    h, w = img.shape[:2]
    x = np.clip(u - 0.5, 0, w - 1)
    y = np.clip(v - 0.5, 0, h - 1)
    x0 = np.minimum(np.floor(x).astype(int), w - 2 if w > 1 else 0)
    y0 = np.minimum(np.floor(y).astype(int), h - 2 if h > 1 else 0)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    return ((img[y0, x0] * (1 - fx) + img[y0, x1] * fx) * (1 - fy)
            + (img[y1, x0] * (1 - fx) + img[y1, x1] * fx) * fy)


def colour_gain(ref_rgb: np.ndarray, ref_depth: np.ndarray, rays: np.ndarray, view: NeighbourView,
                height: int, width: int) -> np.ndarray:
    """Per-channel gain g so that neighbour colour * g ~ reference colour, from the stereo matches
    (median ratio; 1 when there are too few). Compensates exposure and white-balance changes."""
    valid = ref_depth.reshape(-1) > 0
    if valid.sum() < 50:
        return np.ones(3, np.float32)
    X = (rays[:, valid] * ref_depth.reshape(-1)[valid]).T
    u, v, _, inside = _project(X, view, height, width)
    if inside.sum() < 50:
        return np.ones(3, np.float32)
    cr = ref_rgb.reshape(-1, 3)[valid][inside]
    cs = _bilinear_rgb(view.rgb, u[inside], v[inside])
    ok = (cs > 8).all(1) & (cr > 8).all(1)
    if ok.sum() < 50:
        return np.ones(3, np.float32)
    return np.clip(np.median(cr[ok] / cs[ok], axis=0), 0.5, 2.0).astype(np.float32)


def _colour_diff(points_cam: np.ndarray, colours_ref: np.ndarray, view: NeighbourView, height: int, width: int):
    """Points (N, 3) (reference camera frame, metres) in one neighbour: (u, v, z, inside, the mean absolute
    colour difference (0-255) between the reference colours (N, 3) and the neighbour's (gain applied) of
    the points inside, or None when none is)."""
    u, v, z, inside = _project(points_cam, view, height, width)
    if not inside.any():
        return u, v, z, inside, None
    cs = _bilinear_rgb(view.rgb, u[inside], v[inside]) * view.gain
    return u, v, z, inside, np.abs(cs - colours_ref[inside]).mean(1)


def photo_error(points_cam: np.ndarray, colours_ref: np.ndarray, views: list[NeighbourView], height: int,
                width: int) -> float:
    """Mean, over the points (N, 3) (reference camera frame, metres) some neighbour sees, of the smallest
    mean absolute colour difference (0-255) between a point's reference colour (N, 3) and its colour in
    a neighbour (gain applied); inf when no neighbour sees any."""
    best = np.full(len(points_cam), np.inf)
    for view in views:
        *_, inside, diff = _colour_diff(points_cam, colours_ref, view, height, width)
        if diff is not None:
            best[inside] = np.minimum(best[inside], diff)
    seen = np.isfinite(best)
    return float(best[seen].mean()) if seen.any() else float("inf")


def disparity_step_m(offset_m: float, depth_m: float, views: list[NeighbourView]) -> float:
    """How far (metres) the plane n . X + d = 0 (d = ``offset_m``, reference camera frame) moves along its
    normal for one pixel of disparity, at z-depth ``depth_m``, in the neighbour with the longest baseline
    (inf without one): depth scales with the offset (dz / z = dd / d) and disparity = focal * baseline / z.
    Far away, one pixel is many centimetres: colours cannot tell a recessed door from its wall there."""
    fb = max((v.focal_baseline_px_m for v in views), default=0.0)
    return abs(offset_m) * depth_m / fb if fb > 0 else float("inf")


def photo_optimum_offset(points_cam: np.ndarray, colours_ref: np.ndarray, views: list[NeighbourView],
                         height: int, width: int, offset_m: float) -> tuple[float, float]:
    """Where, between the plane n . X + d = 0 (d = ``offset_m``) through the points (N, 3) and the same
    plane moved by +-step, the colours agree best with the neighbours: (the vertex of a parabola through
    the three photo_error values, in steps (0 = at the plane; inf when the error is not convex there),
    the step, metres). The step is disparity_step_m at the points' median depth, so a plane off by a
    fraction of a pixel still shows which way the colours want it."""
    if len(points_cam) == 0 or abs(offset_m) < 1e-9:
        return float("inf"), float("inf")
    step = disparity_step_m(offset_m, float(np.median(points_cam[:, 2])), views)
    if not np.isfinite(step):
        return float("inf"), step
    e = [photo_error(points_cam * ((offset_m + s * step) / offset_m), colours_ref, views, height, width)
         for s in (-1.0, 0.0, 1.0)]
    denom = e[0] - 2.0 * e[1] + e[2]
    if not np.all(np.isfinite(e)) or denom <= 1e-9:
        return float("inf"), step
    return float(0.5 * (e[0] - e[2]) / denom), step


def check_fill(points_cam: np.ndarray, colours_ref: np.ndarray, views: list[NeighbourView], height: int,
               width: int, cfg: PlanarFillConfig, *,
               per_pixel_photo: bool = False) -> tuple[bool, np.ndarray, dict]:
    """Check filled points (N, 3) (camera frame of the reference, metres) with reference colours (N, 3)
    against the neighbour views. Returns (accepted, keep (N,) bool: pixels that hide no neighbour
    measurement, stats). ``per_pixel_photo``: keep only the pixels that are themselves photo-consistent
    with some neighbour (for textured pixels, where a pixel's own colour says whether the plane is right)."""
    N = len(points_cam)
    best_diff = np.full(N, np.inf)
    hides = np.zeros(N, bool)
    n_behind = n_met = 0
    for view in views:
        u, v, z, inside, diff = _colour_diff(points_cam, colours_ref, view, height, width)
        if diff is None:
            continue
        best_diff[inside] = np.minimum(best_diff[inside], diff)
        met, behind = _hidden_measurements(u[inside], v[inside], z[inside], view, height, width, cfg)
        n_met += int(met.sum())
        n_behind += int(behind.sum())
        idx = np.flatnonzero(inside)
        hides[idx[behind]] = True
    seen = np.isfinite(best_diff)
    n_seen = int(seen.sum())
    photo = float((best_diff[seen] <= cfg.photo_tol).mean()) if n_seen else 0.0
    free = n_behind / max(1, n_met)
    # a handful of measurements decides nothing (the pixels that hide one are dropped all the same)
    accepted = (n_seen >= cfg.min_checked_px and photo >= cfg.min_photo_fraction
                and (free <= cfg.max_free_space_fraction or n_met < cfg.min_free_space_met))
    keep = ~hides & (best_diff <= cfg.photo_tol) if per_pixel_photo else ~hides
    return accepted, keep, {"seen": n_seen, "photo": photo, "free_space": free, "met": n_met}


# ----------------------------------------------------------------------------------------------------------
# the drivers


@dataclass
class Fill:
    """Depth one accepted plane gives to some hole pixels of one keyframe."""

    pixels: np.ndarray  # (M,) flat pixel indices into the (h, w) working image
    depth_m: np.ndarray  # (M,) z-depth, metres
    normal_cam: np.ndarray  # (3,) the plane n . X + d = 0 in the keyframe's camera frame
    offset_m: float
    #: the uniform-colour region it fills (segment_uniform_regions's label)
    region: int = 0
    #: how the plane was found: "region" (from the region's own rim and texture) or "propagated" (from the
    #: edges it shares with filled neighbouring regions)
    source: str = "region"


def _hides_little(normal_cam: np.ndarray, offset_m: float, pixels: np.ndarray, depth_flat: np.ndarray,
                  rays: np.ndarray, cfg: PlanarFillConfig) -> bool:
    """True when few of the depths (> 0) at `pixels` lie behind the plane: at most max_rim_behind_px or
    max_rim_behind_fraction of those on or behind it (depths in front, occluders, say nothing)."""
    pixels = pixels[depth_flat[pixels] > 0]
    dz, cos = plane_depth(normal_cam, offset_m, rays[:, pixels])
    meets = (dz > 0) & (cos >= cfg.min_ray_cosine)
    dp = depth_flat[pixels]
    behind = meets & (dp > dz * (1.0 + cfg.rim_behind_rel_tol))
    on = meets & (np.abs(dp - dz) <= cfg.rim_behind_rel_tol * dz)
    return bool(behind.sum() <= max(cfg.max_rim_behind_px, cfg.max_rim_behind_fraction * (on.sum() + behind.sum())))


def propose_fills(depth: np.ndarray, rgb: np.ndarray, rays: np.ndarray, views: list[NeighbourView],
                  cfg: PlanarFillConfig, *, min_depth_m: float, max_depth_m: float,
                  up_cam: np.ndarray | None = None, axes_cam: np.ndarray | None = None,
                  seed: int = 0, labels: np.ndarray | None = None) -> tuple[list[Fill], dict]:
    """Planes of the uniform-colour regions of one keyframe, filled where its stereo depth (h, w)
    (metres, 0 = none) has holes and checked against the neighbour views (photometric, free space).

    rgb: (h, w, 3) uint8 reference image; rays: (3, h*w) its camera rays (z = 1); up_cam: world up in the
    camera frame (None = unknown: planes of any orientation); axes_cam: dominant directions to snap to;
    labels: segment_uniform_regions's labels when already computed. Returns (fills, stats)."""
    h, w = depth.shape
    stats = {"regions": 0, "planes": 0, "accepted": 0}
    fills: list[Fill] = []
    if not cfg.enabled:
        return fills, stats
    if labels is None:
        labels, _ = segment_uniform_regions(rgb, cfg)
    n_regions = int(labels.max())
    stats["regions"] = n_regions
    if n_regions == 0:
        return fills, stats
    rng = np.random.default_rng(seed)
    rgb_f = rgb.astype(np.float32).reshape(-1, 3)
    valid = depth > 0
    ring = 2 * cfg.support_ring_px + 1
    kernel = np.ones((ring, ring), np.uint8)
    ys, xs = np.mgrid[0:h, 0:w]
    pix_all = np.stack([xs.ravel() + 0.5, ys.ravel() + 0.5], 1)
    X_all = (rays * depth.reshape(1, -1)).T
    hole = ~valid.reshape(-1)
    for region in range(1, n_regions + 1):
        in_region = labels == region
        rows, cols = np.nonzero(in_region)
        r0, r1 = max(0, rows.min() - cfg.support_ring_px), min(h, rows.max() + cfg.support_ring_px + 1)
        c0, c1 = max(0, cols.min() - cfg.support_ring_px), min(w, cols.max() + cfg.support_ring_px + 1)
        sub = in_region[r0:r1, c0:c1]
        support = cv2.dilate(sub.astype(np.uint8), kernel).astype(bool) & valid[r0:r1, c0:c1]
        if support.sum() < cfg.min_inliers:
            continue
        sy, sx = np.nonzero(support)
        flat = (sy + r0) * w + (sx + c0)
        planes = ransac_planes(X_all[flat], pix_all[flat], sub[sy, sx], cfg, rng, up_cam, axes_cam)
        stats["planes"] += len(planes)
        if not planes:
            continue
        # the region's holes, and its stereo pixels that lie on a plane (they take the plane's depth)
        region_flat = np.flatnonzero(in_region.reshape(-1))
        if not hole[region_flat].any():
            continue
        region_rays = rays[:, region_flat]
        stereo = depth.reshape(-1)[region_flat]
        cand = np.full((len(planes), len(region_flat)), np.inf)
        for k, pl in enumerate(planes):
            dk, cos = plane_depth(pl.normal_cam, pl.offset_m, region_rays)
            hull = _hull_mask(pl.inlier_pix, h, w, cfg.hull_margin_px).reshape(-1)[region_flat]
            on_plane = (stereo <= 0) | (np.abs(stereo - dk) <= cfg.inlier_rel_tol * dk)
            ok = hull & on_plane & (dk >= min_depth_m) & (dk <= max_depth_m) & (cos >= cfg.min_ray_cosine)
            cand[k, ok] = dk[ok]
        # several planes in one region: the nearest is the visible one (concave room edges)
        choice = np.argmin(cand, 0)
        chosen = cand[choice, np.arange(len(region_flat))]
        for k in range(len(planes)):
            sel = (choice == k) & np.isfinite(chosen)
            if not sel.any():
                continue
            px, dz = region_flat[sel], chosen[sel]
            accepted, keep, _ = check_fill((rays[:, px] * dz).T, rgb_f[px], views, h, w, cfg)
            if accepted and keep.any():
                stats["accepted"] += 1
                fills.append(Fill(px[keep], dz[keep].astype(np.float32), planes[k].normal_cam, planes[k].offset_m,
                                  region))
    return fills, stats


def _crop(x0: int, y0: int, bw: int, bh: int, pad: int, h: int, w: int) -> tuple[slice, slice]:
    return slice(max(0, y0 - pad), min(h, y0 + bh + pad)), slice(max(0, x0 - pad), min(w, x0 + bw + pad))


def propagate_fills(depth: np.ndarray, labels: np.ndarray, fills: list[Fill], rgb: np.ndarray, rays: np.ndarray,
                    views: list[NeighbourView], cfg: PlanarFillConfig, *, min_depth_m: float, max_depth_m: float,
                    up_cam: np.ndarray | None, axes_cam: np.ndarray | None = None) -> tuple[list[Fill], dict]:
    """Planes for the holes that propose_fills left in uniform regions without a textured rim of their
    own: ceilings and floors, whose edges with the walls are horizontal image lines that stereo from
    sideways motion cannot match, or a wall next to a filled wall. The edge a hole shares with a filled
    neighbouring plane is where the two planes meet, so the rays of the edge pixels, cut with the
    neighbour's plane, give points of the hole's plane. Hypotheses: horizontal planes, vertical planes
    along the dominant directions and perpendicular to the neighbours' normals; a hypothesis (nearly)
    parallel to a neighbour's plane gets no support from it (that would merely extend the neighbour);
    the offset is the 1D mode of the supporting points.
    Accepted planes pass check_fill like the others. Runs cfg.propagation_rounds rounds (a floor found
    from a wall can in turn support the next wall). Returns (new fills, stats)."""
    h, w = depth.shape
    stats = {"propagated": 0}
    new: list[Fill] = []
    if up_cam is None or not fills or cfg.propagation_rounds <= 0:
        return new, stats
    ring = cfg.support_ring_px
    k1 = np.ones((2 * ring + 1, 2 * ring + 1), np.uint8)
    k2 = np.ones((4 * ring + 1, 4 * ring + 1), np.uint8)
    min_area = max(1.0, cfg.min_region_fraction * h * w)
    rgb_f = rgb.astype(np.float32).reshape(-1, 3)
    sparse = depth.reshape(-1) > 0
    region_of = labels.reshape(-1)
    cos30 = math.cos(math.radians(30.0))
    base_normals = [up_cam] + ([a for a in axes_cam[1:]] if axes_cam is not None else [])
    for _round in range(cfg.propagation_rounds):
        all_fills = fills + new
        fid = np.full(h * w, -1, np.int32)
        for i, f in enumerate(all_fills):
            fid[f.pixels] = i
        holes = (region_of > 0) & ~sparse & (fid < 0)
        current = depth.reshape(-1).astype(np.float64).copy()
        for f in all_fills:
            current[f.pixels] = f.depth_m
        current_hw = current.reshape(h, w)
        n, comp, cstats, _ = cv2.connectedComponentsWithStats(holes.reshape(h, w).astype(np.uint8), connectivity=4)
        fid_hw = fid.reshape(h, w)
        added = 0
        for c in range(1, n):
            if cstats[c, cv2.CC_STAT_AREA] < min_area:
                continue
            rs, cs = _crop(*cstats[c, :4], 4 * ring + 2, h, w)
            hole = comp[rs, cs] == c
            near = cv2.dilate(hole.astype(np.uint8), k2).astype(bool)
            fid_c = fid_hw[rs, cs]
            ids, counts = np.unique(fid_c[near & (fid_c >= 0)], return_counts=True)
            rows0, cols0 = rs.start, cs.start
            hole_region = int(labels[rows0:, cols0:][hole.nonzero()[0][0], hole.nonzero()[1][0]])
            pts, src = [], [np.zeros(0, int)]
            for k, cnt in zip(ids, counts):
                f = all_fills[int(k)]
                if cnt < 5 or f.region == hole_region:
                    continue  # inside one region there is no edge where two planes meet
                # pixels near both the hole and the neighbour: the edge between them and a rim on each
                # side, centred on where the two planes meet
                adj = cv2.dilate(hole.astype(np.uint8), k1).astype(bool) & \
                    cv2.dilate((fid_c == k).astype(np.uint8), k1).astype(bool)
                yy, xx = np.nonzero(adj)
                flat = (yy + rows0) * w + (xx + cols0)
                dk, cos = plane_depth(f.normal_cam, f.offset_m, rays[:, flat])
                ok = (dk >= min_depth_m) & (dk <= max_depth_m) & (cos >= cfg.min_ray_cosine)
                pts.append((rays[:, flat[ok]] * dk[ok]).T)
                src.append(np.full(int(ok.sum()), int(k)))
            if not pts:
                continue
            P = np.concatenate(pts)
            src_all = np.concatenate(src)
            if len(P) < cfg.min_propagated_inliers:
                continue
            # hypotheses: horizontal, dominant vertical directions, perpendiculars of vertical neighbours
            hyp = list(base_normals)
            for k in np.unique(src_all[src_all >= 0]):
                nk = all_fills[int(k)].normal_cam
                perp = np.cross(up_cam, nk)
                if np.linalg.norm(perp) > 0.5:  # nk is (nearly) vertical-wall-like
                    hyp.append(perp / np.linalg.norm(perp))
            uniq = []
            for nh in hyp:
                if all(abs(nh @ u) < math.cos(math.radians(5.0)) for u in uniq):
                    uniq.append(nh)
            tol_all = _tolerance_m(P, cfg)
            results = []
            for nh in uniq:
                usable = np.zeros(len(src_all), bool)
                for k in np.unique(src_all[src_all >= 0]):
                    if abs(nh @ all_fills[int(k)].normal_cam) < cos30:
                        usable |= src_all == k
                if usable.sum() < cfg.min_propagated_inliers:
                    continue
                Pu, tu = P[usable], tol_all[usable]
                d = _best_offset(-(Pu @ nh), tu)
                d = float(np.median(-(Pu[np.abs(Pu @ nh + d) <= tu] @ nh)))
                inl = np.abs(Pu @ nh + d) <= tu
                if inl.sum() < cfg.min_propagated_inlier_fraction * len(Pu):
                    continue  # the shared edge is no straight line on this plane (an occlusion contour)
                results.append((int(inl.sum()), nh, d, Pu[inl]))
            if not results:
                continue
            results.sort(key=lambda r: -r[0])
            n_in, nh, d, P_in = results[0]
            if n_in < cfg.min_propagated_inliers:
                continue
            if any(abs(r[1] @ nh) < cos30 and r[0] >= cfg.ambiguity_ratio * n_in for r in results[1:]):
                continue
            # the supporting points must span the edge, not sit in one spot
            span = np.linalg.norm(P_in.max(0) - P_in.min(0))
            if span < cfg.min_propagated_span_rel * float(np.median(P_in[:, 2])):
                continue
            # a room surface has nothing behind it: the depths in and around the hole's bounding box (stereo
            # and fills) must not lie behind the hypothesised plane (they may lie in front: furniture)
            px = np.flatnonzero(current_hw[rs, cs].reshape(-1) > 0)
            px = (px // (cs.stop - cs.start) + rows0) * w + (px % (cs.stop - cs.start) + cols0)
            if not _hides_little(nh, d, px, current, rays, cfg):
                continue
            yy, xx = np.nonzero(hole)
            px = (yy + rows0) * w + (xx + cols0)
            dz, cos = plane_depth(nh, d, rays[:, px])
            ok = (dz >= min_depth_m) & (dz <= max_depth_m) & (cos >= cfg.min_ray_cosine)
            if ok.sum() < min_area:
                continue
            px, dz = px[ok], dz[ok]
            accepted, keep, _ = check_fill((rays[:, px] * dz).T, rgb_f[px], views, h, w, cfg)
            if accepted and keep.any():
                new.append(Fill(px[keep], dz[keep].astype(np.float32), nh.astype(np.float64), d, hole_region,
                                "propagated"))
                added += 1
        stats["propagated"] += added
        if added == 0:
            break
    return new, stats


def wall_yaw_from_normals(normals_w: np.ndarray, weights: np.ndarray, min_weight: float = 1.0) -> float | None:
    """Yaw (degrees, [0, 90)) of the dominant wall direction from world plane normals (N, 3) of vertical
    planes weighted by their filled pixels (walls meet at right angles: angles fold modulo 90 degrees);
    None when the normals within 10 degrees of horizontal weigh less than min_weight."""
    if len(normals_w) == 0:
        return None
    n = np.asarray(normals_w, float)
    wts = np.asarray(weights, float)
    vertical = np.abs(n[:, 2]) < math.sin(math.radians(10.0))
    if wts[vertical].sum() < min_weight:
        return None
    ang = np.degrees(np.arctan2(n[vertical, 1], n[vertical, 0])) % 90.0
    wv = wts[vertical]
    hist = np.bincount(np.floor(ang).astype(int) % 90, weights=wv, minlength=90)
    kernel = np.exp(-0.5 * (np.arange(-4, 5) / 1.5) ** 2)
    smooth = np.array([np.dot(kernel, np.take(hist, np.arange(i - 4, i + 5), mode="wrap")) for i in range(90)])
    peak = int(np.argmax(smooth)) + 0.5
    diff = (ang - peak + 45.0) % 90.0 - 45.0
    near = np.abs(diff) < 5.0
    return float((peak + np.average(diff[near], weights=wv[near])) % 90.0) if near.any() else peak


def snap_fill(fill: Fill, rays: np.ndarray, axes_cam: np.ndarray, cfg: PlanarFillConfig, min_depth_m: float,
              max_depth_m: float) -> Fill:
    """The fill with its plane's normal snapped onto a dominant direction (within cfg.snap_angle_deg),
    the offset refitted to its points and the depths recomputed; unchanged when no direction is near."""
    snapped = _snap_normal(fill.normal_cam, axes_cam, cfg.snap_angle_deg)
    if snapped is None or np.allclose(snapped, fill.normal_cam):
        return fill
    r = rays[:, fill.pixels]
    X = (r * fill.depth_m).T
    d = float(np.median(-(X @ snapped)))
    dz, cos = plane_depth(snapped, d, r)
    ok = (dz >= min_depth_m) & (dz <= max_depth_m) & (cos >= cfg.min_ray_cosine)
    return Fill(fill.pixels[ok], dz[ok].astype(np.float32), snapped, d, fill.region, fill.source)


def apply_fills(depth: np.ndarray, fills: list[Fill], agree_rel_tol: float = 0.03) -> np.ndarray:
    """The stereo depth (h, w) with the fills' depths in its holes (the nearest where fills overlap);
    stereo pixels a fill covers take the plane's (less noisy) depth when within agree_rel_tol of it."""
    out = depth.astype(np.float32).copy().reshape(-1)
    filled = np.full(out.shape, np.inf, np.float32)
    for f in fills:
        np.minimum.at(filled, f.pixels, f.depth_m)
    has = np.isfinite(filled)
    take = has & ((out <= 0) | (np.abs(out - filled) <= agree_rel_tol * np.where(has, filled, 1.0)))
    out[take] = filled[take]
    return out.reshape(depth.shape)


def cross_check_fills(fills: list[Fill], rays: np.ndarray, views: list[NeighbourView], height: int, width: int,
                      cfg: PlanarFillConfig) -> list[Fill]:
    """Keep the fills of one keyframe that hide little of what the neighbours' filled depth maps (the
    views' `depth`) show: a fill in front of a neighbour's surface by more than the free-space tolerance,
    for more than max_cross_fraction of the neighbour depths it meets, is dropped."""
    kept = []
    for f in fills:
        X = (rays[:, f.pixels] * f.depth_m).T
        n_met = n_behind = 0
        for view in views:
            u, v, z, inside = _project(X, view, height, width)
            if not inside.any():
                continue
            met, behind = _hidden_measurements(u[inside], v[inside], z[inside], view, height, width, cfg)
            n_met += int(met.sum())
            n_behind += int(behind.sum())
        if n_met < cfg.min_free_space_met or n_behind <= cfg.max_cross_fraction * n_met:
            kept.append(f)
    return kept
