"""Keyframe selection and fragment grouping (PlanarRecon / NeuralRecon rule).

A frame becomes a keyframe when its camera centre moved more than ``translation_m``
metres, or its optical (camera z) axis turned more than ``rotation_deg`` degrees,
relative to the last keyframe. The first frame with a finite pose is always a
keyframe. Poses are 4x4 camera-to-world (OpenCV camera axes), metres.

Which rule applies is the keyframe mode: "motion" is the rule above, "all" makes every frame
with a finite pose a keyframe, and "auto" (the default) is "all" for a set of still photos (a
reader sets ``sequence.still_photos``: each photo was taken on purpose, and a small set has no
frames to spare) and "motion" for everything else (a video's frames are mostly redundant).

Fragments are groups of ``fragment_keyframes`` consecutive keyframes that do not
overlap; the last, shorter group is kept too (nothing is dropped).
"""

from __future__ import annotations

import numpy as np


def pose_is_finite(pose_c2w: np.ndarray) -> bool:
    """True when the 4x4 pose holds only finite numbers (inf/nan marks lost tracking)."""
    return bool(np.isfinite(np.asarray(pose_c2w, dtype=np.float64)).all())


def optical_axis_angle_deg(pose_a_c2w: np.ndarray, pose_b_c2w: np.ndarray) -> float:
    """Angle between the two cameras' optical (z) axes in degrees."""
    za = np.asarray(pose_a_c2w, dtype=np.float64)[:3, 2]
    zb = np.asarray(pose_b_c2w, dtype=np.float64)[:3, 2]
    cos = float(za @ zb / (np.linalg.norm(za) * np.linalg.norm(zb)))
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def camera_distance_m(pose_a_c2w: np.ndarray, pose_b_c2w: np.ndarray) -> float:
    """Distance between the two camera centres in metres."""
    return float(np.linalg.norm(np.asarray(pose_a_c2w, float)[:3, 3] - np.asarray(pose_b_c2w, float)[:3, 3]))


class KeyframeSelector:
    """Incremental keyframe rule: feed one pose at a time, in frame order.

    >>> sel = KeyframeSelector()
    >>> is_key = sel.feed(frame_index, pose_c2w)
    """

    def __init__(self, translation_m: float = 0.1, rotation_deg: float = 15.0):
        self.translation_m = float(translation_m)
        self.rotation_deg = float(rotation_deg)
        self.keyframe_indices: list[int] = []
        self._last_pose: np.ndarray | None = None

    def feed(self, frame_index: int, pose_c2w: np.ndarray) -> bool:
        """Decide whether frame ``frame_index`` with this pose is a keyframe (and record it if so).

        Frames with a non-finite pose are never keyframes.
        """
        pose = np.asarray(pose_c2w, dtype=np.float64)
        if not pose_is_finite(pose):
            return False
        if self._last_pose is None:
            is_key = True
        else:
            is_key = (camera_distance_m(pose, self._last_pose) > self.translation_m
                      or optical_axis_angle_deg(pose, self._last_pose) > self.rotation_deg)
        if is_key:
            self._last_pose = pose.copy()
            self.keyframe_indices.append(int(frame_index))
        return is_key


KEYFRAME_MODES = ("auto", "motion", "all", "photos")


def is_photo_set_mode(mode: str, still_photos: bool) -> bool:
    """True when the keyframe ``mode`` treats the sequence as a set of still photos: "photos", or "auto"
    on a sequence its reader marked ``still_photos``. A photo set's stereo partners come from the whole
    set (core.pipeline), a video's from its own fragment."""
    if mode not in KEYFRAME_MODES:
        raise ValueError(f"keyframe mode must be one of {', '.join(KEYFRAME_MODES)}, got {mode!r}")
    return mode == "photos" or (mode == "auto" and bool(still_photos))


def keyframe_thresholds(mode: str, translation_m: float, rotation_deg: float,
                        still_photos: bool) -> tuple[float, float]:
    """(translation_m, rotation_deg) of the rule the keyframe ``mode`` picks for a sequence.

    "all" and photo sets ("photos", or "auto" on still photos) give (0, 0): every frame whose camera
    moved or turned at all, so only exact repeats of the last keyframe's pose are left out.
    """
    if mode == "all" or is_photo_set_mode(mode, still_photos):
        return 0.0, 0.0
    return float(translation_m), float(rotation_deg)


def sequence_keyframe_thresholds(sequence, mode: str, translation_m: float, rotation_deg: float) -> tuple[float, float]:
    """``keyframe_thresholds`` for a frame sequence (``still_photos`` is False where a sequence lacks it)."""
    return keyframe_thresholds(mode, translation_m, rotation_deg, bool(getattr(sequence, "still_photos", False)))


def select_keyframes(poses_c2w: np.ndarray, translation_m: float = 0.1, rotation_deg: float = 15.0) -> list[int]:
    """Indices of the keyframes among ``poses_c2w`` ((N, 4, 4) camera-to-world, metres)."""
    selector = KeyframeSelector(translation_m, rotation_deg)
    for i, pose in enumerate(np.asarray(poses_c2w, dtype=np.float64).reshape(-1, 4, 4)):
        selector.feed(i, pose)
    return selector.keyframe_indices


def group_fragments(keyframe_indices: list[int], fragment_keyframes: int = 9) -> list[list[int]]:
    """Split keyframe indices into consecutive, non-overlapping fragments of ``fragment_keyframes``.

    The tail fragment may be shorter; it is kept.
    """
    if fragment_keyframes < 1:
        raise ValueError(f"fragment_keyframes must be >= 1, got {fragment_keyframes}")
    keys = [int(k) for k in keyframe_indices]
    return [keys[i:i + fragment_keyframes] for i in range(0, len(keys), fragment_keyframes)]
