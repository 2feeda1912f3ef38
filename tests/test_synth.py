"""planarrecon synth: procedural rooms, trajectories, exact ground truth and the Blender render.

The pure-numpy parts (layout, trajectory, ray casting, noise, writers) are tested on
their own and fast; one tiny scene (6 frames at 96x72) goes through the whole command
with Cycles, and an id render proves Blender's camera and geometry match the ground truth.
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from planarrecon_blender.core.cli import main as cli_main
from planarrecon_blender.core.errors import InputError
from planarrecon_blender.core.synth.generate import SynthOptions, scene_setup, synthesize
from planarrecon_blender.core.synth.geometry import (
    convex_polygons_overlap,
    points_in_polygon,
    polygon_area,
    polygon_edges,
    triangulate,
)
from planarrecon_blender.core.synth.layout import generate_layout
from planarrecon_blender.core.synth.noise import DepthNoiseModel, add_depth_noise
from planarrecon_blender.core.synth.raycast import RaycastScene, raycast
from planarrecon_blender.core.synth.scene_mesh import build_scene_mesh
from planarrecon_blender.core.synth.trajectory import camera_clearances, generate_photo_trajectory, generate_trajectory

HAVE_BPY = importlib.util.find_spec("bpy") is not None
LAYOUT_SEEDS = (0, 1, 2, 3, 7)
LABELS = {"floor", "ceiling", "wall", "horizontal", "other"}


# --------------------------------------------------------------------------- helpers


def _read_ply_ids(path: Path):
    import trimesh

    m = trimesh.load(path, process=False)
    raw = m.metadata["_ply_raw"]
    return (np.asarray(m.vertices), np.asarray(m.faces), raw["vertex"]["data"]["plane_id"].astype(np.int64),
            raw["face"]["data"]["plane_id"].astype(np.int64))


def _back_project(depth_m: np.ndarray, K: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """World points of a z-depth map; pixel (col, row) has its centre at (col + 0.5, row + 0.5)."""
    v, u = np.mgrid[0:depth_m.shape[0], 0:depth_m.shape[1]]
    x = (u + 0.5 - K[0, 2]) / K[0, 0] * depth_m
    y = (v + 0.5 - K[1, 2]) / K[1, 1] * depth_m
    cam = np.stack([x, y, depth_m], axis=-1)
    return cam @ pose[:3, :3].T + pose[:3, 3]


def _rigid(T: np.ndarray) -> bool:
    R = T[:3, :3]
    return (np.allclose(R.T @ R, np.eye(3), atol=1e-6) and abs(np.linalg.det(R) - 1) < 1e-6
            and np.allclose(T[3], [0, 0, 0, 1]))


def _tree_hash(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.md5(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def layouts():
    return {s: generate_layout(s) for s in LAYOUT_SEEDS}


# --------------------------------------------------------------------------- geometry


def test_triangulation_covers_polygons_with_holes_exactly():
    rng = np.random.default_rng(0)
    wall = np.array([[0, 0], [1.0, 0], [1.0, 2.1], [2.0, 2.1], [2.0, 0], [5, 0], [5, 3], [0, 3]])  # a door notch
    holes = [np.array([[3, 1], [3, 2], [4, 2], [4, 1.0]]), np.array([[0.2, 2.5], [0.2, 2.8], [0.6, 2.8], [0.6, 2.5]])]
    convex = np.array([[0, 0], [2, 0.5], [2.5, 2], [0.5, 2.5]])
    for outer, hs in ((wall, holes), (convex, [])):
        v, tri = triangulate(outer, hs)
        t = v[tri]
        signed = 0.5 * np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
        assert np.all(signed > 0), "triangles must be counter-clockwise"
        assert signed.sum() == pytest.approx(polygon_area(outer, hs), rel=1e-12)
        # random points: inside the polygon <=> inside exactly one triangle
        pts = rng.uniform(outer.min(0) - 0.2, outer.max(0) + 0.2, (4000, 2))
        inside = points_in_polygon(pts, polygon_edges(outer, hs))
        count = np.zeros(len(pts), int)
        for a, b, c in t:
            d1 = np.cross(b - a, pts - a)
            d2 = np.cross(c - b, pts - b)
            d3 = np.cross(a - c, pts - c)
            count += (d1 > 0) & (d2 > 0) & (d3 > 0)
        on_edge = count == 0
        assert np.all(count[inside & ~on_edge] == 1)
        assert np.all(count[~inside] == 0)
        assert (count[inside] == 1).mean() > 0.995


# --------------------------------------------------------------------------- layout (pure numpy)


def test_layout_is_deterministic_by_seed():
    a, b, c = generate_layout(11), generate_layout(11), generate_layout(12)
    assert len(a.faces) == len(b.faces)
    for fa, fb in zip(a.faces, b.faces):
        assert fa.id == fb.id and fa.object == fb.object and fa.part == fb.part
        assert np.array_equal(fa.polygon3d(), fb.polygon3d())
    assert np.array_equal(a.world_from_room, b.world_from_room)
    assert [m.kind for m in a.materials.values()] == [m.kind for m in b.materials.values()]
    assert not (len(a.faces) == len(c.faces) and np.allclose(a.world_from_room, c.world_from_room))


def test_layout_room_and_faces_are_valid(layouts):
    kinds = set()
    for seed, L in layouts.items():
        kinds.add(L.kind)
        assert 3.0 <= L.width <= 8.0 and 3.0 <= L.depth <= 8.0 and 2.3 <= L.height <= 3.5
        ids = [f.id for f in L.faces]
        assert ids == list(range(1, len(ids) + 1))
        labels = [f.label for f in L.faces]
        assert set(labels) <= LABELS
        assert labels.count("floor") == 1 and labels.count("ceiling") == 1
        assert labels.count("wall") >= len(L.footprint)
        assert any(o.kind == "door" for o in L.openings)
        for f in L.faces:
            n = f.normal
            assert abs(np.linalg.norm(n) - 1) < 1e-12
            pts = np.concatenate([f.polygon3d(), *f.holes3d()]) if f.holes else f.polygon3d()
            assert np.abs(pts @ n + f.offset).max() < 1e-9, (f.object, f.part)
            assert f.area > 1e-6
            triangulate(f.outer, f.holes)  # every face can be meshed
        # each recess has its own reveal and back faces, as plane instances
        for k, o in enumerate(sorted(L.openings, key=lambda o: (o.wall, o.a0))):
            parts = {f.part for f in L.faces if f.object == f"{o.kind}_{k}"}
            expected = {"jamb_a0", "jamb_a1", "soffit", "back"} | ({"sill"} if o.kind == "window" else set())
            assert parts == expected
        # windows are holes in their wall polygon
        n_windows = sum(o.kind == "window" for o in L.openings)
        assert sum(len(f.holes) for f in L.faces if f.object.startswith("wall_")) == n_windows
        assert any(f.label == "floor" for f in L.faces)
        assert len(L.clutter) + len(L.faces) > 50
    assert kinds == {"rect", "L"}


def test_furniture_and_clutter_stay_inside_the_room(layouts):
    for seed, L in layouts.items():
        room_from_world = np.linalg.inv(L.world_from_room)
        fp_edges = polygon_edges(L.footprint)
        max_recess = max([o.depth for o in L.openings], default=0.0)
        for f in L.faces:
            p = f.polygon3d() @ room_from_world[:3, :3].T + room_from_world[:3, 3]
            assert p[:, 2].min() > -1e-9 and p[:, 2].max() < L.height + 1e-9
            if f.role == "object":  # furniture never pokes through walls
                c = p[:, :2].mean(0, keepdims=True)
                shrunk = c + (p[:, :2] - c) * (1 - 1e-6)
                assert points_in_polygon(shrunk, fp_edges).all(), (seed, f.object, f.part)
            else:
                lo, hi = L.footprint.min(0) - max_recess - 1e-9, L.footprint.max(0) + max_recess + 1e-9
                assert np.all(p[:, :2] >= lo) and np.all(p[:, :2] <= hi)
        for c in L.clutter:
            p = c.vertices @ room_from_world[:3, :3].T + room_from_world[:3, 3]
            assert p[:, 2].min() > -1e-6 and p[:, 2].max() < L.height
            assert points_in_polygon(p[:, :2], fp_edges).mean() > 0.98, (seed, c.name)
        for i, a in enumerate(L.obstacles):
            c = a.polygon.mean(0, keepdims=True)
            assert points_in_polygon(c + (a.polygon - c) * (1 - 1e-6), fp_edges).all(), (seed, a.name)
            for b in L.obstacles[i + 1:]:
                assert not convex_polygons_overlap(a.polygon, b.polygon, 0.0), (seed, a.name, b.name)


def test_scene_mesh_never_shares_vertices_between_planes(layouts):
    mesh = build_scene_mesh(layouts[1])
    assert np.array_equal(mesh.vertex_plane_id[mesh.faces], np.repeat(mesh.face_plane_id[:, None], 3, axis=1))
    ids = {f.id: f for f in layouts[1].faces}
    for pid in np.unique(mesh.face_plane_id):
        area = 0.5 * np.linalg.norm(np.cross(*(mesh.vertices[mesh.faces[mesh.face_plane_id == pid]][:, 1:] -
                                               mesh.vertices[mesh.faces[mesh.face_plane_id == pid]][:, :1]).transpose(1, 0, 2)),
                                    axis=-1).sum()
        if pid > 0:
            assert area == pytest.approx(ids[int(pid)].area, rel=1e-9)


# --------------------------------------------------------------------------- trajectory (pure numpy)


def _rigid_repeatable_clear(generate, L, n: int, seed: int) -> np.ndarray:
    """The trajectory ``generate(L, n, seed)``, checked for what every camera path must be: rigid poses,
    the same for the same seed and different for another, at eye height, clear of walls and furniture."""
    P = generate(L, n, seed)
    assert P.shape == (n, 4, 4) and all(_rigid(T) for T in P)
    assert np.array_equal(P, generate(L, n, seed))
    assert not np.allclose(P, generate(L, n, seed + 100))
    z = P[:, 2, 3]
    assert z.min() >= 1.2 - 0.01 and z.max() <= 1.7 + 0.01
    wall_d, obj_d = camera_clearances(L, P)
    assert wall_d.min() > 0.45 and obj_d.min() > 0.3, (seed, wall_d.min(), obj_d.min())
    return P


def test_trajectory_is_smooth_handheld_and_clear_of_everything(layouts):
    for seed, L in layouts.items():
        P = _rigid_repeatable_clear(generate_trajectory, L, 90, seed)
        steps = np.linalg.norm(np.diff(P[:, :3, 3], axis=0), axis=1)
        assert steps.max() < 0.15 and steps.mean() > 0.02
        R = P[:, :3, :3]
        rel = np.einsum("nji,njk->nik", R[:-1], R[1:])
        angle = np.degrees(np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1)))
        assert angle.max() < 10.0, (seed, angle.max())
        # small roll: the camera x axis stays nearly horizontal
        assert np.degrees(np.arcsin(np.abs(R[:, 2, 0]))).max() < 6.0


def test_photo_trajectory_turns_on_a_few_spots_and_stays_clear(layouts):
    for seed, L in layouts.items():
        P = _rigid_repeatable_clear(generate_photo_trajectory, L, 36, seed)
        # photos turning on spots (decimetres apart at most), spots 0.8-2 m apart, photos on the way
        steps = np.linalg.norm(np.diff(P[:, :3, 3], axis=0), axis=1)
        assert np.mean(steps < 0.35) > 0.6 and steps.max() < 2.5 and np.ptp(P[:, :2, 3], axis=0).max() > 0.8, \
            (seed, np.round(steps, 2))
        # on a spot the camera turns (or tilts up / down at one heading): 15-65 degrees between photos
        fwd = P[:, :3, 2]
        angle = np.degrees(np.arccos(np.clip(np.einsum("ni,ni->n", fwd[:-1], fwd[1:]), -1, 1)))
        assert np.median(angle[steps < 0.35]) > 15.0, (seed, np.round(angle, 1))
        assert np.degrees(np.arcsin(np.abs(P[:, 2, 0]))).max() < 6.0  # small roll


# --------------------------------------------------------------------------- ray casting (pure numpy)


def test_raycast_depth_lies_on_the_labelled_planes_and_the_scene_is_closed():
    opts = SynthOptions(seed=3, frames=12, width=80, height=60)
    layout, poses, K = scene_setup(opts)
    scene = RaycastScene.from_layout(layout)
    faces = layout.face_by_id()
    for T in poses[::4]:
        hit = raycast(scene, K, T, 80, 60)
        two = raycast(scene, K, T, 80, 60, two_sided=True)
        assert np.array_equal(hit.depth, two.depth) and not two.backface.any()  # closed: no back seen
        assert (hit.depth > 0).all()  # inside a closed room every ray hits
        pts = _back_project(hit.depth, K, T)
        for pid in np.unique(hit.plane_id[hit.plane_id > 0]):
            f = faces[int(pid)]
            sel = hit.plane_id == pid
            assert np.abs(pts[sel] @ f.normal + f.offset).max() < 1e-9


def test_depth_noise_is_depth_dependent_quantised_and_has_holes():
    rng = np.random.default_rng(0)
    h, w = 120, 160
    depth = np.where(np.arange(w)[None, :] < w // 2, 1.0, 3.0) * np.ones((h, 1))
    cos = np.ones((h, w))
    cos[:10] = np.cos(np.radians(88))  # grazing rows
    noisy = add_depth_noise(depth, cos, rng)
    again = add_depth_noise(depth, cos, np.random.default_rng(0))
    assert np.array_equal(noisy, again)
    valid = noisy > 0
    assert valid[:10].mean() < 0.05  # grazing -> holes
    assert 0.9 < valid[10:].mean() < 0.995  # dropouts and edge shadow, but mostly valid
    assert not valid[10:, w // 2].any()  # far side of the depth edge
    near = noisy[10:, 5:w // 2 - 5][valid[10:, 5:w // 2 - 5]] - 1.0
    far = noisy[10:, w // 2 + 5:-5][valid[10:, w // 2 + 5:-5]] - 3.0
    assert 0.0005 < near.std() < 0.006 and 0.005 < far.std() < 0.05 and far.std() > 3 * near.std()
    m = DepthNoiseModel()
    step_far = 3.0 ** 2 / (m.focal_ref_px * m.baseline_m) * m.subpixel
    assert len(np.unique(np.round(far, 6))) < 40 and np.diff(np.unique(far)).min() > 0.5 * step_far
    clean = add_depth_noise(np.full((h, w), 7.0), np.ones((h, w)), rng)
    assert not clean.any()  # beyond the working range


# --------------------------------------------------------------------------- whole command, no Blender


def test_preview_engine_writes_the_layout_and_is_deterministic(tmp_path):
    opts = dict(seed=4, frames=3, width=64, height=48, engine="preview")
    synthesize(tmp_path / "a", SynthOptions(**opts), log=lambda s: None)
    synthesize(tmp_path / "b", SynthOptions(**opts), log=lambda s: None)
    assert _tree_hash(tmp_path / "a") == _tree_hash(tmp_path / "b")
    with pytest.raises(InputError, match="overwrite"):
        synthesize(tmp_path / "a", SynthOptions(**opts), log=lambda s: None)
    synthesize(tmp_path / "a", SynthOptions(**opts, overwrite=True), log=lambda s: None)
    assert _tree_hash(tmp_path / "a") == _tree_hash(tmp_path / "b")
    # noisy depth still lies near the planes
    doc = json.loads((tmp_path / "a" / "gt" / "planes.json").read_text())
    planes = {p["id"]: p for p in doc["planes"]}
    K = np.loadtxt(tmp_path / "a" / "intrinsic" / "intrinsic_depth.txt")[:3, :3]
    res = []
    for i in range(3):
        z = cv2.imread(str(tmp_path / "a" / "depth" / f"{i}.png"), -1).astype(np.float64) / 1000
        ids = cv2.imread(str(tmp_path / "a" / "gt" / "instance" / f"{i}.png"), -1)
        pts = _back_project(z, K, np.loadtxt(tmp_path / "a" / "pose" / f"{i}.txt"))
        sel = (z > 0) & (ids > 0)
        n = np.array([planes[k]["normal"] for k in ids[sel]])
        d = np.array([planes[k]["offset"] for k in ids[sel]])
        res.append(np.abs((pts[sel] * n).sum(1) + d))
        assert 0.6 < (z > 0).mean() < 0.999
    res = np.concatenate(res)
    assert 0.001 < np.median(res) < 0.02


def test_bad_arguments_are_input_errors(tmp_path, capsys):
    assert cli_main(["synth", "--out", str(tmp_path / "x"), "--frames", "0"]) == 2
    assert "frames" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli_main(["synth", "--out", str(tmp_path / "x"), "--size", "320by240"])


# --------------------------------------------------------------------------- with Blender


@pytest.fixture(scope="module")
def tiny_scene(tmp_path_factory):
    if not HAVE_BPY:
        pytest.skip("bpy is not installed")
    out = tmp_path_factory.mktemp("synth") / "room"
    rc = cli_main(["synth", "--seed", "2", "--out", str(out), "--frames", "6", "--size", "96x72",
                   "--no-depth-noise"])
    assert rc == 0
    return out


@pytest.mark.slow
def test_tiny_scene_has_the_reference_layout(tiny_scene):
    for sub in ("color", "depth", "pose", "gt/instance"):
        names = sorted(p.name for p in (tiny_scene / sub).iterdir())
        ext = {"color": ".jpg", "depth": ".png", "pose": ".txt", "gt/instance": ".png"}[sub]
        assert names == sorted(f"{i}{ext}" for i in range(6)), sub
    for f in ("intrinsic/intrinsic_color.txt", "intrinsic/intrinsic_depth.txt", "gt/planes.json", "gt/mesh.ply"):
        assert (tiny_scene / f).is_file()
    K = np.loadtxt(tiny_scene / "intrinsic" / "intrinsic_color.txt")
    assert K.shape == (4, 4) and K[0, 2] == pytest.approx(48) and K[1, 2] == pytest.approx(36)
    for i in range(6):
        assert _rigid(np.loadtxt(tiny_scene / "pose" / f"{i}.txt"))
        rgb = cv2.imread(str(tiny_scene / "color" / f"{i}.jpg"))
        assert rgb.shape == (72, 96, 3) and rgb.std() > 8 and 25 < rgb.mean() < 235  # not blank
        depth = cv2.imread(str(tiny_scene / "depth" / f"{i}.png"), -1)
        inst = cv2.imread(str(tiny_scene / "gt" / "instance" / f"{i}.png"), -1)
        assert depth.dtype == np.uint16 and inst.dtype == np.uint16 and depth.shape == inst.shape == (72, 96)
    doc = json.loads((tiny_scene / "gt" / "planes.json").read_text())
    assert doc["seed"] == 2 and np.allclose(doc["world_from_input"], np.eye(4))
    for p in doc["planes"]:
        assert p["id"] >= 1 and p["label"] in LABELS and p["area"] > 0
        assert abs(np.linalg.norm(p["normal"]) - 1) < 1e-9
        assert np.abs(np.array(p["polygon"]) @ p["normal"] + p["offset"]).max() < 1e-9


@pytest.mark.slow
def test_tiny_scene_depth_and_masks_agree_with_the_planes(tiny_scene):
    doc = json.loads((tiny_scene / "gt" / "planes.json").read_text())
    planes = {p["id"]: p for p in doc["planes"]}
    K = np.loadtxt(tiny_scene / "intrinsic" / "intrinsic_depth.txt")[:3, :3]
    seen = set()
    for i in range(6):
        z = cv2.imread(str(tiny_scene / "depth" / f"{i}.png"), -1).astype(np.float64) / 1000.0
        ids = cv2.imread(str(tiny_scene / "gt" / "instance" / f"{i}.png"), -1).astype(np.int64)
        assert (z > 0).all()  # no noise: every pixel sees a surface
        seen |= set(np.unique(ids).tolist())
        pts = _back_project(z, K, np.loadtxt(tiny_scene / "pose" / f"{i}.txt"))
        for k in np.unique(ids[ids > 0]):
            assert int(k) in planes
            sel = ids == k
            res = np.abs(pts[sel] @ np.array(planes[int(k)]["normal"]) + planes[int(k)]["offset"])
            assert np.median(res) < 0.002 and np.percentile(res, 90) < 0.02, (k, np.median(res))
    assert len(seen - {0}) >= 5
    verts, faces, vid, fid = _read_ply_ids(tiny_scene / "gt" / "mesh.ply")
    assert set(np.unique(fid).tolist()) - {0} == set(planes)
    assert np.array_equal(vid[faces], np.repeat(fid[:, None], 3, axis=1))  # no vertex shared across planes
    assert (fid == 0).any()  # clutter is in the mesh, as non-planar
    for k in (1, 2, 3):  # GT mesh vertices lie on their planes
        v = verts[np.unique(faces[fid == k])]
        assert np.abs(v @ np.array(planes[k]["normal"]) + planes[k]["offset"]).max() < 1e-4


@pytest.mark.slow
def test_blender_camera_matches_the_ray_cast_ground_truth(tmp_path):
    if not HAVE_BPY:
        pytest.skip("bpy is not installed")
    from planarrecon_blender.core.synth.render_blender import RenderSettings, decode_id_image, render_frames

    layout, poses, K = scene_setup(SynthOptions(seed=6, frames=20, width=64, height=48))
    K[0, 2] += 3.3  # an off-centre principal point goes through the lens shift
    K[1, 2] -= 2.1
    mesh = build_scene_mesh(layout)
    scene = RaycastScene.from_layout(layout)
    sel = [0, 19]
    paths = [tmp_path / f"{i}.png" for i in sel]
    render_frames(layout, mesh, poses[sel], K, 64, 48, paths, RenderSettings(), mode="id")
    for i, p in zip(sel, paths):
        rgb = cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB)
        hit = raycast(scene, K, poses[i], 64, 48)
        decoded = decode_id_image(rgb, np.unique(hit.plane_id), int(mesh.face_plane_id.max()))
        assert (decoded >= 0).mean() > 0.98
        ok = decoded >= 0
        assert (decoded[ok] == hit.plane_id[ok]).mean() > 0.99
