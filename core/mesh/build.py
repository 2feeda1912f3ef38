"""Planes -> low-poly polygon meshes: outline, simplification, snapping, triangulation, UVs."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import cv2
import numpy as np

from ..config import MeshConfig
from ..labels import ROOM_SURFACE_LABELS
from ..planes import Plane, PlaneMesh
from .basis import plane_basis
from .outline import HiddenCues, RasterOutline, support_outline
from .polygon import offset_ring, oriented, polygon_is_valid, signed_area
from .simplify import douglas_peucker_closed, simplify_ring
from .snap import PlanePolygon, snap_polygons
from .triangulate import triangulate_polygon
from .uv import texture_layout

log = logging.getLogger(__name__)

#: the simplification tolerance grows by this factor until the vertex cap is met
_TOLERANCE_GROWTH = 1.4
_MAX_TOLERANCE_STEPS = 10
#: a ring whose Douglas-Peucker simplification at a tolerance keeps more than this many times the
#: vertex cap is not regularised at that tolerance (the costly step, which merges edges but never
#: brings that many down to the cap); the tolerance grows at once
_DP_SKIP_FACTOR = 6
#: on vertical planes (walls), whose u axis is horizontal, a dominant edge direction within this
#: many degrees of horizontal is taken to be exactly horizontal (floor and ceiling lines)
_WALL_AXIS_PRIOR_DEG = 3.0
#: |normal_z| below this counts as a vertical plane
_VERTICAL_NZ = 0.1
#: points nearer a plane than this (metres) are neither in front of it nor behind it (its own
#: neighbourhood: touching planes, noise)
_FILL_MIN_GAP_M = 0.08
#: a room wall in front of a wall-labelled plane within this angle of parallel to it stops that
#: plane's filling down to the floor (the plane is recessed behind it: a window's back), degrees
_RECESS_MAX_ANGLE_DEG = 30.0
#: the main ceiling takes the floors' footprint (HiddenCues.footprint) when |normal_z| is at least
#: this (nearly horizontal: the floors' outlines then project straight up onto it)
_VERTICAL_FOOTPRINT_NZ = 0.98
#: at most this many keyframe cameras cast shadows onto a plane (spread evenly over the keyframes)
_MAX_SHADOW_CAMERAS = 24
#: an occluder point's shadow is used when it is at most this much larger than the point (points
#: near the camera cast large, coarse shadows)
_MAX_SHADOW_STRETCH = 2.5


def _bounding_rectangle(ring: np.ndarray) -> np.ndarray:
    box = cv2.boxPoints(cv2.minAreaRect(ring.astype(np.float32))).astype(float)
    return oriented(box, ccw=True)


def lowpoly_ring(contour: np.ndarray, config: MeshConfig, ccw: bool, axis_prior_deg: float = 0.0) -> np.ndarray:
    """Simplify a dense ring to at most ``config.max_polygon_vertices`` vertices, raising the
    tolerance from ``config.lowpoly_tolerance_m`` as needed (the bounding rectangle at worst)."""
    tol = config.lowpoly_tolerance_m
    ring = None
    for _ in range(_MAX_TOLERANCE_STEPS):
        if len(douglas_peucker_closed(contour, tol)) > _DP_SKIP_FACTOR * config.max_polygon_vertices:
            ring = None
            tol *= _TOLERANCE_GROWTH
            continue
        ring = simplify_ring(contour, tol, config.regularise_angle_deg, axis_prior_deg=axis_prior_deg)
        if ring is not None and len(ring) <= config.max_polygon_vertices:
            break
        tol *= _TOLERANCE_GROWTH
    if ring is None or len(ring) > config.max_polygon_vertices:
        ring = _bounding_rectangle(contour)
    return oriented(ring, ccw=ccw)


def lowpoly_polygon(outline: RasterOutline, config: MeshConfig,
                    axis_prior_deg: float = 0.0) -> tuple[np.ndarray, list[np.ndarray]]:
    """The outline as a low-poly polygon (outer CCW, holes CW), grown by half a raster cell so its
    edges lie on the edges of the support region rather than on its boundary cells' centres."""
    half = 0.5 * outline.cell_m
    outer = offset_ring(lowpoly_ring(outline.outer, config, ccw=True, axis_prior_deg=axis_prior_deg), half)
    holes = []
    for contour in sorted(outline.holes, key=lambda h: -abs(signed_area(h))):
        if len(holes) >= config.max_holes:
            break
        if abs(signed_area(contour)) < config.min_hole_area_m2:
            continue
        dp_vertices = len(douglas_peucker_closed(contour, config.lowpoly_tolerance_m))
        if dp_vertices > _DP_SKIP_FACTOR * config.max_polygon_vertices:
            continue  # it would not come down to the vertex cap (see lowpoly_ring)
        hole = simplify_ring(contour, config.lowpoly_tolerance_m, config.regularise_angle_deg,
                             axis_prior_deg=axis_prior_deg)
        if hole is None or len(hole) > config.max_polygon_vertices:
            continue
        hole = offset_ring(oriented(hole, ccw=False), half)
        if signed_area(hole) < 0 and polygon_is_valid(outer, holes + [hole]):
            holes.append(hole)
    return outer, holes


