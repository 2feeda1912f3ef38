"""The incremental reconstruction loop: one update per fragment.

    reconstructor = Reconstructor(config)
    for update in reconstructor.run(sequence):
        ...                              # show update.planes, update.added, ...
    result = reconstructor.result        # also valid after a cancel or a KeyboardInterrupt

Per fragment (``config.fragment_keyframes`` consecutive keyframes; the tail one is shorter):
  geometry  the backend's sparse TSDF volume (depth: fuse the depth maps; mvs: plane-sweep
            depth from the RGB keyframes, a keyframe without a partner among them also matched
            against the previous fragment's last three, then fuse at <= 640 px; on a set of still
            photos every photo's depth is computed once, before the first fragment, with partners
            from the whole set), clipped to the fragment box, and the surface points on its zero
            crossing (core.geometry)
  detect    plane instances of the fragment (core.detect.planes.detect_fragment_planes)
  track     matching and fusion into the global plane map (core.track.plane_map.PlaneMap)
Frames are streamed: poses decide keyframes (every photo of a set of still photos), and only
keyframes are loaded.
The work per fragment depends on the fragment, not on how large the map already is
(apart from the tracker's own matching).
"""

from __future__ import annotations

import copy
import logging
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Iterator

import numpy as np

from .config import ReconConfig
from .errors import CancelledError, InputError, PlanarReconError
from .geometry.fragments import FragmentBounds, fragment_bounds
from .geometry.keyframes import KeyframeSelector, is_photo_set_mode, select_keyframes, sequence_keyframe_thresholds
from .geometry.mvs_lines import sequence_wall_yaw_deg as room_wall_yaw_deg
from .geometry.surface import surface_points
from .geometry.tsdf import DepthView, SparseVolume, integrate_tsdf
from .io.frames import Frame, FrameSequence
from .planes import Plane

logger = logging.getLogger(__name__)

#: a map plane with less than this share of its support voxels measured (the rest inferred by the far-wall
#: search) counts as inferred: on the mvs backend it does not guide the stereo layout fills of later
#: fragments, and the far-wall search may extend it
_MIN_MEASURED_SHARE = 0.5

GEOMETRY_BACKENDS = ("depth", "mvs", "neural", "auto")
#: mvs on a set of still photos: partners farther than this score less (core.geometry.mvs.MvsConfig)
PHOTO_SET_MAX_BASELINE_M = 0.8
#: stages timed per fragment, milliseconds
STAGES = ("load", "geometry", "detect", "track")


@dataclass
class FragmentUpdate:
    """What one fragment changed. ``planes`` is a snapshot of the whole map after this fragment."""

    fragment_index: int
    #: frame indices (into the sequence) of this fragment's keyframes
    keyframe_indices: list[int]
    #: frames of the sequence read so far, and in all
    frames_done: int
    frames_total: int
    planes: list[Plane]
    added: list[int]
    updated: list[int]
    removed: list[int]
    #: per stage ('load', 'geometry', 'detect', 'track') and 'total', milliseconds
    timings_ms: dict[str, float]
    #: surface points handed to detection, and planes detected in this fragment
    n_surface_points: int = 0
    n_fragment_planes: int = 0
    #: the fragment's surface points handed to detection: (N, 3) float32 world metres, unit normals, weights
    surface_points: np.ndarray | None = None
    surface_normals: np.ndarray | None = None
    surface_weights: np.ndarray | None = None
    #: warnings about this fragment (no valid depth, no planes, ...)
    messages: list[str] = field(default_factory=list)
    bounds: FragmentBounds | None = None


@dataclass
class ReconstructionResult:
    """The global plane map and how it was made (planes as the map labelled them)."""

    planes: list[Plane]
    keyframe_indices: list[int]
    world_from_input: np.ndarray
    config: ReconConfig
    #: total_ms (wall time of the run, the caller's time between updates included), engine_ms (sum of
    #: the stages), stages_ms (per stage), per_keyframe_ms (per stage, and 'total' = engine_ms /
    #: keyframes), keyframes, fragments, frames_read, frames_total
    timings: dict[str, Any]
    backend: str = ""
    sequence_name: str = ""
    cancelled: bool = False
    #: True when every frame of the sequence was processed
    complete: bool = False
    warnings: list[str] = field(default_factory=list)


