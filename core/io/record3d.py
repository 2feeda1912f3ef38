"""Reader of Record3D captures: the ``.r3d`` file (a zip), its unzipped folder, and the
"EXR + JPG" export folder.

    capture.r3d (zip) or folder/
      metadata                 JSON: w, h (RGB size), dw, dh (depth size), fps, K (9 values,
                               column-major), poses (N x [qx qy qz qw tx ty tz] camera-to-world),
                               frameTimestamps (s), initPose, cameraType
      rgbd/0.jpg ...           colour frames
      rgbd/0.depth ...         LZFSE-compressed float32 depth, dh x dw metres, NaN = invalid
      rgbd/0.conf ...          optional: LZFSE-compressed uint8 ARKit confidence 0 / 1 / 2
    EXR + JPG export folder/
      metadata.json            the same JSON
      rgb/0.jpg ...            colour frames
      depth/0.exr ...          float32 depth in metres (also depth/0.png uint16 mm, or .npy)
      conf/0.png ...           optional confidence (0 / 1 / 2)

Conventions: poses are ARKit camera transforms (OpenGL camera axes: x right, y up, looking
along -z) in a gravity-aligned y-up world, in metres; the reader converts them with
c2w @ diag(1, -1, -1, 1) and ``ZUP_FROM_YUP``. K is for the RGB size (w, h); depth K is K scaled
to (dw, dh). ``initPose`` is not applied (the poses are already in the session's world).

LZFSE: ``.depth`` and ``.conf`` entries are decoded with the ``lzfse`` package when it is
installed (pip install lzfse); without it only uncompressed LZFSE blocks can be read, and a
compressed depth map is an InputError that says to install it or to export "EXR + JPG".
"""

from __future__ import annotations

import struct
import zipfile
import zlib
from pathlib import Path

import numpy as np

from ..errors import InputError
from .convert import (
    CaptureSequence,
    CV_FROM_GL,
    DEFAULT_MAX_JUMP_M,
    ZUP_FROM_YUP,
    apply_confidence,
    check_intrinsics,
    decode_confidence_bytes,
    decode_depth_bytes,
    finish_sequence,
    json_number,
    json_numbers,
    parse_json_bytes,
    pose_matrix,
    quaternion_to_matrix,
    require_dict,
)
from .images import image_size, read_file_bytes

try:  # optional: the LZFSE reference decoder
    import lzfse as _lzfse  # type: ignore
except ImportError:  # pragma: no cover - depends on the environment
    _lzfse = None

_COLOR_EXT = (".jpg", ".jpeg", ".png")


# ----------------------------------------------------------------------------------------------
# LZFSE


def lzfse_available() -> bool:
    return _lzfse is not None


def decode_lzfse(data: bytes, path: str | Path, what: str) -> bytes:
    """Decompress an LZFSE stream. With the ``lzfse`` package any stream; without it, streams
    made of uncompressed blocks ('bvx-') only. InputError for damaged streams, or a compressed
    one without the package."""
    if _lzfse is not None:
        try:
            return _lzfse.decompress(data)
        except Exception as exc:  # lzfse.error, MemoryError on absurd sizes
            raise InputError(f"{what}: damaged LZFSE data ({type(exc).__name__})", path) from None
    out = bytearray()
    pos = 0
    while True:
        if pos + 4 > len(data):
            raise InputError(f"{what}: truncated LZFSE stream (no end-of-stream block)", path)
        magic = data[pos:pos + 4]
        if magic == b"bvx$":
            return bytes(out)
        if magic == b"bvx-":
            if pos + 8 > len(data):
                raise InputError(f"{what}: truncated LZFSE block", path)
            (n,) = struct.unpack_from("<I", data, pos + 4)
            if pos + 8 + n > len(data):
                raise InputError(f"{what}: truncated LZFSE block", path)
            out += data[pos + 8:pos + 8 + n]
            pos += 8 + n
            continue
        if magic in (b"bvx1", b"bvx2", b"bvxn"):
            raise InputError(f"{what}: LZFSE-compressed data needs the 'lzfse' package (pip install lzfse), or "
                             "export the capture from Record3D as 'EXR + JPG'", path)
        raise InputError(f"{what}: not LZFSE data (block magic {magic!r})", path)


# ----------------------------------------------------------------------------------------------
# containers: a zip or a folder


