"""Textured exports of the plane meshes: GLB, OBJ + MTL + PNG atlas, and PLY.

- GLB (glTF 2.0 binary): one node per plane named ``plane_<id>`` (zero-padded to 3 digits) with
  ``extras.plane_id``, its own mesh and a material with its baked texture (PNG, clamped, linear
  mip-mapped filtering). The node's translation is the plane's centroid, so each object's origin
  sits on its plane. glTF is y-up: engine (x, y, z) is written as (x, z, -y), which glTF
  importers (Blender's included) turn back into the engine's z-up world exactly.
- OBJ: one object (``o plane_<id>``) per plane, all using one material whose texture is a single
  atlas PNG (xatlas packing at the planes' texel density). Written y-up like Blender's own OBJ
  exporter, so Blender's default import (forward -Z, up Y) restores the z-up world.
- PLY: binary little-endian, z-up engine world; per-vertex atlas UVs (``s``, ``t``), a uint32 face
  property ``plane_id`` and a ``comment TextureFile`` naming the atlas PNG.
Every file is written to a temporary name in its folder and then renamed into place.
"""

from __future__ import annotations

import json
import os
import struct
from pathlib import Path

import cv2
import numpy as np

from ..planes import PlaneMesh
from .atomic import write_bytes_atomic as atomic_write_bytes

_GLB_MAGIC = 0x46546C67
_CHUNK_JSON = 0x4E4F534A
_CHUNK_BIN = 0x004E4942
_FLOAT, _UINT32 = 5126, 5125
_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963
_LINEAR, _LINEAR_MIPMAP_LINEAR, _CLAMP_TO_EDGE = 9729, 9987, 33071

#: engine z-up -> glTF / OBJ y-up: (x, y, z) -> (x, z, -y)
Y_UP_FROM_Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


def plane_node_name(plane_id: int) -> str:
    """Object / node name of a plane in every export (and in Blender)."""
    return f"plane_{int(plane_id):03d}"





def encode_png(image_rgb: np.ndarray) -> bytes:
    """PNG bytes of an (H, W, 3) uint8 RGB image."""
    ok, data = cv2.imencode(".png", cv2.cvtColor(np.ascontiguousarray(image_rgb), cv2.COLOR_RGB2BGR))
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return data.tobytes()


def _face_normal(mesh: PlaneMesh) -> np.ndarray:
    v, f = np.asarray(mesh.vertices, float), np.asarray(mesh.faces)
    if len(f) == 0:
        return np.array([0.0, 0.0, 1.0])
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]).sum(axis=0)
    return n / max(np.linalg.norm(n), 1e-12)


def _check(meshes: list[PlaneMesh]) -> None:
    ids = [m.plane_id for m in meshes]
    if len(set(ids)) != len(ids):
        raise ValueError("plane ids must be unique for export")
    for m in meshes:
        if m.uv is None or len(m.uv) != len(m.vertices):
            raise ValueError(f"plane {m.plane_id}: needs one uv per vertex")


