"""Capture-format readers (core/io/transforms_json.py, colmap.py, stray.py, record3d.py,
polycam.py, scanner3d_app.py, ios_logger.py, convert.py).

Each format gets a test-side writer that stores a small analytic scene (tests/scenes.py) in that
format's own conventions (OpenGL camera axes, y-up ARKit worlds, world-to-camera quaternions,
column-major K, ...). Reading it back must give the original poses, intrinsics and depth, and the
same frames as the ScanNet-layout reader on the same scene. The readers are fuzzed with
corrupted, truncated and random files: nothing but InputError may come out.
"""

from __future__ import annotations

import functools
import json
import os
import shutil
import struct
import tempfile
import warnings
import zipfile
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from planarrecon_blender.core.errors import InputError
from planarrecon_blender.core.io import convert
from planarrecon_blender.core.io.colmap import MODEL_IDS, MODEL_PARAMS, open_colmap_sequence
from planarrecon_blender.core.io.convert import (
    CV_FROM_GL,
    ZUP_FROM_YUP,
    InputWarning,
    Distortion,
    apply_world_from_input,
    clean_pose_track,
    invert_rigid,
    matrix_to_quaternion,
    quaternion_to_matrix,
    scale_matrix,
)
from planarrecon_blender.core.io.ios_logger import open_ios_logger_sequence
from planarrecon_blender.core.io.open import detect_layout, open_sequence
from planarrecon_blender.core.io.polycam import open_polycam_sequence
from planarrecon_blender.core.io import record3d
from planarrecon_blender.core.io.record3d import open_record3d_sequence
from planarrecon_blender.core.io.scannet import (
    depth_to_millimetres,
    open_scannet_sequence,
    write_scannet_frame,
    write_scannet_intrinsics,
)
from planarrecon_blender.core.io.scanner3d_app import open_scanner3d_sequence
from planarrecon_blender.core.io.stray import open_stray_sequence
from planarrecon_blender.core.io.transforms_json import open_transforms_sequence
from planarrecon_blender.core.io.upright import angle_between_deg
from tests.scenes import intrinsics, orbit_poses, render, room_scene

os.environ.setdefault("OPENCV_IO_ENABLE_OPENEXR", "1")  # the EXR test writer (before OpenCV's first EXR use)

W, H = 80, 60
N = 10
YUP_FROM_ZUP = ZUP_FROM_YUP.T
POSE_TOL = 1e-8


@functools.lru_cache(maxsize=None)
def scene():
    """(poses (N,4,4) z-up OpenCV c2w, K, colors [N] RGB, depths [N] float32 metres)."""
    quads = room_scene(0)
    poses = orbit_poses(N)
    K = intrinsics(W, H)
    rendered = [render(quads, K, p, W, H) for p in poses]
    return poses, K, [r[0] for r in rendered], [r[1] for r in rendered]


def mm(depth: np.ndarray) -> np.ndarray:
    return depth_to_millimetres(depth)


def depth_from_mm(depth: np.ndarray) -> np.ndarray:
    return mm(depth).astype(np.float32) * np.float32(0.001)


def png(image_rgb: np.ndarray) -> bytes:
    bgr = image_rgb if image_rgb.ndim == 2 else cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".png", bgr)
    assert ok
    return buf.tobytes()


def jpg(image_rgb: np.ndarray, quality: int = 100) -> bytes:
    params = [cv2.IMWRITE_JPEG_QUALITY, quality, cv2.IMWRITE_JPEG_SAMPLING_FACTOR, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444]
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR), params)
    assert ok
    return buf.tobytes()


