"""Analytic test scenes: textured rectangles ray-cast with numpy (no Blender).

Gives exact color, depth and plane-id images for unit tests of the reader,
the geometry backends, detection, tracking, meshing and texturing. World z up,
metres; cameras OpenCV axes, poses camera-to-world.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from planarrecon_blender.core.io.frames import Frame


@dataclass
class Quad:
    """A textured rectangle: points origin + a*u_axis + b*v_axis, 0<=a<=size_u, 0<=b<=size_v (metres)."""

    plane_id: int
    origin: np.ndarray
    u_axis: np.ndarray
    v_axis: np.ndarray
    size_u: float
    size_v: float
    texture: np.ndarray  # (H, W, 3) uint8; row = v, column = u

    @property
    def normal(self) -> np.ndarray:
        n = np.cross(self.u_axis, self.v_axis)
        return n / np.linalg.norm(n)

    @property
    def offset(self) -> float:
        return float(-self.normal @ self.origin)


def noise_texture(size_u_m: float, size_v_m: float, rng: np.random.Generator, px_per_m: int = 100,
                  textureless: bool = False) -> np.ndarray:
    """Smooth multi-scale colour noise, px_per_m texels per metre."""
    w, h = max(8, int(size_u_m * px_per_m)), max(8, int(size_v_m * px_per_m))
    base = rng.uniform(60, 200, size=3)
    if textureless:
        return np.broadcast_to(base, (h, w, 3)).astype(np.uint8).copy()
    img = np.zeros((h, w, 3), np.float32)
    for cells, amp in ((4, 50.0), (16, 35.0), (64, 25.0)):
        coarse = rng.normal(0, 1, size=(max(2, h * cells // w), cells, 3)).astype(np.float32)
        img += amp * cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC)
    return np.clip(img + base, 0, 255).astype(np.uint8)


def box_quads(lo: np.ndarray, hi: np.ndarray, first_id: int, rng: np.random.Generator,
              inward: bool, skip_bottom: bool = False, textureless_walls: bool = False) -> list[Quad]:
    """The six faces of an axis-aligned box, normals pointing inwards (a room) or outwards (furniture)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    ex = hi - lo
    X, Y, Z = np.eye(3)
    # (origin, u, v) with u x v = outward normal
    faces = [
        ("bottom", lo, Y, X, ex[1], ex[0]),
        ("top", np.array([lo[0], lo[1], hi[2]]), X, Y, ex[0], ex[1]),
        ("front", lo, X, Z, ex[0], ex[2]),                       # y = lo, normal -y
        ("back", np.array([hi[0], hi[1], lo[2]]), -X, Z, ex[0], ex[2]),  # y = hi, normal +y
        ("left", np.array([lo[0], hi[1], lo[2]]), -Y, Z, ex[1], ex[2]),  # x = lo, normal -x
        ("right", np.array([hi[0], lo[1], lo[2]]), Y, Z, ex[1], ex[2]),  # x = hi, normal +x
    ]
    quads = []
    for name, o, u, v, su, sv in faces:
        if skip_bottom and name == "bottom":
            continue
        if inward:  # flip the normal: swap the axes
            u, v, su, sv = v, u, sv, su
        flat = textureless_walls and name in ("front", "back", "left", "right")
        tex = noise_texture(su, sv, rng, textureless=flat)
        quads.append(Quad(first_id + len(quads), np.array(o, float), np.array(u, float), np.array(v, float),
                          float(su), float(sv), tex))
    return quads


def room_scene(seed: int = 0, size=(4.0, 3.0, 2.5), table: bool = True,
               textureless_walls: bool = False) -> list[Quad]:
    """A box room [0,W]x[0,D]x[0,H] with inward normals, plus an optional table-like box."""
    rng = np.random.default_rng(seed)
    W, D, H = size
    quads = box_quads(np.zeros(3), np.array([W, D, H]), 1, rng, inward=True, textureless_walls=textureless_walls)
    if table:
        quads += box_quads(np.array([W * 0.55, D * 0.55, 0.0]), np.array([W * 0.55 + 1.0, D * 0.55 + 0.6, 0.75]),
                           len(quads) + 1, rng, inward=False, skip_bottom=True)
    return quads


