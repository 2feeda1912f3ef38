"""operators/blender_objects.py: meshes, UVs, images, materials and cameras from numpy, and their speed."""

from __future__ import annotations

import time

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from tests import test_addon_common as common  # noqa: E402


@pytest.fixture(scope="module")
def bo():
    common.enabled_extension()
    return common.ext_module("operators.blender_objects")


@pytest.fixture
def scene(bo):
    return common.clean_scene()


def _plane_records(n: int, rng, tex_px: int = 128, verts: int = 12):
    """n planes (id 1..n), each a convex polygon fan of ``verts`` vertices with a random texture."""
    planes_mod = common.ext_module("core.planes")
    planes, meshes = [], []
    for i in range(n):
        ang = np.sort(rng.uniform(0, 2 * np.pi, verts))
        r = rng.uniform(0.5, 1.5)
        uv = np.column_stack([0.5 + 0.5 * np.cos(ang), 0.5 + 0.5 * np.sin(ang)]).astype(np.float32)
        z = float(i) * 0.1
        vertices = np.column_stack([r * np.cos(ang), r * np.sin(ang), np.full(verts, z)])
        faces = np.array([[0, k, k + 1] for k in range(1, verts - 1)])
        image = rng.integers(0, 256, size=(tex_px, tex_px, 3), dtype=np.uint8)
        planes.append(planes_mod.Plane(id=i + 1, normal=np.array([0.0, 0.0, 1.0]), offset=-z,
                                       points=vertices.astype(np.float32), support=10.0, label="horizontal",
                                       fragments_seen=[0, 1]))
        meshes.append(planes_mod.PlaneMesh(plane_id=i + 1, vertices=vertices, faces=faces, uv=uv, image=image))
    return planes, meshes


def test_fill_mesh_round_trip(bo, scene):
    rng = np.random.default_rng(0)
    V = rng.normal(size=(50, 3))
    F = np.array([[i, i + 1, i + 2] for i in range(48)])
    uv = rng.uniform(size=(50, 2))
    mesh = bo.mesh_from_arrays("m", V, F, uv)
    co = np.empty(150, np.float32)
    mesh.vertices.foreach_get("co", co)
    assert np.allclose(co.reshape(-1, 3), V, atol=1e-6)
    corner = np.empty(F.size, np.int32)
    mesh.loops.foreach_get("vertex_index", corner)
    assert (corner.reshape(-1, 3) == F).all()
    loop_uv = np.empty(F.size * 2, np.float32)
    mesh.uv_layers["UVMap"].data.foreach_get("uv", loop_uv)
    assert np.allclose(loop_uv.reshape(-1, 2), uv[F.ravel()], atol=1e-6)
    assert mesh.validate() is False  # nothing needed fixing
    # refill in place (the live view updates a plane's mesh) with different sizes
    bo.fill_mesh(mesh, V[:4], np.array([[0, 1, 2], [0, 2, 3]]), uv[:4])
    assert len(mesh.vertices) == 4 and len(mesh.polygons) == 2 and len(mesh.uv_layers) == 1
    with pytest.raises(ValueError, match="out of range"):
        bo.fill_mesh(mesh, V[:3], np.array([[0, 1, 3]]))


def test_image_from_array_keeps_orientation_and_packs(bo, scene):
    rgb = np.zeros((4, 6, 3), np.uint8)
    rgb[0, 0] = (255, 0, 0)  # top-left red
    rgb[3, 5] = (0, 0, 255)  # bottom-right blue
    image = bo.image_from_array("t", rgb)
    assert image.packed_file is not None and tuple(image.size) == (6, 4)
    px = np.empty(6 * 4 * 4, np.float32)
    image.pixels.foreach_get(px)
    px = px.reshape(4, 6, 4)  # Blender rows run bottom to top
    assert np.allclose(px[3, 0, :3], (1, 0, 0)) and np.allclose(px[0, 5, :3], (0, 0, 1))
    with pytest.raises(ValueError):
        bo.image_from_array("bad", np.zeros((4, 4), np.uint8))


