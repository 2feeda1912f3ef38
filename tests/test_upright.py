"""Up-axis estimation (core/io/upright.py): rotations, cameras held upright, plane refinement."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from planarrecon_blender.core.io.upright import (
    angle_between_deg,
    apply_world_from_input,
    estimate_normals,
    estimate_up_from_cameras,
    estimate_world_from_input,
    refine_up_with_planes,
    rotation_between,
)

Z = np.array([0.0, 0.0, 1.0])


def upright_pose(yaw_deg: float, pitch_deg: float = 0.0, roll_deg: float = 0.0, position=(0.0, 0.0, 1.5)) -> np.ndarray:
    """Camera-to-world of an OpenCV camera in a z-up world: looking along yaw (from +x towards +y),
    pitched up by pitch_deg, rolled by roll_deg about its viewing axis."""
    yaw = np.radians(yaw_deg)
    forward = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    down = np.array([0.0, 0.0, -1.0])
    right = np.cross(down, forward)
    base = np.stack([right, down, forward], axis=1)
    # pitch up = rotate about the camera x axis (x right, y down: +angle tilts z towards -y = up)
    local = Rotation.from_euler("x", pitch_deg, degrees=True).as_matrix() @ Rotation.from_euler(
        "z", roll_deg, degrees=True).as_matrix()
    pose = np.eye(4)
    pose[:3, :3] = base @ local
    pose[:3, 3] = position
    return pose


def capture(rng: np.random.Generator, n: int = 60, yaw_range=(0.0, 360.0), pitch=(-35.0, 15.0),
            roll_sd: float = 1.0) -> np.ndarray:
    yaws = rng.uniform(*yaw_range, n)
    pitches = rng.uniform(*pitch, n)
    rolls = rng.normal(0.0, roll_sd, n)
    positions = rng.uniform(-2, 2, (n, 3)) * [1, 1, 0.1] + [0, 0, 1.5]
    return np.stack([upright_pose(y, p, r, t) for y, p, r, t in zip(yaws, pitches, rolls, positions)])


def transform(rotation: np.ndarray, poses: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = rotation
    return apply_world_from_input(T, poses)


def test_upright_pose_helper_is_upright():
    pose = upright_pose(30.0, pitch_deg=20.0)
    assert np.allclose(pose[:3, :3].T @ pose[:3, :3], np.eye(3))
    assert np.linalg.det(pose[:3, :3]) == pytest.approx(1.0)
    assert abs(pose[:3, 0] @ Z) < 1e-12  # x horizontal
    assert np.degrees(np.arcsin(pose[:3, 2] @ Z)) == pytest.approx(20.0)  # looking up 20 deg


def test_rotation_between_random_and_special_vectors():
    rng = np.random.default_rng(1)
    cases = [rng.normal(size=(2, 3)) for _ in range(50)]
    a = np.array([0.3, -0.2, 0.9])
    cases += [np.stack([a, a]), np.stack([a, -a]), np.stack([Z, -Z]), np.stack([Z, Z]),
              np.stack([a, -a + 1e-9])]
    for u, v in cases:
        R = rotation_between(u, v)
        assert np.allclose(R.T @ R, np.eye(3), atol=1e-9)
        assert np.linalg.det(R) == pytest.approx(1.0)
        assert np.allclose(R @ (u / np.linalg.norm(u)), v / np.linalg.norm(v), atol=1e-7)
    # minimal: the rotation axis is perpendicular to both vectors (rotation angle = angle between)
    u, v = np.array([1.0, 0, 0]), np.array([1.0, 1.0, 0])
    angle = np.degrees(np.linalg.norm(Rotation.from_matrix(rotation_between(u, v)).as_rotvec()))
    assert angle == pytest.approx(45.0)


def test_z_up_world_stays_identity():
    poses = capture(np.random.default_rng(2))
    world_from_input, info = estimate_world_from_input(poses)
    assert np.array_equal(world_from_input, np.eye(4))
    assert info["applied"] is False
    assert info["angle_to_z_deg"] < 1.0
    assert info["method"] == "camera_x_horizontal"


@pytest.mark.parametrize("name", ["arkit_y_up", "z_down", "tilt_a", "tilt_b", "tilt_c", "tilt_d"])
def test_rotated_world_is_brought_back_to_z_up(name):
    rng = np.random.default_rng(abs(hash(name)) % 2**32)
    rotations = {
        "arkit_y_up": Rotation.from_euler("x", -90, degrees=True).as_matrix(),  # z -> +y
        "z_down": Rotation.from_euler("y", 180, degrees=True).as_matrix(),
    }
    if name in rotations:
        input_from_world = rotations[name]
    else:  # a random rotation that tilts z by 20..170 degrees
        while True:
            input_from_world = Rotation.random(random_state=rng.integers(2**31)).as_matrix()
            if angle_between_deg(input_from_world @ Z, Z) > 20:
                break
    poses_input = transform(input_from_world, capture(rng))
    world_from_input, info = estimate_world_from_input(poses_input)
    assert info["applied"] is True
    R = world_from_input[:3, :3]
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-9) and np.linalg.det(R) == pytest.approx(1.0)
    assert np.array_equal(world_from_input[3], [0, 0, 0, 1]) and np.array_equal(world_from_input[:3, 3], [0, 0, 0])
    # the true up (world z, seen in the input) is mapped back onto +z
    assert angle_between_deg(R @ input_from_world @ Z, Z) < 1.5
    # and the corrected cameras are upright again: x axes horizontal (mean over frames)
    corrected = apply_world_from_input(world_from_input, poses_input)
    assert np.degrees(np.abs(np.arcsin(corrected[:, :3, 0] @ Z))).mean() < 2.0


def test_pitch_bias_does_not_leak_into_the_estimate():
    """Cameras always looking 25 degrees down over a 40-degree turn: the mean image-up direction is
    ~25 degrees off, the estimate (perpendicular to the x axes) is not."""
    rng = np.random.default_rng(3)
    poses = capture(rng, yaw_range=(10.0, 50.0), pitch=(-27.0, -23.0), roll_sd=0.5)
    input_from_world = Rotation.from_euler("xz", [35, 70], degrees=True).as_matrix()
    poses_input = transform(input_from_world, poses)
    up, info = estimate_up_from_cameras(poses_input)
    true_up = input_from_world @ Z
    naive = -poses_input[:, :3, 1].mean(axis=0)
    assert angle_between_deg(naive, true_up) > 20  # the naive average would be badly off
    assert info["method"] == "camera_x_horizontal"
    assert angle_between_deg(up, true_up) < 2.0


def test_camera_that_never_turns_falls_back_to_image_up():
    poses = np.stack([upright_pose(90.0, 0.0, 0.0, (x, 0.0, 1.5)) for x in np.linspace(0, 3, 20)])
    input_from_world = Rotation.from_euler("y", 50, degrees=True).as_matrix()
    up, info = estimate_up_from_cameras(transform(input_from_world, poses))
    assert info["method"] == "camera_image_up"
    assert angle_between_deg(up, input_from_world @ Z) < 1e-6


def test_rolled_outlier_frames_and_invalid_poses_are_ignored():
    rng = np.random.default_rng(4)
    poses = capture(rng, n=50)
    outliers = np.stack([upright_pose(y, 0.0, 45.0 * s) for y, s in zip(rng.uniform(0, 360, 12), rng.choice([-1, 1], 12))])
    lost = np.full((3, 4, 4), np.inf)
    input_from_world = Rotation.from_euler("x", 40, degrees=True).as_matrix()
    poses_input = transform(input_from_world, np.concatenate([poses, outliers])).copy()
    poses_input = np.concatenate([poses_input, lost])
    up, info = estimate_up_from_cameras(poses_input)
    assert info["frames_total"] == 62
    assert info["frames_used"] <= 52
    assert angle_between_deg(up, input_from_world @ Z) < 1.5


def _room_normals(rng: np.random.Generator, n_floor=400, n_wall=300, noise_deg=2.0) -> np.ndarray:
    base = np.concatenate([np.tile(Z, (n_floor, 1)), np.tile([1.0, 0, 0], (n_wall, 1)),
                           np.tile([0, -1.0, 0], (n_wall, 1)), rng.normal(size=(100, 3))])
    noise = Rotation.from_rotvec(rng.normal(0, np.radians(noise_deg), (len(base), 3))).as_matrix()
    signs = rng.choice([-1.0, 1.0], len(base))[:, None]
    return np.einsum("nij,nj->ni", noise, base) * signs


def test_planes_refine_a_biased_camera_estimate():
    rng = np.random.default_rng(5)
    # a biased capture: a narrow turn with the camera consistently rolled by ~3 degrees
    poses = np.stack([upright_pose(y, -10.0, 3.0) for y in np.linspace(0, 30, 30)])
    input_from_world = Rotation.from_euler("zx", [20, 60], degrees=True).as_matrix()
    poses_input = transform(input_from_world, poses)
    up_cam, _ = estimate_up_from_cameras(poses_input)
    true_up = input_from_world @ Z
    camera_error = angle_between_deg(up_cam, true_up)
    assert camera_error > 2.5  # the cameras alone are off

    normals = _room_normals(rng) @ input_from_world.T
    up, info = refine_up_with_planes(up_cam, normals)
    assert info["refined"] is True
    assert angle_between_deg(up, true_up) < 0.5

    world_from_input, info = estimate_world_from_input(poses_input, normals=normals)
    assert info["method"].endswith("+planes")
    assert angle_between_deg(world_from_input[:3, :3] @ true_up, Z) < 0.5


def test_points_give_normals_for_the_refinement():
    rng = np.random.default_rng(6)
    floor = np.column_stack([rng.uniform(-2, 2, 3000), rng.uniform(-2, 2, 3000), rng.normal(0, 0.002, 3000)])
    wall_x = np.column_stack([np.full(2000, 2.0) + rng.normal(0, 0.002, 2000), rng.uniform(-2, 2, 2000), rng.uniform(0, 2.5, 2000)])
    wall_y = np.column_stack([rng.uniform(-2, 2, 2000), np.full(2000, -2.0) + rng.normal(0, 0.002, 2000), rng.uniform(0, 2.5, 2000)])
    points_world = np.concatenate([floor, wall_x, wall_y])
    normals = estimate_normals(points_world)
    assert len(normals) > 0.8 * len(points_world)
    assert np.allclose(np.linalg.norm(normals, axis=1), 1.0)

    poses = np.stack([upright_pose(y, -10.0, 3.0) for y in np.linspace(0, 30, 30)])
    input_from_world = Rotation.from_euler("y", 75, degrees=True).as_matrix()
    world_from_input, info = estimate_world_from_input(transform(input_from_world, poses),
                                                       points=points_world @ input_from_world.T)
    assert info["planes"]["refined"] is True
    assert angle_between_deg(world_from_input[:3, :3] @ input_from_world @ Z, Z) < 0.5


def test_refinement_without_enough_planes_keeps_the_camera_estimate():
    up = np.array([0.0, 0.1, 1.0])
    out, info = refine_up_with_planes(up, np.random.default_rng(7).normal(size=(30, 3)))
    assert info["refined"] is False and "need" in info["reason"]
    assert np.allclose(out, up / np.linalg.norm(up))
    out, info = refine_up_with_planes(up, np.zeros((0, 3)))
    assert info["refined"] is False


def test_no_finite_pose_gives_identity():
    world_from_input, info = estimate_world_from_input(np.full((4, 4, 4), np.nan))
    assert np.array_equal(world_from_input, np.eye(4))
    assert info["method"] == "none" and info["applied"] is False
