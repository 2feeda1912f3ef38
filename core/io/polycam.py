"""Reader of Polycam "raw data" exports (developer mode).

    capture/ (or capture/keyframes/ itself)
      keyframes/images/<ts>.jpg            colour keyframes
      keyframes/cameras/<ts>.json          per keyframe: fx, fy, cx, cy, width, height, t_00 .. t_23
                                           (3x4 camera-to-world, row-major), timestamp, blur_score
      keyframes/corrected_images/, keyframes/corrected_cameras/   optimised keyframes; preferred
      keyframes/depth/<ts>.png             optional: uint16 millimetres, low resolution
      keyframes/confidence/<ts>.png        optional: confidence 0 / 1 / 2 per depth pixel
      mesh_info.json                       alignmentTransform (recorded, not applied)

Conventions: ARKit camera transforms (OpenGL camera axes) in a gravity-aligned y-up world, in
metres; the reader converts with c2w @ diag(1, -1, -1, 1) and ``ZUP_FROM_YUP``. K is per
keyframe, for (width, height). Keyframes are sorted by their timestamp name. Depth units
(millimetres) and the confidence levels follow secondary sources (nerfstudio's polycam loader).
Keyframes are sparser than video frames, so the pose-jump threshold defaults to 2 m.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError
from .convert import (
    CaptureSequence,
    CV_FROM_GL,
    ZUP_FROM_YUP,
    apply_confidence,
    check_intrinsics,
    check_pose,
    decode_confidence_bytes,
    decode_depth_bytes,
    finish_sequence,
    intrinsics_matrix,
    json_number,
    load_json_file,
    require_dict,
)
from .images import image_size, read_color_rgb, read_file_bytes
from .scannet import natural_sort_key

_COLOR_EXT = (".jpg", ".jpeg", ".png")


def _keyframes_dir(path: Path) -> Path | None:
    for candidate in (path / "keyframes", path):
        if candidate.is_dir() and ((candidate / "cameras").is_dir() or (candidate / "corrected_cameras").is_dir()) \
                and ((candidate / "images").is_dir() or (candidate / "corrected_images").is_dir()):
            return candidate
    return None


def is_polycam_folder(path: Path) -> bool:
    return path.is_dir() and _keyframes_dir(path) is not None


def _files(folder: Path, extensions: tuple[str, ...]) -> dict[str, Path]:
    out: dict[str, Path] = {}
    if folder.is_dir():
        for p in folder.iterdir():
            if p.is_file() and p.suffix.lower() in extensions and not p.name.startswith("."):
                if p.stem in out:
                    raise InputError(f"two files for keyframe {p.stem!r}: {out[p.stem].name} and {p.name}", p)
                out[p.stem] = p
    return out


def read_polycam_camera(path: Path) -> tuple[np.ndarray, tuple[int, int], np.ndarray, float | None]:
    """(K, (width, height), 4x4 camera-to-world with OpenGL axes, timestamp or None) of one camera JSON."""
    cam = require_dict(load_json_file(path, "Polycam camera"), path, "Polycam camera")
    what = "camera"
    fx = json_number(cam, "fx", path, what, positive=True)
    fy = json_number(cam, "fy", path, what, positive=True)
    cx = json_number(cam, "cx", path, what)
    cy = json_number(cam, "cy", path, what)
    width = json_number(cam, "width", path, what, integer=True, positive=True)
    height = json_number(cam, "height", path, what, integer=True, positive=True)
    if width > 100_000 or height > 100_000:
        raise InputError(f"camera: image size {width}x{height} is not valid", path)
    K = check_intrinsics(intrinsics_matrix(fx, fy, cx, cy), path, what)
    pose = np.eye(4)
    for r in range(3):
        for c in range(4):
            pose[r, c] = json_number(cam, f"t_{r}{c}", path, what, finite=False)
    timestamp = json_number(cam, "timestamp", path, what, default=None)
    return K, (width, height), pose, timestamp


def open_polycam_sequence(
    path: str | Path,
    *,
    use_corrected: bool = True,
    min_confidence: int = 1,
    use_depth: bool = True,
    estimate_up: bool = False,
    keep_up_within_deg: float = 10.0,
    max_jump_m: float | None = 2.0,
) -> CaptureSequence:
    """Open a Polycam raw-data export (the capture folder or its keyframes/ folder).

    use_corrected: prefer corrected_images/ + corrected_cameras/ when both exist.
    Raises InputError naming the file for missing or malformed camera JSON, images without a
    camera (or the other way round), damaged images or depth maps, or non-rigid poses.
    """
    root = Path(path)
    if not root.is_dir():
        raise InputError("Polycam capture folder not found", root)
    root = root.resolve()
    kf = _keyframes_dir(root)
    if kf is None:
        raise InputError("not a Polycam raw-data export (expected keyframes/images/ and keyframes/cameras/)", root)
    corrected = use_corrected and (kf / "corrected_images").is_dir() and (kf / "corrected_cameras").is_dir()
    images_dir = kf / ("corrected_images" if corrected else "images")
    cameras_dir = kf / ("corrected_cameras" if corrected else "cameras")
    if not images_dir.is_dir() or not cameras_dir.is_dir():
        raise InputError(f"missing {images_dir.name}/ or {cameras_dir.name}/", kf)
    images = _files(images_dir, _COLOR_EXT)
    cameras = _files(cameras_dir, (".json",))
    if not images:
        raise InputError("no keyframe images", images_dir)
    for stem in images:
        if stem not in cameras:
            raise InputError(f"keyframe image has no camera file {cameras_dir.name}/{stem}.json ({len(images)} "
                             f"image(s), {len(cameras)} camera file(s))", images[stem])
    for stem in cameras:
        if stem not in images:
            raise InputError(f"camera file has no keyframe image ({len(images)} image(s), {len(cameras)} camera "
                             "file(s))", cameras[stem])
    stems = sorted(images, key=natural_sort_key)
    depths = _files(kf / "depth", (".png", ".npy", ".exr")) if use_depth else {}
    confs = _files(kf / "confidence", (".png", ".npy")) if depths else {}
    if depths:
        for stem in stems:
            if stem not in depths:
                raise InputError(f"keyframe has no depth map ({len(depths)} depth file(s) for {len(stems)} keyframes)",
                                 kf / "depth" / f"{stem}.png")
            if confs and stem not in confs:
                raise InputError(f"keyframe has no confidence map ({len(confs)} file(s))",
                                 kf / "confidence" / f"{stem}.png")

    Ks, sizes, poses, times = [], [], [], []
    for stem in stems:
        K, size, pose_gl, timestamp = read_polycam_camera(cameras[stem])
        check_pose(pose_gl, cameras[stem], "camera")
        Ks.append(K)
        sizes.append(size)
        poses.append(pose_gl)
        times.append(timestamp)
    input_poses = np.stack(poses) @ CV_FROM_GL
    report: dict = {"keyframes_dir": str(kf), "corrected": bool(corrected), "min_confidence": int(min_confidence)}
    mesh_info = root / "mesh_info.json"
    if mesh_info.is_file():
        try:
            info = load_json_file(mesh_info, "mesh_info.json")
            if isinstance(info, dict) and "alignmentTransform" in info:
                report["alignmentTransform"] = info["alignmentTransform"]
        except InputError:
            pass

    color_paths = [images[s] for s in stems]

    def read_depth(j: int) -> np.ndarray:
        p = depths[stems[j]]
        depth = decode_depth_bytes(read_file_bytes(p), p)
        if confs:
            cp = confs[stems[j]]
            depth = apply_confidence(depth, decode_confidence_bytes(read_file_bytes(cp), cp), min_confidence, cp)
        return depth

    warnings_list = [] if corrected or not use_corrected else [
        "no corrected_images/ + corrected_cameras/: using the unoptimised keyframe poses"]
    n = len(stems)
    seq = finish_sequence(
        format_name="polycam",
        source=kf,
        name=root.name if kf != root else kf.parent.name,
        frame_names=stems,
        input_poses=input_poses,
        K_color=np.stack(Ks),
        K_size=np.array(sizes),
        distortion_index=np.full(n, -1),
        distortions=[],
        read_color=lambda j: read_color_rgb(color_paths[j]),
        read_depth=read_depth if depths else None,
        fixed_world_from_input=ZUP_FROM_YUP,
        timestamps=None,
        estimate_up=estimate_up,
        keep_up_within_deg=keep_up_within_deg,
        max_jump_m=max_jump_m,
        metric_scale="metric",
        warnings_list=warnings_list,
        report=report,
        color_size_of=lambda j: image_size(color_paths[j]),
    )
    seq.color_paths = [color_paths[j] for j in seq.source_index]
    return seq
