"""Reader of COLMAP sparse models (text and binary) as a posed frame sequence.

    project/
      images/                      the photos (NAME in images.txt/.bin is relative to this folder)
      sparse/0/ (or sparse/, text/, colmap/sparse/0/)
        cameras.bin|txt            CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]
        images.bin|txt             IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME, then POINTS2D[]
        points3D.bin|txt           POINT3D_ID X Y Z R G B ERROR TRACK[]
      depth/<image stem>.png       optional: sensor depth aligned with the photos, uint16 millimetres

Conventions of COLMAP: images hold world-to-camera poses, x_cam = R(q) x_world + t with a
scalar-first Hamilton quaternion q; camera axes are OpenCV's (x right, y down, z forward).
The reader inverts them to camera-to-world.

Scale and up: an SfM model has no metric scale and an arbitrary up axis. The scale comes from
the caller (``scale=``, metres per model unit) or, when sensor depth maps are present, from the
ratio of sensor depth to model depth at the sparse points; otherwise it is estimated from the
cameras' height above the floor of the points3D (``metric_scale.py``; ``metric_scale ==
"estimated"``, with a warning that says so), and only when that fails are the model's units taken
as metres (``metric_scale == ""``). Every case but the user's scale emits a Python InputWarning. The up axis is estimated from the cameras and refined with the normals of the
points3D (floor and ceiling normals along z, wall normals horizontal).

Frames are sorted by image name (natural order). Distorted camera models are undistorted to a
pinhole image with the same K.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from .convert import (
    CaptureSequence,
    Distortion,
    check_intrinsics,
    is_photo_set,
    check_pose,
    decode_depth_bytes,
    finish_sequence,
    intrinsics_matrix,
    invert_rigid,
    pose_matrix,
    quaternion_to_matrix,
    read_text_file,
    scale_matrix,
)
from .images import image_size, read_color_rgb, read_file_bytes
from .scannet import natural_sort_key

# model id -> (name, number of parameters), as in colmap/src/colmap/sensor/models.h
CAMERA_MODELS: dict[int, tuple[str, int]] = {
    0: ("SIMPLE_PINHOLE", 3),
    1: ("PINHOLE", 4),
    2: ("SIMPLE_RADIAL", 4),
    3: ("RADIAL", 5),
    4: ("OPENCV", 8),
    5: ("OPENCV_FISHEYE", 8),
    6: ("FULL_OPENCV", 12),
    7: ("FOV", 5),
    8: ("SIMPLE_RADIAL_FISHEYE", 4),
    9: ("RADIAL_FISHEYE", 5),
    10: ("THIN_PRISM_FISHEYE", 12),
    11: ("RAD_TAN_THIN_PRISM_FISHEYE", 16),
}
MODEL_PARAMS = {name: count for name, count in CAMERA_MODELS.values()}
MODEL_IDS = {name: mid for mid, (name, _) in CAMERA_MODELS.items()}

#: where a model may sit below the folder the user picked
MODEL_SUBFOLDERS = ("", "sparse/0", "sparse", "colmap/sparse/0", "colmap/sparse", "text", "colmap_text",
                    "colmap/text", "sparse_text")


@dataclass
class ColmapCamera:
    camera_id: int
    model: str
    width: int
    height: int
    params: np.ndarray


@dataclass
class ColmapImage:
    image_id: int
    qvec: np.ndarray  # w, x, y, z (world-to-camera)
    tvec: np.ndarray
    camera_id: int
    name: str
    #: (P, 2) keypoints and (P,) point3D ids (-1 = none); empty unless asked for
    xys: np.ndarray
    point3d_ids: np.ndarray

    @property
    def w2c(self) -> np.ndarray:
        return pose_matrix(quaternion_to_matrix(self.qvec, scalar_first=True), self.tvec)


# ----------------------------------------------------------------------------------------------
# camera models


def camera_intrinsics(camera: ColmapCamera, path: str | Path) -> tuple[np.ndarray, Distortion | None]:
    """K (3x3, for camera.width x camera.height) and the lens distortion of a COLMAP camera.
    InputError for models OpenCV cannot undistort (FOV, thin-prism)."""
    p = [float(v) for v in camera.params]
    m = camera.model
    what = f"camera {camera.camera_id} ({m})"
    dist: Distortion | None = None
    if m in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL", "SIMPLE_RADIAL_FISHEYE", "RADIAL_FISHEYE"):
        K = intrinsics_matrix(p[0], p[0], p[1], p[2])
        if m == "SIMPLE_RADIAL":
            dist = Distortion("opencv", (p[3], 0.0, 0.0, 0.0))
        elif m == "RADIAL":
            dist = Distortion("opencv", (p[3], p[4], 0.0, 0.0))
        elif m == "SIMPLE_RADIAL_FISHEYE":
            dist = Distortion("fisheye", (p[3], 0.0, 0.0, 0.0))
        elif m == "RADIAL_FISHEYE":
            dist = Distortion("fisheye", (p[3], p[4], 0.0, 0.0))
    elif m in ("PINHOLE", "OPENCV", "OPENCV_FISHEYE", "FULL_OPENCV"):
        K = intrinsics_matrix(p[0], p[1], p[2], p[3])
        if m == "OPENCV":
            dist = Distortion("opencv", tuple(p[4:8]))
        elif m == "OPENCV_FISHEYE":
            dist = Distortion("fisheye", tuple(p[4:8]))
        elif m == "FULL_OPENCV":
            dist = Distortion("opencv", tuple(p[4:12]))
    else:
        raise InputError(f"{what}: camera model {m} is not supported (undistort the images with COLMAP's "
                         "image_undistorter first, which writes a PINHOLE model)", path)
    if dist is not None and not all(math.isfinite(c) for c in dist.coeffs):
        raise InputError(f"{what}: distortion parameters are not finite", path)
    check_intrinsics(K, path, what)
    if dist is not None and dist.is_zero:
        dist = None
    return K, dist


# ----------------------------------------------------------------------------------------------
# binary files


class _Bytes:
    """Bounds-checked little-endian reads; running off the end is an InputError naming the file."""

    def __init__(self, data: bytes, path: Path, what: str):
        self.data, self.pos, self.path, self.what = data, 0, path, what

    def take(self, fmt: str) -> tuple:
        size = struct.calcsize("<" + fmt)
        if self.pos + size > len(self.data):
            raise InputError(f"{self.what}: truncated (ends at byte {len(self.data)} inside a record)", self.path)
        values = struct.unpack_from("<" + fmt, self.data, self.pos)
        self.pos += size
        return values

    def array(self, dtype: np.dtype, count: int) -> np.ndarray:
        dtype = np.dtype(dtype)
        size = dtype.itemsize * count
        if count < 0 or self.pos + size > len(self.data):
            raise InputError(f"{self.what}: truncated (a record claims {count} entries beyond the end of the file)",
                             self.path)
        out = np.frombuffer(self.data, dtype=dtype, count=count, offset=self.pos)
        self.pos += size
        return out

    def skip(self, size: int) -> None:
        if size < 0 or self.pos + size > len(self.data):
            raise InputError(f"{self.what}: truncated (a record claims more data than the file holds)", self.path)
        self.pos += size

    def cstring(self) -> str:
        end = self.data.find(b"\x00", self.pos)
        if end < 0:
            raise InputError(f"{self.what}: truncated (an image name has no end)", self.path)
        raw = self.data[self.pos:end]
        self.pos = end + 1
        try:
            return raw.decode("utf-8")
        except UnicodeDecodeError:
            raise InputError(f"{self.what}: an image name is not UTF-8 text", self.path) from None

    def count(self, what: str, record_min_bytes: int) -> int:
        (n,) = self.take("Q")
        if n * record_min_bytes > len(self.data) - self.pos:
            raise InputError(f"{self.what}: claims {n} {what} but the file is too short for them (truncated?)",
                             self.path)
        return int(n)


def read_cameras_binary(path: Path) -> dict[int, ColmapCamera]:
    buf = _Bytes(read_file_bytes(path), path, "cameras.bin")
    cameras: dict[int, ColmapCamera] = {}
    for _ in range(buf.count("cameras", 24)):
        camera_id, model_id, width, height = buf.take("iiQQ")
        if model_id not in CAMERA_MODELS:
            raise InputError(f"cameras.bin: camera {camera_id} has unknown model id {model_id}", path)
        name, n_params = CAMERA_MODELS[model_id]
        params = np.array(buf.take("d" * n_params), dtype=np.float64)
        cameras[camera_id] = _checked_camera(camera_id, name, width, height, params, path)
    if buf.pos != len(buf.data):
        raise InputError(f"cameras.bin: {len(buf.data) - buf.pos} unexpected byte(s) after the last camera", path)
    return cameras


def read_images_binary(path: Path, *, keep_points_for: set[str] | None = None) -> list[ColmapImage]:
    """Images of images.bin; keypoints are kept only for the names in ``keep_points_for``."""
    buf = _Bytes(read_file_bytes(path), path, "images.bin")
    images: list[ColmapImage] = []
    for _ in range(buf.count("images", 64 + 1 + 8)):
        (image_id,) = buf.take("i")
        q = np.array(buf.take("dddd"))
        t = np.array(buf.take("ddd"))
        (camera_id,) = buf.take("i")
        name = buf.cstring()
        (n_points,) = buf.take("Q")
        if keep_points_for is not None and name in keep_points_for:
            raw = buf.array(np.dtype([("x", "<f8"), ("y", "<f8"), ("id", "<i8")]), int(n_points) if n_points < 2**40 else -1)
            xys = np.stack([raw["x"], raw["y"]], axis=1)
            ids = raw["id"].astype(np.int64)
        else:
            buf.skip(24 * int(n_points) if n_points < 2**40 else -1)
            xys, ids = np.zeros((0, 2)), np.zeros(0, dtype=np.int64)
        images.append(ColmapImage(image_id, q, t, camera_id, name, xys, ids))
    if buf.pos != len(buf.data):
        raise InputError(f"images.bin: {len(buf.data) - buf.pos} unexpected byte(s) after the last image", path)
    return images


def read_points3d_binary(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(ids (M,), xyz (M, 3)) of points3D.bin."""
    buf = _Bytes(read_file_bytes(path), path, "points3D.bin")
    n = buf.count("points", 43 + 8)
    ids = np.empty(n, dtype=np.int64)
    xyz = np.empty((n, 3), dtype=np.float64)
    for k in range(n):
        point_id, x, y, z = buf.take("Qddd")
        if point_id >= 2**63:
            raise InputError(f"points3D.bin: point id {point_id} is not valid", path)
        buf.skip(3 + 8)  # rgb, error
        (track_length,) = buf.take("Q")
        buf.skip(8 * int(track_length) if track_length < 2**40 else -1)
        ids[k] = point_id
        xyz[k] = (x, y, z)
    if buf.pos != len(buf.data):
        raise InputError(f"points3D.bin: {len(buf.data) - buf.pos} unexpected byte(s) after the last point", path)
    return ids, xyz


