"""Plane meshing: outlines, low-poly simplification, snapping, triangulation, UVs."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import assume, given, settings, strategies as st

from planarrecon_blender.core.config import MeshConfig
from planarrecon_blender.core.mesh.basis import plane_basis
from planarrecon_blender.core.mesh.build import build_plane_meshes
from planarrecon_blender.core.mesh.outline import support_outline
from planarrecon_blender.core.mesh.polygon import (points_in_polygon, polygon_area, polygon_is_valid,
                                                     signed_area)
from planarrecon_blender.core.mesh.simplify import simplify_ring
from planarrecon_blender.core.mesh.triangulate import triangulate_polygon
from planarrecon_blender.core.mesh.uv import build_atlas
from planarrecon_blender.core.planes import Plane
from tests.scenes import Quad, room_scene


def quad_points(q: Quad, spacing: float = 0.04, jitter: float = 0.0, rng=None,
                holes: list[tuple[float, float, float, float]] = (),
                trim: tuple[float, float, float, float] = (0, 0, 0, 0)) -> np.ndarray:
    """Support points on a quad, one per ``spacing`` (voxel-centre grid), metres. ``holes``:
    (a0, a1, b0, b1) rectangles in the quad's (u, v) metres left empty; ``trim``: metres left
    empty at the (a-low, a-high, b-low, b-high) sides."""
    a = np.arange(spacing / 2 + trim[0], q.size_u - trim[1], spacing)
    b = np.arange(spacing / 2 + trim[2], q.size_v - trim[3], spacing)
    A, B = (x.ravel() for x in np.meshgrid(a, b))
    if jitter:
        A = A + rng.normal(0, jitter, A.shape)
        B = B + rng.normal(0, jitter, B.shape)
    keep = np.ones(len(A), bool)
    for a0, a1, b0, b1 in holes:
        keep &= ~((A > a0) & (A < a1) & (B > b0) & (B < b1))
    A, B = A[keep], B[keep]
    return (q.origin + A[:, None] * q.u_axis + B[:, None] * q.v_axis).astype(np.float32)


def planes_from_quads(quads: list[Quad], spacing: float = 0.04, jitter: float = 0.0, seed: int = 0,
                      holes: dict[int, list] | None = None, trims: dict[int, tuple] | None = None) -> list[Plane]:
    """Planes with support points sampled on each quad (as a reconstruction would give them)."""
    rng = np.random.default_rng(seed)
    planes = []
    for q in quads:
        pts = quad_points(q, spacing, jitter, rng, (holes or {}).get(q.plane_id, ()),
                          (trims or {}).get(q.plane_id, (0, 0, 0, 0)))
        planes.append(Plane(q.plane_id, q.normal, q.offset, pts, float(len(pts))))
    return planes


def floor_quad(w: float, d: float, angle_deg: float = 0.0, z: float = 0.0) -> Quad:
    t = np.radians(angle_deg)
    u = np.array([np.cos(t), np.sin(t), 0.0])
    v = np.array([-np.sin(t), np.cos(t), 0.0])
    return Quad(1, np.array([0.3, -0.2, z]), u, v, w, d, np.zeros((8, 8, 3), np.uint8))


@pytest.mark.parametrize("angle_deg,jitter", [(0, 0.0), (30, 0.0), (7, 0.01), (0, 0.012)])
def test_rectangle_stays_four_vertices(angle_deg, jitter):
    q = floor_quad(2.4, 1.6, angle_deg)
    plane = planes_from_quads([q], jitter=jitter, seed=3)[0]
    (mesh,) = build_plane_meshes([plane], MeshConfig())
    outer = mesh.outline[0]
    assert len(outer) == 4 and len(mesh.outline) == 1
    assert len(mesh.faces) == 2
    # square corners and the true extent within about a centimetre (points stop 2 cm short of the edge)
    e = np.roll(outer, -1, axis=0) - outer
    cosines = np.abs((e * np.roll(e, -1, axis=0)).sum(1)) / np.linalg.norm(e, axis=1) / np.linalg.norm(np.roll(e, -1, axis=0), axis=1)
    assert cosines.max() < 1e-6
    assert abs(mesh.area - 2.4 * 1.6) < 0.04 * (2.4 + 1.6) * 2 * 0.5


def test_l_shape_keeps_its_six_square_corners():
    q = floor_quad(3.0, 2.0)
    pts = quad_points(q, holes=[(1.8, 9, 1.1, 9)])
    (mesh,) = build_plane_meshes([Plane(1, q.normal, q.offset, pts)], MeshConfig())
    outer = mesh.outline[0]
    assert len(outer) == 6
    assert abs(mesh.area - (3.0 * 2.0 - 1.2 * 0.9)) < 0.05


def test_large_noisy_plane_fits_the_vertex_cap():
    rng = np.random.default_rng(0)
    # a disc: no straight edges at all, the tolerance must grow until 16 vertices suffice
    r = np.sqrt(rng.uniform(0, 1, 6000)) * 1.5
    t = rng.uniform(0, 2 * np.pi, 6000)
    pts = np.stack([r * np.cos(t), r * np.sin(t), np.full_like(r, 0.5)], axis=1).astype(np.float32)
    (mesh,) = build_plane_meshes([Plane(4, np.array([0, 0, 1.0]), -0.5, pts)], MeshConfig())
    assert 3 <= len(mesh.outline[0]) <= 16
    assert abs(mesh.area - np.pi * 1.5 ** 2) < 0.1 * np.pi * 1.5 ** 2


def test_wall_with_window_gives_one_hole_that_triangles_do_not_cover():
    quads = room_scene(seed=0, table=False)
    wall = next(q for q in quads if abs(q.normal[1]) > 0.9)
    window = (1.0, 2.2, 0.9, 1.8)
    plane = planes_from_quads([wall], holes={wall.plane_id: [window]})[0]
    (mesh,) = build_plane_meshes([plane], MeshConfig())
    assert len(mesh.outline) == 2  # outer + one hole
    assert len(mesh.outline[0]) == 4 and len(mesh.outline[1]) == 4
    b = plane_basis(plane.normal, plane.offset)
    # sample the window: no triangle covers it
    rng = np.random.default_rng(1)
    a = rng.uniform(window[0] + 0.05, window[1] - 0.05, 500)
    c = rng.uniform(window[2] + 0.05, window[3] - 0.05, 500)
    inside_window = b.to_2d(wall.origin + a[:, None] * wall.u_axis + c[:, None] * wall.v_axis)
    v2 = b.to_2d(mesh.vertices)
    tri = v2[mesh.faces]
    covered = np.zeros(len(inside_window), bool)
    for t in tri:
        d = [(t[(k + 1) % 3, 0] - t[k, 0]) * (inside_window[:, 1] - t[k, 1]) -
             (t[(k + 1) % 3, 1] - t[k, 1]) * (inside_window[:, 0] - t[k, 0]) for k in range(3)]
        covered |= (d[0] >= 0) & (d[1] >= 0) & (d[2] >= 0)
    assert not covered.any()
    # and the wall around it is covered: area = wall - window (within the sampling's half voxel)
    expect = wall.size_u * wall.size_v - (window[1] - window[0]) * (window[3] - window[2])
    assert abs(mesh.area - expect) / expect < 0.03


def test_snapping_closes_a_gap_between_wall_and_floor():
    quads = room_scene(seed=0, table=False)
    floor = next(q for q in quads if q.normal[2] > 0.9)
    wall = next(q for q in quads if q.normal[1] > 0.9)  # the y = 0 wall
    # the wall's support stops 6 cm above the floor, the floor's 5 cm before the wall
    assert np.allclose(floor.origin, 0) and np.allclose(wall.origin, 0)  # both start at the corner
    trims = {wall.plane_id: (0.06, 0, 0, 0) if abs(wall.u_axis[2]) > 0.9 else (0, 0, 0.06, 0),
             floor.plane_id: (0.05, 0, 0, 0) if abs(floor.u_axis[1]) > 0.9 else (0, 0, 0.05, 0)}
    planes = planes_from_quads([floor, wall], trims=trims)
    unsnapped = build_plane_meshes(planes, MeshConfig(snap_distance_m=0.0))
    snapped = build_plane_meshes(planes, MeshConfig())
    for meshes, should_meet in ((unsnapped, False), (snapped, True)):
        fm, wm = meshes
        wall_bottom = wm.vertices[:, 2].min()
        floor_near_wall = fm.vertices[:, 1].min()
        meets = abs(wall_bottom) < 1e-6 and abs(floor_near_wall) < 1e-6
        assert meets == should_meet, (wall_bottom, floor_near_wall)
    # the snapped wall's bottom corners lie on the floor polygon's edge
    fm, wm = snapped
    bottom = wm.vertices[np.abs(wm.vertices[:, 2]) < 1e-6]
    assert len(bottom) == 2
    fb = plane_basis(planes[0].normal, planes[0].offset)
    from planarrecon_blender.core.mesh.polygon import distance_to_rings
    assert distance_to_rings(fb.to_2d(bottom), [fb.to_2d(fm.outline[0])]).max() < 0.05


def test_room_corners_are_exact_triple_points():
    quads = room_scene(seed=2)
    meshes = build_plane_meshes(planes_from_quads(quads, jitter=0.008, seed=5), MeshConfig())
    assert len(meshes) == len(quads)
    by_id = {q.plane_id: q for q in quads}
    for m in meshes:
        q = by_id[m.plane_id]
        corners = np.array([q.origin + a * q.u_axis + b * q.v_axis for a in (0, q.size_u) for b in (0, q.size_v)])
        assert len(m.outline[0]) == 4, m.plane_id
        d = np.linalg.norm(m.outline[0][:, None] - corners[None], axis=-1).min(axis=1)
        assert d.max() < 1e-6, (m.plane_id, d)
        assert np.abs(m.vertices @ q.normal + q.offset).max() < 1e-9  # on the plane


def test_every_large_plane_is_one_polygon_of_at_most_16_vertices():
    quads = room_scene(seed=4)
    meshes = build_plane_meshes(planes_from_quads(quads, jitter=0.01, seed=1), MeshConfig())
    for m in meshes:
        if m.area > 0.25:
            assert len(m.outline[0]) <= 16
            assert polygon_is_valid(*_rings_2d(m))


def _rings_2d(mesh):
    n = np.cross(mesh.vertices[mesh.faces[0, 1]] - mesh.vertices[mesh.faces[0, 0]],
                 mesh.vertices[mesh.faces[0, 2]] - mesh.vertices[mesh.faces[0, 0]])
    n /= np.linalg.norm(n)
    b = plane_basis(n, -float(n @ mesh.vertices[0]))
    rings = [b.to_2d(r) for r in mesh.outline]
    return rings[0], rings[1:]


def _random_polygon(draw_values, n: int, holes: int):
    """A star-shaped polygon around the origin and up to ``holes`` small square holes."""
    radii, jitter = draw_values
    angles = np.sort(np.linspace(0, 2 * np.pi, n, endpoint=False) + jitter[:n] * (np.pi / n) * 0.5)
    r = 1.5 + 1.5 * radii[:n]
    outer = np.stack([r * np.cos(angles), r * np.sin(angles)], axis=1)
    hole_list = []
    for k in range(holes):
        c = 0.35 * np.array([np.cos(2 * np.pi * k / max(holes, 1)), np.sin(2 * np.pi * k / max(holes, 1))])
        s = 0.1
        hole_list.append(c + np.array([[-s, -s], [-s, s], [s, s], [s, -s]]))  # clockwise
    return outer, hole_list


@settings(max_examples=40, deadline=None)
@given(n=st.integers(3, 24), holes=st.integers(0, 3),
       radii=st.lists(st.floats(0, 1), min_size=24, max_size=24),
       jitter=st.lists(st.floats(-1, 1), min_size=24, max_size=24))
def test_triangulation_area_equals_polygon_area_without_degenerate_triangles(n, holes, radii, jitter):
    outer, hole_list = _random_polygon((np.array(radii), np.array(jitter)), n, holes)
    assume(polygon_is_valid(outer, hole_list))
    verts, faces = triangulate_polygon(outer, hole_list)
    assert len(verts) == n + 4 * holes  # no added vertices
    assert len(faces) == n + 4 * holes - 2 + 2 * holes  # Euler: every vertex used, one face per ear
    a, b, c = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    area = 0.5 * ((b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0]))
    assert (area > 1e-9).all()  # counter-clockwise, none degenerate
    assert abs(area.sum() - polygon_area(outer, hole_list)) < 1e-9 * max(1.0, area.sum())
    # triangles lie inside the polygon (their centroids are) and so, with equal area, do not overlap
    assert points_in_polygon((a + b + c) / 3, outer, hole_list).all()


def test_triangulation_prefers_well_shaped_triangles():
    # a long thin hexagon: the constrained Delaunay result avoids needle triangles from one fan
    outer = np.array([[0, 0], [2, -0.3], [4, 0], [4, 1], [2, 1.3], [0, 1]], float)
    verts, faces = triangulate_polygon(outer)
    tri = verts[faces]

    def min_angle(t):
        angs = []
        for k in range(3):
            u, v = t[(k + 1) % 3] - t[k], t[(k + 2) % 3] - t[k]
            angs.append(np.degrees(np.arccos(np.clip(u @ v / np.linalg.norm(u) / np.linalg.norm(v), -1, 1))))
        return min(angs)
    assert min(min_angle(t) for t in tri) > 15


def test_uvs_are_in_the_unit_square_at_the_texel_size():
    cfg = MeshConfig(texel_size_m=0.02, max_texture_px=256)
    meshes = build_plane_meshes(planes_from_quads(room_scene(seed=0)), cfg)
    for m in meshes:
        assert m.uv.dtype == np.float32 and m.uv.shape == (len(m.vertices), 2)
        assert m.uv.min() >= 0 and m.uv.max() <= 1
        # metric uv spans the polygon: uv scale = texel size x image size (capped at 256 px)
        span_m = np.ptp(m.uv_metric, axis=0)
        span_uv = np.ptp(m.uv.astype(float), axis=0)
        size_px = span_m / span_uv / max(cfg.texel_size_m, span_m.max() / (256 - 2 * cfg.texture_padding_px))
        assert (size_px <= 256 + 1e-6).all()


def test_atlas_keeps_texel_density_and_uvs_in_range():
    meshes = build_plane_meshes(planes_from_quads(room_scene(seed=0)), MeshConfig(texel_size_m=0.02))
    rng = np.random.default_rng(0)
    for m in meshes:  # per-plane images of the layout's size
        w = int(round(np.ptp(m.uv_metric[:, 0]) / np.ptp(m.uv[:, 0].astype(float)) / 0.02))
        h = int(round(np.ptp(m.uv_metric[:, 1]) / np.ptp(m.uv[:, 1].astype(float)) / 0.02))
        m.image = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
    atlas = build_atlas(meshes, padding_px=4)
    H, W = atlas.image.shape[:2]
    for m, vmap, faces, uv in zip(meshes, atlas.vertex_maps, atlas.faces, atlas.uvs):
        assert uv.min() >= 0 and uv.max() <= 1
        assert len(faces) == len(m.faces)
        # same scale: atlas pixels per metre == plane image pixels per metre
        span_px = np.ptp(uv.astype(float) * [W, H], axis=0)
        assert np.allclose(span_px, np.ptp(m.uv_metric[vmap], axis=0) / 0.02, rtol=0.02)
        # the texels were copied: points inside the first triangle show the same texel in both
        lam = rng.dirichlet(np.ones(3), 20)
        tri = faces[0]
        src_uv = lam @ m.uv[vmap][tri].astype(float)
        dst_uv = lam @ uv[tri].astype(float)
        h, w = m.image.shape[:2]
        src = m.image[((1 - src_uv[:, 1]) * h).astype(int), (src_uv[:, 0] * w).astype(int)]
        dst = atlas.image[((1 - dst_uv[:, 1]) * H).astype(int), (dst_uv[:, 0] * W).astype(int)]
        assert np.abs(src.astype(int) - dst.astype(int)).max() <= 1


def test_outline_and_simplify_directly():
    q = floor_quad(1.0, 1.0)
    b = plane_basis(q.normal, q.offset)
    outline = support_outline(b.to_2d(quad_points(q)))
    assert outline is not None and outline.holes == []
    ring = simplify_ring(outline.outer, 0.03)
    assert len(ring) == 4 and signed_area(ring) > 0
    assert support_outline(np.zeros((2, 2))) is None


def test_degenerate_planes_are_skipped():
    cfg = MeshConfig()
    line = np.stack([np.linspace(0, 1, 30), np.zeros(30), np.zeros(30)], axis=1).astype(np.float32)
    planes = [Plane(1, np.array([0, 0, 1.0]), 0.0, line[:2]),
              Plane(2, np.array([0, 0, 0.0]), 0.0, line)]
    assert build_plane_meshes(planes, cfg) == []


def test_a_support_in_parts_keeps_every_large_part_in_one_mesh():
    """A floor seen on both sides of a bed: two rectangles 1 m apart, plus a speck too small to keep.
    One mesh holds both rectangles (4 corners each) with one texture layout; the speck is dropped."""
    from planarrecon_blender.core.io.export import planes_json_dict
    from planarrecon_blender.core.texture.bake import _plane_texels

    q = floor_quad(3.0, 1.6)
    pts = quad_points(q, holes=[(1.2, 2.2, -1, 2)])               # a 1 m strip across it left empty
    speck = q.origin + 2.9 * q.u_axis + 1.5 * q.v_axis + 0.04 * np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]])
    plane = Plane(1, q.normal, q.offset, np.vstack([pts, speck]).astype(np.float32), float(len(pts)))
    (mesh,) = build_plane_meshes([plane], MeshConfig())
    assert len(mesh.outline) == 1 and len(mesh.outline[0]) == 4
    assert len(mesh.more_outlines) == 1 and len(mesh.more_outlines[0]) == 1 and len(mesh.more_outlines[0][0]) == 4
    assert mesh.area == pytest.approx(2.0 * 1.6, abs=0.15)      # both parts, 1.2 m + 0.8 m wide
    assert len(mesh.faces) == 4 and mesh.uv.min() >= 0 and mesh.uv.max() <= 1
    # only the largest part with the part threshold off (the former behaviour)
    (main_only,) = build_plane_meshes([plane], MeshConfig(min_part_area_m2=1e9))
    assert not main_only.more_outlines and main_only.area == pytest.approx(1.2 * 1.6, abs=0.1)
    # the baked texture covers both parts, not the gap between them
    texels = _plane_texels(mesh, MeshConfig(texel_size_m=0.02))
    covered = int(texels.mask.sum()) * 0.02 ** 2
    assert 2.0 * 1.6 * 0.95 < covered < 2.0 * 1.6 * 1.25, covered
    # planes.json: the main part as boundary, the other under parts
    class Result:
        planes, keyframe_indices, world_from_input, config, timings = [plane], [], np.eye(4), {}, {}
    js = planes_json_dict(Result(), [mesh], "core.mesh")
    (entry,) = js["planes"]
    assert len(entry["boundary"]) == 4 and len(entry["parts"]) == 1 and len(entry["parts"][0]["boundary"]) == 4


def test_outline_parts_largest_first_and_small_ones_dropped():
    sq = lambda x0, side: np.stack(np.meshgrid(np.arange(x0, x0 + side, 0.04), np.arange(0, side, 0.04)), -1).reshape(-1, 2)
    pts = np.vstack([sq(0.0, 0.7), sq(2.0, 1.0), sq(4.0, 0.2)])    # 0.49, 1.0 and 0.04 m2
    o = support_outline(pts, 0.04, min_part_area_m2=0.15)
    assert o.area_m2 == pytest.approx(1.0, rel=0.1) and len(o.parts) == 1
    assert o.parts[0].area_m2 == pytest.approx(0.49, rel=0.15)
    assert o.dropped_area_m2 == pytest.approx(0.04, rel=0.5)
    o = support_outline(pts, 0.04)
    assert not o.parts and o.dropped_area_m2 == pytest.approx(0.53, rel=0.15)


def test_parts_of_a_plane_hidden_by_other_planes_are_filled_but_openings_seen_through_stay():
    """A floor whose middle lies under a bed (the bed top 0.5 m above it): the floor is one polygon
    under the bed too. The same gap with nothing above it stays a gap; a doorway in a wall with a
    table in front of it stays open where the room behind was seen through it."""
    up = floor_quad(4.0, 3.0)
    floor_pts = quad_points(up, holes=[(1.0, 3.0, 0.5, 2.0)])            # 2 x 1.5 m hidden by the bed
    bed = Quad(2, up.origin + np.array([1.0, 0.5, 0.5]), up.u_axis, up.v_axis, 2.0, 1.5, np.zeros((8, 8, 3), np.uint8))
    floor = Plane(1, up.normal, up.offset, floor_pts, float(len(floor_pts)))
    bed_plane = planes_from_quads([bed])[0]
    meshes = {m.plane_id: m for m in build_plane_meshes([floor, bed_plane], MeshConfig())}
    assert len(meshes[1].outline) == 1 and not meshes[1].more_outlines        # no hole left
    assert meshes[1].area == pytest.approx(4.0 * 3.0, rel=0.03)
    (alone,) = build_plane_meshes([floor], MeshConfig())                         # nothing above: the hole stays
    assert alone.area == pytest.approx(4.0 * 3.0 - 2.0 * 1.5, rel=0.04)
    (off,) = [m for m in build_plane_meshes([floor, bed_plane], MeshConfig(fill_hidden_m=0.0)) if m.plane_id == 1]
    assert off.area == pytest.approx(alone.area, rel=1e-6)
    # a wall (facing -y, the room at y < 3) with a 1 x 2 m doorway; a cabinet front 0.4 m in front of
    # the doorway's lower half; the next room's far wall seen through the doorway, 2 m behind
    wall_q = Quad(3, np.array([0.0, 3.0, 0.0]), np.array([1.0, 0, 0]), np.array([0, 0, 1.0]), 4.0, 2.5,
                  np.zeros((8, 8, 3), np.uint8))
    wall_pts = quad_points(wall_q, holes=[(1.5, 2.5, -1, 2.0)])
    wall = Plane(3, np.array([0, -1.0, 0]), 3.0, wall_pts, float(len(wall_pts)))
    cabinet = Quad(4, np.array([1.2, 2.6, 0.0]), np.array([1.0, 0, 0]), np.array([0, 0, 1.0]), 1.6, 1.0,
                   np.zeros((8, 8, 3), np.uint8))
    beyond = Quad(5, np.array([1.5, 4.0, 0.0]), np.array([1.0, 0, 0]), np.array([0, 0, 1.0]), 1.0, 2.0,
                  np.zeros((8, 8, 3), np.uint8))
    cab_plane = Plane(4, np.array([0, -1.0, 0]), 2.6, quad_points(cabinet), 1.0)
    far_plane = Plane(5, np.array([0, -1.0, 0]), 4.0, quad_points(beyond), 1.0)
    (w,) = [m for m in build_plane_meshes([wall, cab_plane, far_plane], MeshConfig()) if m.plane_id == 3]
    assert len(w.outline) >= 1 and w.area == pytest.approx(4.0 * 2.5 - 1.0 * 2.0, rel=0.05)
    (w_closed,) = [m for m in build_plane_meshes([wall, cab_plane], MeshConfig()) if m.plane_id == 3]
    assert w_closed.area > w.area + 0.8                                          # nothing seen behind: filled behind the cabinet


def test_a_strip_of_a_room_wall_no_camera_saw_is_closed_but_not_one_seen_through():
    """A wall (4 x 2.5 m, facing -y) whose support has a 0.3 m strip from floor to ceiling that no camera
    saw: one polygon with the strip. With the next room's wall seen 1 m behind the strip it stays open;
    likewise with the bridging off, and for a plane that is no room surface."""
    wall_q = Quad(3, np.array([0.0, 3.0, 0.0]), np.array([1.0, 0, 0]), np.array([0, 0, 1.0]), 4.0, 2.5,
                  np.zeros((8, 8, 3), np.uint8))
    wall_pts = quad_points(wall_q, holes=[(1.6, 1.9, -1, 3.0)])
    floor = Plane(1, np.array([0, 0, 1.0]), 0.0, quad_points(floor_quad(4.0, 3.0)), 1.0, label="floor")

    def wall_mesh(label: str, *others: Plane, config: MeshConfig = MeshConfig()):
        wall = Plane(3, np.array([0, -1.0, 0]), 3.0, wall_pts, float(len(wall_pts)), label=label)
        (m,) = [m for m in build_plane_meshes([wall, floor, *others], config) if m.plane_id == 3]
        return m

    closed = wall_mesh("wall")
    assert not closed.more_outlines and closed.area == pytest.approx(4.0 * 2.5, rel=0.03)
    beyond = Quad(5, np.array([1.5, 4.0, 0.0]), np.array([1.0, 0, 0]), np.array([0, 0, 1.0]), 0.5, 2.5,
                  np.zeros((8, 8, 3), np.uint8))
    seen = wall_mesh("wall", Plane(5, np.array([0, -1.0, 0]), 4.0, quad_points(beyond), 1.0, label="wall"))
    off = wall_mesh("wall", config=MeshConfig(bridge_room_gaps_m=0.0))
    other = wall_mesh("other")
    for m in (seen, off, other):                                          # the 0.75 m2 strip stays open
        assert m.area == pytest.approx(4.0 * 2.5 - 0.3 * 2.5, rel=0.03) and m.area < closed.area - 0.6, m.area


def test_hidden_filling_takes_the_front_from_the_cameras():
    """The bed-over-floor case with the floor's normal pointing down: with the cameras (above the
    floor) the front is found all the same and the floor is closed under the bed; without them the
    normal's side (below) is taken as the front, where nothing hides the floor."""
    up = floor_quad(4.0, 3.0)
    floor_pts = quad_points(up, holes=[(1.0, 3.0, 0.5, 2.0)])
    bed = Quad(2, up.origin + np.array([1.0, 0.5, 0.5]), up.u_axis, up.v_axis, 2.0, 1.5, np.zeros((8, 8, 3), np.uint8))
    down = Plane(1, -up.normal, -up.offset, floor_pts, float(len(floor_pts)))
    planes = [down, planes_from_quads([bed])[0]]
    cameras = np.array([[1.0, 1.0, 1.5], [3.0, 2.0, 1.4], [2.0, 0.5, 1.6]])
    (with_cams,) = [m for m in build_plane_meshes(planes, MeshConfig(), cameras) if m.plane_id == 1]
    assert with_cams.area == pytest.approx(4.0 * 3.0, rel=0.03)
    (no_cams,) = [m for m in build_plane_meshes(planes, MeshConfig()) if m.plane_id == 1]
    assert no_cams.area == pytest.approx(4.0 * 3.0 - 2.0 * 1.5, rel=0.04)


