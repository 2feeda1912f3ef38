"""Random surface materials for the synthetic rooms, as plain data (no bpy).

A :class:`MaterialSpec` says which shader the renderer builds: a plain colour, a
procedural texture (noise, voronoi, brick, checker, wave: Blender shader nodes) or
an image texture generated here with numpy (wood planks, tiles, fabric, marble,
posters, wallpaper). Colours are linear RGB in [0, 1]; generated images are sRGB
uint8. Texture ``scale`` is in repeats per metre of the face's metric UV (planar
faces) or object coordinates (clutter), so patterns have a physical size.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

KINDS = ("plain", "noise", "voronoi", "brick", "checker", "wave", "image", "emission")


@dataclass
class MaterialSpec:
    """One material. ``kind`` is one of KINDS; colours linear RGB (3,) in [0, 1].

    scale:       texture repeats per metre (procedural kinds; image: repeats per metre too).
    coords:      'uv' (metric face UV; 'fit' faces get UV in [0, 1]) or 'object' (clutter).
    image:       (H, W, 3) uint8 sRGB for kind 'image'.
    emission:    emission strength (kind 'emission', e.g. a bright window pane).
    contrast:    0..1, how strongly the texture modulates between the colours.
    """

    name: str
    kind: str
    color_a: tuple[float, float, float]
    color_b: tuple[float, float, float] = (0.5, 0.5, 0.5)
    color_c: tuple[float, float, float] = (0.8, 0.8, 0.8)
    scale: float = 4.0
    roughness: float = 0.6
    detail: float = 3.0
    contrast: float = 1.0
    coords: str = "uv"
    image: np.ndarray | None = field(default=None, repr=False)
    emission: float = 0.0
    bump: float = 0.0

    @property
    def mean_color(self) -> np.ndarray:
        """Approximate average linear albedo (3,), for previews."""
        if self.kind == "image" and self.image is not None:
            return srgb_to_linear(self.image.reshape(-1, 3).mean(axis=0) / 255.0)
        a, b = np.asarray(self.color_a), np.asarray(self.color_b)
        if self.kind in ("plain", "emission"):
            return a
        return a + 0.5 * self.contrast * (b - a)


def srgb_to_linear(c: np.ndarray) -> np.ndarray:
    """sRGB [0, 1] -> linear [0, 1]."""
    c = np.asarray(c, dtype=np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(c: np.ndarray) -> np.ndarray:
    """Linear [0, 1] -> sRGB [0, 1]."""
    c = np.clip(np.asarray(c, dtype=np.float64), 0, 1)
    return np.where(c <= 0.0031308, c * 12.92, 1.055 * c ** (1 / 2.4) - 0.055)


def _hsv(rng: np.random.Generator, h: tuple[float, float], s: tuple[float, float], v: tuple[float, float]) -> tuple:
    """A random colour from HSV ranges (h in [0, 1) wraps), returned linear RGB."""
    hh = rng.uniform(*h) % 1.0
    ss, vv = rng.uniform(*s), rng.uniform(*v)
    rgb = cv2.cvtColor(np.array([[[hh * 360.0, ss, vv]]], np.float32), cv2.COLOR_HSV2RGB)[0, 0]
    return tuple(float(x) for x in srgb_to_linear(rgb))


def _jitter(rng: np.random.Generator, color: tuple, amount: float) -> tuple:
    c = np.asarray(color) * np.exp(rng.normal(0, amount, 3))
    return tuple(float(x) for x in np.clip(c, 0.0, 1.0))


# --------------------------------------------------------------------------- image textures (numpy)


def _value_noise(rng: np.random.Generator, size: int, cells: int, channels: int = 1) -> np.ndarray:
    """Smooth periodic-ish noise in [-1, 1]-ish, (size, size, channels) float32."""
    coarse = rng.normal(0, 1, (cells, cells, channels)).astype(np.float32)
    coarse = np.concatenate([coarse, coarse[:1]], axis=0)
    coarse = np.concatenate([coarse, coarse[:, :1]], axis=1)
    img = cv2.resize(coarse, (size + size // cells, size + size // cells), interpolation=cv2.INTER_CUBIC)
    img = img[:size, :size]
    return img.reshape(size, size, channels)


def _fbm(rng: np.random.Generator, size: int, octaves=(4, 8, 16, 32), channels: int = 1) -> np.ndarray:
    out = np.zeros((size, size, channels), np.float32)
    amp = 1.0
    for cells in octaves:
        out += amp * _value_noise(rng, size, cells, channels)
        amp *= 0.55
    return out / 1.8


def _to_u8(img_srgb01: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(img_srgb01 * 255.0), 0, 255).astype(np.uint8)


def wood_image(rng: np.random.Generator, size: int = 256) -> np.ndarray:
    """Wood planks along the image x axis: tone per plank, grain lines, dark joints."""
    base = np.array(rng.choice([[0.55, 0.38, 0.22], [0.70, 0.52, 0.33], [0.40, 0.26, 0.16],
                                [0.78, 0.66, 0.50], [0.30, 0.20, 0.14]]))
    n_planks = int(rng.integers(3, 7))
    y = np.arange(size)[:, None] * np.ones((1, size))
    x = np.ones((size, 1)) * np.arange(size)[None, :]
    plank = (y * n_planks // size).astype(int)
    tone = np.exp(rng.normal(0, 0.12, n_planks))[plank]
    warp = _fbm(rng, size, (2, 4, 8))[..., 0] * 6.0
    grain = 0.5 + 0.5 * np.sin((y + warp) * rng.uniform(0.6, 1.4) + 0.05 * x * rng.uniform(-0.2, 0.2))
    img = base[None, None, :] * (tone * (0.85 + 0.15 * grain))[..., None]
    img *= (1.0 + 0.08 * _fbm(rng, size, (8, 16, 32)))
    joint = (y % (size / n_planks)) < 1.5
    img[joint] *= 0.45
    # staggered butt joints
    for k in range(n_planks):
        x0 = int(rng.integers(0, size))
        rows = slice(int(k * size / n_planks), int((k + 1) * size / n_planks))
        img[rows, max(0, x0 - 1):x0 + 1] *= 0.5
    return _to_u8(img)


def tiles_image(rng: np.random.Generator, size: int = 256) -> np.ndarray:
    """Square tiles with grout lines and per-tile tone variation."""
    n = int(rng.choice([2, 4, 8]))
    base = np.array([rng.uniform(0.5, 0.95), rng.uniform(0.45, 0.9), rng.uniform(0.4, 0.9)])
    grout = base * rng.uniform(0.35, 0.7)
    cell = size // n
    ij = (np.arange(size) // cell)
    tone = np.exp(rng.normal(0, 0.06, (n, n, 3)))[ij[:, None], ij[None, :]]
    img = base[None, None, :] * tone * (1 + 0.05 * _fbm(rng, size, (16, 32), 3))
    g = max(2, cell // 16)
    line = ((np.arange(size) % cell) < g)
    img[line, :] = grout
    img[:, line] = grout
    return _to_u8(img)


def fabric_image(rng: np.random.Generator, size: int = 128) -> np.ndarray:
    """A woven fabric look: fine crossing threads plus large-scale mottling."""
    c = np.array(rng.uniform(0.15, 0.85, 3))
    x = np.arange(size)
    period = float(rng.choice([4, 6, 8]))
    warp = 0.5 + 0.5 * np.sin(2 * np.pi * x / period)
    weave = 0.6 + 0.2 * warp[None, :] + 0.2 * warp[:, None]
    img = c[None, None, :] * weave[..., None] * (1 + 0.12 * _fbm(rng, size, (4, 8), 1))
    return _to_u8(img)


def marble_image(rng: np.random.Generator, size: int = 256) -> np.ndarray:
    """Veined stone."""
    base = np.array(rng.choice([[0.9, 0.9, 0.88], [0.25, 0.25, 0.27], [0.8, 0.72, 0.62], [0.55, 0.6, 0.58]]))
    turb = _fbm(rng, size, (2, 4, 8, 16, 32))[..., 0]
    x = np.arange(size)[None, :] * np.ones((size, 1))
    veins = np.abs(np.sin(x * 2 * np.pi / size * rng.uniform(1, 3) + 6.0 * turb)) ** 0.3
    img = base[None, None, :] * (0.55 + 0.45 * veins)[..., None]
    return _to_u8(img)


def poster_image(rng: np.random.Generator, size: int = 256) -> np.ndarray:
    """A 'picture': gradient background with random shapes (circles, rectangles, lines)."""
    c0, c1 = rng.uniform(0, 1, 3), rng.uniform(0, 1, 3)
    t = np.linspace(0, 1, size)[:, None, None]
    img = (c0 * (1 - t) + c1 * t) * np.ones((size, size, 3))
    img = np.ascontiguousarray(_to_u8(img))
    for _ in range(int(rng.integers(4, 14))):
        col = tuple(int(v) for v in rng.integers(0, 256, 3))
        kind = rng.integers(0, 3)
        p = tuple(int(v) for v in rng.integers(0, size, 2))
        if kind == 0:
            cv2.circle(img, p, int(rng.integers(size // 20, size // 3)), col, -1, lineType=cv2.LINE_AA)
        elif kind == 1:
            q = tuple(int(v) for v in rng.integers(0, size, 2))
            cv2.rectangle(img, p, q, col, -1)
        else:
            q = tuple(int(v) for v in rng.integers(0, size, 2))
            cv2.line(img, p, q, col, int(rng.integers(2, 10)), lineType=cv2.LINE_AA)
    return img


def wallpaper_image(rng: np.random.Generator, size: int = 128) -> np.ndarray:
    """A small repeating motif (dots or diamonds or stripes) on a pale background."""
    bg = np.array(rng.uniform(0.7, 0.95, 3))
    fg = bg * rng.uniform(0.6, 0.9, 3)
    img = np.ascontiguousarray(_to_u8(np.ones((size, size, 3)) * bg))
    col = tuple(int(v) for v in _to_u8(fg))
    kind = rng.integers(0, 3)
    step = size // int(rng.choice([4, 8]))
    if kind == 0:
        for i in range(0, size, step):
            for j in range(0, size, step):
                cv2.circle(img, (j + step // 2, i + step // 2), max(2, step // 5), col, -1, lineType=cv2.LINE_AA)
    elif kind == 1:
        for i in range(0, size, step):
            for j in range(0, size, step):
                c = (j + step // 2, i + step // 2)
                pts = np.array([[c[0], c[1] - step // 3], [c[0] + step // 3, c[1]], [c[0], c[1] + step // 3],
                                [c[0] - step // 3, c[1]]], np.int32)
                cv2.fillPoly(img, [pts], col, lineType=cv2.LINE_AA)
    else:
        for j in range(0, size, step):
            img[:, j:j + max(2, step // 3)] = col
    return img


IMAGE_GENERATORS = {
    "wood": wood_image,
    "tiles": tiles_image,
    "fabric": fabric_image,
    "marble": marble_image,
    "poster": poster_image,
    "wallpaper": wallpaper_image,
}


# --------------------------------------------------------------------------- random materials per use


def _image_material(rng, name, which: str, repeats_per_m: float, roughness: float) -> MaterialSpec:
    img = IMAGE_GENERATORS[which](rng)
    return MaterialSpec(name, "image", (0.5, 0.5, 0.5), scale=repeats_per_m, roughness=roughness, image=img)


def wall_material(rng: np.random.Generator, name: str) -> MaterialSpec:
    """Walls: often near-textureless paint, sometimes subtle noise, wallpaper or brick."""
    paint = _hsv(rng, (0.0, 1.0), (0.0, 0.25), (0.55, 0.95))
    r = rng.uniform()
    if r < 0.35:  # near-textureless paint
        return MaterialSpec(name, "plain", paint, roughness=rng.uniform(0.6, 0.95))
    if r < 0.6:
        return MaterialSpec(name, "noise", paint, _jitter(rng, paint, 0.12), scale=rng.uniform(2, 10),
                            contrast=rng.uniform(0.15, 0.5), detail=rng.uniform(2, 6), roughness=0.8)
    if r < 0.8:
        return _image_material(rng, name, "wallpaper", rng.uniform(1.5, 4), 0.7)
    if r < 0.9:
        brick = _hsv(rng, (0.0, 0.08), (0.4, 0.7), (0.35, 0.7))
        return MaterialSpec(name, "brick", brick, _jitter(rng, brick, 0.2), (0.75, 0.73, 0.7),
                            scale=rng.uniform(1.5, 2.5), roughness=0.9)
    return MaterialSpec(name, "voronoi", paint, _jitter(rng, paint, 0.15), scale=rng.uniform(3, 12),
                        contrast=rng.uniform(0.2, 0.6), roughness=0.8)


def floor_material(rng: np.random.Generator, name: str) -> MaterialSpec:
    r = rng.uniform()
    if r < 0.4:
        return _image_material(rng, name, "wood", rng.uniform(0.5, 1.2), rng.uniform(0.3, 0.7))
    if r < 0.6:
        return _image_material(rng, name, "tiles", rng.uniform(0.5, 1.5), rng.uniform(0.2, 0.5))
    if r < 0.72:
        a = _hsv(rng, (0, 1), (0, 0.3), (0.2, 0.9))
        return MaterialSpec(name, "checker", a, _jitter(rng, a, 0.6), scale=rng.uniform(1, 3), roughness=0.5)
    if r < 0.86:  # carpet
        a = _hsv(rng, (0, 1), (0.1, 0.6), (0.2, 0.7))
        return MaterialSpec(name, "noise", a, _jitter(rng, a, 0.3), scale=rng.uniform(20, 60), detail=8,
                            contrast=0.7, roughness=1.0)
    return _image_material(rng, name, "marble", rng.uniform(0.3, 1.0), 0.25)


def ceiling_material(rng: np.random.Generator, name: str) -> MaterialSpec:
    white = _hsv(rng, (0, 1), (0.0, 0.06), (0.8, 0.95))
    if rng.uniform() < 0.7:
        return MaterialSpec(name, "plain", white, roughness=0.9)
    return MaterialSpec(name, "noise", white, _jitter(rng, white, 0.08), scale=rng.uniform(5, 20),
                        contrast=0.3, roughness=0.9)


def furniture_material(rng: np.random.Generator, name: str) -> MaterialSpec:
    r = rng.uniform()
    if r < 0.4:
        return _image_material(rng, name, "wood", rng.uniform(1.0, 3.0), rng.uniform(0.3, 0.7))
    if r < 0.6:
        c = _hsv(rng, (0, 1), (0.0, 0.8), (0.1, 0.95))
        return MaterialSpec(name, "plain", c, roughness=rng.uniform(0.2, 0.8))
    if r < 0.75:
        c = _hsv(rng, (0, 1), (0.1, 0.7), (0.2, 0.9))
        return MaterialSpec(name, "wave", c, _jitter(rng, c, 0.3), scale=rng.uniform(2, 8), contrast=0.6,
                            roughness=0.5)
    if r < 0.9:
        return _image_material(rng, name, "marble", rng.uniform(1, 3), 0.3)
    c = _hsv(rng, (0, 1), (0.1, 0.7), (0.2, 0.9))
    return MaterialSpec(name, "noise", c, _jitter(rng, c, 0.3), scale=rng.uniform(4, 20), contrast=0.6,
                        roughness=0.6)


def fabric_material(rng: np.random.Generator, name: str) -> MaterialSpec:
    if rng.uniform() < 0.6:
        return _image_material(rng, name, "fabric", rng.uniform(4, 12), 0.95)
    a = _hsv(rng, (0, 1), (0.1, 0.7), (0.3, 0.9))
    return MaterialSpec(name, "checker", a, _jitter(rng, a, 0.4), scale=rng.uniform(3, 10), roughness=0.95)


def picture_material(rng: np.random.Generator, name: str) -> MaterialSpec:
    """A poster mapped once over its face (the face uses 'fit' UVs)."""
    return MaterialSpec(name, "image", (0.5, 0.5, 0.5), scale=1.0, roughness=0.4, image=poster_image(rng))


def window_material(rng: np.random.Generator, name: str) -> MaterialSpec:
    """A frosted, glowing window pane (daylight)."""
    sky = _hsv(rng, (0.5, 0.65), (0.0, 0.3), (0.8, 1.0))
    return MaterialSpec(name, "emission", sky, emission=float(rng.uniform(0.8, 2.5)))


def clutter_material(rng: np.random.Generator, name: str) -> MaterialSpec:
    c = _hsv(rng, (0, 1), (0.2, 0.9), (0.15, 0.95))
    kind = rng.choice(["plain", "noise", "voronoi", "checker"], p=[0.4, 0.25, 0.2, 0.15])
    return MaterialSpec(name, str(kind), c, _jitter(rng, c, 0.5), scale=rng.uniform(5, 30), contrast=0.7,
                        roughness=rng.uniform(0.2, 0.9), coords="object")


def plant_material(rng: np.random.Generator, name: str) -> MaterialSpec:
    g = _hsv(rng, (0.22, 0.4), (0.5, 0.9), (0.2, 0.6))
    return MaterialSpec(name, "voronoi", g, _jitter(rng, g, 0.4), scale=rng.uniform(15, 40), contrast=0.8,
                        roughness=0.6, coords="object")


MATERIAL_MAKERS = {
    "wall": wall_material,
    "floor": floor_material,
    "ceiling": ceiling_material,
    "furniture": furniture_material,
    "fabric": fabric_material,
    "picture": picture_material,
    "window": window_material,
    "clutter": clutter_material,
    "plant": plant_material,
}


def make_material(rng: np.random.Generator, category: str, name: str) -> MaterialSpec:
    """A random material of a use category (a key of MATERIAL_MAKERS)."""
    return MATERIAL_MAKERS[category](rng, name)