def resolve_backend(requested: str, has_depth: bool) -> str:
    """The geometry backend to run: 'depth' or 'mvs' (PlanarReconError/InputError otherwise)."""
    name = (requested or "auto").lower()
    if name not in GEOMETRY_BACKENDS:
        raise PlanarReconError(f"unknown geometry backend {requested!r}; choose one of {', '.join(GEOMETRY_BACKENDS)}")
    if name == "neural":
        try:
            from .neural.backend import require_weights
        except ImportError as exc:
            raise PlanarReconError(f"geometry backend 'neural' is not available yet in this build ({exc}); use "
                                   "'depth' (input with depth) or 'mvs' (RGB only), or 'auto'") from exc
        require_weights()  # PlanarReconError naming what is missing
        return "neural"
    if name == "auto":
        return "depth" if has_depth else "mvs"
    return name


def resolve_device(requested: str) -> str:
    """'cpu' or 'cuda' (PlanarReconError when CUDA is asked for but torch has none)."""
    import torch

    name = (requested or "cpu").lower()
    if name.startswith("cuda"):
        if not torch.cuda.is_available():
            raise PlanarReconError(f"device {requested!r} requested but this torch build has no usable CUDA; "
                                   "use --device cpu")
        return name
    if name != "cpu":
        raise PlanarReconError(f"unknown device {requested!r}; choose cpu or cuda")
    return "cpu"


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        import torch

        torch.cuda.synchronize()


def _depth_views(frames: list[Frame]) -> list[DepthView]:
    """The depth maps of the keyframes (frames without depth are left out)."""
    views = []
    for f in frames:
        if f.depth_m is None:
            continue
        K = f.K_depth
        if K is None:
            if f.depth_m.shape[:2] != f.color.shape[:2]:
                raise InputError(f"frame {f.name}: depth is {f.depth_m.shape[1]}x{f.depth_m.shape[0]} but no depth "
                                 "intrinsics were given and the color image differs in size")
            K = f.K_color
        views.append(DepthView(np.asarray(f.depth_m, np.float32), np.asarray(K, np.float64), f.pose))
    return views


def _mvs_views(frames: list[Frame], device: str, max_depth_m: float,
               room_wall_yaw_deg: float | None = None, room_planes: tuple = (),
               previous: list = (), sweep_threads: int | None = None) -> tuple[list[DepthView], list]:
    """Plane-sweep depth (core.geometry.mvs) of the keyframes, as depth views at most 640 px wide (their
    intrinsics scaled from the colour's), and the last keyframes with their depth as StereoViews for the
    next fragment's stereo (``previous`` are the ones this fragment was lent; ``sweep_threads``: see
    ReconConfig)."""
    try:
        from .geometry.mvs import StereoView, estimate_depth_maps
    except ImportError as exc:
        raise PlanarReconError(f"the 'mvs' geometry backend is not available in this build ({exc})") from exc

    config = _mvs_config(room_wall_yaw_deg, room_planes, sweep_threads)
    depths = estimate_depth_maps([f.color for f in frames], [f.K_color for f in frames], [f.pose for f in frames],
                                 device=device, max_depth_m=max_depth_m, config=config, previous=previous)
    views = [_depth_view(d, f.color.shape, f.K_color, f.pose) for d, f in zip(depths, frames)]
    keep = max(0, int(config.previous_keyframes))
    lend = [StereoView(f.color, np.asarray(f.K_color, np.float64), np.asarray(f.pose, np.float64), v.depth_m)
            for f, v in list(zip(frames, views))[len(frames) - keep:]] if keep else []
    return views, lend


def _mvs_config(room_wall_yaw_deg: float | None, room_planes: tuple, sweep_threads: int | None):
    from .geometry.mvs import MvsConfig

    # the stereo works at 160 px; its depth maps come back at most 640 px wide for the TSDF (a 4K or
    # 12 MP photo costs what a 640 px one does, and the 4 cm voxels need no more)
    return MvsConfig(room_wall_yaw_deg=room_wall_yaw_deg, room_planes=room_planes, output_width_px=640,
                     sweep_workers=max(0, int(sweep_threads or 0)))


