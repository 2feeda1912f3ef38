"""The Blender extension end to end, in background mode through the bpy module: build and validate
the zip, install it into a temporary extensions repository, enable it, import a sequence, reconstruct,
and check the objects, UVs, materials, packed images, custom properties, undo and a render."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
import zipfile

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from tests import test_addon_common as common  # noqa: E402

ENGINE_MODULES = ("core.pipeline", "core.mesh.build", "core.texture.bake", "core.track.plane_map")


def engine_missing() -> list[str]:
    return [m for m in ENGINE_MODULES
            if importlib.util.find_spec(f"planarrecon_blender.{m}") is None]


@pytest.fixture(scope="module")
def ext():
    return common.enabled_extension()


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    return common.write_room_sequence(tmp_path_factory.mktemp("seq") / "room", n_frames=12)


@pytest.fixture
def scene(ext):
    return common.clean_scene()


@pytest.fixture
def fake_engine(ext, room, monkeypatch):
    engine = common.FakeEngine(room[1], package=ext.package)
    monkeypatch.setattr(common.ext_module("operators.reconstruct"), "load_engine", lambda: engine)
    return engine


# ----------------------------------------------------------------------------------------------
# packaging


def test_zip_layout_and_blender_validator(ext):
    build_addon = common.load_build_addon()
    with zipfile.ZipFile(ext.zip_path) as zf:
        names = zf.namelist()
    assert ext.zip_path.name == "planarrecon_blender-0.1.0.zip"
    for required in ("blender_manifest.toml", "__init__.py", "addon.py", "preferences.py", "panels.py", "props.py",
                     "core/__init__.py", "core/config.py", "core/io/open.py", "operators/__init__.py",
                     "operators/reconstruct.py", "operators/import_sequence.py", "operators/blender_objects.py"):
        assert required in names, required
    assert not [n for n in names if "__pycache__" in n or n.endswith(".pyc")]
    blender_ext = build_addon.find_blender_ext()
    assert blender_ext is not None and blender_ext.is_file()
    ok, output = build_addon.validate_zip(ext.zip_path, blender_ext)
    assert ok, output
    # a manifest the validator rejects is caught (the check can fail)
    bad = ext.zip_path.with_name("bad.zip")
    with zipfile.ZipFile(ext.zip_path) as src, zipfile.ZipFile(bad, "w") as dst:
        for n in src.namelist():
            data = src.read(n)
            if n == "blender_manifest.toml":
                data = data.replace(b'type = "add-on"', b'type = "not-a-type"')
            dst.writestr(n, data)
    assert not build_addon.validate_zip(bad, blender_ext)[0]


def test_build_script_command_line(tmp_path):
    done = subprocess.run([sys.executable, str(common.ROOT / "build_addon.py"), "--out", str(tmp_path)],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "extension validate: passed" in done.stdout
    assert (tmp_path / "planarrecon_blender-0.1.0.zip").is_file()
    assert not list(tmp_path.glob(".*partial"))


def test_package_import_does_not_import_bpy():
    code = "import sys, planarrecon_blender; assert 'bpy' not in sys.modules; print('ok')"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0 and "ok" in done.stdout, done.stderr


def test_extension_registers_operators_settings_and_menu(ext, scene):
    assert ext.package == common.ADDON_MODULE
    assert ext.package in bpy.context.preferences.addons
    assert hasattr(bpy.ops.planarrecon, "import_sequence") and hasattr(bpy.ops.planarrecon, "reconstruct")
    settings = scene.planarrecon
    from planarrecon_blender.core.config import ReconConfig

    assert settings.geometry == "AUTO" and settings.device == "CPU"
    assert settings.keyframe_translation_m == pytest.approx(ReconConfig().keyframe_translation_m)
    assert settings.voxel_size_m == pytest.approx(ReconConfig().voxel_size_m)
    prefs = bpy.context.preferences.addons[ext.package].preferences
    assert hasattr(prefs, "dependencies_directory") and hasattr(prefs, "wheels_directory")
    menu_funcs = [f.__module__ for f in bpy.types.TOPBAR_MT_file_import._dyn_ui_initialize()]
    assert f"{ext.package}.operators.import_sequence" in menu_funcs
    assert "PLANARRECON_PT_main" in dir(bpy.types)


# ----------------------------------------------------------------------------------------------
# import


def test_import_creates_keyframe_cameras_that_project_like_opencv(ext, scene, room):
    from bpy_extras.object_utils import world_to_camera_view
    from mathutils import Vector

    folder, quads, K, poses = room
    assert bpy.ops.planarrecon.import_sequence(directory=str(folder), create_cameras=True) == {"FINISHED"}
    settings = scene.planarrecon
    assert settings.sequence_name == "room" and settings.frame_count == len(poses) and settings.has_depth
    cams = bpy.data.collections["PlanarRecon room Cameras"]
    cam_obs = sorted(cams.objects, key=lambda o: o["frame_index"])
    assert cam_obs and all(o.type == "CAMERA" for o in cam_obs)
    w, h = scene.render.resolution_x, scene.render.resolution_y
    assert (w, h) == (96, 72)
    rng = np.random.default_rng(0)
    for ob in cam_obs[:4]:
        i = ob["frame_index"]
        pose = poses[i]
        bg = ob.data.background_images[0]
        assert ob.data.show_background_images and bg.image is not None and tuple(bg.image.size) == (96, 72)
        # points in front of the camera project to the same pixels as with K and the OpenCV pose
        pts_cam = np.column_stack([rng.uniform(-1, 1, 20), rng.uniform(-0.7, 0.7, 20), rng.uniform(1, 3, 20)])
        pts = pts_cam @ pose[:3, :3].T + pose[:3, 3]
        uv_cv = (pts_cam[:, :2] / pts_cam[:, 2:]) @ K[:2, :2].T + K[:2, 2]
        uv_bl = []
        for p in pts:
            x, y, _ = world_to_camera_view(scene, ob, Vector(p))
            uv_bl.append((x * w, (1 - y) * h))
        assert np.abs(np.array(uv_bl) - uv_cv).max() < 1e-3


def test_import_reports_reader_errors_naming_the_file(ext, scene, tmp_path):
    with pytest.raises(RuntimeError, match="sequence not found") as info:
        bpy.ops.planarrecon.import_sequence(directory=str(tmp_path / "missing"))
    assert str(tmp_path / "missing") in str(info.value)
    broken = tmp_path / "broken"
    (broken / "color").mkdir(parents=True)
    (broken / "pose").mkdir()
    with pytest.raises(RuntimeError, match="intrinsic"):
        bpy.ops.planarrecon.import_sequence(directory=str(broken))
    assert "PlanarRecon broken Cameras" not in bpy.data.collections


def test_import_applies_the_capture_scale_settings(ext, scene, room, tmp_path):
    """A COLMAP model in quarter metres: the scene's Capture Scale (or the camera height the
    estimate assumes) makes the keyframe cameras metric; a metric capture ignores both."""
    from tests.test_readers_formats import scale_matrix, scene as format_scene, write_colmap

    root = write_colmap(tmp_path / "colmap", binary=True, model_from_engine=scale_matrix(0.25))
    true_centres = format_scene()[0][:, :3, 3]

    def distances(centres: np.ndarray) -> np.ndarray:  # pairwise: blind to the up estimate's turn
        return np.linalg.norm(centres[:, None] - centres[None], axis=2)

    def import_with(path, capture_scale, camera_height_m):
        common.clean_scene()
        settings = bpy.context.scene.planarrecon
        settings.capture_scale, settings.camera_height_m = capture_scale, camera_height_m
        assert bpy.ops.planarrecon.import_sequence(directory=str(path), create_cameras=True) == {"FINISHED"}
        cams = sorted((o for o in bpy.data.objects if o.type == "CAMERA"), key=lambda o: o["frame_index"])
        return [int(o["frame_index"]) for o in cams], np.array([o.matrix_world.translation for o in cams])

    index, centres = import_with(root, 4.0, 1.5)
    assert len(index) >= 2 and np.allclose(distances(centres), distances(true_centres[index]), atol=1e-6)
    with pytest.warns(UserWarning, match="estimated [0-9.]+ m per unit"):  # the estimate says so
        index, centres = import_with(root, 0.0, 1.4)  # told the scene's true camera height
    assert np.allclose(distances(centres), distances(true_centres[index]), rtol=0.03, atol=1e-3)
    with pytest.warns(UserWarning, match="assumed 1.50 m"):
        index, centres = import_with(root, 0.0, 1.5)  # the default height: 1.5 / 1.4 too large
    assert np.allclose(distances(centres), 1.5 / 1.4 * distances(true_centres[index]), rtol=0.03, atol=1e-3)
    index, centres = import_with(room[0], 4.0, 1.2)  # metric: the settings do not apply
    assert np.allclose(centres, room[3][index][:, :3, 3], atol=1e-6)


def test_import_without_cameras(ext, scene, room):
    assert bpy.ops.planarrecon.import_sequence(directory=str(room[0]), create_cameras=False) == {"FINISHED"}
    assert scene.planarrecon.sequence_path == str(room[0])
    assert not [o for o in bpy.data.objects if o.type == "CAMERA"]


# ----------------------------------------------------------------------------------------------
# reconstruct (synchronous in background mode), with the fake engine of exact planes


def _plane_objects(name="PlanarRecon room"):
    coll = bpy.data.collections[name]
    return sorted(coll.objects, key=lambda o: o["plane_id"])


def test_reconstruct_builds_textured_plane_objects(ext, scene, room, fake_engine):
    folder, quads, K, poses = room
    bpy.ops.planarrecon.import_sequence(directory=str(folder), create_cameras=True)
    assert bpy.ops.planarrecon.reconstruct(geometry="AUTO", device="CPU") == {"FINISHED"}
    obs = _plane_objects()
    by_id = {q.plane_id: q for q in quads}
    assert [o["plane_id"] for o in obs] == sorted(by_id)  # the spurious plane 999 was removed again
    centres = fake_engine.camera_centres                   # the final meshes knew the keyframe cameras
    assert centres.ndim == 2 and centres.shape[1] == 3 and len(centres) >= 1
    assert all(np.isclose(np.linalg.norm(poses[:, :3, 3] - c, axis=1), 0, atol=1e-9).any() for c in centres)
    assert [o.name for o in obs] == [f"Plane.{i:03d}" for i in sorted(by_id)]
    for ob in obs:
        q = by_id[ob["plane_id"]]
        mesh = ob.data
        co = np.empty(len(mesh.vertices) * 3, np.float32)
        mesh.vertices.foreach_get("co", co)
        co = co.reshape(-1, 3)
        assert np.abs(co @ q.normal + q.offset).max() < 1e-5  # on its plane
        assert np.allclose(ob["normal"], q.normal) and ob["offset"] == pytest.approx(q.offset)
        assert ob["area"] == pytest.approx(q.size_u * q.size_v, rel=1e-5)
        assert ob["label"] in ("floor", "ceiling", "wall")
        assert len(mesh.polygons) == 2 and len(mesh.uv_layers) == 1
        uv = np.empty(len(mesh.loops) * 2, np.float32)
        mesh.uv_layers[0].data.foreach_get("uv", uv)
        assert uv.min() >= 0 and uv.max() <= 1 and np.ptp(uv) == pytest.approx(1)
        # polygon normals agree with the plane normal (faces are counter-clockwise seen from the normal)
        normals = np.empty(len(mesh.polygons) * 3, np.float32)
        mesh.polygons.foreach_get("normal", normals)
        assert np.allclose(normals.reshape(-1, 3), q.normal, atol=1e-5)
        mat = mesh.materials[0]
        bsdf = next(n for n in mat.node_tree.nodes if n.type == "BSDF_PRINCIPLED")
        link = bsdf.inputs["Base Color"].links[0]
        image = link.from_node.image
        assert link.from_node.type == "TEX_IMAGE" and image is not None
        assert image.packed_file is not None
        assert tuple(image.size) == (q.texture.shape[1], q.texture.shape[0])
    coll = bpy.data.collections["PlanarRecon room"]
    assert coll["planes"] == len(quads) and coll["keyframes"] > 0 and len(coll["world_from_input"]) == 16
    assert not coll["cancelled"]


def test_reconstruct_again_replaces_the_collection(ext, scene, room, fake_engine):
    bpy.ops.planarrecon.import_sequence(directory=str(room[0]), create_cameras=False)
    bpy.ops.planarrecon.reconstruct()
    counts = (len(bpy.data.objects), len(bpy.data.meshes), len(bpy.data.materials), len(bpy.data.images))
    bpy.ops.planarrecon.reconstruct()
    assert (len(bpy.data.objects), len(bpy.data.meshes), len(bpy.data.materials), len(bpy.data.images)) == counts
    assert [c.name for c in bpy.data.collections] == ["PlanarRecon room"]
    assert len(_plane_objects()) == len(room[1])


def test_reconstruct_without_sequence_reports_an_error(ext, scene, fake_engine):
    with pytest.raises(RuntimeError, match="import one first"):
        bpy.ops.planarrecon.reconstruct()


def test_reconstruct_operator_arguments_override_scene_settings(ext, scene, room, fake_engine, monkeypatch):
    rec = common.ext_module("operators.reconstruct")
    seen = []
    real = rec.produce
    monkeypatch.setattr(rec, "produce", lambda engine, path, config, **kw: (seen.append(config),
                                                                           real(engine, path, config, **kw))[1])
    scene.planarrecon.sequence_path = str(room[0])
    scene.planarrecon.geometry = "MVS"
    scene.planarrecon.voxel_size_m = 0.05
    bpy.ops.planarrecon.reconstruct()
    bpy.ops.planarrecon.reconstruct(geometry="DEPTH", device="CUDA")
    assert (seen[0].geometry, seen[0].device, seen[0].voxel_size_m) == ("mvs", "cpu", pytest.approx(0.05))
    assert (seen[1].geometry, seen[1].device) == ("depth", "cuda")
    assert seen[0].mesh.fill_hidden_m > 0
    assert seen[0].far_walls.enabled
    scene.planarrecon.fill_hidden = False
    scene.planarrecon.far_walls = False
    bpy.ops.planarrecon.reconstruct()
    assert seen[2].mesh.fill_hidden_m == 0.0
    assert not seen[2].far_walls.enabled


def test_reconstruct_is_undoable(ext, scene, room, fake_engine):
    """The operator has the UNDO flag; Blender pushes the undo step after it in the UI (in background
    mode operators called from Python do not push, so the test pushes like the UI would) and undo /
    redo then remove and restore the whole result."""
    op_class = getattr(bpy.types, "PLANARRECON_OT_reconstruct")
    assert {"REGISTER", "UNDO"} <= set(op_class.bl_options)
    win = bpy.context.window_manager.windows[0]
    with bpy.context.temp_override(window=win, screen=win.screen):
        bpy.ops.planarrecon.import_sequence(directory=str(room[0]), create_cameras=False)
        bpy.ops.ed.undo_push(message="before reconstruct")
        bpy.ops.planarrecon.reconstruct()
        bpy.ops.ed.undo_push(message="Reconstruct Planes")
        assert "PlanarRecon room" in bpy.data.collections
        bpy.ops.ed.undo()
        assert "PlanarRecon room" not in bpy.data.collections
        assert not [o for o in bpy.data.objects if o.name.startswith("Plane.")]
        bpy.ops.ed.redo()
        obs = _plane_objects()
        assert len(obs) == len(room[1])
        image = obs[0].data.materials[0].node_tree.nodes["Image Texture"].image
        assert image.packed_file is not None and tuple(image.size) == (400, 300)
        pixels = np.empty(400 * 300 * 4, np.float32)
        image.pixels.foreach_get(pixels)
        assert pixels.reshape(-1, 4)[:, :3].std() > 0.02  # the texture survived undo / redo


def test_render_of_the_result_matches_the_input_frame(ext, scene, room, fake_engine, tmp_path):
    """Workbench, flat light, texture colours: the rendered planes seen from a keyframe camera look like
    that keyframe's photo (camera conversion, UVs and image orientation all have to be right)."""
    import cv2

    folder = room[0]
    bpy.ops.planarrecon.import_sequence(directory=str(folder), create_cameras=True)
    bpy.ops.planarrecon.reconstruct()
    scene.render.engine = "BLENDER_WORKBENCH"
    scene.display.shading.light = "FLAT"
    scene.display.shading.color_type = "TEXTURE"
    scene.view_settings.view_transform = "Standard"
    scene.render.dither_intensity = 0.0
    errors = []
    for cam_name in ("Cam.000", "Cam.004"):
        cam = bpy.data.objects[cam_name]
        scene.camera = cam
        scene.render.filepath = str(tmp_path / f"{cam_name}.png")
        bpy.ops.render.render(write_still=True)
        rendered = cv2.imread(scene.render.filepath)[:, :, ::-1].astype(np.float32)
        photo = cv2.imread(str(folder / "color" / f"{cam['frame_index']}.png"))[:, :, ::-1].astype(np.float32)
        assert rendered.shape == photo.shape
        assert rendered.std() > 20  # not blank
        err = np.abs(rendered - photo).mean()
        baseline = np.abs(np.roll(photo, 6, axis=1) - photo).mean()  # a 6-pixel misregistration
        errors.append((err, baseline))
        assert err < 0.35 * baseline, (cam_name, err, baseline)


