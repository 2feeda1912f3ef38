"""Generate one synthetic scene folder: layout -> trajectory -> exact GT -> colour frames.

``synthesize(out_dir, SynthOptions(...))`` is what ``planarrecon synth`` runs. The same
seed gives the same files (layout, trajectory, GT, noise and the Cycles seed all
derive from it; the frame count only changes how far the camera walks).
"""

from __future__ import annotations

import shutil
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from ..errors import InputError
from . import gt
from .layout import RoomLayout, generate_layout
from .noise import DepthNoiseModel, add_depth_noise, add_rgb_noise
from .raycast import RaycastScene, pixel_rays, raycast
from .scene_mesh import build_scene_mesh
from .trajectory import generate_photo_trajectory, generate_trajectory

ENGINES = ("cycles", "workbench", "preview")
TRAJECTORIES = ("walk", "photos")
OUTPUT_DIRS = ("color", "depth", "pose", "intrinsic", "gt")


@dataclass
class SynthOptions:
    """What to generate. Sizes in pixels, angles in degrees.

    hfov_deg:     horizontal field of view; None = random 58-70 (phone-like), from the seed.
    engine:       'cycles' (photo-real, bpy), 'workbench' (bpy, flat studio light) or
                  'preview' (numpy ray-cast albedo, no bpy).
    trajectory:   'walk' (a handheld video's frames) or 'photos' (a set of still photos taken from a
                  few spots, turning there; core.synth.trajectory.generate_photo_trajectory).
    """

    seed: int = 0
    frames: int = 60
    width: int = 320
    height: int = 240
    hfov_deg: float | None = None
    room_kind: str | None = None
    depth_noise: bool = True
    rgb_noise: bool = True
    motion_blur: bool = False
    samples: int = 4
    denoise: bool = True
    engine: str = "cycles"
    jpeg_quality: int = 92
    threads: int = 0
    overwrite: bool = False
    depth_model: DepthNoiseModel = field(default_factory=DepthNoiseModel)
    trajectory: str = "walk"


def intrinsics_for(width: int, height: int, hfov_deg: float) -> np.ndarray:
    """3x3 K: square pixels, principal point at the image centre (pixel centres at +0.5)."""
    f = 0.5 * width / np.tan(np.radians(hfov_deg) / 2)
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])


def scene_setup(options: SynthOptions) -> tuple[RoomLayout, np.ndarray, np.ndarray]:
    """(layout, poses (N, 4, 4), K) for the options: the pure-numpy part of a scene."""
    layout = generate_layout(options.seed, options.room_kind)
    if options.trajectory == "photos":
        poses = generate_photo_trajectory(layout, options.frames, options.seed)
    else:
        poses = generate_trajectory(layout, options.frames, options.seed)
    rng = np.random.default_rng([int(options.seed), 0x51A7, 3])
    hfov = float(rng.uniform(58.0, 70.0)) if options.hfov_deg is None else float(options.hfov_deg)
    return layout, poses, intrinsics_for(options.width, options.height, hfov)


def _prepare_out(out: Path, overwrite: bool) -> None:
    if out.exists() and not out.is_dir():
        raise InputError("output path exists and is not a folder", out)
    existing = [d for d in OUTPUT_DIRS if (out / d).exists()]
    if existing and not overwrite:
        raise InputError(f"already holds a scene ({', '.join(existing)}); pass --overwrite to replace it", out)
    for d in existing:
        shutil.rmtree(out / d)
    for d in ("color", "depth", "pose", "intrinsic", "gt/instance"):
        (out / d).mkdir(parents=True, exist_ok=True)


