"""Headless batch: many sequences -> one .blend (and optionally .glb) each, plus a JSON summary.

Used by ``planarrecon blend SEQ... --out DIR [--glb]`` (the bpy module) and by
``blender -b -P batch_script.py -- SEQ... --out DIR [--glb]``. Each sequence starts from an empty
scene; a failing sequence is recorded in the summary and the others are still written. Files are
written under temporary names in the output folder and renamed when complete.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import traceback
from pathlib import Path

import bpy

from . import blender_objects as bo
from .engine import EngineUnavailable, EngineWithScaleSettings, load_engine, sequence_keyframes
from .reconstruct import SceneApplier, produce

GEOMETRIES = ("auto", "depth", "mvs", "neural")
DEVICES = ("cpu", "cuda")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("sequences", nargs="+", help="posed sequence folders (or capture files)")
    parser.add_argument("--out", required=True, help="output folder: <name>.blend (+ .glb) per sequence, summary.json")
    parser.add_argument("--glb", action="store_true", help="also export <name>.glb (one node per plane, textured)")
    parser.add_argument("--geometry", choices=GEOMETRIES, default="auto", help="geometry backend (default: auto)")
    parser.add_argument("--device", choices=DEVICES, default="cpu", help="engine device (default: cpu)")
    parser.add_argument("--no-cameras", action="store_true", help="do not add the keyframe cameras")
    parser.add_argument("--camera-height", type=float, default=None, metavar="M",
                        help="captures without metric scale (COLMAP): the camera height above the floor "
                             "their scale estimate assumes, metres (default 1.5)")


def _write_json_atomic(path: Path, data) -> None:
    tmp = path.with_name(f".{path.name}.partial")
    tmp.write_text(json.dumps(data, indent=2, default=str) + "\n", encoding="utf-8")
    os.replace(tmp, path)


def _reset_scene() -> bpy.types.Scene:
    bpy.ops.wm.read_homefile(use_empty=True, use_factory_startup=True)
    return bpy.context.scene


def save_blend(path: Path) -> None:
    """Save the current file as ``path`` atomically (the session keeps its own file path)."""
    tmp = path.with_name(f".{path.stem}.partial.blend")
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp), check_existing=False, copy=True, compress=True)
    os.replace(tmp, path)


def export_glb(path: Path, collection: bpy.types.Collection) -> None:
    """Export the plane objects of ``collection`` as a binary glTF, custom properties as extras."""
    view_layer = bpy.context.view_layer
    for ob in view_layer.objects:
        ob.select_set(False)
    for ob in collection.all_objects:
        ob.select_set(True)
    tmp = path.with_name(f".{path.stem}.partial.glb")
    bpy.ops.export_scene.gltf(filepath=str(tmp), export_format="GLB", use_selection=True, export_extras=True,
                              export_cameras=False, export_yup=True, export_apply=False, export_texcoords=True,
                              export_normals=True, export_materials="EXPORT", export_image_format="AUTO")
    os.replace(tmp, path)


def _unique_stem(name: str, used: set[str]) -> str:
    stem = "".join(c if c.isalnum() or c in "-_." else "_" for c in name) or "sequence"
    candidate, n = stem, 2
    while candidate in used:
        candidate, n = f"{stem}_{n}", n + 1
    used.add(candidate)
    return candidate


def reconstruct_into_scene(scene: bpy.types.Scene, path: str, config, engine, create_cameras: bool = True,
                           log=print) -> SceneApplier:
    """Import ``path`` (cameras optional) and reconstruct it synchronously into ``scene``."""
    applier = SceneApplier(scene, path, config)
    if create_cameras:
        sequence = engine.open_sequence(path)
        keys = sequence_keyframes(sequence, config.keyframe_mode, config.keyframe_translation_m,
                                  config.keyframe_rotation_deg)
        bo.create_keyframe_cameras(scene, sequence, keys)

    printed: list = [None]

    def apply(message):
        applier.apply(message)
        if type(message).__name__ in ("FragmentBuilt", "Finished"):
            log(f"  {applier.status_text}")
        elif type(message).__name__ == "Preparing" and message.milestone != printed[0]:
            printed[0] = message.milestone  # a photo set's stereo: one line per tenth
            log(f"  {applier.status_text}")

    produce(engine, path, config, emit=apply, is_cancelled=lambda: False, live_meshes=False)
    return applier


def run_batch(sequences: list[str], out_dir: str, *, glb: bool = False, config=None, create_cameras: bool = True,
              engine=None, log=print, camera_height_m: float | None = None) -> dict:
    """Reconstruct each sequence into its own .blend (and .glb); returns the summary (also summary.json).
    camera_height_m: the scale estimate's camera height for captures without metric scale."""
    from types import SimpleNamespace

    from ..core.config import ReconConfig

    config = config or ReconConfig()
    if camera_height_m is not None and not 0 < camera_height_m < float("inf"):
        raise ValueError(f"camera height must be a positive number of metres, not {camera_height_m}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    try:
        engine = engine or load_engine()
    except EngineUnavailable as exc:
        engine, engine_error = None, str(exc)
    else:
        engine_error = None
        if camera_height_m is not None:
            engine = EngineWithScaleSettings(engine, SimpleNamespace(capture_scale=0.0, camera_height_m=camera_height_m))
    used: set[str] = set()
    entries = []
    for seq_path in sequences:
        started = time.perf_counter()
        entry: dict = {"input": str(seq_path), "status": "failed"}
        entries.append(entry)
        log(f"PlanarRecon: {seq_path}")
        try:
            if engine is None:
                raise EngineUnavailable(engine_error)
            scene = _reset_scene()
            applier = reconstruct_into_scene(scene, str(seq_path), config, engine, create_cameras, log=log)
            if applier.error:
                raise RuntimeError(applier.error)
            stem = _unique_stem(applier.sequence_name or Path(seq_path).name, used)
            blend = out / f"{stem}.blend"
            save_blend(blend)
            entry.update(name=applier.sequence_name, planes=applier.plane_count, blend=str(blend),
                         frames=applier.frames_total)
            collection = applier.objects.collection
            if "keyframes" in collection:
                entry["keyframes"] = int(collection["keyframes"])
            if glb:
                glb_path = out / f"{stem}.glb"
                export_glb(glb_path, collection)
                entry["glb"] = str(glb_path)
            entry["status"] = "ok"
        except Exception as exc:  # noqa: BLE001 - one bad sequence must not stop the others
            entry["error"] = str(exc) or type(exc).__name__
            entry["details"] = traceback.format_exc(limit=4)
            log(f"  failed: {entry['error']}")
        entry["seconds"] = round(time.perf_counter() - started, 3)
    summary = {"out": str(out), "ok": sum(e["status"] == "ok" for e in entries),
               "failed": sum(e["status"] != "ok" for e in entries), "sequences": entries,
               "config": config.to_dict() if hasattr(config, "to_dict") else None}
    _write_json_atomic(out / "summary.json", summary)
    return summary


def config_from_args(args):
    import dataclasses

    from ..core.config import ReconConfig

    return dataclasses.replace(ReconConfig(), geometry=args.geometry, device=args.device)


def run_args(args, engine=None) -> int:
    """Run a parsed command line; exit code 0 when every sequence succeeded, 1 otherwise."""
    summary = run_batch(args.sequences, args.out, glb=args.glb, config=config_from_args(args),
                        create_cameras=not args.no_cameras, engine=engine,
                        camera_height_m=getattr(args, "camera_height", None))
    print(f"PlanarRecon: {summary['ok']} ok, {summary['failed']} failed; summary in "
          f"{Path(args.out) / 'summary.json'}")
    return 0 if summary["failed"] == 0 else 1


def script_argv(argv: list[str] | None = None) -> list[str]:
    """The arguments after ``--`` on Blender's command line (all of them when there is no ``--``)."""
    argv = sys.argv if argv is None else argv
    return argv[argv.index("--") + 1:] if "--" in argv else argv[1:]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="blender -b -P batch_script.py --",
                                     description="PlanarRecon headless batch: sequences -> .blend (+ .glb)")
    add_arguments(parser)
    return run_args(parser.parse_args(script_argv(argv) if argv is None else argv))