def _triangulated(poly: PlanePolygon) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    """(vertices (V, 2), faces (F, 3), rings: outer CCW then holes CW) of one polygon; holes that
    make the triangulation fail are dropped, smallest first."""
    holes = list(poly.holes)
    while True:
        try:
            verts2d, faces = triangulate_polygon(poly.outer, holes)
            break
        except ValueError:
            if not holes:
                raise
            holes = holes[:-1]  # drop the smallest hole and try again
    return verts2d, faces, [oriented(poly.outer, ccw=True)] + [oriented(h, ccw=False) for h in holes]


def polygon_mesh(poly: PlanePolygon, config: MeshConfig, more_parts: list[PlanePolygon] = ()) -> PlaneMesh:
    """Triangulate a plane polygon (and the other parts of the same plane, in the same basis) and
    lift it to 3-D with per-plane UVs (one texture layout over all parts)."""
    b = poly.basis
    verts2d, faces, rings = _triangulated(poly)
    more_outlines = []
    for part in more_parts:
        try:
            v2, f2, r2 = _triangulated(part)
        except ValueError:
            log.debug("plane %d: a part could not be triangulated, left out", poly.plane_id)
            continue
        if len(f2) == 0:
            continue
        faces = np.vstack([faces, f2 + len(verts2d)]) if len(faces) else f2
        verts2d = np.vstack([verts2d, v2])
        more_outlines.append([b.to_3d(r) for r in r2])
    layout = texture_layout(verts2d, config.texel_size_m, config.max_texture_px, config.texture_padding_px)
    return PlaneMesh(plane_id=poly.plane_id, vertices=b.to_3d(verts2d), faces=faces,
                     uv=layout.uv(verts2d), uv_metric=verts2d.astype(np.float64),
                     outline=[b.to_3d(r) for r in rings], more_outlines=more_outlines)


def _all_support_points(planes: list[Plane]) -> tuple[np.ndarray, np.ndarray]:
    """Every plane's support points (N, 3) world metres and the id of the plane each belongs to."""
    chunks = [np.asarray(p.points, float).reshape(-1, 3) for p in planes]
    if not chunks or not sum(len(c) for c in chunks):
        return np.zeros((0, 3)), np.zeros(0, np.int64)
    owner = np.concatenate([np.full(len(c), int(p.id), np.int64) for c, p in zip(chunks, planes)])
    return np.concatenate(chunks), owner


def _front_side(plane: Plane, camera_centres_m: np.ndarray | None) -> tuple[np.ndarray, float]:
    """(unit normal, offset) of ``plane`` turned so that most of the cameras ((K, 3) world metres) are
    on its positive side; without cameras, the normal's side (the fused surface's normals point into
    free space, towards the cameras)."""
    scale = np.linalg.norm(plane.normal)
    n, d = np.asarray(plane.normal, float) / scale, float(plane.offset) / scale
    if camera_centres_m is not None and len(camera_centres_m) and np.median(camera_centres_m @ n + d) < 0:
        n, d = -n, -d
    return n, d


def _solid_room_surfaces(planes: list[Plane], camera_centres_m: np.ndarray | None) -> frozenset:
    """Ids of the walls, floors and ceilings with every camera ((K, 3) world metres) in front of them:
    the room's bounding surfaces, which no camera sees behind (empty without cameras)."""
    if camera_centres_m is None or not len(camera_centres_m):
        return frozenset()
    cams = np.asarray(camera_centres_m, float).reshape(-1, 3)
    solid = set()
    for plane in planes:
        if plane.label in ("wall", "floor", "ceiling"):
            n, d = _front_side(plane, cams)
            if float((cams @ n + d).min()) > 0.0:
                solid.add(int(plane.id))
    return frozenset(solid)


