"""Reading predictions and ground truth for ``planarrecon eval``.

A small vectorised PLY reader (ascii and binary, any element order, fixed-size
lists) keeps the custom ``plane_id`` properties that mesh loaders tend to drop.

Accepted inputs:

* prediction: a reconstruction folder holding ``planes_mesh.ply`` (triangle mesh,
  uint32 face property ``plane_id``), or a synthetic scene folder holding
  ``gt/mesh.ply`` (so a scene can be scored against itself), or a ``.ply`` file.
  A folder without either file, or a mesh without faces, is an empty prediction.
* ground truth: a scene folder with ``gt/mesh.ply``, its ``gt`` folder, or the
  ``.ply`` file itself: a triangle mesh with a uint32 vertex property
  ``plane_id`` (0 = not planar).

Plane ids come from a face property ``plane_id`` when the file has one, else
from the vertex property: a face takes its vertices' id when all three agree
and 0 otherwise. Only planar faces (id > 0) are kept.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError

PRED_MESH_NAME = "planes_mesh.ply"
GT_MESH_RELATIVE = Path("gt") / "mesh.ply"

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


@dataclass
class LabelledMesh:
    """A triangle mesh with one plane id per face.

    vertices:    (V, 3) float64 world metres.
    faces:       (F, 3) int64 vertex indices.
    face_labels: (F,) int64 plane ids (> 0 after ``planar_only``).
    path:        the file it came from (None for an absent prediction).
    """

    vertices: np.ndarray
    faces: np.ndarray
    face_labels: np.ndarray
    path: Path | None = None

    @property
    def is_empty(self) -> bool:
        return len(self.faces) == 0

    def planar_only(self) -> "LabelledMesh":
        keep = self.face_labels > 0
        return LabelledMesh(self.vertices, self.faces[keep], self.face_labels[keep], self.path)


# --------------------------------------------------------------------------- PLY


@dataclass
class _Property:
    name: str
    dtype: str  # numpy type code without byte order
    count_dtype: str | None = None  # set for list properties


def _parse_header(raw: bytes, path: Path) -> tuple[str, list[tuple[str, int, list[_Property]]], int]:
    match = re.search(rb"end_header[ \t]*\r?\n", raw[:65536])
    if not raw.startswith(b"ply") or match is None:
        raise InputError("not a PLY file (no 'ply' magic or no end_header)", path)
    lines = raw[: match.start()].decode("ascii", errors="replace").splitlines()
    fmt = None
    elements: list[tuple[str, int, list[_Property]]] = []
    try:
        for line in lines[1:]:
            words = line.split()
            if not words or words[0] in ("comment", "obj_info"):
                continue
            if words[0] == "format":
                fmt = words[1]
            elif words[0] == "element":
                elements.append((words[1], int(words[2]), []))
            elif words[0] == "property":
                if not elements:
                    raise ValueError("property before any element")
                if words[1] == "list":
                    elements[-1][2].append(_Property(words[4], _PLY_TYPES[words[3]], _PLY_TYPES[words[2]]))
                else:
                    elements[-1][2].append(_Property(words[2], _PLY_TYPES[words[1]]))
    except (IndexError, KeyError, ValueError) as exc:
        raise InputError(f"malformed PLY header ({exc!r})", path) from None
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise InputError(f"unsupported PLY format {fmt!r}", path)
    return fmt, elements, match.end()


def _binary_element(raw: bytes, offset: int, count: int, props: list[_Property], order: str, path: Path):
    """Read one binary element whose lists all have the size found in its first row."""
    fields = []
    peek = offset
    for p in props:
        if p.count_dtype is None:
            fields.append((p.name, order + p.dtype))
            peek += np.dtype(p.dtype).itemsize
            continue
        size = 3
        if count > 0:
            if peek + np.dtype(p.count_dtype).itemsize > len(raw):
                raise InputError("file is truncated", path)
            size = int(np.frombuffer(raw, order + p.count_dtype, 1, peek)[0])
        fields.append((p.name + "__count", order + p.count_dtype))
        fields.append((p.name, order + p.dtype, (size,)))
        peek += np.dtype(p.count_dtype).itemsize + size * np.dtype(p.dtype).itemsize
    dtype = np.dtype(fields)
    if offset + count * dtype.itemsize > len(raw):
        raise InputError("file is truncated (or its lists vary in length, which is not supported)", path)
    table = np.frombuffer(raw, dtype, count, offset)
    out = {}
    for p in props:
        if p.count_dtype is not None:
            counts = table[p.name + "__count"]
            if count and np.any(counts != counts[0]):
                raise InputError(f"list property {p.name!r} varies in length; only fixed-size lists are supported", path)
        out[p.name] = np.array(table[p.name])
    return out, offset + count * dtype.itemsize


def _ascii_elements(text: str, elements, path: Path) -> dict[str, dict[str, np.ndarray]]:
    lines = [line for line in text.splitlines() if line.strip()]
    result: dict[str, dict[str, np.ndarray]] = {}
    start = 0
    for name, count, props in elements:
        block = lines[start : start + count]
        start += count
        if len(block) < count:
            raise InputError(f"file is truncated in element {name!r}", path)
        data = {}
        if count == 0:
            for p in props:
                data[p.name] = np.zeros((0, 3) if p.count_dtype else 0, dtype=p.dtype)
            result[name] = data
            continue
        tokens = " ".join(block).split()
        if len(tokens) % count:
            raise InputError(f"rows of element {name!r} differ in length; only fixed-size lists are supported", path)
        try:
            table = np.array(tokens, dtype=np.float64).reshape(count, -1)
        except ValueError:
            raise InputError(f"non-numeric value in element {name!r}", path) from None
        col = 0
        for p in props:
            if p.count_dtype is None:
                data[p.name] = table[:, col].astype(p.dtype)
                col += 1
            else:
                size = int(table[0, col])
                if np.any(table[:, col] != size):
                    raise InputError(f"list property {p.name!r} varies in length; only fixed-size lists are supported", path)
                data[p.name] = table[:, col + 1 : col + 1 + size].astype(p.dtype)
                col += 1 + size
        if col != table.shape[1]:
            raise InputError(f"rows of element {name!r} do not match the header", path)
        result[name] = data
    return result


def read_ply(path: str | Path) -> dict[str, dict[str, np.ndarray]]:
    """Read a PLY file into {element: {property: array}}; lists become (n, k) arrays.

    Raises InputError naming the file when it is missing, unreadable or malformed.
    """
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise InputError(f"cannot read file ({exc.strerror or exc})", path) from None
    fmt, elements, offset = _parse_header(raw, path)
    if fmt == "ascii":
        return _ascii_elements(raw[offset:].decode("ascii", errors="replace"), elements, path)
    order = "<" if fmt == "binary_little_endian" else ">"
    result = {}
    for name, count, props in elements:
        result[name], offset = _binary_element(raw, offset, count, props, order, path)
    return result


# --------------------------------------------------------------------------- labelled meshes


def read_labelled_mesh(path: str | Path) -> LabelledMesh:
    """Read a PLY triangle mesh with a ``plane_id`` face or vertex property (all faces kept).

    Polygons with a fixed vertex count k > 3 are fan-triangulated.
    """
    path = Path(path)
    ply = read_ply(path)
    vertex = ply.get("vertex")
    if vertex is None or not all(k in vertex for k in ("x", "y", "z")):
        raise InputError("no vertex element with x, y, z", path)
    vertices = np.stack([vertex["x"], vertex["y"], vertex["z"]], axis=1).astype(np.float64)
    face = ply.get("face", {})
    index_key = next((k for k in ("vertex_indices", "vertex_index") if k in face), None)
    if face and index_key is None:
        raise InputError("face element has no vertex_indices list", path)
    polygons = face[index_key].astype(np.int64) if index_key else np.zeros((0, 3), dtype=np.int64)
    if polygons.ndim != 2 or (len(polygons) and polygons.shape[1] < 3):
        raise InputError("faces must have at least 3 vertices", path)
    if len(polygons) and (polygons.min() < 0 or polygons.max() >= len(vertices)):
        raise InputError("face vertex index out of range", path)

    if "plane_id" in face:
        labels = face["plane_id"].astype(np.int64).reshape(-1)
    elif "plane_id" in vertex:
        vertex_ids = vertex["plane_id"].astype(np.int64)
        ids = vertex_ids[polygons] if len(polygons) else np.zeros((0, 3), dtype=np.int64)
        labels = np.where(np.all(ids == ids[:, :1], axis=1), ids[:, 0], 0) if len(ids) else np.zeros(0, np.int64)
    else:
        raise InputError("no 'plane_id' property on faces or vertices", path)
    if len(vertices) and not np.all(np.isfinite(vertices)):
        raise InputError("vertex coordinates contain NaN or infinity", path)
    k = polygons.shape[1] if len(polygons) else 3
    if k > 3:  # fan: (0, i, i + 1)
        fans = [polygons[:, [0, i, i + 1]] for i in range(1, k - 1)]
        polygons = np.stack(fans, axis=1).reshape(-1, 3)
        labels = np.repeat(labels, k - 2)
    return LabelledMesh(vertices, polygons.reshape(-1, 3), labels, path)


def find_gt_mesh(path: str | Path) -> Path:
    """The GT mesh file for a scene folder, its ``gt`` folder, or the file itself."""
    path = Path(path)
    if path.is_file():
        return path
    for candidate in (path / GT_MESH_RELATIVE, path / "mesh.ply"):
        if candidate.is_file():
            return candidate
    if not path.exists():
        raise InputError("ground-truth folder does not exist", path)
    raise InputError(f"no ground-truth mesh ({GT_MESH_RELATIVE.as_posix()}) in this folder", path)


def load_ground_truth(path: str | Path) -> LabelledMesh:
    """The planar faces (id > 0) of the GT mesh; InputError if there are none."""
    mesh_path = find_gt_mesh(path)
    mesh = read_labelled_mesh(mesh_path).planar_only()
    if mesh.is_empty:
        raise InputError("ground-truth mesh has no planar faces (plane_id > 0)", mesh_path)
    return mesh


def find_prediction_mesh(path: str | Path) -> Path | None:
    """The prediction mesh in ``path`` (file, reconstruction folder or scene folder), None if absent."""
    path = Path(path)
    if path.is_file():
        return path
    if not path.is_dir():
        raise InputError("prediction folder does not exist", path)
    for candidate in (path / PRED_MESH_NAME, path / GT_MESH_RELATIVE):
        if candidate.is_file():
            return candidate
    return None


def load_prediction(path: str | Path) -> LabelledMesh:
    """The planar faces (id > 0) of the predicted mesh; an empty mesh when there is none."""
    mesh_path = find_prediction_mesh(path)
    if mesh_path is None:
        return LabelledMesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64), np.zeros(0, dtype=np.int64), None)
    return read_labelled_mesh(mesh_path).planar_only()


def write_json_atomic(path: str | Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file in the same folder, then rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
