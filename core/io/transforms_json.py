"""Reader of nerfstudio / instant-ngp ``transforms.json`` captures.

    capture/
      transforms.json              camera intrinsics and one entry per frame (below)
      images/...                   the photos, paths relative to transforms.json
      depth/...                    optional depth maps (frames[].depth_file_path)

transforms.json, top level or per frame (per-frame values win):
  fl_x, fl_y | camera_angle_x, camera_angle_y   focal lengths (pixels) or fields of view (radians)
  cx, cy, w, h                                  principal point and the image size they are for
  camera_model   OPENCV (k1 k2 p1 p2 [k3]), OPENCV_FISHEYE (k1..k4), PINHOLE, SIMPLE_PINHOLE;
                 absent (instant-ngp): OPENCV, or fisheye when is_fisheye is true
frames[]: file_path, transform_matrix (4x4 camera-to-world, OpenGL camera axes: x right, y up,
  looking along -z), optional depth_file_path. ``applied_transform`` (3x4, nerfstudio: how the
  source poses were mapped into this file's world), instant-ngp's ``scale`` / ``offset`` /
  ``aabb_scale`` (rendering settings) and ``ply_file_path`` are recorded in ``report``.

Conversions: camera axes OpenGL -> OpenCV by c2w @ diag(1, -1, -1, 1). Frames are sorted by
file_path (natural order); a file listed twice is read once. Distorted camera models are
undistorted to a pinhole image with the same K.

Scale and up: the file does not record its unit. Exports of phone apps are metric; COLMAP-based
ones (instant-ngp's colmap2nerf, ns-process-data images) are not. ``scale=`` (metres per unit)
sets it; with depth maps the poses are taken as metric like the depth; with a COLMAP model beside
the file (so the file came from it) the scale is estimated from the cameras' height above the
floor (``metric_scale.py``); otherwise units are taken as metres. The sequence warns in the last
two cases. The up axis is estimated (cameras held upright; refined with
the normals of a point cloud: ``ply_file_path``, or the COLMAP model beside the file, aligned to
this file's world through the matching image names) and applied when more than
``keep_up_within_deg`` (default 2) degrees off +z: colmap2nerf's z is the mean camera up, which
leans with the cameras' mean pitch.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError
from .convert import (
    CaptureSequence,
    CV_FROM_GL,
    Distortion,
    check_intrinsics,
    is_photo_set,
    check_pose,
    decode_depth_bytes,
    finish_sequence,
    intrinsics_matrix,
    invert_rigid,
    json_number,
    json_numbers,
    load_json_file,
    require_dict,
    scale_matrix,
    umeyama_similarity,
)
from .images import image_size, read_color_rgb, read_file_bytes
from .scannet import natural_sort_key

TRANSFORMS_NAME = "transforms.json"
_INTRINSIC_KEYS = ("fl_x", "fl_y", "cx", "cy", "w", "h", "camera_angle_x", "camera_angle_y", "camera_model",
                   "k1", "k2", "k3", "k4", "p1", "p2", "is_fisheye")


def is_transforms_input(path: Path) -> bool:
    if path.is_file():
        return path.suffix.lower() == ".json" and path.name.lower().startswith("transforms")
    return path.is_dir() and (path / TRANSFORMS_NAME).is_file()


def _camera_of_frame(meta: dict, frame: dict, path: Path, what: str, default_size) -> tuple[np.ndarray, tuple[int, int], Distortion | None, list[str]]:
    """K, the (width, height) it is for, the distortion and notes of one frame."""
    params = {k: frame[k] if k in frame else meta.get(k) for k in _INTRINSIC_KEYS}
    notes: list[str] = []
    if params["w"] is None or params["h"] is None:
        w, h = default_size()
    else:
        w = json_number(params, "w", path, what, integer=True, positive=True)
        h = json_number(params, "h", path, what, integer=True, positive=True)
    if w > 1_000_000 or h > 1_000_000:
        raise InputError(f"{what}: image size {w}x{h} is not valid", path)
    fx = json_number(params, "fl_x", path, what, default=None, positive=True)
    fy = json_number(params, "fl_y", path, what, default=None, positive=True)
    if fx is None:
        angle = json_number(params, "camera_angle_x", path, what, default=None, positive=True)
        if angle is None:
            raise InputError(f"{what}: no focal length (fl_x or camera_angle_x)", path)
        if not angle < math.pi:
            raise InputError(f"{what}: camera_angle_x {angle:g} is not below pi radians", path)
        fx = 0.5 * w / math.tan(0.5 * angle)
    if fy is None:
        angle = json_number(params, "camera_angle_y", path, what, default=None, positive=True)
        if angle is not None and angle < math.pi and params.get("fl_x") is None:
            fy = 0.5 * h / math.tan(0.5 * angle)
        else:
            fy = fx
    cx = json_number(params, "cx", path, what, default=w / 2.0)
    cy = json_number(params, "cy", path, what, default=h / 2.0)
    K = check_intrinsics(intrinsics_matrix(fx, fy, cx, cy), path, what)
    coeff = {k: json_number(params, k, path, what, default=0.0) for k in ("k1", "k2", "k3", "k4", "p1", "p2")}
    model = params["camera_model"]
    if model is not None and not isinstance(model, str):
        raise InputError(f"{what}: camera_model must be a string", path)
    model = (model or "").upper()
    if not model:
        model = "OPENCV_FISHEYE" if params.get("is_fisheye") is True else "OPENCV"
    if model == "OPENCV":
        values = (coeff["k1"], coeff["k2"], coeff["p1"], coeff["p2"], coeff["k3"])
        dist = Distortion("opencv", values if coeff["k3"] else values[:4])
    elif model == "OPENCV_FISHEYE":
        dist = Distortion("fisheye", (coeff["k1"], coeff["k2"], coeff["k3"], coeff["k4"]))
    elif model in ("PINHOLE", "SIMPLE_PINHOLE"):
        dist = None
        if any(coeff.values()):
            notes.append(f"camera_model {model} with distortion coefficients: the coefficients are ignored")
    else:
        raise InputError(f"{what}: camera_model {model!r} is not supported (OPENCV, OPENCV_FISHEYE, PINHOLE)", path)
    if dist is not None and dist.is_zero:
        dist = None
    return K, (int(w), int(h)), dist, notes


def _frame_matrix(frame: dict, path: Path, what: str) -> np.ndarray:
    if "transform_matrix" not in frame:
        raise InputError(f"{what}: missing transform_matrix", path)
    values = json_numbers(frame["transform_matrix"], (16, 12), path, f"{what}: transform_matrix")
    matrix = np.eye(4)
    matrix[: len(values) // 4] = values.reshape(-1, 4)
    return matrix


def _colmap_points_in_file_world(folder: Path, names: list[str], c2w_file: np.ndarray) -> tuple[np.ndarray | None, str]:
    """Points3D of a COLMAP model beside transforms.json, mapped into the file's world by the
    similarity that takes the model's camera centres onto the file's (matched by image name)."""
    from .colmap import find_colmap_model, read_colmap_model

    model_dir = find_colmap_model(folder)
    if model_dir is None:
        return None, ""
    try:
        _, images, points = read_colmap_model(model_dir)
    except InputError as exc:
        return None, f"ignored the COLMAP model beside transforms.json for the up estimate ({exc})"
    if points is None or not len(points[1]):
        return None, ""
    by_name = {Path(im.name).name: im for im in images}
    src, dst = [], []
    for name, c2w in zip(names, c2w_file):
        im = by_name.get(Path(name).name)
        if im is not None and np.isfinite(c2w).all():
            w2c = im.w2c
            if np.isfinite(w2c).all():
                src.append(invert_rigid(w2c)[:3, 3])
                dst.append(c2w[:3, 3])
    if len(src) < 3:
        return None, ""
    src, dst = np.array(src), np.array(dst)
    T = umeyama_similarity(src, dst)
    mapped = src @ T[:3, :3].T + T[:3, 3]
    spread = float(np.sqrt(((dst - dst.mean(axis=0)) ** 2).sum(axis=1).mean()))
    rms = float(np.sqrt(((mapped - dst) ** 2).sum(axis=1).mean()))
    if not spread > 0 or rms > 0.02 * spread:
        return None, (f"the COLMAP model beside transforms.json does not match its cameras (residual {rms:.3g} of "
                      f"spread {spread:.3g}); not used for the up estimate")
    xyz = points[1][np.isfinite(points[1]).all(axis=1)]
    return xyz @ T[:3, :3].T + T[:3, 3], ""


def _ply_points(path: Path) -> tuple[np.ndarray | None, str]:
    try:
        import trimesh

        loaded = trimesh.load(str(path), force=None)
        vertices = np.asarray(getattr(loaded, "vertices", np.zeros((0, 3))), dtype=np.float64).reshape(-1, 3)
    except Exception as exc:  # a bad optional point cloud must not stop the import
        return None, f"ignored ply_file_path {path.name} for the up estimate ({type(exc).__name__})"
    return vertices[np.isfinite(vertices).all(axis=1)], ""


def open_transforms_sequence(
    path: str | Path,
    *,
    scale: float | None = None,
    estimate_up: bool = True,
    keep_up_within_deg: float = 2.0,
    depth_unit_m: float | None = None,
    use_point_cloud: bool = True,
    estimate_scale: bool = True,
    camera_height_m: float | None = None,
) -> CaptureSequence:
    """Open a transforms.json capture (the file, or the folder holding transforms.json).

    scale: metres per unit of the file. depth_unit_m: metres per unit of 16-bit depth images
    (default 0.001, millimetres; float depth images are metres). estimate_up / keep_up_within_deg:
    see the module docstring; use_point_cloud: refine the up estimate with ply_file_path or a
    COLMAP model beside the file. estimate_scale / camera_height_m: a file made from a COLMAP model
    (one beside it) with no depth and no ``scale`` gets its scale from the cameras' height above
    the floor (``metric_scale.py``, default 1.5 m); other files' units are taken as metres. Raises InputError naming the file for a missing or malformed
    file, missing images, unsupported camera models, or non-rigid poses.
    """
    src = Path(path)
    if not src.exists():
        raise InputError("transforms.json not found", src)
    file = src / TRANSFORMS_NAME if src.is_dir() else src
    if not file.is_file():
        raise InputError("no transforms.json in this folder", file)
    if scale is not None and not (math.isfinite(scale) and scale > 0):
        raise ValueError(f"scale must be a positive number of metres per unit, got {scale}")
    file = file.resolve()
    folder = file.parent
    meta = require_dict(load_json_file(file, "transforms.json"), file, "transforms.json")
    frames = meta.get("frames")
    if not isinstance(frames, list) or not frames:
        raise InputError("transforms.json has no frames (expected a non-empty list 'frames')", file)

    entries: list[tuple[str, dict]] = []
    seen: set[str] = set()
    duplicates: list[str] = []
    for k, frame in enumerate(frames):
        frame = require_dict(frame, file, f"frames[{k}]")
        fp = frame.get("file_path")
        if not isinstance(fp, str) or not fp.strip():
            raise InputError(f"frames[{k}]: missing file_path", file)
        key = Path(fp).as_posix()
        if key in seen:
            duplicates.append(key)
            continue
        seen.add(key)
        entries.append((fp, frame))
    entries.sort(key=lambda e: natural_sort_key(Path(e[0]).as_posix()))

    color_paths = [_resolve(folder, fp, file, "image") for fp, _ in entries]
    first_size: list[tuple[int, int]] = []

    def default_size() -> tuple[int, int]:
        if not first_size:
            first_size.append(image_size(color_paths[0]))
        return first_size[0]

    Ks, sizes, dist_index, distortions, notes = [], [], [], [], []
    dist_lookup: dict[Distortion, int] = {}
    poses_gl = []
    depth_listed: list[Path | None] = []
    for (fp, frame), color_path in zip(entries, color_paths):
        what = f"frame {fp!r}"
        K, size, dist, frame_notes = _camera_of_frame(meta, frame, file, what, default_size)
        for note in frame_notes:
            if note not in notes:
                notes.append(note)
        Ks.append(K)
        sizes.append(size)
        if dist is None:
            dist_index.append(-1)
        else:
            if dist not in dist_lookup:
                dist_lookup[dist] = len(distortions)
                distortions.append(dist)
            dist_index.append(dist_lookup[dist])
        pose = _frame_matrix(frame, file, what)
        check_pose(pose, file, what)
        poses_gl.append(pose)
        dfp = frame.get("depth_file_path")
        if dfp is not None and (not isinstance(dfp, str) or not dfp.strip()):
            raise InputError(f"{what}: depth_file_path must be a file path", file)
        depth_listed.append(None if dfp is None else _resolve(folder, dfp, file, "depth map"))
    with_depth = sum(p is not None for p in depth_listed)
    if 0 < with_depth < len(entries):
        missing = next(fp for (fp, _), d in zip(entries, depth_listed) if d is None)
        raise InputError(f"only {with_depth} of {len(entries)} frames have a depth_file_path (none for {missing!r})",
                         file)
    depth_paths: list[Path] | None = list(depth_listed) if with_depth else None

    poses_gl = np.stack(poses_gl)
    input_poses = poses_gl @ CV_FROM_GL
    warnings_list = list(notes)
    if duplicates:
        warnings_list.append(f"removed {len(duplicates)} frame(s) listed twice (first: {duplicates[0]})")
    report: dict[str, Any] = {"file": str(file), "duplicates_listed": len(duplicates)}
    for key in ("applied_transform", "applied_scale", "scale", "offset", "aabb_scale", "orientation_override"):
        if key in meta:
            report[key] = meta[key]

    metric = ""
    if scale is not None:
        metric = "user"
    elif depth_paths is not None:
        metric = "metric"
        scale = 1.0
    else:
        scale = 1.0
    unscaled_warning = ""
    if not metric:
        unscaled_warning = ("transforms.json does not record its unit: poses are taken as metres (true for phone-app "
                            "exports, not for COLMAP-based ones). Pass scale= (metres per unit) for metric planes")
    report["scale_m_per_unit"] = float(scale)

    up_points = None
    points_from_colmap = False
    if (estimate_up or (estimate_scale and unscaled_warning)) and use_point_cloud:
        note = ""
        ply = meta.get("ply_file_path")
        if isinstance(ply, str) and (folder / ply).is_file():
            up_points, note = _ply_points(folder / ply)
        else:
            up_points, note = _colmap_points_in_file_world(folder, [fp for fp, _ in entries], input_poses)
            points_from_colmap = up_points is not None and len(up_points) > 0
        if note:
            warnings_list.append(note)
        report["up_points"] = 0 if up_points is None else int(len(up_points))
    # a COLMAP model beside the file: the file came from it, and its unit is arbitrary
    scale_estimated = bool(unscaled_warning) and estimate_scale and points_from_colmap
    if unscaled_warning and not scale_estimated:
        warnings_list.append(unscaled_warning)

    def read_depth(j: int) -> np.ndarray:
        p = depth_paths[j]
        return decode_depth_bytes(read_file_bytes(p), p, unit_m=depth_unit_m)

    names = [Path(fp).stem for fp, _ in entries]
    if len(set(names)) != len(names):
        names = [Path(fp).with_suffix("").as_posix() for fp, _ in entries]
    seq = finish_sequence(
        format_name="transforms.json",
        source=file,
        name=folder.name,
        frame_names=names,
        input_poses=input_poses,
        K_color=np.stack(Ks),
        K_size=np.array(sizes),
        distortion_index=np.array(dist_index),
        distortions=distortions,
        read_color=lambda j: read_color_rgb(color_paths[j]),
        read_depth=read_depth if depth_paths is not None else None,
        fixed_world_from_input=scale_matrix(scale),
        timestamps=None,
        estimate_up=estimate_up,
        keep_up_within_deg=keep_up_within_deg,
        up_points=up_points,
        max_jump_m=None,
        metric_scale=metric,
        warnings_list=warnings_list,
        report=report,
        estimate_scale=scale_estimated,
        camera_height_m=camera_height_m,
        unscaled_warning=unscaled_warning,
        color_size_of=lambda j: image_size(color_paths[j]),
        extra_skipped={"duplicate_listed": duplicates} if duplicates else None,
        # an SfM world (no depth) means nothing: the room frame; a capture app's metric world is kept
        room_frame=estimate_up and metric != "metric",
    )
    seq.color_paths = [color_paths[j] for j in seq.source_index]
    seq.still_photos = is_photo_set(len(seq))
    return seq


def _resolve(folder: Path, relative: str, file: Path, what: str) -> Path:
    """The file a frame lists, relative to transforms.json. A path without an extension (the
    NeRF synthetic datasets write "./train/r_0") is looked up as .png, .jpg, .jpeg."""
    p = Path(relative)
    p = p if p.is_absolute() else folder / p
    candidates = [p] + ([p.with_name(p.name + ext) for ext in (".png", ".jpg", ".jpeg")] if not p.suffix else [])
    for candidate in candidates:
        try:
            if candidate.is_file():
                return candidate
        except (OSError, ValueError):
            break
    raise InputError(f"{what} listed in {file.name} not found", p)