def fragment_plane_on(quad: Quad, shift_m: float, rng: np.random.Generator, n_points: int = 2000):
    """A detected fragment plane of the quad's surface, moved by shift_m along its normal (towards the
    cameras that see it), points too."""
    from planarrecon_blender.core.detect.planes import FragmentPlane

    a = rng.uniform(0.2, quad.size_u - 0.2, n_points)
    b = rng.uniform(0.2, quad.size_v - 0.2, n_points)
    pts = quad.origin + a[:, None] * quad.u_axis + b[:, None] * quad.v_axis + shift_m * quad.normal
    return FragmentPlane(normal=quad.normal.copy(), offset=quad.offset - shift_m,
                         points=pts.astype(np.float32), support=n_points)


def intrinsics(width: int, height: int, hfov_deg: float = 65.0) -> np.ndarray:
    f = 0.5 * width / np.tan(np.radians(hfov_deg) / 2)
    return np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1]], float)


def look_at(eye: np.ndarray, target: np.ndarray, up=(0, 0, 1)) -> np.ndarray:
    """Camera-to-world pose, OpenCV axes, looking from eye at target."""
    z = np.asarray(target, float) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], axis=1)
    T[:3, 3] = eye
    return T


def orbit_poses(n: int, center=(2.0, 1.5), radius: float = 0.5, height: float = 1.4,
                look_radius: float = 2.0, turns: float = 1.0) -> np.ndarray:
    """Cameras walking a small circle and looking outwards, (n, 4, 4)."""
    poses = []
    for t in np.linspace(0, 2 * np.pi * turns, n, endpoint=False):
        eye = np.array([center[0] + radius * np.cos(t), center[1] + radius * np.sin(t), height])
        target = np.array([center[0] + look_radius * np.cos(t + 0.6), center[1] + look_radius * np.sin(t + 0.6),
                           height - 0.6])
        poses.append(look_at(eye, target))
    return np.stack(poses)


def render(quads: list[Quad], K: np.ndarray, pose: np.ndarray, width: int, height: int):
    """Ray-cast the quads. Returns color (H,W,3) uint8 RGB, depth (H,W) float32 metres along z (0 = miss),
    plane ids (H,W) uint16 (0 = miss)."""
    uu, vv = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    rays_cam = np.stack([(uu - K[0, 2]) / K[0, 0], (vv - K[1, 2]) / K[1, 1], np.ones_like(uu)], -1)
    R, c = pose[:3, :3], pose[:3, 3]
    rays = rays_cam @ R.T  # world directions whose camera-z component is 1 -> t is z-depth
    depth = np.full((height, width), np.inf)
    ids = np.zeros((height, width), np.uint16)
    color = np.zeros((height, width, 3), np.uint8)
    for q in quads:
        n = q.normal
        denom = rays @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            t = ((q.origin - c) @ n) / denom
        p = c + rays * t[..., None]
        a = (p - q.origin) @ q.u_axis
        b = (p - q.origin) @ q.v_axis
        hit = (t > 1e-3) & (a >= 0) & (a <= q.size_u) & (b >= 0) & (b <= q.size_v) & (t < depth)
        if not hit.any():
            continue
        depth[hit] = t[hit]
        ids[hit] = q.plane_id
        th, tw = q.texture.shape[:2]
        mx = np.clip(a / q.size_u * tw - 0.5, 0, tw - 1).astype(np.float32)
        my = np.clip(b / q.size_v * th - 0.5, 0, th - 1).astype(np.float32)
        sampled = cv2.remap(q.texture, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        color[hit] = sampled[hit]
    depth[~np.isfinite(depth)] = 0
    return color, depth.astype(np.float32), ids


class MemorySequence:
    """A FrameSequence over analytic renders, rendered lazily frame by frame."""

    def __init__(self, quads: list[Quad], poses: np.ndarray, width: int = 160, height: int = 120,
                 with_depth: bool = True, name: str = "analytic"):
        self.quads, self._poses = quads, np.asarray(poses, float)
        self.width, self.height, self.with_depth = width, height, with_depth
        self.K = intrinsics(width, height)
        self.name = name
        self.world_from_input = np.eye(4)
        self.skipped_invalid_pose: list[int] = []

    def __len__(self) -> int:
        return len(self._poses)

    @property
    def poses(self) -> np.ndarray:
        return self._poses

    @property
    def has_depth(self) -> bool:
        return self.with_depth

    @property
    def color_size(self) -> tuple[int, int]:
        return self.width, self.height

    def frame(self, i: int) -> Frame:
        color, depth, _ = render(self.quads, self.K, self._poses[i], self.width, self.height)
        return Frame(index=i, name=str(i), color=color, K_color=self.K.copy(), pose=self._poses[i].copy(),
                     depth_m=depth if self.with_depth else None, K_depth=self.K.copy() if self.with_depth else None)

    def __iter__(self):
        for i in range(len(self)):
            yield self.frame(i)
