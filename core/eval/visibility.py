"""Which GT surface samples the capture observed: the visibility crop of the GT.

A synthetic scene's GT mesh holds the whole room, also what the camera never saw
(the far side of a short walk, surfaces behind furniture). ScanNet's GT is built
from the scan itself, so only observed surface exists there. To score a synthetic
scene the same way, a GT sample point with plane id k counts as *observed* when,
in at least one frame, it

* lies in front of the camera (camera z > 0, and z <= ``max_depth_m`` when given),
* projects inside the image, and
* lands on a pixel whose GT instance mask (``gt/instance/N.png``) holds id k.

The id test handles occlusion: a point hidden behind another plane lands on that
plane's id. Because a plane is flat, the pixel's own ray meets plane k within the
pixel's footprint of the point, so the test is exact up to one pixel.

Conventions: poses are camera-to-world 4x4 (``pose/N.txt``), OpenCV camera axes
(x right, y down, z forward), world metres. Pixel coordinates are continuous with
the origin at the upper-left image corner, so the upper-left pixel's centre is
(0.5, 0.5) and a point at (u, v) lies in pixel (column floor(u), row floor(v)).
Masks are uint16 (uint8 accepted), aligned with the color images; 0 = non-planar
or nothing. The color intrinsics are scaled when the masks have another size than
the color images.

The loop runs over frames only; each frame tests the points no earlier frame has
seen yet, in chunks, with vectorised numpy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..io.images import check_image_complete, describe_array_type, image_size, read_file_bytes
from ..io.scannet import (
    COLOR_EXTENSIONS,
    COLOR_INTRINSICS,
    natural_sort_key,
    read_intrinsics_file,
    read_pose_file,
    rigid_pose_problem,
    scale_intrinsics,
)

INSTANCE_DIR_NAME = "instance"
MASK_EXTENSION = ".png"
DEFAULT_CHUNK_POINTS = 1_000_000


@dataclass(frozen=True, eq=False)
class VisibilityFrames:
    """The frames of a scene that can tell which GT surface was observed.

    scene_dir:    the scene folder (holding pose/, intrinsic/, gt/instance/).
    frame_names:  stems of the usable frames (mask + finite pose), natural order.
    mask_paths:   gt/instance/<stem>.png per usable frame.
    poses:        (N, 4, 4) float64 camera-to-world, world metres, OpenCV axes.
    K_color:      3x3 intrinsics of the color images (pixels).
    color_size:   (width, height) of the color images, None when there are none.
    skipped_invalid_pose:  stems whose pose holds inf/nan (tracking lost); not used.
    masks_without_pose:    stems with a mask but no pose file; not used.
    """

    scene_dir: Path
    frame_names: tuple[str, ...]
    mask_paths: tuple[Path, ...]
    poses: np.ndarray = field(repr=False)
    K_color: np.ndarray = field(repr=False)
    color_size: tuple[int, int] | None = None
    skipped_invalid_pose: tuple[str, ...] = ()
    masks_without_pose: tuple[str, ...] = ()

    def __len__(self) -> int:
        return len(self.frame_names)

    def signature(self) -> tuple:
        """A hashable description of the inputs (paths, sizes, modification times), for caching."""
        files = [*self.mask_paths, *(self.scene_dir / "pose" / f"{s}.txt" for s in self.frame_names),
                 self.scene_dir / COLOR_INTRINSICS]
        stats = []
        for path in files:
            st = path.stat()
            stats.append((str(path), st.st_size, st.st_mtime_ns))
        return tuple(stats)


# --------------------------------------------------------------------------- pure geometry


def points_seen_in_frame(
    points: np.ndarray,
    labels: np.ndarray,
    pose: np.ndarray,
    K: np.ndarray,
    id_image: np.ndarray,
    max_depth_m: float | None = None,
) -> np.ndarray:
    """(N,) bool: which points this frame observes.

    points (N, 3) world metres, labels (N,) plane ids, pose 4x4 camera-to-world
    (OpenCV axes), K 3x3 of ``id_image`` (H, W) plane ids. A point is seen when its
    camera depth z is > 0 (and <= ``max_depth_m`` when given), its projection
    (u, v) lies in [0, W) x [0, H), and id_image[floor(v), floor(u)] equals its label.
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    labels = np.asarray(labels).reshape(-1)
    height, width = id_image.shape[:2]
    rotation, centre = pose[:3, :3], pose[:3, 3]
    projection = np.asarray(K, dtype=np.float64) @ rotation.T  # world -> (u w, v w, w), w = camera z
    offset = -projection @ centre
    z = points @ projection[2] + offset[2]
    front = z > 0
    if max_depth_m is not None:
        front &= z <= max_depth_m
    seen = np.zeros(len(points), dtype=bool)
    idx = np.flatnonzero(front)
    if len(idx) == 0:
        return seen
    uv = points[idx] @ projection[:2].T + offset[:2]
    u, v = uv[:, 0] / z[idx], uv[:, 1] / z[idx]
    inside = (u >= 0) & (u < width) & (v >= 0) & (v < height)
    idx, u, v = idx[inside], u[inside], v[inside]
    col = np.minimum(np.floor(u).astype(np.int64), width - 1)  # u < W, but guard float rounding
    row = np.minimum(np.floor(v).astype(np.int64), height - 1)
    match = id_image[row, col].astype(np.int64) == labels[idx].astype(np.int64)
    seen[idx[match]] = True
    return seen