def synthesize(out_dir: str | Path, options: SynthOptions, log: Callable[[str], None] = print) -> dict:
    """Write a whole scene to ``out_dir``. Returns a summary (counts and timings in seconds)."""
    if options.engine not in ENGINES:
        raise InputError(f"unknown engine {options.engine!r} (choose from {', '.join(ENGINES)})")
    if options.trajectory not in TRAJECTORIES:
        raise InputError(f"unknown trajectory {options.trajectory!r} (choose from {', '.join(TRAJECTORIES)})")
    if options.frames < 1 or options.width < 8 or options.height < 8:
        raise InputError("need at least 1 frame and an image of at least 8x8 pixels")
    out = Path(out_dir)
    t0 = time.perf_counter()
    timings: dict[str, float] = {}
    layout, poses, K = scene_setup(options)
    mesh = build_scene_mesh(layout)
    timings["layout_s"] = time.perf_counter() - t0
    _prepare_out(out, options.overwrite)
    W, H = options.width, options.height
    scene = RaycastScene.from_layout(layout)
    observed = gt.ObservedSurface(scene)
    rays_cam = pixel_rays(K, W, H)
    t1 = time.perf_counter()
    preview_frames = []
    for i, T in enumerate(poses):
        hit = raycast(scene, K, T, W, H)
        rays_world = rays_cam @ T[:3, :3].T
        points = T[:3, 3] + rays_world * hit.depth[..., None]
        observed.add(points.reshape(-1, 3), hit.plane_id.reshape(-1))
        depth = hit.depth
        if options.depth_noise:
            rng = np.random.default_rng([int(options.seed), 0x51A7, 4, i])
            depth = add_depth_noise(depth, hit.cos_incidence(rays_world), rng, options.depth_model)
        gt.write_depth_png(out / "depth" / f"{i}.png", depth)
        gt.write_instance_png(out / "gt" / "instance" / f"{i}.png", hit.plane_id)
        gt.write_pose(out / "pose" / f"{i}.txt", T)
        if options.engine == "preview":
            from .preview import preview_color

            preview_frames.append(preview_color(layout, scene, hit, rays_world, T))
    timings["ground_truth_s"] = time.perf_counter() - t1
    gt.write_intrinsics(out / "intrinsic" / "intrinsic_color.txt", K)
    gt.write_intrinsics(out / "intrinsic" / "intrinsic_depth.txt", K)
    gt.write_mesh_ply(out / "gt" / "mesh.ply", mesh)

    t2 = time.perf_counter()
    if options.engine == "preview":
        frames_rgb = iter(preview_frames)
        _write_colors(out, options, lambda i: next(frames_rgb), len(poses))
    else:
        from .render_blender import RenderSettings, render_frames

        settings = RenderSettings(samples=options.samples, denoise=options.denoise, motion_blur=options.motion_blur,
                                  seed=options.seed, threads=options.threads, engine=options.engine.upper())
        with tempfile.TemporaryDirectory(prefix=".render_", dir=out) as tmp:
            paths = [Path(tmp) / f"{i}.png" for i in range(len(poses))]
            step = max(1, len(poses) // 10)

            def progress(done, total):
                if done % step == 0 or done == total:
                    log(f"  rendered {done}/{total} frames ({time.perf_counter() - t2:.1f} s)")

            render_frames(layout, mesh, poses, K, W, H, paths, settings, progress=progress)

            def read(i):
                img = cv2.imread(str(paths[i]), cv2.IMREAD_COLOR)
                if img is None:
                    raise RuntimeError(f"cannot read the rendered frame {paths[i]}")
                return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)

            _write_colors(out, options, read, len(poses))
    timings["color_s"] = time.perf_counter() - t2
    timings["total_s"] = time.perf_counter() - t0

    opts = asdict(options)
    opts.pop("overwrite")
    opts["depth_model"] = asdict(options.depth_model)
    meta = {
        "generator": "planarrecon synth",
        "seed": int(options.seed),
        "world_from_input": np.eye(4).tolist(),
        "units": "metres",
        "up": [0.0, 0.0, 1.0],
        "pixel_centre_offset": 0.5,
        "image_size": [W, H],
        "frames": len(poses),
        "intrinsics": K.tolist(),
        "room": {"kind": layout.kind, "width": layout.width, "depth": layout.depth, "height": layout.height,
                 "world_from_room": layout.world_from_room.tolist(),
                 "openings": [asdict(o) for o in layout.openings]},
        "objects": layout.objects,
        "clutter": [{"name": c.name, "material": c.material, "triangles": int(len(c.faces))} for c in layout.clutter],
        "options": opts,
    }
    gt.write_planes_json(out / "gt" / "planes.json", gt.planes_document(layout, meta, observed))
    return {"frames": len(poses), "planes": len(layout.faces), "clutter": len(layout.clutter), **timings}


def _write_colors(out: Path, options: SynthOptions, get_rgb: Callable[[int], np.ndarray], n: int) -> None:
    for i in range(n):
        rgb = get_rgb(i)
        if rgb.std() < 2.0 or rgb.mean() < 3.0:
            raise RuntimeError(f"colour frame {i} came out blank (mean {rgb.mean():.1f}, std {rgb.std():.1f})")
        if options.rgb_noise:
            rgb = add_rgb_noise(rgb, np.random.default_rng([int(options.seed), 0x51A7, 5, i]))
        gt.write_color_jpg(out / "color" / f"{i}.jpg", rgb, options.jpeg_quality)
