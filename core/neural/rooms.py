"""Analytic training rooms: textured boxes, tables and shelves, ray-cast in numpy with exact plane ids.

Every surface is a rectangle (:class:`Quad`), one plane instance each (PlaneRCNN's definition: one
planar face of one object). A room is a box with inward-facing walls, floor and ceiling, some
walls without texture, plus furniture: cabinets, tables (top and legs), open shelves, low boxes,
wall panels (pictures, doors) and pillars, at random sizes, positions and headings. Rendering is
an exact ray cast (z-buffer over the quads), albedo textures times a per-face Lambert shade.

World: metres, z up. Cameras: OpenCV axes, poses camera-to-world. Pixel (col, row) covers
[col, col + 1) x [row, row + 1) (centre at +0.5).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass
class Quad:
    """A textured rectangle ``origin + a * u_axis + b * v_axis``, 0 <= a <= size_u, 0 <= b <= size_v
    (metres); visible from the side of ``normal = u x v``."""

    plane_id: int
    origin: np.ndarray
    u_axis: np.ndarray
    v_axis: np.ndarray
    size_u: float
    size_v: float
    texture: np.ndarray  # (H, W, 3) uint8; row = v, column = u
    shade: float = 1.0

    @property
    def normal(self) -> np.ndarray:
        n = np.cross(self.u_axis, self.v_axis)
        return n / np.linalg.norm(n)

    @property
    def offset(self) -> float:
        """``d`` of the plane ``normal . x + d = 0``, metres."""
        return float(-self.normal @ self.origin)


def noise_texture(size_u_m: float, size_v_m: float, rng: np.random.Generator, px_per_m: int = 80,
                  textureless: bool = False) -> np.ndarray:
    """Smooth multi-scale colour noise (random contrast, sometimes stripes), ``px_per_m`` texels per metre."""
    w = int(np.clip(size_u_m * px_per_m, 4, 600))
    h = int(np.clip(size_v_m * px_per_m, 4, 600))
    base = rng.uniform(50, 210, size=3)
    if textureless:
        return np.broadcast_to(base, (h, w, 3)).astype(np.uint8).copy()
    img = np.zeros((h, w, 3), np.float32)
    contrast = rng.uniform(0.3, 1.3)
    chroma = rng.uniform(0.0, 0.35)     # colour detail relative to the grey-level detail
    for cells, amp in ((3, 45.0), (12, 30.0), (48, 22.0)):
        cu = max(2, int(cells * max(size_u_m, 0.1)))
        cv = max(2, int(cells * max(size_v_m, 0.1)))
        coarse = rng.normal(0, 1, size=(cv, cu, 3)).astype(np.float32)
        coarse = coarse[..., :1] + chroma * coarse                  # mostly luminance, a little colour
        img += contrast * amp * cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC)
    if rng.random() < 0.2:  # stripes or planks
        period = rng.uniform(0.1, 0.5) * px_per_m
        axis = np.arange(w if rng.random() < 0.5 else h)
        stripe = 25.0 * np.sign(np.sin(2 * np.pi * axis / period))
        img += stripe[None, :, None] if len(axis) == w else stripe[:, None, None]
    return np.clip(img + base, 0, 255).astype(np.uint8)


def _frame(yaw_rad: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    return np.array([c, s, 0.0]), np.array([-s, c, 0.0]), np.array([0.0, 0.0, 1.0])


class RoomBuilder:
    """Collects quads with consecutive plane ids."""

    def __init__(self, rng: np.random.Generator, light_dir: np.ndarray):
        self.rng = rng
        self.quads: list[Quad] = []
        self.light = light_dir / np.linalg.norm(light_dir)
        #: footprints (centre xy, half sizes, yaw) of furniture on the floor, to keep cameras out
        self.obstacles: list[tuple[np.ndarray, np.ndarray, float]] = []

    def add(self, origin, u, v, su, sv, textureless: bool = False) -> None:
        if su < 1e-3 or sv < 1e-3:
            return
        n = np.cross(u, v)
        shade = 0.65 + 0.35 * max(0.0, float(n @ self.light)) + self.rng.uniform(-0.05, 0.05)
        tex = noise_texture(su, sv, self.rng, textureless=textureless)
        self.quads.append(Quad(len(self.quads) + 1, np.asarray(origin, float), np.asarray(u, float),
                               np.asarray(v, float), float(su), float(sv), tex, shade))

    def box(self, center_xy, half, z0: float, height: float, yaw: float, inward: bool = False,
            faces=("bottom", "top", "front", "back", "left", "right"), textureless=()) -> None:
        """A (possibly rotated) box: footprint centre (x, y), half sizes (hx, hy), from z0 to z0 + height."""
        X, Y, Z = _frame(yaw)
        hx, hy = float(half[0]), float(half[1])
        c = np.array([center_xy[0], center_xy[1], z0])
        lo = c - hx * X - hy * Y
        ex = (2 * hx, 2 * hy, height)
        table = {  # origin, u, v, su, sv with u x v = outward normal
            "bottom": (lo, Y, X, ex[1], ex[0]),
            "top": (lo + height * Z, X, Y, ex[0], ex[1]),
            "front": (lo, X, Z, ex[0], ex[2]),
            "back": (lo + ex[0] * X + ex[1] * Y, -X, Z, ex[0], ex[2]),
            "left": (lo + ex[1] * Y, -Y, Z, ex[1], ex[2]),
            "right": (lo + ex[0] * X, Y, Z, ex[1], ex[2]),
        }
        for name in faces:
            o, u, v, su, sv = table[name]
            if inward:
                u, v, su, sv = v, u, sv, su
            self.add(o, u, v, su, sv, textureless=name in textureless)


def _rand_yaw(rng: np.random.Generator, aligned: float) -> float:
    base = rng.integers(0, 4) * np.pi / 2
    return float(base if rng.random() < aligned else base + rng.uniform(-np.pi / 4, np.pi / 4))


def random_room(seed: int) -> tuple[list[Quad], dict]:
    """A random furnished box room; returns (quads, info with 'size' (W, D, H) and 'obstacles')."""
    rng = np.random.default_rng(seed)
    W, D, H = rng.uniform(3.0, 6.0), rng.uniform(2.8, 5.0), rng.uniform(2.3, 3.0)
    b = RoomBuilder(rng, np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(0.5, 1.5)]))
    walls_plain = [f for f in ("front", "back", "left", "right") if rng.random() < 0.3]
    plain = walls_plain + (["top"] if rng.random() < 0.6 else []) + (["bottom"] if rng.random() < 0.15 else [])
    b.box((W / 2, D / 2), (W / 2, D / 2), 0.0, H, 0.0, inward=True, textureless=tuple(plain))

    def wall_point(margin: float):
        """A point on a random wall: (xy on the wall, inward normal xy, yaw facing inwards)."""
        side = rng.integers(0, 4)
        if side == 0:
            return np.array([rng.uniform(margin, W - margin), 0.0]), np.array([0.0, 1.0]), 0.0
        if side == 1:
            return np.array([rng.uniform(margin, W - margin), D]), np.array([0.0, -1.0]), np.pi
        if side == 2:
            return np.array([0.0, rng.uniform(margin, D - margin)]), np.array([1.0, 0.0]), -np.pi / 2
        return np.array([W, rng.uniform(margin, D - margin)]), np.array([-1.0, 0.0]), np.pi / 2

    n_items = rng.integers(1, 6)
    for _ in range(n_items):
        kind = rng.choice(["cabinet", "table", "shelf", "low", "panel", "pillar"],
                          p=[0.22, 0.22, 0.16, 0.14, 0.18, 0.08])
        if kind == "panel":  # picture / door / board on a wall, 1-5 cm proud
            p, nrm, yaw = wall_point(0.6)
            w, h = rng.uniform(0.4, 1.4), rng.uniform(0.3, 1.2)
            door = rng.random() < 0.3
            if door:
                w, h = rng.uniform(0.8, 1.0), rng.uniform(1.9, 2.1)
            t = rng.uniform(0.01, 0.05)
            z0 = 0.0 if door else rng.uniform(0.8, max(0.9, H - h - 0.2))
            b.box(p + nrm * t / 2, (w / 2, t / 2), z0, h, yaw, faces=("top", "front", "back", "left", "right"))
            continue
        if kind == "pillar":
            p, nrm, yaw = wall_point(0.4)
            hw, hd = rng.uniform(0.15, 0.4), rng.uniform(0.1, 0.4)
            b.box(p + nrm * hd, (hw, hd), 0.0, H, yaw, faces=("front", "back", "left", "right"))
            b.obstacles.append((p + nrm * hd, np.array([hw, hd]), yaw))
            continue
        against_wall = rng.random() < 0.5
        if kind == "cabinet":
            hx, hy, h = rng.uniform(0.2, 0.6), rng.uniform(0.15, 0.3), rng.uniform(0.4, 1.3)
        elif kind == "low":
            hx, hy, h = rng.uniform(0.4, 1.0), rng.uniform(0.35, 0.8), rng.uniform(0.3, 0.6)
        elif kind == "shelf":
            hx, hy, h = rng.uniform(0.3, 0.6), rng.uniform(0.15, 0.25), rng.uniform(0.8, 2.0)
        else:  # table
            hx, hy, h = rng.uniform(0.35, 0.8), rng.uniform(0.3, 0.5), rng.uniform(0.68, 0.8)
        if against_wall:
            p, nrm, yaw = wall_point(hx + 0.1)
            centre = p + nrm * (hy + 0.01)
        else:
            centre = np.array([rng.uniform(hx + 0.3, max(hx + 0.31, W - hx - 0.3)),
                               rng.uniform(hx + 0.3, max(hx + 0.31, D - hx - 0.3))])
            yaw = _rand_yaw(rng, 0.6)
        b.obstacles.append((centre, np.array([hx, hy]), yaw))
        if kind in ("cabinet", "low"):
            b.box(centre, (hx, hy), 0.0, h, yaw, faces=("top", "front", "back", "left", "right"))
        elif kind == "table":
            t = rng.uniform(0.03, 0.06)
            b.box(centre, (hx, hy), h - t, t, yaw)
            X, Y, _ = _frame(yaw)
            leg = rng.uniform(0.025, 0.04)
            for sx in (-1, 1):
                for sy in (-1, 1):
                    c = centre + sx * (hx - leg - 0.03) * X[:2] + sy * (hy - leg - 0.03) * Y[:2]
                    b.box(c, (leg, leg), 0.0, h - t, yaw, faces=("front", "back", "left", "right"))
        else:  # open shelf: sides, back, top and boards, front open (the front faces -Y of the frame)
            X, Y, _ = _frame(yaw)
            t = 0.02
            for sx in (-1, 1):
                b.box(centre + sx * (hx - t / 2) * X[:2], (t / 2, hy), 0.0, h, yaw,
                      faces=("top", "front", "back", "left", "right"))
            b.box(centre + (hy - t / 2) * Y[:2], (hx - t, t / 2), 0.0, h, yaw, faces=("front",))
            n_boards = rng.integers(2, 5)
            for k in range(n_boards + 1):
                z = k * (h - t) / n_boards
                b.box(centre - t / 2 * Y[:2], (hx - t, hy - t / 2), z, t, yaw,
                      faces=("top", "bottom", "front") if k else ("top", "front"))
    return b.quads, {"size": (W, D, H), "obstacles": b.obstacles}


def _inside_obstacle(p_xy: np.ndarray, obstacles, margin: float) -> bool:
    for c, half, yaw in obstacles:
        X, Y, _ = _frame(yaw)
        d = p_xy - c
        if abs(d @ X[:2]) < half[0] + margin and abs(d @ Y[:2]) < half[1] + margin:
            return True
    return False


def camera_pose(eye: np.ndarray, yaw_rad: float, pitch_rad: float, roll_rad: float = 0.0) -> np.ndarray:
    """Camera-to-world (OpenCV axes) at ``eye`` looking along heading ``yaw`` (from +x towards +y),
    tilted down by ``-pitch`` (pitch < 0 looks down), rolled by ``roll``."""
    f = np.array([np.cos(yaw_rad) * np.cos(pitch_rad), np.sin(yaw_rad) * np.cos(pitch_rad), np.sin(pitch_rad)])
    right = np.cross(f, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(f, right)
    R = np.stack([right, down, f], axis=1)
    if roll_rad:
        c, s = np.cos(roll_rad), np.sin(roll_rad)
        R = R @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = eye
    return T


def _open_heading(eye: np.ndarray, W: float, D: float, rng: np.random.Generator) -> float:
    """A random heading that looks at least 1.5 m into the room (the most open one if none does)."""
    yaws = rng.uniform(-np.pi, np.pi, 16)
    dx, dy = np.cos(yaws), np.sin(yaws)
    with np.errstate(divide="ignore"):
        tx = np.where(dx > 0, (W - eye[0]) / dx, np.where(dx < 0, -eye[0] / dx, np.inf))
        ty = np.where(dy > 0, (D - eye[1]) / dy, np.where(dy < 0, -eye[1] / dy, np.inf))
    reach = np.minimum(tx, ty)
    ok = np.flatnonzero(reach > 1.5)
    return float(yaws[ok[0]] if len(ok) else yaws[np.argmax(reach)])


def keyframe_walk(info: dict, n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 4, 4) camera-to-world poses of a hand-held walk inside the room, spaced like keyframes
    (each step moves 0.1-0.3 m and/or turns 5-25 degrees)."""
    W, D, H = info["size"]
    obstacles = info["obstacles"]
    margin = 0.35

    def free(p):
        return (margin < p[0] < W - margin and margin < p[1] < D - margin
                and not _inside_obstacle(p[:2], obstacles, 0.25))

    for _ in range(200):
        eye = np.array([rng.uniform(margin, W - margin), rng.uniform(margin, D - margin), rng.uniform(1.1, 1.8)])
        if free(eye):
            break
    yaw = _open_heading(eye, W, D, rng)
    pitch = np.radians(rng.uniform(-35, -5))
    heading = yaw + rng.uniform(-1.5, 1.5)
    turn_rate = np.radians(rng.uniform(-15, 15))
    poses = []
    for _ in range(n):
        poses.append(camera_pose(eye, yaw, pitch, np.radians(rng.normal(0, 2))))
        step = rng.uniform(0.08, 0.3)
        for _try in range(20):
            nxt = eye + step * np.array([np.cos(heading), np.sin(heading), 0.0])
            nxt[2] = np.clip(eye[2] + rng.normal(0, 0.03), 1.0, min(1.9, H - 0.3))
            if free(nxt):
                eye = nxt
                break
            heading += rng.uniform(0.5, 2.5)
        heading += rng.normal(0, 0.3)
        yaw += turn_rate + np.radians(rng.normal(0, 4))
        pitch = np.clip(pitch + np.radians(rng.normal(0, 4)), np.radians(-50), np.radians(5))
    return np.stack(poses)