class _Container:
    """Named entries of a .r3d zip or a folder, read one at a time."""

    def __init__(self, path: Path):
        self.path = path
        self.zip: zipfile.ZipFile | None = None
        if path.is_file():
            try:
                self.zip = zipfile.ZipFile(path)
            except (zipfile.BadZipFile, OSError, EOFError, ValueError) as exc:
                raise InputError(f"not a readable .r3d (zip) file ({exc})", path) from None
            self.names = {info.filename.replace("\\", "/") for info in self.zip.infolist() if not info.is_dir()}
        else:
            self.names = {p.relative_to(path).as_posix() for p in path.rglob("*") if p.is_file()}

    def label(self, name: str) -> Path:
        return self.path / name

    def read(self, name: str) -> bytes:
        if self.zip is None:
            return read_file_bytes(self.path / name)
        try:
            return self.zip.read(name)
        except KeyError:
            raise InputError("entry not found in the .r3d file", self.path / name) from None
        except (zipfile.BadZipFile, zlib.error, EOFError, OSError, ValueError, NotImplementedError) as exc:
            raise InputError(f"damaged entry in the .r3d file ({type(exc).__name__}: {exc})", self.path / name) from None

    def numbered(self, folder: str, extensions: tuple[str, ...]) -> dict[int, str]:
        out: dict[int, str] = {}
        prefix = folder + "/"
        for name in self.names:
            if not name.startswith(prefix):
                continue
            rest = name[len(prefix):]
            if "/" in rest:
                continue
            stem, dot, ext = rest.rpartition(".")
            if dot and "." + ext.lower() in extensions and stem.isdigit():
                if int(stem) in out:
                    raise InputError(f"two files for frame {int(stem)}: {out[int(stem)]} and {name}", self.label(name))
                out[int(stem)] = name
        return out


def is_record3d_input(path: Path) -> bool:
    if path.is_file():
        return path.suffix.lower() == ".r3d"
    if not path.is_dir():
        return False
    return ((path / "metadata").is_file() and (path / "rgbd").is_dir()) or \
        ((path / "metadata.json").is_file() and (path / "rgb").is_dir())


# ----------------------------------------------------------------------------------------------
# the reader


