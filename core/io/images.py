"""Small image helpers for the readers and writers: decode, completeness checks, header sizes, atomic writes.

Images are read as bytes and decoded with ``cv2.imdecode`` (works for any path, including
non-ASCII ones on Windows, where ``cv2.imread`` fails). EXIF orientation is ignored: the pixel
array is the one stored in the file, which is the array the intrinsics describe.
"""

from __future__ import annotations

import re
import struct
from pathlib import Path

import numpy as np

from ..errors import InputError

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_JPEG_SOI = b"\xff\xd8"
# a marker inside JPEG entropy-coded data: 0xFF followed by anything but a stuffed 0x00,
# a restart marker (D0-D7) or a fill byte 0xFF
_JPEG_MARKER_IN_SCAN = re.compile(rb"\xff[\x01-\xcf\xd8-\xfe]")


def read_file_bytes(path: str | Path) -> bytes:
    """The whole file as bytes; InputError naming the file when it cannot be read."""
    try:
        return Path(path).read_bytes()
    except FileNotFoundError:
        raise InputError("file not found", path) from None
    except OSError as exc:
        raise InputError(f"cannot read file ({exc.strerror or exc})", path) from None


def _jpeg_is_complete(data: bytes) -> tuple[bool, str]:
    """Walk the JPEG markers up to EOI. Returns (ok, problem). Data after EOI is allowed."""
    n = len(data)
    pos = 2
    while True:
        # next marker: 0xFF, optional fill 0xFF bytes, then the marker code
        while pos < n and data[pos] != 0xFF:
            pos += 1  # tolerate stray bytes between segments (some encoders write them)
        while pos < n and data[pos] == 0xFF:
            pos += 1
        if pos >= n:
            return False, "truncated JPEG (ends before the end-of-image marker)"
        marker = data[pos]
        pos += 1
        if marker == 0xD9:  # EOI
            return True, ""
        if marker == 0x01 or 0xD0 <= marker <= 0xD7:  # standalone markers
            continue
        if pos + 2 > n:
            return False, "truncated JPEG (ends inside a segment header)"
        (length,) = struct.unpack(">H", data[pos:pos + 2])
        if length < 2 or pos + length > n:
            return False, "truncated JPEG (ends inside a segment)"
        pos += length
        if marker == 0xDA:  # start of scan: skip the entropy-coded data up to the next marker
            m = _JPEG_MARKER_IN_SCAN.search(data, pos)
            if m is None:
                return False, "truncated JPEG (ends inside the image data)"
            pos = m.start()


def _png_is_complete(data: bytes) -> tuple[bool, str]:
    """Walk the PNG chunks up to IEND. Returns (ok, problem)."""
    n = len(data)
    pos = 8
    while True:
        if pos + 8 > n:
            return False, "truncated PNG (ends before the IEND chunk)"
        length, ctype = struct.unpack(">I4s", data[pos:pos + 8])
        end = pos + 12 + length
        if end > n:
            return False, f"truncated PNG (ends inside a {ctype.decode('latin-1')} chunk)"
        if ctype == b"IEND":
            return True, ""
        pos = end


def check_image_complete(data: bytes, path: str | Path) -> None:
    """Raise InputError when a PNG or JPEG file is cut short (decoders often return a partial image)."""
    if data.startswith(_PNG_SIGNATURE):
        ok, problem = _png_is_complete(data)
    elif data.startswith(_JPEG_SOI):
        ok, problem = _jpeg_is_complete(data)
    else:
        return  # other formats: left to the decoder
    if not ok:
        raise InputError(problem, path)


def _decode(data: bytes, path: str | Path, flags: int) -> np.ndarray:
    import cv2

    if len(data) == 0:
        raise InputError("image file is empty", path)
    check_image_complete(data, path)
    image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), flags)
    if image is None:
        raise InputError("cannot decode image (not a readable PNG/JPEG or corrupt)", path)
    return image


def read_color_rgb(path: str | Path) -> np.ndarray:
    """Read a color image as HxWx3 uint8 RGB (grey images are expanded, alpha is dropped,
    16-bit images are reduced to 8 bits)."""
    import cv2

    bgr = _decode(read_file_bytes(path), path, cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def describe_array_type(image: np.ndarray) -> str:
    channels = 1 if image.ndim == 2 else image.shape[2]
    return f"{image.dtype} with {channels} channel{'s' if channels != 1 else ''}"


def read_depth_uint16(path: str | Path) -> np.ndarray:
    """Read a depth image stored as single-channel uint16 (HxW). Any other dtype or channel count
    is an InputError that says what the file holds."""
    import cv2

    image = _decode(read_file_bytes(path), path, cv2.IMREAD_UNCHANGED)
    if image.dtype != np.uint16 or image.ndim != 2:
        raise InputError(
            f"depth image is {describe_array_type(image)}; expected uint16 with 1 channel "
            "(depth in millimetres, 0 = invalid)",
            path,
        )
    return image


def _jpeg_size(data: bytes) -> tuple[int, int] | None:
    n = len(data)
    pos = 2
    while pos + 4 <= n:
        if data[pos] != 0xFF:
            pos += 1
            continue
        marker = data[pos + 1]
        if marker == 0xFF:
            pos += 1
            continue
        if marker == 0x01 or 0xD0 <= marker <= 0xD9:
            pos += 2
            continue
        (length,) = struct.unpack(">H", data[pos + 2:pos + 4])
        # SOF0..SOF15 except DHT (C4), JPG (C8), DAC (CC)
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            if pos + 9 > n:
                return None
            height, width = struct.unpack(">HH", data[pos + 5:pos + 9])
            return int(width), int(height)
        if marker == 0xDA:
            return None
        pos += 2 + length
    return None


def image_size(path: str | Path) -> tuple[int, int]:
    """(width, height) in pixels, from the PNG/JPEG header when possible (no decoding);
    other formats are decoded."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(65536)
    except FileNotFoundError:
        raise InputError("file not found", path) from None
    except OSError as exc:
        raise InputError(f"cannot read file ({exc.strerror or exc})", path) from None
    if head.startswith(_PNG_SIGNATURE) and len(head) >= 24 and head[12:16] == b"IHDR":
        width, height = struct.unpack(">II", head[16:24])
        return int(width), int(height)
    if head.startswith(_JPEG_SOI):
        size = _jpeg_size(head)
        if size is None:  # SOF beyond the first 64 KiB (large EXIF block): read the whole file
            size = _jpeg_size(read_file_bytes(path))
        if size is not None:
            return size
    import cv2

    image = _decode(read_file_bytes(path), path, cv2.IMREAD_UNCHANGED)
    return int(image.shape[1]), int(image.shape[0])





def encode_image(image: np.ndarray, ext: str, jpeg_quality: int = 95) -> bytes:
    """Encode an array (as cv2 expects it: BGR order for color) to PNG or JPEG bytes."""
    import cv2

    ext = ext.lower() if ext.startswith(".") else "." + ext.lower()
    params: list[int] = []
    if ext in (".jpg", ".jpeg"):
        params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)]
    ok, buf = cv2.imencode(ext, image, params)
    if not ok:
        raise ValueError(f"cannot encode a {image.dtype} {image.shape} image as {ext}")
    return buf.tobytes()