# ----------------------------------------------------------------------------------------------
# text files


def _data_lines(text: str) -> list[tuple[int, str]]:
    return [(n, line.strip()) for n, line in enumerate(text.splitlines(), start=1)]


def _numbers(tokens: list[str], path: Path, what: str, line_no: int) -> list[float]:
    try:
        return [float(t) for t in tokens]
    except ValueError:
        bad = next(t for t in tokens if not _is_number(t))
        raise InputError(f"{what}: line {line_no} holds {bad!r}, which is not a number", path) from None


def _is_number(token: str) -> bool:
    try:
        float(token)
        return True
    except ValueError:
        return False


def _integer(token: str, path: Path, what: str, line_no: int, field: str) -> int:
    try:
        return int(token)
    except ValueError:
        raise InputError(f"{what}: line {line_no}: {field} {token!r} is not a whole number", path) from None


def read_cameras_text(path: Path) -> dict[int, ColmapCamera]:
    cameras: dict[int, ColmapCamera] = {}
    for n, line in _data_lines(read_text_file(path, "cameras.txt")):
        if not line or line.startswith("#"):
            continue
        tokens = line.split()
        if len(tokens) < 4:
            raise InputError(f"cameras.txt: line {n} has {len(tokens)} field(s); expected CAMERA_ID MODEL WIDTH "
                             "HEIGHT PARAMS[]", path)
        camera_id = _integer(tokens[0], path, "cameras.txt", n, "CAMERA_ID")
        model = tokens[1].upper()
        if model not in MODEL_PARAMS:
            raise InputError(f"cameras.txt: line {n}: unknown camera model {tokens[1]!r}", path)
        width = _integer(tokens[2], path, "cameras.txt", n, "WIDTH")
        height = _integer(tokens[3], path, "cameras.txt", n, "HEIGHT")
        params = np.array(_numbers(tokens[4:], path, "cameras.txt", n))
        if len(params) != MODEL_PARAMS[model]:
            raise InputError(f"cameras.txt: line {n}: a {model} camera has {MODEL_PARAMS[model]} parameters, "
                             f"found {len(params)}", path)
        cameras[camera_id] = _checked_camera(camera_id, model, width, height, params, path)
    return cameras