def _depth_view(depth_m: np.ndarray, color_shape: tuple, K_color: np.ndarray, pose: np.ndarray) -> DepthView:
    """A stereo depth map as a DepthView: the colour's intrinsics scaled to the depth map's size."""
    from .io.scannet import scale_intrinsics

    h, w = color_shape[:2]
    K = scale_intrinsics(np.asarray(K_color, np.float64), (w, h), (depth_m.shape[1], depth_m.shape[0]))
    return DepthView(np.asarray(depth_m, np.float32), K, pose)


def _photo_set_views(sequence: FrameSequence, keyframes: list[int], device: str, max_depth_m: float,
                     room_wall_yaw_deg: float | None, sweep_threads: int | None,
                     cancel: Callable[[], bool] | None = None,
                     progress: Callable[[str, float], None] | None = None) -> dict[int, DepthView]:
    """mvs on a set of still photos: plane-sweep depth of every photo, {frame index: DepthView}.

    A set of photos is not a stream: each photo's stereo partners are chosen from the whole set (by
    view overlap and baseline, core.geometry.mvs.select_neighbours), so photos taken turning on one
    spot, which have millimetres of baseline among themselves, match the photos taken from the other
    spots. The photos are loaded at most 640 px wide (the stereo's 160 px and its 640 px output need no
    more; a 12 MP set would not fit in memory); the depth maps then feed the fragments' volumes.
    ``cancel()`` is asked between photos while they load and during the stereo (CancelledError);
    ``progress(step, fraction)`` is told what is done: "loading the photos", then "stereo of the
    photos", each with the fraction of it done (0-1)."""
    try:
        from .geometry.mvs import estimate_depth_maps, one_image_size
    except ImportError as exc:
        raise PlanarReconError(f"the 'mvs' geometry backend is not available in this build ({exc})") from exc
    import cv2

    from .io.scannet import scale_intrinsics

    def told(step: str, fraction: float) -> None:
        if progress is not None:
            progress(step, fraction)

    colors, Ks, poses = [], [], []
    for count, i in enumerate(keyframes):
        if cancel is not None and cancel():
            raise CancelledError("cancelled while loading the photos")
        told("loading the photos", count / len(keyframes))
        f = sequence.frame(i)
        h, w = f.color.shape[:2]
        color, K = f.color, np.asarray(f.K_color, np.float64)
        if max(w, h) > 640:  # the longer side: a portrait photo comes out as small as a landscape one
            size = (max(8, int(round(w * 640 / max(w, h)))), max(8, int(round(h * 640 / max(w, h)))))
            color = cv2.resize(f.color, size, interpolation=cv2.INTER_AREA)
            K = scale_intrinsics(K, (w, h), size)
        colors.append(color)
        Ks.append(K)
        poses.append(np.asarray(f.pose, np.float64))
    colors, Ks, poses = one_image_size(colors, Ks, poses)  # the stereo matches one image size
    config = _mvs_config(room_wall_yaw_deg, (), sweep_threads)
    config.max_baseline_m = PHOTO_SET_MAX_BASELINE_M
    depths = estimate_depth_maps(colors, Ks, poses, device=device, max_depth_m=max_depth_m, config=config,
                                 cancel=cancel, progress=lambda f: told("stereo of the photos", f))
    told("stereo of the photos", 1.0)
    return {i: _depth_view(d, c.shape, K, T) for i, d, c, K, T in zip(keyframes, depths, colors, Ks, poses)}


def _photo_refined(planes: list, frames: list[Frame], config: Any, edge_config: Any = None) -> list:
    """The fragment's planes moved along their normals to where its keyframes agree best
    (core.detect.photo_refine; RGB-only input, whose plane offsets come from coarse stereo); then the
    walls without texture, to their strongest edges with the floor and the ceiling, and the ceiling to
    the walls' top edges (core.detect.edge_refine, when ``edge_config`` is enabled).
    Planes of another type (from a caller's own detector) pass through unchanged."""
    from .detect.photo_refine import prepare_views, refine_plane_offsets
    from .detect.planes import FragmentPlane

    if not all(isinstance(p, FragmentPlane) for p in planes):
        return planes
    colors, Ks, poses = [f.color for f in frames], [f.K_color for f in frames], [f.pose for f in frames]
    refined, report = refine_plane_offsets(planes, prepare_views(colors, Ks, poses, config.max_width_px), config)
    moved = [r.shift_m for r in report if r.shift_m != 0.0]
    if moved:
        logger.info("photometric refinement moved %d of %d planes (by %s cm)", len(moved), len(planes),
                    ", ".join(f"{100 * s:+.0f}" for s in moved))
    if edge_config is not None and edge_config.enabled and all(np.asarray(c).ndim == 3 for c in colors):
        from .detect.edge_refine import prepare_colour_views, refine_wall_offsets

        views = prepare_colour_views(colors, Ks, poses, config.max_width_px)
        refined, edges = refine_wall_offsets(refined, views, edge_config, skip=[r.points > 0 for r in report])
        moved = [r.shift_m for r in edges if r.shift_m != 0.0]
        if moved:
            logger.info("edge refinement moved %d walls or ceilings (by %s cm)", len(moved),
                        ", ".join(f"{100 * s:+.0f}" for s in moved))
    return refined


