"""Reader of 3D Scanner App exports ("All Data").

    capture/
      frame_00000.jpg            colour frame
      frame_00000.json           cameraPoseARFrame (16 values, row-major 4x4 camera-to-world),
                                 intrinsics (9 values, row-major 3x3 K of the jpg), time (s),
                                 frame_index, projectionMatrix, averageAngularVelocity, ...
      depth_00000.png            optional (LiDAR scans): uint16 millimetres
      conf_00000.png             optional: confidence 0 / 1 / 2 per depth pixel
      info.json, export.obj      (not read)

Conventions: ARKit camera transforms (OpenGL camera axes) in a gravity-aligned y-up world, in
metres; the reader converts with c2w @ diag(1, -1, -1, 1) and ``ZUP_FROM_YUP``. The depth and
confidence file names and units are unverified against the app's documentation (secondary
sources); K is taken to describe the jpg as stored.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ..errors import InputError
from .convert import (
    CaptureSequence,
    CV_FROM_GL,
    DEFAULT_MAX_JUMP_M,
    ZUP_FROM_YUP,
    apply_confidence,
    check_intrinsics,
    check_pose,
    decode_confidence_bytes,
    decode_depth_bytes,
    finish_sequence,
    json_number,
    json_numbers,
    load_json_file,
    require_dict,
)
from .images import image_size, read_color_rgb, read_file_bytes

_FRAME = re.compile(r"^frame_(\d+)\.(json|jpg|jpeg|png)$", re.IGNORECASE)
_DEPTH = re.compile(r"^depth_(\d+)\.(png|npy)$", re.IGNORECASE)
_CONF = re.compile(r"^conf_(\d+)\.(png|npy)$", re.IGNORECASE)


def _scan(folder: Path) -> tuple[dict[str, Path], dict[str, Path], dict[str, Path], dict[str, Path]]:
    jsons, colors, depths, confs = {}, {}, {}, {}
    for p in folder.iterdir():
        if not p.is_file():
            continue
        m = _FRAME.match(p.name)
        if m:
            target = jsons if m.group(2).lower() == "json" else colors
            if m.group(1) in target:
                raise InputError(f"two files for frame {m.group(1)}: {target[m.group(1)].name} and {p.name}", p)
            target[m.group(1)] = p
            continue
        for pattern, target in ((_DEPTH, depths), (_CONF, confs)):
            m = pattern.match(p.name)
            if m:
                if m.group(1) in target:
                    raise InputError(f"two files for frame {m.group(1)}: {target[m.group(1)].name} and {p.name}", p)
                target[m.group(1)] = p
    return jsons, colors, depths, confs


def is_scanner3d_folder(path: Path) -> bool:
    if not path.is_dir():
        return False
    try:
        first = next((p for p in sorted(path.glob("frame_*.json"))), None)
    except OSError:
        return False
    if first is None:
        return False
    try:
        head = first.read_bytes()[:65536]
    except OSError:
        return False
    return b"cameraPoseARFrame" in head or b"intrinsics" in head


def read_frame_json(path: Path) -> tuple[np.ndarray, np.ndarray, float | None]:
    """(K 3x3, camera-to-world 4x4 with OpenGL axes, time in seconds or None) of a frame JSON."""
    meta = require_dict(load_json_file(path, "frame JSON"), path, "frame JSON")
    for key in ("cameraPoseARFrame", "intrinsics"):
        if key not in meta:
            raise InputError(f"frame JSON: missing {key}", path)
    pose = json_numbers(meta["cameraPoseARFrame"], 16, path, "frame JSON: cameraPoseARFrame").reshape(4, 4)
    K = json_numbers(meta["intrinsics"], 9, path, "frame JSON: intrinsics").reshape(3, 3)
    check_intrinsics(K, path, "frame JSON: intrinsics")
    time = json_number(meta, "time", path, "frame JSON", default=None)
    return K, pose, time


def open_scanner3d_sequence(
    path: str | Path,
    *,
    min_confidence: int = 1,
    use_depth: bool = True,
    estimate_up: bool = False,
    keep_up_within_deg: float = 10.0,
    max_jump_m: float | None = DEFAULT_MAX_JUMP_M,
) -> CaptureSequence:
    """Open a 3D Scanner App "All Data" export folder. Raises InputError naming the file for
    frames whose image or JSON is missing, malformed JSON, damaged images or depth maps,
    depth maps for only some frames, or non-rigid poses."""
    folder = Path(path)
    if not folder.is_dir():
        raise InputError("3D Scanner App export folder not found", folder)
    folder = folder.resolve()
    jsons, colors, depths, confs = _scan(folder)
    if not jsons:
        raise InputError("no frame_XXXXX.json files (3D Scanner App 'All Data' export)", folder)
    for key, p in jsons.items():
        if key not in colors:
            raise InputError(f"frame JSON has no image frame_{key}.jpg ({len(jsons)} JSON, {len(colors)} image(s))", p)
    for key, p in colors.items():
        if key not in jsons:
            raise InputError(f"image has no frame_{key}.json ({len(jsons)} JSON, {len(colors)} image(s))", p)
    keys = sorted(jsons, key=int)
    if not use_depth:
        depths = {}
    if depths:
        for key in keys:
            if key not in depths:
                raise InputError(f"frame {key} has no depth map ({len(depths)} depth map(s) for {len(keys)} frames)",
                                 folder / f"depth_{key}.png")
            if confs and key not in confs:
                raise InputError(f"frame {key} has no confidence map ({len(confs)} file(s))", folder / f"conf_{key}.png")

    Ks, poses, times = [], [], []
    for key in keys:
        K, pose_gl, time = read_frame_json(jsons[key])
        check_pose(pose_gl, jsons[key], "frame JSON: cameraPoseARFrame")
        Ks.append(K)
        poses.append(pose_gl)
        times.append(np.nan if time is None else time)
    times_arr = np.array(times, dtype=np.float64)
    timestamps = times_arr if np.isfinite(times_arr).all() else None
    input_poses = np.stack(poses) @ CV_FROM_GL
    color_paths = [colors[k] for k in keys]

    def read_depth(j: int) -> np.ndarray:
        key = keys[j]
        p = depths[key]
        depth = decode_depth_bytes(read_file_bytes(p), p)
        if confs:
            cp = confs[key]
            depth = apply_confidence(depth, decode_confidence_bytes(read_file_bytes(cp), cp), min_confidence, cp)
        return depth

    n = len(keys)
    seq = finish_sequence(
        format_name="3d_scanner_app",
        source=folder,
        name=folder.name,
        frame_names=keys,
        input_poses=input_poses,
        K_color=np.stack(Ks),
        K_size=np.zeros((n, 2), dtype=np.int64),  # K describes each jpg as stored
        distortion_index=np.full(n, -1),
        distortions=[],
        read_color=lambda j: read_color_rgb(color_paths[j]),
        read_depth=read_depth if depths else None,
        fixed_world_from_input=ZUP_FROM_YUP,
        timestamps=timestamps,
        estimate_up=estimate_up,
        keep_up_within_deg=keep_up_within_deg,
        max_jump_m=max_jump_m,
        metric_scale="metric",
        report={"min_confidence": int(min_confidence), "depth_frames": len(depths)},
        color_size_of=lambda j: image_size(color_paths[j]),
    )
    seq.color_paths = [color_paths[j] for j in seq.source_index]
    return seq