def read_images_text(path: Path, *, keep_points_for: set[str] | None = None) -> list[ColmapImage]:
    lines = _data_lines(read_text_file(path, "images.txt"))
    images: list[ColmapImage] = []
    k = 0
    while k < len(lines):
        n, line = lines[k]
        k += 1
        if not line or line.startswith("#"):
            continue
        tokens = line.split()
        if len(tokens) < 10:
            raise InputError(f"images.txt: line {n} has {len(tokens)} field(s); expected IMAGE_ID QW QX QY QZ TX TY "
                             "TZ CAMERA_ID NAME", path)
        image_id = _integer(tokens[0], path, "images.txt", n, "IMAGE_ID")
        values = _numbers(tokens[1:8], path, "images.txt", n)
        camera_id = _integer(tokens[8], path, "images.txt", n, "CAMERA_ID")
        name = " ".join(tokens[9:])
        # the POINTS2D line follows (it may be empty)
        points_line = lines[k][1] if k < len(lines) else ""
        points_no = lines[k][0] if k < len(lines) else n + 1
        k += 1
        xys, ids = np.zeros((0, 2)), np.zeros(0, dtype=np.int64)
        if keep_points_for is not None and name in keep_points_for and points_line:
            pts = _numbers(points_line.split(), path, "images.txt", points_no)
            if len(pts) % 3:
                raise InputError(f"images.txt: line {points_no}: POINTS2D must be triples X Y POINT3D_ID", path)
            arr = np.array(pts).reshape(-1, 3)
            xys, ids = arr[:, :2], arr[:, 2].astype(np.int64)
        images.append(ColmapImage(image_id, np.array(values[:4]), np.array(values[4:7]), camera_id, name, xys, ids))
    return images