def test_context_planes_hide_without_being_meshed():
    """A live update meshes only the planes that changed; the unchanged bed still hides the floor
    under it when passed as context, and gets no mesh of its own."""
    up = floor_quad(4.0, 3.0)
    floor_pts = quad_points(up, holes=[(1.0, 3.0, 0.5, 2.0)])
    bed = Quad(2, up.origin + np.array([1.0, 0.5, 0.5]), up.u_axis, up.v_axis, 2.0, 1.5, np.zeros((8, 8, 3), np.uint8))
    floor = Plane(1, up.normal, up.offset, floor_pts, float(len(floor_pts)))
    bed_plane = planes_from_quads([bed])[0]
    (alone,) = build_plane_meshes([floor], MeshConfig())
    (with_context,) = build_plane_meshes([floor], MeshConfig(), context=[floor, bed_plane])
    assert with_context.plane_id == 1
    assert alone.area == pytest.approx(4.0 * 3.0 - 2.0 * 1.5, rel=0.04)
    assert with_context.area == pytest.approx(4.0 * 3.0, rel=0.03)


def _quad(pid, origin, u, v, size_u, size_v) -> Quad:
    return Quad(pid, np.array(origin, float), np.array(u, float), np.array(v, float), size_u, size_v,
                np.zeros((8, 8, 3), np.uint8))


