"""Headless batch: operators/batch.py in-process, ``planarrecon blend`` and the ``blender -b -P`` script."""

from __future__ import annotations

import json
import struct
import subprocess
import sys

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from tests import test_addon_common as common  # noqa: E402


@pytest.fixture(scope="module")
def ext():
    return common.enabled_extension()


@pytest.fixture(scope="module")
def rooms(tmp_path_factory):
    base = tmp_path_factory.mktemp("seqs")
    a = common.write_room_sequence(base / "a" / "room", n_frames=8, seed=0)
    b = common.write_room_sequence(base / "b" / "room", n_frames=8, seed=1)  # same name: outputs must not collide
    return a, b


def read_glb_json(path) -> dict:
    data = path.read_bytes()
    magic, version, length = struct.unpack("<4sII", data[:12])
    assert magic == b"glTF" and version == 2 and length == len(data)
    chunk_len, chunk_type = struct.unpack("<II", data[12:20])
    assert chunk_type == 0x4E4F534A  # JSON
    return json.loads(data[20:20 + chunk_len])


def test_run_batch_writes_blend_glb_and_summary(ext, rooms, tmp_path):
    batch = common.ext_module("operators.batch")
    (a, quads_a, _, _), (b, quads_b, _, _) = rooms
    engines = {str(a): common.FakeEngine(quads_a, package=ext.package),
               str(b): common.FakeEngine(quads_b, package=ext.package)}

    class Dispatch:  # one fake engine per input (each knows its room's exact planes)
        def __getattr__(self, name):
            return getattr(engines[Dispatch.current], name)

    def open_sequence(path):
        Dispatch.current = str(path) if str(path) in engines else str(a)
        return engines.get(str(path), engines[str(a)]).open_sequence(path)

    engine = Dispatch()
    engine.__dict__["open_sequence"] = open_sequence
    missing = tmp_path / "missing"
    out = tmp_path / "out"
    summary = batch.run_batch([str(a), str(missing), str(b)], str(out), glb=True, engine=engine, log=lambda *_: None)

    assert (summary["ok"], summary["failed"]) == (2, 1)
    on_disk = json.loads((out / "summary.json").read_text())
    assert on_disk["ok"] == 2 and [e["status"] for e in on_disk["sequences"]] == ["ok", "failed", "ok"]
    failed = on_disk["sequences"][1]
    assert str(missing) in failed["error"] and "not found" in failed["error"]
    assert sorted(p.name for p in out.iterdir()) == ["room.blend", "room.glb", "room_2.blend", "room_2.glb",
                                                      "summary.json"]  # no partial files left
    assert on_disk["sequences"][0]["planes"] == len(quads_a) and on_disk["sequences"][2]["blend"].endswith("room_2.blend")

    # the .blend is self-contained: objects, custom properties, packed textures
    bpy.ops.wm.open_mainfile(filepath=str(out / "room_2.blend"))
    coll = bpy.data.collections["PlanarRecon room"]
    obs = sorted(coll.objects, key=lambda o: o["plane_id"])
    assert [o["plane_id"] for o in obs] == sorted(q.plane_id for q in quads_b)
    assert "PlanarRecon room Cameras" in bpy.data.collections
    q = {q.plane_id: q for q in quads_b}[obs[0]["plane_id"]]
    image = obs[0].data.materials[0].node_tree.nodes["Image Texture"].image
    assert image.packed_file is not None and tuple(image.size) == (q.texture.shape[1], q.texture.shape[0])
    pixels = np.empty(image.size[0] * image.size[1] * 4, np.float32)
    image.pixels.foreach_get(pixels)
    top_row = pixels.reshape(image.size[1], image.size[0], 4)[-1, :, :3]  # Blender's last row is the top
    assert np.abs(top_row * 255 - q.texture[-1]).max() < 1.5  # baked image row 0 = the texture's last row

    # the .glb: one node per plane with its id as extras, UVs and an embedded image each
    gltf = read_glb_json(out / "room.glb")
    nodes = {n["name"]: n for n in gltf["nodes"]}
    assert sorted(nodes) == [f"Plane.{i:03d}" for i in sorted(q.plane_id for q in quads_a)]
    assert all(n["extras"]["plane_id"] == int(name.split(".")[1]) for name, n in nodes.items())
    assert all("TEXCOORD_0" in p["attributes"] for m in gltf["meshes"] for p in m["primitives"])
    assert len(gltf["images"]) == len(quads_a)
    common.clean_scene()


