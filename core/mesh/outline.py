"""Concave boundary (with holes) of a plane's support points, in plane coordinates.

The support points (about one per voxel) are drawn into an occupancy raster finer than the voxel
spacing, each point covering its voxel's footprint; a morphological close bridges missing voxels;
the parts of the plane that other surfaces hid from the cameras are added (``HiddenCues``); the
largest connected part is the main outline and the other parts of at least
``min_part_area_m2`` are kept beside it (a floor seen on both sides of a bed); holes smaller than
a threshold are filled, and ``cv2.findContours`` with a two-level hierarchy gives each part's
outer ring and holes.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.spatial import cKDTree

from .polygon import oriented

#: raster cells per support spacing (odd, so that one point's footprint is a centred square)
_CELLS_PER_SPACING = 3
#: the raster never gets larger than this many cells on a side (the cell grows instead)
_MAX_RASTER_PX = 4096
#: a cell is hidden when it lies in the shadow of at least this share of the cameras
_SHADOW_SHARE = 0.5
#: gaps between one camera's shadow points up to this many footprints wide are closed (a shadow is
#: larger than the points that cast it)
_SHADOW_CLOSE_FOOTPRINTS = 2.5


@dataclass
class RasterOutline:
    """outer: (K, 2) CCW ring of boundary-cell centres, metres; holes: CW rings, metres.
    cell_m: raster cell size; the region's true edge lies half a cell beyond these rings.
    mask: (H, W) uint8 region raster (row = v, column = u); origin_m: plane coords of cell (0, 0)'s
    corner; area_m2: area of the region raster; dropped_area_m2: area of the parts too small to keep.
    parts: the other connected parts kept (each an outline of its own on the same raster grid,
    largest first; empty for a connected support)."""

    outer: np.ndarray
    holes: list[np.ndarray]
    cell_m: float
    mask: np.ndarray
    origin_m: np.ndarray
    area_m2: float
    dropped_area_m2: float = 0.0
    parts: list["RasterOutline"] = field(default_factory=list)


def estimate_spacing(points_2d: np.ndarray, sample: int = 20000, seed: int = 0) -> float:
    """Typical distance between neighbouring support points, metres (clamped to 5 mm .. 25 cm)."""
    p = np.asarray(points_2d, float)
    if len(p) < 2:
        return 0.04
    if len(p) > sample:
        p = p[np.random.default_rng(seed).choice(len(p), sample, replace=False)]
    k = min(5, len(p))
    d, _ = cKDTree(p).query(p, k=k)
    d = d[:, 1:].mean(axis=1)  # mean distance to the (up to) 4 nearest neighbours: robust to jitter
    d = d[d > 1e-6]
    if len(d) == 0:
        return 0.04
    return float(np.clip(np.median(d), 0.005, 0.25))


def _contour_to_metres(contour: np.ndarray, origin_m: np.ndarray, cell_m: float) -> np.ndarray:
    c = contour.reshape(-1, 2).astype(float)  # (x = column, y = row)
    return origin_m + (c + 0.5) * cell_m


@dataclass
class HiddenCues:
    """What tells which parts of a plane the cameras could not see, in plane metres (u, v).

    in_front: (N, 2) other surfaces' points in front of the plane, projected straight onto it; where
        they cover the plane within its support's convex hull, it was hidden (the floor under a bed,
        the wall behind a wardrobe).
    behind: (M, 2) points behind the plane, projected onto it: an opening the cameras saw through,
        never filled.
    shadows: one (K_i, 2) array per camera: where furniture in front of the plane shadows it from
        that camera (the central projection from the camera centre; empty when nothing does). A
        region in the shadow of at least ``_SHADOW_SHARE`` of the cameras is hidden (the wall under
        a desk, which the desk's top and sides cover only as lines when projected straight).
    v_range_m: (v_low, v_high), for a wall: the heights of the floor and the ceiling on its v axis.
        Shadowed cells are then filled also below and above the support of each of its columns, down
        to v_low and up to v_high, so a wall hidden behind furniture reaches the floor...
    recessed: (R, 2) ... except where a room wall's points lie in front of the plane (projected
        straight): there the plane is recessed behind that wall (a window's back) and stops.
    bridge_m: for a floor, a ceiling or a wall: gaps up to about this wide between parts of the support
        (a morphological close) are filled too, where nothing was seen behind them: one surface of the
        room, with a strip that no camera saw.
    footprint: (F, 2), for the main ceiling: points of the floors' outlines projected straight up
        onto it. The ceiling spans the room as the floor does, so it is filled over that footprint
        (also beyond its own support's convex hull: a uniform ceiling, seen at a grazing angle, has
        little support), where that joins its support and nothing was seen through it.
    """

    in_front: np.ndarray | None = None
    behind: np.ndarray | None = None
    shadows: list[np.ndarray] | None = None
    v_range_m: tuple[float, float] | None = None
    recessed: np.ndarray | None = None
    bridge_m: float = 0.0
    footprint: np.ndarray | None = None

    def any_cover(self) -> bool:
        return (self.in_front is not None and len(self.in_front) > 0) or \
            (self.shadows is not None and any(len(s) for s in self.shadows)) or self.bridge_m > 0 or \
            (self.footprint is not None and len(self.footprint) > 0)


def support_outline(points_2d: np.ndarray, spacing_m: float | None = None, close_m: float = 0.08,
                    min_hole_area_m2: float = 0.02, min_part_area_m2: float | None = None,
                    hidden: HiddenCues | None = None) -> RasterOutline | None:
    """Outline of points (N, 2) plane metres. ``spacing_m``: support spacing (estimated when None);
    ``close_m``: gaps up to about this wide are bridged; holes under ``min_hole_area_m2`` are filled;
    parts other than the largest are kept (in ``parts``) when at least ``min_part_area_m2`` large
    (None: only the largest part). ``hidden``: the cues that tell which parts of the plane were
    hidden from the cameras; those are filled (see ``HiddenCues``). None when there are fewer than
    3 points."""
    p = np.asarray(points_2d, float).reshape(-1, 2)
    p = p[np.isfinite(p).all(axis=1)]
    if len(p) < 3:
        return None
    spacing = float(spacing_m) if spacing_m else estimate_spacing(p)
    cell = spacing / _CELLS_PER_SPACING
    close_px = max(1, int(round(close_m / cell)))
    pad = close_px + 4
    lo, hi = p.min(axis=0), p.max(axis=0)
    if hidden is not None and hidden.v_range_m is not None:
        lo[1], hi[1] = min(lo[1], float(hidden.v_range_m[0])), max(hi[1], float(hidden.v_range_m[1]))
    if hidden is not None and hidden.footprint is not None and len(hidden.footprint):
        foot_ok = np.asarray(hidden.footprint, float)[np.isfinite(hidden.footprint).all(axis=1)]
        if len(foot_ok):
            lo, hi = np.minimum(lo, foot_ok.min(axis=0)), np.maximum(hi, foot_ok.max(axis=0))
    extent_px = (hi - lo) / cell + 2 * pad
    if extent_px.max() > _MAX_RASTER_PX:
        cell *= extent_px.max() / _MAX_RASTER_PX
        close_px = max(1, int(round(close_m / cell)))
        pad = close_px + 4
    origin = lo - (pad + 0.5) * cell  # the lowest point sits on a cell centre
    idx = np.floor((p - origin) / cell).astype(np.int64)
    top = np.floor((hi - origin) / cell).astype(np.int64)
    w, h = int(top[0]) + pad + 1, int(top[1]) + pad + 1
    mask = np.zeros((h, w), np.uint8)
    mask[idx[:, 1], idx[:, 0]] = 1
    foot = max(1, int(round(spacing / cell)))
    foot += 1 - foot % 2
    mask = cv2.dilate(mask, np.ones((foot, foot), np.uint8))
    k = close_px + 1 - close_px % 2
    if close_px > 1:
        mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))
    if hidden is not None and hidden.any_cover():
        mask = _fill_hidden(mask, origin, cell, foot, hidden, k if close_px > 1 else 1)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    if n < 2:
        return None
    areas = stats[1:, cv2.CC_STAT_AREA].astype(np.float64) * cell * cell
    order = 1 + np.argsort(-areas, kind="stable")
    kept = [int(order[0])]
    if min_part_area_m2 is not None:
        kept += [int(k) for k in order[1:] if areas[k - 1] >= min_part_area_m2]
    outlines = [o for o in (_part_outline(labels == k, origin, cell, min_hole_area_m2) for k in kept) if o is not None]
    if not outlines:
        return None
    main = outlines[0]
    main.dropped_area_m2 = float(areas.sum() - sum(areas[k - 1] for k in kept))
    main.parts = outlines[1:]
    return main


def _footprint_raster(points_2d: np.ndarray, shape: tuple[int, int], origin: np.ndarray, cell: float,
                      foot: int) -> np.ndarray:
    """uint8 raster of the cells points (N, 2) fall in (outside points ignored), dilated by ``foot``."""
    out = np.zeros(shape, np.uint8)
    p = np.asarray(points_2d, float).reshape(-1, 2)
    idx = np.floor((p[np.isfinite(p).all(1)] - origin) / cell).astype(np.int64)
    ok = (idx[:, 0] >= 0) & (idx[:, 1] >= 0) & (idx[:, 0] < shape[1]) & (idx[:, 1] < shape[0])
    out[idx[ok, 1], idx[ok, 0]] = 1
    return cv2.dilate(out, np.ones((foot, foot), np.uint8)) if foot > 1 else out


def _shadow_raster(shadows_2d: list[np.ndarray], shape: tuple[int, int], origin: np.ndarray, cell: float,
                   foot: int) -> np.ndarray:
    """uint8 raster of the cells in the shadow of at least ``_SHADOW_SHARE`` of the cameras (one
    (M, 2) array of shadow points per camera, an empty one for a camera nothing shadows)."""
    k = int(round(foot * _SHADOW_CLOSE_FOOTPRINTS))
    k += 1 - k % 2
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))
    count = np.zeros(shape, np.uint16)
    for points in shadows_2d:
        if len(points):
            count += cv2.morphologyEx(_footprint_raster(points, shape, origin, cell, foot), cv2.MORPH_CLOSE, kernel)
    need = max(1, int(np.ceil(_SHADOW_SHARE * len(shadows_2d))))
    return (count >= need).astype(np.uint8)


def _columns_beyond(mask: np.ndarray, row_low: int, row_high: int) -> np.ndarray:
    """uint8 raster of the cells below the lowest set cell of each column of ``mask`` down to row
    ``row_low``, and above its highest up to ``row_high`` (columns with no set cell: none)."""
    rows = np.arange(mask.shape[0])[:, None]
    has = mask.any(axis=0)
    lowest = np.argmax(mask, axis=0)
    highest = mask.shape[0] - 1 - np.argmax(mask[::-1], axis=0)
    return (has & (((rows >= row_low) & (rows < lowest)) | ((rows > highest) & (rows <= row_high)))).astype(np.uint8)


def _fill_hidden(mask: np.ndarray, origin: np.ndarray, cell: float, foot: int, cues: HiddenCues,
                 close_k: int = 1) -> np.ndarray:
    """``mask`` plus its hidden cells (``HiddenCues``): inside the convex hull of ``mask`` the cells
    that ``cues.in_front`` covers or most cameras' shadows cover; in the columns below and above
    (``cues.v_range_m``) the shadowed cells that no room wall is in front of; the gaps a close of
    ``cues.bridge_m`` fills; never near ``cues.behind``. The shadowed cells are closed with an elliptic
    ``close_k`` x ``close_k`` kernel (cells) like the support; filled cells are kept only where they
    join the support."""
    ys, xs = np.nonzero(mask)
    if len(xs) < 3:
        return mask
    hull_mask = np.zeros_like(mask)
    hull = cv2.convexHull(np.stack([xs, ys], 1).astype(np.int32))
    cv2.fillConvexPoly(hull_mask, hull, 1)
    not_seen_through = np.ones_like(mask)
    if cues.behind is not None and len(cues.behind):
        not_seen_through = 1 - _footprint_raster(cues.behind, mask.shape, origin, cell, 3 * foot)
    union = mask.copy()
    if cues.in_front is not None and len(cues.in_front):
        union |= hull_mask & _footprint_raster(cues.in_front, mask.shape, origin, cell, foot) & not_seen_through
    if cues.shadows is not None and any(len(s) for s in cues.shadows):
        shadowed = _shadow_raster(cues.shadows, mask.shape, origin, cell, foot)
        fill = hull_mask & shadowed
        if cues.v_range_m is not None:
            low, high = (int(np.floor((float(v) - origin[1]) / cell)) for v in cues.v_range_m)
            beyond = _columns_beyond(union, low, high) & shadowed
            if cues.recessed is not None and len(cues.recessed):
                beyond &= 1 - _footprint_raster(cues.recessed, mask.shape, origin, cell, 3 * foot)
            fill |= beyond
        union |= fill & not_seen_through
        if close_k > 1:  # a shadow begins a little off its occluder's edge: bridge that gap as in the support
            union = cv2.morphologyEx(union, cv2.MORPH_CLOSE,
                                     cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (close_k, close_k)))
    if cues.footprint is not None and len(cues.footprint):
        # the footprint's points lie on every other cell of the floors' rasters: closed like the support
        room = _footprint_raster(cues.footprint, mask.shape, origin, cell, foot)
        if close_k > 1:
            room = cv2.morphologyEx(room, cv2.MORPH_CLOSE,
                                    cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (close_k, close_k)))
        union |= room & not_seen_through
    if cues.bridge_m > 0:
        k = int(round(cues.bridge_m / cell))
        k += 1 - k % 2
        if k > 1:
            # zeros beyond the raster, whose padding is narrower than this kernel
            closed = cv2.morphologyEx(union, cv2.MORPH_CLOSE, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)),
                                      borderType=cv2.BORDER_CONSTANT, borderValue=0)
            union |= closed & not_seen_through
    # only the filled regions that join the support: a region hidden all round tells nothing about
    # whether the plane goes there
    n, labels = cv2.connectedComponents(union, connectivity=8)
    touching = np.zeros(n, bool)
    touching[np.unique(labels[mask > 0])] = True
    touching[0] = False
    return union & touching[labels].astype(np.uint8)


def _part_outline(part: np.ndarray, origin: np.ndarray, cell: float, min_hole_area_m2: float) -> RasterOutline | None:
    """The outline of one connected part (a boolean raster) with its holes."""
    mask = part.astype(np.uint8)
    # fill small holes: background components (4-connected) that do not touch the border
    nb, blabels, bstats, _ = cv2.connectedComponentsWithStats(1 - mask, connectivity=4)
    border = np.unique(np.concatenate([blabels[0], blabels[-1], blabels[:, 0], blabels[:, -1]]))
    small = np.flatnonzero(bstats[:, cv2.CC_STAT_AREA] * cell * cell < min_hole_area_m2)
    small = np.setdiff1d(small, border)
    if len(small):
        mask[np.isin(blabels, small)] = 1
    contours, hierarchy = cv2.findContours(mask, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return None
    hierarchy = hierarchy[0]
    tops = [i for i in range(len(contours)) if hierarchy[i][3] < 0]
    top = max(tops, key=lambda i: cv2.contourArea(contours[i]))
    outer = oriented(_contour_to_metres(contours[top], origin, cell), ccw=True)
    holes = []
    child = hierarchy[top][2]
    while child >= 0:
        ring = _contour_to_metres(contours[child], origin, cell)
        if len(ring) >= 3:
            holes.append(oriented(ring, ccw=False))
        child = hierarchy[child][0]
    return RasterOutline(outer=outer, holes=holes, cell_m=cell, mask=mask, origin_m=origin,
                         area_m2=float(mask.sum()) * cell * cell)