def _plane(q: Quad, label: str = "other", holes=()) -> Plane:
    pts = quad_points(q, holes=list(holes))
    return Plane(q.plane_id, q.normal, q.offset, pts, float(len(pts)), label=label)


def _desk(x0: float, x1: float, first_id: int = 10) -> list[Plane]:
    """A desk against the wall y = 3: top 0.75 m high and 0.6 m deep from x0 to x1, side panels at both ends."""
    top = _quad(first_id, [x0, 2.4, 0.75], [1, 0, 0], [0, 1, 0], x1 - x0, 0.6)
    left = _quad(first_id + 1, [x0, 2.4, 0.0], [0, 1, 0], [0, 0, 1], 0.6, 0.75)
    right = _quad(first_id + 2, [x1, 3.0, 0.0], [0, -1, 0], [0, 0, 1], 0.6, 0.75)
    return [_plane(top, "horizontal"), _plane(left), _plane(right)]


#: keyframe cameras 1.1-1.3 m in front of the wall y = 3, 1.5-1.7 m high: none sees under the desk
_DESK_CAMERAS = np.array([[x, y, z] for x in (0.5, 1.5, 2.5, 3.5) for y, z in ((1.7, 1.5), (1.8, 1.7), (1.9, 1.6))])


def _mesh_of(planes, plane_id, cameras=None, config=None):
    (m,) = [m for m in build_plane_meshes(planes, config or MeshConfig(), cameras) if m.plane_id == plane_id]
    return m