def test_camera_with_off_centre_principal_point_projects_like_opencv(bo, scene):
    from bpy_extras.object_utils import world_to_camera_view
    from mathutils import Vector

    from tests.scenes import look_at

    w, h = 160, 100
    K = np.array([[150.0, 0, 70.0], [0, 150.0, 58.0], [0, 0, 1]])
    pose = look_at(np.array([1.0, -2.0, 1.5]), np.array([0.3, 1.0, 0.9]))
    ob = bo.camera_object("c", pose, K, w, h)
    scene.collection.objects.link(ob)
    scene.render.resolution_x, scene.render.resolution_y = w, h
    rng = np.random.default_rng(1)
    pts_cam = np.column_stack([rng.uniform(-1, 1, 30), rng.uniform(-0.6, 0.6, 30), rng.uniform(0.5, 4, 30)])
    pts = pts_cam @ pose[:3, :3].T + pose[:3, 3]
    uv_cv = (pts_cam[:, :2] / pts_cam[:, 2:]) @ K[:2, :2].T + K[:2, 2]
    uv_bl = np.array([(x * w, (1 - y) * h) for x, y, _ in (world_to_camera_view(scene, ob, Vector(p)) for p in pts)])
    assert np.abs(uv_bl - uv_cv).max() < 1e-3
    # the camera looks along its OpenCV +z axis
    forward = -np.array(ob.matrix_world.to_3x3().col[2])
    assert np.allclose(forward, pose[:3, 2], atol=1e-6)


def test_remove_collection_removes_only_its_own_data(bo, scene):
    rng = np.random.default_rng(2)
    planes, meshes = _plane_records(3, rng, tex_px=8)
    user_image = bpy.data.images.new("user", 4, 4)
    user_mesh = bpy.data.meshes.new("user")
    coll = bo.replace_collection(scene, "PlanarRecon x")
    objs = bo.PlaneObjects(coll)
    for p, m in zip(planes, meshes):
        objs.upsert(p, m)
    assert len(bpy.data.images) == 4 and len(bpy.data.materials) == 3
    objs.remove(2)
    assert objs.plane_ids == [1, 3] and len(bpy.data.images) == 3 and len(bpy.data.meshes) == 3
    coll2 = bo.replace_collection(scene, "PlanarRecon x")
    assert len(coll2.objects) == 0
    assert list(bpy.data.images) == [user_image] and list(bpy.data.meshes) == [user_mesh]
    assert len(bpy.data.materials) == 0 and len(bpy.data.objects) == 0


def test_plane_properties(bo, scene):
    rng = np.random.default_rng(3)
    planes, meshes = _plane_records(1, rng, tex_px=8)
    coll = bo.replace_collection(scene, "PlanarRecon y")
    ob = bo.PlaneObjects(coll).upsert(planes[0], meshes[0])
    assert ob["plane_id"] == 1 and list(ob["normal"]) == [0.0, 0.0, 1.0] and ob["offset"] == 0.0
    assert ob["label"] == "horizontal" and list(ob["fragments_seen"]) == [0, 1]
    assert ob["area"] == pytest.approx(meshes[0].area)
    assert len(ob["centroid"]) == 3


def test_image_from_png_matches_image_from_array(bo, scene):
    textures = common.ext_module("operators.textures")
    rng = np.random.default_rng(5)
    rgb = rng.integers(0, 256, size=(5, 7, 3), dtype=np.uint8)
    a = bo.image_from_array("a", rgb)
    b = bo.image_from_png("b", textures.encode_png(rgb), 7, 5)
    assert b.packed_file is not None and tuple(b.size) == (7, 5)
    pa, pb = np.empty(140, np.float32), np.empty(140, np.float32)
    a.pixels.foreach_get(pa)
    b.pixels.foreach_get(pb)
    assert np.abs(pa - pb).max() < 1e-6


def test_hundred_textured_planes_timing(bo, scene, capsys):
    """Creates 100 textured plane objects (12-vertex polygons, random-noise textures, the worst case for
    PNG packing) and prints the time, from raw arrays (Blender encodes while packing) and from PNG bytes
    (encoded beforehand, as the worker thread does); speed is reported, not asserted."""
    textures = common.ext_module("operators.textures")
    rng = np.random.default_rng(4)
    for tex_px in (128, 256):
        planes, meshes = _plane_records(100, rng, tex_px=tex_px)
        start = time.perf_counter()
        pngs = [textures.encode_png(m.image) for m in meshes]
        encode_s = time.perf_counter() - start
        for label, pngs_used in (("arrays", [None] * 100), ("PNG bytes", pngs)):
            common.clean_scene()
            coll = bo.replace_collection(bpy.context.scene, "PlanarRecon timing")
            objs = bo.PlaneObjects(coll)
            start = time.perf_counter()
            for p, m, png in zip(planes, meshes, pngs_used):
                objs.upsert(p, m, png)
            seconds = time.perf_counter() - start
            assert len(coll.objects) == 100 and all(i.packed_file is not None for i in bpy.data.images)
            with capsys.disabled():
                print(f"\n100 textured plane objects, {tex_px}x{tex_px} px, from {label}: {seconds:.3f} s"
                      + (f" (+ {encode_s:.3f} s PNG encoding in the worker)" if label == "PNG bytes" else ""))