def read_points3d_text(path: Path) -> tuple[np.ndarray, np.ndarray]:
    ids: list[int] = []
    xyz: list[list[float]] = []
    for n, line in _data_lines(read_text_file(path, "points3D.txt")):
        if not line or line.startswith("#"):
            continue
        tokens = line.split()
        if len(tokens) < 8:
            raise InputError(f"points3D.txt: line {n} has {len(tokens)} field(s); expected POINT3D_ID X Y Z R G B "
                             "ERROR TRACK[]", path)
        ids.append(_integer(tokens[0], path, "points3D.txt", n, "POINT3D_ID"))
        xyz.append(_numbers(tokens[1:4], path, "points3D.txt", n))
    return np.array(ids, dtype=np.int64), np.array(xyz, dtype=np.float64).reshape(-1, 3)


def _checked_camera(camera_id: int, model: str, width: int, height: int, params: np.ndarray, path: Path) -> ColmapCamera:
    if not (0 < width < 1_000_000 and 0 < height < 1_000_000):
        raise InputError(f"camera {camera_id}: image size {width}x{height} is not valid", path)
    if not np.isfinite(params).all():
        raise InputError(f"camera {camera_id}: parameters are not finite", path)
    return ColmapCamera(camera_id, model, int(width), int(height), params)


# ----------------------------------------------------------------------------------------------
# model on disk


def _model_files(folder: Path) -> dict[str, Path] | None:
    """{'cameras', 'images', 'points3D'} -> files of a model in ``folder`` (binary preferred), or
    None when the folder holds no cameras + images pair."""
    for ext in (".bin", ".txt"):
        cams, imgs = folder / f"cameras{ext}", folder / f"images{ext}"
        if cams.is_file() and imgs.is_file():
            files = {"cameras": cams, "images": imgs}
            pts = folder / f"points3D{ext}"
            if pts.is_file():
                files["points3D"] = pts
            return files
    return None