def test_wall_under_a_desk_is_filled_from_the_cameras_shadows():
    """The wall behind a desk, hidden by the desk's top and sides (their projection straight onto
    the wall is only lines): the part that most cameras' lines of sight reach only through the desk
    is filled, within the wall's outline and, for a wall, down to the floor."""
    floor = _plane(_quad(1, [0, 0, 0], [1, 0, 0], [0, 1, 0], 4.0, 3.0), "floor", [(0.0, 4.0, 2.4, 3.1)])
    wall_q = _quad(2, [0, 3, 0], [1, 0, 0], [0, 0, 1], 4.0, 2.5)
    assert np.allclose(wall_q.normal, [0, -1, 0])
    wall = _plane(wall_q, "wall", [(1.0, 3.0, -1, 0.75)])               # nothing seen under the desk
    planes = [floor, wall] + _desk(1.0, 3.0)
    filled = _mesh_of(planes, 2, _DESK_CAMERAS)
    assert filled.area == pytest.approx(4.0 * 2.5, rel=0.03) and not filled.more_outlines
    assert _mesh_of(planes, 2).area == pytest.approx(4.0 * 2.5 - 2.0 * 0.75, rel=0.03)   # no cameras: no shadows
    off = _mesh_of(planes, 2, _DESK_CAMERAS, MeshConfig(fill_hidden_m=0.0))
    assert off.area == pytest.approx(4.0 * 2.5 - 2.0 * 0.75, rel=0.03)
    # a desk along the whole wall: the wall is seen above it only, and still reaches the floor
    wide = [floor, _plane(wall_q, "wall", [(-1, 5, -1, 0.75)])] + _desk(0.0, 4.0)
    full = _mesh_of(wide, 2, _DESK_CAMERAS)
    assert full.area == pytest.approx(4.0 * 2.5, rel=0.03) and len(full.outline[0]) == 4 and not full.more_outlines
    assert full.vertices[:, 2].min() == pytest.approx(0.0, abs=0.03)
    # not a wall (a cabinet's front, say): filled under the desk within its outline, never beyond it
    not_wall = [floor, _plane(wall_q, "other", [(-1, 5, -1, 0.75)])] + _desk(0.0, 4.0)
    assert _mesh_of(not_wall, 2, _DESK_CAMERAS).area == pytest.approx(4.0 * 1.75, rel=0.03)