def _camera_shadows(n: np.ndarray, d: float, basis, occluders_m: np.ndarray,
                    camera_centres_m: np.ndarray) -> list[np.ndarray] | None:
    """Per camera in front of the plane ``n . x + d = 0`` (``n`` towards the cameras), the shadow
    that the ``occluders_m`` points (M, 3) in front of the plane cast onto it: their central
    projections from the camera centre, (K, 2) plane metres (empty where nothing stands between that
    camera and the plane). At most ``_MAX_SHADOW_CAMERAS`` cameras, spread over the keyframes. None
    when no camera is in front of the plane."""
    cams = np.asarray(camera_centres_m, float).reshape(-1, 3)
    cam_signed = cams @ n + d
    front = cam_signed > _FILL_MIN_GAP_M
    cams, cam_signed = cams[front], cam_signed[front]
    if not len(cams):
        return None
    if len(cams) > _MAX_SHADOW_CAMERAS:
        pick = np.round(np.linspace(0, len(cams) - 1, _MAX_SHADOW_CAMERAS)).astype(np.int64)
        cams, cam_signed = cams[pick], cam_signed[pick]
    x_signed = occluders_m @ n + d
    shadows = []
    for c, c_signed in zip(cams, cam_signed):
        # the ray c -> x meets the plane at c + t (x - c), t = c_signed / (c_signed - x_signed) >= 1
        ok = x_signed <= c_signed * (1.0 - 1.0 / _MAX_SHADOW_STRETCH)
        t = c_signed / (c_signed - x_signed[ok])
        shadows.append(basis.to_2d(c + t[:, None] * (occluders_m[ok] - c)))
    return shadows


def _hidden_cues(plane: Plane, basis, support_2d: np.ndarray, points: np.ndarray, owner: np.ndarray,
                 room: "_RoomFacts", reach_m: float, camera_centres_m: np.ndarray | None,
                 bridge_m: float = 0.0) -> HiddenCues | None:
    """The ``HiddenCues`` of ``plane`` from the other planes' support ``points`` (N, 3) world metres
    (``owner``: their plane ids) up to ``reach_m`` in front of it and behind it, and from the
    cameras ((K, 3) world metres, which also tell the plane's front side); ``bridge_m`` for a floor,
    ceiling or wall (``HiddenCues.bridge_m``); None when off."""
    if reach_m <= 0 or len(points) == 0:
        return None
    n, d = _front_side(plane, camera_centres_m)
    signed = points @ n + d
    other = owner != int(plane.id)
    front = other & (signed > _FILL_MIN_GAP_M) & (signed <= reach_m)
    behind = other & (signed < -_FILL_MIN_GAP_M) & (signed >= -reach_m)
    cues = HiddenCues(in_front=basis.to_2d(points[front]), behind=basis.to_2d(points[behind]),
                      bridge_m=bridge_m if plane.label in ROOM_SURFACE_LABELS else 0.0)
    if int(plane.id) == room.main_ceiling_id and len(room.floor_cells_m) and abs(n[2]) >= _VERTICAL_FOOTPRINT_NZ:
        below = room.floor_cells_m[room.floor_cells_m @ n + d > 0]
        below = below[~_beyond_walls(below, points, owner, room.walls)]
        if len(below):
            cues.footprint = basis.to_2d(below)
    furniture = front & ~np.isin(owner, list(room.boundary_normals))
    if camera_centres_m is not None and len(camera_centres_m) and furniture.any():
        cues.shadows = _camera_shadows(n, d, basis, points[furniture], camera_centres_m)
    if plane.label == "wall" and cues.shadows is not None:
        cues.v_range_m = _wall_fill_range(basis, support_2d, room.floor_z, room.ceiling_z)
        parallel_walls = [i for i, m in room.boundary_normals.items()
                          if abs(float(m @ n)) >= np.cos(np.radians(_RECESS_MAX_ANGLE_DEG))]
        recessed = front & np.isin(owner, parallel_walls)
        cues.recessed = basis.to_2d(points[recessed])
    return cues


