"""Texture baking, textured renders and the textured exports, on the analytic room."""

from __future__ import annotations

import json
import struct

import cv2
import numpy as np
import pytest
import trimesh

from planarrecon_blender.core.config import MeshConfig
from planarrecon_blender.core.io.export_mesh import export_meshes, plane_node_name
from planarrecon_blender.core.io.frames import Frame
from planarrecon_blender.core.mesh.build import build_plane_meshes
from planarrecon_blender.core.texture.bake import bake_textures, push_pull_fill, solve_gains
from planarrecon_blender.core.texture.preview import masked_psnr, render_textured, write_preview_png
from planarrecon_blender.core.texture.raster import render_planes
from tests.scenes import MemorySequence, Quad, box_quads, orbit_poses, render, room_scene
from tests.test_mesh import planes_from_quads

W, H, KEYFRAMES = 160, 120, 12


def held_out_poses(n: int = KEYFRAMES) -> np.ndarray:
    """Poses halfway between the keyframes of orbit_poses(n): never used for baking."""
    return orbit_poses(2 * n)[1::2]


def flat(q: Quad, rgb) -> Quad:
    q.texture = np.broadcast_to(np.array(rgb, np.uint8), (16, 16, 3)).copy()
    return q


class GainSequence:
    """A FrameSequence whose frames' colours are multiplied by per-frame gains (exposure changes)."""

    def __init__(self, base: MemorySequence, gains: np.ndarray):
        self.base, self.gains = base, np.asarray(gains, float)
        self.name, self.world_from_input, self.skipped_invalid_pose = base.name, base.world_from_input, []

    def __len__(self):
        return len(self.base)

    poses = property(lambda self: self.base.poses)
    has_depth = property(lambda self: self.base.has_depth)
    color_size = property(lambda self: self.base.color_size)

    def frame(self, i: int) -> Frame:
        f = self.base.frame(i)
        f.color = np.clip(f.color.astype(np.float32) * self.gains[i], 0, 255).astype(np.uint8)
        return f


def thirty_plane_room(seed: int = 3) -> tuple[list[Quad], dict]:
    """A 6 x 5 x 2.7 m room with five boxes: 31 planes. Returns (quads, orbit_poses kwargs)."""
    rng = np.random.default_rng(seed)
    quads = box_quads(np.zeros(3), np.array([6.0, 5.0, 2.7]), 1, rng, inward=True)
    for lo, hi in [((0.3, 0.3, 0), (1.5, 0.9, 0.8)), ((4.2, 0.4, 0), (5.6, 1.2, 0.45)),
                   ((4.5, 3.6, 0), (5.5, 4.6, 1.9)), ((0.4, 3.8, 0), (1.6, 4.5, 0.75)),
                   ((2.6, 2.2, 0), (3.4, 2.8, 0.5))]:
        quads += box_quads(np.array(lo, float), np.array(hi, float), len(quads) + 1, rng, inward=False,
                           skip_bottom=True)
    return quads, dict(center=(3.0, 2.5), radius=0.8, look_radius=2.5)


@pytest.fixture(scope="module")
def baked_room():
    quads = room_scene(seed=0)
    planes = planes_from_quads(quads)
    floor = next(p for p in planes if p.normal[2] > 0.9)
    floor.normal, floor.offset = -floor.normal, -floor.offset  # detection may give either sign
    meshes = build_plane_meshes(planes, MeshConfig())
    seq = MemorySequence(quads, orbit_poses(KEYFRAMES), W, H)
    bake_textures(meshes, seq, list(range(KEYFRAMES)), MeshConfig())
    return quads, meshes, seq


def test_bake_gives_at_least_25_db_on_held_out_views(baked_room):
    quads, meshes, seq = baked_room
    psnrs = []
    for pose in held_out_poses()[::2]:
        real, _, ids = render(quads, seq.K, pose, W, H)
        ours, mask = render_textured(meshes, seq.K, pose, W, H)
        assert (mask == (ids > 0)).mean() > 0.999  # the meshes cover what the room shows
        psnrs.append(masked_psnr(ours, real, ids > 0))
    assert min(psnrs) >= 25.0, psnrs


