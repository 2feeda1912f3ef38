"""Procedural rooms as pure numpy data (no bpy): shell, recesses, furniture, clutter, lights.

Everything is built in a *room frame* (x along the room's width, y along its depth,
z up, floor at z = 0, metres) and finally moved into the world by
``RoomLayout.world_from_room`` (a turn about z and a shift in x, y; the floor stays
at z = 0). The layout holds:

* ``faces``: every planar face as its own plane instance (PlaneRCNN's definition),
  with its polygon (outer boundary and holes) in the face's own 2D frame. Walls
  keep one polygon even where pictures hang on them; every furniture face is its
  own instance; faces that can never be seen (a box bottom on the floor, a back
  flush against a wall, a leg's top under a table) are left out.
* ``clutter``: non-planar triangle meshes (spheres, blobs, vases, cans, plants,
  round legs), plane id 0.
* ``lights``, ``materials`` (name -> MaterialSpec), ``exposure``.
* ``obstacles``: the floor footprints (room frame, 2D) the camera must keep clear of.

Doors and windows are recesses: a hole (a window) or a notch (a door) in the wall
polygon, with jambs, a soffit, a sill (windows; the floor runs into a door's
recess) and a back face, each its own plane instance.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import shapes
from .geometry import (
    circle_polygon,
    convex_polygons_overlap,
    orient,
    oriented_rect,
    plane_basis,
    points_in_polygon,
    polygon_area,
    polygon_centroid,
    polygon_edges,
    rotation_axis_angle,
    rotation_z,
    segment_distances,
    to_3d,
)
from .materials import MaterialSpec, make_material

HORIZONTAL_COS = np.cos(np.radians(5.0))
#: the camera's clearance (metres) from walls and from furniture footprints
CAMERA_CLEARANCE_WALL_M = 0.5
CAMERA_CLEARANCE_OBJECT_M = 0.35


# --------------------------------------------------------------------------- records


@dataclass
class Face:
    """One planar face (plane instance). Points are origin + a e1 + b e2 for (a, b) in the polygon.

    role:     'floor' | 'ceiling' | 'structure' (walls and recess faces) | 'object'.
    uv_fit:   True when the texture is stretched once over the face (pictures).
    id:       plane id >= 1, assigned when the layout is finished.
    """

    origin: np.ndarray
    e1: np.ndarray
    e2: np.ndarray
    outer: np.ndarray
    holes: list[np.ndarray]
    object: str
    part: str
    role: str
    material: str
    uv_fit: bool = False
    id: int = 0

    @property
    def normal(self) -> np.ndarray:
        n = np.cross(self.e1, self.e2)
        return n / np.linalg.norm(n)

    @property
    def offset(self) -> float:
        return float(-self.normal @ self.origin)

    @property
    def area(self) -> float:
        return polygon_area(self.outer, self.holes)

    @property
    def edges(self) -> np.ndarray:
        return polygon_edges(self.outer, self.holes)

    def polygon3d(self) -> np.ndarray:
        return to_3d(self.outer, self.origin, self.e1, self.e2)

    def holes3d(self) -> list[np.ndarray]:
        return [to_3d(h, self.origin, self.e1, self.e2) for h in self.holes]

    def centroid3d(self) -> np.ndarray:
        return to_3d(polygon_centroid(self.outer, self.holes)[None], self.origin, self.e1, self.e2)[0]

    @property
    def label(self) -> str:
        """floor / ceiling / wall (vertical room structure) / horizontal / other."""
        if self.role in ("floor", "ceiling"):
            return self.role
        nz = abs(self.normal[2])
        if nz >= HORIZONTAL_COS:
            return "horizontal"
        if self.role == "structure" and nz < 1 - HORIZONTAL_COS:
            return "wall"
        return "other"


@dataclass
class Clutter:
    """A non-planar object: (V, 3) vertices, (F, 3) faces (outward), material name; plane id 0."""

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    material: str
    smooth: bool = True


@dataclass
class Light:
    """An area light facing down (kind 'AREA', square of ``size_m``) or a point light; power in watts."""

    name: str
    kind: str
    position: np.ndarray
    power_w: float
    color: tuple[float, float, float]
    size_m: float = 0.5


@dataclass
class Obstacle:
    """A floor footprint the camera keeps clear of: convex (K, 2) polygon in the room frame."""

    name: str
    polygon: np.ndarray
    top_z: float


@dataclass
class Opening:
    """A door or window recess on wall ``wall``: [a0, a1] x [b0, b1] in the wall's face frame, depth metres."""

    kind: str
    wall: int
    a0: float
    a1: float
    b0: float
    b1: float
    depth: float


@dataclass
class Wall:
    """A wall in the room frame: points origin + a e1 + b z, a in [0, length]; ``normal`` points into the room."""

    origin: np.ndarray
    e1: np.ndarray
    normal: np.ndarray
    length: float

    def point(self, a, b, s=0.0) -> np.ndarray:
        """Room-frame point at wall coordinate a, height b, distance s in front of the wall."""
        return self.origin + a * self.e1 + b * np.array([0.0, 0.0, 1.0]) + s * self.normal


@dataclass
class RoomLayout:
    """A whole synthetic room. Faces, clutter and lights are in world coordinates; obstacles,
    ``footprint`` and ``walls`` in the room frame (map with ``world_from_room``)."""

    seed: int
    kind: str
    width: float
    depth: float
    height: float
    footprint: np.ndarray
    world_from_room: np.ndarray
    faces: list[Face]
    clutter: list[Clutter]
    lights: list[Light]
    materials: dict[str, MaterialSpec]
    obstacles: list[Obstacle]
    openings: list[Opening]
    walls: list[Wall]
    exposure: float = 0.0
    objects: list[str] = field(default_factory=list)
    look: str = "AgX - Medium High Contrast"

    def face_by_id(self) -> dict[int, Face]:
        return {f.id: f for f in self.faces}


# --------------------------------------------------------------------------- builder


class _Frame2:
    """A furniture frame: local x, y on the floor turned by ``yaw`` about z, placed at ``center`` (room)."""

    def __init__(self, center_xy, yaw: float, base_z: float = 0.0):
        self.center = np.array([center_xy[0], center_xy[1], base_z], dtype=np.float64)
        self.yaw = float(yaw)
        self.R = rotation_z(yaw)

    def apply(self, p_local) -> np.ndarray:
        return np.asarray(p_local, dtype=np.float64) @ self.R.T + self.center