def labels_in_image(labels: np.ndarray, id_image: np.ndarray) -> np.ndarray:
    """(N,) bool: which ``labels`` occur anywhere in ``id_image`` (a cheap pre-filter)."""
    labels = np.asarray(labels, dtype=np.int64).reshape(-1)
    if len(labels) == 0:
        return np.zeros(0, dtype=bool)
    top = int(labels.max())
    if 0 <= int(labels.min()) and top < (1 << 22):
        present = np.bincount(id_image.ravel(), minlength=top + 1)[: top + 1] > 0
        return present[labels]
    return np.isin(labels, np.unique(id_image))


# --------------------------------------------------------------------------- reading


def read_instance_mask(path: str | Path) -> np.ndarray:
    """(H, W) plane ids from a single-channel uint16 (or uint8) PNG. InputError naming the file otherwise."""
    import cv2

    data = read_file_bytes(path)
    if len(data) == 0:
        raise InputError("instance mask file is empty", path)
    check_image_complete(data, path)
    image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise InputError("cannot decode instance mask (not a readable PNG or corrupt)", path)
    if image.ndim != 2 or image.dtype not in (np.uint16, np.uint8):
        raise InputError(
            f"instance mask is {describe_array_type(image)}; expected uint16 with 1 channel (plane id per pixel)",
            path,
        )
    return image


def scene_dir_of_gt_mesh(gt_mesh_path: str | Path) -> Path:
    """The scene folder of a GT mesh at <scene>/gt/mesh.ply (the folder above the mesh's folder)."""
    return Path(gt_mesh_path).resolve().parent.parent