def test_openings_and_the_room_outside_its_walls_are_not_filled():
    """A doorway with nothing in front of it stays open, also with cameras and a floor; the floor of
    an L-shaped room does not grow into the corner outside it, which its walls hide from every
    camera (walls, floors and ceilings cast no shadows; furniture standing there would)."""
    floor = _plane(_quad(1, [0, 0, 0], [1, 0, 0], [0, 1, 0], 4.0, 3.0), "floor")
    wall = _plane(_quad(2, [0, 3, 0], [1, 0, 0], [0, 0, 1], 4.0, 2.5), "wall", [(1.5, 2.5, -1, 2.0)])
    door = _mesh_of([floor, wall], 2, _DESK_CAMERAS)
    assert door.area == pytest.approx(4.0 * 2.5 - 1.0 * 2.0, rel=0.03)
    # L-shaped room: the corner x > 2.5, y > 1.5 is outside, behind two walls
    l_floor = _plane(_quad(1, [0, 0, 0], [1, 0, 0], [0, 1, 0], 4.0, 3.0), "floor", [(2.5, 4.1, 1.5, 3.1)])
    wall_x = _quad(3, [2.5, 3.0, 0.0], [0, -1, 0], [0, 0, 1], 1.5, 2.5)    # x = 2.5, facing -x
    wall_y = _quad(4, [2.5, 1.5, 0.0], [1, 0, 0], [0, 0, 1], 1.5, 2.5)     # y = 1.5, facing -y
    cameras = np.array([[x, y, 1.5] for x in (0.5, 1.2, 2.0) for y in (0.5, 1.5, 2.5)] +
                       [[x, 0.6, 1.5] for x in (2.8, 3.4)])
    walls = [_plane(wall_x, "wall"), _plane(wall_y, "wall")]
    assert _mesh_of([l_floor] + walls, 1, cameras).area == pytest.approx(12.0 - 1.5 * 1.5, rel=0.03)
    # the same surfaces as furniture (a tall cabinet's sides) do hide the floor
    cabinet = [_plane(wall_x), _plane(wall_y)]
    assert _mesh_of([l_floor] + cabinet, 1, cameras).area > 12.0 - 1.5 * 1.5 + 1.0


