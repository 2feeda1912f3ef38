"""``planarrecon reconstruct SEQ --out DIR``: posed sequence -> planes.json, planes.ply, planes_mesh.ply,
and (unless --no-texture) the textured planes.glb, planes.obj/.mtl/.png and a preview.png.

Ctrl-C stops the run and still writes the planes built so far.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("sequence", metavar="SEQ", help="posed sequence (e.g. a ScanNet-layout folder)")
    parser.add_argument("--out", required=True, metavar="DIR", help="output folder (created if missing)")
    parser.add_argument("--geometry", default="auto", choices=["depth", "mvs", "neural", "auto"],
                        help="fragment geometry backend (default auto: depth when the input has depth, else mvs)")
    parser.add_argument("--device", default="cpu", choices=["cpu", "cuda"], help="torch device (default cpu)")
    parser.add_argument("--neural-variant", default="full", choices=["full", "no_plane_branch", "no_voting_branch"],
                        help="neural backend only: the full model or one of the paper's clustering ablations")
    parser.add_argument("--learned-tracking", action=argparse.BooleanOptionalAction, default=None,
                        help="match fragment planes to the map with the learned tracker (attention + Sinkhorn) "
                             "instead of the geometric gates (default: on for neural, off for depth and mvs)")
    parser.add_argument("--max-frames", type=int, default=None, metavar="N", help="read only the first N frames")
    parser.add_argument("--voxel-size", type=float, default=None, metavar="M", help="finest voxel size, metres (0.04)")
    parser.add_argument("--max-depth", type=float, default=None, metavar="M",
                        help="depth range of the fragment volume, metres (default 5.0 with depth, 6.0 for mvs, 3.0 for neural)")
    parser.add_argument("--keyframes", default="auto", choices=["auto", "motion", "all", "photos"],
                        help="which frames become keyframes: motion = after moving --keyframe-translation or turning "
                             "--keyframe-rotation; all = every frame; photos = every frame, taken as a set of still "
                             "photos (mvs: stereo partners from the whole set); auto (default) = photos for a COLMAP "
                             "model or transforms.json of up to 200 images, else motion")
    parser.add_argument("--keyframe-translation", type=float, default=None, metavar="M",
                        help="keyframe after moving this far, metres (0.1)")
    parser.add_argument("--keyframe-rotation", type=float, default=None, metavar="DEG",
                        help="keyframe after turning this much, degrees (15)")
    parser.add_argument("--fragment-keyframes", type=int, default=None, metavar="N", help="keyframes per fragment (9)")
    parser.add_argument("--no-upright", action="store_true",
                        help="do not estimate the up axis; keep the input's world as it is")
    parser.add_argument("--scale", type=float, default=None, metavar="M",
                        help="metres per unit of a capture without metric scale (COLMAP, transforms.json made "
                             "from COLMAP); default: sensor depth, else estimated from the camera height")
    parser.add_argument("--camera-height", type=float, default=None, metavar="M",
                        help="camera height above the floor the scale estimate assumes, metres (1.5)")
    parser.add_argument("--no-scale-estimate", action="store_true",
                        help="take the units of a capture without metric scale as metres")
    parser.add_argument("--threads", type=int, default=None, metavar="N",
                        help="CPU threads for torch, and for the mvs plane sweeps (default: torch's choice, and one "
                             "sweep per core up to 4; 1 keeps a run on one core, e.g. for several runs side by side)")
    parser.add_argument("--save-surface", action="store_true",
                        help="also write surface.npz: every fragment's surface points, normals, weights, fragment")
    parser.add_argument("--no-texture", action="store_true",
                        help="skip texture baking and the textured exports (GLB, OBJ, preview)")
    parser.add_argument("--texel-size", type=float, default=None, metavar="M",
                        help="texture resolution, metres per texel (0.01)")
    parser.add_argument("--lowpoly-tolerance", type=float, default=None, metavar="M",
                        help="polygon simplification tolerance, metres (0.03)")
    parser.add_argument("--no-fill-hidden", action="store_true",
                        help="leave the parts of planes hidden behind other planes (the floor under a bed) open")
    parser.add_argument("--no-far-walls", action="store_true",
                        help="do not look for walls beyond the depth maps' range, or in the stereo's holes (RGB input), "
                             "in the colour images")
    parser.add_argument("--texture-report", action="store_true",
                        help="also write texture_quality.json: PSNR/SSIM of the textured planes in held-out "
                             "(non-key) frames, triangles per plane, texturing time")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def config_from_args(args: argparse.Namespace):
    from ..config import ReconConfig

    cfg = ReconConfig(geometry=args.geometry, device=args.device, max_frames=args.max_frames,
                      neural_variant=getattr(args, "neural_variant", "full"),
                      keyframe_mode=getattr(args, "keyframes", "auto"))
    if getattr(args, "learned_tracking", None) is not None:
        cfg.track.learned_tracking = bool(args.learned_tracking)
    if args.voxel_size is not None:
        if not args.voxel_size > 0:
            raise SystemExit("planarrecon reconstruct: --voxel-size must be positive")
        cfg.voxel_size_m = float(args.voxel_size)
    if args.max_depth is not None:
        if not args.max_depth > 0:
            raise SystemExit("planarrecon reconstruct: --max-depth must be positive")
        cfg.max_depth_m = float(args.max_depth)
    if args.keyframe_translation is not None:
        cfg.keyframe_translation_m = float(args.keyframe_translation)
    if args.keyframe_rotation is not None:
        cfg.keyframe_rotation_deg = float(args.keyframe_rotation)
    if args.fragment_keyframes is not None:
        if args.fragment_keyframes < 1:
            raise SystemExit("planarrecon reconstruct: --fragment-keyframes must be >= 1")
        cfg.fragment_keyframes = int(args.fragment_keyframes)
    if args.texel_size is not None:
        if not args.texel_size > 0:
            raise SystemExit("planarrecon reconstruct: --texel-size must be positive")
        cfg.mesh.texel_size_m = float(args.texel_size)
    if args.lowpoly_tolerance is not None:
        if not args.lowpoly_tolerance > 0:
            raise SystemExit("planarrecon reconstruct: --lowpoly-tolerance must be positive")
        cfg.mesh.lowpoly_tolerance_m = float(args.lowpoly_tolerance)
    if getattr(args, "no_fill_hidden", False):
        cfg.mesh.fill_hidden_m = 0.0
    if getattr(args, "no_far_walls", False):
        cfg.far_walls.enabled = False
    if getattr(args, "threads", None) is not None:
        if args.threads < 1:
            raise SystemExit("planarrecon reconstruct: --threads must be >= 1")
        cfg.sweep_threads = int(args.threads)
    return cfg


def summary_lines(result, paths: dict) -> list[str]:
    t = result.timings
    per = t["per_keyframe_ms"]
    labels: dict[str, int] = {}
    for p in result.planes:
        labels[p.label] = labels.get(p.label, 0) + 1
    label_text = ", ".join(f"{k} {v}" for k, v in sorted(labels.items())) or "none"
    state = "cancelled" if result.cancelled else ("complete" if result.complete else "interrupted")
    lines = [
        f"{len(result.planes)} planes ({label_text}); {t['keyframes']} keyframes ({t.get('keyframe_rule') or '?'}) in {t['fragments']} fragments "
        f"from {t['frames_read']}/{t['frames_total']} frames ({state}); geometry: {result.backend}",
        f"time {t['total_ms'] / 1000:.1f} s; per keyframe {per['total']:.0f} ms (load {per['load']:.0f}, "
        f"geometry {per['geometry']:.0f}, detect {per['detect']:.0f}, track {per['track']:.0f})",
    ]
    lines += [f"wrote {p}" for p in paths.values()]
    return lines


def room_frame_line(info: dict) -> str:
    """One line on the room frame a reader put an SfM world into (core/io/room_frame.py)."""
    turn = f"turned {info['turn_deg']:.1f} deg about z"
    walls = ("walls along x / y" if info.get("walls_aligned")
             else "no clear wall direction in the photos' lines, the first camera looks along +y")
    floor = ("the floor below the first camera at the origin" if info.get("floor_z_m") is not None
             else "the first camera above the origin (no floor in the sparse points)")
    return f"room frame: {walls} ({turn}), {floor}; --no-upright keeps the capture's world"


def surface_npz_bytes(chunks: list[tuple]) -> bytes:
    """surface.npz content from (fragment index, points, normals, weights) chunks: points (N, 3)
    float32 world metres, normals (N, 3), weights (N,), fragment (N,) int32 index of the fragment."""
    import io

    import numpy as np

    chunks = [c for c in chunks if c[1] is not None]
    buf = io.BytesIO()
    np.savez(buf,
             points=np.concatenate([c[1] for c in chunks]) if chunks else np.zeros((0, 3), np.float32),
             normals=np.concatenate([c[2] for c in chunks]) if chunks else np.zeros((0, 3), np.float32),
             weights=np.concatenate([c[3] for c in chunks]) if chunks else np.zeros(0, np.float32),
             fragment=(np.concatenate([np.full(len(c[1]), c[0], np.int32) for c in chunks]) if chunks
                       else np.zeros(0, np.int32)))
    return buf.getvalue()


def write_textured_outputs(meshes, sequence, result, out_dir, report: bool = False) -> dict:
    """Bake the keyframes into the plane meshes, then write planes.glb, planes.obj/.mtl/.png,
    planes_textured.ply and preview.png (the middle keyframe beside its render); with ``report``
    also texture_quality.json (held-out PSNR/SSIM, triangles per plane, texturing seconds)."""
    import json
    import time

    import numpy as np

    from ..io.export import write_bytes_atomic
    from ..io.export_mesh import export_meshes
    from ..texture.bake import bake_textures
    from ..texture.preview import held_out_texture_quality, write_preview_png

    t0 = time.perf_counter()
    bake_textures(meshes, sequence, result.keyframe_indices, result.config.mesh)
    bake_s = time.perf_counter() - t0
    by_id = {p.id: p for p in result.planes}
    extras = {m.plane_id: {"plane_id": int(m.plane_id), "label": by_id[m.plane_id].label}
              for m in meshes if m.plane_id in by_id}
    written = {f"planes.{kind}" if kind != "ply" else "planes_textured.ply": path
               for kind, path in export_meshes(meshes, out_dir, extras=extras).items()}
    middle = result.keyframe_indices[len(result.keyframe_indices) // 2]
    written["preview.png"] = write_preview_png(meshes, sequence, middle, Path(out_dir) / "preview.png")
    if report:
        tris = [len(m.faces) for m in meshes]
        quality = held_out_texture_quality(meshes, sequence, result.keyframe_indices)
        quality.update(texturing_s=bake_s, planes=len(meshes), triangles_per_plane_median=float(np.median(tris)),
                       triangles_per_plane_max=int(max(tris)))
        written["texture_quality.json"] = write_bytes_atomic(Path(out_dir) / "texture_quality.json",
                                                             json.dumps(quality, indent=1).encode())
    return written


def reader_options(args: argparse.Namespace) -> dict:
    """Keyword arguments for the sequence's reader from the command line. Scale options are
    passed only to readers of captures without metric scale (the others are metric); given to
    any other reader they are an error, as they would be silently ignored."""
    from ..errors import InputError
    from ..io.open import detect_layout, reader_options_accepted

    options: dict = {"estimate_up": False} if args.no_upright else {}
    for flag, value in (("--scale", args.scale), ("--camera-height", args.camera_height)):
        if value is not None and not 0 < value < float("inf"):
            raise InputError(f"{flag} must be a positive number of metres, not {value}")
    scale_options = {k: v for k, v in (("scale", args.scale), ("camera_height_m", args.camera_height)) if v is not None}
    if args.no_scale_estimate:
        scale_options["estimate_scale"] = False
    if scale_options:
        layout = detect_layout(args.sequence)
        if layout is not None and reader_options_accepted(args.sequence, scale_options) != scale_options:
            raise InputError(f"--scale / --camera-height / --no-scale-estimate apply to captures without metric "
                             f"scale (COLMAP, transforms.json); a {layout.name} capture is already metric",
                             args.sequence)
        options.update(scale_options)
    return options


def run(args: argparse.Namespace) -> int:
    import logging

    from tqdm import tqdm

    from ..io.export import build_meshes, write_bytes_atomic, write_outputs
    from ..io.frames import keyframe_centres
    from ..io.open import open_sequence
    from .. import pipeline as pipeline_module
    from ..pipeline import Reconstructor

    cfg = config_from_args(args)
    if args.threads is not None:
        import torch

        torch.set_num_threads(int(args.threads))
    sequence = open_sequence(args.sequence, **reader_options(args))
    room = getattr(sequence, "report", {}).get("room_frame")
    if room and not args.quiet:
        print(room_frame_line(room), file=sys.stderr)
    reconstructor = Reconstructor(cfg)
    total = len(sequence) if cfg.max_frames is None else min(len(sequence), max(0, cfg.max_frames))
    bar = tqdm(total=total, unit="frame", disable=args.quiet, file=sys.stderr, dynamic_ncols=True)

    class _TqdmHandler(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            tqdm.write(f"warning: {record.getMessage()}", file=sys.stderr)

    handler = _TqdmHandler(level=logging.WARNING)
    pipeline_logger = logging.getLogger(pipeline_module.__name__)
    pipeline_logger.addHandler(handler)
    pipeline_logger.propagate = False
    interrupted = False
    surface_chunks: list = []
    shown: list = [None]

    def preparing(step: str, fraction: float) -> None:  # before the first fragment (a photo set's stereo)
        text = f"{step} {100 * fraction:.0f}%"
        if text != shown[0]:
            shown[0] = text
            bar.set_postfix_str(text)

    try:
        for update in reconstructor.run(sequence, progress=preparing):
            if args.save_surface:
                surface_chunks.append((update.fragment_index, update.surface_points, update.surface_normals,
                                       update.surface_weights))
            bar.update(update.frames_done - bar.n)
            bar.set_postfix(fragment=update.fragment_index, planes=len(update.planes),
                            ms=f"{update.timings_ms['total']:.0f}")
        bar.update(reconstructor.frames_done - bar.n)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        bar.close()
        pipeline_logger.removeHandler(handler)
        pipeline_logger.propagate = True
    result = reconstructor.result
    if interrupted:
        print(f"interrupted: writing the {len(result.planes)} planes built so far", file=sys.stderr)
    meshes, _source = build_meshes(result.planes, cfg.mesh, keyframe_centres(sequence, result.keyframe_indices))
    paths = write_outputs(result, args.out, meshes)
    if not args.no_texture and meshes and result.keyframe_indices:
        paths.update(write_textured_outputs(meshes, sequence, result, args.out, args.texture_report))
    if args.save_surface:
        paths["surface.npz"] = write_bytes_atomic(Path(args.out) / "surface.npz", surface_npz_bytes(surface_chunks))
    for line in summary_lines(result, paths):
        print(line)
    return 130 if interrupted else 0
