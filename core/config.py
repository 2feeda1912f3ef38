"""Reconstruction settings. Plain dataclasses; every field has a unit in its name or docstring."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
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
    #: neighbours of a point used for its PCA normal
    normal_neighbours: int = 20
    #: radius of the PCA neighbourhood, in voxels
    normal_radius_voxels: float = 2.5
    #: two points are adjacent closer than this, in voxels (the 26-neighbourhood reaches sqrt(3) = 1.73;
    #: 2.5 also bridges holes one voxel wide, as TSDF and stereo surfaces have)
    adjacency_radius_voxels: float = 2.5
    #: max angle between adjacent PCA normals for the two points to seed a region together, degrees
    seed_angle_deg: float = 12.0
    #: max distance of an adjacent point to a point's tangent plane to seed a region, metres
    seed_distance_m: float = 0.02
    #: max surface variation (smallest / summed eigenvalue of the local covariance) of a seed point
    seed_max_variation: float = 0.05
    #: smallest seed region, in voxels
    min_seed_voxels: int = 10
    #: rounds of refit / merge / regrow
    refine_iterations: int = 5
    #: label growth steps per round (one ring of adjacent voxels each)
    grow_steps: int = 2
    #: Huber scale of the robust plane refit, metres
    huber_scale_m: float = 0.01
    #: a region whose plane has fewer than this fraction of its points within split_distance_m ...
    split_min_inlier_fraction: float = 0.85
    #: ... is split: only the inliers of its best RANSAC plane stay, metres
    split_distance_m: float = 0.025
    #: adjacent regions merge when their normals are within this angle, degrees
    merge_angle_deg: float = 8.0
    #: ... and their border points lie within this mean distance of the other plane, metres
    merge_distance_m: float = 0.02
    #: reject a plane whose RMS point-to-plane distance exceeds this, metres
    max_rms_m: float = 0.02
    #: reject a plane bent tighter than this (largest |principal curvature|, from how its point normals
    #: turn across it), 1/metres: 1.0 rejects cylinders and spheres of radius under 1 m
    max_curvature_per_m: float = 1.0
    #: reject a plane whose median angle between point normals and the plane normal exceeds this, degrees
    max_normal_spread_deg: float = 10.0
    #: most rings of free points an accepted plane absorbs at the end (0: none); see absorb_normal_*
    absorb_steps: int = 25
    #: neighbours of the wider PCA normal that decides whether a free point may be absorbed
    absorb_normal_neighbours: int = 40
    #: radius of that neighbourhood, in voxels
    absorb_normal_radius_voxels: float = 4.0
    #: the point normals given (TSDF gradients) enter the tests; False: only PCA normals
    trust_input_normals: bool = True
    #: a second detection over the points no plane took, with PCA normals of the wider neighbourhood
    coarse_pass: bool = True
    #: that pass's seed variation, seed tangent distance (metres) and RMS limit (metres)
    coarse_seed_max_variation: float = 0.1
    coarse_seed_distance_m: float = 0.04
    coarse_max_rms_m: float = 0.03


@dataclass
class EdgeRefineConfig:
    """Wall offsets from their floor and ceiling edges (core/detect/edge_refine.py), for the walls the
    photometric refinement found no texture on (mvs backend; it runs after that refinement, so only
    while PhotoRefineConfig.enabled)."""

    enabled: bool = True
    #: walls: |normal z| at most this (the edge search takes the wall for vertical: one tilted by 3 deg
    #: is 6 cm off at the floor for every metre of height); and at least this many support points
    max_wall_abs_nz: float = 0.03
    min_points: int = 200
    #: floor / ceiling: normal within acos(level_min_cos) of vertical, within level_band_m of the lowest /
    #: highest such plane (the one with the most points among those)
    level_min_cos: float = 0.98
    level_band_m: float = 0.15
    #: candidate offsets +-search_m in steps of step_m; points along the edge every line_step_m
    search_m: float = 0.32
    step_m: float = 0.01
    line_step_m: float = 0.03
    #: when the strongest step lies at the end of +-search_m, the ceiling edge alone is searched again over
    #: the offsets that move the edges by up to search_px pixels in the keyframes (as compared, at most
    #: PhotoRefineConfig.max_width_px wide; far walls), at most +-max_search_m
    search_px: float = 20.0
    max_search_m: float = 0.8
    #: the wall moves to the centre of the samples around the peak with at least this share of its
    #: contrast (0: to the parabola vertex through the peak and its neighbours)
    plateau_share: float = 0.8
    #: the colour step is measured between the pixels this far to either side of the projected edge
    edge_offset_px: float = 3.0
    #: and the wall next to the edge compared with the wall this far from it
    high_m: float = 0.15
    #: a view counts at an offset with at least this many edge points inside it, seen from the room side
    min_samples: int = 10
    #: the move: contrast (sum over RGB of the median step, grey levels) at least min_contrast and
    #: min_ratio times that at the current offset; in at least min_same_share of the views the wall
    #: next to the edge within max_wall_colour_diff (sum over RGB) of the wall farther up
    min_contrast: float = 40.0
    min_ratio: float = 3.0
    max_wall_colour_diff: float = 30.0
    min_same_share: float = 0.5
    #: the ceiling's height, from the walls' top edges: searched +-ceiling_search_m around the fragment's
    #: ceiling (0 = off); it moves when the strongest step is inside that range, at least
    #: ceiling_min_contrast, ceiling_min_ratio times the median step over the range (a textured wall has
    #: steps everywhere) and ceiling_min_gain times the step at the current height; the walls are then
    #: refined again against the moved ceiling. When the sum shows no clear step, the same tests pick each
    #: textured wall's own step, and those walls vote (core.detect.edge_refine.textured_walls_vote)
    ceiling_search_m: float = 0.15
    ceiling_min_contrast: float = 25.0
    ceiling_min_ratio: float = 4.0
    ceiling_min_gain: float = 1.5


@dataclass
class FarWallConfig:
    """Walls beyond the depth sensor's range (depth backend) or in the stereo's holes (mvs backend),
    from their top edge in the colour images (core/detect/far_walls.py)."""

    enabled: bool = True
    #: every this many pixels of each depth map becomes a test ray
    ray_stride_px: int = 6
    #: searched only when at least this share of the rays has no depth
    min_empty_fraction: float = 0.05
    #: candidate walls from min_distance_m to max_distance_m beyond the farthest camera along the
    #: direction, each step_rel farther than the one before
    min_distance_m: float = 1.0
    max_distance_m: float = 15.0
    step_rel: float = 0.005
    #: the top edge is scored first on every coarse_every-th candidate, then on all around its first clear peak
    coarse_every: int = 5
    #: rays count between floor + band_margin_m and ceiling - band_margin_m
    band_margin_m: float = 0.1
    #: a candidate needs this many such rays, at least min_empty_share of them without depth, and hides
    #: at most max_hidden_share of them (a measured depth farther than the wall by depth_rel_tol)
    min_band_rays: int = 300
    min_empty_share: float = 0.5
    max_hidden_share: float = 0.01
    depth_rel_tol: float = 0.03
    #: rays whose measured point lies within parallel_tol_m of a known wall facing the candidate's way
    #: (normals within acos(parallel_min_cos)) count as rays the candidate would stand behind
    parallel_tol_m: float = 0.05
    parallel_min_cos: float = 0.985
    #: the top edge's colour step (sum over RGB of the median, grey levels): at least min_contrast and
    #: min_ratio times the median step over the consistent candidates
    min_contrast: float = 40.0
    min_ratio: float = 2.5
    #: ... and the step at its foot, where some view sees the foot unmeasured
    min_foot_contrast: float = 20.0
    #: keyframes compared at most this wide, pixels; points along the edge every line_step_m; the step is
    #: measured edge_offset_px to either side of the projected line; a view counts at a candidate with
    #: at least min_samples points whose wall side has no depth and whose ceiling side none or the ceiling's
    max_width_px: int = 640
    line_step_m: float = 0.05
    min_samples: int = 8
    edge_offset_px: float = 3.0
    #: the wall next to the edge must match the wall wall_below_m lower (sum over RGB within
    #: max_wall_colour_diff) in at least min_same_share of the views
    wall_below_m: float = 0.15
    #: a wall found within known_wall_m of a known parallel wall (of the fragment or the map) is that wall,
    #: seen beyond the sensor's reach (see known_reach_share)
    known_wall_m: float = 0.3
    max_wall_colour_diff: float = 30.0
    min_same_share: float = 0.5
    #: the wall goes to the centre of the candidates around the peak with this share of its contrast
    plateau_share: float = 0.8
    #: support: depthless rays meeting the wall (or the floor and ceiling in front of it) at least
    #: reach_share times the sensor's reach (the 99th percentile of the measured depths) away
    reach_share: float = 0.8
    #: a known wall (of the fragment or the map) whose top edge is found beyond the reach gets the
    #: depthless rays that meet it at least known_reach_share times the reach away: farther than any
    #: measured depth, so that a depthless patch of its measured part (a window) stays open
    known_reach_share: float = 1.0
    min_points: int = 100
    #: the wall's extent along itself is that of the measured points (1st-99th percentile): its top edge is
    #: searched along a line line_slack_m longer at either end, its support reaches support_slack_m beyond
    line_slack_m: float = 0.1
    support_slack_m: float = 0.0
    #: a new wall's support reaches farther along it where its top edge still shows (core/detect/far_walls.py
    #: _edge_extent): up to edge_extent_m beyond the measured extent, where the step is at least
    #: edge_extent_share of the wall's contrast (0 m: the measured extent only)
    edge_extent_m: float = 3.0
    edge_extent_share: float = 0.5
    #: a textured wall found so moves within +-photo_search_m to where the keyframes agree best
    #: (core/detect/photo_refine.py; 0 = keep the top edge's offset), when the cost drops by photo_min_gain
    #: and photo_min_agreement of its points prefer the move: looser than for the mvs backend's planes,
    #: as the top edge's offset is itself uncertain by a pixel (several centimetres)
    photo_search_m: float = 0.2
    photo_min_gain: float = 0.005
    photo_min_agreement: float = 0.55
    #: a known wall whose top edge is found beyond the reach gains support (off: it is left as it is)
    extend_known: bool = True
    #: the floor and ceiling get the depthless rays in front of a new wall (off: only the wall is added)
    extend_levels: bool = True
    #: the mvs backend runs the search too, on its stereo depth maps, with ``for_stereo``'s settings:
    #: a wall the stereo leaves empty (a uniform wall, or one whose fine pattern the stereo's working
    #: resolution blurs away) is found by its top edge like a wall beyond a sensor's range
    on_stereo: bool = True
    #: later depth maps overrule that support (core/track/free_space.py): a support point goes where at
    #: least overrule_min_views depth maps, and more than see it on a surface, measure beyond it by more
    #: than overrule_margin_m + overrule_rel_tol times its depth (a window recess, a doorway)
    overrule_margin_m: float = 0.05
    overrule_rel_tol: float = 0.02
    overrule_min_views: int = 2

    def for_stereo(self) -> "FarWallConfig":
        """These settings for stereo depth maps, whose holes are not a range limit: any hole may be a
        uniform surface near the cameras, a piece of furniture in front of the wall included. So a wall's
        support is every hole ray that meets it (``reach_share``, ``known_reach_share`` 0), a known wall is
        not extended unless its support is mostly inferred too (its stereo points may be off by a few
        centimetres, which growing it would spread) and the floor and ceiling do not grow in front of a
        new wall (their hole rays may meet furniture first)."""
        return replace(self, reach_share=0.0, known_reach_share=0.0, extend_known=False, extend_levels=False)


@dataclass
class PhotoRefineConfig:
    """Photometric refinement of fragment plane offsets for RGB-only input (core/detect/photo_refine.py)."""

    #: on for the mvs backend (depth input needs it not: its planes sit within a centimetre or two)
    enabled: bool = True
    #: keyframes are compared at most this wide, pixels
    max_width_px: int = 640
    #: support points per plane that enter the cost (a seeded random subset)
    max_points: int = 300
    #: a plane with fewer textured points seen by the other keyframes keeps its offset
    min_points: int = 30
    #: patch of (2 r + 1)^2 samples, spaced this many pixels apart
    patch_radius: int = 1
    patch_step_px: float = 2.0
    #: a point enters only when its reference patch's grey-level standard deviation reaches this
    min_texture: float = 3.0
    #: ... and a plane only when at least this share of its points (seen by a keyframe) is textured
    min_textured_share: float = 0.5
    #: a point needs this many other keyframes that see its patch at every candidate offset
    min_views: int = 1
    #: search range along the normal, and the coarse and fine steps, metres
    search_m: float = 0.32
    coarse_step_m: float = 0.04
    fine_step_m: float = 0.01
    #: the plane moves only when the cost drops by at least this (costs are mean 1 - ZNCC, 0-1)
    min_gain: float = 0.02
    #: ... and at least this share of the points is better off at the new offset
    min_agreement: float = 0.8


@dataclass
class TrackConfig:
    """Tracking and fusion into the global map (core/track)."""

    #: max angle between a fragment plane and a map plane to match, degrees
    match_angle_deg: float = 20.0
    #: max offset difference to match, metres
    match_offset_m: float = 0.08
    #: min voxel overlap (intersection over the smaller plane) to match
    match_min_overlap: float = 0.05
    #: decide the matches with the learned matcher (attention + Sinkhorn, core/track/learned.py, its shipped
    #: weights) instead of the gates and costs above; the candidates still come from the voxel hash.
    #: None = the backend's default: on for neural (the paper's setting), off for depth and mvs
    learned_tracking: bool | None = None

    def uses_learned_tracking(self, backend: str) -> bool:
        """Whether the map of a run with this geometry backend matches with the learned tracker."""
        return backend == "neural" if self.learned_tracking is None else bool(self.learned_tracking)
    #: merge map planes whose normals are within this angle, degrees
    merge_angle_deg: float = 10.0
    #: ... and whose offsets are within this distance, metres, and that touch
    merge_offset_m: float = 0.05
    #: ... and that touch in at least this many voxel pairs (26-neighbourhood)
    merge_min_contact_voxels: int = 3
    #: ... and whose union fits one plane with at most this RMS distance, metres
    merge_max_rms_m: float = 0.025
    #: merge coplanar map planes that do not touch when the gap between them was not seen through
    #: (hidden by planes in front, none seen behind it): pieces of a floor or wall cut apart by furniture become one plane
    gap_merge: bool = True
    #: ... only planes with at least this many support voxels
    gap_merge_min_voxels: int = 40
    #: ... whose closest support points are at most this far apart, metres
    gap_max_m: float = 3.0
    #: two pieces of the same room surface (both floor, both ceiling or both wall) whose closest support points
    #: are at most this far apart merge whatever the gap shows: a door recessed in a wall, or a strip of floor
    #: no camera saw, is part of one wall or floor, metres (0 = off)
    gap_room_max_m: float = 0.5
    #: two pieces of the floor, or of the ceiling, whose closest support points are at most this far apart
    #: merge unless the gap was seen through (a third plane behind it: an opening, a stairwell): the room's
    #: floor and ceiling are each one surface, and what lies between two pieces of them was simply not
    #: observed (a ceiling's strips above far walls, in an RGB-only capture), metres (0 = off)
    gap_level_max_m: float = 3.0
    #: ... looking this far behind the gap for a third plane, metres
    gap_look_behind_m: float = 2.0
    #: ... looking this far in front of the gap for an occluding plane, metres
    gap_look_front_m: float = 1.5
    #: ... merging when at most this fraction of the gap samples has a plane behind it
    gap_max_seen_fraction: float = 0.2
    #: ... and at least this fraction has a plane in front of it or crossing it
    gap_min_hidden_fraction: float = 0.5
    #: horizontal planes (floors, ceilings, table tops) within this angle of level are made exactly level, their
    #: offsets refitted: stereo tilts a far ceiling by up to a degree, which puts its far side many centimetres
    #: off. Level is +z when the main floor is within this angle of it, else (a world whose up axis is off)
    #: the main floor's own normal, degrees (0 = off)
    level_snap_deg: float = 2.0
    #: a voxel owned by another plane changes owner only if its new point is this much closer
    #: to the new plane than to the owner's plane, metres
    steal_margin_m: float = 0.01
    #: support points farther than this from their refitted plane are dropped, metres
    max_support_distance_m: float = 0.06
    #: weight of a support voxel that no depth measured (inferred along depthless rays by
    #: core/detect/far_walls.py) in the refit, against 1 for a measured one: a wall placed by its top edge
    #: seen from afar keeps that place until depth measures it, and then moves to the measured points
    inferred_weight: float = 0.05
    #: an unmatched fragment plane becomes a map plane only with at least this many free voxels
    min_new_plane_voxels: int = 10
    #: Huber scale of the robust refit of map planes, metres
    huber_scale_m: float = 0.01
    #: labels: a plane is horizontal / vertical within this angle, degrees
    label_angle_deg: float = 20.0
    #: labels: floor / ceiling candidates need at least this area, square metres
    label_min_area_m2: float = 0.5
    #: labels: a vertical plane is a wall from this area on, square metres
    label_wall_min_area_m2: float = 1.5


@dataclass
class MeshConfig:
    """Polygon meshing and texturing (core/mesh, core/texture)."""

    #: low-poly simplification tolerance, metres
    lowpoly_tolerance_m: float = 0.03
    #: texture resolution, metres per texel
    texel_size_m: float = 0.01
    #: largest texture side of one plane, pixels
    max_texture_px: int = 2048
    #: spacing of the planes' support points, metres; None = estimated from the points
    support_spacing_m: float | None = None
    #: gaps in a plane's support up to about this wide are bridged (morphological close), metres
    close_gaps_m: float = 0.08
    #: holes in a plane's support smaller than this are filled, square metres
    min_hole_area_m2: float = 0.05
    #: at most this many holes (the largest) per plane
    max_holes: int = 8
    #: fill the parts of a plane hidden behind other planes (the floor under a bed, the wall behind
    #: a wardrobe): within the support's convex hull, where another plane lies up to this far in
    #: front of it and none behind it (an opening the cameras saw through), or where furniture up to
    #: this far in front shadows it from most keyframe cameras (the wall under a desk; a wall is then
    #: also closed down to the floor and up to the ceiling), metres; 0 = off. A ceiling is also
    #: filled over the floor's outline where that joins its support and nothing was seen above it
    fill_hidden_m: float = 1.5
    #: gaps up to about this wide between parts of a floor's, a ceiling's or a wall's support are closed
    #: where the cameras saw nothing behind them (a strip beside a door that no camera saw: the tracking
    #: merged those parts into one plane, TrackConfig.gap_room_max_m), metres; 0 = off (with fill_hidden_m)
    bridge_room_gaps_m: float = 0.5
    #: disconnected parts of a plane's support (a floor on both sides of a bed) are meshed when at
    #: least this large, square metres; the largest part always is
    min_part_area_m2: float = 0.15
    #: outline edges within this angle of the plane's dominant direction (or its right angle)
    #: are made exactly parallel to it, degrees
    regularise_angle_deg: float = 12.0
    #: most vertices of a plane's outer boundary (the tolerance grows until it fits)
    max_polygon_vertices: int = 16
    #: outline edges this close to a neighbouring plane's intersection line are moved onto it, metres
    #: (at most a quarter of the polygon's smaller extent): a wall's support often stops 10-25 cm short
    #: of a corner, where stereo holes or furniture leave the last strip unseen
    snap_distance_m: float = 0.25
    #: ... and edges that run beyond the line (through the neighbour) within this, metres: moving them
    #: back removes seen support (a wall running on into a recess behind its neighbour's plane)
    snap_through_m: float = 0.10
    #: only planes at least this far from parallel are snapped to each other, degrees
    snap_min_angle_deg: float = 30.0
    #: margin around each plane's texture, texels
    texture_padding_px: int = 2
    #: gap between charts in the single-texture atlas, texels
    atlas_padding_px: int = 4
    #: largest side of the single-texture atlas, pixels (it is scaled down beyond)
    max_atlas_px: int = 8192
    #: a texel counts as seen by a view when it is at most this far behind the rendered
    #: plane depth (and the sensor depth, when there is one), metres (plus 1 % of the depth)
    occlusion_tolerance_m: float = 0.03
    #: view weights are raised to this power before blending: higher = closer to best-view-only
    blend_power: float = 4.0
    #: views that see a texel at a grazing angle (cosine below this) are not used
    min_view_cosine: float = 0.15
    #: weights fade to zero within this fraction of the image width of the image border and of
    #: depth discontinuities, which hides seams
    feather_fraction: float = 0.06
    #: per-view colour gains from overlaps (exposure / white balance compensation)
    exposure_compensation: bool = True


@dataclass
class ReconConfig:
    """Everything one reconstruction run needs."""

    #: depth | mvs | neural | auto
    geometry: str = "auto"
    #: cpu | cuda
    device: str = "cpu"
    #: auto | motion | all | photos: which frames become keyframes (core/geometry/keyframes.py); photos = every
    #: frame, as a set of still photos (mvs: stereo partners from the whole set); auto = photos for a set of
    #: still photos (COLMAP, transforms.json), the motion rule below for videos
    keyframe_mode: str = "auto"
    #: a frame becomes a keyframe after moving this far from the last one, metres
    keyframe_translation_m: float = 0.1
    #: ... or turning this much, degrees
    keyframe_rotation_deg: float = 15.0
    #: keyframes per fragment
    fragment_keyframes: int = 9
    #: finest voxel size, metres
    voxel_size_m: float = 0.04
    #: depth range of the fragment volume, metres; None = 5.0 for depth input (a structured-light sensor's working range),
    #: 6.0 for the mvs backend (its planar densification recovers far textureless walls), 3.0 for neural
    max_depth_m: float | None = None
    #: TSDF truncation distance, in voxels (the paper's 3 voxels = 12 cm at 4 cm)
    tsdf_truncation_voxels: float = 3.0
    #: read at most this many frames of the sequence (None = all)
    max_frames: int | None = None
    #: mvs: estimate the room's wall direction once, from the line segments of frames spread over the whole
    #: sequence, for the fragments whose own keyframes show no clear direction (core/geometry/mvs_lines.py)
    room_wall_direction: bool = True
    #: ... from at most this many frames
    room_direction_frames: int = 48
    #: mvs: CPU threads its plane sweeps run in, one reference keyframe each (the depth maps are the same
    #: for any number); None = one per core, at most 4
    sweep_threads: int | None = None
    #: neural: full | no_plane_branch | no_voting_branch (the paper's clustering ablations, core/neural/backend.py)
    neural_variant: str = "full"
    detect: DetectConfig = field(default_factory=DetectConfig)
    photo_refine: PhotoRefineConfig = field(default_factory=PhotoRefineConfig)
    edge_refine: EdgeRefineConfig = field(default_factory=EdgeRefineConfig)
    far_walls: FarWallConfig = field(default_factory=FarWallConfig)
    track: TrackConfig = field(default_factory=TrackConfig)
    mesh: MeshConfig = field(default_factory=MeshConfig)

    def resolved_max_depth_m(self, backend: str) -> float:
        """The volume's depth range for a backend ('depth', 'mvs' or 'neural')."""
        if self.max_depth_m is not None:
            return float(self.max_depth_m)
        return {"depth": 5.0, "mvs": 6.0}.get(backend, 3.0)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)