class _Builder:
    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self.faces: list[Face] = []
        self.clutter: list[Clutter] = []
        self.materials: dict[str, MaterialSpec] = {}
        self.obstacles: list[Obstacle] = []
        self.objects: list[str] = []
        self._counts: dict[str, int] = {}

    # names and materials ------------------------------------------------------
    def new_object(self, kind: str) -> str:
        k = self._counts.get(kind, 0)
        self._counts[kind] = k + 1
        name = f"{kind}_{k}"
        self.objects.append(name)
        return name

    def material(self, category: str, name: str) -> str:
        if name not in self.materials:
            self.materials[name] = make_material(self.rng, category, name)
        return name

    # faces ---------------------------------------------------------------------
    def polygon(self, points3d, normal, obj: str, part: str, material: str, role: str = "object",
                holes3d=(), e1_hint=None, uv_fit: bool = False) -> Face:
        """Add a planar face from 3D points (any order around the boundary) and its visible-side normal."""
        pts = np.asarray(points3d, dtype=np.float64)
        n = np.asarray(normal, dtype=np.float64)
        n = n / np.linalg.norm(n)
        if e1_hint is not None:
            e1 = np.asarray(e1_hint, dtype=np.float64) - (np.asarray(e1_hint) @ n) * n
            e1 /= np.linalg.norm(e1)
            e2 = np.cross(n, e1)
        else:
            e1, e2 = plane_basis(n)
        origin = pts[0].copy()
        E = np.stack([e1, e2], axis=1)
        off_plane = np.abs((pts - origin) @ n).max()
        if off_plane > 1e-6:
            raise ValueError(f"{obj}/{part}: points are not planar ({off_plane:.2e} m)")
        outer = orient((pts - origin) @ E, True)
        holes = [orient((np.asarray(h, np.float64) - origin) @ E, False) for h in holes3d]
        face = Face(origin, e1, e2, outer, holes, obj, part, role, material, uv_fit)
        self.faces.append(face)
        return face

    def box(self, obj: str, part: str, center, half, R, material: str, omit=()) -> None:
        """The faces of a box (centre (3,), half sizes (3,), rotation (3, 3)), less the ``omit``ted ones
        (names '+x', '-x', '+y', '-y', '+z', '-z' along the box's own axes)."""
        center = np.asarray(center, dtype=np.float64)
        half = np.asarray(half, dtype=np.float64)
        for k, axis in enumerate("xyz"):
            for s in (1.0, -1.0):
                name = ("+" if s > 0 else "-") + axis
                if name in omit:
                    continue
                i, j = [m for m in range(3) if m != k]
                n = s * R[:, k]
                c = center + s * half[k] * R[:, k]
                corners = [c + si * half[i] * R[:, i] + sj * half[j] * R[:, j]
                           for si, sj in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
                hint = R[:, 0] if k == 2 else np.cross(R[:, 2], n)
                self.polygon(corners, n, obj, f"{part}{name}", material, e1_hint=hint)

    def local_box(self, frame: _Frame2, obj: str, part: str, lo, hi, material: str, omit=(), R_local=None) -> None:
        """A box given by its local min/max corners in a furniture frame (optionally turned by R_local
        about its own centre)."""
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        center = frame.apply(0.5 * (lo + hi))
        R = frame.R if R_local is None else frame.R @ R_local
        self.box(obj, part, center, 0.5 * (hi - lo), R, material, omit)

    def mesh(self, name: str, mesh, material: str, frame: _Frame2 | None = None, smooth: bool = True) -> None:
        v, f = mesh
        if frame is not None:
            v = frame.apply(v)
        self.clutter.append(Clutter(name, np.asarray(v, float), np.asarray(f, np.int64), material, smooth))


# --------------------------------------------------------------------------- room shell


def _footprint(kind: str, W: float, D: float, cut_w: float, cut_d: float) -> np.ndarray:
    if kind == "rect":
        return np.array([[0, 0], [W, 0], [W, D], [0, D]], dtype=np.float64)
    return np.array([[0, 0], [W, 0], [W, D - cut_d], [W - cut_w, D - cut_d], [W - cut_w, D], [0, D]],
                    dtype=np.float64)


def _walls_of(footprint: np.ndarray) -> list[Wall]:
    walls = []
    n = len(footprint)
    for i in range(n):
        p, q = footprint[i], footprint[(i + 1) % n]
        t = (q - p) / np.linalg.norm(q - p)
        normal = np.array([-t[1], t[0], 0.0])
        e1, _ = plane_basis(normal)  # = -t: a runs from q back to p
        walls.append(Wall(np.array([q[0], q[1], 0.0]), e1, normal, float(np.linalg.norm(q - p))))
    return walls


def _choose_openings(rng, walls: list[Wall], H: float) -> list[Opening]:
    openings: list[Opening] = []
    lengths = np.array([w.length for w in walls])
    wanted = ["door"] * (1 + int(rng.uniform() < 0.3)) + ["window"] * int(rng.integers(0, 4))
    for kind in wanted:
        for _ in range(40):
            wi = int(rng.choice(len(walls), p=lengths / lengths.sum()))
            L = walls[wi].length
            if kind == "door":
                width = rng.uniform(0.8, 1.0) if rng.uniform() < 0.85 else rng.uniform(1.3, 1.6)
                b0, b1 = 0.0, min(rng.uniform(2.0, 2.2), H - 0.15)
                depth = rng.uniform(0.1, 0.25)
            else:
                width = rng.uniform(0.6, 2.0)
                b0 = rng.uniform(0.7, 1.1)
                b1 = min(rng.uniform(1.8, 2.3), H - 0.15)
                depth = rng.uniform(0.12, 0.35)
                if b1 - b0 < 0.5:
                    continue
            if width > L - 0.6:
                continue
            a0 = rng.uniform(0.3, L - 0.3 - width)
            a1 = a0 + width
            if any(o.wall == wi and a0 < o.a1 + 0.4 and o.a0 < a1 + 0.4 for o in openings):
                continue
            openings.append(Opening(kind, wi, float(a0), float(a1), float(b0), float(b1), float(depth)))
            break
    return openings


def _build_shell(b: _Builder, footprint: np.ndarray, walls: list[Wall], openings: list[Opening], H: float) -> None:
    z = np.array([0.0, 0.0, 1.0])
    wall_mat = b.material("wall", "walls")
    accent = int(b.rng.integers(0, len(walls))) if b.rng.uniform() < 0.3 else -1
    if accent >= 0:
        b.material("wall", "wall_accent")
    # floor: the footprint plus the floor of every door recess
    floor_pts = []
    n = len(footprint)
    for i in range(n):
        p = footprint[i]
        floor_pts.append(p)
        w = walls[i]  # wall i runs from footprint[i] to footprint[i+1]; a measured from footprint[i+1]
        doors = sorted([o for o in openings if o.wall == i and o.kind == "door"], key=lambda o: -o.a1)
        for o in doors:  # walk from p (a = L) towards q (a = 0)
            for a, s in ((o.a1, 0.0), (o.a1, -o.depth), (o.a0, -o.depth), (o.a0, 0.0)):
                floor_pts.append(w.point(a, 0.0, s)[:2])
    floor_pts = np.array(floor_pts)
    b.polygon(np.c_[floor_pts, np.zeros(len(floor_pts))], z, "floor", "floor", b.material("floor", "floor"), "floor")
    b.polygon(np.c_[footprint, np.full(len(footprint), H)], -z, "ceiling", "ceiling",
              b.material("ceiling", "ceiling"), "ceiling")
    for i, w in enumerate(walls):
        mat = "wall_accent" if i == accent else wall_mat
        ops = sorted([o for o in openings if o.wall == i], key=lambda o: o.a0)
        outer = [(0.0, 0.0)]
        for o in ops:
            if o.kind == "door":
                outer += [(o.a0, 0.0), (o.a0, o.b1), (o.a1, o.b1), (o.a1, 0.0)]
        outer += [(w.length, 0.0), (w.length, H), (0.0, H)]
        holes = [[(o.a0, o.b0), (o.a0, o.b1), (o.a1, o.b1), (o.a1, o.b0)] for o in ops if o.kind == "window"]
        to3 = lambda pts: np.array([w.point(a, bb) for a, bb in pts])
        b.polygon(to3(outer), w.normal, f"wall_{i}", "wall", mat, "structure",
                  holes3d=[to3(h) for h in holes], e1_hint=w.e1)
    for k, o in enumerate(ops_all := sorted(openings, key=lambda o: (o.wall, o.a0))):
        w = walls[o.wall]
        name = f"{o.kind}_{k}"
        b.objects.append(name)
        mat = wall_mat if o.wall != accent else "wall_accent"
        d = o.depth
        P = w.point
        # jambs: at a0 facing +e1, at a1 facing -e1
        b.polygon([P(o.a0, o.b0, 0), P(o.a0, o.b0, -d), P(o.a0, o.b1, -d), P(o.a0, o.b1, 0)], w.e1,
                  name, "jamb_a0", mat, "structure")
        b.polygon([P(o.a1, o.b0, 0), P(o.a1, o.b0, -d), P(o.a1, o.b1, -d), P(o.a1, o.b1, 0)], -w.e1,
                  name, "jamb_a1", mat, "structure")
        b.polygon([P(o.a0, o.b1, 0), P(o.a1, o.b1, 0), P(o.a1, o.b1, -d), P(o.a0, o.b1, -d)], -z,
                  name, "soffit", mat, "structure")
        if o.kind == "window":
            b.polygon([P(o.a0, o.b0, 0), P(o.a1, o.b0, 0), P(o.a1, o.b0, -d), P(o.a0, o.b0, -d)], z,
                      name, "sill", mat, "structure")
            back_mat = b.material("window", f"{name}_pane")
        else:
            back_mat = b.material("furniture", f"{name}_leaf")
        b.polygon([P(o.a0, o.b0, -d), P(o.a1, o.b0, -d), P(o.a1, o.b1, -d), P(o.a0, o.b1, -d)], w.normal,
                  name, "back", back_mat, "structure", e1_hint=w.e1)


# --------------------------------------------------------------------------- placement helpers


class _Room:
    """Placement bookkeeping in the room frame."""

    def __init__(self, footprint: np.ndarray, walls: list[Wall], openings: list[Opening], H: float):
        self.footprint = footprint
        self.edges = polygon_edges(footprint)
        self.walls = walls
        self.openings = openings
        self.H = H
        self.floor_items: list[tuple[str, np.ndarray]] = []  # (name, convex polygon) incl. door zones
        self.wall_spans: list[tuple[int, float, float, float, float]] = []  # (wall, a0, a1, b0, b1) taken
        for o in openings:
            if o.kind == "door":
                w = walls[o.wall]
                zone = np.array([w.point(o.a0 - 0.1, 0, 0)[:2], w.point(o.a1 + 0.1, 0, 0)[:2],
                                 w.point(o.a1 + 0.1, 0, 1.0)[:2], w.point(o.a0 - 0.1, 0, 1.0)[:2]])
                self.floor_items.append(("door_zone", orient(zone, True)))

    def inside(self, poly: np.ndarray, margin: float) -> bool:
        """Convex polygon inside the footprint and at least ``margin`` from every wall segment."""
        c = poly.mean(axis=0)
        rel = poly - c
        shrunk = c + rel * (1 - 1e-5 / np.linalg.norm(rel, axis=1, keepdims=True))  # flush sides count as inside
        if not points_in_polygon(shrunk, self.edges).all():
            return False
        if points_in_polygon(self.footprint, polygon_edges(shrunk)).any():  # a reflex corner poking in
            return False
        return bool(segment_distances(self.edges, polygon_edges(shrunk)).min() >= margin)

    def free(self, poly: np.ndarray, margin: float) -> bool:
        return not any(convex_polygons_overlap(poly, other, margin) for _, other in self.floor_items)

    def wall_span_free(self, wi: int, a0: float, a1: float, b0: float, b1: float, margin: float = 0.05) -> bool:
        for o in self.openings:
            if o.wall == wi and a0 < o.a1 + margin and o.a0 < a1 + margin and b0 < o.b1 + margin and o.b0 < b1 + margin:
                return False
        for w_, s0, s1, t0, t1 in self.wall_spans:
            if w_ == wi and a0 < s1 + margin and s0 < a1 + margin and b0 < t1 + margin and t0 < b1 + margin:
                return False
        return True


@dataclass
class _Support:
    """A horizontal surface objects can stand on (room frame): centre, half sizes, yaw, height, free height."""

    name: str
    center: np.ndarray
    half: np.ndarray
    yaw: float
    z: float
    clear: float
    items: list = field(default_factory=list)


# --------------------------------------------------------------------------- furniture


def _table(b: _Builder, frame: _Frame2, name: str, w: float, d: float, h: float) -> list[_Support]:
    rng = b.rng
    top_mat = b.material("furniture", f"{name}_top")
    leg_mat = b.material("furniture", f"{name}_legs") if rng.uniform() < 0.5 else top_mat
    tt = rng.uniform(0.025, 0.05)
    b.local_box(frame, name, "top", (-w / 2, -d / 2, h - tt), (w / 2, d / 2, h), top_mat)
    ls = rng.uniform(0.04, 0.07)
    inset = rng.uniform(0.02, 0.08)
    round_legs = rng.uniform() < 0.4
    for k, (sx, sy) in enumerate(((-1, -1), (1, -1), (1, 1), (-1, 1))):
        x = sx * (w / 2 - inset - ls / 2)
        y = sy * (d / 2 - inset - ls / 2)
        if round_legs:
            b.mesh(f"{name}_leg{k}", shapes.translate(shapes.tube(h - tt, ls / 2, 14, 0.8), (x, y, 0)), leg_mat,
                   frame)
        else:
            b.local_box(frame, name, f"leg{k}", (x - ls / 2, y - ls / 2, 0), (x + ls / 2, y + ls / 2, h - tt),
                        leg_mat, omit=("+z", "-z"))
    return [_Support(f"{name}_top", frame.center[:2].copy(), np.array([w / 2 - 0.04, d / 2 - 0.04]), frame.yaw,
                     h, 1.0)]


def _desk(b: _Builder, frame: _Frame2, name: str, w: float, d: float, h: float) -> list[_Support]:
    rng = b.rng
    mat = b.material("furniture", f"{name}_body")
    tt = rng.uniform(0.025, 0.04)
    pt = rng.uniform(0.018, 0.03)
    b.local_box(frame, name, "top", (-w / 2, -d / 2, h - tt), (w / 2, d / 2, h), mat, omit=("-y",))
    for k, x0 in enumerate((-w / 2, w / 2 - pt)):
        b.local_box(frame, name, f"side{k}", (x0, -d / 2, 0), (x0 + pt, d / 2 - 0.02, h - tt), mat,
                    omit=("+z", "-z", "-y"))
    if rng.uniform() < 0.6:  # drawer unit under one side
        dw = rng.uniform(0.3, 0.45)
        x0 = -w / 2 + pt if rng.uniform() < 0.5 else w / 2 - pt - dw
        drawer_mat = b.material("furniture", f"{name}_drawers")
        b.local_box(frame, name, "drawers", (x0, -d / 2, 0.02), (x0 + dw, d / 2 - 0.04, h - tt - 0.05), drawer_mat,
                    omit=("-y", "+x" if x0 > 0 else "-x"))
    return [_Support(f"{name}_top", frame.center[:2].copy(), np.array([w / 2 - 0.05, d / 2 - 0.05]), frame.yaw,
                     h, 1.0)]


def _shelf(b: _Builder, frame: _Frame2, name: str, w: float, d: float, h: float) -> list[_Support]:
    rng = b.rng
    mat = b.material("furniture", f"{name}_body")
    t = rng.uniform(0.018, 0.025)
    for k, x0 in enumerate((-w / 2, w / 2 - t)):
        b.local_box(frame, name, f"side{k}", (x0, -d / 2, 0), (x0 + t, d / 2, h), mat, omit=("-z", "-y"))
    n_boards = int(rng.integers(3, 6))
    zs = np.linspace(0.0, h - t, n_boards)
    supports = []
    for k, z0 in enumerate(zs):
        omit = ("+x", "-x", "-y") + (("-z",) if k == 0 else ())
        b.local_box(frame, name, f"board{k}", (-w / 2 + t, -d / 2, z0), (w / 2 - t, d / 2, z0 + t), mat, omit=omit)
        clear = (zs[k + 1] - z0 - t - 0.02) if k + 1 < len(zs) else 0.5
        supports.append(_Support(f"{name}_board{k}", frame.apply([0, 0, 0])[:2], np.array([w / 2 - t - 0.02,
                                 d / 2 - 0.03]), frame.yaw, z0 + t, clear))
    return supports


def _cabinet(b: _Builder, frame: _Frame2, name: str, w: float, d: float, h: float) -> list[_Support]:
    rng = b.rng
    mat = b.material("furniture", f"{name}_body")
    door_mat = b.material("furniture", f"{name}_doors") if rng.uniform() < 0.5 else mat
    b.local_box(frame, name, "body", (-w / 2, -d / 2, 0), (w / 2, d / 2 - 0.02, h), mat, omit=("-z", "-y"))
    n_doors = int(np.clip(round(w / rng.uniform(0.35, 0.6)), 1, 4))
    gap = 0.004
    dw = (w - 0.02 - gap * (n_doors - 1)) / n_doors
    knob_mat = b.material("clutter", f"{name}_knobs")
    for k in range(n_doors):
        x0 = -w / 2 + 0.01 + k * (dw + gap)
        b.local_box(frame, name, f"door{k}", (x0, d / 2 - 0.02, 0.05), (x0 + dw, d / 2, h - 0.02), door_mat,
                    omit=("-y",))
        kx = x0 + (dw - 0.04 if k % 2 == 0 else 0.04)
        knob = shapes.sphere(0.015, 10, 6)
        v, f = knob
        v = v[:, [0, 2, 1]] * np.array([1, 1, 1]) + np.array([kx, d / 2 - 0.002, h * 0.55])
        b.mesh(f"{name}_knob{k}", (v, f[:, ::-1]), knob_mat, frame)
    if h < 1.5:
        return [_Support(f"{name}_top", frame.center[:2].copy(), np.array([w / 2 - 0.04, d / 2 - 0.05]),
                         frame.yaw, h, 0.8)]
    return []


def _bed(b: _Builder, frame: _Frame2, name: str, w: float, length: float, h: float) -> list[_Support]:
    rng = b.rng
    base_mat = b.material("furniture", f"{name}_frame")
    sheet_mat = b.material("fabric", f"{name}_sheet")
    hb_t = 0.05
    hb_h = rng.uniform(0.8, 1.2)
    y0 = -length / 2
    b.local_box(frame, name, "headboard", (-w / 2 - 0.02, y0, 0), (w / 2 + 0.02, y0 + hb_t, hb_h), base_mat,
                omit=("-y", "-z"))
    base_h = rng.uniform(0.22, 0.32)
    b.local_box(frame, name, "base", (-w / 2, y0 + hb_t, 0), (w / 2, length / 2, base_h), base_mat,
                omit=("-y", "-z"))
    m_t = rng.uniform(0.16, 0.24)
    b.local_box(frame, name, "mattress", (-w / 2 + 0.02, y0 + hb_t, base_h), (w / 2 - 0.02, length / 2 - 0.03,
                base_h + m_t), sheet_mat, omit=("-y", "-z"))
    pillow_mat = b.material("clutter", f"{name}_pillows")
    n_p = 1 if w < 1.2 else 2
    for k in range(n_p):
        px = 0.0 if n_p == 1 else (-w / 4 if k == 0 else w / 4)
        v, f = shapes.blob(1.0, rng, squash=0.25, roughness=0.1, segments=18, rings=10)
        v = v * np.array([min(0.3, w / (2 * n_p) - 0.06), 0.2, 1.0]) + np.array([0, 0, 0])
        v[:, 2] *= 0.6
        v += np.array([px, y0 + hb_t + 0.25, base_h + m_t - 0.01])
        b.mesh(f"{name}_pillow{k}", (v, f), pillow_mat, frame)
    return []


def _steps(b: _Builder, frame: _Frame2, name: str, w: float, n: int, tread: float, rise: float,
           against_wall: bool) -> list[_Support]:
    mat = b.material("furniture", f"{name}_body")
    L = n * tread
    P = lambda x, y, z: frame.apply([x, y, z])
    R = frame.R
    X, Y, Z = R[:, 0], R[:, 1], np.array([0.0, 0.0, 1.0])
    for k in range(n):
        y_front, y_back = L / 2 - k * tread, L / 2 - (k + 1) * tread
        z_top = (k + 1) * rise
        y_end = -L / 2 if k == n - 1 else y_back
        b.polygon([P(-w / 2, y_front, z_top), P(w / 2, y_front, z_top), P(w / 2, y_end, z_top),
                   P(-w / 2, y_end, z_top)], Z, name, f"tread{k}", mat, e1_hint=X)
        b.polygon([P(-w / 2, y_front, k * rise), P(w / 2, y_front, k * rise), P(w / 2, y_front, z_top),
                   P(-w / 2, y_front, z_top)], Y, name, f"riser{k}", mat)
    if not against_wall:
        b.polygon([P(-w / 2, -L / 2, 0), P(w / 2, -L / 2, 0), P(w / 2, -L / 2, n * rise), P(-w / 2, -L / 2, n * rise)],
                  -Y, name, "back", mat)
    profile = [(L / 2, 0.0)]
    for k in range(n):
        profile += [(L / 2 - k * tread, (k + 1) * rise), (L / 2 - (k + 1) * tread if k < n - 1 else -L / 2,
                                                          (k + 1) * rise)]
    profile += [(-L / 2, 0.0)]
    for sx, nx in ((-w / 2, -X), (w / 2, X)):
        b.polygon([P(sx, y, z) for y, z in profile], nx, name, "side" + ("-x" if sx < 0 else "+x"), mat)
    return [_Support(f"{name}_top", frame.apply([0, -L / 2 + tread / 2, 0])[:2], np.array([w / 2 - 0.03,
                     tread / 2 - 0.03]), frame.yaw, n * rise, 0.8)]


def _wedge(b: _Builder, frame: _Frame2, name: str, w: float, L: float, hh: float) -> None:
    """A ramp: a triangular prism; its slanted top is a non-axis-aligned plane."""
    mat = b.material("furniture", f"{name}_body")
    P = lambda x, y, z: frame.apply([x, y, z])
    X, Y = frame.R[:, 0], frame.R[:, 1]
    slope = np.array([0.0, hh, L])  # local normal of the slanted face: (0, hh, L) normalised (up and +y)
    n_slope = frame.R @ (slope / np.linalg.norm(slope))
    b.polygon([P(-w / 2, L / 2, 0), P(w / 2, L / 2, 0), P(w / 2, -L / 2, hh), P(-w / 2, -L / 2, hh)], n_slope,
              name, "slope", mat, e1_hint=X)
    b.polygon([P(-w / 2, -L / 2, 0), P(w / 2, -L / 2, 0), P(w / 2, -L / 2, hh), P(-w / 2, -L / 2, hh)], -Y,
              name, "back", mat)
    for sx, nx in ((-w / 2, -X), (w / 2, X)):
        b.polygon([P(sx, L / 2, 0), P(sx, -L / 2, 0), P(sx, -L / 2, hh)], nx, name, "side" + ("-x" if sx < 0 else "+x"),
                  mat)


def _floor_boxes(b: _Builder, frame: _Frame2, name: str, sx: float, sy: float, sz: float) -> list[_Support]:
    rng = b.rng
    mat = b.material("furniture", f"{name}_a")
    b.local_box(frame, name, "box0", (-sx / 2, -sy / 2, 0), (sx / 2, sy / 2, sz), mat, omit=("-z",))
    top = sz
    if rng.uniform() < 0.5:  # a smaller box on top, turned a little
        mat2 = b.material("furniture", f"{name}_b")
        s2 = np.array([sx, sy]) * rng.uniform(0.5, 0.85, 2)
        h2 = rng.uniform(0.1, 0.3)
        R2 = rotation_z(rng.uniform(-0.4, 0.4))
        b.local_box(frame, name, "box1", (-s2[0] / 2, -s2[1] / 2, sz), (s2[0] / 2, s2[1] / 2, sz + h2), mat2,
                    omit=("-z",), R_local=R2)
        return []
    return [_Support(f"{name}_top", frame.center[:2].copy(), np.array([sx / 2 - 0.03, sy / 2 - 0.03]), frame.yaw,
                     top, 0.5)]


# supported (small) objects ----------------------------------------------------


def _small_object(b: _Builder, sup: _Support, room_yaw_frame, kind: str, name: str, xy_local, clear: float):
    """Place a small object on a support; returns its radius on the support (metres) or None."""
    rng = b.rng
    frame = _Frame2(room_yaw_frame.apply([xy_local[0], xy_local[1], 0])[:2], sup.yaw + rng.uniform(-0.5, 0.5),
                    sup.z)
    if kind == "sphere":
        r = min(rng.uniform(0.04, 0.12), clear / 2)
        b.mesh(name, shapes.sphere(r, 18, 10), b.material("clutter", f"{name}_mat"), frame)
        return r
    if kind == "blob":
        r = min(rng.uniform(0.05, 0.12), clear / 2)
        b.mesh(name, shapes.blob(r, rng, squash=rng.uniform(0.6, 1.2)), b.material("clutter", f"{name}_mat"), frame)
        return r * 1.2
    if kind == "vase":
        hgt = min(rng.uniform(0.12, 0.4), clear)
        r = rng.uniform(0.04, 0.09)
        b.mesh(name, shapes.vase(rng, hgt, r), b.material("clutter", f"{name}_mat"), frame)
        return r * 1.4
    if kind == "can":
        hgt = min(rng.uniform(0.08, 0.25), clear)
        r = rng.uniform(0.03, 0.07)
        b.mesh(name, shapes.barrel(hgt, r), b.material("clutter", f"{name}_mat"), frame)
        return r * 1.1
    if kind == "plant":
        hgt = min(rng.uniform(0.2, 0.45), clear)
        parts, kinds = shapes.plant(rng, hgt)
        pot_mat = b.material("clutter", f"{name}_pot")
        leaf_mat = b.material("plant", f"{name}_leaves")
        v, f = shapes.merge([p for p, k in zip(parts, kinds) if k == "pot"])
        b.mesh(f"{name}_pot", (v, f), pot_mat, frame)
        v2, f2 = shapes.merge([p for p, k in zip(parts, kinds) if k == "plant"])
        b.mesh(f"{name}_leaves", (v2, f2), leaf_mat, frame)
        return float(np.linalg.norm(np.concatenate([v, v2])[:, :2], axis=1).max())
    if kind == "box":  # a planar object: a book / small box lying down
        sx, sy = rng.uniform(0.08, 0.3), rng.uniform(0.08, 0.25)
        sz = min(rng.uniform(0.02, 0.15), clear)
        b.local_box(frame, name, "box", (-sx / 2, -sy / 2, 0), (sx / 2, sy / 2, sz), b.material("furniture", f"{name}_mat"),
                    omit=("-z",))
        return 0.5 * float(np.hypot(sx, sy))
    if kind == "laptop":
        sx, sy, th = rng.uniform(0.28, 0.36), rng.uniform(0.2, 0.25), 0.015
        mat = b.material("furniture", f"{name}_mat")
        b.local_box(frame, name, "base", (-sx / 2, -sy / 2, 0), (sx / 2, sy / 2, th), mat, omit=("-z",))
        ang = np.radians(rng.uniform(95, 120))  # screen opened from the base's back edge
        Rl = rotation_axis_angle(np.array([1.0, 0, 0]), -(np.pi - ang))
        # the screen turns about the hinge line (y = -sy/2, z = th); build it centred then place it
        half = np.array([sx / 2, 0.004, sy / 2 * 0.95])
        c_local = np.array([0.0, -sy / 2, th]) + Rl @ np.array([0.0, 0.004, half[2]])
        b.box(name, "screen", frame.apply(c_local), half, frame.R @ Rl, mat)
        return 0.5 * float(np.hypot(sx, sy))
    return None


def _books(b: _Builder, sup: _Support, name: str, clear: float):
    """A row of upright books on a shelf board (planar boxes)."""
    rng = b.rng
    frame = _Frame2(sup.center, sup.yaw, sup.z)
    x = -sup.half[0] + rng.uniform(0, 0.1)
    end = x + rng.uniform(0.2, 2 * sup.half[0] * 0.8)
    k = 0
    while x < min(end, sup.half[0] - 0.03):
        t = rng.uniform(0.02, 0.05)
        hgt = min(rng.uniform(0.15, 0.3), clear - 0.01)
        dep = min(rng.uniform(0.12, 0.22), 2 * sup.half[1])
        if hgt < 0.08:
            break
        mat = b.material("furniture", f"{name}_book{k % 4}")
        y0 = -sup.half[1]
        b.local_box(frame, name, f"book{k}", (x, y0, 0), (x + t, y0 + dep, hgt), mat, omit=("-z",))
        x += t + (0.0015 if rng.uniform() < 0.7 else rng.uniform(0.01, 0.05))
        k += 1
    return k


# wall items -------------------------------------------------------------------


def _picture(b: _Builder, w: Wall, name: str, a0, a1, b0, b1) -> None:
    rng = b.rng
    fd = rng.uniform(0.015, 0.04)
    bw = rng.uniform(0.02, 0.07)
    ci = rng.uniform(0.004, 0.01)
    frame_mat = b.material("furniture", f"{name}_frame")
    canvas_mat = b.material("picture", f"{name}_canvas")
    P = w.point
    z = np.array([0.0, 0.0, 1.0])
    n = w.normal
    ia0, ia1, ib0, ib1 = a0 + bw, a1 - bw, b0 + bw, b1 - bw
    ring = [P(a0, b0, fd), P(a1, b0, fd), P(a1, b1, fd), P(a0, b1, fd)]
    hole = [P(ia0, ib0, fd), P(ia0, ib1, fd), P(ia1, ib1, fd), P(ia1, ib0, fd)]
    b.polygon(ring, n, name, "front", frame_mat, holes3d=[hole], e1_hint=w.e1)
    # outer edges
    b.polygon([P(a0, b1, 0), P(a1, b1, 0), P(a1, b1, fd), P(a0, b1, fd)], z, name, "edge_top", frame_mat)
    b.polygon([P(a0, b0, 0), P(a1, b0, 0), P(a1, b0, fd), P(a0, b0, fd)], -z, name, "edge_bottom", frame_mat)
    b.polygon([P(a0, b0, 0), P(a0, b1, 0), P(a0, b1, fd), P(a0, b0, fd)], -w.e1, name, "edge_a0", frame_mat)
    b.polygon([P(a1, b0, 0), P(a1, b1, 0), P(a1, b1, fd), P(a1, b0, fd)], w.e1, name, "edge_a1", frame_mat)
    # inner reveal between the ring and the recessed canvas
    s0, s1 = fd - ci, fd
    b.polygon([P(ia0, ib0, s0), P(ia0, ib1, s0), P(ia0, ib1, s1), P(ia0, ib0, s1)], w.e1, name, "inner_a0", frame_mat)
    b.polygon([P(ia1, ib0, s0), P(ia1, ib1, s0), P(ia1, ib1, s1), P(ia1, ib0, s1)], -w.e1, name, "inner_a1", frame_mat)
    b.polygon([P(ia0, ib0, s0), P(ia1, ib0, s0), P(ia1, ib0, s1), P(ia0, ib0, s1)], z, name, "inner_bottom", frame_mat)
    b.polygon([P(ia0, ib1, s0), P(ia1, ib1, s0), P(ia1, ib1, s1), P(ia0, ib1, s1)], -z, name, "inner_top", frame_mat)
    b.polygon([P(ia0, ib0, s0), P(ia1, ib0, s0), P(ia1, ib1, s0), P(ia0, ib1, s0)], n, name, "canvas", canvas_mat,
              e1_hint=-w.e1, uv_fit=True)


def _wall_panel(b: _Builder, w: Wall, name: str, a0, a1, b0, b1) -> None:
    pd = b.rng.uniform(0.01, 0.03)
    mat = b.material("furniture" if b.rng.uniform() < 0.6 else "wall", f"{name}_mat")
    P = w.point
    z = np.array([0.0, 0.0, 1.0])
    b.polygon([P(a0, b0, pd), P(a1, b0, pd), P(a1, b1, pd), P(a0, b1, pd)], w.normal, name, "front", mat, e1_hint=w.e1)
    b.polygon([P(a0, b1, 0), P(a1, b1, 0), P(a1, b1, pd), P(a0, b1, pd)], z, name, "edge_top", mat)
    if b0 > 1e-9:
        b.polygon([P(a0, b0, 0), P(a1, b0, 0), P(a1, b0, pd), P(a0, b0, pd)], -z, name, "edge_bottom", mat)
    b.polygon([P(a0, b0, 0), P(a0, b1, 0), P(a0, b1, pd), P(a0, b0, pd)], -w.e1, name, "edge_a0", mat)
    b.polygon([P(a1, b0, 0), P(a1, b1, 0), P(a1, b1, pd), P(a1, b0, pd)], w.e1, name, "edge_a1", mat)


# --------------------------------------------------------------------------- lights


def blackbody_rgb(kelvin: float) -> tuple[float, float, float]:
    """Approximate linear RGB of a black body (Tanner Helland's fit), normalised to max 1."""
    t = kelvin / 100.0
    r = 255.0 if t <= 66 else 329.698727446 * (t - 60) ** -0.1332047592
    g = 99.4708025861 * np.log(t) - 161.1195681661 if t <= 66 else 288.1221695283 * (t - 60) ** -0.0755148492
    bl = 255.0 if t >= 66 else (0.0 if t <= 19 else 138.5177312231 * np.log(t - 10) - 305.0447927307)
    rgb = np.clip(np.array([r, g, bl]) / 255.0, 0, 1)
    lin = np.where(rgb <= 0.04045, rgb / 12.92, ((rgb + 0.055) / 1.055) ** 2.4)
    return tuple(float(x) for x in lin / lin.max())


# --------------------------------------------------------------------------- the generator


def _free_area_ok(room: _Room, H: float, min_area: float) -> bool:
    from .trajectory import free_space_grid

    grid = free_space_grid(room.footprint, [p for n, p in room.floor_items if n != "door_zone"])
    return grid.largest_component_area() >= min_area


def generate_layout(seed: int, kind: str | None = None) -> RoomLayout:
    """A random room for ``seed`` (deterministic). ``kind``: 'rect' | 'L' | None (random)."""
    rng = np.random.default_rng([int(seed), 0x51A7, 1])
    if kind is None:
        kind = "L" if rng.uniform() < 0.35 else "rect"
    if kind == "rect":
        W, D = rng.uniform(3.0, 8.0), rng.uniform(3.0, 8.0)
        cut_w = cut_d = 0.0
    elif kind == "L":
        W, D = rng.uniform(4.5, 8.0), rng.uniform(4.5, 8.0)
        cut_w, cut_d = W * rng.uniform(0.3, 0.5), D * rng.uniform(0.3, 0.5)
    else:
        raise ValueError(f"unknown room kind {kind!r}")
    H = rng.uniform(2.3, 3.5)
    footprint = _footprint(kind, W, D, cut_w, cut_d)
    walls = _walls_of(footprint)
    openings = _choose_openings(rng, walls, H)
    b = _Builder(rng)
    _build_shell(b, footprint, walls, openings, H)
    room = _Room(footprint, walls, openings, H)
    floor_area = polygon_area(footprint)
    min_free = max(1.5, 0.2 * floor_area)
    supports: list[_Support] = []

    def try_place(kind_: str, w: float, d: float, height: float, against_wall: bool, builder_fn) -> bool:
        for _ in range(30):
            if against_wall:
                wi = int(rng.integers(0, len(walls)))
                wall = walls[wi]
                if wall.length < w + 0.2:
                    continue
                a_c = rng.uniform(w / 2 + 0.05, wall.length - w / 2 - 0.05)
                center = wall.point(a_c, 0, d / 2)[:2]
                yaw = float(np.arctan2(wall.normal[1], wall.normal[0]) - np.pi / 2)
                blocked = False
                for o in openings:
                    if o.wall == wi and a_c - w / 2 < o.a1 + 0.05 and o.a0 - 0.05 < a_c + w / 2:
                        if o.kind == "door" or height > o.b0 - 0.03:
                            blocked = True
                if blocked:
                    continue
                poly = oriented_rect(center, (w / 2, d / 2), yaw)
                if not room.inside(poly, -1e-6) or not room.free(poly, 0.05):
                    continue
            else:
                center = np.array([rng.uniform(0, W), rng.uniform(0, D)])
                yaw = float(rng.uniform(0, 2 * np.pi)) if rng.uniform() < 0.4 else float(rng.integers(0, 4) * np.pi / 2)
                poly = oriented_rect(center, (w / 2, d / 2), yaw)
                if not room.inside(poly, 0.15) or not room.free(poly, 0.15):
                    continue
            name = b.new_object(kind_)
            room.floor_items.append((name, poly))
            if not _free_area_ok(room, H, min_free):
                room.floor_items.pop()
                b.objects.pop()
                return False
            n_faces, n_clutter = len(b.faces), len(b.clutter)
            sups = builder_fn(_Frame2(center, yaw), name)
            b.obstacles.append(Obstacle(name, poly, height))
            if against_wall:
                wall_a = (center - wall.origin[:2]) @ wall.e1[:2]
                room.wall_spans.append((wi, wall_a - w / 2, wall_a + w / 2, 0.0, height))
            supports.extend(sups or [])
            return True
        return False

    # big furniture against the walls, then free-standing pieces
    n_wall_items = int(np.clip(round(floor_area / 6 + rng.uniform(0, 2)), 1, 6))
    menu = ["shelf", "cabinet", "desk", "bed", "cabinet_tall", "shelf"]
    limits = {"bed": 1, "desk": 2}
    for _ in range(n_wall_items):
        what = str(rng.choice(menu))
        if sum(o.startswith(what + "_") for o in b.objects) >= limits.get(what, 99):
            continue
        if what == "shelf":
            w, d, h = rng.uniform(0.6, 1.2), rng.uniform(0.25, 0.4), min(rng.uniform(1.0, 2.0), H - 0.25)
            try_place("shelf", w, d, h, True, lambda f, n, w=w, d=d, h=h: _shelf(b, f, n, w, d, h))
        elif what in ("cabinet", "cabinet_tall"):
            tall = what == "cabinet_tall"
            w, d = rng.uniform(0.5, 1.5), rng.uniform(0.35, 0.6)
            h = min(rng.uniform(1.7, 2.1), H - 0.2) if tall else rng.uniform(0.5, 1.0)
            try_place("cabinet", w, d, h, True, lambda f, n, w=w, d=d, h=h: _cabinet(b, f, n, w, d, h))
        elif what == "desk":
            w, d, h = rng.uniform(1.0, 1.6), rng.uniform(0.55, 0.75), rng.uniform(0.72, 0.76)
            try_place("desk", w, d, h, True, lambda f, n, w=w, d=d, h=h: _desk(b, f, n, w, d, h))
        elif what == "bed" and floor_area > 12:
            w, L = (rng.uniform(0.9, 1.0) if rng.uniform() < 0.4 else rng.uniform(1.4, 1.8)), rng.uniform(1.9, 2.1)
            try_place("bed", w, L, 1.2, True, lambda f, n, w=w, L=L: _bed(b, f, n, w, L, 1.0))
    n_free = int(np.clip(round(floor_area / 12 + rng.uniform(0, 2)), 1, 4))
    for _ in range(n_free):
        r = rng.uniform()
        if r < 0.4:
            w, d, h = rng.uniform(0.8, 1.8), rng.uniform(0.6, 1.0), rng.uniform(0.7, 0.78)
            try_place("table", w, d, h, False, lambda f, n, w=w, d=d, h=h: _table(b, f, n, w, d, h))
        elif r < 0.6:
            n_s, tread, rise = int(rng.integers(2, 5)), rng.uniform(0.25, 0.32), rng.uniform(0.15, 0.2)
            w = rng.uniform(0.6, 1.2)
            try_place("steps", w, n_s * tread, n_s * rise, False,
                      lambda f, n, w=w, n_s=n_s, tread=tread, rise=rise: _steps(b, f, n, w, n_s, tread, rise, False))
        elif r < 0.75:
            w, L, hh = rng.uniform(0.3, 0.8), rng.uniform(0.3, 0.8), rng.uniform(0.1, 0.35)
            try_place("wedge", w, L, hh, False, lambda f, n, w=w, L=L, hh=hh: _wedge(b, f, n, w, L, hh))
        else:
            sx, sy, sz = rng.uniform(0.25, 0.6), rng.uniform(0.25, 0.6), rng.uniform(0.2, 0.5)
            try_place("boxes", sx, sy, sz + 0.3, False,
                      lambda f, n, sx=sx, sy=sy, sz=sz: _floor_boxes(b, f, n, sx, sy, sz))
    # non-planar clutter on the floor
    for _ in range(int(rng.integers(1, 4))):
        what = str(rng.choice(["plant", "ball", "blob", "vase"]))
        for _try in range(20):
            center = np.array([rng.uniform(0, W), rng.uniform(0, D)])
            if what == "plant":
                hgt = rng.uniform(0.5, 1.3)
                radius = 0.35 * hgt
            elif what == "ball":
                hgt = 2 * rng.uniform(0.1, 0.3)
                radius = hgt / 2
            elif what == "blob":
                radius = rng.uniform(0.2, 0.45)
                hgt = radius
            else:
                hgt, radius = rng.uniform(0.4, 0.8), rng.uniform(0.1, 0.18)
            poly = circle_polygon(center, radius * 1.3)
            if not room.inside(poly, 0.05) or not room.free(poly, 0.1):
                continue
            name = b.new_object(what)
            room.floor_items.append((name, poly))
            if not _free_area_ok(room, H, min_free):
                room.floor_items.pop()
                b.objects.pop()
                break
            frame = _Frame2(center, rng.uniform(0, 2 * np.pi))
            if what == "plant":
                parts, kinds = shapes.plant(rng, hgt)
                b.mesh(f"{name}_pot", shapes.merge([p for p, k in zip(parts, kinds) if k == "pot"]),
                       b.material("clutter", f"{name}_pot"), frame)
                b.mesh(f"{name}_leaves", shapes.merge([p for p, k in zip(parts, kinds) if k == "plant"]),
                       b.material("plant", f"{name}_leaves"), frame)
            elif what == "ball":
                b.mesh(name, shapes.sphere(radius, 24, 12), b.material("clutter", f"{name}_mat"), frame)
            elif what == "blob":
                b.mesh(name, shapes.blob(radius, rng, squash=rng.uniform(0.5, 0.9)), b.material("clutter", f"{name}_mat"),
                       frame)
            else:
                b.mesh(name, shapes.vase(rng, hgt, radius / 1.4), b.material("clutter", f"{name}_mat"), frame)
            b.obstacles.append(Obstacle(name, poly, hgt))
            break
    # small objects on the supports
    for sup in supports:
        frame = _Frame2(sup.center, sup.yaw, sup.z)
        if sup.clear < 0.08:
            continue
        if "board" in sup.name and rng.uniform() < 0.6:
            _books(b, sup, b.new_object("books"), sup.clear)
            continue
        placed: list[tuple[np.ndarray, float]] = []
        for _ in range(int(rng.integers(0, 4))):
            kind_ = str(rng.choice(["sphere", "blob", "vase", "can", "plant", "box", "laptop"],
                                   p=[0.15, 0.15, 0.15, 0.15, 0.1, 0.2, 0.1]))
            if kind_ == "laptop" and sup.clear < 0.3:
                continue
            r_est = 0.2 if kind_ in ("laptop", "box") else 0.12
            for _try in range(10):
                xy = rng.uniform(-1, 1, 2) * np.maximum(sup.half - r_est, 0.0)
                if all(np.linalg.norm(xy - p) > r + r_est + 0.02 for p, r in placed):
                    break
            else:
                continue
            if np.any(sup.half < r_est):
                continue
            name = b.new_object(kind_)
            r = _small_object(b, sup, frame, kind_, name, xy, sup.clear)
            if r is None:
                b.objects.pop()
                continue
            placed.append((xy, r))
    # wall items: pictures and panels
    for _ in range(int(rng.integers(1, 5))):
        what = "picture" if rng.uniform() < 0.65 else "panel"
        for _try in range(30):
            wi = int(rng.integers(0, len(walls)))
            wall = walls[wi]
            if what == "picture":
                fw, fh = rng.uniform(0.3, 1.2), rng.uniform(0.3, 0.9)
                bc = rng.uniform(1.2, 1.8)
                b0, b1 = bc - fh / 2, bc + fh / 2
            else:
                fw = rng.uniform(0.4, 1.5)
                if rng.uniform() < 0.4:
                    b0, b1 = 0.0, rng.uniform(0.6, 1.1)
                else:
                    b0 = rng.uniform(0.3, 1.2)
                    b1 = b0 + rng.uniform(0.3, 1.0)
            b1 = min(b1, H - 0.1)
            if wall.length < fw + 0.3 or b1 - b0 < 0.2:
                continue
            a0 = rng.uniform(0.15, wall.length - fw - 0.15)
            a1 = a0 + fw
            if not room.wall_span_free(wi, a0, a1, b0, b1):
                continue
            # keep clear of free-standing things near the wall (they stay >= 0.15 m away, items are < 4 cm deep)
            name = b.new_object(what)
            room.wall_spans.append((wi, a0, a1, b0, b1))
            (_picture if what == "picture" else _wall_panel)(b, wall, name, a0, a1, b0, b1)
            break
    # lights under the ceiling
    lights = []
    n_lights = int(np.clip(1 + floor_area // 12, 1, 4))
    watts_per_m2 = rng.uniform(8.0, 18.0)
    temp = rng.uniform(2700, 6500)
    for k in range(n_lights):
        for _try in range(50):
            p = np.array([rng.uniform(0.5, W - 0.5), rng.uniform(0.5, D - 0.5)])
            if points_in_polygon(p[None], room.edges)[0] and room.inside(circle_polygon(p, 0.3, 8), 0.3):
                if all(o.top_z < H - 0.4 or not points_in_polygon(p[None], polygon_edges(o.polygon))[0]
                       for o in b.obstacles):
                    break
        lights.append(Light(f"light_{k}", "AREA", np.array([p[0], p[1], H - 0.02]),
                            float(watts_per_m2 * floor_area / n_lights), blackbody_rgb(temp), float(rng.uniform(0.4, 1.2))))
    if rng.uniform() < 0.4:  # a warm point light (a lamp) somewhere at mid height
        p = np.array([rng.uniform(0.5, W - 0.5), rng.uniform(0.5, D - 0.5), rng.uniform(1.0, H - 0.5)])
        if points_in_polygon(p[None, :2], room.edges)[0]:
            lights.append(Light("lamp", "POINT", p, float(rng.uniform(30, 120)), blackbody_rgb(2700.0), 0.1))
    exposure = float(rng.uniform(-0.4, 0.5))
    look = str(rng.choice(["AgX - Base Contrast", "AgX - Medium High Contrast", "AgX - Punchy"]))

    # into the world: turn about z and shift; the floor stays at z = 0
    yaw = rng.uniform(0, 2 * np.pi)
    shift = rng.uniform(-2, 2, 2) - rotation_z(yaw)[:2, :2] @ np.array([W / 2, D / 2])
    world_from_room = np.eye(4)
    world_from_room[:3, :3] = rotation_z(yaw)
    world_from_room[:2, 3] = shift
    Rw, tw = world_from_room[:3, :3], world_from_room[:3, 3]
    for f in b.faces:
        f.origin = Rw @ f.origin + tw
        f.e1 = Rw @ f.e1
        f.e2 = Rw @ f.e2
    for c in b.clutter:
        c.vertices = c.vertices @ Rw.T + tw
    for L in lights:
        L.position = Rw @ L.position + tw
    for i, f in enumerate(b.faces):
        f.id = i + 1
    return RoomLayout(int(seed), kind, float(W), float(D), float(H), footprint, world_from_room, b.faces, b.clutter,
                      lights, b.materials, b.obstacles, openings, walls, exposure, b.objects, look)


# --------------------------------------------------------------------------- checks used by tests


def room_to_world_xy(layout: RoomLayout, xy: np.ndarray) -> np.ndarray:
    """(N, 2) room-frame floor points -> (N, 2) world."""
    T = layout.world_from_room
    return np.asarray(xy) @ T[:2, :2].T + T[:2, 3]


def world_to_room_xy(layout: RoomLayout, xy: np.ndarray) -> np.ndarray:
    """(N, 2) world floor points -> (N, 2) room frame."""
    T = layout.world_from_room
    return (np.asarray(xy) - T[:2, 3]) @ T[:2, :2]