def open_record3d_sequence(
    path: str | Path,
    *,
    min_confidence: int = 1,
    use_depth: bool = True,
    estimate_up: bool = False,
    keep_up_within_deg: float = 10.0,
    max_jump_m: float | None = DEFAULT_MAX_JUMP_M,
) -> CaptureSequence:
    """Open a Record3D capture: a .r3d file, its unzipped folder, or an "EXR + JPG" export folder.

    min_confidence: depth pixels with ARKit confidence below it become invalid. estimate_up: also
    run the camera-based up estimate (off: the ARKit world is gravity-aligned). Raises InputError
    naming the file (for a zip: the archive path / entry) for a damaged archive, malformed
    metadata, frame counts that do not match the poses, damaged images or depth maps, or a
    compressed depth map without an LZFSE decoder.
    """
    src = Path(path)
    if not src.exists():
        raise InputError("Record3D capture not found", src)
    src = src.resolve()
    box = _Container(src)
    if "metadata" in box.names:
        meta_name, layout = "metadata", "r3d"
    elif "metadata.json" in box.names:
        meta_name, layout = "metadata.json", "exr"
    else:
        raise InputError("no Record3D metadata (expected 'metadata' in a .r3d, or metadata.json in an EXR + JPG "
                         "export)", src)
    meta_label = box.label(meta_name)
    meta = require_dict(parse_json_bytes(box.read(meta_name), meta_label, "Record3D metadata"), meta_label,
                        "Record3D metadata")
    w = json_number(meta, "w", meta_label, "metadata", integer=True, positive=True)
    h = json_number(meta, "h", meta_label, "metadata", integer=True, positive=True)
    dw = json_number(meta, "dw", meta_label, "metadata", integer=True, positive=True, default=None)
    dh = json_number(meta, "dh", meta_label, "metadata", integer=True, positive=True, default=None)
    if w > 100_000 or h > 100_000 or (dw or 0) > 100_000 or (dh or 0) > 100_000:
        raise InputError("metadata: image sizes are not valid", meta_label)
    fps = json_number(meta, "fps", meta_label, "metadata", positive=True, default=None)
    if "K" not in meta:
        raise InputError("metadata: missing K (camera intrinsics)", meta_label)
    K = json_numbers(meta["K"], 9, meta_label, "metadata: K").reshape(3, 3).T  # column-major
    check_intrinsics(K, meta_label, "metadata: K")
    if "poses" not in meta:
        raise InputError("metadata: missing poses", meta_label)
    raw_poses = meta["poses"]
    if not isinstance(raw_poses, list) or not raw_poses:
        raise InputError("metadata: poses must be a non-empty list of [qx, qy, qz, qw, tx, ty, tz]", meta_label)
    pose_values = json_numbers(raw_poses, 7 * len(raw_poses), meta_label, "metadata: poses").reshape(-1, 7)
    n = len(pose_values)
    R = quaternion_to_matrix(pose_values[:, :4], scalar_first=False)
    c2w_gl = pose_matrix(R, pose_values[:, 4:])
    c2w_gl[~np.isfinite(c2w_gl).all(axis=(1, 2))] = np.nan
    timestamps = None
    if isinstance(meta.get("frameTimestamps"), list) and len(meta["frameTimestamps"]) == n:
        timestamps = json_numbers(meta["frameTimestamps"], n, meta_label, "metadata: frameTimestamps")
    elif fps:
        timestamps = np.arange(n) / fps

    color_folder = "rgbd" if layout == "r3d" else "rgb"
    colors = box.numbered(color_folder, _COLOR_EXT)
    if len(colors) != n or set(colors) != set(range(n)):
        missing = sorted(set(range(n)) - set(colors))
        where = box.label(f"{color_folder}/{missing[0]}.jpg") if missing else box.label(color_folder)
        raise InputError(f"metadata lists {n} pose(s) but there are {len(colors)} colour frame(s) in {color_folder}/ "
                         "(mismatched counts)", where)
    depth_names: dict[int, str] = {}
    conf_names: dict[int, str] = {}
    if use_depth:
        if layout == "r3d":
            depth_names = box.numbered("rgbd", (".depth",))
            conf_names = box.numbered("rgbd", (".conf",))
        else:
            depth_names = box.numbered("depth", (".exr", ".png", ".npy"))
            conf_names = box.numbered("conf", (".png", ".npy")) or box.numbered("confidence", (".png", ".npy"))
        for names, what in ((depth_names, "depth map"), (conf_names, "confidence map")):
            if names and set(names) != set(range(n)):
                missing = sorted(set(range(n)) - set(names))
                raise InputError(f"{len(names)} {what}(s) for {n} frame(s) (mismatched counts; first missing: frame "
                                 f"{missing[0] if missing else '?'})", box.label(next(iter(names.values()))))
    if depth_names and layout == "r3d" and (dw is None or dh is None):
        raise InputError("metadata: missing dw / dh (the depth size), needed to read .depth files", meta_label)

    def read_color(j: int) -> np.ndarray:
        import cv2

        from .images import check_image_complete

        name = colors[j]
        data = box.read(name)
        label = box.label(name)
        if not data:
            raise InputError("image file is empty", label)
        check_image_complete(data, label)
        bgr = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
        if bgr is None:
            raise InputError("cannot decode image (not a readable JPEG/PNG or corrupt)", label)
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

    def read_depth(j: int) -> np.ndarray:
        name = depth_names[j]
        label = box.label(name)
        data = box.read(name)
        if layout == "r3d":
            raw = decode_lzfse(data, label, "depth map")
            if len(raw) != 4 * dw * dh:
                raise InputError(f"depth map holds {len(raw)} bytes; {dw}x{dh} float32 needs {4 * dw * dh}", label)
            depth = np.frombuffer(raw, dtype="<f4").reshape(dh, dw).copy()
            depth[~np.isfinite(depth) | (depth < 0)] = 0.0
        else:
            depth = decode_depth_bytes(data, label)
        if conf_names:
            cname = conf_names[j]
            clabel = box.label(cname)
            cdata = box.read(cname)
            if layout == "r3d":
                craw = decode_lzfse(cdata, clabel, "confidence map")
                if len(craw) != depth.size:
                    raise InputError(f"confidence map holds {len(craw)} values for a {depth.shape[1]}x{depth.shape[0]} "
                                     "depth map", clabel)
                conf = np.frombuffer(craw, dtype=np.uint8).reshape(depth.shape)
            else:
                conf = decode_confidence_bytes(cdata, clabel)
            depth = apply_confidence(depth, conf, min_confidence, clabel)
        return depth

    def color_size_of(j: int) -> tuple[int, int]:
        if box.zip is None:
            return image_size(box.label(colors[j]))
        rgb = read_color(j)
        return int(rgb.shape[1]), int(rgb.shape[0])

    input_poses = c2w_gl @ CV_FROM_GL
    seq = finish_sequence(
        format_name="record3d",
        source=src,
        name=src.stem if src.is_file() else src.name,
        frame_names=[str(k) for k in range(n)],
        input_poses=input_poses,
        K_color=np.repeat(K[None], n, axis=0),
        K_size=np.repeat(np.array([[w, h]]), n, axis=0),
        distortion_index=np.full(n, -1),
        distortions=[],
        read_color=read_color,
        read_depth=read_depth if depth_names else None,
        fixed_world_from_input=ZUP_FROM_YUP,
        timestamps=timestamps,
        estimate_up=estimate_up,
        keep_up_within_deg=keep_up_within_deg,
        max_jump_m=max_jump_m,
        metric_scale="metric",
        report={"layout": layout, "rgb_size": [w, h], "depth_size": None if dw is None else [dw, dh],
                "fps": fps, "camera_type": meta.get("cameraType"), "min_confidence": int(min_confidence),
                "lzfse_decoder": "lzfse" if _lzfse is not None else "uncompressed blocks only"},
        color_size_of=color_size_of,
    )
    seq.container = box
    return seq