def find_visibility_frames(gt_mesh_path: str | Path) -> tuple[VisibilityFrames | None, str]:
    """The visibility frames of the scene holding ``gt_mesh_path`` (<scene>/gt/mesh.ply).

    Returns (frames, "") when the scene has <gt>/instance/*.png masks, pose/<stem>.txt
    for at least one of them with a finite pose, and intrinsic/intrinsic_color.txt;
    otherwise (None, why not). Malformed pose or intrinsics files, or a non-rigid
    pose, are an InputError naming the file.
    """
    mesh_path = Path(gt_mesh_path).resolve()
    instance_dir = mesh_path.parent / INSTANCE_DIR_NAME
    scene_dir = mesh_path.parent.parent
    pose_dir = scene_dir / "pose"
    intrinsics_path = scene_dir / COLOR_INTRINSICS
    if not instance_dir.is_dir():
        return None, f"no {mesh_path.parent.name}/{INSTANCE_DIR_NAME}/ folder next to the GT mesh"
    masks = {p.stem: p for p in instance_dir.iterdir()
             if p.suffix.lower() == MASK_EXTENSION and not p.name.startswith(".") and p.is_file()}
    if not masks:
        return None, f"no instance masks (*.png) in {mesh_path.parent.name}/{INSTANCE_DIR_NAME}/"
    if not pose_dir.is_dir():
        return None, "no pose/ folder in the scene"
    if not intrinsics_path.is_file():
        return None, f"no {COLOR_INTRINSICS.as_posix()} in the scene"
    K_color = read_intrinsics_file(intrinsics_path)

    names, paths, poses, invalid, without_pose = [], [], [], [], []
    for stem in sorted(masks, key=natural_sort_key):
        pose_path = pose_dir / f"{stem}.txt"
        if not pose_path.is_file():
            without_pose.append(stem)
            continue
        pose = read_pose_file(pose_path)
        if not np.isfinite(pose).all():
            invalid.append(stem)
            continue
        problem = rigid_pose_problem(pose)
        if problem is not None:
            raise InputError(f"not a rigid camera-to-world pose: {problem}", pose_path)
        names.append(stem)
        paths.append(masks[stem])
        poses.append(pose)
    if not names:
        why = "every pose is inf/nan" if invalid else "no instance mask has a pose file"
        return None, f"no usable frame ({why})"

    color_size = None
    color_dir = scene_dir / "color"
    for ext in COLOR_EXTENSIONS:
        candidate = color_dir / f"{names[0]}{ext}"
        if candidate.is_file():
            color_size = image_size(candidate)
            break
    frames = VisibilityFrames(
        scene_dir=scene_dir, frame_names=tuple(names), mask_paths=tuple(paths), poses=np.stack(poses),
        K_color=K_color, color_size=color_size, skipped_invalid_pose=tuple(invalid),
        masks_without_pose=tuple(without_pose),
    )
    return frames, ""


# --------------------------------------------------------------------------- the crop


def frame_indices(n_frames: int, stride: int = 1) -> np.ndarray:
    """Indices 0, stride, 2 stride, ... of ``n_frames`` frames."""
    if stride < 1:
        raise ValueError(f"stride must be at least 1, got {stride}")
    return np.arange(0, n_frames, stride)


def observed_mask(
    points: np.ndarray,
    labels: np.ndarray,
    frames: VisibilityFrames,
    stride: int = 1,
    max_depth_m: float | None = None,
    chunk_points: int = DEFAULT_CHUNK_POINTS,
) -> np.ndarray:
    """(N,) bool: the GT points (world metres, plane ids) observed in at least one frame.

    Uses every ``stride``-th frame of ``frames``; ``max_depth_m`` (metres of camera z)
    limits the range, None = no limit. Each frame tests only the points not seen yet,
    ``chunk_points`` at a time. All masks must have one size; InputError naming the
    file otherwise.
    """
    if max_depth_m is not None and not (math.isfinite(max_depth_m) and max_depth_m > 0):
        raise ValueError(f"max_depth_m must be a positive number or None, got {max_depth_m}")
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    labels = np.asarray(labels, dtype=np.int64).reshape(-1)
    seen = np.zeros(len(points), dtype=bool)
    mask_size = K = None
    for i in frame_indices(len(frames), stride):
        remaining = np.flatnonzero(~seen)
        if len(remaining) == 0:
            break
        id_image = read_instance_mask(frames.mask_paths[i])
        size = (id_image.shape[1], id_image.shape[0])
        if mask_size is None:
            mask_size = size
            K = frames.K_color
            if frames.color_size is not None and frames.color_size != size:
                K = scale_intrinsics(frames.K_color, frames.color_size, size)
        elif size != mask_size:
            raise InputError(
                f"instance mask is {size[0]}x{size[1]} but the scene's masks are {mask_size[0]}x{mask_size[1]} "
                f"(as {frames.mask_paths[0].name})",
                frames.mask_paths[i],
            )
        remaining = remaining[labels_in_image(labels[remaining], id_image)]
        for start in range(0, len(remaining), chunk_points):
            part = remaining[start : start + chunk_points]
            hit = points_seen_in_frame(points[part], labels[part], frames.poses[i], K, id_image, max_depth_m)
            seen[part[hit]] = True
    return seen
