"""Shared pieces of the capture-format readers (transforms.json, COLMAP, Stray Scanner, Record3D,
Polycam, 3D Scanner App, ios_logger).

Conversions
  * camera axes: OpenGL / ARKit / Blender cameras (x right, y up, looking along -z) to OpenCV
    (x right, y down, z forward): ``c2w_cv = c2w_gl @ diag(1, -1, -1, 1)`` (its own inverse);
  * worlds: ARKit's y-up world to the engine's z-up world, ``ZUP_FROM_YUP`` = a +90 degree turn
    about x applied on the left (y -> z, z -> -y);
  * quaternions (scalar-first COLMAP / ios_logger, scalar-last Record3D / Stray) to rotations;
  * ``world_from_input`` may hold a uniform scale (capture units -> metres): poses are mapped with
    ``apply_world_from_input`` so that their rotation part stays orthonormal.

Robustness helpers
  * ``clean_pose_track``: duplicate timestamps / poses removed, implausible jumps skipped, all
    counted;
  * ``Distortion`` + undistortion maps (OpenCV radial-tangential and fisheye models);
  * ``VideoFrames``: a video decoded sequentially with a small cache (frame-indexed seeking for
    jumps back or far ahead);
  * ``CaptureSequence``: the FrameSequence every capture reader returns. It streams frames (one
    image / video frame / zip entry at a time), undistorts them, resizes frames whose size differs
    from the first frame's (K scaled), and converts depth to float32 metres.
"""

from __future__ import annotations

import json
import math
import warnings
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np

from ..errors import InputError
from .frames import Frame
from .images import read_file_bytes
from .scannet import rigid_pose_problem, scale_intrinsics

# ----------------------------------------------------------------------------------------------
# axes and worlds

#: right-multiply an OpenGL-axes camera-to-world to get OpenCV camera axes (and back)
CV_FROM_GL = np.diag([1.0, -1.0, -1.0, 1.0])

