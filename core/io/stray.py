"""Reader of Stray Scanner captures (strayrobots/scanner, docs/format.md).

    capture/
      rgb.mp4              the colour video (HEVC, e.g. 1920x1440)
      odometry.csv         header "timestamp, frame, x, y, z, qx, qy, qz, qw": per video frame the
                           camera-to-world pose, translation in metres, scalar-last quaternion
      camera_matrix.csv    3x3 K of the RGB video
      depth/000000.png     optional: uint16 millimetres (256x192), 0 = invalid (.npy also read)
      confidence/000000.png  optional: ARKit confidence 0 / 1 / 2 per depth pixel

Conventions: the poses use OpenCV camera axes already (Stray writes q_WA * q_AC with a half turn
about x from ARKit's camera), in ARKit's gravity-aligned y-up world, which the reader turns z-up
(``ZUP_FROM_YUP``); no further up estimate is needed. Depth pixels whose confidence is below
``min_confidence`` are set to 0. Frames are decoded from the video one at a time (sequentially,
with a small cache; a jump seeks by frame index).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError
from .convert import (
    CaptureSequence,
    DEFAULT_MAX_JUMP_M,
    ZUP_FROM_YUP,
    VideoFrames,
    apply_confidence,
    check_intrinsics,
    decode_confidence_bytes,
    decode_depth_bytes,
    finish_sequence,
    parse_csv_table,
    pose_matrix,
    quaternion_to_matrix,
    read_text_file,
)
from .images import read_file_bytes
from .scannet import parse_matrix_text, rigid_pose_problem

ODOMETRY_COLUMNS = ("timestamp", "frame", "x", "y", "z", "qx", "qy", "qz", "qw")


def is_stray_folder(path: Path) -> bool:
    return path.is_dir() and (path / "odometry.csv").is_file() and (
        (path / "rgb.mp4").exists() or (path / "camera_matrix.csv").is_file())


def read_odometry(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(timestamps (N,) s, video frame indices (N,), camera-to-world (N, 4, 4) OpenCV axes, y-up
    metres) of odometry.csv. Rows with a zero-length or non-finite quaternion get NaN poses."""
    names, table = parse_csv_table(read_text_file(path, "odometry.csv"), path, "odometry.csv", header=True)
    lower = [n.strip().lower() for n in names]
    missing = [c for c in ODOMETRY_COLUMNS if c not in lower]
    if missing:
        raise InputError(f"odometry.csv: missing column(s) {', '.join(missing)} (header: {', '.join(names)})", path)
    col = {c: lower.index(c) for c in ODOMETRY_COLUMNS}
    if len(table) == 0:
        raise InputError("odometry.csv holds no poses", path)
    frames = table[:, col["frame"]]
    if not np.isfinite(frames).all() or (frames != np.round(frames)).any() or (frames < 0).any() or (frames > 1e8).any():
        raise InputError("odometry.csv: the 'frame' column must hold video frame numbers 0, 1, 2, ...", path)
    q = table[:, [col["qx"], col["qy"], col["qz"], col["qw"]]]
    R = quaternion_to_matrix(q, scalar_first=False)
    t = table[:, [col["x"], col["y"], col["z"]]]
    poses = pose_matrix(R, t)
    poses[~np.isfinite(poses).all(axis=(1, 2))] = np.nan
    for k, pose in enumerate(poses):
        if np.isfinite(pose).all() and rigid_pose_problem(pose) is not None:
            raise InputError(f"odometry.csv: row {k + 1} is not a rigid pose", path)
    return table[:, col["timestamp"]], frames.astype(np.int64), poses


def _numbered_files(folder: Path, extensions: tuple[str, ...]) -> dict[int, Path]:
    out: dict[int, Path] = {}
    if not folder.is_dir():
        return out
    for p in folder.iterdir():
        if p.suffix.lower() in extensions and p.stem.isdigit() and not p.name.startswith("."):
            if int(p.stem) in out:
                raise InputError(f"two files for frame {int(p.stem)}: {out[int(p.stem)].name} and {p.name}", p)
            out[int(p.stem)] = p
    return out