def test_a_ceiling_spans_the_floors_footprint_but_not_where_something_was_seen_above_it():
    """A uniform ceiling (4 x 3 m room, 2.5 m high) whose support is a strip along one wall (what a
    camera at eye height sees of it): it is filled over the floor's footprint, beyond its own support's
    hull. With points seen above the ceiling (an opening to a loft) that part stays open; a plane that
    is no ceiling, or a floor that is missing, changes nothing; nor does a floor's outline beyond a
    wall."""
    floor = _plane(_quad(1, [0, 0, 0], [1, 0, 0], [0, 1, 0], 4.0, 3.0), "floor")
    ceiling_q = _quad(2, [0, 3.0, 2.5], [1, 0, 0], [0, -1, 0], 4.0, 3.0)          # facing down
    strip = quad_points(ceiling_q, trim=(0, 0, 0, 2.2))                             # 0.8 m along y = 3

    def ceiling_mesh(label: str, *others: Plane):
        ceiling = Plane(2, np.array([0, 0, -1.0]), 2.5, strip, float(len(strip)), label=label)
        return _mesh_of([ceiling, *others], 2, _DESK_CAMERAS)

    assert ceiling_mesh("ceiling").area == pytest.approx(4.0 * 0.8, rel=0.05)      # no floor: the strip
    full = ceiling_mesh("ceiling", floor)
    assert full.area == pytest.approx(4.0 * 3.0, rel=0.03) and not full.more_outlines
    assert ceiling_mesh("horizontal", floor).area == pytest.approx(4.0 * 0.8, rel=0.05)
    loft = _plane(_quad(3, [0, 0, 3.2], [1, 0, 0], [0, 1, 0], 1.5, 1.0), "other")  # seen 0.7 m above
    open_part = ceiling_mesh("ceiling", floor, loft)
    assert 4.0 * 3.0 - 1.5 * 1.0 - 0.8 < open_part.area < 4.0 * 3.0 - 1.0, open_part.area
    # a floor whose outline runs 0.5 m past the wall at x = 4 (stereo beyond it): the ceiling stops at
    # the wall; past the end of a shorter wall (y 0-2, an L-shaped room's inner wall) it goes on
    wide_floor = _plane(_quad(1, [0, 0, 0], [1, 0, 0], [0, 1, 0], 4.5, 3.0), "floor")
    wall = _plane(_quad(4, [4.0, 3.0, 0.0], [0, -1, 0], [0, 0, 1], 3.0, 2.5), "wall")   # x = 4, facing -x
    assert ceiling_mesh("ceiling", wide_floor, wall).area == pytest.approx(4.0 * 3.0, rel=0.03)
    short = _plane(_quad(4, [4.0, 2.0, 0.0], [0, -1, 0], [0, 0, 1], 2.0, 2.5), "wall")   # y 0-2 only
    assert ceiling_mesh("ceiling", wide_floor, short).area == pytest.approx(4.0 * 3.0 + 0.5 * 1.0, rel=0.04)