def find_colmap_model(path: str | Path) -> Path | None:
    """The model folder at or below ``path`` (MODEL_SUBFOLDERS, then the first numbered folder
    under sparse/), or None."""
    path = Path(path)
    if not path.is_dir():
        return None
    for sub in MODEL_SUBFOLDERS:
        folder = path / sub if sub else path
        if folder.is_dir() and _model_files(folder) is not None:
            return folder
    sparse = path / "sparse"
    if sparse.is_dir():
        for folder in sorted((p for p in sparse.iterdir() if p.is_dir()), key=lambda p: natural_sort_key(p.name)):
            if _model_files(folder) is not None:
                return folder
    return None


def is_colmap_folder(path: Path) -> bool:
    return find_colmap_model(path) is not None


def read_colmap_model(model_dir: Path, *, keep_points_for: set[str] | None = None):
    """(cameras, images, (point ids, xyz) or None) of the model in ``model_dir``."""
    files = _model_files(model_dir)
    if files is None:
        raise InputError("no COLMAP model here (cameras.bin/images.bin or cameras.txt/images.txt)", model_dir)
    binary = files["cameras"].suffix == ".bin"
    cameras = read_cameras_binary(files["cameras"]) if binary else read_cameras_text(files["cameras"])
    images = (read_images_binary(files["images"], keep_points_for=keep_points_for) if binary
              else read_images_text(files["images"], keep_points_for=keep_points_for))
    points = None
    if "points3D" in files:
        points = read_points3d_binary(files["points3D"]) if binary else read_points3d_text(files["points3D"])
    return cameras, images, points


def _find_images_dir(model_dir: Path, first_name: str) -> Path | None:
    for ancestor in [model_dir, *list(model_dir.parents)[:3]]:
        for candidate in (ancestor / "images", ancestor):
            if (candidate / first_name).is_file():
                return candidate
    return None


# ----------------------------------------------------------------------------------------------
# scale from sensor depth


def scale_from_depth(images: list[ColmapImage], point_ids: np.ndarray, point_xyz: np.ndarray,
                     depth_of: dict[str, np.ndarray], K_of: dict[str, np.ndarray],
                     size_of: dict[str, tuple[int, int]]) -> tuple[float, int]:
    """Metres per model unit: the median over all observed sparse points of sensor depth / model
    depth (camera z). depth_of: name -> float32 metres (0 = invalid); K_of / size_of: K and
    (width, height) of that image's colour camera. Returns (scale, number of samples)."""
    order = np.argsort(point_ids)
    sorted_ids = point_ids[order]
    ratios: list[np.ndarray] = []
    for image in images:
        depth = depth_of.get(image.name)
        if depth is None or len(image.point3d_ids) == 0:
            continue
        valid = image.point3d_ids >= 0
        ids = image.point3d_ids[valid]
        xy = image.xys[valid]
        pos = np.searchsorted(sorted_ids, ids)
        found = (pos < len(sorted_ids)) & (sorted_ids[np.minimum(pos, len(sorted_ids) - 1)] == ids)
        if not found.any():
            continue
        X = point_xyz[order[pos[found]]]
        xy = xy[found]
        w2c = image.w2c
        z_model = X @ w2c[:3, :3].T[:, 2] + w2c[2, 3]
        W, H = size_of[image.name]
        dh, dw = depth.shape
        u = np.clip(np.floor(xy[:, 0] * dw / W).astype(int), 0, dw - 1)
        v = np.clip(np.floor(xy[:, 1] * dh / H).astype(int), 0, dh - 1)
        z_sensor = depth[v, u].astype(np.float64)
        ok = (z_sensor > 0) & (z_model > 1e-9)
        ratios.append(z_sensor[ok] / z_model[ok])
    if not ratios:
        return float("nan"), 0
    all_ratios = np.concatenate(ratios)
    if len(all_ratios) == 0:
        return float("nan"), 0
    return float(np.median(all_ratios)), int(len(all_ratios))


