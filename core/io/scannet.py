"""Reader and writer of the posed-sequence folder in the ScanNet export layout.

    scene/
      color/0.jpg 1.jpg ...          (or .png) sorted numerically ("10" after "9")
      depth/0.png ...                optional: uint16 millimetres, 0 = invalid; own resolution allowed
      pose/0.txt ...                 4x4 camera-to-world in metres; inf/nan = tracking lost
      intrinsic/intrinsic_color.txt  4x4 (or 3x3) K of the color images
      intrinsic/intrinsic_depth.txt  optional: K of the depth images (else K_color scaled)

Only poses and intrinsics are read when the sequence is opened; images are read one frame at a
time in ``frame(i)`` / iteration. Camera axes are OpenCV (x right, y down, z forward).
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Iterator

import numpy as np

from ..errors import InputError
from .frames import Frame
from .atomic import write_bytes_atomic
from .images import encode_image, image_size, read_color_rgb, read_depth_uint16
from .upright import estimate_world_from_input

COLOR_EXTENSIONS = (".jpg", ".jpeg", ".png")
DEPTH_EXTENSIONS = (".png",)
POSE_EXTENSION = ".txt"
COLOR_INTRINSICS = Path("intrinsic") / "intrinsic_color.txt"
DEPTH_INTRINSICS = Path("intrinsic") / "intrinsic_depth.txt"

#: tolerances of the rigid-pose check
ORTHONORMAL_TOL = 1e-3
BOTTOM_ROW_TOL = 1e-6

_NUMBER_SPLIT = re.compile(r"[\s,;]+")
_DIGITS = re.compile(r"(\d+)")


# ----------------------------------------------------------------------------------------------
# small pure helpers


def natural_sort_key(stem: str) -> tuple:
    """Sort key that orders digit runs by value: "9" < "10", "frame_2" < "frame_10"."""
    parts = _DIGITS.split(stem)
    return tuple((0, int(p), "") if p.isdigit() else (1, 0, p.lower()) for p in parts if p != "")


def _list_frame_files(folder: Path, extensions: tuple[str, ...], what: str) -> dict[str, Path]:
    """{stem: path} of the files of ``folder`` with one of ``extensions`` (case-insensitive);
    hidden files are ignored. Two files with one stem are an InputError."""
    found: dict[str, Path] = {}
    try:
        entries = sorted(folder.iterdir())
    except OSError as exc:
        raise InputError(f"cannot list the {what} folder ({exc.strerror or exc})", folder) from None
    for entry in entries:
        if entry.name.startswith(".") or entry.suffix.lower() not in extensions or not entry.is_file():
            continue
        if entry.stem in found:
            raise InputError(
                f"two {what} files for frame {entry.stem!r}: {found[entry.stem].name} and {entry.name}", entry
            )
        found[entry.stem] = entry
    return found


def parse_matrix_text(text: str, path: str | Path, what: str) -> np.ndarray:
    """Rows of numbers (whitespace, comma or semicolon separated; blank lines and '#' comments
    skipped) as a float64 array. InputError naming ``path`` when it is not a rectangular table."""
    rows: list[list[float]] = []
    for line_no, line in enumerate(text.splitlines(), start=1):
        line = line.split("#", 1)[0].strip().strip("[]")
        if not line:
            continue
        tokens = [t for t in _NUMBER_SPLIT.split(line.replace("[", " ").replace("]", " ")) if t]
        try:
            rows.append([float(t) for t in tokens])
        except ValueError:
            bad = next(t for t in tokens if not _is_float(t))
            raise InputError(f"{what}: line {line_no} holds {bad!r}, which is not a number", path) from None
    if not rows:
        raise InputError(f"{what}: the file holds no numbers", path)
    widths = {len(r) for r in rows}
    if len(widths) != 1:
        raise InputError(f"{what}: rows have different lengths {sorted(widths)}", path)
    return np.array(rows, dtype=np.float64)


def _is_float(token: str) -> bool:
    try:
        float(token)
        return True
    except ValueError:
        return False


def _read_text(path: Path, what: str) -> str:
    try:
        return path.read_text(encoding="utf-8", errors="strict")
    except FileNotFoundError:
        raise InputError(f"{what} not found", path) from None
    except UnicodeDecodeError:
        raise InputError(f"{what}: not a text file", path) from None
    except OSError as exc:
        raise InputError(f"cannot read {what} ({exc.strerror or exc})", path) from None


def read_pose_file(path: str | Path) -> np.ndarray:
    """4x4 float64 camera-to-world from a pose text file (may hold inf/nan: tracking lost).
    InputError when the file is not 4 rows of 4 numbers."""
    path = Path(path)
    matrix = parse_matrix_text(_read_text(path, "pose file"), path, "pose file")
    if matrix.shape != (4, 4):
        raise InputError(
            f"pose file must hold a 4x4 matrix (4 rows of 4 numbers); found {matrix.shape[0]} row(s) "
            f"of {matrix.shape[1]}",
            path,
        )
    return matrix


def rigid_pose_problem(pose: np.ndarray) -> str | None:
    """None when the finite 4x4 ``pose`` is a rigid transform (rotation orthonormal within
    ORTHONORMAL_TOL, det +1, bottom row 0 0 0 1); otherwise what is wrong."""
    bottom = pose[3]
    if np.abs(bottom - np.array([0.0, 0.0, 0.0, 1.0])).max() > BOTTOM_ROW_TOL:
        return f"bottom row is {_fmt(bottom)}, expected 0 0 0 1"
    rotation = pose[:3, :3]
    error = float(np.abs(rotation.T @ rotation - np.eye(3)).max())
    if error > ORTHONORMAL_TOL:
        return f"rotation part is not orthonormal (|R^T R - I| max {error:.3g} > {ORTHONORMAL_TOL:g})"
    det = float(np.linalg.det(rotation))
    if det < 0:
        return f"rotation part has determinant {det:.6g}, expected +1 (a reflection: left-handed axes)"
    if abs(det - 1.0) > 3.0 * ORTHONORMAL_TOL:  # orthonormal within tol bounds det within ~1.5 tol
        return f"rotation part has determinant {det:.6g}, expected +1 (a scale)"
    return None


def _fmt(values: np.ndarray) -> str:
    return " ".join(f"{v:g}" for v in np.asarray(values).ravel())


def read_intrinsics_file(path: str | Path) -> np.ndarray:
    """3x3 float64 K from a 3x3 or 4x4 intrinsics text file. InputError when the file is not a
    3x3/4x4 matrix, holds non-finite numbers, its last K row is not 0 0 1, or a focal length is
    not positive."""
    path = Path(path)
    matrix = parse_matrix_text(_read_text(path, "intrinsics file"), path, "intrinsics file")
    if matrix.shape not in ((3, 3), (4, 4)):
        raise InputError(
            f"intrinsics file must hold a 3x3 or 4x4 matrix; found {matrix.shape[0]} row(s) of {matrix.shape[1]}",
            path,
        )
    if not np.isfinite(matrix).all():
        raise InputError("intrinsics file holds inf or nan", path)
    K = matrix[:3, :3].copy()
    if np.abs(K[2] - np.array([0.0, 0.0, 1.0])).max() > 1e-6 or abs(K[1, 0]) > 1e-6:
        raise InputError(f"not an intrinsics matrix: third row is {_fmt(K[2])}, expected 0 0 1", path)
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InputError(f"focal lengths must be positive; found fx={K[0, 0]:g}, fy={K[1, 1]:g}", path)
    return K


def scale_intrinsics(K: np.ndarray, from_size: tuple[int, int], to_size: tuple[int, int]) -> np.ndarray:
    """K of an image of ``from_size`` (width, height) resized to ``to_size``.

    The engine's pixel convention: image coordinates are continuous with the origin at the
    upper-left image corner, so the upper-left pixel's centre is (0.5, 0.5) (as COLMAP and
    nerfstudio). Focal lengths and principal points then both scale with the size."""
    sx = to_size[0] / from_size[0]
    sy = to_size[1] / from_size[1]
    out = np.array(K, dtype=np.float64, copy=True)
    out[0, 0] *= sx
    out[0, 1] *= sx
    out[0, 2] *= sx
    out[1, 1] *= sy
    out[1, 2] *= sy
    return out


def _check_names_match(reference: dict[str, Path], other: dict[str, Path], ref_what: str, other_what: str,
                       other_folder: Path, other_ext: str) -> None:
    missing = [s for s in reference if s not in other]
    extra = [s for s in other if s not in reference]
    if not missing and not extra:
        return
    counts = f"{len(reference)} {ref_what} file(s), {len(other)} {other_what} file(s)"
    if missing:
        missing.sort(key=natural_sort_key)
        first = reference[missing[0]]
        listed = ", ".join(missing[:5]) + (" ..." if len(missing) > 5 else "")
        raise InputError(
            f"{ref_what} file has no matching {other_what} file {other_folder.name}/{missing[0]}{other_ext} "
            f"({counts}; {len(missing)} frame(s) without {other_what}: {listed})",
            first,
        )
    extra.sort(key=natural_sort_key)
    first = other[extra[0]]
    listed = ", ".join(extra[:5]) + (" ..." if len(extra) > 5 else "")
    raise InputError(
        f"{other_what} file has no matching {ref_what} file ({counts}; {len(extra)} frame(s) without "
        f"{ref_what}: {listed})",
        first,
    )


# ----------------------------------------------------------------------------------------------
# the sequence


class ScanNetSequence:
    """A FrameSequence over a ScanNet-layout folder. Build it with ``open_scannet_sequence``.

    Attributes (besides the FrameSequence protocol):
      scene_dir        the folder
      frame_names      stems of the valid frames, in order
      color_paths / depth_paths   per valid frame (depth_paths None without depth)
      input_poses      (N, 4, 4) camera-to-world in the input's world (before world_from_input)
      K_color          3x3 intrinsics of the color images
      up_info          what the up-axis estimate found (JSON-serialisable; {} when not estimated)
      skipped_invalid_pose_names  stems of the frames skipped for inf/nan poses
      depth_scale      depth units per metre (1000: millimetres)
    """

    def __init__(
        self,
        scene_dir: Path,
        frame_names: list[str],
        color_paths: list[Path],
        depth_paths: list[Path] | None,
        input_poses: np.ndarray,
        K_color: np.ndarray,
        K_depth_file: np.ndarray | None,
        world_from_input: np.ndarray,
        up_info: dict,
        skipped_invalid_pose: list[int],
        skipped_invalid_pose_names: list[str],
        depth_scale: float,
    ):
        self.scene_dir = scene_dir
        self.name = scene_dir.name
        self.frame_names = frame_names
        self.color_paths = color_paths
        self.depth_paths = depth_paths
        self.input_poses = input_poses
        self.K_color = K_color
        self._K_depth_file = K_depth_file
        self.world_from_input = world_from_input
        self.up_info = up_info
        self.skipped_invalid_pose = skipped_invalid_pose
        self.skipped_invalid_pose_names = skipped_invalid_pose_names
        self.depth_scale = float(depth_scale)
        self._poses = np.einsum("ij,njk->nik", world_from_input, input_poses)
        self._color_size: tuple[int, int] | None = None
        self._depth_size: tuple[int, int] | None = None
        self._K_depth: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.frame_names)

    def __repr__(self) -> str:
        return (f"ScanNetSequence({str(self.scene_dir)!r}, frames={len(self)}, depth={self.has_depth}, "
                f"skipped_invalid_pose={len(self.skipped_invalid_pose)})")

    @property
    def poses(self) -> np.ndarray:
        """(N, 4, 4) float64 camera-to-world of the valid frames, engine (z-up) world. A copy."""
        return self._poses.copy()

    @property
    def has_depth(self) -> bool:
        return self.depth_paths is not None

    @property
    def color_size(self) -> tuple[int, int]:
        """(width, height) of the color images, from the first frame's file header."""
        if self._color_size is None:
            self._color_size = image_size(self.color_paths[0])
        return self._color_size

    @property
    def depth_size(self) -> tuple[int, int] | None:
        """(width, height) of the depth images (first frame's header), None without depth."""
        if self.depth_paths is None:
            return None
        if self._depth_size is None:
            self._depth_size = image_size(self.depth_paths[0])
        return self._depth_size

    @property
    def K_depth(self) -> np.ndarray | None:
        """3x3 intrinsics of the depth images: intrinsic_depth.txt, else K_color scaled to the
        depth resolution. None without depth."""
        if self.depth_paths is None:
            return None
        if self._K_depth is None:
            if self._K_depth_file is not None:
                self._K_depth = self._K_depth_file
            elif self.depth_size == self.color_size:
                self._K_depth = self.K_color.copy()
            else:
                self._K_depth = scale_intrinsics(self.K_color, self.color_size, self.depth_size)
        return self._K_depth

    def with_world_from_input(self, world_from_input: np.ndarray, up_info: dict | None = None) -> "ScanNetSequence":
        """The same frames under another input-to-engine transform (e.g. an up axis refined later
        from reconstructed planes): poses become world_from_input @ input_poses. 4x4, rigid."""
        T = np.asarray(world_from_input, dtype=np.float64)
        if T.shape != (4, 4) or not np.isfinite(T).all() or rigid_pose_problem(T) is not None:
            raise ValueError("world_from_input must be a finite rigid 4x4 transform")
        out = ScanNetSequence(
            scene_dir=self.scene_dir, frame_names=self.frame_names, color_paths=self.color_paths,
            depth_paths=self.depth_paths, input_poses=self.input_poses, K_color=self.K_color,
            K_depth_file=self._K_depth_file, world_from_input=T.copy(),
            up_info=dict(self.up_info) if up_info is None else up_info,
            skipped_invalid_pose=self.skipped_invalid_pose,
            skipped_invalid_pose_names=self.skipped_invalid_pose_names, depth_scale=self.depth_scale,
        )
        out._color_size, out._depth_size, out._K_depth = self._color_size, self._depth_size, self._K_depth
        return out

    def frame(self, i: int) -> Frame:
        """Load valid frame ``i`` (0 <= i < len(self)): reads its color (and depth) image only."""
        if not isinstance(i, (int, np.integer)) or not 0 <= i < len(self):
            raise IndexError(f"frame index {i!r} out of range 0..{len(self) - 1}")
        i = int(i)
        color_path = self.color_paths[i]
        color = read_color_rgb(color_path)
        expected = self.color_size
        if (color.shape[1], color.shape[0]) != expected:
            raise InputError(
                f"color image is {color.shape[1]}x{color.shape[0]} but the sequence's color images are "
                f"{expected[0]}x{expected[1]} (as {self.color_paths[0].name})",
                color_path,
            )
        depth_m = None
        K_depth = None
        if self.depth_paths is not None:
            depth_path = self.depth_paths[i]
            depth_raw = read_depth_uint16(depth_path)
            expected_depth = self.depth_size
            if (depth_raw.shape[1], depth_raw.shape[0]) != expected_depth:
                raise InputError(
                    f"depth image is {depth_raw.shape[1]}x{depth_raw.shape[0]} but the sequence's depth "
                    f"images are {expected_depth[0]}x{expected_depth[1]} (as {self.depth_paths[0].name})",
                    depth_path,
                )
            depth_m = depth_raw.astype(np.float32) * np.float32(1.0 / self.depth_scale)
            K_depth = self.K_depth.copy()
        return Frame(
            index=i,
            name=self.frame_names[i],
            color=color,
            K_color=self.K_color.copy(),
            pose=self._poses[i].copy(),
            depth_m=depth_m,
            K_depth=K_depth,
        )

    def __getitem__(self, i: int) -> Frame:
        if isinstance(i, (int, np.integer)) and i < 0:
            i += len(self)
        return self.frame(i)

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self.frame(i)