def test_thirty_plane_room_is_low_poly_and_baked_well():
    quads, orbit = thirty_plane_room()
    assert len(quads) == 31
    meshes = build_plane_meshes(planes_from_quads(quads, jitter=0.005, seed=2), MeshConfig())
    assert len(meshes) == 31
    for m in meshes:
        if m.area > 0.25:
            assert len(m.outline) == 1 and len(m.outline[0]) <= 16
    seq = MemorySequence(quads, orbit_poses(KEYFRAMES, **orbit), W, H)
    bake_textures(meshes, seq, list(range(KEYFRAMES)), MeshConfig())
    psnrs = []
    for pose in orbit_poses(2 * KEYFRAMES, **orbit)[1::4]:
        real, _, ids = render(quads, seq.K, pose, W, H)
        ours, _ = render_textured(meshes, seq.K, pose, W, H)
        psnrs.append(masked_psnr(ours, real, ids > 0))
    assert min(psnrs) >= 25.0, psnrs


def test_baked_images_and_uvs(baked_room):
    _, meshes, _ = baked_room
    for m in meshes:
        assert m.image is not None and m.image.dtype == np.uint8 and m.image.ndim == 3
        assert m.uv.min() >= 0 and m.uv.max() <= 1
        h, w = m.image.shape[:2]
        # 1 cm per texel (default), the polygon inside the image
        span = np.ptp(m.uv_metric, axis=0) / np.ptp(m.uv.astype(float), axis=0)
        assert np.allclose(span / [w, h], 0.01, rtol=1e-3)


def test_faces_are_turned_towards_the_views(baked_room):
    _, meshes, seq = baked_room
    centre = seq.poses[:, :3, 3].mean(axis=0)
    for m in meshes:
        if m.plane_id > 6:
            continue  # room surfaces only: every camera is inside the room
        v, f = m.vertices, m.faces
        n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]).sum(axis=0)
        assert n @ (centre - v.mean(axis=0)) > 0, m.plane_id  # the floor's flipped normal is undone


@pytest.mark.parametrize("with_depth", [False, True])
def test_floor_under_the_table_does_not_get_the_table_colour(with_depth):
    """Without sensor depth only the occlusion test against the plane meshes protects the floor."""
    quads = room_scene(seed=1)
    floor_rgb, table_rgb = (90, 150, 90), (230, 20, 20)
    for q in quads:
        if q.plane_id == 1:
            flat(q, floor_rgb)
        elif q.plane_id >= 7:
            flat(q, table_rgb)
    meshes = build_plane_meshes(planes_from_quads(quads), MeshConfig())
    seq = MemorySequence(quads, orbit_poses(KEYFRAMES), W, H, with_depth=with_depth)
    bake_textures(meshes, seq, list(range(KEYFRAMES)), MeshConfig())
    floor = next(m for m in meshes if m.plane_id == 1)
    # texels under the table top (2.2..3.2 x 1.65..2.25), 5 cm inside its edges
    from planarrecon_blender.core.texture.raster import mesh_frame
    from planarrecon_blender.core.mesh.uv import texture_layout
    fr = mesh_frame(floor)
    layout = texture_layout(floor.uv_metric, 0.01, MeshConfig().max_texture_px, MeshConfig().texture_padding_px)
    uc, vc = layout.texel_centres()
    U, V = np.meshgrid(uc, vc)
    world = fr.origin + U[..., None] * fr.u_axis + V[..., None] * fr.v_axis
    under = (world[..., 0] > 2.25) & (world[..., 0] < 3.15) & (world[..., 1] > 1.7) & (world[..., 1] < 2.2)
    assert under.sum() > 3000
    colours = floor.image[under].astype(float)
    d_floor = np.linalg.norm(colours - floor_rgb, axis=1)
    d_table = np.linalg.norm(colours - table_rgb, axis=1)
    assert (d_table < d_floor).mean() < 0.01
    assert np.median(d_floor) < 20


def test_sensor_depth_keeps_unmodelled_objects_off_the_walls():
    quads = room_scene(seed=2, table=False, textureless_walls=True)
    wall = next(q for q in quads if q.normal[1] > 0.9)  # y = 0
    wall_rgb = wall.texture[0, 0].astype(float)
    # a magenta panel 0.5 m in front of that wall, not part of the reconstruction
    panel = Quad(99, np.array([1.5, 0.5, 0.0]), np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0]), 1.6, 1.0,
                 np.broadcast_to(np.array([255, 0, 255], np.uint8), (16, 16, 3)).copy())
    meshes = build_plane_meshes(planes_from_quads(quads), MeshConfig())
    poses = orbit_poses(KEYFRAMES)
    fractions = {}
    for with_depth in (True, False):
        seq = MemorySequence(quads + [panel], poses, W, H, with_depth=with_depth)
        bake_textures(meshes, seq, list(range(KEYFRAMES)), MeshConfig())
        img = next(m for m in meshes if m.plane_id == wall.plane_id).image.astype(float)
        fractions[with_depth] = float((np.linalg.norm(img - wall_rgb, axis=2) > 60).mean())
    assert fractions[True] < 0.002
    assert fractions[False] > 0.01  # the check is needed: colour only would paint the panel on


