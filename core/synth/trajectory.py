"""A handheld, phone-like camera path through a synthetic room (pure numpy).

The walker moves on a smooth curve (centripetal Catmull-Rom spline) through random
waypoints in the free floor space, at an eye height of 1.2-1.7 m, looking around at
points on the walls and furniture with smoothly interpolated yaw and pitch, a small
roll and a little hand shake. The free space keeps ``CAMERA_CLEARANCE_WALL_M`` from
walls and ``CAMERA_CLEARANCE_OBJECT_M`` from every furniture / clutter footprint,
so the camera is never inside (or touching) an object.

Poses are 4x4 camera-to-world, OpenCV camera axes (x right, y down, z forward),
in the layout's world (z up, metres).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy import ndimage
from scipy.interpolate import PchipInterpolator

from .geometry import point_segment_distances, points_in_polygon, polygon_edges

CLEARANCE_WALL_M = 0.5
CLEARANCE_OBJECT_M = 0.35
EYE_HEIGHT_RANGE_M = (1.2, 1.7)
PITCH_RANGE_DEG = (-40.0, 12.0)
MAX_ROLL_DEG = 3.0
KEY_FRAMES = 15
MAX_KEY_TURN_DEG = 45.0


@dataclass
class FreeSpaceGrid:
    """Where the camera may stand, on a floor grid in the room frame.

    origin:  (2,) room-frame position of cell (0, 0)'s centre, metres.
    cell_m:  cell size, metres.
    free:    (rows, cols) bool, rows along y, cols along x.
    """

    origin: np.ndarray
    cell_m: float
    free: np.ndarray

    def cells_of(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ij = np.rint((np.asarray(xy) - self.origin) / self.cell_m).astype(np.int64)
        return ij[..., 1], ij[..., 0]

    def is_free(self, xy: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
        mask = self.free if mask is None else mask
        r, c = self.cells_of(xy)
        ok = (r >= 0) & (r < mask.shape[0]) & (c >= 0) & (c < mask.shape[1])
        out = np.zeros(r.shape, dtype=bool)
        out[ok] = mask[r[ok], c[ok]]
        return out

    def largest_component(self) -> np.ndarray:
        labels, n = ndimage.label(self.free)
        if n == 0:
            return np.zeros_like(self.free)
        counts = np.bincount(labels.ravel())
        counts[0] = 0
        return labels == int(np.argmax(counts))

    def largest_component_area(self) -> float:
        return float(self.largest_component().sum()) * self.cell_m ** 2

    def cell_centres(self, mask: np.ndarray) -> np.ndarray:
        r, c = np.nonzero(mask)
        return self.origin + np.stack([c, r], axis=1) * self.cell_m


def free_space_grid(footprint: np.ndarray, obstacles: list[np.ndarray], clearance_wall: float = CLEARANCE_WALL_M,
                    clearance_object: float = CLEARANCE_OBJECT_M, cell_m: float = 0.05) -> FreeSpaceGrid:
    """Cells whose centre is more than the clearances (plus one cell) from walls and obstacles."""
    lo = footprint.min(axis=0) - cell_m
    hi = footprint.max(axis=0) + cell_m
    cols = int(np.ceil((hi[0] - lo[0]) / cell_m)) + 1
    rows = int(np.ceil((hi[1] - lo[1]) / cell_m)) + 1
    shift = 4
    to_px = lambda p: np.rint((np.asarray(p) - lo) / cell_m * (1 << shift)).astype(np.int32)
    inside = np.zeros((rows, cols), np.uint8)
    cv2.fillPoly(inside, [to_px(footprint)], 1, lineType=cv2.LINE_8, shift=shift)
    blocked = np.zeros((rows, cols), np.uint8)
    for poly in obstacles:
        cv2.fillPoly(blocked, [to_px(poly)], 1, lineType=cv2.LINE_8, shift=shift)
    dist_wall = ndimage.distance_transform_edt(inside) * cell_m
    dist_obj = ndimage.distance_transform_edt(blocked == 0) * cell_m if blocked.any() else np.full(inside.shape, 1e9)
    free = (inside > 0) & (dist_wall > clearance_wall + cell_m) & (dist_obj > clearance_object + cell_m)
    return FreeSpaceGrid(lo, cell_m, free)


def _segment_free(grid: FreeSpaceGrid, mask: np.ndarray, p: np.ndarray, q: np.ndarray) -> bool:
    n = max(2, int(np.ceil(np.linalg.norm(q - p) / (grid.cell_m * 0.5))) + 1)
    t = np.linspace(0, 1, n)[:, None]
    return bool(grid.is_free(p + t * (q - p), mask).all())


def catmull_rom(points: np.ndarray, samples_per_segment: int = 24, alpha: float = 0.5) -> np.ndarray:
    """Centripetal Catmull-Rom curve through (K, D) points (K >= 2), (M, D) samples incl. both ends."""
    P = np.concatenate([2 * points[:1] - points[1:2], points, 2 * points[-1:] - points[-2:-1]], axis=0)
    out = []
    for i in range(1, len(P) - 2):
        p0, p1, p2, p3 = P[i - 1], P[i], P[i + 1], P[i + 2]
        t0 = 0.0
        t1 = t0 + max(np.linalg.norm(p1 - p0), 1e-9) ** alpha
        t2 = t1 + max(np.linalg.norm(p2 - p1), 1e-9) ** alpha
        t3 = t2 + max(np.linalg.norm(p3 - p2), 1e-9) ** alpha
        t = np.linspace(t1, t2, samples_per_segment, endpoint=False)[:, None]
        a1 = (t1 - t) / (t1 - t0) * p0 + (t - t0) / (t1 - t0) * p1
        a2 = (t2 - t) / (t2 - t1) * p1 + (t - t1) / (t2 - t1) * p2
        a3 = (t3 - t) / (t3 - t2) * p2 + (t - t2) / (t3 - t2) * p3
        b1 = (t2 - t) / (t2 - t0) * a1 + (t - t0) / (t2 - t0) * a2
        b2 = (t3 - t) / (t3 - t1) * a2 + (t - t1) / (t3 - t1) * a3
        out.append((t2 - t) / (t2 - t1) * b1 + (t - t1) / (t2 - t1) * b2)
    out.append(points[-1:])
    return np.concatenate(out, axis=0)


def _smooth_noise(rng: np.random.Generator, n: int, period_frames: tuple[float, float], amplitude: float) -> np.ndarray:
    """(n,) smooth random signal: a sum of three sinusoids, peak roughly ``amplitude``."""
    t = np.arange(n, dtype=np.float64)
    out = np.zeros(n)
    for _ in range(3):
        period = rng.uniform(*period_frames)
        out += np.sin(2 * np.pi * t / period + rng.uniform(0, 2 * np.pi)) * rng.uniform(0.5, 1.0)
    return out * amplitude / 2.0


def camera_from_angles(position: np.ndarray, yaw: np.ndarray, pitch: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """(N, 4, 4) camera-to-world, OpenCV axes, from yaw (about z, from +x), pitch (up positive), roll (radians)."""
    cp, sp = np.cos(pitch), np.sin(pitch)
    fwd = np.stack([cp * np.cos(yaw), cp * np.sin(yaw), sp], axis=-1)
    right = np.stack([np.sin(yaw), -np.cos(yaw), np.zeros_like(yaw)], axis=-1)  # fwd x up, normalised
    down = np.cross(fwd, right)
    cr, sr = np.cos(roll)[:, None], np.sin(roll)[:, None]
    x = cr * right + sr * down
    y = -sr * right + cr * down
    T = np.tile(np.eye(4), (len(position), 1, 1))
    T[:, :3, 0], T[:, :3, 1], T[:, :3, 2] = x, y, fwd
    T[:, :3, 3] = position
    return T


def _walkable(layout) -> tuple[FreeSpaceGrid, np.ndarray, np.ndarray]:
    """(free-space grid, its largest connected part as a mask, that part's cell centres (M, 2)) of the
    layout's floor, room frame; ValueError when nowhere is free."""
    grid = free_space_grid(layout.footprint, [o.polygon for o in layout.obstacles])
    mask = grid.largest_component()
    cells = grid.cell_centres(mask)
    if len(cells) == 0:
        raise ValueError("the room has no free floor space for the camera")
    return grid, mask, cells


def generate_trajectory(layout, n_frames: int, seed: int, step_m: float | None = None) -> np.ndarray:
    """(n_frames, 4, 4) camera-to-world poses (world frame of ``layout``), deterministic by ``seed``.

    ``step_m``: mean distance walked per frame (default: random 4-7 cm, a handheld scan
    subsampled to roughly one frame per keyframe step).
    """
    if n_frames < 1:
        raise ValueError("n_frames must be >= 1")
    rng = np.random.default_rng([int(seed), 0x51A7, 2])
    grid, mask, cells = _walkable(layout)
    step = rng.uniform(0.04, 0.07) if step_m is None else float(step_m)
    target_len = max(0.3, step * max(n_frames - 1, 1))
    # waypoints: a random walk that prefers unexplored space
    way = [cells[rng.integers(len(cells))]]
    walked = 0.0
    for _ in range(200):
        if walked >= target_len:
            break
        cand = cells[rng.integers(len(cells), size=96)]
        d = np.linalg.norm(cand - way[-1], axis=1)
        best, best_score = None, -np.inf
        for lo_d, hi_d in ((0.8, 2.5), (0.3, 0.8)):
            ok = np.nonzero((d >= lo_d) & (d <= hi_d))[0]
            for i in ok:
                if not _segment_free(grid, mask, way[-1], cand[i]):
                    continue
                explore = np.min(np.linalg.norm(np.array(way) - cand[i], axis=1))
                score = explore + rng.uniform(0, 0.5)
                if score > best_score:
                    best, best_score = cand[i], score
            if best is not None:
                break
        if best is None:
            break
        walked += float(np.linalg.norm(best - way[-1]))
        way.append(best)
    way = np.array(way)
    if len(way) == 1:  # a tiny free area: sway on the spot
        way = np.array([way[0], way[0] + np.array([0.01, 0.0])])
    # a smooth curve that stays in free space: split segments whose curve leaves it
    for _ in range(12):
        curve = catmull_rom(way)
        seg_of = np.minimum(np.arange(len(curve)) // 24, len(way) - 2)
        bad = np.unique(seg_of[~grid.is_free(curve, mask)])
        if len(bad) == 0:
            break
        for k in bad[::-1]:
            way = np.insert(way, k + 1, 0.5 * (way[k] + way[k + 1]), axis=0)
    else:
        curve = way  # the straight polyline is free by construction
    seglen = np.linalg.norm(np.diff(curve, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seglen)])
    total = arc[-1]
    use_len = min(total, target_len)
    speed = 1.0 + 0.3 * _smooth_noise(rng, n_frames, (20, 60), 1.0)
    s = np.concatenate([[0.0], np.cumsum(np.clip(speed, 0.3, None)[:-1])])
    s = s / max(s[-1], 1e-12) * use_len if n_frames > 1 else np.zeros(1)
    xy = np.stack([np.interp(s, arc, curve[:, 0]), np.interp(s, arc, curve[:, 1])], axis=1)
    # eye height
    h0 = rng.uniform(1.3, 1.6)
    z = np.clip(h0 + _smooth_noise(rng, n_frames, (40, 120), 0.12), *EYE_HEIGHT_RANGE_M)
    # where the camera looks: a look-at key every KEY_FRAMES frames (a point on a wall, or in front
    # of it where furniture stands), the yaw turning at most MAX_KEY_TURN_DEG between keys
    keys = np.unique(np.concatenate([np.arange(0, n_frames, KEY_FRAMES), [n_frames - 1]]))
    yaws, pitches = [], []
    prev_yaw, prev_k = None, 0
    for k in keys:
        max_turn = np.radians(min(MAX_KEY_TURN_DEG, MAX_KEY_TURN_DEG / KEY_FRAMES * max(k - prev_k, 1)))
        prev_k = k
        eye = np.array([xy[k, 0], xy[k, 1], z[k]])
        best = None  # (score, yaw, turn, pitch): prefer far targets within the allowed turn
        for _try in range(40):
            wall = layout.walls[rng.integers(len(layout.walls))]
            p = wall.point(rng.uniform(0.2, wall.length - 0.2), rng.uniform(0.2, min(1.8, layout.height - 0.3)))
            p = p + wall.normal * rng.uniform(0.0, 1.0)
            v = p[:2] - eye[:2]
            dist = float(np.linalg.norm(v))
            if dist < 0.8:
                continue
            yaw = np.arctan2(v[1], v[0])
            turn = 0.0 if prev_yaw is None else (yaw - prev_yaw + np.pi) % (2 * np.pi) - np.pi
            score = min(dist, 4.0) + rng.uniform(0.0, 1.5) - 10.0 * max(0.0, abs(turn) - max_turn)
            if best is None or score > best[0]:
                best = (score, yaw, turn, np.arctan2(p[2] - eye[2], dist))
        if best is None:  # no wall point far enough: keep turning slowly
            yaw_k = 0.0 if prev_yaw is None else prev_yaw + np.radians(20)
            pitch_k = -0.3
        else:
            _, yaw, turn, pitch_k = best
            turn = float(np.clip(turn, -max_turn, max_turn))
            yaw_k = yaw if prev_yaw is None else prev_yaw + turn
        prev_yaw = yaw_k
        yaws.append(yaw_k)
        pitches.append(float(np.clip(pitch_k, *np.radians(PITCH_RANGE_DEG))))
    if len(keys) >= 2:
        frame_idx = np.arange(n_frames)
        yaw_s = PchipInterpolator(keys, np.array(yaws))(frame_idx)
        pitch_s = PchipInterpolator(keys, np.array(pitches))(frame_idx)
    else:
        yaw_s = np.full(n_frames, yaws[0])
        pitch_s = np.full(n_frames, pitches[0])
    # a slow look-around sway plus hand shake
    yaw_s = yaw_s + _smooth_noise(rng, n_frames, (30, 90), np.radians(12)) + _smooth_noise(rng, n_frames, (3, 8), np.radians(0.4))
    pitch_s = np.clip(pitch_s + _smooth_noise(rng, n_frames, (30, 90), np.radians(6))
                      + _smooth_noise(rng, n_frames, (3, 8), np.radians(0.3)), *np.radians(PITCH_RANGE_DEG))
    roll = np.clip(_smooth_noise(rng, n_frames, (25, 80), np.radians(MAX_ROLL_DEG) * 0.8), -np.radians(MAX_ROLL_DEG),
                   np.radians(MAX_ROLL_DEG))
    shake = np.stack([_smooth_noise(rng, n_frames, (3, 9), 0.003) for _ in range(3)], axis=1)
    pos_room = np.concatenate([xy, z[:, None]], axis=1) + shake
    T_room = camera_from_angles(pos_room, yaw_s, pitch_s, roll)
    return np.einsum("ij,njk->nik", layout.world_from_room, T_room)


def camera_clearances(layout, poses_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per pose: (distance to the nearest wall, distance to the nearest obstacle footprint), metres,
    measured exactly on the room-frame polygons (negative = inside an obstacle)."""
    room_from_world = np.linalg.inv(layout.world_from_room)
    xy = (np.einsum("ij,nj->ni", room_from_world, poses_world[:, :, 3]))[:, :2]
    wall_d = point_segment_distances(xy, polygon_edges(layout.footprint)).min(axis=1)
    wall_d = np.where(points_in_polygon(xy, polygon_edges(layout.footprint)), wall_d, -wall_d)
    obj_d = np.full(len(xy), np.inf)
    for o in layout.obstacles:
        e = polygon_edges(o.polygon)
        d = point_segment_distances(xy, e).min(axis=1)
        d = np.where(points_in_polygon(xy, e), -d, d)
        obj_d = np.minimum(obj_d, d)
    return wall_d, obj_d


def generate_photo_trajectory(layout, n_photos: int, seed: int) -> np.ndarray:
    """(n_photos, 4, 4) camera-to-world poses of a handheld set of still photos, deterministic by ``seed``.

    The photographer walks from spot to spot (0.8-2.0 m apart, preferring unexplored floor) and at
    each spot takes 4-9 photos turning there, 25-50 degrees apart, fanning out about the direction to
    the room's centre, now and then tilting up to the ceiling or down to the floor; between spots
    0-3 photos are taken on the way. On a spot the phone turns about a pivot 0-0.35 m behind it (0:
    turned about the lens; 0.35 m: the whole body turns with the phone held out), so the baseline
    between its photos is a few millimetres to a few decimetres; the lens keeps the free space's
    clearance from walls and furniture. A hand jitter of about 3 mm, eye height 1.3-1.6 m, small roll;
    OpenCV camera axes, world frame of ``layout``.
    """
    if n_photos < 1:
        raise ValueError("n_photos must be >= 1")
    rng = np.random.default_rng([int(seed), 0x51A7, 6])
    grid, mask, cells = _walkable(layout)
    centre = cells.mean(axis=0)
    pos: list[list[float]] = []
    yaw: list[float] = []
    pitch: list[float] = []

    def shoot(xy: np.ndarray, eye: float, heading: float, tilt: float) -> None:
        if len(pos) < n_photos:
            pos.append([float(xy[0]), float(xy[1]), eye])
            yaw.append(heading + rng.normal(0.0, np.radians(2.0)))
            pitch.append(tilt)

    def towards_centre(xy: np.ndarray) -> float:
        v = centre - xy
        return float(np.arctan2(v[1], v[0])) if np.linalg.norm(v) > 0.3 else float(rng.uniform(-np.pi, np.pi))

    spot = cells[rng.integers(len(cells))]
    visited = [spot]
    eye = rng.uniform(1.3, 1.6)
    while len(pos) < n_photos:
        count = int(rng.integers(4, 10))
        turn = min(np.radians(rng.uniform(25.0, 50.0)), np.radians(200.0) / max(count - 1, 1))
        turn *= rng.choice([-1.0, 1.0])
        pivot_m = float(rng.choice([rng.uniform(0.0, 0.03), rng.uniform(0.1, 0.35)]))
        tilt_at = int(rng.integers(count)) if rng.uniform() < 0.5 else -1  # a tilt up and down at one heading
        heading = towards_centre(spot) - turn * (count - 1) / 2 + rng.uniform(-0.3, 0.3)
        for k in range(count):
            xy = spot + pivot_m * np.array([np.cos(heading), np.sin(heading)])
            xy = xy if grid.is_free(xy[None], mask)[0] else spot  # the lens stays clear
            tilts = [rng.uniform(-12.0, 5.0)]
            if k == tilt_at:
                tilts += [rng.uniform(25.0, 35.0), rng.uniform(-40.0, -30.0)]
            for t in tilts:
                shoot(xy, eye, heading, np.radians(t))
            heading += turn * rng.uniform(0.8, 1.2)
        # walk on to the next spot: far from the spots so far, a free straight path; photos on the way
        d = np.linalg.norm(cells - spot, axis=1)
        cand = np.nonzero((d >= 0.8) & (d <= 2.0))[0]
        cand = [c for c in rng.permutation(cand)[:64] if _segment_free(grid, mask, spot, cells[c])]
        if not cand:
            cand = [int(rng.integers(len(cells)))]
        explore = [np.min(np.linalg.norm(np.array(visited) - cells[c], axis=1)) + rng.uniform(0, 0.5) for c in cand]
        nxt = cells[cand[int(np.argmax(explore))]]
        for f in np.sort(rng.uniform(0.2, 0.8, int(rng.integers(0, 4)))):
            xy = spot + f * (nxt - spot)
            if grid.is_free(xy[None], mask)[0]:
                shoot(xy, eye, towards_centre(xy) + rng.uniform(-0.5, 0.5), np.radians(rng.uniform(-12.0, 5.0)))
        spot = nxt
        visited.append(spot)
        eye = float(np.clip(eye + rng.normal(0.0, 0.03), 1.3, 1.6))
    pos_arr = np.asarray(pos) + rng.normal(0.0, 0.003, (n_photos, 3))
    roll = np.radians(rng.uniform(-MAX_ROLL_DEG, MAX_ROLL_DEG, n_photos))
    T_room = camera_from_angles(pos_arr, np.asarray(yaw), np.asarray(pitch), roll)
    return np.einsum("ij,njk->nik", layout.world_from_room, T_room)