def open_scannet_sequence(
    path: str | Path,
    *,
    estimate_up: bool = True,
    keep_up_within_deg: float = 10.0,
    depth_scale: float = 1000.0,
) -> ScanNetSequence:
    """Open a ScanNet-layout folder. Reads and checks the poses and intrinsics; images stay on disk.

    estimate_up: estimate the up axis from the cameras (core.io.upright) and, when it is more than
      ``keep_up_within_deg`` degrees from +z, rotate every pose into a z-up world; the rotation is
      ``world_from_input`` (identity when nothing was applied, and always when estimate_up=False).
    depth_scale: depth units per metre (1000 for millimetres).
    Raises InputError (naming the file) for a missing folder or intrinsics file, no frames,
    color/pose/depth files that do not match, malformed poses or intrinsics, non-rigid poses,
    or no valid pose at all.
    """
    scene_dir = Path(path)
    if not scene_dir.exists():
        raise InputError("sequence folder not found", scene_dir)
    if not scene_dir.is_dir():
        raise InputError("not a folder (expected a sequence folder with color/, pose/, intrinsic/)", scene_dir)
    if depth_scale <= 0 or not math.isfinite(depth_scale):
        raise ValueError(f"depth_scale must be positive, got {depth_scale}")
    scene_dir = scene_dir.resolve()

    color_dir, pose_dir, depth_dir = scene_dir / "color", scene_dir / "pose", scene_dir / "depth"
    for folder, what in ((color_dir, "color images 0.jpg, 1.jpg, ..."), (pose_dir, "camera poses 0.txt, 1.txt, ...")):
        if not folder.is_dir():
            raise InputError(f"missing folder {folder.name}/ (the {what})", folder)
    color_intrinsics = scene_dir / COLOR_INTRINSICS
    if not color_intrinsics.is_file():
        raise InputError("missing intrinsics file (3x3 or 4x4 K of the color images)", color_intrinsics)

    colors = _list_frame_files(color_dir, COLOR_EXTENSIONS, "color")
    if not colors:
        raise InputError(f"no color images ({', '.join(COLOR_EXTENSIONS)}) in the color folder", color_dir)
    poses_found = _list_frame_files(pose_dir, (POSE_EXTENSION,), "pose")
    _check_names_match(colors, poses_found, "color", "pose", pose_dir, POSE_EXTENSION)
    depths: dict[str, Path] | None = None
    if depth_dir.is_dir():
        depths = _list_frame_files(depth_dir, DEPTH_EXTENSIONS, "depth") or None
        if depths is not None:
            _check_names_match(colors, depths, "color", "depth", depth_dir, DEPTH_EXTENSIONS[0])

    K_color = read_intrinsics_file(color_intrinsics)
    K_depth_file = None
    depth_intrinsics = scene_dir / DEPTH_INTRINSICS
    if depths is not None and depth_intrinsics.is_file():
        K_depth_file = read_intrinsics_file(depth_intrinsics)

    stems = sorted(colors, key=natural_sort_key)
    valid_names: list[str] = []
    valid_poses: list[np.ndarray] = []
    skipped: list[int] = []
    skipped_names: list[str] = []
    for original_index, stem in enumerate(stems):
        pose_path = poses_found[stem]
        pose = read_pose_file(pose_path)
        if not np.isfinite(pose).all():
            skipped.append(original_index)
            skipped_names.append(stem)
            continue
        problem = rigid_pose_problem(pose)
        if problem is not None:
            raise InputError(f"not a rigid camera-to-world pose: {problem}", pose_path)
        valid_names.append(stem)
        valid_poses.append(pose)
    if not valid_poses:
        raise InputError(f"every pose is inf/nan (tracking lost in all {len(stems)} frames)", pose_dir)
    input_poses = np.stack(valid_poses)

    world_from_input = np.eye(4)
    up_info: dict = {}
    if estimate_up:
        world_from_input, up_info = estimate_world_from_input(input_poses, keep_within_deg=keep_up_within_deg)

    return ScanNetSequence(
        scene_dir=scene_dir,
        frame_names=valid_names,
        color_paths=[colors[s] for s in valid_names],
        depth_paths=None if depths is None else [depths[s] for s in valid_names],
        input_poses=input_poses,
        K_color=K_color,
        K_depth_file=K_depth_file,
        world_from_input=world_from_input,
        up_info=up_info,
        skipped_invalid_pose=skipped,
        skipped_invalid_pose_names=skipped_names,
        depth_scale=depth_scale,
    )