def glb_bytes(meshes: list[PlaneMesh], extras: dict[int, dict] | None = None,
              scene_name: str = "PlanarRecon") -> bytes:
    """The GLB file content (see the module docstring)."""
    _check(meshes)
    bin_parts: list[bytes] = []
    offset = 0
    views, accessors = [], []

    def add_view(data: bytes, target: int | None) -> int:
        nonlocal offset
        pad = (-offset) % 4
        if pad:
            bin_parts.append(b"\0" * pad)
            offset += pad
        view = {"buffer": 0, "byteOffset": offset, "byteLength": len(data)}
        if target is not None:
            view["target"] = target
        views.append(view)
        bin_parts.append(data)
        offset += len(data)
        return len(views) - 1

    def add_accessor(array: np.ndarray, kind: str, component: int, target: int, minmax: bool = False) -> int:
        view = add_view(np.ascontiguousarray(array).tobytes(), target)
        acc = {"bufferView": view, "componentType": component, "count": int(len(array)), "type": kind}
        if minmax:
            acc["min"] = [float(x) for x in array.min(axis=0)]
            acc["max"] = [float(x) for x in array.max(axis=0)]
        accessors.append(acc)
        return len(accessors) - 1

    nodes, gl_meshes, materials, textures, images = [], [], [], [], []
    for m in meshes:
        name = plane_node_name(m.plane_id)
        verts = np.asarray(m.vertices, float) @ Y_UP_FROM_Z_UP.T
        centre = verts.mean(axis=0)
        pos = (verts - centre).astype(np.float32)
        nrm = np.tile((_face_normal(m) @ Y_UP_FROM_Z_UP.T).astype(np.float32), (len(pos), 1))
        uv = np.asarray(m.uv, np.float32).copy()
        uv[:, 1] = 1.0 - uv[:, 1]  # glTF: (0, 0) is the image's top-left corner
        idx = np.asarray(m.faces, np.uint32).reshape(-1)
        attributes = {
            "POSITION": add_accessor(pos, "VEC3", _FLOAT, _ARRAY_BUFFER, minmax=True),
            "NORMAL": add_accessor(nrm, "VEC3", _FLOAT, _ARRAY_BUFFER),
            "TEXCOORD_0": add_accessor(uv, "VEC2", _FLOAT, _ARRAY_BUFFER),
        }
        material = {"name": name, "doubleSided": True,
                    "pbrMetallicRoughness": {"metallicFactor": 0.0, "roughnessFactor": 1.0}}
        if m.image is not None:
            images.append({"name": name, "mimeType": "image/png",
                           "bufferView": add_view(encode_png(m.image), None)})
            textures.append({"sampler": 0, "source": len(images) - 1, "name": name})
            material["pbrMetallicRoughness"]["baseColorTexture"] = {"index": len(textures) - 1}
        else:
            material["pbrMetallicRoughness"]["baseColorFactor"] = [0.5, 0.5, 0.5, 1.0]
        materials.append(material)
        gl_meshes.append({"name": name, "primitives": [{
            "attributes": attributes, "mode": 4, "material": len(materials) - 1,
            "indices": add_accessor(idx, "SCALAR", _UINT32, _ELEMENT_ARRAY_BUFFER)}]})
        node_extras = {"plane_id": int(m.plane_id)}
        node_extras.update((extras or {}).get(int(m.plane_id), {}))
        nodes.append({"name": name, "mesh": len(gl_meshes) - 1,
                      "translation": [float(x) for x in centre], "extras": node_extras})
    pad = (-offset) % 4
    if pad:
        bin_parts.append(b"\0" * pad)
        offset += pad
    gltf = {
        "asset": {"version": "2.0", "generator": "PlanarRecon for Blender"},
        "scene": 0,
        "scenes": [{"name": scene_name, "nodes": list(range(len(nodes)))}],
        "nodes": nodes, "meshes": gl_meshes, "materials": materials,
        "accessors": accessors, "bufferViews": views,
        "buffers": [{"byteLength": offset}],
    }
    if images:
        gltf.update(images=images, textures=textures, samplers=[{
            "magFilter": _LINEAR, "minFilter": _LINEAR_MIPMAP_LINEAR, "wrapS": _CLAMP_TO_EDGE, "wrapT": _CLAMP_TO_EDGE}])
    js = json.dumps(gltf, separators=(",", ":")).encode("utf-8")
    js += b" " * ((-len(js)) % 4)
    binary = b"".join(bin_parts)
    total = 12 + 8 + len(js) + 8 + len(binary)
    return b"".join([struct.pack("<III", _GLB_MAGIC, 2, total), struct.pack("<II", len(js), _CHUNK_JSON), js,
                     struct.pack("<II", len(binary), _CHUNK_BIN), binary])


def write_glb(meshes: list[PlaneMesh], path: str | os.PathLike, extras: dict[int, dict] | None = None) -> Path:
    """Write the GLB (one textured node per plane); ``extras``: plane id -> JSON-able dict added to
    that node's extras (Blender shows them as custom properties)."""
    return atomic_write_bytes(path, glb_bytes(meshes, extras))