# ----------------------------------------------------------------------------------------------
# the real engine, when all of it is present


@pytest.mark.slow
@pytest.mark.skipif(bool(engine_missing()), reason=f"engine modules missing: {engine_missing()}")
def test_real_engine_import_and_reconstruct(ext, scene, tmp_path):
    """The real engine through the add-on (coarse 8 cm voxels to stay fast): planes on the room's walls and
    floor, textured and packed, and a render from a keyframe camera that resembles the photo."""
    import cv2

    folder, quads, K, poses = common.write_room_sequence(tmp_path / "room", n_frames=12, width=96, height=72)
    bpy.ops.planarrecon.import_sequence(directory=str(folder), create_cameras=True)
    scene.planarrecon.voxel_size_m = 0.08
    assert bpy.ops.planarrecon.reconstruct(geometry="DEPTH", device="CPU") == {"FINISHED"}
    obs = _plane_objects()
    assert len(obs) >= 3
    gt = {q.plane_id: q for q in quads}
    for ob in obs:
        assert len(ob.data.polygons) > 0 and len(ob.data.uv_layers) == 1
        image = next(n.image for n in ob.data.materials[0].node_tree.nodes if n.type == "TEX_IMAGE")
        assert image.packed_file is not None and min(image.size) > 0
        # each plane lies on one of the room's faces (within 5 degrees and 5 cm; either normal sign)
        n, d = np.array(ob["normal"]), ob["offset"]
        assert any(abs(n @ q.normal) > np.cos(np.radians(5)) and abs(d - np.sign(n @ q.normal) * q.offset) < 0.05
                   for q in gt.values()), (ob.name, n, d)
    labels = {ob["label"] for ob in obs}
    assert "floor" in labels and "wall" in labels
    scene.render.engine = "BLENDER_WORKBENCH"
    scene.display.shading.light = "FLAT"
    scene.display.shading.color_type = "TEXTURE"
    scene.view_settings.view_transform = "Standard"
    scene.render.dither_intensity = 0.0
    cam = bpy.data.objects["Cam.000"]
    scene.camera = cam
    scene.render.filepath = str(tmp_path / "real.png")
    bpy.ops.render.render(write_still=True)
    rendered = cv2.imread(scene.render.filepath).astype(np.float32)
    photo = cv2.imread(str(folder / "color" / f"{cam['frame_index']}.png")).astype(np.float32)
    baseline = np.abs(np.roll(photo, 6, axis=1) - photo).mean()
    assert rendered.std() > 20 and np.abs(rendered - photo).mean() < 0.6 * baseline


def test_engine_preload_runs_once_in_the_background(ext):
    """After an interactive import the engine is imported in a background thread, once; a failing
    import is left for the operator that needs the engine to report."""
    import threading

    engine_mod = common.ext_module("operators.engine")
    engine_mod._preload_thread = None
    started, release, calls = threading.Event(), threading.Event(), []

    def slow_loader():
        calls.append(threading.current_thread().name)
        started.set()
        release.wait(5)

    thread = engine_mod.preload_engine_async(loader=slow_loader, extra=lambda: calls.append("extra"))
    assert started.wait(5) and thread is not None and thread is not threading.current_thread()
    assert engine_mod.preload_engine_async(loader=slow_loader) is None    # one is running: no second
    release.set()
    thread.join(5)
    assert calls == ["planarrecon-preload", "extra"]
    engine_mod._preload_thread = None

    def broken():
        raise ModuleNotFoundError("No module named 'torch'", name="torch")

    escaped = []
    hook, threading.excepthook = threading.excepthook, lambda args: escaped.append(args.exc_type)
    try:
        thread = engine_mod.preload_engine_async(loader=broken)
        thread.join(5)
    finally:
        threading.excepthook = hook
        engine_mod._preload_thread = None
    assert not thread.is_alive() and escaped == []