# ----------------------------------------------------------------------------------------------
# writer


def _format_matrix(matrix: np.ndarray) -> str:
    return "\n".join(" ".join(f"{v:.12g}" for v in row) for row in matrix) + "\n"


def _as_4x4_intrinsics(K: np.ndarray) -> np.ndarray:
    K = np.asarray(K, dtype=np.float64)
    if K.shape == (4, 4):
        return K
    if K.shape != (3, 3):
        raise ValueError(f"intrinsics must be 3x3 or 4x4, got {K.shape}")
    out = np.eye(4)
    out[:3, :3] = K
    return out


def depth_to_millimetres(depth: np.ndarray) -> np.ndarray:
    """uint16 millimetres from uint16 millimetres (unchanged) or float metres (rounded; non-finite,
    non-positive or beyond 65.535 m -> 0 = invalid)."""
    depth = np.asarray(depth)
    if depth.dtype == np.uint16:
        return depth
    if not np.issubdtype(depth.dtype, np.floating):
        raise ValueError(f"depth must be uint16 millimetres or float metres, got {depth.dtype}")
    mm = np.round(np.nan_to_num(depth.astype(np.float64), nan=0.0, posinf=0.0, neginf=0.0) * 1000.0)
    mm[(mm <= 0) | (mm > 65535)] = 0
    return mm.astype(np.uint16)


