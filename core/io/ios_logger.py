"""Reader of ios_logger captures (the input of the NeuralRecon / PlanarRecon ARKit demo).

    capture/
      Frames.m4v      the colour video (e.g. 1920x1440)
      Frames.txt      one line per video frame: timestamp, frame_id, fx, fy, cx, cy
      ARposes.txt     ARKit camera poses: timestamp, tx, ty, tz, qw, qx, qy, qz

Lines are comma separated (whitespace also accepted). Conventions: ARKit camera transforms
(OpenGL camera axes) in a gravity-aligned y-up world, in metres, as the demo's
tools/kp_reproject.py reads them (R @ diag(1, -1, -1), then a +90 degree turn about x); the
reader converts with c2w @ diag(1, -1, -1, 1) and ``ZUP_FROM_YUP``. The i-th line of Frames.txt is
the i-th video frame; each frame takes the pose nearest in time (as tools/sync_poses.py does),
and a frame with no pose within ``max_sync_s`` seconds is skipped (counted). K is per frame, for
the video's size. No depth.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError
from .convert import (
    CaptureSequence,
    CV_FROM_GL,
    DEFAULT_MAX_JUMP_M,
    ZUP_FROM_YUP,
    VideoFrames,
    finish_sequence,
    intrinsics_matrix,
    parse_csv_table,
    pose_matrix,
    quaternion_to_matrix,
    read_text_file,
)
from .scannet import rigid_pose_problem


def is_ios_logger_folder(path: Path) -> bool:
    return path.is_dir() and (path / "ARposes.txt").is_file() and (path / "Frames.txt").is_file()


def _table(path: Path, what: str, columns: int) -> np.ndarray:
    _, table = parse_csv_table(read_text_file(path, what), path, what, header=False)
    if table.shape[0] == 0:
        raise InputError(f"{what} holds no lines", path)
    if table.shape[1] != columns:
        raise InputError(f"{what}: lines have {table.shape[1]} values, expected {columns}", path)
    return table


def open_ios_logger_sequence(
    path: str | Path,
    *,
    max_sync_s: float = 0.05,
    estimate_up: bool = False,
    keep_up_within_deg: float = 10.0,
    max_jump_m: float | None = DEFAULT_MAX_JUMP_M,
    video_cache_frames: int = 4,
) -> CaptureSequence:
    """Open an ios_logger capture folder. Raises InputError naming the file for missing files,
    malformed lines, a video with fewer frames than Frames.txt, invalid intrinsics or non-rigid
    poses."""
    folder = Path(path)
    if not folder.is_dir():
        raise InputError("ios_logger capture folder not found", folder)
    folder = folder.resolve()
    frames_path, poses_path, video_path = folder / "Frames.txt", folder / "ARposes.txt", folder / "Frames.m4v"
    for p, what in ((frames_path, "Frames.txt (frame timestamps and intrinsics)"),
                    (poses_path, "ARposes.txt (camera poses)"), (video_path, "Frames.m4v (the colour video)")):
        if not p.is_file():
            raise InputError(f"missing {what}", p)
    frames = _table(frames_path, "Frames.txt", 6)
    poses_table = _table(poses_path, "ARposes.txt", 8)
    f_ts, f_id, fx, fy, cx, cy = frames.T
    if not (np.isfinite(frames).all() and (fx > 0).all() and (fy > 0).all()):
        bad = int(np.flatnonzero(~(np.isfinite(frames).all(axis=1) & (fx > 0) & (fy > 0)))[0])
        raise InputError(f"Frames.txt: line {bad + 1} holds invalid intrinsics or timestamp", frames_path)

    p_ts = poses_table[:, 0]
    R = quaternion_to_matrix(poses_table[:, 4:8], scalar_first=True)
    c2w_gl = pose_matrix(R, poses_table[:, 1:4])
    c2w_gl[~np.isfinite(c2w_gl).all(axis=(1, 2)) | ~np.isfinite(p_ts)] = np.nan
    for k, pose in enumerate(c2w_gl):
        if np.isfinite(pose).all() and rigid_pose_problem(pose) is not None:
            raise InputError(f"ARposes.txt: line {k + 1} is not a rigid pose", poses_path)
    valid = np.isfinite(p_ts) & np.isfinite(c2w_gl).all(axis=(1, 2))
    if not valid.any():
        raise InputError("ARposes.txt holds no valid pose", poses_path)
    order = np.argsort(p_ts[valid], kind="stable")
    p_ts, c2w_gl = p_ts[valid][order], c2w_gl[valid][order]

    # nearest pose in time per frame
    pos = np.clip(np.searchsorted(p_ts, f_ts), 1, max(1, len(p_ts) - 1))
    before = np.clip(pos - 1, 0, len(p_ts) - 1)
    after = np.clip(pos, 0, len(p_ts) - 1)
    use_after = np.abs(p_ts[after] - f_ts) < np.abs(p_ts[before] - f_ts)
    nearest = np.where(use_after, after, before)
    gap = np.abs(p_ts[nearest] - f_ts)
    synced = c2w_gl[nearest].copy()
    unsynced = gap > max_sync_s
    synced[unsynced] = np.nan

    video = VideoFrames(video_path, cache_size=video_cache_frames)
    n = len(frames)
    if video.frame_count > 0 and video.frame_count < n:
        raise InputError(f"Frames.txt lists {n} frame(s) but Frames.m4v has {video.frame_count} (mismatched counts)",
                         video_path)
    names = [f"{int(v):05d}" if float(v).is_integer() and v >= 0 else str(k) for k, v in enumerate(f_id)]
    if len(set(names)) != len(names):
        names = [f"{k:05d}" for k in range(n)]
    warnings_list = []
    if unsynced.any():
        warnings_list.append(f"{int(unsynced.sum())} frame(s) have no pose within {max_sync_s:g} s and are skipped")
    # the i-th line of Frames.txt is the i-th video frame
    video_index = np.flatnonzero(~unsynced)
    if len(video_index) == 0:
        raise InputError(f"no frame of Frames.txt has a pose in ARposes.txt within {max_sync_s:g} s "
                         "(timestamps of the two files do not overlap)", poses_path)
    Ks = np.stack([intrinsics_matrix(a, b, c, d) for a, b, c, d in zip(fx, fy, cx, cy)])[video_index]
    m = len(video_index)
    seq = finish_sequence(
        format_name="ios_logger",
        source=folder,
        name=folder.name,
        frame_names=[names[k] for k in video_index],
        input_poses=synced[video_index] @ CV_FROM_GL,
        K_color=Ks,
        K_size=np.repeat(np.array([video.size]), m, axis=0),
        distortion_index=np.full(m, -1),
        distortions=[],
        read_color=lambda j: video.read(int(video_index[j])),
        read_depth=None,
        fixed_world_from_input=ZUP_FROM_YUP,
        timestamps=f_ts[video_index],
        estimate_up=estimate_up,
        keep_up_within_deg=keep_up_within_deg,
        max_jump_m=max_jump_m,
        metric_scale="metric",
        warnings_list=warnings_list,
        report={"video_frames": video.frame_count, "video_size": list(video.size), "poses": int(len(p_ts)),
                "unsynced_frames": int(unsynced.sum()), "max_sync_s": float(max_sync_s)},
        color_size_of=lambda j: video.size,
        extra_skipped={"no_pose_in_time": [names[k] for k in np.flatnonzero(unsynced)]} if unsynced.any() else None,
    )
    seq.video = video
    return seq