def intrinsics(width: int, height: int, hfov_deg: float) -> np.ndarray:
    """Pinhole K with square pixels and the principal point at the image centre."""
    f = 0.5 * width / np.tan(np.radians(hfov_deg) / 2)
    return np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1]], float)


def _remap_flat(texture: np.ndarray, mx: np.ndarray, my: np.ndarray) -> np.ndarray:
    """Bilinear texture look-up at M texel coordinates (M,) -> (M, 3) (cv2.remap wants 2-D maps
    under 32767 wide, so the list is folded into rows of 1024)."""
    m = len(mx)
    rows = -(-m // 1024)
    pad = rows * 1024 - m
    fx = np.pad(mx, (0, pad)).reshape(rows, 1024)
    fy = np.pad(my, (0, pad)).reshape(rows, 1024)
    out = cv2.remap(texture, fx, fy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(-1, 3)[:m]


def render(quads: list[Quad], K: np.ndarray, pose: np.ndarray, width: int, height: int):
    """Ray-cast the quads: color (H, W, 3) uint8 RGB, depth (H, W) float32 metres along z (0 = miss),
    plane ids (H, W) uint16 (0 = miss)."""
    uu, vv = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    rays_cam = np.stack([(uu - K[0, 2]) / K[0, 0], (vv - K[1, 2]) / K[1, 1], np.ones_like(uu)], -1)
    R, c = pose[:3, :3], pose[:3, 3]
    rays = rays_cam.reshape(-1, 3) @ R.T        # camera-z component 1: the ray parameter is z-depth
    depth = np.full(len(rays), np.inf)
    ids = np.zeros(len(rays), np.uint16)
    color = np.zeros((len(rays), 3), np.float32)
    for q in quads:
        n = q.normal
        denom = rays @ n
        facing = denom < -1e-9                     # one-sided: seen from the normal's side only
        if not facing.any():
            continue
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(facing, ((q.origin - c) @ n) / np.where(facing, denom, -1.0), np.inf)
        cand = np.flatnonzero((t > 1e-3) & (t < depth))
        if len(cand) == 0:
            continue
        p = c + rays[cand] * t[cand, None]
        a = (p - q.origin) @ q.u_axis
        bb = (p - q.origin) @ q.v_axis
        hit = (a >= 0) & (a <= q.size_u) & (bb >= 0) & (bb <= q.size_v)
        cand, a, bb = cand[hit], a[hit], bb[hit]
        if len(cand) == 0:
            continue
        depth[cand] = t[cand]
        ids[cand] = q.plane_id
        th, tw = q.texture.shape[:2]
        mx = np.clip(a / q.size_u * tw - 0.5, 0, tw - 1).astype(np.float32)
        my = np.clip(bb / q.size_v * th - 0.5, 0, th - 1).astype(np.float32)
        sampled = _remap_flat(q.texture, mx, my)
        color[cand] = sampled.astype(np.float32) * q.shade
    depth[~np.isfinite(depth)] = 0
    color = np.clip(color, 0, 255).astype(np.uint8).reshape(height, width, 3)
    return color, depth.astype(np.float32).reshape(height, width), ids.reshape(height, width)


def plane_table(quads: list[Quad]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(ids (P,) int64, unit normals (P, 3), offsets (P,) metres) of the quads' planes (n . x + d = 0)."""
    ids = np.array([q.plane_id for q in quads], np.int64)
    normals = np.stack([q.normal for q in quads]) if quads else np.zeros((0, 3))
    offsets = np.array([q.offset for q in quads], float)
    return ids, normals, offsets