def write_scannet_frame(
    scene_dir: str | Path,
    i: int | str,
    color_rgb: np.ndarray,
    depth: np.ndarray | None,
    pose: np.ndarray,
    *,
    color_format: str = "jpg",
    jpeg_quality: int = 95,
) -> dict[str, Path]:
    """Write frame ``i`` of a ScanNet-layout folder: color/<i>.<color_format>, depth/<i>.png
    (when ``depth`` is given: uint16 millimetres, or float metres converted), pose/<i>.txt.

    color_rgb: HxWx3 uint8 RGB (HxW grey allowed). pose: 4x4 camera-to-world in metres; inf/nan
    entries are written as they are (tracking lost). Each file is written atomically.
    Returns the written paths by kind ("color", "depth", "pose")."""
    import cv2

    scene_dir = Path(scene_dir)
    stem = str(i)
    color = np.asarray(color_rgb)
    if color.dtype != np.uint8 or not (color.ndim == 2 or (color.ndim == 3 and color.shape[2] == 3)):
        raise ValueError(f"color must be HxWx3 (or HxW) uint8, got {color.dtype} {color.shape}")
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape != (4, 4):
        raise ValueError(f"pose must be 4x4, got {pose.shape}")
    fmt = color_format.lower().lstrip(".")
    if fmt not in ("jpg", "jpeg", "png"):
        raise ValueError(f"color_format must be jpg or png, got {color_format!r}")

    written: dict[str, Path] = {}
    bgr = color if color.ndim == 2 else cv2.cvtColor(color, cv2.COLOR_RGB2BGR)
    color_path = scene_dir / "color" / f"{stem}.{fmt}"
    write_bytes_atomic(color_path, encode_image(bgr, fmt, jpeg_quality))
    written["color"] = color_path
    if depth is not None:
        mm = depth_to_millimetres(depth)
        if mm.ndim != 2:
            raise ValueError(f"depth must be HxW, got {mm.shape}")
        depth_path = scene_dir / "depth" / f"{stem}.png"
        write_bytes_atomic(depth_path, encode_image(mm, "png"))
        written["depth"] = depth_path
    pose_path = scene_dir / "pose" / f"{stem}.txt"
    write_bytes_atomic(pose_path, _format_matrix(pose).encode("ascii"))
    written["pose"] = pose_path
    return written


def write_scannet_intrinsics(
    scene_dir: str | Path, K_color: np.ndarray, K_depth: np.ndarray | None = None
) -> dict[str, Path]:
    """Write intrinsic/intrinsic_color.txt (and intrinsic_depth.txt when ``K_depth`` is given) as
    4x4 matrices, atomically. K: 3x3 (or 4x4) in pixels. Returns the written paths."""
    scene_dir = Path(scene_dir)
    written = {"color": scene_dir / COLOR_INTRINSICS}
    write_bytes_atomic(written["color"], _format_matrix(_as_4x4_intrinsics(K_color)).encode("ascii"))
    if K_depth is not None:
        written["depth"] = scene_dir / DEPTH_INTRINSICS
        write_bytes_atomic(written["depth"], _format_matrix(_as_4x4_intrinsics(K_depth)).encode("ascii"))
    return written
