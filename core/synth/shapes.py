"""Triangle meshes of the non-planar clutter (pure numpy).

Every function returns ``(vertices (V, 3) float64 metres, faces (F, 3) int64)`` in a
local frame with the object standing on z = 0 and centred on the z axis; faces are
counter-clockwise seen from outside. None of these surfaces has a planar patch a
plane detector should find: spheres, blobs, lathe shapes with curved profiles and
domed ends, open tubes whose ends are hidden against other surfaces.
"""

from __future__ import annotations

import numpy as np


def lathe(radius: np.ndarray, z: np.ndarray, segments: int = 20, closed: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Surface of revolution of the profile (radius[j], z[j]) about the z axis.

    closed=True: radius[0] and radius[-1] must be 0 (poles). closed=False: an open
    tube through every profile point (its ends left open).
    """
    radius = np.asarray(radius, dtype=np.float64)
    z = np.asarray(z, dtype=np.float64)
    ang = np.arange(segments) * 2 * np.pi / segments
    cs, sn = np.cos(ang), np.sin(ang)
    rings = radius[1:-1] if closed else radius
    ring_z = z[1:-1] if closed else z
    ring_verts = np.stack([rings[:, None] * cs[None, :], rings[:, None] * sn[None, :],
                           np.broadcast_to(ring_z[:, None], (len(rings), segments))], axis=-1).reshape(-1, 3)
    faces = []
    n_rings = len(rings)
    k = np.arange(segments)
    k1 = (k + 1) % segments
    for j in range(n_rings - 1):
        a, b = j * segments + k, j * segments + k1
        c, d = (j + 1) * segments + k1, (j + 1) * segments + k
        faces.append(np.stack([a, b, c], 1))
        faces.append(np.stack([a, c, d], 1))
    verts = ring_verts
    if closed:
        bottom = len(verts)
        top = bottom + 1
        verts = np.concatenate([verts, [[0.0, 0.0, z[0]], [0.0, 0.0, z[-1]]]], axis=0)
        faces.append(np.stack([np.full(segments, bottom), k1, k], 1))
        last = (n_rings - 1) * segments
        faces.append(np.stack([np.full(segments, top), last + k, last + k1], 1))
    return verts, np.concatenate(faces, axis=0).astype(np.int64)


def sphere(radius: float, segments: int = 20, rings: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """A UV sphere resting on z = 0."""
    phi = np.linspace(0, np.pi, rings + 1)
    return lathe(radius * np.sin(phi), radius * (1 - np.cos(phi)), segments)


def blob(radius: float, rng: np.random.Generator, squash: float = 1.0, roughness: float = 0.2,
         segments: int = 20, rings: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """A sphere with smooth random radial bumps, scaled by ``squash`` in z, resting on z = 0."""
    v, f = sphere(1.0, segments, rings)
    d = v - np.array([0, 0, 1.0])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    r = np.ones(len(v))
    for _ in range(4):
        w = rng.normal(0, 1, 3)
        w *= rng.uniform(1.0, 3.0) / np.linalg.norm(w)
        r += roughness / 2 * rng.uniform(0.3, 1.0) * np.sin(d @ w + rng.uniform(0, 2 * np.pi))
    v = d * r[:, None] * radius
    v[:, 2] *= squash
    v[:, 2] -= v[:, 2].min()
    return v, f


def vase(rng: np.random.Generator, height: float, radius: float, segments: int = 20) -> tuple[np.ndarray, np.ndarray]:
    """A closed vase/bottle: wavy profile, rounded foot, domed top."""
    n = 12
    t = np.linspace(0, 1, n)
    wave = 1 + 0.35 * np.sin(2 * np.pi * (rng.uniform(0.5, 1.5) * t + rng.uniform(0, 1)))
    neck = 1 - rng.uniform(0.2, 0.6) * np.clip((t - 0.6) / 0.4, 0, 1)
    r = radius * wave * neck
    z = height * t
    r = np.concatenate([[0.0], r[:1] * 0.7, r[1:-1], [r[-1] * 0.8, 0.0]])
    z = np.concatenate([[0.0], [0.004], z[1:-1], [height - 0.01, height]])
    return lathe(r, z, segments)


def barrel(height: float, radius: float, dome: float = 0.3, segments: int = 20) -> tuple[np.ndarray, np.ndarray]:
    """A cylinder-like can with a slight barrel bulge and domed ends (no flat caps)."""
    n_side, n_cap = 8, 4
    zs = np.linspace(dome * radius, height - dome * radius, n_side)
    rs = radius * (1 + 0.06 * np.sin(np.pi * (zs - zs[0]) / (zs[-1] - zs[0])))
    a = np.linspace(0, np.pi / 2, n_cap + 1)
    cap_r = radius * np.sin(a)
    cap_z = dome * radius * (1 - np.cos(a))
    r = np.concatenate([cap_r[:-1], rs, cap_r[::-1][1:]])
    z = np.concatenate([cap_z[:-1], zs, height - cap_z[::-1][1:]])
    return lathe(r, z, segments)


def tube(height: float, radius: float, segments: int = 16, taper: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """An open round tube (a leg or stem) from z = 0 to ``height``; its ends must be hidden."""
    z = np.linspace(0, height, 4)
    r = radius * np.linspace(1.0, taper, 4)
    return lathe(r, z, segments, closed=False)


def merge(parts: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """Concatenate meshes into one."""
    verts, faces, base = [], [], 0
    for v, f in parts:
        verts.append(v)
        faces.append(f + base)
        base += len(v)
    return np.concatenate(verts, axis=0), np.concatenate(faces, axis=0)


def translate(mesh: tuple[np.ndarray, np.ndarray], offset) -> tuple[np.ndarray, np.ndarray]:
    v, f = mesh
    return v + np.asarray(offset, dtype=np.float64), f


def plant(rng: np.random.Generator, height: float) -> tuple[list[tuple[np.ndarray, np.ndarray]], list[str]]:
    """A potted plant: a pot, a few stems and leafy blobs. Returns (parts, part kinds: 'pot'/'plant')."""
    pot_h = height * rng.uniform(0.25, 0.35)
    pot_r = height * rng.uniform(0.12, 0.2)
    t = np.linspace(0, 1, 6)
    pr = pot_r * (0.7 + 0.3 * t)
    r = np.concatenate([[0.0], pr, [pot_r * 0.85, 0.0]])
    z = np.concatenate([[0.0], pot_h * t, [pot_h + 0.01, pot_h + 0.03]])
    parts = [lathe(r, z, 18)]
    kinds = ["pot"]
    n_leaves = int(rng.integers(3, 7))
    for _ in range(n_leaves):
        ang = rng.uniform(0, 2 * np.pi)
        rad = rng.uniform(0, pot_r * 0.9)
        zc = pot_h + rng.uniform(0.15, 0.75) * (height - pot_h)
        stem_h = zc - pot_h + 0.02
        stem = tube(stem_h, 0.006, 8, 0.7)
        sx, sy = rad * np.cos(ang) * 0.5, rad * np.sin(ang) * 0.5
        parts.append(translate(stem, (sx, sy, pot_h - 0.01)))
        kinds.append("plant")
        lr = rng.uniform(0.25, 0.45) * (height - pot_h) * 0.6
        leaf = blob(lr, rng, squash=rng.uniform(0.4, 0.8), roughness=0.35, segments=14, rings=8)
        lv, lf = leaf
        lv = lv - np.array([0, 0, lv[:, 2].max() / 2])
        parts.append(translate((lv, lf), (sx * 2, sy * 2, zc)))
        kinds.append("plant")
    return parts, kinds


def signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Signed volume (m^3) of a closed mesh; positive when faces point outwards."""
    tri = vertices[faces]
    return float(np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0)