@dataclass
class _RoomFacts:
    """What the hidden-part filling needs to know about the room: the unit normals of the planes that
    bound it (floor, ceiling, walls) by plane id, and the heights of its floor and ceiling (world z,
    metres; None where there is none)."""

    boundary_normals: dict[int, np.ndarray]
    floor_z: float | None
    ceiling_z: float | None
    #: the ceiling with the most support, the one that spans the floors' outline (None: no ceiling;
    #: a small second ceiling is often a wrong one, and a higher one would be hidden by the first)
    main_ceiling_id: int | None = None
    #: the planes labelled wall: (id, unit normal towards the cameras, offset)
    walls: list[tuple[int, np.ndarray, float]] = field(default_factory=list)
    #: (F, 3) world metres: the cell centres of the floors' outlines (their kept parts, with what was
    #: filled as hidden), the room's footprint for the ceilings; set once the floors are outlined
    floor_cells_m: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))

    @classmethod
    def of(cls, planes: list[Plane]) -> "_RoomFacts":
        # planes that bound the room hide what lies beyond them, which is no part of the planes they meet
        # (the floor outside an L-shaped room's inner corner): only the other planes cast shadows
        bounding = [p for p in planes if p.label in ROOM_SURFACE_LABELS]
        normals = {int(p.id): np.asarray(p.normal, float) / np.linalg.norm(p.normal) for p in bounding}
        floor_z, ceiling_z = _room_heights(planes)
        ceilings = [p for p in planes if p.label == "ceiling"]
        main = max(ceilings, key=lambda p: len(p.points)).id if ceilings else None
        return cls(normals, floor_z, ceiling_z, None if main is None else int(main))


def _room_heights(planes: list[Plane]) -> tuple[float | None, float | None]:
    """World z (metres) of the lowest floor and the highest ceiling among ``planes`` (by label;
    None where there is none)."""
    def height(p: Plane) -> float:
        n = np.asarray(p.normal, float)
        return -float(p.offset) / float(n[2])

    floors = [height(p) for p in planes if p.label == "floor" and abs(p.normal[2]) > 0.5]
    ceilings = [height(p) for p in planes if p.label == "ceiling" and abs(p.normal[2]) > 0.5]
    return (min(floors) if floors else None), (max(ceilings) if ceilings else None)


def _wall_fill_range(basis, points_2d: np.ndarray, floor_z: float | None,
                     ceiling_z: float | None) -> tuple[float, float] | None:
    """(v_low, v_high) plane metres of a wall's floor and ceiling lines (its v axis points up; the
    support's own bottom or top where the room has no floor or ceiling); None with neither."""
    if (floor_z is None and ceiling_z is None) or basis.v_axis[2] < 0.9:
        return None

    def v_at(z: float) -> float:
        return (z - basis.origin[2]) / basis.v_axis[2]

    low = v_at(floor_z) if floor_z is not None else float(points_2d[:, 1].min())
    high = v_at(ceiling_z) if ceiling_z is not None else float(points_2d[:, 1].max())
    return low, high


def _beyond_walls(cells_m: np.ndarray, points: np.ndarray, owner: np.ndarray,
                  walls: list[tuple[int, np.ndarray, float]]) -> np.ndarray:
    """(F,) bool: the cells (F, 3) world metres that lie behind a wall ((id, unit normal towards the
    cameras, offset)), more than _FILL_MIN_GAP_M on its far side, within its extent along itself (its
    support's ``points``, plus that gap): outside the room, where a floor's outline ran past the wall.
    A wall's plane bounds nothing beyond its ends (an L-shaped room's other arm lies behind an inner
    wall's plane, past its end)."""
    out = np.zeros(len(cells_m), bool)
    for wall_id, n, d in walls:
        pts = points[owner == wall_id]
        if len(pts) < 3:
            continue
        along = np.array([-n[1], n[0], 0.0])
        along /= max(float(np.linalg.norm(along)), 1e-9)
        u_wall, u_cells = pts @ along, cells_m @ along
        within = (u_cells >= u_wall.min() - _FILL_MIN_GAP_M) & (u_cells <= u_wall.max() + _FILL_MIN_GAP_M)
        out |= within & (cells_m @ n + d < -_FILL_MIN_GAP_M)
    return out