def test_exposure_compensation_makes_the_views_agree():
    quads = room_scene(seed=3, table=False)
    meshes = build_plane_meshes(planes_from_quads(quads), MeshConfig())
    gains = np.where(np.arange(KEYFRAMES) % 2 == 0, 1.0, 0.7)
    seq = GainSequence(MemorySequence(quads, orbit_poses(KEYFRAMES), W, H), gains)
    scores = {}
    for compensate in (True, False):
        bake_textures(meshes, seq, list(range(KEYFRAMES)), MeshConfig(exposure_compensation=compensate))
        vals = []
        for pose in held_out_poses()[::3]:
            real, _, ids = render(quads, seq.base.K, pose, W, H)
            ours, _ = render_textured(meshes, seq.base.K, pose, W, H)
            m = ids > 0
            # allow one global gain per channel: what remains is the inconsistency between views
            a, b = ours[m].astype(float), real[m].astype(float)
            g = (a * b).sum(0) / (a * a).sum(0)
            vals.append(masked_psnr(np.clip(ours * g, 0, 255).astype(np.uint8), real, m))
        scores[compensate] = float(np.mean(vals))
    assert scores[True] > scores[False] + 1.0, scores


def test_solve_gains_recovers_relative_exposure():
    rng = np.random.default_rng(0)
    truth = rng.uniform(40, 200, (500, 3))
    exposure = np.array([1.0, 0.7, 1.2])
    seen = rng.uniform(size=(3, 500)) < 0.7
    colours = np.clip(truth[None] * exposure[:, None, None], 0, 255)
    g = solve_gains(colours, seen)
    ratio = (g[1] / g[0]) * (exposure[1] / exposure[0])
    assert np.allclose(ratio, 1.0, atol=0.03)
    assert np.allclose(g[2] * exposure[2], g[0] * exposure[0], rtol=0.03)
    assert np.allclose(solve_gains(colours[:1], seen[:1]), 1.0)


def test_push_pull_fills_only_the_unseen():
    img = np.zeros((40, 60, 3), np.float32)
    img[:, :30] = (200, 10, 10)
    img[:, 30:] = (10, 10, 200)
    weight = np.ones((40, 60), np.float32)
    weight[10:30, 25:35] = 0
    filled = push_pull_fill(img * weight[..., None], weight)
    assert np.allclose(filled[weight > 0], img[weight > 0])
    hole = filled[weight == 0]
    assert hole.min() >= 0 and hole.max() <= 200.01
    assert filled[20, 25, 0] > filled[20, 34, 0] and filled[20, 34, 2] > filled[20, 25, 2]
    assert np.allclose(push_pull_fill(np.zeros((4, 4, 3), np.float32), np.zeros((4, 4))), 128)


def test_plane_renderer_matches_the_analytic_ids(baked_room):
    quads, meshes, seq = baked_room
    ids_of = np.array([m.plane_id for m in meshes])
    for pose in held_out_poses()[:3]:
        _, depth, ids = render(quads, seq.K, pose, W, H)
        r = render_planes(meshes, seq.K, pose, W, H)
        ours = np.where(r.index >= 0, ids_of[np.maximum(r.index, 0)], 0)
        assert (ours == ids).mean() > 0.999
        both = (ids > 0) & (ours == ids)
        assert np.abs(r.depth[both] - depth[both]).max() < 1e-4


def test_preview_png(baked_room, tmp_path):
    _, meshes, seq = baked_room
    path = write_preview_png(meshes, seq, 3, tmp_path / "preview.png")
    img = cv2.imread(str(path))
    assert img.shape == (H, 2 * W, 3)
    assert [p.name for p in tmp_path.iterdir()] == ["preview.png"]


def _glb_json(path) -> dict:
    data = path.read_bytes()
    magic, version, length = struct.unpack("<III", data[:12])
    assert magic == 0x46546C67 and version == 2 and length == len(data)
    n, kind = struct.unpack("<II", data[12:20])
    assert kind == 0x4E4F534A
    return json.loads(data[20:20 + n])