def open_stray_sequence(
    path: str | Path,
    *,
    min_confidence: int = 1,
    use_depth: bool = True,
    estimate_up: bool = False,
    keep_up_within_deg: float = 10.0,
    max_jump_m: float | None = DEFAULT_MAX_JUMP_M,
    video_cache_frames: int = 4,
) -> CaptureSequence:
    """Open a Stray Scanner capture folder.

    min_confidence: depth pixels with ARKit confidence below it become invalid (0, 1 or 2).
    estimate_up: also run the camera-based up estimate (the ARKit world is gravity-aligned, so
    this is off by default). max_jump_m: pose-jump threshold (None: off).
    Raises InputError naming the file for missing files, malformed CSV, a video shorter than the
    odometry, depth/confidence maps that do not match the odometry's frames, or non-rigid poses.
    """
    folder = Path(path)
    if not folder.is_dir():
        raise InputError("Stray Scanner capture folder not found", folder)
    folder = folder.resolve()
    odometry_path, matrix_path, video_path = folder / "odometry.csv", folder / "camera_matrix.csv", folder / "rgb.mp4"
    for p, what in ((odometry_path, "odometry.csv (poses)"), (matrix_path, "camera_matrix.csv (intrinsics)"),
                    (video_path, "rgb.mp4 (the colour video)")):
        if not p.is_file():
            raise InputError(f"missing {what}", p)
    K = parse_matrix_text(read_text_file(matrix_path, "camera_matrix.csv"), matrix_path, "camera_matrix.csv")
    if K.shape != (3, 3):
        raise InputError(f"camera_matrix.csv must hold a 3x3 matrix; found {K.shape[0]}x{K.shape[1]}", matrix_path)
    check_intrinsics(K, matrix_path, "camera_matrix.csv")
    timestamps, video_index, poses = read_odometry(odometry_path)

    # one row per video frame: a repeated frame number is a duplicate
    seen: set[int] = set()
    rows, duplicates = [], []
    for k, f in enumerate(video_index):
        if int(f) in seen:
            duplicates.append(f"{int(f):06d}")
            continue
        seen.add(int(f))
        rows.append(k)
    rows = np.array(rows, dtype=np.int64)
    timestamps, video_index, poses = timestamps[rows], video_index[rows], poses[rows]
    order = np.argsort(video_index, kind="stable")
    timestamps, video_index, poses = timestamps[order], video_index[order], poses[order]

    video = VideoFrames(video_path, cache_size=video_cache_frames)
    if video.frame_count > 0 and int(video_index.max()) >= video.frame_count:
        raise InputError(f"odometry.csv lists video frame {int(video_index.max())} but rgb.mp4 has "
                         f"{video.frame_count} frame(s) (mismatched counts)", video_path)

    depth_files = _numbered_files(folder / "depth", (".png", ".npy")) if use_depth else {}
    conf_files = _numbered_files(folder / "confidence", (".png", ".npy")) if depth_files else {}
    if depth_files:
        for f in video_index:
            if int(f) not in depth_files:
                raise InputError(f"no depth map for frame {int(f)} ({len(depth_files)} depth file(s) for "
                                 f"{len(video_index)} pose(s))", folder / "depth" / f"{int(f):06d}.png")
            if conf_files and int(f) not in conf_files:
                raise InputError(f"no confidence map for frame {int(f)} ({len(conf_files)} confidence file(s))",
                                 folder / "confidence" / f"{int(f):06d}.png")

    def read_color(j: int) -> np.ndarray:
        return video.read(int(video_index[j]))

    def read_depth(j: int) -> np.ndarray:
        f = int(video_index[j])
        p = depth_files[f]
        depth = decode_depth_bytes(read_file_bytes(p), p)
        if conf_files:
            cp = conf_files[f]
            conf = decode_confidence_bytes(read_file_bytes(cp), cp)
            depth = apply_confidence(depth, conf, min_confidence, cp)
        return depth

    n = len(video_index)
    warnings_list = []
    if duplicates:
        warnings_list.append(f"removed {len(duplicates)} repeated odometry row(s) for the same video frame")
    seq = finish_sequence(
        format_name="stray",
        source=folder,
        name=folder.name,
        frame_names=[f"{int(f):06d}" for f in video_index],
        input_poses=poses,
        K_color=np.repeat(K[None], n, axis=0),
        K_size=np.repeat(np.array([video.size]), n, axis=0),
        distortion_index=np.full(n, -1),
        distortions=[],
        read_color=read_color,
        read_depth=read_depth if depth_files else None,
        fixed_world_from_input=ZUP_FROM_YUP,
        timestamps=timestamps,
        estimate_up=estimate_up,
        keep_up_within_deg=keep_up_within_deg,
        max_jump_m=max_jump_m,
        metric_scale="metric",
        warnings_list=warnings_list,
        report={"video_frames": video.frame_count, "video_size": list(video.size),
                "depth_frames": len(depth_files), "min_confidence": int(min_confidence)},
        color_size_of=lambda j: video.size,
        extra_skipped={"duplicate_row": duplicates} if duplicates else None,
    )
    seq.video = video
    return seq