def test_snapping_clips_beyond_the_line_within_the_vertex_cap():
    """A floor outline along a wall (x = 4) with a spike 5 cm through it: snapping moves the edges
    along the wall onto the wall line and clips the spike, which adds a vertex; it does so only
    while the outline stays within the vertex cap (or within its own count, when that is more)."""
    from planarrecon_blender.core.mesh.snap import PlanePolygon, snap_outer_ring

    floor_basis = plane_basis(np.array([0.0, 0.0, 1.0]), 0.0)
    wall_basis = plane_basis(np.array([-1.0, 0.0, 0.0]), 4.0)
    ring = np.array([[0, 0], [3.95, 0], [3.95, 1.4], [3.8, 1.6], [4.05, 1.8], [3.8, 2.0], [3.95, 2.2],
                     [3.95, 3.0], [0, 3.0]], float)
    wall_ring = wall_basis.to_2d(np.array([[4, 0, 0], [4, 3, 0], [4, 3, 2.5], [4, 0, 2.5]], float))
    wall_ring = wall_ring if signed_area(wall_ring) > 0 else wall_ring[::-1]
    floor, wall = PlanePolygon(1, floor_basis, ring), PlanePolygon(2, wall_basis, wall_ring)
    clipped = snap_outer_ring(floor, [floor, wall], 0.10, 30.0, max_vertices=16)
    assert len(clipped) == len(ring) + 1 and clipped[:, 0].max() == pytest.approx(4.0, abs=1e-9)
    capped = snap_outer_ring(floor, [floor, wall], 0.10, 30.0, max_vertices=len(ring))
    assert len(capped) == len(ring) and capped[:, 0].max() == pytest.approx(4.05, abs=1e-9)
    assert np.sum(np.isclose(capped[:, 0], 4.0)) >= 4                          # the edges along the wall snapped


def _corner_bases():
    """The planes of two walls meeting at a corner: A at y = 3 (facing -y), B at x = 4 (facing -x)."""
    return plane_basis(np.array([0.0, -1.0, 0.0]), 3.0), plane_basis(np.array([-1.0, 0.0, 0.0]), 4.0)


def _ccw_ring(basis, corners) -> np.ndarray:
    """World corners (K, 3) on the plane of ``basis`` as its counter-clockwise 2-D ring."""
    r = basis.to_2d(np.array(corners, float))
    return r if signed_area(r) > 0 else r[::-1]


def test_a_wall_ending_short_of_a_corner_meets_the_notched_wall_there():
    """Wall A (y = 3, facing -y) ends 20 cm short of the corner with wall B (x = 4, facing -x). B's
    outline reaches the corner line only up to 1.2 m of its 2.5 m (a notch 0.4 m deep above, unseen):
    A's end edge still snaps onto the corner line, with the default snap distance; with the old 10 cm
    it stays where it was."""
    from planarrecon_blender.core.mesh.snap import PlanePolygon, snap_outer_ring

    a_basis, b_basis = _corner_bases()
    a = PlanePolygon(1, a_basis, _ccw_ring(a_basis, [[0, 3, 0], [3.8, 3, 0], [3.8, 3, 2.5], [0, 3, 2.5]]))
    b = PlanePolygon(2, b_basis, _ccw_ring(b_basis, [[4, 0, 0], [4, 3, 0], [4, 3, 1.2], [4, 2.6, 1.2], [4, 2.6, 2.5],
                                                   [4, 0, 2.5]]))
    snap_m = MeshConfig().snap_distance_m
    snapped = a_basis.to_3d(snap_outer_ring(a, [a, b], snap_m, 30.0, max_vertices=16))
    assert snapped[:, 0].max() == pytest.approx(4.0, abs=1e-9), snapped
    assert np.sum(np.isclose(snapped[:, 0], 4.0)) == 2 and np.allclose(snapped[:, 1], 3.0)
    kept = a_basis.to_3d(snap_outer_ring(a, [a, b], 0.10, 30.0, max_vertices=16))
    assert kept[:, 0].max() == pytest.approx(3.8, abs=1e-9)


def test_a_wall_running_on_behind_a_solid_room_wall_is_moved_back():
    """Wall A (y = 3) runs 18 cm past wall B's plane (x = 4), farther than the 10 cm an outline may
    normally be moved back. B is a solid room surface (``solid_ids``: every camera in front of it) and
    its polygon covers the corner line beside A's end (short of it by 5 cm, as a wall's support often
    is): nothing behind B was seen, so A's end moves onto the line. Where B has a window next to the
    corner (B still comes near most of the corner line), A's end may run on into the recess behind it
    and stays."""
    from planarrecon_blender.core.mesh.snap import PlanePolygon, snap_outer_ring

    a_basis, b_basis = _corner_bases()
    a = PlanePolygon(1, a_basis, _ccw_ring(a_basis, [[0, 3, 0], [4.18, 3, 0], [4.18, 3, 2.5], [0, 3, 2.5]]))
    solid_b = PlanePolygon(2, b_basis, _ccw_ring(b_basis, [[4, 0, 0], [4, 2.95, 0], [4, 2.95, 2.5], [4, 0, 2.5]]))
    window_b = PlanePolygon(2, b_basis, _ccw_ring(b_basis, [[4, 0, 0], [4, 2.95, 0], [4, 2.95, 0.9], [4, 2.0, 0.9],
                                                          [4, 2.0, 2.1], [4, 2.95, 2.1], [4, 2.95, 2.5], [4, 0, 2.5]]))
    config = MeshConfig()

    def end_x(b, solid_ids):
        out = snap_outer_ring(a, [a, b], config.snap_distance_m, 30.0, 16, config.snap_through_m, solid_ids)
        return a_basis.to_3d(out)[:, 0].max()

    assert end_x(solid_b, frozenset()) == pytest.approx(4.18, abs=1e-9)      # the 10 cm rule alone
    assert end_x(solid_b, frozenset({2})) == pytest.approx(4.0, abs=1e-9)
    assert end_x(window_b, frozenset({2})) == pytest.approx(4.18, abs=1e-9)


