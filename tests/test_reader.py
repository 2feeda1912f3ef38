"""The ScanNet-layout reader and writer (core/io/scannet.py) and open_sequence (core/io/open.py)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from planarrecon_blender.core.errors import InputError
from planarrecon_blender.core.io import scannet
from planarrecon_blender.core.io.frames import Frame
from planarrecon_blender.core.io.open import open_sequence
from planarrecon_blender.core.io.scannet import (
    ScanNetSequence,
    natural_sort_key,
    open_scannet_sequence,
    scale_intrinsics,
    write_scannet_frame,
    write_scannet_intrinsics,
)

W, H = 32, 24
DW, DH = 16, 12
K_COLOR = np.array([[30.0, 0.0, 15.5], [0.0, 31.0, 11.5], [0.0, 0.0, 1.0]])


def upright_pose(yaw_deg: float, position=(0.0, 0.0, 1.5)) -> np.ndarray:
    """OpenCV camera in a z-up world looking horizontally along yaw (x right, y down, z forward)."""
    yaw = np.radians(yaw_deg)
    forward = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    down = np.array([0.0, 0.0, -1.0])
    pose = np.eye(4)
    pose[:3, :3] = np.stack([np.cross(down, forward), down, forward], axis=1)
    pose[:3, 3] = position
    return pose


def color_of(i: int) -> np.ndarray:
    """A smooth, frame-specific RGB image (distinct channels, so a BGR/RGB swap shows) with mild noise."""
    y, x = np.mgrid[0:H, 0:W]
    rgb = np.stack([x * 6 + 10 * i, y * 8 + 20, np.full_like(x, 250 - 15 * i)], axis=-1)
    noise = np.random.default_rng(i).integers(-3, 4, (H, W, 3))
    return np.clip(rgb + noise, 0, 255).astype(np.uint8)


def depth_of(i: int, size=(DW, DH)) -> np.ndarray:
    rng = np.random.default_rng(1000 + i)
    depth = rng.uniform(0.5, 4.0, (size[1], size[0])).astype(np.float32)
    depth[0, 0] = 0.0  # invalid
    return depth


def make_scene(root: Path, n: int = 12, *, depth: bool = True, color_format: str = "png",
               stems=None, poses=None, K_depth=None, depth_size=(DW, DH)) -> Path:
    scene = root / "scene"
    stems = list(range(n)) if stems is None else stems
    for k, stem in enumerate(stems):
        pose = upright_pose(15.0 * k, (0.1 * k, 0.0, 1.5)) if poses is None else poses[k]
        write_scannet_frame(scene, stem, color_of(k), depth_of(k, depth_size) if depth else None, pose,
                            color_format=color_format)
    write_scannet_intrinsics(scene, K_COLOR, K_depth)
    return scene


@pytest.fixture
def scene(tmp_path) -> Path:
    return make_scene(tmp_path)


def expect_input_error(path: Path, fn, *args, **kwargs) -> InputError:
    """Call fn; it must raise InputError whose path and message name ``path``."""
    with pytest.raises(InputError) as info:
        fn(*args, **kwargs)
    err = info.value
    assert err.path is not None and Path(err.path) == Path(path).resolve(), (err.path, path)
    assert str(Path(path).resolve()) in str(err)
    return err


# ---------------------------------------------------------------------------------------------
# reading


def test_roundtrip_numeric_order_and_frame_contents(scene):
    seq = open_scannet_sequence(scene)
    assert isinstance(seq, ScanNetSequence)
    assert len(seq) == 12
    assert seq.name == "scene"
    assert seq.frame_names == [str(i) for i in range(12)]  # "10" after "9", not after "1"
    assert seq.skipped_invalid_pose == []
    assert seq.has_depth and seq.color_size == (W, H) and seq.depth_size == (DW, DH)
    assert np.array_equal(seq.world_from_input, np.eye(4))  # z-up input stays as it is
    assert seq.up_info["applied"] is False
    assert seq.poses.shape == (12, 4, 4) and seq.poses.dtype == np.float64

    f = seq.frame(10)
    assert isinstance(f, Frame)
    assert (f.index, f.name) == (10, "10")
    assert f.color.dtype == np.uint8 and f.color.shape == (H, W, 3)
    assert np.array_equal(f.color, color_of(10))  # RGB order kept through the PNG (cv2 is BGR)
    assert f.depth_m.dtype == np.float32 and f.depth_m.shape == (DH, DW)
    assert np.allclose(f.depth_m, np.round(depth_of(10) * 1000) / 1000, atol=1e-6)
    assert f.depth_m[0, 0] == 0.0
    assert np.allclose(f.pose, upright_pose(150.0, (1.0, 0.0, 1.5)), atol=1e-10)
    assert np.allclose(f.K_color, K_COLOR)
    assert [g.name for g in seq] == seq.frame_names
    assert [g.index for g in seq] == list(range(12))


def test_jpeg_color_and_numeric_sort_with_gaps(tmp_path):
    scene = make_scene(tmp_path, stems=[100, 9, 0, 10, 2], color_format="jpg", depth=False)
    seq = open_scannet_sequence(scene)
    assert seq.frame_names == ["0", "2", "9", "10", "100"]
    assert not seq.has_depth and seq.K_depth is None and seq.depth_size is None
    f = seq.frame(3)
    assert f.name == "10" and f.depth_m is None and f.K_depth is None
    # stem "10" was written as the 4th frame (k=3): its colour, through JPEG
    errors = [np.abs(f.color.astype(int) - color_of(k).astype(int)).mean() for k in range(5)]
    assert errors[3] < 6 and int(np.argmin(errors)) == 3
    assert sorted(["frame_10", "frame_9", "frame_100"], key=natural_sort_key) == ["frame_9", "frame_10", "frame_100"]


def test_frames_are_streamed(scene, monkeypatch):
    reads: list[str] = []
    real_color, real_depth = scannet.read_color_rgb, scannet.read_depth_uint16
    monkeypatch.setattr(scannet, "read_color_rgb", lambda p: reads.append("color/" + Path(p).name) or real_color(p))
    monkeypatch.setattr(scannet, "read_depth_uint16", lambda p: reads.append("depth/" + Path(p).name) or real_depth(p))
    seq = open_sequence(scene)
    assert reads == []  # opening reads no image
    seq.frame(7)
    assert reads == ["color/7.png", "depth/7.png"]
    reads.clear()
    frames = iter(seq)
    next(frames)
    assert reads == ["color/0.png", "depth/0.png"]


def test_depth_intrinsics_derived_given_or_equal(tmp_path):
    seq = open_scannet_sequence(make_scene(tmp_path / "a"))
    expected = scale_intrinsics(K_COLOR, (W, H), (DW, DH))
    assert np.allclose(seq.K_depth, expected)
    assert np.allclose(expected, [[15.0, 0, 7.75], [0, 15.5, 5.75], [0, 0, 1]])  # corner-origin scaling
    assert np.allclose(seq.frame(0).K_depth, expected)

    K_depth = np.array([[14.0, 0, 8.0], [0, 14.5, 6.0], [0, 0, 1]])
    seq = open_scannet_sequence(make_scene(tmp_path / "b", K_depth=K_depth))
    assert np.allclose(seq.K_depth, K_depth)

    seq = open_scannet_sequence(make_scene(tmp_path / "c", depth_size=(W, H)))
    assert np.allclose(seq.K_depth, K_COLOR)


def test_3x3_intrinsics_file_is_accepted(scene):
    (scene / "intrinsic" / "intrinsic_color.txt").write_text("30 0 15.5\n0 31 11.5\n0 0 1\n")
    assert np.allclose(open_scannet_sequence(scene).K_color, K_COLOR)


def test_invalid_poses_are_skipped_and_counted(tmp_path):
    poses = [upright_pose(15.0 * k) for k in range(12)]
    poses[3] = np.full((4, 4), -np.inf)  # how ScanNet marks lost tracking
    poses[8] = poses[8].copy()
    poses[8][1, 2] = np.nan
    seq = open_scannet_sequence(make_scene(tmp_path, poses=poses))
    assert len(seq) == 10
    assert seq.skipped_invalid_pose == [3, 8]
    assert seq.skipped_invalid_pose_names == ["3", "8"]
    assert "3" not in seq.frame_names and "8" not in seq.frame_names
    f = seq.frame(3)
    assert (f.index, f.name) == (3, "4")
    assert np.array_equal(f.color, color_of(4))
    assert seq.poses.shape == (10, 4, 4) and np.isfinite(seq.poses).all()
    with pytest.raises(IndexError):
        seq.frame(10)


def test_y_up_world_is_rotated_to_z_up_and_recorded(tmp_path):
    input_from_world = np.eye(4)
    input_from_world[:3, :3] = Rotation.from_euler("x", -90, degrees=True).as_matrix()  # z -> y (ARKit-like)
    poses = [input_from_world @ upright_pose(30.0 * k, (0.1 * k, 0, 1.5)) for k in range(12)]
    scene = make_scene(tmp_path, poses=poses, depth=False)

    seq = open_scannet_sequence(scene)
    assert seq.up_info["applied"] is True
    R = seq.world_from_input[:3, :3]
    assert np.allclose(R @ input_from_world[:3, :3] @ [0, 0, 1], [0, 0, 1], atol=1e-6)
    assert np.allclose(seq.poses, np.einsum("ij,njk->nik", seq.world_from_input, seq.input_poses))
    assert np.allclose(seq.frame(2).pose, seq.poses[2])
    assert np.abs(seq.poses[:, 2, 0]).max() < 1e-6  # camera x axes horizontal again

    raw = open_scannet_sequence(scene, estimate_up=False)
    assert np.array_equal(raw.world_from_input, np.eye(4)) and raw.up_info == {}
    assert np.allclose(raw.poses, np.stack(poses), atol=1e-9)

    json.dumps(seq.up_info)  # goes into planes.json as it is
    again = raw.with_world_from_input(seq.world_from_input)
    assert np.allclose(again.poses, seq.poses) and np.allclose(again.frame(2).pose, seq.poses[2])
    assert np.array_equal(raw.world_from_input, np.eye(4))  # the original is unchanged
    with pytest.raises(ValueError):
        raw.with_world_from_input(np.diag([2.0, 2.0, 2.0, 1.0]))


def test_open_sequence_dispatch(scene, tmp_path):
    assert len(open_sequence(scene)) == 12
    assert open_sequence(scene / "color").scene_dir == scene.resolve()  # a picked subfolder
    assert np.array_equal(open_sequence(scene, estimate_up=False).world_from_input, np.eye(4))
    other = tmp_path / "other"
    other.mkdir()
    (other / "video.mp4").write_bytes(b"")
    err = expect_input_error(other, open_sequence, other)
    assert "color/" in str(err) and "pose/" in str(err) and "video.mp4" in str(err)
    missing = tmp_path / "nowhere"
    with pytest.raises(InputError, match="not found"):
        open_sequence(missing)


# ---------------------------------------------------------------------------------------------
# errors: each names the offending file


def test_missing_folders_and_intrinsics(tmp_path):
    for part in ("color", "pose"):
        scene = make_scene(tmp_path / part, n=3)
        for f in (scene / part).iterdir():
            f.unlink()
        (scene / part).rmdir()
        err = expect_input_error(scene / part, open_scannet_sequence, scene)
        assert "missing folder" in str(err)
    scene = make_scene(tmp_path / "k", n=3)
    (scene / "intrinsic" / "intrinsic_color.txt").unlink()
    expect_input_error(scene / "intrinsic" / "intrinsic_color.txt", open_scannet_sequence, scene)
    expect_input_error(tmp_path / "absent", open_scannet_sequence, tmp_path / "absent")


def test_no_frames(tmp_path):
    scene = make_scene(tmp_path, n=2)
    for f in (scene / "color").iterdir():
        f.unlink()
    (scene / "color" / "notes.txt").write_text("not an image")
    err = expect_input_error(scene / "color", open_scannet_sequence, scene)
    assert "no color images" in str(err)


def test_every_pose_invalid(tmp_path):
    scene = make_scene(tmp_path, n=3, poses=[np.full((4, 4), np.inf)] * 3)
    err = expect_input_error(scene / "pose", open_scannet_sequence, scene)
    assert "inf/nan" in str(err)


def test_mismatched_color_pose_depth_names(tmp_path):
    scene = make_scene(tmp_path / "a", n=6)
    (scene / "pose" / "4.txt").unlink()
    err = expect_input_error(scene / "color" / "4.png", open_scannet_sequence, scene)
    assert "pose/4.txt" in str(err) and "6 color" in str(err) and "5 pose" in str(err)

    scene = make_scene(tmp_path / "b", n=6)
    (scene / "pose" / "5.txt").rename(scene / "pose" / "50.txt")
    expect_input_error(scene / "color" / "5.png", open_scannet_sequence, scene)

    scene = make_scene(tmp_path / "c", n=6)
    (scene / "pose" / "6.txt").write_text((scene / "pose" / "0.txt").read_text())
    err = expect_input_error(scene / "pose" / "6.txt", open_scannet_sequence, scene)
    assert "no matching color" in str(err)

    scene = make_scene(tmp_path / "d", n=6)
    (scene / "depth" / "2.png").unlink()
    err = expect_input_error(scene / "color" / "2.png", open_scannet_sequence, scene)
    assert "depth/2.png" in str(err)

    scene = make_scene(tmp_path / "e", n=3)
    (scene / "color" / "1.jpg").write_bytes((scene / "color" / "1.png").read_bytes())
    err = expect_input_error(scene / "color" / "1.png", open_scannet_sequence, scene)
    assert "two color files" in str(err)


@pytest.mark.parametrize("kind", ["truncated_png", "truncated_jpg", "garbage", "empty"])
def test_unreadable_color_image_fails_when_read(tmp_path, kind):
    scene = make_scene(tmp_path, n=6, color_format="jpg" if kind == "truncated_jpg" else "png")
    path = next((scene / "color").glob("4.*"))
    data = path.read_bytes()
    path.write_bytes({"truncated_png": data[: len(data) // 2], "truncated_jpg": data[: len(data) - 40],
                      "garbage": b"this is not an image" * 10, "empty": b""}[kind])
    seq = open_scannet_sequence(scene)  # images are not touched on open
    seq.frame(3)
    err = expect_input_error(path, seq.frame, 4)
    assert {"truncated_png": "truncated PNG", "truncated_jpg": "truncated JPEG",
            "garbage": "cannot decode", "empty": "empty"}[kind] in str(err)


def test_truncated_depth_and_wrong_size_images(tmp_path):
    scene = make_scene(tmp_path, n=6)
    path = scene / "depth" / "1.png"
    path.write_bytes(path.read_bytes()[:-20])
    expect_input_error(path, open_scannet_sequence(scene).frame, 1)

    cv2.imwrite(str(scene / "color" / "2.png"), np.zeros((H + 2, W, 3), np.uint8))
    err = expect_input_error(scene / "color" / "2.png", open_scannet_sequence(scene).frame, 2)
    assert f"{W}x{H + 2}" in str(err)
    cv2.imwrite(str(scene / "depth" / "3.png"), np.zeros((DH, DW + 1), np.uint16))
    expect_input_error(scene / "depth" / "3.png", open_scannet_sequence(scene).frame, 3)


@pytest.mark.parametrize("content,dtype_words", [
    (np.zeros((DH, DW), np.uint8), "uint8 with 1 channel"),
    (np.zeros((DH, DW, 3), np.uint16), "uint16 with 3 channels"),
    (np.zeros((DH, DW, 3), np.uint8), "uint8 with 3 channels"),
])
def test_depth_of_the_wrong_dtype(tmp_path, content, dtype_words):
    scene = make_scene(tmp_path, n=3)
    path = scene / "depth" / "1.png"
    cv2.imwrite(str(path), content)
    err = expect_input_error(path, open_scannet_sequence(scene).frame, 1)
    assert dtype_words in str(err) and "expected uint16" in str(err)


@pytest.mark.parametrize("text,words", [
    ("1 0 0 0\n0 1 0 0\n0 0 1 0\n", "3 row(s) of 4"),
    ("1 0 0\n0 1 0\n0 0 1\n", "3 row(s) of 3"),
    ("1 0 0 0\n0 1 0 0\n0 0 1 zero\n0 0 0 1\n", "not a number"),
    ("1 0 0 0\n0 1 0\n0 0 1 0\n0 0 0 1\n", "different lengths"),
    ("", "no numbers"),
    ("2 0 0 0\n0 2 0 0\n0 0 2 0\n0 0 0 1\n", "not orthonormal"),
    ("1 0 0 0\n0 1 0 0\n0 0 1.01 0\n0 0 0 1\n", "not orthonormal"),
    ("-1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n", "determinant"),
    ("1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 1 1\n", "bottom row"),
])
def test_bad_pose_files(tmp_path, text, words):
    scene = make_scene(tmp_path, n=4, depth=False)
    path = scene / "pose" / "2.txt"
    path.write_text(text)
    err = expect_input_error(path, open_scannet_sequence, scene)
    assert words in str(err)


def test_nearly_rigid_pose_is_accepted(tmp_path):
    scene = make_scene(tmp_path, n=4, depth=False)
    pose = upright_pose(0.0)
    pose[:3, :3] *= 1.0004  # within the 1e-3 tolerance
    (scene / "pose" / "1.txt").write_text("\n".join(" ".join(repr(v) for v in row) for row in pose))
    assert len(open_scannet_sequence(scene)) == 4


@pytest.mark.parametrize("which", ["color", "depth"])
@pytest.mark.parametrize("text,words", [
    ("30 0 15\n0 31 11\n", "2 row(s) of 3"),
    ("30 0 15 0\n0 31 11 0\n0 0 1 0\n", "3 row(s) of 4"),
    ("30 0 15\n0 thirty 11\n0 0 1\n", "not a number"),
    ("0 0 15\n0 31 11\n0 0 1\n", "focal lengths must be positive"),
    ("30 0 15\n0 -31 11\n0 0 1\n", "focal lengths must be positive"),
    ("30 0 15\n0 31 11\n0 1 1\n", "third row"),
    ("30 0 15\n0 31 11\n0 0 nan\n", "inf or nan"),
])
def test_bad_intrinsics_files(tmp_path, which, text, words):
    scene = make_scene(tmp_path, n=3, K_depth=K_COLOR * [[0.5], [0.5], [1]])
    path = scene / "intrinsic" / f"intrinsic_{which}.txt"
    path.write_text(text)
    err = expect_input_error(path, open_scannet_sequence, scene)
    assert words in str(err)


# ---------------------------------------------------------------------------------------------
# writer


def test_writer_is_atomic_and_converts_depth(tmp_path, monkeypatch):
    scene = tmp_path / "s"
    depth_m = np.array([[0.0, 1.2344, np.nan], [-1.0, 70.0, 2.0]], np.float32)
    pose = upright_pose(10.0)
    written = write_scannet_frame(scene, 0, np.zeros((2, 3, 3), np.uint8), depth_m, pose)
    assert set(written) == {"color", "depth", "pose"} and written["color"].name == "0.jpg"
    mm = cv2.imread(str(written["depth"]), cv2.IMREAD_UNCHANGED)
    assert mm.dtype == np.uint16 and mm.tolist() == [[0, 1234, 0], [0, 0, 2000]]
    assert np.allclose(scannet.read_pose_file(written["pose"]), pose, atol=1e-11)
    raw_mm = np.array([[7, 65535]], np.uint16)
    write_scannet_frame(scene, 1, np.zeros((1, 2, 3), np.uint8), raw_mm, pose, color_format="png")
    assert cv2.imread(str(scene / "depth" / "1.png"), cv2.IMREAD_UNCHANGED).tolist() == [[7, 65535]]
    assert not any(p.name.startswith(".") for p in scene.rglob("*"))  # no temporary files left

    # a failed write leaves the old file intact and no temporary file behind
    before = written["pose"].read_bytes()

    def failing_replace(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr("os.replace", failing_replace)
    with pytest.raises(OSError):
        write_scannet_frame(scene, 0, np.zeros((2, 3, 3), np.uint8), None, np.eye(4))
    assert written["pose"].read_bytes() == before
    assert not any(p.name.startswith(".") for p in scene.rglob("*"))


def test_writer_rejects_bad_arrays(tmp_path):
    with pytest.raises(ValueError):
        write_scannet_frame(tmp_path, 0, np.zeros((2, 3, 3), np.float32), None, np.eye(4))
    with pytest.raises(ValueError):
        write_scannet_frame(tmp_path, 0, np.zeros((2, 3, 3), np.uint8), None, np.eye(3))
    with pytest.raises(ValueError):
        write_scannet_frame(tmp_path, 0, np.zeros((2, 3, 3), np.uint8), np.zeros((2, 3), np.int32), np.eye(4))
    with pytest.raises(ValueError):
        write_scannet_intrinsics(tmp_path, np.eye(2))