def write_video(path: Path, colors: list[np.ndarray], fps: float = 30.0) -> None:
    h, w = colors[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    assert writer.isOpened()
    for c in colors:
        writer.write(cv2.cvtColor(c, cv2.COLOR_RGB2BGR))
    writer.release()


def f(v: float) -> str:
    return repr(float(v))


def arkit_gl(pose: np.ndarray) -> np.ndarray:
    """Engine pose (z-up, OpenCV) -> ARKit camera transform (y-up world, OpenGL axes)."""
    return YUP_FROM_ZUP @ pose @ CV_FROM_GL


def quiet(fn, *args, **kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", InputWarning)
        return fn(*args, **kwargs)


# ---------------------------------------------------------------------------------------------
# test-side writers, one per format


def write_scannet(root: Path) -> Path:
    poses, K, colors, depths = scene()
    for i in range(N):
        write_scannet_frame(root, i, colors[i], depths[i], poses[i], color_format="png")
    write_scannet_intrinsics(root, K)
    return root


def write_transforms(root: Path, *, file_from_engine: np.ndarray | None = None, depth: bool = True,
                     distortion: dict | None = None, colors=None, per_frame_sizes: dict | None = None,
                     order=None) -> Path:
    """nerfstudio transforms.json: OpenGL axes c2w in the file's world (file_from_engine: a
    similarity engine -> file world), PNG images, PNG depth in mm."""
    poses, K, scene_colors, depths = scene()
    colors = scene_colors if colors is None else colors
    T = np.eye(4) if file_from_engine is None else file_from_engine
    file_poses = apply_world_from_input(T, poses) @ CV_FROM_GL
    (root / "images").mkdir(parents=True, exist_ok=True)
    meta: dict = {"fl_x": K[0, 0], "fl_y": K[1, 1], "cx": K[0, 2], "cy": K[1, 2], "w": W, "h": H,
                  "camera_model": "OPENCV"}
    if distortion:
        meta.update(distortion)
    frames = []
    for i in (range(N) if order is None else order):
        name = f"frame_{i:03d}.png"
        image = colors[i]
        entry = {"file_path": f"images/{name}", "transform_matrix": file_poses[i].tolist()}
        if per_frame_sizes and i in per_frame_sizes:
            sw, sh = per_frame_sizes[i]
            image = cv2.resize(image, (sw, sh), interpolation=cv2.INTER_LINEAR)
            Ks = convert.scale_intrinsics(K, (W, H), (sw, sh))
            entry.update(w=sw, h=sh, fl_x=Ks[0, 0], fl_y=Ks[1, 1], cx=Ks[0, 2], cy=Ks[1, 2])
        (root / "images" / name).write_bytes(png(image))
        if depth:
            (root / "depth").mkdir(exist_ok=True)
            (root / "depth" / f"frame_{i:03d}.png").write_bytes(png(mm(depths[i])))
            entry["depth_file_path"] = f"depth/frame_{i:03d}.png"
        frames.append(entry)
    meta["frames"] = frames
    (root / "transforms.json").write_text(json.dumps(meta, indent=1))
    return root


def write_colmap(root: Path, *, binary: bool, model_from_engine: np.ndarray | None = None,
                 camera_model: str = "PINHOLE", extra_params=(), depth_folder: bool = False,
                 poses=None, points_per_frame: int = 60) -> Path:
    """images/, sparse/0/{cameras,images,points3D}.{bin,txt}: world-to-camera, scalar-first
    quaternions in the model's world (model_from_engine: a similarity). points3D are depth
    samples of the scene, each observed in the frame it came from."""
    scene_poses, K, colors, depths = scene()
    if poses is not None:  # other cameras: render them
        quads = room_scene(0)
        rendered = [render(quads, K, p, W, H) for p in poses]
        colors, depths = [r[0] for r in rendered], [r[1] for r in rendered]
    poses = scene_poses if poses is None else poses
    T = np.eye(4) if model_from_engine is None else model_from_engine
    model_poses = apply_world_from_input(T, poses)
    w2c = invert_rigid(model_poses)
    q = matrix_to_quaternion(w2c[:, :3, :3], scalar_first=True)
    (root / "images").mkdir(parents=True, exist_ok=True)
    model = root / "sparse" / "0"
    model.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(3)
    points, observations = [], {i: [] for i in range(N)}
    for i in range(N):
        (root / "images" / f"{i:04d}.png").write_bytes(png(colors[i]))
        if depth_folder:
            (root / "depth").mkdir(exist_ok=True)
            (root / "depth" / f"{i:04d}.png").write_bytes(png(mm(depths[i])))
        vs, us = np.nonzero(depths[i] > 0)
        pick = rng.choice(len(us), size=min(points_per_frame, len(us)), replace=False)
        for u, v in zip(us[pick], vs[pick]):
            z = float(depths[i][v, u])
            x_cam = np.array([(u + 0.5 - K[0, 2]) / K[0, 0] * z, (v + 0.5 - K[1, 2]) / K[1, 1] * z, z])
            x_world = poses[i][:3, :3] @ x_cam + poses[i][:3, 3]
            x_model = T[:3, :3] @ x_world + T[:3, 3]
            observations[i].append((u + 0.5, v + 0.5, len(points)))
            points.append((x_model, i, len(observations[i]) - 1))
    params = [K[0, 0], K[1, 1], K[0, 2], K[1, 2], *extra_params] if camera_model != "SIMPLE_PINHOLE" else \
        [K[0, 0], K[0, 2], K[1, 2]]
    assert len(params) == MODEL_PARAMS[camera_model]
    if binary:
        data = struct.pack("<Q", 1) + struct.pack("<iiQQ", 1, MODEL_IDS[camera_model], W, H) + \
            struct.pack("<" + "d" * len(params), *params)
        (model / "cameras.bin").write_bytes(data)
        out = [struct.pack("<Q", N)]
        for i in range(N):
            out.append(struct.pack("<i4d3di", i + 1, *q[i], *w2c[i][:3, 3], 1))
            out.append(f"{i:04d}.png".encode() + b"\x00")
            out.append(struct.pack("<Q", len(observations[i])))
            for x, y, pid in observations[i]:
                out.append(struct.pack("<ddq", x, y, pid + 1))
        (model / "images.bin").write_bytes(b"".join(out))
        out = [struct.pack("<Q", len(points))]
        for pid, (xyz, i, k) in enumerate(points):
            out.append(struct.pack("<Q3d3BdQ", pid + 1, *xyz, 120, 130, 140, 0.5, 1))
            out.append(struct.pack("<ii", i + 1, k))
        (model / "points3D.bin").write_bytes(b"".join(out))
    else:
        (model / "cameras.txt").write_text("# Camera list\n1 " + camera_model + f" {W} {H} "
                                           + " ".join(f(p) for p in params) + "\n")
        lines = ["# Image list with two lines of data per image:"]
        for i in range(N):
            lines.append(" ".join([str(i + 1), *map(f, q[i]), *map(f, w2c[i][:3, 3]), "1", f"{i:04d}.png"]))
            lines.append(" ".join(f"{x} {y} {pid + 1}" for x, y, pid in observations[i]))
        (model / "images.txt").write_text("\n".join(lines) + "\n")
        lines = ["# 3D point list"]
        for pid, (xyz, i, k) in enumerate(points):
            lines.append(" ".join([str(pid + 1), *map(f, xyz), "120 130 140 0.5", str(i + 1), str(k)]))
        (model / "points3D.txt").write_text("\n".join(lines) + "\n")
    return root


def write_stray(root: Path, *, poses=None, timestamps=None, extra_rows=(), confidence: bool = True) -> Path:
    """Stray Scanner: rgb.mp4, odometry.csv (OpenCV axes, y-up world, xyzw quaternions),
    camera_matrix.csv, depth/%06d.png (mm), confidence/%06d.png."""
    scene_poses, K, colors, depths = scene()
    poses = scene_poses if poses is None else poses
    root.mkdir(parents=True, exist_ok=True)
    write_video(root / "rgb.mp4", colors)
    ts = np.arange(N) / 30.0 if timestamps is None else timestamps
    rows = ["timestamp, frame, x, y, z, qx, qy, qz, qw"]
    for i in range(N):
        p = YUP_FROM_ZUP @ poses[i]
        qv = matrix_to_quaternion(p[:3, :3], scalar_first=False)
        rows.append(", ".join([f(ts[i]), str(i), *map(f, p[:3, 3]), *map(f, qv)]))
    rows.extend(extra_rows)
    (root / "odometry.csv").write_text("\n".join(rows) + "\n")
    (root / "camera_matrix.csv").write_text("\n".join(",".join(f(v) for v in row) for row in K) + "\n")
    (root / "depth").mkdir(exist_ok=True)
    if confidence:
        (root / "confidence").mkdir(exist_ok=True)
    for i in range(N):
        (root / "depth" / f"{i:06d}.png").write_bytes(png(mm(depths[i])))
        if confidence:
            conf = np.full((H, W), 2, np.uint8)
            conf[:4, :] = 0  # low confidence rows: filtered out by min_confidence=1
            (root / "confidence" / f"{i:06d}.png").write_bytes(png(conf))
    return root


def lzfse_raw(data: bytes) -> bytes:
    """An LZFSE stream of uncompressed blocks (valid for every LZFSE decoder)."""
    return b"bvx-" + struct.pack("<I", len(data)) + data + b"bvx$"


def write_record3d(target: Path, *, layout: str = "r3d", compress: bool = False, poses=None,
                   timestamps=None) -> Path:
    """Record3D: .r3d zip (metadata, rgbd/i.jpg, rgbd/i.depth LZFSE float32, rgbd/i.conf), or an
    EXR + JPG folder (metadata.json, rgb/i.jpg, depth/i.exr). OpenGL axes, y-up world,
    quaternions xyzw, K column-major."""
    scene_poses, K, colors, depths = scene()
    poses = scene_poses if poses is None else poses
    gl = np.stack([arkit_gl(p) for p in poses])
    qv = matrix_to_quaternion(gl[:, :3, :3], scalar_first=False)
    ts = np.arange(N) / 30.0 if timestamps is None else timestamps
    meta = {"w": W, "h": H, "dw": W // 2, "dh": H // 2, "fps": 30, "K": K.T.ravel().tolist(),
            "poses": [[*qv[i], *gl[i][:3, 3]] for i in range(N)], "frameTimestamps": list(map(float, ts)),
            "initPose": [0, 0, 0, 1, 0, 0, 0], "cameraType": 0}
    half = [cv2.resize(d, (W // 2, H // 2), interpolation=cv2.INTER_NEAREST) for d in depths]
    entries: dict[str, bytes] = {}
    if layout == "r3d":
        pack = (lambda b: record3d._lzfse.compress(b)) if compress else lzfse_raw
        entries["metadata"] = json.dumps(meta).encode()
        for i in range(N):
            entries[f"rgbd/{i}.jpg"] = jpg(colors[i])
            d = half[i].astype("<f4").copy()
            d[d == 0] = np.nan
            entries[f"rgbd/{i}.depth"] = pack(d.tobytes())
            conf = np.full(d.shape, 2, np.uint8)
            conf[0, :] = 0
            entries[f"rgbd/{i}.conf"] = pack(conf.tobytes())
        with zipfile.ZipFile(target, "w") as z:
            for name, data in entries.items():
                z.writestr(name, data)
        return target
    target.mkdir(parents=True, exist_ok=True)
    (target / "metadata.json").write_text(json.dumps(meta))
    (target / "rgb").mkdir(exist_ok=True)
    (target / "depth").mkdir(exist_ok=True)
    for i in range(N):
        (target / "rgb" / f"{i}.jpg").write_bytes(jpg(colors[i]))
        ok, buf = cv2.imencode(".exr", half[i].astype(np.float32))
        assert ok
        (target / "depth" / f"{i}.exr").write_bytes(buf.tobytes())
    return target


def write_polycam(root: Path, *, corrected: bool = True, depth_size=(W // 2, H // 2)) -> Path:
    """Polycam raw data: keyframes/{corrected_,}images/<ts>.jpg, {corrected_,}cameras/<ts>.json
    (t_rc: 3x4 row-major OpenGL c2w in a y-up world), depth/<ts>.png (mm, lower resolution),
    confidence/<ts>.png. The uncorrected cameras are perturbed so that the preference shows."""
    poses, K, colors, depths = scene()
    kf = root / "keyframes"
    for sub in ("images", "cameras", "depth", "confidence") + (("corrected_images", "corrected_cameras") if corrected else ()):
        (kf / sub).mkdir(parents=True, exist_ok=True)
    for i in range(N):
        stem = str(1_000_000 + 33_333 * i)
        gl = arkit_gl(poses[i])
        for prefix, shift in (("", 0.05), ("corrected_", 0.0)) if corrected else (("", 0.0),):
            g = gl.copy()
            g[:3, 3] += shift
            cam = {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2], "width": W, "height": H,
                   "timestamp": int(stem), "blur_score": 100.0}
            cam.update({f"t_{r}{c}": g[r, c] for r in range(3) for c in range(4)})
            (kf / f"{prefix}cameras" / f"{stem}.json").write_text(json.dumps(cam))
            (kf / f"{prefix}images" / f"{stem}.png").write_bytes(png(colors[i]))
        d = cv2.resize(depths[i], depth_size, interpolation=cv2.INTER_NEAREST)
        (kf / "depth" / f"{stem}.png").write_bytes(png(mm(d)))
        (kf / "confidence" / f"{stem}.png").write_bytes(png(np.full(d.shape, 2, np.uint8)))
    return root


def write_scanner3d(root: Path, *, depth: bool = True) -> Path:
    """3D Scanner App: frame_%05d.jpg + .json (cameraPoseARFrame row-major OpenGL c2w in a y-up
    world, intrinsics row-major), depth_%05d.png (mm), conf_%05d.png."""
    poses, K, colors, depths = scene()
    root.mkdir(parents=True, exist_ok=True)
    for i in range(N):
        gl = arkit_gl(poses[i])
        meta = {"cameraPoseARFrame": gl.ravel().tolist(), "intrinsics": K.ravel().tolist(), "time": 100.0 + i / 30,
                "frame_index": i, "averageAngularVelocity": 0.1, "averageVelocity": 0.2, "exposureDuration": 0.01}
        (root / f"frame_{i:05d}.json").write_text(json.dumps(meta))
        (root / f"frame_{i:05d}.jpg").write_bytes(png(colors[i]))  # PNG bytes: decoded by content, exact
        if depth:
            (root / f"depth_{i:05d}.png").write_bytes(png(mm(depths[i])))
            (root / f"conf_{i:05d}.png").write_bytes(png(np.full((H, W), 2, np.uint8)))
    (root / "info.json").write_text("{}")
    return root


def write_ios_logger(root: Path) -> Path:
    """ios_logger: Frames.m4v, Frames.txt (ts, id, fx, fy, cx, cy), ARposes.txt at twice the
    frame rate (ts, tx, ty, tz, qw, qx, qy, qz), OpenGL axes, y-up world."""
    poses, K, colors, depths = scene()
    root.mkdir(parents=True, exist_ok=True)
    write_video(root / "Frames.m4v", colors)
    frames, arposes = [], []
    for i in range(N):
        ts = 5.0 + i / 30.0
        frames.append(",".join([f(ts), str(i), f(K[0, 0]), f(K[1, 1]), f(K[0, 2]), f(K[1, 2])]))
        gl = arkit_gl(poses[i])
        qv = matrix_to_quaternion(gl[:3, :3], scalar_first=True)
        arposes.append(",".join([f(ts + 0.002), *map(f, gl[:3, 3]), *map(f, qv)]))
        # a pose in between, far from any frame in time: never chosen
        mid = arkit_gl(poses[i]).copy()
        mid[:3, 3] += 3.0
        arposes.append(",".join([f(ts + 1 / 60.0), *map(f, mid[:3, 3]), *map(f, qv)]))
    (root / "Frames.txt").write_text("\n".join(frames) + "\n")
    (root / "ARposes.txt").write_text("\n".join(arposes) + "\n")
    return root


# ---------------------------------------------------------------------------------------------
# comparisons


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    return open_scannet_sequence(write_scannet(tmp_path_factory.mktemp("scannet") / "scene"), estimate_up=False)


def assert_same_frames(seq, ref, *, color_tol: float = 0.0, depth_tol_m: float = 0.0, same_index: bool = True):
    """Poses, intrinsics, depth (and colour within a mean tolerance) of every frame equal."""
    assert len(seq) == len(ref)
    assert np.allclose(seq.poses, ref.poses, atol=POSE_TOL, rtol=0)
    assert seq.has_depth == ref.has_depth
    for a, b in zip(seq, ref):
        assert np.allclose(a.pose, b.pose, atol=POSE_TOL, rtol=0)
        assert np.allclose(a.K_color, b.K_color, atol=1e-9, rtol=0)
        assert a.color.shape == b.color.shape and a.color.dtype == np.uint8
        err = np.abs(a.color.astype(int) - b.color.astype(int)).mean()
        assert err <= color_tol + 1e-12, err
        if ref.has_depth:
            assert a.depth_m.dtype == np.float32 and a.depth_m.shape == b.depth_m.shape
            assert np.allclose(a.K_depth, b.K_depth, atol=1e-9, rtol=0)
            assert np.abs(a.depth_m - b.depth_m).max() <= depth_tol_m + 1e-7
    if color_tol:  # lossy colour: each frame is still closest to its own original
        colors = scene()[2]
        for k in (0, len(seq) // 2, len(seq) - 1):
            errs = [np.abs(seq.frame(k).color.astype(int) - c.astype(int)).mean() for c in colors]
            assert int(np.argmin(errs)) == k


# ---------------------------------------------------------------------------------------------
# conversions


def test_axis_and_quaternion_conversions():
    rng = np.random.default_rng(0)
    from scipy.spatial.transform import Rotation

    R = Rotation.random(20, random_state=1).as_matrix()
    q_wxyz = matrix_to_quaternion(R, scalar_first=True)
    q_xyzw = matrix_to_quaternion(R, scalar_first=False)
    assert np.allclose(q_wxyz[:, [1, 2, 3, 0]], q_xyzw)
    assert np.allclose(quaternion_to_matrix(q_wxyz, scalar_first=True), R, atol=1e-12)
    assert np.allclose(quaternion_to_matrix(q_xyzw, scalar_first=False), R, atol=1e-12)
    assert np.allclose(quaternion_to_matrix(3.0 * q_xyzw, scalar_first=False), R, atol=1e-12)  # normalised
    assert np.isnan(quaternion_to_matrix(np.zeros(4), scalar_first=True)).all()
    # an OpenGL camera looking along -z equals an OpenCV camera looking along +z flipped
    gl = np.eye(4)
    cv = convert.opengl_to_opencv(gl)
    assert np.allclose(cv[:3, 2], [0, 0, -1]) and np.allclose(cv[:3, 1], [0, -1, 0])
    assert np.allclose(convert.opencv_to_opengl(cv), gl)
    # ARKit gravity (-y) becomes -z
    assert np.allclose(ZUP_FROM_YUP[:3, :3] @ [0, -1, 0], [0, 0, -1])
    # similarity: rotation stays orthonormal, translation scaled
    T = scale_matrix(2.5)
    T[:3, :3] = T[:3, :3] @ R[0]
    P = np.eye(4)
    P[:3, :3] = R[1]
    P[:3, 3] = [1, 2, 3]
    out = apply_world_from_input(T, P[None])[0]
    assert np.allclose(out[:3, :3], R[0] @ R[1]) and np.allclose(out[:3, 3], 2.5 * R[0] @ [1, 2, 3])
    S = convert.umeyama_similarity(rng.normal(size=(10, 3)), np.zeros((10, 3)))
    assert np.isfinite(S).all()


def test_clean_pose_track_duplicates_jumps_relocalisation_gaps():
    poses = orbit_poses(40, radius=0.3)
    ts = np.arange(40) / 30.0
    ts = np.delete(ts, [20, 21])  # two dropped frames
    poses = poses[:38]
    poses[5] = poses[4]  # frozen tracking: exact duplicate
    ts_dup = ts.copy()
    ts_dup[8] = ts_dup[7]  # duplicated timestamp
    poses[12] = poses[12].copy()
    poses[12][:3, 3] += [5.0, 0, 0]  # a spike
    poses[15][0, 0] = np.nan  # tracking lost
    result = clean_pose_track(poses, ts_dup)
    assert result.dropped["duplicate_pose"] == [5]
    assert result.dropped["duplicate_timestamp"] == [8]
    assert result.dropped["pose_jump"] == [12]
    assert result.dropped["invalid_pose"] == [15]
    assert result.gaps_frames == 3  # the two dropped frames, and frame 8 whose timestamp the duplicate took
    assert result.keep.sum() == 38 - 4
    assert any("jumps implausibly" in m for m in result.messages)
    # a track that jumps and goes on from the new place: kept, with a message
    shifted = orbit_poses(40, radius=0.3)
    shifted[20:, :3, 3] += [4.0, 0, 0]
    result = clean_pose_track(shifted, np.arange(40) / 30.0)
    assert result.keep.all() and result.relocalised_at == [20]
    assert any("relocalised" in m for m in result.messages)
    # the jump test can be switched off (photo collections)
    far = orbit_poses(5, radius=10.0)
    assert clean_pose_track(far, None, max_jump_m=None).keep.all()
    assert not clean_pose_track(far, None).keep.all()


def test_undistortion_maps_identity_for_tiny_distortion():
    K = intrinsics(W, H)
    assert convert.undistortion_maps(K, Distortion("opencv", (1e-9, 0.0, 0.0, 0.0)), (W, H)) is None
    maps = convert.undistortion_maps(K, Distortion("opencv", (-0.2, 0.05, 0.0, 0.0)), (W, H))
    assert maps is not None and maps[0].shape == (H, W)


# ---------------------------------------------------------------------------------------------
# round trips: each format against the originals and the ScanNet-layout reader


def test_transforms_json_roundtrip(tmp_path, reference):
    root = write_transforms(tmp_path / "ns", order=list(range(N))[::-1])  # listed out of order
    seq = open_transforms_sequence(root, estimate_up=False)
    assert seq.format == "transforms.json" and seq.metric_scale == "metric" and not seq.warnings
    assert seq.still_photos  # a small set of frames without timestamps: still photos (every one a keyframe)
    assert seq.frame_names == [f"frame_{i:03d}" for i in range(N)]
    assert np.allclose(seq.poses, scene()[0], atol=POSE_TOL)
    assert_same_frames(seq, reference)
    assert detect_layout(root).name == "transforms.json" and detect_layout(root / "transforms.json").name == "transforms.json"
    assert len(quiet(open_sequence, root / "transforms.json")) == N


def test_transforms_json_arbitrary_world_scale_and_up(tmp_path):
    """A tilted, scaled, shifted world (as colmap2nerf writes): scale= restores metres and the
    up estimate brings z up; the result equals the originals up to a turn about z."""
    from scipy.spatial.transform import Rotation

    T = scale_matrix(0.37)
    T[:3, :3] = 0.37 * Rotation.from_euler("xyz", [25, -40, 70], degrees=True).as_matrix()
    T[:3, 3] = [3.0, -1.0, 0.5]
    root = write_transforms(tmp_path / "ns", file_from_engine=T, depth=False)
    with pytest.warns(InputWarning, match="does not record its unit"):
        raw = open_transforms_sequence(root, estimate_up=False)
    assert raw.metric_scale == ""
    seq = quiet(open_transforms_sequence, root, scale=1 / 0.37)
    assert seq.metric_scale == "user" and seq.up_info["applied"] is True
    poses = scene()[0]
    # upright again: every camera's x axis horizontal, and the poses equal up to a yaw + shift
    assert np.abs(seq.poses[:, 2, 0]).max() < 1e-6
    rel_in = np.einsum("ij,njk->nik", invert_rigid(poses[0]), poses)
    rel_out = np.einsum("ij,njk->nik", invert_rigid(seq.poses[0]), seq.poses)
    assert np.allclose(rel_in, rel_out, atol=1e-7)


def test_colmap_roundtrip_text_and_binary(tmp_path, reference):
    for binary in (True, False):
        root = write_colmap(tmp_path / f"colmap_{binary}", binary=binary)
        seq = quiet(open_colmap_sequence, root, estimate_up=False, scale=1.0)
        assert seq.format == "colmap" and seq.metric_scale == "user" and seq.still_photos
        assert seq.frame_names == [f"{i:04d}" for i in range(N)]
        assert seq.report["points3D"] == N * 60
        assert not seq.has_depth
        for a, b in zip(seq, reference):
            assert np.allclose(a.pose, b.pose, atol=POSE_TOL)
            assert np.allclose(a.K_color, b.K_color)
            assert np.array_equal(a.color, b.color)
        assert detect_layout(root).name == "colmap" and detect_layout(root / "sparse" / "0").name == "colmap"


def test_photo_set_size():
    """COLMAP models and transforms.json files of up to PHOTO_SET_MAX_FRAMES frames are still photos;
    larger ones are most likely a video's frames."""
    from planarrecon_blender.core.io.convert import PHOTO_SET_MAX_FRAMES, is_photo_set

    assert is_photo_set(35) and is_photo_set(PHOTO_SET_MAX_FRAMES)
    assert not is_photo_set(PHOTO_SET_MAX_FRAMES + 1) and not is_photo_set(0)


def test_colmap_scale_warning_user_scale_and_depth_scale(tmp_path, reference):
    s = 0.25  # model units per metre
    T = scale_matrix(s)
    root = write_colmap(tmp_path / "c", binary=True, model_from_engine=T)
    with pytest.warns(InputWarning, match="no metric scale"):
        seq = open_colmap_sequence(root, estimate_up=False, estimate_scale=False)
    assert seq.metric_scale == "" and any("no metric scale" in w for w in seq.warnings)
    assert np.allclose(seq.poses[:, :3, 3], s * scene()[0][:, :3, 3])
    # by default the scale comes from the cameras' height above the floor: 1.4 m in this scene,
    # 1.5 m assumed, so 7 % too large; with the true height, the true scale
    with pytest.warns(InputWarning, match=r"no metric scale in the capture: estimated [0-9.]+ m per unit"):
        seq = open_colmap_sequence(root, estimate_up=False)
    assert seq.metric_scale == "estimated"
    assert seq.report["scale_m_per_unit"] * s == pytest.approx(1.5 / 1.4, rel=0.02)
    seq = quiet(open_colmap_sequence, root, estimate_up=False, camera_height_m=1.4)
    assert seq.report["scale_m_per_unit"] * s == pytest.approx(1.0, rel=0.02)
    assert np.allclose(seq.poses[:, :3, 3], scene()[0][:, :3, 3], atol=0.05)
    seq = quiet(open_colmap_sequence, root, estimate_up=False, scale=1 / s)
    assert np.allclose(seq.poses, scene()[0], atol=POSE_TOL)
    # sensor depth beside the photos gives the scale
    root = write_colmap(tmp_path / "d", binary=False, model_from_engine=T, depth_folder=True)
    with warnings.catch_warnings():
        warnings.simplefilter("error", InputWarning)
        seq = open_colmap_sequence(root, estimate_up=False)
    assert seq.metric_scale == "depth" and seq.has_depth
    assert abs(seq.report["scale_from_depth"] * s - 1.0) < 2e-3
    assert np.allclose(seq.poses, scene()[0], atol=5e-3)
    f0, r0 = seq.frame(3), reference.frame(3)
    assert np.array_equal(f0.depth_m, r0.depth_m) and np.allclose(f0.K_depth, r0.K_depth)


def test_colmap_up_refined_by_points(tmp_path):
    """Cameras all leaning 6 degrees about the world's x axis (a device whose level is off): the
    camera-only up leans with them; the points3D normals (floor, ceiling, walls) bring it back."""
    from scipy.spatial.transform import Rotation

    lean = np.eye(4)
    lean[:3, :3] = Rotation.from_euler("x", 6, degrees=True).as_matrix()
    poses = scene()[0].copy()
    poses[:, :3, :3] = np.einsum("ij,njk->nik", lean[:3, :3], poses[:, :3, :3])
    tilt = np.eye(4)
    tilt[:3, :3] = Rotation.from_euler("x", 30, degrees=True).as_matrix()
    root = write_colmap(tmp_path / "c", binary=True, model_from_engine=tilt, poses=poses, points_per_frame=200)
    seq = quiet(open_colmap_sequence, root, scale=1.0)
    true_up_model = tilt[:3, :3] @ [0, 0, 1]
    cam_only = np.asarray(seq.up_info["up_from_cameras"])
    assert 4.0 < angle_between_deg(cam_only, true_up_model) < 8.0
    assert seq.up_info["planes"]["refined"] is True
    up_engine = seq.world_from_input[:3, :3] @ true_up_model
    assert angle_between_deg(up_engine, [0, 0, 1]) < 1.0
    assert seq.up_info["applied"] is True and seq.up_info["angle_to_z_deg"] > 20  # the model's z was 30 deg off


def test_room_frame_turn_and_origin():
    """Walls along x / y, the first camera looking nearest +y, the floor below it at the origin."""
    from scipy.spatial.transform import Rotation

    from planarrecon_blender.core.io.room_frame import room_frame

    pose = np.eye(4)
    a = np.radians(100.0)                                 # the camera looks at azimuth 100 deg, level
    z_axis = np.array([np.cos(a), np.sin(a), 0.0])
    x_axis = np.array([np.sin(a), -np.cos(a), 0.0])
    pose[:3, :3] = np.stack([x_axis, np.cross(z_axis, x_axis), z_axis], 1)
    pose[:3, 3] = [2.0, 3.0, 1.4]
    rng = np.random.default_rng(0)
    points = np.concatenate([rng.uniform([-3, -3, -0.2], [5, 6, -0.2], (500, 3)),   # the floor at z = -0.2
                             rng.uniform([-3, -3, -0.2], [5, 6, 2.4], (500, 3))])
    T, info = room_frame(points, pose, wall_yaw_deg=30.0)
    assert np.allclose(T[:3, :3], Rotation.from_euler("z", -30, degrees=True).as_matrix())
    moved = T @ pose
    assert np.allclose(moved[:3, 3], [0.0, 0.0, 1.6], atol=1e-9) and info["walls_aligned"]
    assert np.degrees(np.arctan2(moved[1, 2], moved[0, 2])) == pytest.approx(70.0)  # nearest +y of 70 / 160 / ...
    wall = T[:3, :3] @ [np.cos(np.radians(30)), np.sin(np.radians(30)), 0.0]
    assert np.allclose(wall, [1.0, 0.0, 0.0])
    T, info = room_frame(None, pose, wall_yaw_deg=None)   # no lines, no points: the camera alone
    moved = T @ pose
    assert np.allclose(moved[:3, 2], [0.0, 1.0, 0.0]) and np.allclose(moved[:3, 3], [0.0, 0.0, 1.4])
    assert info["floor_z_m"] is None and not info["walls_aligned"]


def test_colmap_world_goes_into_the_room_frame(tmp_path):
    """With the up estimate on, a COLMAP world (tilted, turned, shifted, scaled) comes out upright, turned
    about z and shifted only: relative poses unchanged, the floor (z = 0 in the scene) at z = 0."""
    from scipy.spatial.transform import Rotation

    T = scale_matrix(0.5)
    T[:3, :3] = 0.5 * Rotation.from_euler("xyz", [25, -10, 70], degrees=True).as_matrix()
    T[:3, 3] = [3.0, -1.0, 0.5]
    root = write_colmap(tmp_path / "c", binary=True, model_from_engine=T, points_per_frame=200)
    seq = quiet(open_colmap_sequence, root, scale=2.0)
    info = seq.report["room_frame"]
    poses = scene()[0]
    rel_in = np.einsum("ij,njk->nik", invert_rigid(poses[0]), poses)
    rel_out = np.einsum("ij,njk->nik", invert_rigid(seq.poses[0]), seq.poses)
    assert np.allclose(rel_in, rel_out, atol=1e-6)
    M = seq.poses[0] @ invert_rigid(poses[0])            # scene world -> room frame: a turn about z + shift
    assert np.allclose(M[:3, 2], [0, 0, 1], atol=1e-3) and abs(M[2, 3]) < 0.03 and info["floor_z_m"] is not None
    assert np.allclose(seq.poses[0][:2, 3], 0.0, atol=1e-9)
    turn = np.degrees(np.arctan2(M[1, 0], M[0, 0]))
    if info["walls_aligned"]:                             # the scene's walls run along its x / y axes
        assert min(turn % 90, 90 - turn % 90) < 1.0, turn
    else:
        assert np.allclose(seq.poses[0][:2, 2] / np.linalg.norm(seq.poses[0][:2, 2]), [0, 1], atol=1e-6)
    plain = quiet(open_colmap_sequence, root, scale=2.0, estimate_up=False)
    assert "room_frame" not in plain.report                # --no-upright keeps the model's world
    from planarrecon_blender.core.commands.reconstruct import room_frame_line

    line = room_frame_line(info)
    assert line.startswith("room frame: ") and "--no-upright" in line and f"{info['turn_deg']:.1f} deg" in line


def test_colmap_distortion_undistorted(tmp_path):
    """OPENCV and OPENCV_FISHEYE cameras: the reader's undistorted image matches the pinhole render."""
    poses, K, colors, depths = scene()
    colors = [cv2.GaussianBlur(c, (0, 0), 2.0) for c in colors]  # smooth: resampling errors stay small
    for model, coeffs in (("OPENCV", (-0.25, 0.06, 0.001, -0.002)), ("OPENCV_FISHEYE", (0.05, -0.02, 0.01, -0.004))):
        dist = Distortion("fisheye" if model == "OPENCV_FISHEYE" else "opencv", coeffs)
        distorted = [distort(c, K, dist) for c in colors]
        root = write_colmap(tmp_path / model, binary=True, camera_model=model, extra_params=coeffs)
        for i in range(N):
            (root / "images" / f"{i:04d}.png").write_bytes(png(distorted[i]))
        seq = quiet(open_colmap_sequence, root, estimate_up=False, scale=1.0)
        for i in (0, 5):
            got = seq.frame(i).color.astype(int)
            inner = (slice(8, H - 8), slice(10, W - 10))
            err = np.abs(got[inner] - colors[i][inner].astype(int)).mean()
            err_raw = np.abs(distorted[i][inner].astype(int) - colors[i][inner].astype(int)).mean()
            assert err < 1.5 and err < 0.3 * err_raw, (model, err, err_raw)


def distort(image: np.ndarray, K: np.ndarray, dist: Distortion) -> np.ndarray:
    """The image a lens with ``dist`` would record of the pinhole ``image`` (same K)."""
    uu, vv = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    pts = np.stack([uu.ravel(), vv.ravel()], axis=1).reshape(-1, 1, 2)
    D = np.asarray(dist.coeffs, dtype=np.float64)
    K = K.copy()
    K[:2, 2] -= 0.5  # OpenCV puts pixel centres at integers; the engine (as COLMAP) at +0.5
    if dist.model == "fisheye":
        und = cv2.fisheye.undistortPoints(pts, K, D.reshape(4, 1), P=K)
    else:
        und = cv2.undistortPoints(pts, K, D, P=K)
    und = und.reshape(H, W, 2).astype(np.float32)
    return cv2.remap(image, und[..., 0], und[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def test_transforms_json_distortion_and_resized_frames(tmp_path):
    poses, K, colors, depths = scene()
    dist = Distortion("opencv", (-0.2, 0.05, 0.0, 0.0))
    smooth = [cv2.GaussianBlur(c, (0, 0), 2.0) for c in colors]
    distorted = [distort(c, K, dist) for c in smooth]
    root = write_transforms(tmp_path / "d", colors=distorted, depth=False,
                            distortion={"k1": -0.2, "k2": 0.05, "p1": 0.0, "p2": 0.0})
    seq = quiet(open_transforms_sequence, root, estimate_up=False)
    inner = (slice(8, H - 8), slice(10, W - 10))
    err = np.abs(seq.frame(2).color[inner].astype(int) - smooth[2][inner].astype(int)).mean()
    err_raw = np.abs(distorted[2][inner].astype(int) - smooth[2][inner].astype(int)).mean()
    assert err < 1.5 and err < 0.3 * err_raw, (err, err_raw)
    # one frame stored at twice the size with its own K: resized back, K scaled
    root = write_transforms(tmp_path / "r", depth=False, per_frame_sizes={4: (2 * W, 2 * H)})
    seq = quiet(open_transforms_sequence, root, estimate_up=False)
    assert seq.color_size == (W, H)
    f4 = seq.frame(4)
    assert f4.color.shape == (H, W, 3) and np.allclose(f4.K_color, K, atol=1e-9)
    assert np.abs(f4.color.astype(int) - colors[4].astype(int)).mean() < 6
    assert seq.report["resized_frames"] == 1
    # a portrait frame among landscape ones is refused, naming the problem
    root = write_transforms(tmp_path / "p", depth=False, per_frame_sizes={6: (H, W)})
    seq = quiet(open_transforms_sequence, root, estimate_up=False)
    with pytest.raises(InputError, match="portrait and landscape"):
        seq.frame(6)


def test_stray_roundtrip(tmp_path, reference):
    root = write_stray(tmp_path / "stray")
    seq = open_stray_sequence(root)
    assert seq.format == "stray" and seq.metric_scale == "metric" and not seq.still_photos  # a video
    assert seq.frame_names == [f"{i:06d}" for i in range(N)]
    assert np.allclose(seq.world_from_input, ZUP_FROM_YUP)
    f3, r3 = seq.frame(3), reference.frame(3)
    assert np.all(f3.depth_m[:4] == 0)  # low-confidence rows filtered
    assert np.array_equal(f3.depth_m[4:], r3.depth_m[4:])
    unfiltered = open_stray_sequence(root, min_confidence=0)
    assert_same_frames(unfiltered, reference, color_tol=16.0)
    assert detect_layout(root).name == "stray"
    # frames out of order are read by seeking; the cache stays small
    assert np.array_equal(seq.frame(7).color, seq.frame(7).color)
    seq.frame(1)
    assert len(seq.video._cache) <= 4


def test_stray_duplicates_gaps_and_jumps(tmp_path):
    poses = scene()[0].copy()
    poses[6] = poses[6].copy()
    poses[6][:3, 3] += [3.0, 0.0, 0.0]  # a pose spike
    ts = np.arange(N) / 30.0
    ts[7:] += 2 / 30.0  # two frames missing before frame 7
    p2 = YUP_FROM_ZUP @ poses[2]
    dup = ", ".join([f(ts[2]), "2", *map(f, p2[:3, 3]), *map(f, matrix_to_quaternion(p2[:3, :3], scalar_first=False))])
    root = write_stray(tmp_path / "s", poses=poses, timestamps=ts, extra_rows=[dup])
    with pytest.warns(InputWarning):
        seq = open_stray_sequence(root)
    assert seq.skipped["pose_jump"] == ["000006"]
    assert seq.skipped["duplicate_row"] == ["000002"]
    assert seq.report["pose_jumps_skipped"] == 1 and seq.report["missing_frames_estimate"] == 2
    assert len(seq) == N - 1 and "000006" not in seq.frame_names
    assert np.allclose(seq.frame(6).pose, scene()[0][7], atol=POSE_TOL)  # frame 6 is now video frame 7


def test_record3d_r3d_and_exr_export(tmp_path, reference):
    _, K, colors, depths = scene()
    half_ref = [cv2.resize(d, (W // 2, H // 2), interpolation=cv2.INTER_NEAREST) for d in depths]
    target = write_record3d(tmp_path / "cap.r3d")
    seq = open_record3d_sequence(target, min_confidence=0)
    assert seq.format == "record3d" and len(seq) == N and seq.report["layout"] == "r3d"
    assert np.allclose(seq.poses, scene()[0], atol=POSE_TOL)
    for i in (0, 4, 9):
        fr = seq.frame(i)
        assert np.allclose(fr.K_color, K)
        assert np.allclose(fr.K_depth, convert.scale_intrinsics(K, (W, H), (W // 2, H // 2)))
        assert np.array_equal(fr.depth_m, half_ref[i])  # float32 metres, NaN -> 0
        assert np.abs(fr.color.astype(int) - colors[i].astype(int)).mean() < 3.0  # JPEG q100
    assert np.all(open_record3d_sequence(target).frame(2).depth_m[0] == 0)  # confidence 0 row filtered
    assert detect_layout(target).name == "record3d"
    # the unzipped .r3d folder
    unzipped = tmp_path / "unzipped"
    with zipfile.ZipFile(target) as z:
        z.extractall(unzipped)
    assert detect_layout(unzipped).name == "record3d"
    assert np.array_equal(open_record3d_sequence(unzipped, min_confidence=0).frame(4).depth_m, seq.frame(4).depth_m)
    # the EXR + JPG export folder
    folder = write_record3d(tmp_path / "EXR_RGBD", layout="exr")
    seq = open_record3d_sequence(folder)
    assert seq.report["layout"] == "exr" and detect_layout(folder).name == "record3d"
    assert np.allclose(seq.poses, scene()[0], atol=POSE_TOL)
    assert np.array_equal(seq.frame(5).depth_m, half_ref[5])


def test_record3d_compressed_depth(tmp_path, monkeypatch):
    target = write_record3d(tmp_path / "raw.r3d")
    monkeypatch.setattr(record3d, "_lzfse", None)  # no decoder: uncompressed blocks still read
    assert open_record3d_sequence(target).frame(1).depth_m.shape == (H // 2, W // 2)
    monkeypatch.undo()
    if record3d._lzfse is None:
        pytest.skip("the lzfse package is not installed")
    target = write_record3d(tmp_path / "lzfse.r3d", compress=True)
    seq = open_record3d_sequence(target, min_confidence=0)
    half = cv2.resize(scene()[3][3], (W // 2, H // 2), interpolation=cv2.INTER_NEAREST)
    assert np.array_equal(seq.frame(3).depth_m, half)
    monkeypatch.setattr(record3d, "_lzfse", None)
    with pytest.raises(InputError, match="pip install lzfse") as info:
        open_record3d_sequence(target).frame(0)
    assert info.value.path == target.resolve() / "rgbd" / "0.depth"


def test_polycam_roundtrip_prefers_corrected(tmp_path, reference):
    root = write_polycam(tmp_path / "poly")
    seq = open_polycam_sequence(root)
    assert seq.format == "polycam" and seq.report["corrected"] is True
    assert np.allclose(seq.poses, scene()[0], atol=POSE_TOL)
    K = scene()[1]
    for i in (0, 9):
        fr = seq.frame(i)
        assert np.array_equal(fr.color, reference.frame(i).color)
        assert fr.depth_m.shape == (H // 2, W // 2)
        assert np.allclose(fr.K_depth, convert.scale_intrinsics(K, (W, H), (W // 2, H // 2)))
    raw = open_polycam_sequence(root, use_corrected=False)
    assert np.allclose(raw.poses[:, :3, 3] - seq.poses[:, :3, 3], ZUP_FROM_YUP[:3, :3] @ np.full(3, 0.05))
    assert open_polycam_sequence(root / "keyframes").frame_names == seq.frame_names
    assert detect_layout(root).name == "polycam"


def test_scanner3d_roundtrip(tmp_path, reference):
    root = write_scanner3d(tmp_path / "s3d")
    seq = open_scanner3d_sequence(root, min_confidence=0)
    assert seq.format == "3d_scanner_app" and seq.frame_names == [f"{i:05d}" for i in range(N)]
    assert_same_frames(seq, reference)
    assert detect_layout(root).name == "3d_scanner_app"


def test_ios_logger_roundtrip(tmp_path, reference):
    root = write_ios_logger(tmp_path / "ios")
    seq = open_ios_logger_sequence(root)
    assert seq.format == "ios_logger" and not seq.has_depth and seq.report["unsynced_frames"] == 0
    assert np.allclose(seq.poses, scene()[0], atol=POSE_TOL)  # the nearest pose, not the shifted one
    for a, b in zip(seq, reference):
        assert np.allclose(a.K_color, b.K_color)
    colors = scene()[2]
    errs = [np.abs(seq.frame(4).color.astype(int) - c.astype(int)).mean() for c in colors]
    assert int(np.argmin(errs)) == 4 and errs[4] < 16
    assert detect_layout(root).name == "ios_logger"
    # frames without a pose close in time are skipped and counted
    lines = (root / "Frames.txt").read_text().splitlines()
    lines[3] = "9.0" + lines[3][lines[3].index(","):]
    (root / "Frames.txt").write_text("\n".join(lines) + "\n")
    seq = quiet(open_ios_logger_sequence, root)
    assert seq.skipped["no_pose_in_time"] == ["00003"] and len(seq) == N - 1


def test_same_frames_as_reference_layout(tmp_path, reference):
    """Frames identical to the ScanNet-layout reading (same poses, K, depth; colour exact for the
    lossless formats): the same frames give the same planes in any backend."""
    assert_same_frames(open_transforms_sequence(write_transforms(tmp_path / "t"), estimate_up=False), reference)
    assert_same_frames(open_scanner3d_sequence(write_scanner3d(tmp_path / "s"), min_confidence=0), reference)
    assert_same_frames(open_stray_sequence(write_stray(tmp_path / "y"), min_confidence=0), reference, color_tol=16.0)


def test_same_planes_as_reference_layout(tmp_path, reference):
    """core.pipeline's Reconstructor (depth backend) gives the same planes from the capture formats
    as from the ScanNet layout. 8 cm voxels keep it fast; the frames are the same either way."""
    try:
        from planarrecon_blender.core.config import ReconConfig
        from planarrecon_blender.core.pipeline import Reconstructor

        def planes(seq):
            # the motion keyframe rule for all: transforms.json frames count as still photos otherwise
            rec = Reconstructor(ReconConfig(geometry="depth", voxel_size_m=0.08, keyframe_mode="motion"))
            for _ in rec.run(seq):
                pass
            return rec.result.planes

        ref_planes = planes(reference)
    except ModuleNotFoundError as exc:
        if "planarrecon_blender.core" in str(exc):
            pytest.skip(f"the pipeline does not run yet ({exc})")
        raise
    assert len(ref_planes) >= 4
    captures = (
        open_transforms_sequence(write_transforms(tmp_path / "t"), estimate_up=False),
        open_stray_sequence(write_stray(tmp_path / "y"), min_confidence=0),
    )
    for seq in captures:
        got = planes(seq)
        assert len(got) == len(ref_planes), seq.format
        for a, b in zip(got, ref_planes):
            assert np.allclose(a.normal, b.normal, atol=1e-6) and abs(a.offset - b.offset) < 1e-6, seq.format


def test_open_sequence_options_and_world_change(tmp_path):
    """open_sequence passes options to the reader; with_world_from_input re-maps the poses."""
    from scipy.spatial.transform import Rotation

    root = write_colmap(tmp_path / "c", binary=True, model_from_engine=scale_matrix(0.5))
    seq = open_sequence(root, scale=2.0, estimate_up=False)
    assert seq.format == "colmap" and np.allclose(seq.poses, scene()[0], atol=POSE_TOL)
    T = np.eye(4)
    T[:3, :3] = 3.0 * Rotation.from_euler("z", 30, degrees=True).as_matrix()
    other = seq.with_world_from_input(T)
    assert np.allclose(other.poses, apply_world_from_input(T, seq.input_poses))
    assert np.allclose(other.frame(2).pose, other.poses[2]) and np.allclose(seq.poses, scene()[0], atol=POSE_TOL)
    assert other.still_photos and seq.still_photos
    with pytest.raises(ValueError):
        seq.with_world_from_input(np.diag([1.0, 2.0, 1.0, 1.0]))


def test_frames_are_streamed(tmp_path, monkeypatch):
    """Opening reads no image; frame(i) reads one colour (and one depth) file."""
    from planarrecon_blender.core.io import transforms_json

    root = write_transforms(tmp_path / "t")
    reads: list[str] = []
    real = transforms_json.read_color_rgb
    monkeypatch.setattr(transforms_json, "read_color_rgb", lambda p: reads.append(Path(p).name) or real(p))
    seq = open_transforms_sequence(root, estimate_up=False)
    assert reads == []
    seq.frame(7)
    assert reads == ["frame_007.png"]


def test_long_video_memory_bounded(tmp_path):
    """A 300-frame capture is iterated with one decoder and a few cached frames: peak memory stays
    far below the size of all frames."""
    import tracemalloc

    n, w, h = 300, 160, 120
    root = tmp_path / "long"
    root.mkdir()
    rng = np.random.default_rng(0)
    base = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
    write_video(root / "rgb.mp4", [np.roll(base, k, axis=1) for k in range(n)])
    rows = ["timestamp, frame, x, y, z, qx, qy, qz, qw"]
    for k in range(n):
        rows.append(f"{k / 30.0}, {k}, {0.01 * k}, 0, 0, 0, 0, 0, 1")
    (root / "odometry.csv").write_text("\n".join(rows) + "\n")
    (root / "camera_matrix.csv").write_text("100,0,80\n0,100,60\n0,0,1\n")
    seq = open_stray_sequence(root)
    assert len(seq) == n and not seq.has_depth
    tracemalloc.start()
    for k, fr in enumerate(seq):
        assert fr.color.shape == (h, w, 3)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert k == n - 1
    assert peak < 0.2 * n * w * h * 3, peak
    assert len(seq.video._cache) <= 4


# ---------------------------------------------------------------------------------------------
# errors name the file


def expect_error(path: Path, fn, *args, match: str | None = None, **kwargs) -> InputError:
    with pytest.raises(InputError) as info:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", InputWarning)
            seq = fn(*args, **kwargs)
            for _ in seq:
                pass
    err = info.value
    assert err.path is not None and Path(err.path).resolve() == Path(path).resolve(), (err.path, path, str(err))
    if match:
        assert match in str(err), str(err)
    return err


def test_errors_transforms_json(tmp_path):
    root = write_transforms(tmp_path / "a", depth=False)
    (root / "images" / "frame_003.png").unlink()
    expect_error(root / "images" / "frame_003.png", open_transforms_sequence, root, match="not found")
    root = write_transforms(tmp_path / "b", depth=False)
    (root / "transforms.json").write_text('{"frames": [ {"file_path": ')
    expect_error(root / "transforms.json", open_transforms_sequence, root, match="malformed JSON")
    root = write_transforms(tmp_path / "c", depth=False)
    meta = json.loads((root / "transforms.json").read_text())
    meta["frames"][2]["transform_matrix"][0][0] = 3.0
    (root / "transforms.json").write_text(json.dumps(meta))
    expect_error(root / "transforms.json", open_transforms_sequence, root, match="not a rigid")
    root = write_transforms(tmp_path / "d", depth=True)
    meta = json.loads((root / "transforms.json").read_text())
    del meta["frames"][5]["depth_file_path"]
    (root / "transforms.json").write_text(json.dumps(meta))
    expect_error(root / "transforms.json", open_transforms_sequence, root, match="depth_file_path")
    root = write_transforms(tmp_path / "e", depth=False)
    p = root / "images" / "frame_001.png"
    p.write_bytes(p.read_bytes()[:-30])
    expect_error(p, open_transforms_sequence, root, match="truncated PNG")
    meta = json.loads((root / "transforms.json").read_text())
    meta["camera_model"] = "EQUIRECTANGULAR"
    (root / "transforms.json").write_text(json.dumps(meta))
    expect_error(root / "transforms.json", open_transforms_sequence, root, match="not supported")


def test_errors_colmap(tmp_path):
    root = write_colmap(tmp_path / "a", binary=True)
    data = (root / "sparse/0/images.bin").read_bytes()
    (root / "sparse/0/images.bin").write_bytes(data[:-7])
    expect_error(root / "sparse/0/images.bin", open_colmap_sequence, root, match="truncated")
    root = write_colmap(tmp_path / "b", binary=False)
    (root / "images" / "0004.png").unlink()
    expect_error(root / "images" / "0004.png", open_colmap_sequence, root, match="missing")
    root = write_colmap(tmp_path / "c", binary=False)
    (root / "sparse/0/cameras.txt").write_text("1 FOV 80 60 50 50 40 30 0.1\n")
    expect_error(root / "sparse/0/cameras.txt", open_colmap_sequence, root, match="not supported")
    (root / "sparse/0/cameras.txt").write_text("1 PINHOLE 80 60 50 50 40\n")
    expect_error(root / "sparse/0/cameras.txt", open_colmap_sequence, root, match="4 parameters")
    root = write_colmap(tmp_path / "d", binary=False)
    text = (root / "sparse/0/images.txt").read_text().replace(" 1 0003.png", " 7 0003.png")
    (root / "sparse/0/images.txt").write_text(text)
    expect_error(root / "sparse/0/images.txt", open_colmap_sequence, root, match="camera 7")
    empty = tmp_path / "empty"
    empty.mkdir()
    expect_error(empty, open_colmap_sequence, empty, match="no COLMAP model")


def test_errors_stray(tmp_path):
    root = write_stray(tmp_path / "a")
    (root / "depth" / "000004.png").unlink()
    expect_error(root / "depth" / "000004.png", open_stray_sequence, root, match="no depth map")
    root = write_stray(tmp_path / "b")
    (root / "odometry.csv").write_text("timestamp, frame, x, y, z, qx, qy, qz, qw\n0, 0, 1, 2\n")
    expect_error(root / "odometry.csv", open_stray_sequence, root, match="line 2")
    (root / "odometry.csv").write_text("timestamp, frame, x, y\n0, 0, 1, 2\n")
    expect_error(root / "odometry.csv", open_stray_sequence, root, match="missing column")
    root = write_stray(tmp_path / "c")
    rows = (root / "odometry.csv").read_text().splitlines()
    rows.append(rows[-1].replace(f", {N - 1}, ", f", {N + 5}, ", 1).replace(rows[-1].split(",")[0], "9.0", 1))
    (root / "odometry.csv").write_text("\n".join(rows) + "\n")
    for i in range(N, N + 6):
        (root / "depth" / f"{i:06d}.png").write_bytes((root / "depth" / "000000.png").read_bytes())
        (root / "confidence" / f"{i:06d}.png").write_bytes((root / "confidence" / "000000.png").read_bytes())
    expect_error(root / "rgb.mp4", open_stray_sequence, root, match="mismatched counts")
    root = write_stray(tmp_path / "d")
    (root / "rgb.mp4").write_bytes((root / "rgb.mp4").read_bytes()[:300])
    expect_error(root / "rgb.mp4", open_stray_sequence, root)
    (root / "camera_matrix.csv").unlink()
    expect_error(root / "camera_matrix.csv", open_stray_sequence, root, match="missing")


def test_errors_record3d(tmp_path):
    target = write_record3d(tmp_path / "a.r3d")
    target.write_bytes(target.read_bytes()[:200])
    expect_error(target, open_record3d_sequence, target, match="zip")
    target = write_record3d(tmp_path / "b.r3d")
    with zipfile.ZipFile(target) as z:
        entries = {n: z.read(n) for n in z.namelist()}
    entries["metadata"] = b'{"w": 80, "h": 60, "K": [1, 2'
    with zipfile.ZipFile(target, "w") as z:
        for name, data in entries.items():
            z.writestr(name, data)
    expect_error(target / "metadata", open_record3d_sequence, target, match="malformed JSON")
    target = write_record3d(tmp_path / "c.r3d")
    with zipfile.ZipFile(target) as z:
        entries = {n: z.read(n) for n in z.namelist() if n != "rgbd/7.jpg"}
    with zipfile.ZipFile(target, "w") as z:
        for name, data in entries.items():
            z.writestr(name, data)
    expect_error(target / "rgbd/7.jpg", open_record3d_sequence, target, match="mismatched counts")
    target = write_record3d(tmp_path / "d.r3d")
    with zipfile.ZipFile(target) as z:
        entries = {n: z.read(n) for n in z.namelist()}
    entries["rgbd/3.depth"] = entries["rgbd/3.depth"][:-100]
    with zipfile.ZipFile(target, "w") as z:
        for name, data in entries.items():
            z.writestr(name, data)
    expect_error(target / "rgbd/3.depth", open_record3d_sequence, target)


def test_errors_polycam_scanner3d_ios_logger(tmp_path):
    root = write_polycam(tmp_path / "p")
    (root / "keyframes/corrected_cameras/1066666.json").write_text('{"fx": 1}')
    expect_error(root / "keyframes/corrected_cameras/1066666.json", open_polycam_sequence, root, match="missing number")
    (root / "keyframes/corrected_cameras/1066666.json").unlink()
    expect_error(root / "keyframes/corrected_images/1066666.png", open_polycam_sequence, root, match="no camera file")
    root = write_scanner3d(tmp_path / "s")
    meta = json.loads((root / "frame_00004.json").read_text())
    meta["cameraPoseARFrame"][0] = 2.0
    (root / "frame_00004.json").write_text(json.dumps(meta))
    expect_error(root / "frame_00004.json", open_scanner3d_sequence, root, match="not a rigid")
    (root / "frame_00004.json").write_text("[1, 2, 3]")
    expect_error(root / "frame_00004.json", open_scanner3d_sequence, root, match="JSON object")
    root = write_ios_logger(tmp_path / "i")
    (root / "ARposes.txt").write_text("1.0,2.0,3.0\n")
    expect_error(root / "ARposes.txt", open_ios_logger_sequence, root, match="expected 8")
    root = write_ios_logger(tmp_path / "j")
    lines = (root / "Frames.txt").read_text().splitlines()
    extra = [line.replace(line.split(",")[0], str(float(line.split(",")[0]) + 1.0), 1) for line in lines]
    (root / "Frames.txt").write_text("\n".join(lines + extra) + "\n")
    expect_error(root / "Frames.m4v", open_ios_logger_sequence, root, match="mismatched counts")


# ---------------------------------------------------------------------------------------------
# fuzzing: corrupted, truncated and random files give InputError and nothing else


SMALL: dict[str, Path] = {}


@pytest.fixture(scope="module")
def fuzz_root(tmp_path_factory) -> Path:
    SMALL.clear()
    return tmp_path_factory.mktemp("fuzz_captures")


def small_capture(kind: str, root: Path) -> Path:
    """A small valid capture of each format, written once per test module run (copied per example)."""
    if kind not in SMALL:
        base = root / kind
        base.mkdir()
        writers = {
            "transforms": lambda: write_transforms(base / "c"),
            "colmap_bin": lambda: write_colmap(base / "c", binary=True, points_per_frame=10),
            "colmap_txt": lambda: write_colmap(base / "c", binary=False, points_per_frame=10),
            "stray": lambda: write_stray(base / "c"),
            "record3d": lambda: write_record3d(base / "c.r3d"),
            "polycam": lambda: write_polycam(base / "c"),
            "scanner3d": lambda: write_scanner3d(base / "c"),
            "ios_logger": lambda: write_ios_logger(base / "c"),
        }
        SMALL[kind] = writers[kind]()
    return SMALL[kind]


OPENERS = {
    "transforms": open_transforms_sequence, "colmap_bin": open_colmap_sequence, "colmap_txt": open_colmap_sequence,
    "stray": open_stray_sequence, "record3d": open_record3d_sequence, "polycam": open_polycam_sequence,
    "scanner3d": open_scanner3d_sequence, "ios_logger": open_ios_logger_sequence,
}

json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-10**6, 10**6) | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=8),
    lambda children: st.lists(children, max_size=6) | st.dictionaries(
        st.sampled_from(["w", "h", "fl_x", "fx", "K", "poses", "frames", "file_path", "transform_matrix",
                         "cameraPoseARFrame", "intrinsics", "t_00", "dw", "dh", "width", "height", "time"])
        | st.text(max_size=5), children, max_size=6),
    max_leaves=25,
)


def run_reader(kind: str, path: Path) -> None:
    """Open and read every frame; only InputError may escape."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            seq = OPENERS[kind](path)
            for fr in seq:
                assert fr.color.dtype == np.uint8 and np.isfinite(fr.pose).all()
                if fr.depth_m is not None:
                    assert fr.depth_m.dtype == np.float32 and np.isfinite(fr.depth_m).all()
        except InputError:
            pass


def mutate_copy(kind: str, root: Path, data, mode: str) -> Path:
    src = small_capture(kind, root)
    work = Path(tempfile.mkdtemp(prefix="fuzzcase_"))
    dst = work / src.name
    if src.is_dir():
        shutil.copytree(src, dst)
        files = sorted(p for p in dst.rglob("*") if p.is_file())
    else:
        shutil.copy(src, dst)
        files = [dst]
    meta = [p for p in files if p.suffix.lower() in (".json", ".txt", ".csv", ".bin", ".r3d")]
    target = data.draw(st.sampled_from(meta * 4 + files))  # metadata files more often than images
    raw = target.read_bytes()
    if target.suffix == ".r3d":
        with zipfile.ZipFile(target) as z:
            entries = {n: z.read(n) for n in z.namelist()}
        name = data.draw(st.sampled_from(sorted(entries)))
        entries[name] = mutate_bytes(entries[name], data, mode, name)
        with zipfile.ZipFile(target, "w") as z:
            for n, b in entries.items():
                z.writestr(n, b)
        if data.draw(st.booleans()):  # also damage the archive itself
            raw = target.read_bytes()
            target.write_bytes(mutate_bytes(raw, data, "truncate" if mode == "json" else mode, target.name))
    else:
        target.write_bytes(mutate_bytes(raw, data, mode, target.name))
    return dst


def mutate_bytes(raw: bytes, data, mode: str, name: str) -> bytes:
    if mode == "json" and (name.endswith(".json") or name == "metadata"):
        return json.dumps(data.draw(json_values)).encode()
    if mode == "truncate" or not raw:
        return raw[: data.draw(st.integers(0, max(0, len(raw) - 1)))]
    out = bytearray(raw)
    for _ in range(data.draw(st.integers(1, 8))):
        pos = data.draw(st.integers(0, len(out) - 1))
        out[pos] = data.draw(st.integers(0, 255))
    return bytes(out)


@pytest.mark.parametrize("kind", sorted(OPENERS))
@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(data=st.data(), mode=st.sampled_from(["truncate", "flip", "json"]))
def test_fuzz_readers_raise_only_input_error(kind, fuzz_root, data, mode):
    path = mutate_copy(kind, fuzz_root, data, mode)
    try:
        run_reader(kind, path)
    finally:
        shutil.rmtree(path.parent, ignore_errors=True)


@settings(max_examples=40, deadline=None)
@given(meta=json_values)
def test_fuzz_random_transforms_json(meta):
    work = Path(tempfile.mkdtemp(prefix="fuzzjson_"))
    try:
        (work / "transforms.json").write_text(json.dumps(meta))
        (work / "images").mkdir()
        (work / "images" / "a.png").write_bytes(png(scene()[2][0]))
        run_reader("transforms", work)
    finally:
        shutil.rmtree(work, ignore_errors=True)


def test_reconstruct_scale_options_reach_the_reader(tmp_path):
    """--scale / --camera-height / --no-scale-estimate go to readers of captures without metric
    scale; for a metric capture, or with a non-positive value, they are a clear error."""
    import argparse

    from planarrecon_blender.core.commands.reconstruct import reader_options

    def args(sequence, **kw):
        base = dict(sequence=str(sequence), no_upright=False, scale=None, camera_height=None, no_scale_estimate=False)
        base.update(kw)
        return argparse.Namespace(**base)

    s = 0.25
    root = write_colmap(tmp_path / "c", binary=True, model_from_engine=scale_matrix(s))
    options = reader_options(args(root, scale=1 / s, no_upright=True))
    assert options == {"scale": 1 / s, "estimate_up": False}
    seq = quiet(open_sequence, root, **options)
    assert seq.metric_scale == "user" and np.allclose(seq.poses, scene()[0], atol=POSE_TOL)
    seq = quiet(open_sequence, root, **reader_options(args(root, no_scale_estimate=True)))
    assert seq.metric_scale == ""
    seq = quiet(open_sequence, root, **reader_options(args(root, camera_height=1.4)))
    assert seq.metric_scale == "estimated" and seq.report["scale_m_per_unit"] * s == pytest.approx(1.0, rel=0.02)
    assert reader_options(args(root)) == {}
    with pytest.raises(InputError, match="--scale must be a positive"):
        reader_options(args(root, scale=-2.0))
    stray = write_stray(tmp_path / "stray")
    with pytest.raises(InputError, match="already metric") as err:
        reader_options(args(stray, camera_height=1.4))
    assert str(stray) in str(err.value)