def test_the_solid_room_surfaces_are_those_with_every_camera_in_front():
    """A room wall, the floor and the ceiling hold every camera on their front side; a partition wall
    with cameras on both sides and a cabinet front are not solid room surfaces."""
    from planarrecon_blender.core.mesh.build import _solid_room_surfaces

    floor = _plane(_quad(1, [0, 0, 0], [1, 0, 0], [0, 1, 0], 4.0, 3.0), "floor")
    ceiling = _plane(_quad(2, [0, 0, 2.5], [0, 1, 0], [1, 0, 0], 3.0, 4.0), "ceiling")
    wall = _plane(_quad(3, [0, 3, 0], [1, 0, 0], [0, 0, 1], 4.0, 2.5), "wall")
    partition = _plane(_quad(4, [2, 0, 0], [0, 1, 0], [0, 0, 1], 1.5, 2.5), "wall")
    cabinet = _plane(_quad(5, [0, 2.5, 0], [1, 0, 0], [0, 0, 1], 1.0, 0.8), "other")
    cameras = np.array([[1.0, 1.0, 1.5], [3.0, 1.2, 1.6], [1.5, 2.0, 1.4]])
    assert _solid_room_surfaces([floor, ceiling, wall, partition, cabinet], cameras) == {1, 2, 3}
    assert _solid_room_surfaces([floor, wall], None) == frozenset()


def test_a_wall_running_on_past_its_neighbour_keeps_what_was_seen():
    """Wall A (y = 3) runs 20 cm past wall B's plane (x = 4) into a recess behind it: its end edge lies
    beyond the corner line by more than the 10 cm that an outline may be moved back (it would remove
    seen support), so it stays; 8 cm beyond, it is moved back onto the line."""
    from planarrecon_blender.core.mesh.snap import PlanePolygon, snap_outer_ring

    a_basis, b_basis = _corner_bases()
    b = PlanePolygon(2, b_basis, _ccw_ring(b_basis, [[4, 0, 0], [4, 3, 0], [4, 3, 2.5], [4, 0, 2.5]]))
    config = MeshConfig()
    for end_x, expect_x in ((4.20, 4.20), (4.08, 4.0)):
        a = PlanePolygon(1, a_basis, _ccw_ring(a_basis, [[0, 3, 0], [end_x, 3, 0], [end_x, 3, 2.5], [0, 3, 2.5]]))
        out = a_basis.to_3d(snap_outer_ring(a, [a, b], config.snap_distance_m, 30.0, 16, config.snap_through_m))
        assert out[:, 0].max() == pytest.approx(expect_x, abs=1e-9), (end_x, out)



def test_a_notch_in_an_edge_along_the_floor_does_not_stop_the_snapping():
    """Wall A (y = 3) between the floor (z = 0), wall B (x = 4) and the ceiling (z = 2.275); its
    outline (a real capture's wall, moved into these axes) runs along the floor with a notch 11 cm
    high where furniture stood. Snapped onto the floor line, the notch's edges lie on that line and
    turn back along it; the spike is dropped, so the outline meets the floor, the corner and the
    ceiling instead of staying unsnapped everywhere (a ring that turns back on itself is invalid)."""
    from planarrecon_blender.core.mesh.snap import PlanePolygon, snap_outer_ring

    a_basis, b_basis = _corner_bases()
    floor_basis = plane_basis(np.array([0.0, 0.0, 1.0]), 0.0)
    ceiling_basis = plane_basis(np.array([0.0, 0.0, -1.0]), 2.275)
    xz = [(3.693, -0.019), (1.989, -0.001), (2.443, 0.017), (2.484, 0.111), (1.065, 0.005), (0.742, 1.2),
          (0.861, 1.306), (0.779, 1.494), (0.874, 2.225), (3.313, 2.308), (4.008, 2.2), (3.885, 0.254),
          (4.019, 0.419), (4.019, -0.007)]
    a = PlanePolygon(1, a_basis, _ccw_ring(a_basis, [[x, 3, z] for x, z in xz]))
    b = PlanePolygon(2, b_basis, _ccw_ring(b_basis, [[4, 0, 0], [4, 3, 0], [4, 3, 2.275], [4, 0, 2.275]]))
    floor = PlanePolygon(3, floor_basis, _ccw_ring(floor_basis, [[0, 0, 0], [4, 0, 0], [4, 3, 0], [0, 3, 0]]))
    ceiling = PlanePolygon(4, ceiling_basis, _ccw_ring(ceiling_basis, [[0, 0, 2.275], [4, 0, 2.275], [4, 3, 2.275],
                                                                      [0, 3, 2.275]]))
    config = MeshConfig()
    out = a_basis.to_3d(snap_outer_ring(a, [a, b, floor, ceiling], config.snap_distance_m, 30.0, 16,
                                        config.snap_through_m, frozenset({2, 3, 4})))
    for axis, value in ((0, 4.0), (2, 0.0), (2, 2.275)):
        assert np.isclose(out[:, axis], value, atol=1e-9).sum() == 2, (axis, value, out)
    assert out[:, 2].min() == pytest.approx(0.0, abs=1e-9) and out[:, 0].max() == pytest.approx(4.0, abs=1e-9)