def test_exports_reload_with_one_node_per_plane(baked_room, tmp_path):
    _, meshes, _ = baked_room
    paths = export_meshes(meshes, tmp_path, extras={m.plane_id: {"label": "x"} for m in meshes})
    names = sorted(plane_node_name(m.plane_id) for m in meshes)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        ["planes.glb", "planes.obj", "planes.mtl", "planes.png", "planes_textured.ply"])  # no temp files
    # GLB: one named node per plane, each with its own textured material
    scene = trimesh.load(paths["glb"])
    assert sorted(scene.graph.nodes_geometry) == names
    gltf = _glb_json(paths["glb"])
    assert sorted(n["name"] for n in gltf["nodes"]) == names
    assert sorted(n["extras"]["plane_id"] for n in gltf["nodes"]) == sorted(m.plane_id for m in meshes)
    assert all(n["extras"]["label"] == "x" for n in gltf["nodes"])
    assert len(gltf["images"]) == len(meshes) and len(gltf["materials"]) == len(meshes)
    # glTF is y-up: back in z-up the geometry is the room's (0..4 x 0..3 x 0..2.5)
    pts = scene.to_geometry().vertices
    zup = np.stack([pts[:, 0], -pts[:, 2], pts[:, 1]], axis=1)
    assert np.allclose(zup.min(axis=0), 0, atol=1e-5) and np.allclose(zup.max(axis=0), [4, 3, 2.5], atol=1e-5)
    total = sum(m.area for m in meshes)
    assert abs(scene.to_geometry().area - total) < 1e-6 * total
    # OBJ: one object per plane sharing the atlas
    obj = trimesh.load(paths["obj"], split_object=True, group_material=False)
    assert len(obj.geometry) == len(meshes)
    objects = [line.split()[1] for line in paths["obj"].read_text().splitlines() if line.startswith("o ")]
    assert sorted(objects) == names
    assert "map_Kd planes.png" in paths["mtl"].read_text()
    for g in obj.geometry.values():
        assert g.visual.uv.min() >= 0 and g.visual.uv.max() <= 1
    atlas = cv2.imread(str(paths["png"]))
    assert atlas is not None and atlas.shape[0] * atlas.shape[1] >= sum(m.image.shape[0] * m.image.shape[1] for m in meshes) * 0.5
    # PLY: every face tagged with its plane id
    ply = trimesh.load(paths["ply"], process=False)
    face_ids = ply.metadata["_ply_raw"]["face"]["data"]["plane_id"]
    assert len(ply.faces) == sum(len(m.faces) for m in meshes)
    assert sorted(np.unique(face_ids)) == sorted(m.plane_id for m in meshes)