def test_batch_run_args_exit_code(ext, rooms, tmp_path):
    import argparse

    batch = common.ext_module("operators.batch")
    parser = argparse.ArgumentParser()
    batch.add_arguments(parser)
    (a, quads_a, _, _), _ = rooms
    engine = common.FakeEngine(quads_a, package=ext.package)
    args = parser.parse_args([str(a), "--out", str(tmp_path / "ok"), "--no-cameras"])
    assert batch.run_args(args, engine=engine) == 0
    args = parser.parse_args([str(a), str(tmp_path / "nope"), "--out", str(tmp_path / "bad")])
    assert batch.run_args(args, engine=engine) == 1
    assert (tmp_path / "bad" / "room.blend").is_file()  # the good one is still written
    common.clean_scene()


def _engine_present() -> bool:
    import importlib.util

    return all(importlib.util.find_spec(f"planarrecon_blender.{m}") is not None
               for m in ("core.pipeline", "core.mesh.build", "core.texture.bake", "core.track.plane_map"))


@pytest.mark.slow
@pytest.mark.skipif(not _engine_present(), reason="the engine is not complete in this tree")
def test_planarrecon_blend_command_with_the_real_engine(tmp_path):
    seq = common.write_room_sequence(tmp_path / "small", n_frames=6, width=80, height=60)[0]
    out = tmp_path / "out"
    done = subprocess.run([sys.executable, "-m", "planarrecon_blender.core.cli", "blend", str(seq),
                           str(tmp_path / "absent"), "--out", str(out), "--glb", "--geometry", "depth"],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 1, done.stdout + done.stderr  # one input failed
    summary = json.loads((out / "summary.json").read_text())
    ok, failed = summary["sequences"]
    assert ok["status"] == "ok" and ok["planes"] >= 2, ok
    assert failed["status"] == "failed" and "absent" in failed["error"]
    assert (out / "small.blend").stat().st_size > 0 and read_glb_json(out / "small.glb")["nodes"]


def test_blender_script_entry_point(tmp_path):
    """``blender -b -P planarrecon_blender/batch_script.py -- ...``, emulated with the bpy module: the script
    finds its package, runs the batch, writes the summary and exits non-zero for a bad input."""
    script = common.ROOT / "planarrecon_blender" / "batch_script.py"
    out = tmp_path / "out"
    code = ("import sys, runpy, bpy; script, seq, out = sys.argv[1:4]; "
            "sys.argv = ['blender', '-b', '-P', script, '--', seq, '--out', out]; "
            "runpy.run_path(script, run_name='__main__')")
    done = subprocess.run([sys.executable, "-c", code, str(script), str(tmp_path / "nothing"), str(out)],
                          capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert done.returncode == 1, done.stdout + done.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["failed"] == 1 and str(tmp_path / "nothing") in summary["sequences"][0]["error"]


def test_run_batch_gives_the_camera_height_to_captures_without_metric_scale(ext, rooms, tmp_path):
    """--camera-height reaches the reader of a COLMAP capture, and not that of a metric one."""
    import argparse

    from tests.test_readers_formats import scale_matrix, write_colmap

    batch = common.ext_module("operators.batch")
    colmap = write_colmap(tmp_path / "colmap", binary=True, model_from_engine=scale_matrix(0.25))
    calls = []

    class Recorder:  # stops every sequence at the reader, after noting what it was given
        def open_sequence(self, path, **options):
            calls.append((str(path), options))
            raise RuntimeError("stop here")

    summary = batch.run_batch([str(colmap), str(rooms[0][0])], str(tmp_path / "out"), engine=Recorder(),
                              log=lambda *_: None, camera_height_m=1.3)
    assert summary["failed"] == 2 and all("stop here" in e["error"] for e in summary["sequences"])
    assert calls[0] == (str(colmap), {"camera_height_m": 1.3}) and calls[-1] == (str(rooms[0][0]), {})
    with pytest.raises(ValueError, match="camera height"):
        batch.run_batch([str(colmap)], str(tmp_path / "out2"), engine=Recorder(), camera_height_m=0.0)
    parser = argparse.ArgumentParser()
    batch.add_arguments(parser)
    assert parser.parse_args(["a", "--out", "o", "--camera-height", "1.2"]).camera_height == 1.2