def _outline_cells_m(outlines: list[tuple]) -> np.ndarray:
    """(F, 3) world metres: the centres of every other cell (in both directions) of the rasters of
    ``outlines`` ((PlaneBasis, RasterOutline) pairs: the main part and the kept parts)."""
    chunks = []
    for basis, outline in outlines:
        for part in [outline] + outline.parts:
            rows, cols = np.nonzero(part.mask[::2, ::2])
            uv = part.origin_m + (np.stack([cols, rows], 1) * 2 + 0.5) * part.cell_m
            chunks.append(basis.to_3d(uv))
    return np.concatenate(chunks) if chunks else np.zeros((0, 3))


def build_plane_meshes(planes: list[Plane], config: MeshConfig,
                       camera_centres_m: np.ndarray | None = None,
                       context: list[Plane] | None = None) -> list[PlaneMesh]:
    """One low-poly, triangulated, UV-mapped mesh per plane (planes with fewer than 3 support
    points are skipped). Vertices in world metres; faces counter-clockwise seen from the normal.
    ``camera_centres_m`` (K, 3): the keyframe cameras, which tell each plane's front side for the
    filling of hidden parts (``config.fill_hidden_m``). ``context``: the other planes of the map
    when only some of them are meshed (a live update): they hide and show through like meshed
    planes, but get no mesh (snapping is among the meshed planes only)."""
    polys = []
    meshed_ids = {int(p.id) for p in planes}
    others = [p for p in (context or []) if int(p.id) not in meshed_ids]
    all_points, owner = _all_support_points(list(planes) + others)
    room = _RoomFacts.of(list(planes) + others)
    room.walls = [(int(p.id), *_front_side(p, camera_centres_m)) for p in list(planes) + others if p.label == "wall"]

    def outline_of(plane: Plane):
        pts = np.asarray(plane.points, float).reshape(-1, 3)
        if len(pts) < 3 or not np.isfinite(plane.normal).all() or not np.linalg.norm(plane.normal) > 0:
            return None
        basis = plane_basis(plane.normal, plane.offset)
        pts_2d = basis.to_2d(pts)
        hidden = _hidden_cues(plane, basis, pts_2d, all_points, owner, room, config.fill_hidden_m, camera_centres_m,
                              config.bridge_room_gaps_m)
        outline = support_outline(pts_2d, config.support_spacing_m, config.close_gaps_m,
                                  config.min_hole_area_m2, config.min_part_area_m2, hidden)
        if outline is None:
            log.debug("plane %d: too few support points for an outline", plane.id)
            return None
        return basis, outline

    # the floors first: their outlines are the main ceiling's footprint (when it is meshed here, the
    # context's floors count too; they are outlined only then)
    outlines = {int(p.id): outline_of(p) for p in planes if p.label == "floor"}
    if any(int(p.id) == room.main_ceiling_id for p in planes):
        floors = list(outlines.values()) + [outline_of(p) for p in others if p.label == "floor"]
        room.floor_cells_m = _outline_cells_m([o for o in floors if o is not None])
    outlines.update({int(p.id): outline_of(p) for p in planes if p.label != "floor"})
    for plane in planes:
        if outlines.get(int(plane.id)) is None:
            continue
        basis, outline = outlines[int(plane.id)]
        prior = _WALL_AXIS_PRIOR_DEG if abs(basis.normal[2]) < _VERTICAL_NZ else 0.0
        for part in [outline] + outline.parts:  # the main part first
            outer, holes = lowpoly_polygon(part, config, prior)
            polys.append(PlanePolygon(int(plane.id), basis, outer, holes))
    if config.snap_distance_m > 0:
        polys = snap_polygons(polys, config.snap_distance_m, config.snap_min_angle_deg, config.max_polygon_vertices,
                              config.snap_through_m, _solid_room_surfaces(planes, camera_centres_m))
    parts_of: dict[int, list[PlanePolygon]] = {}
    for poly in polys:
        parts_of.setdefault(poly.plane_id, []).append(poly)
    meshes = []
    for plane_id, parts in parts_of.items():
        mesh = polygon_mesh(parts[0], config, parts[1:])
        if len(mesh.faces) == 0:
            log.debug("plane %d: degenerate outline, no mesh", plane_id)
            continue
        meshes.append(mesh)
    return meshes