# ----------------------------------------------------------------------------------------------
# the reader


def open_colmap_sequence(
    path: str | Path,
    *,
    images_dir: str | Path | None = None,
    depth_dir: str | Path | None = None,
    scale: float | None = None,
    estimate_up: bool = True,
    keep_up_within_deg: float = 2.0,
    depth_unit_m: float | None = None,
    max_depth_scale_images: int = 30,
    estimate_scale: bool = True,
    camera_height_m: float | None = None,
) -> CaptureSequence:
    """Open a COLMAP sparse model (the model folder or a project folder above it).

    images_dir: the photos (default: an ``images`` folder next to the model or up to three folders
      above it). depth_dir: optional sensor depth maps named like the photos (default:
      ``depth/`` beside the images folder when it exists); PNG uint16 millimetres (``depth_unit_m``
      metres per unit), EXR/.npy float metres. scale: metres per model unit; without it, sensor depth
      gives it, else (``estimate_scale``) the cameras' height above the floor, assumed
      ``camera_height_m`` metres (default 1.5), else the model units are taken as metres; the
      sequence warns in the last two cases.
    estimate_up / keep_up_within_deg: rotate the model so that up is +z (cameras, refined with the
      points3D normals) unless it is already within ``keep_up_within_deg`` degrees.
    Raises InputError naming the file for a missing or malformed model, unsupported camera models,
    images listed in the model but missing on disk, or non-rigid poses.
    """
    root = Path(path)
    if not root.exists():
        raise InputError("COLMAP model not found", root)
    if scale is not None and not (math.isfinite(scale) and scale > 0):
        raise ValueError(f"scale must be a positive number of metres per model unit, got {scale}")
    model_dir = find_colmap_model(root)
    if model_dir is None:
        raise InputError("no COLMAP model found (cameras.bin + images.bin or cameras.txt + images.txt, here or in "
                         "sparse/0, sparse, text)", root)
    model_dir = model_dir.resolve()
    depth_folder = Path(depth_dir) if depth_dir is not None else None

    # first pass without keypoints; a second one keeps keypoints of a few images for the depth scale
    cameras, images, points = read_colmap_model(model_dir)
    if not images:
        raise InputError("the model holds no registered images", _model_files(model_dir)["images"])
    images.sort(key=lambda im: natural_sort_key(im.name))
    names = [im.name for im in images]
    if len(set(names)) != len(names):
        dup = next(n for n in names if names.count(n) > 1)
        raise InputError(f"image {dup!r} is listed twice", _model_files(model_dir)["images"])
    images_folder = Path(images_dir) if images_dir is not None else _find_images_dir(model_dir, images[0].name)
    if images_folder is None:
        raise InputError(f"cannot find the photos (looked for {images[0].name!r} in images/ next to the model and "
                         "up to three folders above it); pass images_dir=", model_dir)
    images_folder = images_folder.resolve()
    color_paths = [images_folder / im.name for im in images]
    for p in color_paths:
        if not p.is_file():
            raise InputError(f"image listed in the model is missing ({len(color_paths)} images in the model)", p)
    if depth_folder is None and (images_folder.parent / "depth").is_dir():
        depth_folder = images_folder.parent / "depth"
    depth_paths: list[Path] | None = None
    if depth_folder is not None:
        if not depth_folder.is_dir():
            raise InputError("depth folder not found", depth_folder)
        found = {p.stem: p for p in depth_folder.iterdir() if p.suffix.lower() in (".png", ".exr", ".npy")}
        depth_paths = []
        for im in images:
            stem = Path(im.name).stem
            if stem not in found:
                raise InputError(f"no depth map for image {im.name!r} ({len(found)} depth file(s) for "
                                 f"{len(images)} image(s))", depth_folder / f"{stem}.png")
            depth_paths.append(found[stem])

    model_images_file = _model_files(model_dir)["images"]
    K_list, size_list, dist_index, distortions = [], [], [], []
    dist_of_camera: dict[int, int] = {}
    K_of_camera: dict[int, np.ndarray] = {}
    for im in images:
        if im.camera_id not in cameras:
            raise InputError(f"image {im.name!r} refers to camera {im.camera_id}, which is not in the cameras file",
                             model_images_file)
        cam = cameras[im.camera_id]
        if im.camera_id not in K_of_camera:
            K, dist = camera_intrinsics(cam, _model_files(model_dir)["cameras"])
            K_of_camera[im.camera_id] = K
            if dist is None:
                dist_of_camera[im.camera_id] = -1
            else:
                dist_of_camera[im.camera_id] = len(distortions)
                distortions.append(dist)
        K_list.append(K_of_camera[im.camera_id])
        size_list.append((cam.width, cam.height))
        dist_index.append(dist_of_camera[im.camera_id])

    w2c = np.stack([im.w2c for im in images])
    c2w = invert_rigid(w2c)
    c2w[~np.isfinite(w2c).all(axis=(1, 2))] = np.nan
    for im, pose in zip(images, c2w):
        check_pose(pose, model_images_file, f"image {im.name!r}")

    warnings_list: list[str] = []
    report: dict = {"model": str(model_dir), "images_dir": str(images_folder), "cameras": len(cameras),
                    "points3D": 0 if points is None else int(len(points[0]))}

    def read_depth_m(j: int) -> np.ndarray:
        p = depth_paths[j]
        return decode_depth_bytes(read_file_bytes(p), p, unit_m=depth_unit_m)

    metric = ""
    if scale is not None:
        metric = "user"
    elif depth_paths is not None and points is not None and len(points[0]):
        step = max(1, len(images) // max_depth_scale_images)
        chosen = {im.name for im in images[::step]}
        _, images_kp, _ = read_colmap_model(model_dir, keep_points_for=chosen)
        index_of = {im.name: k for k, im in enumerate(images)}
        depth_of = {im.name: read_depth_m(index_of[im.name]) for im in images_kp if im.name in chosen}
        K_of = {im.name: K_list[index_of[im.name]] for im in images_kp if im.name in chosen}
        size_of = {im.name: size_list[index_of[im.name]] for im in images_kp if im.name in chosen}
        s, samples = scale_from_depth([im for im in images_kp if im.name in chosen], points[0], points[1],
                                      depth_of, K_of, size_of)
        report["depth_scale_samples"] = samples
        if samples >= 20 and math.isfinite(s) and s > 0:
            scale, metric = s, "depth"
            report["scale_from_depth"] = s
        else:
            warnings_list.append(f"could not take the scale from the depth maps ({samples} usable sparse-point "
                                 "samples)")
    unscaled_warning = ""
    if scale is None:
        scale = 1.0
        unscaled_warning = ("COLMAP models have no metric scale: the model's units are taken as metres. Pass "
                            "scale= (metres per model unit), or provide depth maps, for metric planes")
        if not estimate_scale:
            warnings_list.append(unscaled_warning)
    report["scale_m_per_unit"] = float(scale)

    up_points = None
    if points is not None and len(points[1]):
        xyz = points[1][np.isfinite(points[1]).all(axis=1)]
        up_points = xyz

    stems = [Path(n).with_suffix("").as_posix() for n in names]
    seq = finish_sequence(
        format_name="colmap",
        source=model_dir,
        name=images_folder.parent.name if images_folder.name == "images" else model_dir.name,
        frame_names=stems,
        input_poses=c2w,
        K_color=np.stack(K_list),
        K_size=np.array(size_list),
        distortion_index=np.array(dist_index),
        distortions=distortions,
        read_color=lambda j: read_color_rgb(color_paths[j]),
        color_size_of=lambda j: image_size(color_paths[j]),
        read_depth=read_depth_m if depth_paths is not None else None,
        fixed_world_from_input=scale_matrix(scale),
        timestamps=None,
        estimate_up=estimate_up,
        keep_up_within_deg=keep_up_within_deg,
        up_points=up_points,
        max_jump_m=None,
        metric_scale=metric,
        warnings_list=warnings_list,
        report=report,
        estimate_scale=bool(unscaled_warning) and estimate_scale,
        camera_height_m=camera_height_m,
        unscaled_warning=unscaled_warning,
        room_frame=estimate_up,
    )
    seq.color_paths = [color_paths[j] for j in seq.source_index]
    seq.still_photos = is_photo_set(len(seq))
    seq.image_names = [names[j] for j in seq.source_index]
    return seq
