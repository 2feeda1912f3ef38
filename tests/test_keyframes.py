"""Keyframe rule, fragment grouping and the fragment bounding volume."""

import numpy as np
import pytest

from planarrecon_blender.core.geometry.fragments import fragment_bounds, frustum_points_world
from planarrecon_blender.core.geometry.keyframes import (KeyframeSelector, group_fragments, is_photo_set_mode,
                                                         keyframe_thresholds, optical_axis_angle_deg,
                                                         select_keyframes)


def pose(t=(0, 0, 0), yaw_deg=0.0, roll_deg=0.0):
    """Camera-to-world: camera looking along +x of the world rotated by yaw about z, rolled about its optical axis."""
    y, r = np.radians(yaw_deg), np.radians(roll_deg)
    # base camera: z forward = world x, x right = world -y, y down = world -z
    base = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float)
    Rz = np.array([[np.cos(y), -np.sin(y), 0], [np.sin(y), np.cos(y), 0], [0, 0, 1]])
    Rroll = np.array([[np.cos(r), -np.sin(r), 0], [np.sin(r), np.cos(r), 0], [0, 0, 1]])  # about camera z
    T = np.eye(4)
    T[:3, :3] = Rz @ base @ Rroll
    T[:3, 3] = t
    return T


def test_keyframe_rule_on_hand_made_poses():
    poses = [
        pose((0, 0, 0)),            # 0: first frame, always a keyframe
        pose((0.05, 0, 0)),         # 1: 5 cm from 0: no
        pose((0.09, 0, 0)),         # 2: 9 cm from 0: no
        pose((0.11, 0, 0)),         # 3: 11 cm from 0: keyframe
        pose((0.11, 0, 0), 10),     # 4: turned 10 deg from 3: no
        pose((0.11, 0, 0), 16),     # 5: turned 16 deg from 3: keyframe
        pose((0.11, 0, 0), 16, 40),  # 6: rolled about the optical axis only: no
        pose((0.11, 0.06, 0), 16),  # 7: 6 cm: no
        pose((0.11, 0.12, 0), 16),  # 8: 12 cm from 5: keyframe
    ]
    assert select_keyframes(np.stack(poses)) == [0, 3, 5, 8]
    # thresholds are configurable
    assert select_keyframes(np.stack(poses), translation_m=0.01, rotation_deg=90) == [0, 1, 2, 3, 7, 8]


def test_keyframes_compare_with_the_last_keyframe_not_the_last_frame():
    # 3 cm steps: never 10 cm from the previous frame, but every 4th step is 12 cm from the last keyframe
    poses = np.stack([pose((0.03 * i, 0, 0)) for i in range(13)])
    assert select_keyframes(poses) == [0, 4, 8, 12]


def test_optical_axis_angle():
    assert optical_axis_angle_deg(pose(), pose(yaw_deg=30)) == pytest.approx(30)
    assert optical_axis_angle_deg(pose(), pose(roll_deg=70)) == pytest.approx(0, abs=1e-6)


def test_incremental_selector_matches_batch_and_skips_invalid_poses():
    rng = np.random.default_rng(3)
    poses, yaw, t = [], 0.0, np.zeros(3)
    for _ in range(200):
        yaw += rng.normal(0, 4)
        t = t + rng.normal(0, 0.03, 3)
        poses.append(pose(t, yaw))
    poses = np.stack(poses)
    poses[[0, 17, 50]] = np.inf  # tracking lost
    batch = select_keyframes(poses)
    sel = KeyframeSelector()
    flags = [sel.feed(i, p) for i, p in enumerate(poses)]
    assert sel.keyframe_indices == batch == [i for i, f in enumerate(flags) if f]
    assert batch[0] == 1 and 17 not in batch and 50 not in batch
    assert 20 < len(batch) < 200


def test_keyframe_modes():
    assert keyframe_thresholds("auto", 0.1, 15.0, still_photos=False) == (0.1, 15.0)
    assert keyframe_thresholds("auto", 0.1, 15.0, still_photos=True) == (0.0, 0.0)
    assert keyframe_thresholds("motion", 0.2, 10.0, still_photos=True) == (0.2, 10.0)
    assert keyframe_thresholds("all", 0.1, 15.0, still_photos=False) == (0.0, 0.0)
    assert keyframe_thresholds("photos", 0.1, 15.0, still_photos=False) == (0.0, 0.0)
    # a photo set (stereo partners from the whole set): "photos", or "auto" on what a reader marked still photos
    assert [is_photo_set_mode(m, False) for m in ("auto", "motion", "all", "photos")] == [False, False, False, True]
    assert [is_photo_set_mode(m, True) for m in ("auto", "motion", "all", "photos")] == [True, False, False, True]
    with pytest.raises(ValueError, match="keyframe mode"):
        keyframe_thresholds("every", 0.1, 15.0, still_photos=False)
    # the (0, 0) rule keeps every frame that moved or turned at all, and drops exact repeats
    poses = np.stack([pose((0.001 * i, 0, 0)) for i in range(5)] + [pose((0.004, 0, 0))])
    assert select_keyframes(poses, *keyframe_thresholds("all", 0.1, 15.0, False)) == [0, 1, 2, 3, 4]


def test_static_camera_gives_one_keyframe():
    assert select_keyframes(np.stack([pose()] * 50)) == [0]


def test_fragment_grouping_keeps_the_tail():
    keys = list(range(0, 40, 2))  # 20 keyframes
    frags = group_fragments(keys, 9)
    assert [len(f) for f in frags] == [9, 9, 2]
    assert sum(frags, []) == keys
    assert group_fragments(keys[:9], 9) == [keys[:9]]
    assert group_fragments([5], 9) == [[5]]
    assert group_fragments([], 9) == []
    with pytest.raises(ValueError):
        group_fragments(keys, 0)


def test_fragment_bounds_cover_the_frusta_on_the_grid():
    K = np.array([[50.0, 0, 50], [0, 50.0, 50], [0, 0, 1]])
    cam = np.eye(4)  # looking along +z
    b = fragment_bounds([cam], [K], [(100, 100)], 4.5, 0.04)
    # far corners at (+-4.5, +-4.5, 4.5); snapped outwards to multiples of 4 cm
    assert b.lo.tolist() == [-113, -113, 0] and b.hi.tolist() == [113, 113, 113]
    assert b.shape == (227, 227, 114)
    # two cameras: the box holds both frusta, and every frustum point is inside it
    cam2 = pose((1.0, 2.0, 1.5), 45)
    b2 = fragment_bounds([cam, cam2], [K, K], [(100, 100), (100, 100)], 3.0, 0.04)
    pts = np.vstack([frustum_points_world(c, K, 100, 100, 3.0) for c in (cam, cam2)])
    assert (pts >= b2.min_m - 1e-9).all() and (pts <= b2.max_m + 1e-9).all()
    # and it is tight: less than one voxel of slack on every side
    assert (pts.min(axis=0) - b2.min_m < 0.04).all() and (b2.max_m - pts.max(axis=0) < 0.04).all()
    assert b2.contains(np.array([[0, 0, 0], [1000, 0, 0]])).tolist() == [True, False]
