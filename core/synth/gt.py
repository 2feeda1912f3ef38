"""Writing a synthetic scene: frames in the reference layout and the exact ground truth.

Layout (see DESIGN.md):
    color/N.jpg  depth/N.png (uint16 mm, 0 = invalid)  pose/N.txt (4x4 camera-to-world)
    intrinsic/intrinsic_color.txt  intrinsic/intrinsic_depth.txt (4x4)
    gt/planes.json  gt/mesh.ply (binary; uint32 vertex and face property plane_id)
    gt/instance/N.png (uint16 plane ids, 0 = non-planar or nothing)
Every file is written to a temporary name in its folder and then renamed, so no
reader ever sees half a file.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from ..errors import InputError
from ..io.atomic import write_bytes_atomic as atomic_write_bytes

GT_FORMAT = "planarrecon-synth-gt"
GT_VERSION = 1
OBSERVED_CELL_M = 0.02





def _encode(ext: str, image: np.ndarray, params: list[int] | None = None) -> bytes:
    ok, buf = cv2.imencode(ext, image, params or [])
    if not ok:
        raise RuntimeError(f"OpenCV could not encode a {ext} image")
    return buf.tobytes()


def write_color_jpg(path: str | Path, rgb: np.ndarray, quality: int = 92) -> None:
    """(H, W, 3) uint8 RGB -> JPEG."""
    atomic_write_bytes(path, _encode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, int(quality)]))


def depth_to_mm(depth_m: np.ndarray) -> np.ndarray:
    """Metres (0 = invalid) -> uint16 millimetres (0 = invalid; beyond 65.535 m invalid too)."""
    mm = np.rint(np.asarray(depth_m, dtype=np.float64) * 1000.0)
    mm[(mm < 0) | (mm > 65535) | ~np.isfinite(mm)] = 0
    return mm.astype(np.uint16)


def write_depth_png(path: str | Path, depth_m: np.ndarray) -> None:
    atomic_write_bytes(path, _encode(".png", depth_to_mm(depth_m), [cv2.IMWRITE_PNG_COMPRESSION, 6]))


def write_instance_png(path: str | Path, plane_id: np.ndarray) -> None:
    ids = np.asarray(plane_id)
    if ids.min(initial=0) < 0 or ids.max(initial=0) > 65535:
        raise ValueError("plane ids must fit in uint16")
    atomic_write_bytes(path, _encode(".png", ids.astype(np.uint16), [cv2.IMWRITE_PNG_COMPRESSION, 6]))


def _matrix_text(M: np.ndarray) -> str:
    return "\n".join(" ".join(f"{v:.9f}" for v in row) for row in np.asarray(M, dtype=np.float64)) + "\n"


def write_pose(path: str | Path, c2w: np.ndarray) -> None:
    atomic_write_bytes(path, _matrix_text(c2w).encode())


def write_intrinsics(path: str | Path, K: np.ndarray) -> None:
    K4 = np.eye(4)
    K4[:3, :3] = K
    atomic_write_bytes(path, _matrix_text(K4).encode())


def write_mesh_ply(path: str | Path, mesh) -> None:
    """The scene surface as a binary PLY with uint32 ``plane_id`` on vertices and faces."""
    import trimesh
    from trimesh.exchange.ply import export_ply

    tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False, validate=False)
    tm.vertex_attributes["plane_id"] = mesh.vertex_plane_id.astype(np.uint32)
    tm.face_attributes["plane_id"] = mesh.face_plane_id.astype(np.uint32)
    atomic_write_bytes(path, export_ply(tm, encoding="binary", include_attributes=True))


def read_depth_png(path: str | Path) -> np.ndarray:
    """uint16 mm PNG -> float32 metres."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None or img.dtype != np.uint16 or img.ndim != 2:
        raise InputError("not a 16-bit single-channel depth PNG", path)
    return img.astype(np.float32) / 1000.0


def read_instance_png(path: str | Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None or img.dtype != np.uint16 or img.ndim != 2:
        raise InputError("not a 16-bit single-channel plane-id PNG", path)
    return img


class ObservedSurface:
    """Accumulates which 2 cm cells of every plane some frame saw (exact, noise-free depth)."""

    def __init__(self, scene):
        self.scene = scene
        self.keys: list[np.ndarray] = []
        self.pixels = np.zeros(int(scene.plane_ids.max(initial=0)) + 1, np.int64)
        self.frames = np.zeros_like(self.pixels)

    def add(self, points_world: np.ndarray, plane_id: np.ndarray) -> None:
        sel = plane_id > 0
        ids = plane_id[sel]
        p = points_world[sel]
        if len(ids) == 0:
            return
        counts = np.bincount(ids, minlength=len(self.pixels))
        self.pixels += counts
        self.frames += counts > 0
        row = np.searchsorted(self.scene.plane_ids, ids)
        rel = p - self.scene.origins[row]
        a = np.floor(np.einsum("nk,nk->n", rel, self.scene.e1[row]) / OBSERVED_CELL_M).astype(np.int64)
        b = np.floor(np.einsum("nk,nk->n", rel, self.scene.e2[row]) / OBSERVED_CELL_M).astype(np.int64)
        key = (ids.astype(np.int64) << 42) | ((a + (1 << 20)) << 21) | (b + (1 << 20))
        self.keys.append(np.unique(key))

    def observed_area(self) -> np.ndarray:
        """(max_id + 1,) observed area per plane id, m^2 (number of seen 2 cm cells x cell area)."""
        area = np.zeros(len(self.pixels))
        if self.keys:
            keys = np.unique(np.concatenate(self.keys))
            area += np.bincount((keys >> 42).astype(np.int64), minlength=len(area))[: len(area)]
        return area * OBSERVED_CELL_M ** 2


def planes_document(layout, meta: dict, observed: ObservedSurface | None) -> dict:
    """The gt/planes.json document."""
    area_seen = observed.observed_area() if observed is not None else None
    planes = []
    for f in layout.faces:
        rec = {
            "id": int(f.id),
            "normal": [float(x) for x in f.normal],
            "offset": float(f.offset),
            "polygon": [[float(x) for x in p] for p in f.polygon3d()],
            "holes": [[[float(x) for x in p] for p in h] for h in f.holes3d()],
            "area": float(f.area),
            "centroid": [float(x) for x in f.centroid3d()],
            "label": f.label,
            "object": f.object,
            "part": f.part,
            "material": f.material,
        }
        if observed is not None:
            rec["observed_area"] = float(min(area_seen[f.id], f.area)) if f.id < len(area_seen) else 0.0
            rec["pixels_seen"] = int(observed.pixels[f.id]) if f.id < len(observed.pixels) else 0
            rec["frames_seen"] = int(observed.frames[f.id]) if f.id < len(observed.frames) else 0
        planes.append(rec)
    doc = {"format": GT_FORMAT, "version": GT_VERSION, **meta, "planes": planes}
    doc.setdefault("world_from_input", np.eye(4).tolist())
    return doc


def write_planes_json(path: str | Path, doc: dict) -> None:
    atomic_write_bytes(path, (json.dumps(doc, indent=1) + "\n").encode())