def _default_detector() -> Callable:
    from .detect.planes import detect_fragment_planes

    return detect_fragment_planes


def _default_plane_map(voxel_size_m: float, track_config: Any, backend: str = "depth") -> Any:
    from .track.plane_map import PlaneMap

    plane_map = PlaneMap(voxel_size_m, track_config)
    if track_config.uses_learned_tracking(backend):
        from .track.learned import SHIPPED_MATCHER, LearnedMatcher

        # the backend's default falls back to the geometric rule in a build without the weights;
        # an explicit request for learned tracking does not
        if track_config.learned_tracking or SHIPPED_MATCHER.is_file():
            plane_map.matcher = LearnedMatcher.load()
    return plane_map


def _ids(changes: Any, name: str) -> list[int]:
    if changes is None:
        return []
    value = changes.get(name, []) if isinstance(changes, dict) else getattr(changes, name, [])
    return [int(i) for i in (value or [])]


def _snapshot(planes: list[Plane]) -> list[Plane]:
    """Shallow copies (arrays shared, lists copied) so later map changes do not alter a snapshot."""
    out = []
    for p in planes:
        q = copy.copy(p)
        q.fragments_seen = list(p.fragments_seen)
        out.append(q)
    return out


class Reconstructor:
    """Incremental PlanarRecon: ``run(sequence)`` yields a FragmentUpdate per fragment.

    ``detector`` / ``plane_map`` replace core.detect's ``detect_fragment_planes`` and
    core.track's ``PlaneMap(voxel_size_m, config.track)`` (for tests and experiments).
    """

    def __init__(self, config: ReconConfig | None = None, *, detector: Callable | None = None,
                 plane_map: Any = None):
        self.config = config or ReconConfig()
        self._detector = detector
        self._plane_map_arg = plane_map
        self.plane_map: Any = None
        self.backend = ""
        self.device = ""
        self._reset(None)

    # -------------------------------------------------------------------------------- state

    def _reset(self, sequence: FrameSequence | None) -> None:
        self.keyframe_indices: list[int] = []
        #: the keyframe rule of the run, in words ("every photo", "moved 0.1 m or turned 15 deg")
        self.keyframe_rule = ""
        #: mvs: the previous fragment's last keyframes with their depth, stereo neighbours of the next fragment
        self._lent_views: list = []
        #: True when the sequence is taken as a set of still photos (keyframe mode photos, or auto on still photos)
        self.photo_set = False
        #: mvs on a photo set: every photo's depth, from partners in the whole set ({frame index: DepthView})
        self._photo_views: dict[int, DepthView] | None = None
        self.warnings: list[str] = []
        self.stage_ms = {s: 0.0 for s in STAGES}
        #: per fragment: keyframes, milliseconds per stage and in total, map size after it
        self.fragment_timings: list[dict[str, float]] = []
        self.n_fragments = 0
        #: mvs: the room's wall direction from the whole sequence (degrees), None = unknown
        self.room_wall_yaw_deg: float | None = None
        self.frames_done = 0
        self.frames_total = 0
        self.cancelled = False
        self.complete = False
        self._t_start: float | None = None
        self._t_end: float | None = None
        self._sequence_name = getattr(sequence, "name", "") if sequence is not None else ""
        self._world_from_input = (np.asarray(getattr(sequence, "world_from_input", np.eye(4)), float)
                                  if sequence is not None else np.eye(4))

    def _warn(self, message: str, update_messages: list[str] | None = None) -> None:
        logger.warning(message)
        self.warnings.append(message)
        if update_messages is not None:
            update_messages.append(message)

    def _room_planes(self) -> tuple:
        """(normal, offset) of the map's walls, floors and ceilings so far (world frame); not those
        mostly inferred by the far-wall search (a wall placed by its top edge from afar), which would
        otherwise steer the stereo's fills of later fragments onto themselves."""
        inferred = self._inferred_plane_ids()
        return tuple((np.asarray(p.normal, float), float(p.offset)) for p in self._planes()
                     if p.label in ("wall", "floor", "ceiling") and int(p.id) not in inferred)

    def _inferred_plane_ids(self) -> frozenset:
        """Ids of the map planes with under _MIN_MEASURED_SHARE of their support measured (empty for a
        caller's own map without ``measured_fractions``)."""
        shares = getattr(self.plane_map, "measured_fractions", dict)()
        return frozenset(k for k, share in shares.items() if share < _MIN_MEASURED_SHARE)

    def _planes(self) -> list[Plane]:
        return list(self.plane_map.planes()) if self.plane_map is not None else []

    @property
    def result(self) -> ReconstructionResult:
        """The map built so far (copies of the map's planes) and the run's timings."""
        planes = _snapshot(self._planes())
        end = self._t_end if self._t_end is not None else time.perf_counter()
        total_ms = 1000.0 * (end - self._t_start) if self._t_start is not None else 0.0
        nk = len(self.keyframe_indices)
        engine_ms = sum(self.stage_ms.values())
        per_kf = {s: (v / nk if nk else 0.0) for s, v in self.stage_ms.items()}
        per_kf["total"] = engine_ms / nk if nk else 0.0
        timings = {
            "total_ms": total_ms,
            "engine_ms": engine_ms,
            "stages_ms": dict(self.stage_ms),
            "per_keyframe_ms": per_kf,
            "keyframes": nk,
            "keyframe_rule": self.keyframe_rule,
            "fragments": self.n_fragments,
            "per_fragment": [dict(f) for f in self.fragment_timings],
            "frames_read": self.frames_done,
            "frames_total": self.frames_total,
        }
        return ReconstructionResult(planes=planes, keyframe_indices=list(self.keyframe_indices),
                                    world_from_input=self._world_from_input.copy(), config=self.config,
                                    timings=timings, backend=self.backend, sequence_name=self._sequence_name,
                                    cancelled=self.cancelled, complete=self.complete, warnings=list(self.warnings))

    # -------------------------------------------------------------------------------- loop

    def run(self, sequence: FrameSequence, cancel: Callable[[], bool] | None = None,
            progress: Callable[[str, float], None] | None = None) -> Iterator[FragmentUpdate]:
        """Stream the sequence and yield one FragmentUpdate per fragment.

        ``cancel()`` is checked before every frame and between fragments; when it returns True
        the loop stops cleanly (the unfinished fragment is dropped) and ``result`` keeps the
        map built so far, with ``result.cancelled`` set. ``progress(step, fraction)`` is told about
        the work that comes before the first fragment and takes long: a photo set's stereo ("loading
        the photos", "stereo of the photos", each with the fraction done, 0-1); the fragments
        themselves report through their updates (``frames_done``).
        """
        cfg = self.config
        self._reset(sequence)
        self.backend = resolve_backend(cfg.geometry, bool(sequence.has_depth))
        if self.backend == "depth" and not sequence.has_depth:
            raise InputError("geometry backend 'depth' needs depth images but this sequence has none; "
                             "use --geometry mvs or auto", getattr(sequence, "scene_dir", sequence.name))
        self.device = resolve_device(cfg.device)
        self.plane_map = self._plane_map_arg if self._plane_map_arg is not None else \
            _default_plane_map(cfg.voxel_size_m, cfg.track, self.backend)
        detector = self._detector or _default_detector()

        n = len(sequence)
        if cfg.max_frames is not None:
            n = min(n, max(0, int(cfg.max_frames)))
        self.frames_total = n
        if n == 0:
            raise InputError("the sequence has no frames with a valid pose",
                             getattr(sequence, "scene_dir", sequence.name))
        poses = np.asarray(sequence.poses, dtype=np.float64)
        translation_m, rotation_deg = sequence_keyframe_thresholds(sequence, cfg.keyframe_mode,
                                                                   cfg.keyframe_translation_m, cfg.keyframe_rotation_deg)
        selector = KeyframeSelector(translation_m, rotation_deg)
        if (translation_m, rotation_deg) == (0.0, 0.0):
            self.keyframe_rule = "every photo" if is_photo_set_mode(cfg.keyframe_mode, getattr(
                sequence, "still_photos", False)) else "every frame"
        else:
            self.keyframe_rule = f"moved {translation_m:g} m or turned {rotation_deg:g} deg"
        logger.info("keyframes: %s", self.keyframe_rule)
        self._t_start = time.perf_counter()
        if self.backend == "mvs" and cfg.room_wall_direction:
            t0 = time.perf_counter()
            self.room_wall_yaw_deg = room_wall_yaw_deg(sequence, n, cfg.room_direction_frames)
            self.stage_ms["geometry"] += 1000.0 * (time.perf_counter() - t0)
            logger.info("room wall direction: %s", "unclear" if self.room_wall_yaw_deg is None
                        else f"{self.room_wall_yaw_deg:.1f} deg")
        self.photo_set = is_photo_set_mode(cfg.keyframe_mode, getattr(sequence, "still_photos", False))
        if self.backend == "mvs" and self.photo_set:
            # a set of photos: every photo's depth first, with partners from the whole set (cancellable)
            keys = select_keyframes(poses[:n], translation_m, rotation_deg)
            logger.info("stereo of the %d photos, partners from the whole set", len(keys))
            t0 = time.perf_counter()
            try:
                self._photo_views = _photo_set_views(sequence, keys, self.device, cfg.resolved_max_depth_m("mvs"),
                                                     self.room_wall_yaw_deg, cfg.sweep_threads, cancel, progress)
            except CancelledError:
                self._cancel(0)
                self._t_end = time.perf_counter()
                return
            self.stage_ms["geometry"] += 1000.0 * (time.perf_counter() - t0)
        pending: list[Frame] = []
        pending_idx: list[int] = []
        load_ms = 0.0
        try:
            for i in range(n):
                if cancel is not None and cancel():
                    self._cancel(len(pending))
                    return
                self.frames_done = i + 1
                if not selector.feed(i, poses[i]):
                    continue
                t0 = time.perf_counter()
                pending.append(sequence.frame(i))
                pending_idx.append(i)
                self.keyframe_indices.append(i)
                load_ms += 1000.0 * (time.perf_counter() - t0)
                if len(pending) == cfg.fragment_keyframes:
                    update = self._process_fragment(pending, pending_idx, load_ms, detector)
                    pending, pending_idx, load_ms = [], [], 0.0
                    yield update
                    if cancel is not None and cancel():
                        self._cancel(0)
                        return
            if pending:
                if self.n_fragments == 0:
                    self._warn(f"only {len(pending)} keyframe(s) in the whole sequence (fewer than one fragment of "
                               f"{cfg.fragment_keyframes}); processing them as one fragment")
                update = self._process_fragment(pending, pending_idx, load_ms, detector)
                pending, pending_idx = [], []
                yield update
            if len(self.keyframe_indices) == 1:
                self._warn("the camera never moved more than "
                           f"{translation_m:g} m or turned more than {rotation_deg:g} deg: "
                           "a single keyframe was used")
            self.complete = True
        finally:
            # stopped early (cancel, Ctrl-C, an error): the unfinished fragment's keyframes were never fused
            if pending_idx and not self.complete:
                del self.keyframe_indices[-len(pending_idx):]
            self._photo_views = None  # the photo set's depth maps (up to 200 at 640 px) are fused by now
            self._t_end = time.perf_counter()

    def _neural_fragment(self, frames: list[Frame], max_depth: float, timings: dict[str, float]):
        """The 'neural' backend on one fragment: (fragment planes, surface points, normals, weights,
        bounds); the network's time is 'geometry', its clustering 'detect' (core.neural.backend)."""
        if getattr(self, "_neural", None) is None or self._neural_device != self.device:
            from .neural.backend import NeuralBackend

            self._neural = NeuralBackend(device=self.device, variant=self.config.neural_variant)
            self._neural_device = self.device
        det = self._neural.detect(frames, max_depth_m=max_depth)
        timings["detect"] = det.timings_ms.get("cluster", 0.0)
        sizes = [(f.color.shape[1], f.color.shape[0]) for f in frames]
        bounds = fragment_bounds(np.stack([f.pose for f in frames]), [f.K_color for f in frames], sizes, max_depth,
                                 float(self.config.voxel_size_m))
        return det.planes, det.points, det.normals, det.weights, bounds

    def _cancel(self, dropped_keyframes: int) -> None:
        self.cancelled = True
        msg = f"cancelled after {self.frames_done} of {self.frames_total} frames, {self.n_fragments} fragment(s)"
        if dropped_keyframes:
            msg += f"; the unfinished fragment ({dropped_keyframes} keyframe(s)) was dropped"
        logger.info(msg)

    def _with_far_walls(self, fragment_planes: list, frames: list[Frame], views: list[DepthView], index: int) -> list:
        """The fragment's planes plus the walls its colour images show where its depth maps have none
        (core.detect.far_walls): beyond a depth sensor's range, or in the stereo's holes (mvs backend,
        ``FarWallConfig.for_stereo``); ``views`` are the frames' depth views, in order."""
        from .detect.far_walls import find_far_walls
        from .detect.planes import FragmentPlane

        stereo = self.backend != "depth"
        with_depth = list(frames) if stereo else [f for f in frames if f.depth_m is not None]
        if len(with_depth) != len(views) or not all(isinstance(p, FragmentPlane) for p in fragment_planes):
            return fragment_planes             # planes of a caller's own detector pass through
        config = self.config.far_walls.for_stereo() if stereo else self.config.far_walls
        map_planes = [p for p in self._planes() if hasattr(p, "normal") and hasattr(p, "points")]
        planes, found = find_far_walls(fragment_planes, map_planes, [f.color for f in with_depth],
                                       [f.K_color for f in with_depth], [v.depth_m for v in views],
                                       [v.K for v in views], [v.pose_c2w for v in views],
                                       float(self.config.voxel_size_m), config, self.config.edge_refine,
                                       self._inferred_plane_ids())
        where = "where the stereo found no depth" if stereo else "past the depth maps' range"
        for wall in found:
            logger.info("fragment %d: %s %.2f m beyond the cameras, %s, from its top edge (contrast %.0f, "
                        "%d points)", index, "a known wall extended" if wall["known"] else "a wall",
                        wall["distance_m"], where, wall["contrast"], wall["points"])
        return planes

    def _overrule_inferred(self, views: list[DepthView]) -> tuple[list[int], list[int]]:
        """Drop the map's support that far walls inferred along depthless rays where this fragment's
        depth maps see through it (core.track.free_space). Returns (ids changed, ids removed)."""
        from .track.free_space import seen_through

        drop = getattr(self.plane_map, "drop_seen_through", None)    # a caller's own map may not have it
        if drop is None:
            return [], []
        fw = self.config.far_walls
        centres = np.stack([v.pose_c2w[:3, 3] for v in views])
        reach = max(float(np.nan_to_num(v.depth_m).max()) for v in views)
        if not reach > 0:
            return [], []

        def test(points_m: np.ndarray) -> np.ndarray:
            return seen_through(points_m, [v.depth_m for v in views], [v.K for v in views],
                                [v.pose_c2w for v in views], fw.overrule_margin_m, fw.overrule_rel_tol,
                                fw.overrule_min_views)

        return drop(test, (centres.min(0) - reach, centres.max(0) + reach))

    def _process_fragment(self, frames: list[Frame], frame_indices: list[int], load_ms: float,
                          detector: Callable) -> FragmentUpdate:
        cfg = self.config
        index = self.n_fragments
        messages: list[str] = []
        timings = {s: 0.0 for s in STAGES}
        timings["load"] = load_ms
        vs = float(cfg.voxel_size_m)
        max_depth = cfg.resolved_max_depth_m(self.backend)

        # geometry: per-keyframe depth -> sparse TSDF volume -> surface points
        t0 = time.perf_counter()
        neural_planes = None
        if self.backend == "neural":
            views = []
            neural_planes, points, normals, weights, bounds = self._neural_fragment(frames, max_depth, timings)
        elif self.backend == "depth":
            views = _depth_views(frames)
        elif self._photo_views is not None:
            views = [self._photo_views[i] for i in frame_indices if i in self._photo_views]
        else:
            views, self._lent_views = _mvs_views(frames, self.device, max_depth, self.room_wall_yaw_deg,
                                                 self._room_planes(), self._lent_views,
                                                 sweep_threads=cfg.sweep_threads)
        if neural_planes is not None:
            pass
        elif views:
            sizes = [(v.depth_m.shape[1], v.depth_m.shape[0]) for v in views]
            bounds = fragment_bounds(np.stack([v.pose_c2w for v in views]), [v.K for v in views], sizes, max_depth, vs)
            volume = integrate_tsdf(views, vs, cfg.tsdf_truncation_voxels * vs, max_depth, bounds, self.device)
        else:
            bounds = None
            volume = SparseVolume.empty(vs, cfg.tsdf_truncation_voxels * vs)
        if neural_planes is None:
            points, normals, weights = surface_points(volume, self.device)
        _sync(self.device)
        timings["geometry"] = 1000.0 * (time.perf_counter() - t0) - timings["detect"]

        added: list[int] = []
        updated: list[int] = []
        removed: list[int] = []
        n_frag_planes = 0
        if len(points) == 0:
            what = "surface voxels" if neural_planes is not None else \
                ("valid depth" if volume.is_empty else "surface points")
            self._warn(f"fragment {index} (frames {frame_indices[0]}-{frame_indices[-1]}): no {what} within "
                       f"{max_depth:g} m; nothing to detect", messages)
        else:
            t0 = time.perf_counter()
            if neural_planes is not None:
                fragment_planes = neural_planes          # clustered by the backend (timed as 'detect')
            else:
                fragment_planes = detector(points, normals, weights, vs, cfg.detect)
                if self.backend == "mvs" and cfg.photo_refine.enabled and fragment_planes:
                    fragment_planes = _photo_refined(fragment_planes, frames, cfg.photo_refine, cfg.edge_refine)
                # not for a set of photos: its stereo views need not be the fragment's keyframes
                if cfg.far_walls.enabled and fragment_planes and (self.backend == "depth" or (
                        self.backend == "mvs" and cfg.far_walls.on_stereo and self._photo_views is None)):
                    fragment_planes = self._with_far_walls(fragment_planes, frames, views, index)
                timings["detect"] = 1000.0 * (time.perf_counter() - t0)
            n_frag_planes = len(fragment_planes)
            if n_frag_planes == 0:
                self._warn(f"fragment {index} (frames {frame_indices[0]}-{frame_indices[-1]}): no planes detected in "
                           f"{len(points)} surface points", messages)
            else:
                t0 = time.perf_counter()
                changes = self.plane_map.integrate(fragment_planes, index)
                timings["track"] = 1000.0 * (time.perf_counter() - t0)
                added, updated, removed = _ids(changes, "added"), _ids(changes, "updated"), _ids(changes, "removed")
            if self.backend == "depth" and views:
                t0 = time.perf_counter()
                changed, dropped = self._overrule_inferred(views)
                timings["track"] += 1000.0 * (time.perf_counter() - t0)
                updated = sorted((set(updated) | (set(changed) - set(added))) - set(dropped))
                removed = sorted(set(removed) | (set(dropped) - set(added)))
                added = [i for i in added if i not in dropped]

        for s in STAGES:
            self.stage_ms[s] += timings[s]
        timings["total"] = sum(timings[s] for s in STAGES)
        snapshot = _snapshot(self._planes())
        self.fragment_timings.append({"keyframes": len(frame_indices), **{f"{k}_ms": round(v, 2) for k, v in timings.items()},
                                      "map_planes": len(snapshot)})
        self.n_fragments += 1
        return FragmentUpdate(fragment_index=index, keyframe_indices=list(frame_indices),
                              frames_done=self.frames_done, frames_total=self.frames_total,
                              planes=snapshot, added=added, updated=updated, removed=removed,
                              timings_ms=timings, n_surface_points=int(len(points)),
                              n_fragment_planes=n_frag_planes, surface_points=points, surface_normals=normals,
                              surface_weights=weights, messages=messages, bounds=bounds)