if __name__ == "__main__":  # timing: python -m tests.test_texture [width height keyframes]
    import sys
    import time

    w, h, n = (int(a) for a in (sys.argv[1:4] if len(sys.argv) >= 4 else (640, 480, 40)))
    quads, orbit = thirty_plane_room()
    seq = MemorySequence(quads, orbit_poses(n, **orbit), w, h)
    frames = {i: seq.frame(i) for i in range(n)}  # synthesise first: not part of the timing

    class Cached:
        poses = seq.poses

        def __len__(self):
            return n

        def frame(self, i):
            return frames[i]

    t0 = time.perf_counter()
    meshes = build_plane_meshes(planes_from_quads(quads), MeshConfig())
    t1 = time.perf_counter()
    bake_textures(meshes, Cached(), list(range(n)), MeshConfig())
    t2 = time.perf_counter()
    psnrs = []
    for pose in orbit_poses(2 * n, **orbit)[1::2][:: max(1, n // 8)]:
        real, _, ids = render(quads, seq.K, pose, w, h)
        ours, _ = render_textured(meshes, seq.K, pose, w, h)
        psnrs.append(masked_psnr(ours, real, ids > 0))
    texels = sum(m.image.shape[0] * m.image.shape[1] for m in meshes)
    print(f"{len(meshes)} planes, {n} keyframes {w}x{h}, {texels / 1e6:.2f} M texels at 1 cm")
    print(f"build {t1 - t0:.2f} s, bake {t2 - t1:.2f} s, total {t2 - t0:.2f} s")
    print(f"outer vertices per plane: {sorted({len(m.outline[0]) for m in meshes})}")
    print(f"held-out PSNR dB: min {min(psnrs):.2f} mean {np.mean(psnrs):.2f}")


def test_a_view_that_sees_only_the_second_part_of_a_plane_textures_it():
    """A floor seen in two parts (a 1.2 m gap between them that nobody saw); the one view looks
    straight down at the smaller part only. Its texels get the floor's colour there (blue) from that
    view, although the larger part is outside the view."""
    from tests.scenes import look_at
    from tests.test_mesh import quad_points
    from planarrecon_blender.core.planes import Plane

    tex = np.zeros((16, 16, 3), np.uint8)
    tex[:, :8] = (200, 30, 30)
    tex[:, 8:] = (30, 30, 200)
    q = Quad(1, np.zeros(3), np.eye(3)[0], np.eye(3)[1], 4.0, 2.0, tex)
    pts = quad_points(q, holes=[(1.6, 2.8, -1, 3)])
    plane = Plane(1, np.array([0, 0, 1.0]), 0.0, pts, float(len(pts)))
    (mesh,) = build_plane_meshes([plane], MeshConfig(texel_size_m=0.02))
    assert len(mesh.more_outlines) == 1
    pose = look_at(np.array([3.4, 1.0, 1.2]), np.array([3.4, 1.0, 0.0]), up=(0, 1, 0))
    seq = MemorySequence([q], pose[None], 120, 90)
    bake_textures([mesh], seq, [0], MeshConfig(texel_size_m=0.02))
    blue = (mesh.image[..., 2] > 150) & (mesh.image[..., 0] < 80)
    assert blue.sum() > 0.5 * (1.2 * 2.0) / 0.02 ** 2 * 0.5, blue.sum()   # most of the seen part's texels


@pytest.mark.parametrize("with_depth", [False, True])
def test_the_warp_of_a_view_gives_the_colours_and_weights_of_projecting_each_texel(with_depth):
    """A view's contribution to a plane's texels comes from one perspective warp of the plane's
    pixels. Texel by texel it must agree with projecting each texel's 3-D centre into the view
    (which texels it sees, their colours and their blend weights), also at an oblique angle and
    with sensor depth."""
    from planarrecon_blender.core.texture import bake

    quads = room_scene(seed=0)
    planes = planes_from_quads(quads)
    meshes = build_plane_meshes(planes, MeshConfig())
    seq = MemorySequence(quads, orbit_poses(KEYFRAMES), W, H, with_depth=with_depth)
    cfg = MeshConfig()
    texels = [bake._plane_texels(m, cfg) for m in meshes]
    frames = [t.frame for t in texels]
    compared = 0
    for k in (0, 5):
        frame = seq.frame(k)
        view = bake._view_context(frame, meshes, frames, cfg, with_feather=True)
        for pi, p in enumerate(texels):
            # the per-texel reference over every texel of the plane to bake
            rows, cols = np.nonzero(p.mask)
            uc, vc = p.layout.texel_centres()
            pts = (p.frame.origin + uc[cols, None] * p.frame.u_axis + vc[rows, None] * p.frame.v_axis).astype(np.float32)
            seen, col, x, y, cos, dist, _ = bake._observe(view, frame.color, pts, pi, p.frame.front, cfg)
            fe = view.feather[y.astype(int), x.astype(int)]
            ref_w = np.zeros(p.mask.shape, np.float32)
            ref_w[rows[seen], cols[seen]] = (cos / np.maximum(dist, 0.05)) ** (2 * cfg.blend_power) * fe
            ref_c = np.zeros(p.mask.shape + (3,), np.float32)
            ref_c[rows[seen], cols[seen]] = col
            p.sums[:] = 0
            bake._blend_view(p, pi, view, np.ones(3), 1.0, cfg)
            got_w = p.sums[..., 3]
            both = (ref_w > 0) & (got_w > 0)
            either = (ref_w > 0) | (got_w > 0)
            if either.sum() < 50:
                continue
            compared += 1
            assert both.sum() >= 0.99 * either.sum(), (k, pi, both.sum(), either.sum())
            np.testing.assert_allclose(got_w[both], ref_w[both], rtol=2e-3)
            got_c = p.sums[both, :3] / got_w[both, None]
            assert np.abs(got_c - ref_c[both]).mean() < 0.5
            assert np.percentile(np.abs(got_c - ref_c[both]), 99) < 4.0
    assert compared >= 4