#: left-multiply a pose in a y-up world (ARKit) to get the z-up world: y -> z, z -> -y
ZUP_FROM_YUP = np.array(
    [[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
)


class InputWarning(UserWarning):
    """Something about the input the user should know (no metric scale, frames dropped, ...)."""


def opengl_to_opencv(c2w: np.ndarray) -> np.ndarray:
    """(..., 4, 4) camera-to-world with OpenGL camera axes -> OpenCV camera axes (float64)."""
    return np.asarray(c2w, dtype=np.float64) @ CV_FROM_GL


def opencv_to_opengl(c2w: np.ndarray) -> np.ndarray:
    """(..., 4, 4) camera-to-world with OpenCV camera axes -> OpenGL camera axes (float64)."""
    return np.asarray(c2w, dtype=np.float64) @ CV_FROM_GL


def yup_to_zup(pose: np.ndarray) -> np.ndarray:
    """(..., 4, 4) pose in a y-up world (ARKit) -> the same pose in the z-up world."""
    return ZUP_FROM_YUP @ np.asarray(pose, dtype=np.float64)


def quaternion_to_matrix(q: np.ndarray, *, scalar_first: bool) -> np.ndarray:
    """(..., 4) quaternions -> (..., 3, 3) rotation matrices (Hamilton convention).

    scalar_first: (w, x, y, z) as COLMAP and ios_logger write them; else (x, y, z, w) as Record3D,
    Stray Scanner and scipy. Quaternions are normalised; a zero-length or non-finite one gives a
    matrix of NaN (callers treat it as an invalid pose)."""
    q = np.asarray(q, dtype=np.float64)
    if scalar_first:
        w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    else:
        x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        norm = np.sqrt(w * w + x * x + y * y + z * z)
        bad = ~np.isfinite(norm) | (norm < 1e-12)
        norm = np.where(bad, np.nan, norm)
        w, x, y, z = w / norm, x / norm, y / norm, z / norm
        R = np.stack(
            [
                1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
                2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
                2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
            ],
            axis=-1,
        )
    return R.reshape(q.shape[:-1] + (3, 3))


def matrix_to_quaternion(R: np.ndarray, *, scalar_first: bool) -> np.ndarray:
    """(..., 3, 3) rotations -> (..., 4) unit quaternions with w >= 0 (order as in
    ``quaternion_to_matrix``)."""
    from scipy.spatial.transform import Rotation

    R = np.asarray(R, dtype=np.float64)
    xyzw = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_quat()
    xyzw *= np.where(xyzw[:, 3:4] < 0, -1.0, 1.0)
    out = xyzw[:, [3, 0, 1, 2]] if scalar_first else xyzw
    return out.reshape(R.shape[:-2] + (4,))


def pose_matrix(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(..., 4, 4) float64 rigid transforms from (..., 3, 3) rotations and (..., 3) translations."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    out = np.zeros(R.shape[:-2] + (4, 4))
    out[..., :3, :3] = R
    out[..., :3, 3] = t
    out[..., 3, 3] = 1.0
    return out


def invert_rigid(T: np.ndarray) -> np.ndarray:
    """(..., 4, 4) inverse of rigid transforms (world-to-camera <-> camera-to-world)."""
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    Rt = np.swapaxes(R, -1, -2)
    return pose_matrix(Rt, -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3]))


def similarity_scale(T: np.ndarray) -> float:
    """The uniform scale of a 4x4 similarity transform [[s R, t], [0, 1]]."""
    return float(np.cbrt(np.linalg.det(np.asarray(T, dtype=np.float64)[:3, :3])))


def scale_matrix(scale: float) -> np.ndarray:
    """4x4 diag(s, s, s, 1): capture units -> metres."""
    return np.diag([float(scale), float(scale), float(scale), 1.0])


def apply_world_from_input(world_from_input: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """(N, 4, 4) camera-to-world poses mapped by a similarity ``world_from_input`` (rotation,
    translation and a uniform scale s): R' = R_w R, t' = s R_w t + t_w. The camera's own axes
    stay orthonormal (its depth is in metres once s converts capture units to metres)."""
    T = np.asarray(world_from_input, dtype=np.float64)
    s = similarity_scale(T)
    out = np.einsum("ij,njk->nik", T, np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4))
    out[:, :3, :3] /= s
    return out


def umeyama_similarity(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """4x4 similarity T (scale, rotation, translation) minimising |dst - T(src)|^2 (Umeyama 1991).
    src, dst: (N, 3) corresponding points, N >= 3 not all on a line."""
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    a, b = src - mu_s, dst - mu_d
    cov = b.T @ a / len(src)
    U, S, Vt = np.linalg.svd(cov)
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1.0
    R = U @ D @ Vt
    var_s = (a * a).sum() / len(src)
    s = float(np.trace(np.diag(S) @ D) / var_s) if var_s > 0 else 1.0
    T = np.eye(4)
    T[:3, :3] = s * R
    T[:3, 3] = mu_d - s * R @ mu_s
    return T


# ----------------------------------------------------------------------------------------------
# parsing helpers: every problem is an InputError naming the file


def read_text_file(path: str | Path, what: str) -> str:
    """A UTF-8 text file (a BOM is allowed); InputError when missing, unreadable or not text."""
    data = read_file_bytes(path)
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError:
        raise InputError(f"{what}: not a UTF-8 text file", path) from None


def load_json_file(path: str | Path, what: str) -> Any:
    """Parsed JSON of ``path``; InputError when missing, unreadable or not valid JSON."""
    text = read_text_file(path, what)
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(f"{what}: malformed JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})", path) from None
    except RecursionError:
        raise InputError(f"{what}: JSON nested too deeply", path) from None


def parse_json_bytes(data: bytes, path: str | Path, what: str) -> Any:
    try:
        return json.loads(data.decode("utf-8-sig"))
    except UnicodeDecodeError:
        raise InputError(f"{what}: not UTF-8 JSON", path) from None
    except json.JSONDecodeError as exc:
        raise InputError(f"{what}: malformed JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})", path) from None
    except RecursionError:
        raise InputError(f"{what}: JSON nested too deeply", path) from None


def require_dict(value: Any, path: str | Path, what: str) -> dict:
    if not isinstance(value, dict):
        raise InputError(f"{what} must be a JSON object, found {type(value).__name__}", path)
    return value


_MISSING = object()


def json_number(obj: dict, key: str, path: str | Path, what: str, *, default: Any = _MISSING,
                integer: bool = False, positive: bool = False, finite: bool = True) -> Any:
    """obj[key] as a float (or int): InputError when absent (without a default), not a number,
    not finite, not positive (when asked) or not a whole number (when ``integer``)."""
    if key not in obj or obj[key] is None:
        if default is _MISSING:
            raise InputError(f"{what}: missing number {key!r}", path)
        return default
    value = obj[key]
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        if isinstance(value, str):
            try:
                value = float(value)
            except ValueError:
                raise InputError(f"{what}: {key!r} is {value!r}, not a number", path) from None
        else:
            raise InputError(f"{what}: {key!r} is {type(value).__name__}, not a number", path)
    value = float(value)
    if finite and not math.isfinite(value):
        raise InputError(f"{what}: {key!r} is {value}, not a finite number", path)
    if positive and not value > 0:
        raise InputError(f"{what}: {key!r} is {value:g}; it must be positive", path)
    if integer:
        if not math.isfinite(value) or value != round(value) or abs(value) > 2**31:
            raise InputError(f"{what}: {key!r} is {value:g}, not a whole number", path)
        return int(round(value))
    return value


def json_numbers(value: Any, count: int | tuple[int, ...], path: str | Path, what: str) -> np.ndarray:
    """A flat list (or nested lists) of numbers as float64 with ``count`` entries in all (one of
    ``count`` when a tuple). Non-finite entries are kept (callers decide)."""
    counts = (count,) if isinstance(count, int) else tuple(count)
    try:
        arr = np.asarray(value, dtype=np.float64).ravel()
    except (TypeError, ValueError, OverflowError):
        raise InputError(f"{what} must be a list of numbers", path) from None
    if isinstance(value, (str, bytes, dict)) or arr.size not in counts:
        expected = " or ".join(str(c) for c in counts)
        found = "none" if isinstance(value, (str, bytes, dict)) else str(arr.size)
        raise InputError(f"{what} must hold {expected} numbers, found {found}", path)
    return arr


def check_intrinsics(K: np.ndarray, path: str | Path, what: str) -> np.ndarray:
    """3x3 K with finite, positive focal lengths and finite principal point, else InputError."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.isfinite(K).all():
        raise InputError(f"{what}: intrinsics must be finite numbers", path)
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise InputError(f"{what}: focal lengths must be positive; found fx={K[0, 0]:g}, fy={K[1, 1]:g}", path)
    if np.abs(K[2] - np.array([0.0, 0.0, 1.0])).max() > 1e-6 or abs(K[1, 0]) > 1e-6:
        raise InputError(f"{what}: not an intrinsics matrix (last row {K[2].tolist()}, expected 0 0 1)", path)
    return K


def intrinsics_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def check_pose(pose: np.ndarray, path: str | Path, what: str) -> bool:
    """True when the 4x4 pose is finite and rigid; False when it holds inf/nan (tracking lost);
    InputError naming ``path`` when it is finite but not rigid."""
    if not np.isfinite(pose).all():
        return False
    problem = rigid_pose_problem(pose)
    if problem is not None:
        raise InputError(f"{what}: not a rigid camera-to-world pose: {problem}", path)
    return True


def parse_csv_table(text: str, path: str | Path, what: str, *, header: bool) -> tuple[list[str], np.ndarray]:
    """A comma (or whitespace) separated table of numbers: (column names, (rows, cols) float64).
    ``header``: the first non-empty line holds column names. InputError for ragged rows or cells
    that are not numbers."""
    lines = [(n, line.strip()) for n, line in enumerate(text.splitlines(), start=1)]
    lines = [(n, line) for n, line in lines if line and not line.startswith("#")]
    names: list[str] = []
    if header:
        if not lines:
            raise InputError(f"{what}: the file is empty", path)
        names = [c.strip() for c in lines[0][1].split(",")]
        lines = lines[1:]
    rows: list[list[float]] = []
    width = len(names) if header else None
    for n, line in lines:
        cells = [c.strip() for c in (line.split(",") if "," in line else line.split())]
        if width is None:
            width = len(cells)
        if len(cells) != width:
            raise InputError(f"{what}: line {n} has {len(cells)} values, expected {width}", path)
        try:
            rows.append([float(c) for c in cells])
        except ValueError:
            bad = next(c for c in cells if not _is_float(c))
            raise InputError(f"{what}: line {n} holds {bad!r}, which is not a number", path) from None
    table = np.array(rows, dtype=np.float64).reshape(len(rows), width or 0)
    return names, table


def _is_float(token: str) -> bool:
    try:
        float(token)
        return True
    except ValueError:
        return False


# ----------------------------------------------------------------------------------------------
# depth


def depth_image_to_metres(raw: np.ndarray, path: str | Path, *, unit_m: float | None = None) -> np.ndarray:
    """A decoded depth image -> HxW float32 metres, 0 = invalid. uint16 images count ``unit_m``
    metres per unit (default 0.001: millimetres); float images are metres times ``unit_m``
    (default 1). NaN, inf and negative values become 0. Multi-channel float images (some EXR
    writers) use their first channel."""
    if raw.ndim == 3:
        if not np.issubdtype(raw.dtype, np.floating):
            raise InputError(f"depth image has {raw.shape[2]} channels; expected one", path)
        raw = raw[..., 0]
    if raw.ndim != 2:
        raise InputError("depth image is not a 2D image", path)
    if raw.dtype == np.uint16:
        scale = 0.001 if unit_m is None else unit_m
        return (raw.astype(np.float32) * np.float32(scale))
    if np.issubdtype(raw.dtype, np.floating):
        scale = 1.0 if unit_m is None else unit_m
        depth = raw.astype(np.float32) * np.float32(scale)
        depth[~np.isfinite(depth) | (depth < 0)] = 0.0
        return depth
    raise InputError(f"depth image is {raw.dtype}; expected uint16 (millimetres) or float (metres)", path)


def decode_depth_bytes(data: bytes, path: str | Path, *, unit_m: float | None = None) -> np.ndarray:
    """PNG (uint16), EXR (float) or .npy bytes -> float32 metres (see ``depth_image_to_metres``)."""
    import cv2

    from .images import check_image_complete

    if len(data) == 0:
        raise InputError("depth file is empty", path)
    if data[:6] == b"\x93NUMPY":
        return depth_image_to_metres(load_npy_bytes(data, path), path, unit_m=unit_m)
    if data[:4] == b"\x76\x2f\x31\x01":  # OpenEXR magic
        raw = decode_exr(data, path)
        return depth_image_to_metres(raw, path, unit_m=unit_m)
    check_image_complete(data, path)
    raw = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise InputError("cannot decode depth image (not a readable PNG or corrupt)", path)
    return depth_image_to_metres(raw, path, unit_m=unit_m)


def decode_exr(data: bytes, path: str | Path) -> np.ndarray:
    """An OpenEXR image through OpenCV. OpenCV keeps its EXR codec off unless the environment
    variable OPENCV_IO_ENABLE_OPENEXR is set before its first EXR use; this sets it (for this
    process) when it is unset."""
    import os

    import cv2

    os.environ.setdefault("OPENCV_IO_ENABLE_OPENEXR", "1")
    try:
        raw = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    except cv2.error as exc:
        raise InputError(
            "cannot decode EXR depth: OpenCV's EXR codec is disabled in this process (set the environment "
            f"variable OPENCV_IO_ENABLE_OPENEXR=1 before starting) or the file is damaged ({str(exc).strip()[:120]})",
            path,
        ) from None
    if raw is None:
        raise InputError("cannot decode EXR depth image (damaged or unsupported EXR)", path)
    return raw


def load_npy_bytes(data: bytes, path: str | Path) -> np.ndarray:
    import io

    try:
        arr = np.load(io.BytesIO(data), allow_pickle=False)
    except Exception as exc:  # numpy raises ValueError / EOFError / others for damaged files
        raise InputError(f"cannot read .npy array ({type(exc).__name__}: {str(exc)[:120]})", path) from None
    if not isinstance(arr, np.ndarray) or arr.dtype.kind not in "uif" or arr.ndim not in (2, 3):
        raise InputError("a .npy depth/confidence file must hold a 2D numeric array", path)
    return arr


def decode_confidence_bytes(data: bytes, path: str | Path) -> np.ndarray:
    """A confidence map (PNG / .npy) as a 2D array; InputError when damaged."""
    import cv2

    from .images import check_image_complete

    if not data:
        raise InputError("confidence map is empty", path)
    if data[:6] == b"\x93NUMPY":
        return load_npy_bytes(data, path)
    check_image_complete(data, path)
    conf = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if conf is None:
        raise InputError("cannot decode confidence map", path)
    return conf


def apply_confidence(depth_m: np.ndarray, confidence: np.ndarray, min_confidence: int, path: str | Path) -> np.ndarray:
    """Depth with pixels of confidence < ``min_confidence`` (ARKit: 0 low, 1 medium, 2 high) set to
    0. The confidence map is resized (nearest) to the depth size when it differs."""
    import cv2

    conf = np.asarray(confidence)
    if conf.ndim == 3:
        conf = conf[..., 0]
    if conf.ndim != 2:
        raise InputError("confidence map is not a 2D image", path)
    if conf.shape != depth_m.shape:
        conf = cv2.resize(conf.astype(np.float32), (depth_m.shape[1], depth_m.shape[0]),
                          interpolation=cv2.INTER_NEAREST)
    out = depth_m.copy()
    out[conf < min_confidence] = 0.0
    return out


# ----------------------------------------------------------------------------------------------
# lens distortion

#: coefficient counts: "opencv" (k1, k2, p1, p2[, k3[, k4, k5, k6]]), "fisheye" (k1, k2, k3, k4)
DISTORTION_MODELS = {"opencv": (4, 5, 8), "fisheye": (4,)}


@dataclass(frozen=True)
class Distortion:
    """Lens distortion of a camera, in OpenCV's models. ``coeffs`` as cv2 expects them."""

    model: str
    coeffs: tuple[float, ...]

    def __post_init__(self) -> None:
        if self.model not in DISTORTION_MODELS:
            raise ValueError(f"unknown distortion model {self.model!r}")
        if len(self.coeffs) not in DISTORTION_MODELS[self.model]:
            raise ValueError(f"{self.model} distortion takes {DISTORTION_MODELS[self.model]} coefficients")

    @property
    def is_zero(self) -> bool:
        return all(abs(c) < 1e-12 for c in self.coeffs)


#: maps whose largest shift is below this (pixels) are treated as the identity
UNDISTORT_MIN_SHIFT_PX = 0.05


def undistortion_maps(K: np.ndarray, distortion: Distortion, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray] | None:
    """cv2.remap maps (float32 x and y source coordinates) producing the pinhole image with the
    same K and size (width, height); None when the distortion moves no pixel by more than
    UNDISTORT_MIN_SHIFT_PX."""
    import cv2

    if distortion.is_zero:
        return None
    K = np.array(K, dtype=np.float64)
    K[:2, 2] -= 0.5  # OpenCV puts pixel centres at integer coordinates; the engine (as COLMAP) at +0.5
    D = np.asarray(distortion.coeffs, dtype=np.float64)
    if distortion.model == "fisheye":
        map_x, map_y = cv2.fisheye.initUndistortRectifyMap(K, D.reshape(4, 1), np.eye(3), K, size, cv2.CV_32FC1)
    else:
        map_x, map_y = cv2.initUndistortRectifyMap(K, D, None, K, size, cv2.CV_32FC1)
    u = np.arange(size[0], dtype=np.float32)[None, :]
    v = np.arange(size[1], dtype=np.float32)[:, None]
    finite = np.isfinite(map_x) & np.isfinite(map_y)
    shift = max(float(np.abs(map_x - u)[finite].max(initial=0.0)), float(np.abs(map_y - v)[finite].max(initial=0.0)))
    if shift < UNDISTORT_MIN_SHIFT_PX:
        return None
    return map_x, map_y


class _UndistortCache:
    """A few undistortion maps, least recently used dropped first (a 1920x1080 pair is 16 MB)."""

    def __init__(self, size: int = 3):
        self._maps: OrderedDict = OrderedDict()
        self._size = size

    def get(self, K: np.ndarray, distortion: Distortion, image_size: tuple[int, int]):
        key = (np.asarray(K, dtype=np.float64).round(9).tobytes(), distortion, tuple(image_size))
        if key in self._maps:
            self._maps.move_to_end(key)
            return self._maps[key]
        maps = undistortion_maps(K, distortion, image_size)
        self._maps[key] = maps
        while len(self._maps) > self._size:
            self._maps.popitem(last=False)
        return maps


def remap_image(image: np.ndarray, maps: tuple[np.ndarray, np.ndarray], *, nearest: bool) -> np.ndarray:
    import cv2

    interpolation = cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR
    return cv2.remap(image, maps[0], maps[1], interpolation, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


# ----------------------------------------------------------------------------------------------
# the pose track: duplicates, jumps, gaps


@dataclass
class TrackCleaning:
    """What ``clean_pose_track`` kept and dropped. Indices are into the input arrays."""

    keep: np.ndarray
    #: reason -> indices dropped for it: invalid_pose, duplicate_timestamp, duplicate_pose, pose_jump
    dropped: dict[str, list[int]]
    #: where the track jumps and goes on from the new place (ARKit relocalisation): indices
    relocalised_at: list[int]
    #: frames probably missing (timestamp gaps over 1.5x the median frame interval), estimate
    gaps_frames: int
    messages: list[str] = field(default_factory=list)


#: a frame is a pose jump when it lies farther than JUMP_M + SPEED_M_S * dt from the last kept frame
DEFAULT_MAX_JUMP_M = 1.0
DEFAULT_MAX_SPEED_M_S = 2.0
#: this many consecutive jumped frames that agree with each other are taken as a relocalised track
RELOCALISE_AFTER_FRAMES = 10


def clean_pose_track(
    poses: np.ndarray,
    timestamps: np.ndarray | None = None,
    *,
    max_jump_m: float | None = DEFAULT_MAX_JUMP_M,
    max_speed_m_s: float = DEFAULT_MAX_SPEED_M_S,
    relocalise_after: int = RELOCALISE_AFTER_FRAMES,
    names: list[str] | None = None,
) -> TrackCleaning:
    """Decide which frames of a pose track to keep.

    poses: (N, 4, 4) camera-to-world in metres (any world). timestamps: (N,) seconds or None.
    Dropped, in this order: non-finite poses (tracking lost); frames whose timestamp is not after
    the last kept frame's (duplicates, out of order); frames whose pose equals the last kept
    frame's exactly (frozen tracking); pose jumps, i.e. frames farther than
    ``max_jump_m + max_speed_m_s * dt`` from the last kept frame (dt = time since it, or one
    frame interval without timestamps). A run of ``relocalise_after`` jumped frames that are
    consistent with each other is taken as a relocalised track and kept (with a message).
    ``max_jump_m=None`` disables the jump test (photo collections)."""
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    n = len(poses)
    ts = None if timestamps is None else np.asarray(timestamps, dtype=np.float64).reshape(-1)
    label = (lambda k: names[k]) if names is not None else (lambda k: str(k))
    dropped: dict[str, list[int]] = {"invalid_pose": [], "duplicate_timestamp": [], "duplicate_pose": [],
                                     "pose_jump": []}
    keep = np.zeros(n, dtype=bool)
    finite = np.isfinite(poses).all(axis=(1, 2))
    if ts is not None:
        finite &= np.isfinite(ts)
    # nominal frame interval for the jump allowance and the gap count
    dt_nominal = 1.0 / 30.0
    gaps = 0
    if ts is not None and np.isfinite(ts).sum() >= 3:
        steps = np.diff(ts[np.isfinite(ts)])
        positive = steps[steps > 0]
        if len(positive):
            dt_nominal = float(np.median(positive))
            gaps = int(np.round(positive[positive > 1.5 * dt_nominal] / dt_nominal - 1).sum())

    def too_far(a: int, b: int) -> bool:
        if max_jump_m is None:
            return False
        dt = (ts[b] - ts[a]) if ts is not None else (b - a) * dt_nominal
        limit = max_jump_m + max_speed_m_s * max(float(dt), 0.0)
        return float(np.linalg.norm(poses[b, :3, 3] - poses[a, :3, 3])) > limit

    relocalised: list[int] = []
    messages: list[str] = []
    last = -1
    i = 0
    while i < n:
        if not finite[i]:
            dropped["invalid_pose"].append(i)
            i += 1
            continue
        if last >= 0 and ts is not None and ts[i] <= ts[last]:
            dropped["duplicate_timestamp"].append(i)
            i += 1
            continue
        if last >= 0 and np.array_equal(poses[i], poses[last]):
            dropped["duplicate_pose"].append(i)
            i += 1
            continue
        if last >= 0 and too_far(last, i):
            # a run of frames that all jump relative to the last kept one
            run = [i]
            j = i + 1
            while j < n and len(run) < relocalise_after:
                if finite[j] and (ts is None or ts[j] > ts[run[-1]]):
                    if not too_far(last, j):
                        break
                    if too_far(run[-1], j):
                        break
                    run.append(j)
                j += 1
            if len(run) >= relocalise_after:
                step = float(np.linalg.norm(poses[i, :3, 3] - poses[last, :3, 3]))
                relocalised.append(i)
                messages.append(f"the camera track jumps {step:.2f} m at frame {label(i)} and goes on from there "
                                "(tracking relocalised?): frames after it may not line up with those before")
                keep[i] = True
                last = i
                i += 1
                continue
            dropped["pose_jump"].append(i)
            i += 1
            continue
        keep[i] = True
        last = i
        i += 1
    if dropped["pose_jump"]:
        first = dropped["pose_jump"][0]
        messages.append(f"skipped {len(dropped['pose_jump'])} frame(s) whose pose jumps implausibly far from the "
                        f"previous frame (more than {max_jump_m:g} m + {max_speed_m_s:g} m/s; first: frame {label(first)})")
    dups = len(dropped["duplicate_timestamp"]) + len(dropped["duplicate_pose"])
    if dups:
        messages.append(f"removed {dups} duplicated frame(s) (same timestamp or exactly the same pose as the "
                        "frame before)")
    return TrackCleaning(keep=keep, dropped=dropped, relocalised_at=relocalised, gaps_frames=gaps, messages=messages)


# ----------------------------------------------------------------------------------------------
# video


class VideoFrames:
    """Frames of a video file decoded on demand: sequential reads are decoded in order (frames in
    between are skipped with grab()), a jump back or far ahead seeks by frame index, and the
    last few decoded frames are cached. Holds one decoder and ``cache_size`` frames."""

    SEEK_AHEAD = 48

    def __init__(self, path: str | Path, *, cache_size: int = 4):
        import cv2

        self.path = Path(path)
        if not self.path.is_file():
            raise InputError("video file not found", self.path)
        if self.path.stat().st_size == 0:
            raise InputError("video file is empty", self.path)
        self._cv2 = cv2
        self._cap = None
        self._open()
        self.frame_count = int(self._cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        self.size = (int(self._cap.get(cv2.CAP_PROP_FRAME_WIDTH) or 0), int(self._cap.get(cv2.CAP_PROP_FRAME_HEIGHT) or 0))
        if self.size[0] <= 0 or self.size[1] <= 0:
            raise InputError("cannot read the video's frame size (damaged or unsupported video)", self.path)
        self._cache: OrderedDict[int, np.ndarray] = OrderedDict()
        self._cache_size = max(1, cache_size)

    def _open(self) -> None:
        cv2 = self._cv2
        if self._cap is not None:
            self._cap.release()
        self._cap = cv2.VideoCapture(str(self.path))
        if not self._cap.isOpened():
            raise InputError("cannot open the video (damaged, truncated or an unsupported codec)", self.path)
        self._next = 0

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:
            pass

    def _seek(self, j: int) -> None:
        cv2 = self._cv2
        if j < self.SEEK_AHEAD:
            self._open()
            return
        ok = self._cap.set(cv2.CAP_PROP_POS_FRAMES, float(j))
        if ok and int(round(self._cap.get(cv2.CAP_PROP_POS_FRAMES))) == j:
            self._next = j
        else:  # the backend cannot seek exactly: decode from the start
            self._open()

    def read(self, j: int) -> np.ndarray:
        """Frame ``j`` (0-based) as HxWx3 uint8 RGB; InputError when the video ends before it or a
        frame cannot be decoded."""
        cv2 = self._cv2
        if j in self._cache:
            self._cache.move_to_end(j)
            return self._cache[j].copy()
        if self._cap is None:
            self._open()
        if j < self._next or j > self._next + self.SEEK_AHEAD:
            self._seek(j)
        while self._next < j:
            if not self._cap.grab():
                raise InputError(f"the video ends after {self._next} frame(s) but frame {j} is needed "
                                 "(truncated or damaged video?)", self.path)
            self._next += 1
        ok, bgr = self._cap.read()
        if not ok or bgr is None:
            raise InputError(f"cannot decode video frame {j} (the video has {self._next} readable frame(s) before it; "
                             "truncated or damaged?)", self.path)
        self._next += 1
        if bgr.ndim == 2:
            rgb = cv2.cvtColor(bgr, cv2.COLOR_GRAY2RGB)
        else:
            rgb = cv2.cvtColor(bgr[..., :3], cv2.COLOR_BGR2RGB)
        self._cache[j] = rgb
        while len(self._cache) > self._cache_size:
            self._cache.popitem(last=False)
        return rgb.copy()


# ----------------------------------------------------------------------------------------------
# the sequence


ColorReader = Callable[[int], np.ndarray]
DepthReader = Callable[[int], "np.ndarray | None"]


class CaptureSequence:
    """A FrameSequence over a capture in any supported format (see the readers in core/io).

    Frames are identified by their index into the capture's own frame list (``source_index``);
    the reader supplies ``read_color(j)`` (HxWx3 uint8 RGB) and optionally ``read_depth(j)``
    (HxW float32 metres, 0 = invalid, confidence already applied), both raising InputError naming
    the file. Per kept frame it holds the pose (input world, OpenCV camera axes, capture units),
    K of the colour image, the image size K refers to, and the lens distortion.

    frame(i):
      * K is rescaled when the stored image's size differs from the size K was given for;
      * distorted images (and depth) are undistorted to a pinhole image with the same K;
      * a colour image whose size differs from the first frame's is resized to it, K scaled
        (counted in ``report['resized_frames']``); a portrait frame in a landscape sequence (or
        the other way round) is an InputError, as resizing would distort it;
      * depth keeps its own resolution; its K is the colour K scaled to the depth image's size;
        depth maps of another size than the first frame's are resized (nearest) to it.
    Poses are ``apply_world_from_input(world_from_input, input_poses)``: metres, z up, OpenCV.
    """

    def __init__(
        self,
        *,
        name: str,
        scene_dir: Path,
        format_name: str,
        frame_names: list[str],
        source_index: np.ndarray,
        input_poses: np.ndarray,
        K_color: np.ndarray,
        K_size: np.ndarray,
        distortion_index: np.ndarray,
        distortions: list[Distortion],
        read_color: ColorReader,
        read_depth: DepthReader | None,
        world_from_input: np.ndarray,
        up_info: dict,
        skipped: dict[str, list[str]],
        skipped_invalid_pose: list[int],
        warnings_list: list[str],
        report: dict,
        color_size_of: Callable[[int], tuple[int, int]] | None = None,
        timestamps: np.ndarray | None = None,
        metric_scale: str = "",
        still_photos: bool = False,
    ):
        self.name = name
        self.scene_dir = scene_dir
        self.format = format_name
        self.frame_names = list(frame_names)
        self.source_index = np.asarray(source_index, dtype=np.int64)
        self.input_poses = np.asarray(input_poses, dtype=np.float64)
        self.K_color_per_frame = np.asarray(K_color, dtype=np.float64)
        self.K_size = np.asarray(K_size, dtype=np.int64)
        self.distortion_index = np.asarray(distortion_index, dtype=np.int64)
        self.distortions = list(distortions)
        self._read_color = read_color
        self._read_depth = read_depth
        self.world_from_input = np.asarray(world_from_input, dtype=np.float64)
        self.up_info = up_info
        self.skipped = skipped
        self.skipped_invalid_pose = list(skipped_invalid_pose)
        self.warnings = list(warnings_list)
        self.report = report
        self.report.setdefault("resized_frames", 0)
        self.timestamps = None if timestamps is None else np.asarray(timestamps, dtype=np.float64)
        #: where the metric scale came from: "metric" (the format is in metres), "user", "depth", or "" (unknown)
        self.metric_scale = metric_scale
        #: the frames are a set of still photos (a COLMAP model, a transforms.json of photos), not a video:
        #: every photo counts as a keyframe under the "auto" keyframe rule (core/geometry/keyframes.py)
        self.still_photos = bool(still_photos)
        self._poses = apply_world_from_input(self.world_from_input, self.input_poses)
        self._color_size_of = color_size_of
        self._color_size: tuple[int, int] | None = None
        self._depth_size: tuple[int, int] | None = None
        self._maps = _UndistortCache()
        self._resized: set[int] = set()

    # ------------------------------------------------------------------ protocol

    def __len__(self) -> int:
        return len(self.frame_names)

    def __repr__(self) -> str:
        return (f"CaptureSequence({self.format}, {str(self.scene_dir)!r}, frames={len(self)}, depth={self.has_depth}, "
                f"skipped={ {k: len(v) for k, v in self.skipped.items() if v} })")

    @property
    def poses(self) -> np.ndarray:
        """(N, 4, 4) float64 camera-to-world of the kept frames, engine world (metres, z up). A copy."""
        return self._poses.copy()

    @property
    def has_depth(self) -> bool:
        return self._read_depth is not None

    @property
    def color_size(self) -> tuple[int, int]:
        """(width, height) of the frames' colour images: the first frame's (after undistortion,
        which keeps the size)."""
        if self._color_size is None:
            j = int(self.source_index[0])
            if self._color_size_of is not None:
                self._color_size = tuple(int(v) for v in self._color_size_of(j))
            else:
                rgb = self._read_color(j)
                self._color_size = (int(rgb.shape[1]), int(rgb.shape[0]))
        return self._color_size

    @property
    def K_color(self) -> np.ndarray:
        """3x3 K of the first frame at ``color_size`` (frames may differ: see Frame.K_color)."""
        return self._color_K(0, self.color_size)

    def _color_K(self, i: int, actual_size: tuple[int, int]) -> np.ndarray:
        K = self.K_color_per_frame[i]
        ref = (int(self.K_size[i][0]), int(self.K_size[i][1]))
        if ref[0] > 0 and ref != tuple(actual_size):
            K = scale_intrinsics(K, ref, actual_size)
        return K.copy()

    def _distortion(self, i: int) -> Distortion | None:
        k = int(self.distortion_index[i])
        return None if k < 0 else self.distortions[k]

    def with_world_from_input(self, world_from_input: np.ndarray, up_info: dict | None = None) -> "CaptureSequence":
        """The same frames under another input-to-engine transform (a 4x4 similarity)."""
        T = np.asarray(world_from_input, dtype=np.float64)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise ValueError("world_from_input must be a finite 4x4 transform")
        s = similarity_scale(T)
        if not s > 0 or rigid_pose_problem(pose_matrix(T[:3, :3] / s, T[:3, 3])) is not None \
                or np.abs(T[3] - np.array([0.0, 0.0, 0.0, 1.0])).max() > 1e-9:
            raise ValueError("world_from_input must be a rotation, translation and positive uniform scale")
        out = CaptureSequence(
            name=self.name, scene_dir=self.scene_dir, format_name=self.format, frame_names=self.frame_names,
            source_index=self.source_index, input_poses=self.input_poses, K_color=self.K_color_per_frame,
            K_size=self.K_size, distortion_index=self.distortion_index, distortions=self.distortions,
            read_color=self._read_color, read_depth=self._read_depth, world_from_input=T.copy(),
            up_info=dict(self.up_info) if up_info is None else up_info, skipped=self.skipped,
            skipped_invalid_pose=self.skipped_invalid_pose, warnings_list=self.warnings, report=dict(self.report),
            color_size_of=self._color_size_of, timestamps=self.timestamps, metric_scale=self.metric_scale,
            still_photos=self.still_photos,
        )
        out._color_size = self._color_size
        return out

    def frame(self, i: int) -> Frame:
        """Load kept frame ``i`` (0 <= i < len(self)): decodes its colour (and depth) only."""
        import cv2

        if not isinstance(i, (int, np.integer)) or not 0 <= i < len(self):
            raise IndexError(f"frame index {i!r} out of range 0..{len(self) - 1}")
        i = int(i)
        j = int(self.source_index[i])
        rgb = self._read_color(j)
        stored = (int(rgb.shape[1]), int(rgb.shape[0]))
        K_stored = self._color_K(i, stored)
        distortion = self._distortion(i)
        if distortion is not None:
            maps = self._maps.get(K_stored, distortion, stored)
            if maps is not None:
                rgb = remap_image(rgb, maps, nearest=False)
        if self._color_size is None and i == 0:
            self._color_size = stored
        target = self.color_size
        K = K_stored
        if stored != target:
            if (stored[0] > stored[1]) != (target[0] > target[1]) and stored[0] != stored[1]:
                raise InputError(
                    f"frame {self.frame_names[i]!r}: image is {stored[0]}x{stored[1]} but the sequence's frames are "
                    f"{target[0]}x{target[1]} (portrait and landscape mixed; rotate the images first)",
                    self.scene_dir,
                )
            rgb = cv2.resize(rgb, target, interpolation=cv2.INTER_AREA if stored[0] > target[0] else cv2.INTER_LINEAR)
            K = scale_intrinsics(K_stored, stored, target)
            if i not in self._resized:
                self._resized.add(i)
                self.report["resized_frames"] = len(self._resized)
        depth_m = None
        K_depth = None
        if self._read_depth is not None:
            depth_m = self._read_depth(j)
            if depth_m is not None:
                dsize = (int(depth_m.shape[1]), int(depth_m.shape[0]))
                K_depth = scale_intrinsics(K_stored, stored, dsize) if dsize != stored else K_stored.copy()
                if distortion is not None:
                    maps = self._maps.get(K_depth, distortion, dsize)
                    if maps is not None:
                        depth_m = remap_image(depth_m, maps, nearest=True)
                if self._depth_size is None:
                    self._depth_size = dsize
                if dsize != self._depth_size:
                    depth_m = cv2.resize(depth_m, self._depth_size, interpolation=cv2.INTER_NEAREST)
                    K_depth = scale_intrinsics(K_depth, dsize, self._depth_size)
                depth_m = np.ascontiguousarray(depth_m, dtype=np.float32)
        return Frame(index=i, name=self.frame_names[i], color=np.ascontiguousarray(rgb), K_color=K,
                     pose=self._poses[i].copy(), depth_m=depth_m, K_depth=K_depth)

    def __getitem__(self, i: int) -> Frame:
        if isinstance(i, (int, np.integer)) and i < 0:
            i += len(self)
        return self.frame(i)

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self.frame(i)


def apply_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(N, 3) points mapped by a 4x4 (similarity) transform."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    with np.errstate(over="ignore", invalid="ignore"):
        return pts @ np.asarray(T, dtype=np.float64)[:3, :3].T + np.asarray(T, dtype=np.float64)[:3, 3]


def plausible_points(points: np.ndarray, camera_centres: np.ndarray, *, max_points: int = 200_000) -> np.ndarray:
    """The points of a sparse model worth using for the up estimate: finite, and within 20 times
    the median camera-to-point distance of the cameras' median centre (SfM models hold a few
    wild points far away). At most ``max_points`` (a fixed subset)."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    pts = pts[np.isfinite(pts).all(axis=1)]
    if len(pts) == 0 or len(camera_centres) == 0:
        return pts
    centre = np.median(np.asarray(camera_centres, dtype=np.float64), axis=0)
    with np.errstate(over="ignore", invalid="ignore"):
        dist = np.linalg.norm(pts - centre, axis=1)
    ok = np.isfinite(dist)
    if not ok.any():
        return pts[:0]
    radius = 20.0 * float(np.median(dist[ok])) + 1e-9
    pts = pts[ok & (dist <= radius)]
    if len(pts) > max_points:
        pts = pts[np.random.default_rng(0).choice(len(pts), max_points, replace=False)]
    return pts


def emit_warnings(messages: list[str], source: str | Path) -> None:
    """Each message as a Python InputWarning (the sequence keeps them in ``warnings`` too)."""
    for message in messages:
        warnings.warn(InputWarning(f"{source}: {message}"), stacklevel=3)


#: a COLMAP model or a transforms.json with at most this many frames is taken for a set of still photos
#: (every photo a keyframe); more frames are most likely a video's, sampled (nerfstudio's ns-process-data
#: keeps 300 of a video), and go through the motion rule like any video
PHOTO_SET_MAX_FRAMES = 200


def is_photo_set(frame_count: int) -> bool:
    """True when a photo-based format (COLMAP, transforms.json) with this many frames is a set of still photos."""
    return 0 < int(frame_count) <= PHOTO_SET_MAX_FRAMES


def finish_sequence(
    *,
    format_name: str,
    source: Path,
    name: str,
    frame_names: list[str],
    input_poses: np.ndarray,
    K_color: np.ndarray,
    K_size: np.ndarray,
    distortion_index: np.ndarray,
    distortions: list[Distortion],
    read_color: ColorReader,
    read_depth: DepthReader | None,
    fixed_world_from_input: np.ndarray,
    timestamps: np.ndarray | None,
    estimate_up: bool,
    keep_up_within_deg: float,
    up_points: np.ndarray | None = None,
    max_jump_m: float | None = DEFAULT_MAX_JUMP_M,
    metric_scale: str = "metric",
    warnings_list: list[str] | None = None,
    report: dict | None = None,
    color_size_of: Callable[[int], tuple[int, int]] | None = None,
    extra_skipped: dict[str, list[str]] | None = None,
    estimate_scale: bool = False,
    camera_height_m: float | None = None,
    unscaled_warning: str = "",
    room_frame: bool = False,
) -> CaptureSequence:
    """Clean the track, estimate the up axis, and build the CaptureSequence (common tail of the readers).

    input_poses: (N, 4, 4) per frame of the capture's own list, OpenCV axes, capture world and
    units (may hold inf/nan for lost tracking). fixed_world_from_input: the format's own
    conversion (axes, metric scale) into a z-up metric world; when ``estimate_up``, the rotation
    from ``estimate_world_from_input`` (cameras, then ``up_points`` planes) is applied after it.
    estimate_scale: the capture has no metric scale (``fixed_world_from_input`` holds none): take
    it from the cameras' height above the floor of ``up_points`` (``metric_scale.py``,
    ``camera_height_m`` metres, default 1.5); when that fails, the units stay metres and
    ``unscaled_warning`` is added to the warnings. room_frame: the capture's world means nothing (an SfM
    model): after the up axis and the scale, turn and shift it into the room frame (``room_frame.py``:
    walls along x and y, the floor below the first camera at the origin).
    """
    from .metric_scale import DEFAULT_CAMERA_HEIGHT_M, scale_from_camera_height
    from .upright import estimate_world_from_input

    warnings_list = list(warnings_list or [])
    report = dict(report or {})
    n = len(frame_names)
    fixed = np.asarray(fixed_world_from_input, dtype=np.float64)
    metric_poses = apply_world_from_input(fixed, input_poses) if n else np.zeros((0, 4, 4))
    cleaning = clean_pose_track(metric_poses, timestamps, max_jump_m=max_jump_m, names=frame_names)
    keep = np.flatnonzero(cleaning.keep)
    skipped = {reason: [frame_names[k] for k in idx] for reason, idx in cleaning.dropped.items()}
    for reason, names in (extra_skipped or {}).items():
        skipped.setdefault(reason, []).extend(names)
    warnings_list.extend(cleaning.messages)
    if cleaning.dropped["invalid_pose"]:
        warnings_list.append(f"skipped {len(cleaning.dropped['invalid_pose'])} frame(s) without a valid pose "
                             "(tracking lost)")
    if len(keep) == 0:
        raise InputError(f"no frame with a usable pose (of {n} frame(s): "
                         + ", ".join(f"{len(v)} {k.replace('_', ' ')}" for k, v in skipped.items() if v) + ")", source)
    report.update(
        frames_in_capture=n,
        frames_kept=int(len(keep)),
        duplicates_removed=len(cleaning.dropped["duplicate_timestamp"]) + len(cleaning.dropped["duplicate_pose"]),
        pose_jumps_skipped=len(cleaning.dropped["pose_jump"]),
        invalid_poses_skipped=len(cleaning.dropped["invalid_pose"]),
        relocalised_at=[frame_names[k] for k in cleaning.relocalised_at],
        missing_frames_estimate=int(cleaning.gaps_frames),
    )
    if cleaning.gaps_frames:
        warnings_list.append(f"about {cleaning.gaps_frames} frame(s) seem to be missing (gaps in the timestamps)")

    world_from_input = fixed.copy()
    up_info: dict = {}
    if estimate_up:
        points = None
        if up_points is not None and len(up_points):
            points = plausible_points(apply_points(fixed, up_points), metric_poses[keep, :3, 3])
        R, up_info = estimate_world_from_input(metric_poses[keep], points=points, keep_within_deg=keep_up_within_deg)
        world_from_input = R @ fixed
    report["up"] = up_info
    if estimate_scale:
        s = None
        if up_points is not None and len(up_points):
            upright = world_from_input @ np.linalg.inv(fixed)
            pts = apply_points(upright, plausible_points(apply_points(fixed, up_points), metric_poses[keep, :3, 3]))
            centres = apply_points(upright, metric_poses[keep, :3, 3])
            height = DEFAULT_CAMERA_HEIGHT_M if camera_height_m is None else camera_height_m
            s, scale_info = scale_from_camera_height(pts, centres, camera_height_m=height)
        else:
            scale_info = {"method": "camera_height", "failed": "no sparse points"}
        report["scale_estimate"] = scale_info
        if s is None:
            if unscaled_warning:
                warnings_list.append(f"{unscaled_warning} (no scale estimate: {scale_info['failed']})")
        else:
            world_from_input = scale_matrix(s) @ world_from_input
            metric_scale = "estimated"
            report["scale_m_per_unit"] = float(s * similarity_scale(fixed))
            room = scale_info.get("room_height_m")
            warnings_list.append(
                f"no metric scale in the capture: estimated {report['scale_m_per_unit']:.4g} m per unit from the "
                f"cameras' height above the floor (assumed {scale_info['camera_height_m']:.2f} m"
                + (f"; the room comes out {room:.2f} m high" if room is not None else "")
                + "). Pass scale= (metres per unit) for exact metric planes")
    source_index = keep
    seq = CaptureSequence(
        name=name,
        scene_dir=source,
        format_name=format_name,
        frame_names=[frame_names[k] for k in keep],
        source_index=source_index,
        input_poses=np.asarray(input_poses, dtype=np.float64)[keep],
        K_color=np.asarray(K_color, dtype=np.float64)[keep],
        K_size=np.asarray(K_size, dtype=np.int64)[keep],
        distortion_index=np.asarray(distortion_index, dtype=np.int64)[keep],
        distortions=distortions,
        read_color=read_color,
        read_depth=read_depth,
        world_from_input=world_from_input,
        up_info=up_info,
        skipped=skipped,
        skipped_invalid_pose=[int(k) for k in cleaning.dropped["invalid_pose"]],
        warnings_list=warnings_list,
        report=report,
        color_size_of=color_size_of,
        timestamps=None if timestamps is None else np.asarray(timestamps, dtype=np.float64)[keep],
        metric_scale=metric_scale,
    )
    if room_frame:
        seq = _in_room_frame(seq, fixed, up_points, metric_poses[keep, :3, 3])
    emit_warnings(warnings_list, source)
    return seq


def _in_room_frame(seq: CaptureSequence, fixed: np.ndarray, up_points: np.ndarray | None,
                   centres_fixed: np.ndarray) -> CaptureSequence:
    """``seq`` moved into the room frame (``room_frame.py``); the wall direction from the lines of a few
    of its photos, the floor from ``up_points`` (input world; ``fixed`` maps them to the world the
    plausibility test of ``centres_fixed`` uses)."""
    from ..geometry.mvs_lines import dominant_yaw, refine_yaw_mean_shift, sequence_line_yaws
    from .room_frame import WALL_DIRECTION_FRAMES, room_frame

    wfi = np.asarray(seq.world_from_input)
    pts = None
    if up_points is not None and len(up_points):
        pts = apply_points(wfi @ np.linalg.inv(fixed), plausible_points(apply_points(fixed, up_points), centres_fixed))
    yaws, weights = sequence_line_yaws(seq, len(seq), WALL_DIRECTION_FRAMES)
    yaw = dominant_yaw(yaws, weights)[0]
    if yaw is not None:
        yaw = refine_yaw_mean_shift(yaws, weights, yaw)
    T, info = room_frame(pts, seq.poses[0], yaw)
    seq.report["room_frame"] = info
    return seq.with_world_from_input(T @ wfi)
