"""Texture encoding for the Blender side, done off the main thread (no bpy here).

Packing a Blender image made from raw pixels encodes it as PNG on the main thread, which dominates
the cost of creating textured objects; encoding in the worker thread and packing the bytes keeps
the UI responsive and plane creation fast.
"""

from __future__ import annotations

import numpy as np


def encode_png(rgb: np.ndarray) -> bytes | None:
    """PNG bytes of an HxWx3 uint8 RGB image (row 0 = top); None when OpenCV is not available."""
    try:
        import cv2
    except ImportError:
        return None
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"image must be HxWx3 uint8, got {rgb.dtype} {rgb.shape}")
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb[:, :, ::-1]))
    if not ok:
        raise ValueError("PNG encoding failed")
    return buf.tobytes()