def write_obj(meshes: list[PlaneMesh], path: str | os.PathLike, atlas=None, padding_px: int = 4,
              max_atlas_px: int = 8192) -> dict[str, Path]:
    """Write OBJ + MTL + PNG atlas next to each other (``planes.obj``, ``planes.mtl``,
    ``planes.png`` for path ``planes.obj``). ``atlas``: a prebuilt core.mesh.uv.Atlas, else built
    here. Returns the three paths."""
    from ..mesh.uv import build_atlas

    _check(meshes)
    path = Path(path)
    atlas = atlas or build_atlas(meshes, padding_px, max_atlas_px)
    png, mtl = path.with_suffix(".png"), path.with_suffix(".mtl")
    atomic_write_bytes(png, encode_png(atlas.image))
    material = "planarrecon_atlas"
    atomic_write_bytes(mtl, (f"# PlanarRecon for Blender\nnewmtl {material}\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\n"
                             f"d 1\nillum 1\nmap_Kd {png.name}\n").encode())
    lines = ["# PlanarRecon for Blender: one object per plane, y-up", f"mtllib {mtl.name}"]
    v_base = vt_base = 1
    for k, m in enumerate(meshes):
        vmap, faces, uv = atlas.vertex_maps[k], atlas.faces[k], atlas.uvs[k]
        verts = np.asarray(m.vertices, float)[vmap] @ Y_UP_FROM_Z_UP.T
        n = _face_normal(m) @ Y_UP_FROM_Z_UP.T
        lines.append(f"o {plane_node_name(m.plane_id)}")
        lines.extend(f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in verts)
        lines.extend(f"vt {u:.6f} {v:.6f}" for u, v in uv)
        lines.append(f"vn {n[0]:.6f} {n[1]:.6f} {n[2]:.6f}")
        lines.append(f"usemtl {material}")
        vn = k + 1
        for a, b, c in np.asarray(faces) + v_base:
            ta, tb, tc = a - v_base + vt_base, b - v_base + vt_base, c - v_base + vt_base
            lines.append(f"f {a}/{ta}/{vn} {b}/{tb}/{vn} {c}/{tc}/{vn}")
        v_base += len(verts)
        vt_base += len(uv)
    atomic_write_bytes(path, ("\n".join(lines) + "\n").encode())
    return {"obj": path, "mtl": mtl, "png": png}


def write_textured_ply(meshes: list[PlaneMesh], path: str | os.PathLike, atlas, texture_name: str) -> Path:
    """Binary PLY of all planes (z-up world) with per-vertex atlas UVs and a face ``plane_id``."""
    _check(meshes)
    verts, uvs, faces, ids = [], [], [], []
    base = 0
    for k, m in enumerate(meshes):
        vmap = atlas.vertex_maps[k]
        verts.append(np.asarray(m.vertices, float)[vmap])
        uvs.append(atlas.uvs[k])
        faces.append(np.asarray(atlas.faces[k]) + base)
        ids.append(np.full(len(atlas.faces[k]), m.plane_id, np.uint32))
        base += len(vmap)
    V = np.concatenate(verts) if verts else np.zeros((0, 3))
    UV = np.concatenate(uvs) if uvs else np.zeros((0, 2))
    F = np.concatenate(faces) if faces else np.zeros((0, 3), np.int64)
    I = np.concatenate(ids) if ids else np.zeros(0, np.uint32)
    header = ("ply\nformat binary_little_endian 1.0\ncomment PlanarRecon for Blender\n"
              f"comment TextureFile {texture_name}\n"
              f"element vertex {len(V)}\nproperty float x\nproperty float y\nproperty float z\n"
              "property float s\nproperty float t\n"
              f"element face {len(F)}\nproperty list uchar int vertex_indices\nproperty uint plane_id\n"
              "end_header\n").encode()
    vdt = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("s", "<f4"), ("t", "<f4")])
    vrec = np.empty(len(V), vdt)
    vrec["x"], vrec["y"], vrec["z"] = V[:, 0], V[:, 1], V[:, 2]
    vrec["s"], vrec["t"] = UV[:, 0], UV[:, 1]
    fdt = np.dtype([("n", "u1"), ("v", "<i4", (3,)), ("id", "<u4")])
    frec = np.empty(len(F), fdt)
    frec["n"], frec["v"], frec["id"] = 3, F, I
    return atomic_write_bytes(path, header + vrec.tobytes() + frec.tobytes())


def export_meshes(meshes: list[PlaneMesh], out_dir: str | os.PathLike, stem: str = "planes",
                  extras: dict[int, dict] | None = None, padding_px: int = 4,
                  max_atlas_px: int = 8192) -> dict[str, Path]:
    """Write ``<stem>.glb``, ``<stem>.obj`` / ``.mtl`` / ``.png`` (atlas) and ``<stem>_textured.ply``
    into ``out_dir``. Returns the paths by kind."""
    from ..mesh.uv import build_atlas

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"glb": write_glb(meshes, out / f"{stem}.glb", extras)}
    atlas = build_atlas(meshes, padding_px, max_atlas_px)
    paths.update(write_obj(meshes, out / f"{stem}.obj", atlas))
    paths["ply"] = write_textured_ply(meshes, out / f"{stem}_textured.ply", atlas, paths["png"].name)
    return paths
