"""The in-memory frame stream every reader produces.

Conventions (see DESIGN.md): world in metres, right-handed, z up. Camera axes
OpenCV (x right, y down, z forward). Poses are 4x4 camera-to-world, float64.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator, Protocol

import numpy as np


@dataclass
class Frame:
    """One posed frame.

    index:      position in the sequence's frame list (0-based, after sorting).
    name:       the file stem (e.g. "17"), for messages and outputs.
    color:      HxWx3 uint8, RGB.
    K_color:    3x3 float64 intrinsics of ``color`` (pixels).
    pose:       4x4 float64 camera-to-world in the engine's z-up world.
    depth_m:    optional hxw float32 depth in metres along the camera z axis; 0 = invalid.
    K_depth:    3x3 float64 intrinsics of ``depth_m`` (may differ from K_color).
    """

    index: int
    name: str
    color: np.ndarray
    K_color: np.ndarray
    pose: np.ndarray
    depth_m: np.ndarray | None = None
    K_depth: np.ndarray | None = None


class FrameSequence(Protocol):
    """What every reader returns. Frames are loaded lazily, one at a time.

    ``poses`` (all camera-to-world matrices, in the engine's world) and the
    intrinsics are small and held in memory; images are read on demand.
    """

    name: str
    #: 4x4 float64 transform from the input's world into the engine's z-up world.
    world_from_input: np.ndarray
    #: indices (into the frame list) of frames skipped because their pose was inf/nan
    skipped_invalid_pose: list[int]

    def __len__(self) -> int: ...

    @property
    def poses(self) -> np.ndarray:
        """(N, 4, 4) float64 camera-to-world of the valid frames, engine world."""
        ...

    @property
    def has_depth(self) -> bool: ...

    @property
    def color_size(self) -> tuple[int, int]:
        """(width, height) of the color images in pixels."""
        ...

    def frame(self, i: int) -> Frame:
        """Load valid frame ``i`` (0 <= i < len(self))."""
        ...

    def __iter__(self) -> Iterator[Frame]: ...


def keyframe_centres(sequence, keyframe_indices) -> np.ndarray | None:
    """(K, 3) world metres: the centres of the keyframe cameras (None without keyframes or poses)."""
    keys = [int(i) for i in keyframe_indices]
    poses = getattr(sequence, "poses", None)
    if not keys or poses is None:
        return None
    return np.asarray(poses, float)[keys, :3, 3]
