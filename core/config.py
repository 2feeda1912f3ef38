"""Reconstruction settings. Plain dataclasses; every field has a unit in its name or docstring."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any


@dataclass
class DetectConfig:
    """Fragment plane detection (core/detect)."""

    #: max angle between a point's normal and its plane's normal, degrees
    normal_threshold_deg: float = 20.0
    #: max point-to-plane distance for a point to join a plane, metres
    distance_threshold_m: float = 0.05
    #: smallest plane kept, in supporting voxels
    min_voxels: int = 40
    #: smallest plane kept, in square metres
    min_area_m2: float = 0.04


@dataclass
class TrackConfig:
    """Tracking and fusion into the global map (core/track)."""

    #: max angle between a fragment plane and a map plane to match, degrees
    match_angle_deg: float = 20.0
    #: max offset difference to match, metres
    match_offset_m: float = 0.08
    #: min voxel overlap (intersection over the smaller plane) to match
    match_min_overlap: float = 0.05
    #: merge map planes whose normals are within this angle, degrees
    merge_angle_deg: float = 10.0
    #: ... and whose offsets are within this distance, metres, and that touch
    merge_offset_m: float = 0.05


@dataclass
class MeshConfig:
    """Polygon meshing and texturing (core/mesh, core/texture)."""

    #: low-poly simplification tolerance, metres
    lowpoly_tolerance_m: float = 0.03
    #: texture resolution, metres per texel
    texel_size_m: float = 0.01
    #: largest texture side of one plane, pixels
    max_texture_px: int = 2048


@dataclass
class ReconConfig:
    """Everything one reconstruction run needs."""

    #: depth | mvs | neural | auto
    geometry: str = "auto"
    #: cpu | cuda
    device: str = "cpu"
    #: a frame becomes a keyframe after moving this far from the last one, metres
    keyframe_translation_m: float = 0.1
    #: ... or turning this much, degrees
    keyframe_rotation_deg: float = 15.0
    #: keyframes per fragment
    fragment_keyframes: int = 9
    #: finest voxel size, metres
    voxel_size_m: float = 0.04
    #: depth range of the fragment volume, metres; None = 3.0 for RGB-only backends, 4.5 for depth input
    max_depth_m: float | None = None
    detect: DetectConfig = field(default_factory=DetectConfig)
    track: TrackConfig = field(default_factory=TrackConfig)
    mesh: MeshConfig = field(default_factory=MeshConfig)

    def resolved_max_depth_m(self, backend: str) -> float:
        """The volume's depth range for a backend ('depth', 'mvs' or 'neural')."""
        if self.max_depth_m is not None:
            return float(self.max_depth_m)
        return 4.5 if backend == "depth" else 3.0

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)
