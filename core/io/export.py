"""Writers for the reconstruction outputs: planes.json, planes.ply, planes_mesh.ply.

Every file is written atomically (a temporary file in the same folder, then os.replace),
so a reader never sees half a file. Everything is in the engine's z-up metric world;
planes.json records ``world_from_input`` to map results back into the input's world.

Plane polygons come from core.mesh (``build_plane_meshes``) when that module is
available; otherwise a simple FALLBACK is used here: the convex hull of each plane's
support points, fan-triangulated.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from ..planes import Plane, PlaneMesh
from .atomic import write_bytes_atomic

# ----------------------------------------------------------------------------- atomic writing




def _ply_type(dtype: np.dtype) -> str:
    names = {"f4": "float", "f8": "double", "u1": "uchar", "i1": "char", "u2": "ushort", "i2": "short",
             "u4": "uint", "i4": "int"}
    return names[np.dtype(dtype).str[1:]]


def ply_bytes(vertices: np.ndarray, vertex_props: dict[str, np.ndarray] | None = None,
              faces: np.ndarray | None = None, face_props: dict[str, np.ndarray] | None = None) -> bytes:
    """A binary little-endian PLY: float32 x, y, z per vertex plus ``vertex_props`` (name -> (V,)
    array, dtype kept), optionally triangles (F, 3) with ``face_props`` (name -> (F,) array)."""
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    vfields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    vprops = {k: np.asarray(a) for k, a in (vertex_props or {}).items()}
    vfields += [(k, a.dtype.newbyteorder("<")) for k, a in vprops.items()]
    vrec = np.empty(len(v), dtype=vfields)
    vrec["x"], vrec["y"], vrec["z"] = v[:, 0], v[:, 1], v[:, 2]
    for k, a in vprops.items():
        vrec[k] = a
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(v)}"]
    header += [f"property {_ply_type(np.dtype(t))} {k}" for k, t in vfields]
    body = [vrec.tobytes()]
    if faces is not None:
        f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
        fprops = {k: np.asarray(a) for k, a in (face_props or {}).items()}
        ffields = [("n", "u1"), ("vertex_indices", "<i4", (3,))]
        ffields += [(k, a.dtype.newbyteorder("<")) for k, a in fprops.items()]
        frec = np.empty(len(f), dtype=ffields)
        frec["n"] = 3
        frec["vertex_indices"] = f
        for k, a in fprops.items():
            frec[k] = a
        header += [f"element face {len(f)}", "property list uchar int vertex_indices"]
        header += [f"property {_ply_type(np.dtype(fl[1]))} {fl[0]}" for fl in ffields[2:]]
        body.append(frec.tobytes())
    header.append("end_header")
    return ("\n".join(header) + "\n").encode("ascii") + b"".join(body)


# ----------------------------------------------------------------------------- plane geometry helpers

def plane_basis(normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors (u, v) spanning the plane, with u x v = normal."""
    n = np.asarray(normal, dtype=np.float64)
    n = n / np.linalg.norm(n)
    helper = np.array([0.0, 0.0, 1.0]) if abs(n[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    u = np.cross(helper, n)
    u /= np.linalg.norm(u)
    return u, np.cross(n, u)


def project_to_plane(points: np.ndarray, normal: np.ndarray, offset: float) -> np.ndarray:
    """Points (N, 3) moved along the unit normal onto ``normal . x + offset = 0``."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    n = np.asarray(normal, dtype=np.float64)
    n = n / np.linalg.norm(n)
    return p - (p @ n + float(offset))[:, None] * n[None, :]


def _hull_2d(uv: np.ndarray) -> np.ndarray | None:
    """Indices of the convex hull of 2-D points, counter-clockwise; None when degenerate."""
    if len(uv) < 3:
        return None
    from scipy.spatial import ConvexHull, QhullError

    try:
        hull = ConvexHull(uv)
    except (QhullError, ValueError):
        return None
    return hull.vertices  # counter-clockwise for 2-D input


def support_hull_area_m2(plane: Plane) -> float:
    """Area (m2) of the convex hull of a plane's support points on the plane."""
    if plane.points is None or len(plane.points) < 3:
        return 0.0
    u, v = plane_basis(plane.normal)
    p = project_to_plane(plane.points, plane.normal, plane.offset)
    uv = np.stack([p @ u, p @ v], axis=1)
    idx = _hull_2d(uv)
    if idx is None:
        return 0.0
    x, y = uv[idx, 0], uv[idx, 1]
    return float(0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def fallback_plane_mesh(plane: Plane) -> PlaneMesh | None:
    """FALLBACK polygon (used only when core.mesh is unavailable): the convex hull of the plane's
    support points on the plane, fan-triangulated, counter-clockwise seen from the normal side.
    None when the points do not span an area."""
    if plane.points is None or len(plane.points) < 3:
        return None
    u, v = plane_basis(plane.normal)
    p = project_to_plane(plane.points, plane.normal, plane.offset)
    uv = np.stack([p @ u, p @ v], axis=1)
    idx = _hull_2d(uv)
    if idx is None:
        return None
    ring_uv = uv[idx]
    verts = project_to_plane(p[idx], plane.normal, plane.offset)
    k = len(idx)
    faces = np.stack([np.zeros(k - 2, np.int64), np.arange(1, k - 1), np.arange(2, k)], axis=1)
    lo, span = ring_uv.min(axis=0), np.maximum(np.ptp(ring_uv, axis=0), 1e-9)
    return PlaneMesh(plane_id=int(plane.id), vertices=verts, faces=faces,
                     uv=((ring_uv - lo) / span).astype(np.float32), uv_metric=ring_uv - lo, outline=[verts.copy()])


def build_meshes(planes: list[Plane], mesh_config: Any = None,
                 camera_centres_m: np.ndarray | None = None) -> tuple[list[PlaneMesh], str]:
    """Plane polygons: core.mesh's ``build_plane_meshes`` when it is available (``mesh_config`` default:
    MeshConfig(); ``camera_centres_m``: the keyframe cameras, see there), else the convex-hull
    fallback. Returns (meshes, source) with source 'core.mesh' or 'fallback-convex-hull'."""
    try:
        from ..mesh.build import build_plane_meshes
    except ImportError:
        meshes = [m for m in (fallback_plane_mesh(p) for p in planes) if m is not None]
        return meshes, "fallback-convex-hull"
    if mesh_config is None:
        from ..config import MeshConfig

        mesh_config = MeshConfig()
    return list(build_plane_meshes(planes, mesh_config, camera_centres_m)), "core.mesh"


# ----------------------------------------------------------------------------- labels

def label_planes(planes: list[Plane], areas_m2: Iterable[float] | None = None) -> list[str]:
    """``core.labels.label_planes`` (the map's rule, with TrackConfig's thresholds) for ``Plane``
    records; ``areas_m2``: one area per plane (default: the support points' convex hull area)."""
    from ..config import TrackConfig
    from ..labels import label_planes as rule

    if not planes:
        return []
    cfg = TrackConfig()
    areas = list(areas_m2) if areas_m2 is not None else [support_hull_area_m2(p) for p in planes]
    return rule([p.normal for p in planes], [p.offset for p in planes], areas, angle_deg=cfg.label_angle_deg,
                min_area_m2=cfg.label_min_area_m2, wall_min_area_m2=cfg.label_wall_min_area_m2)


# ----------------------------------------------------------------------------- outputs

def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (np.floating,)):
        return float(x)
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x


def planes_json_dict(result: Any, meshes: list[PlaneMesh], mesh_source: str) -> dict:
    """The planes.json content for a ReconstructionResult-like object (planes, keyframe_indices,
    world_from_input, config, timings; optional sequence_name, backend, cancelled, warnings)."""
    by_id = {m.plane_id: m for m in meshes}
    planes_out = []
    for p in result.planes:
        m = by_id.get(int(p.id))
        n = np.asarray(p.normal, float)
        n = n / np.linalg.norm(n)
        planes_out.append({
            "id": int(p.id),
            "normal": n.tolist(),
            "offset": float(p.offset),
            "centroid": np.asarray(p.centroid, float).tolist(),
            "area": float(m.area) if m is not None else support_hull_area_m2(p),
            "boundary": (np.asarray(m.outline[0], float).tolist() if m is not None and m.outline
                         else []),
            "holes": ([np.asarray(h, float).tolist() for h in m.outline[1:]] if m is not None else []),
            "parts": ([{"boundary": np.asarray(loops[0], float).tolist(),
                        "holes": [np.asarray(h, float).tolist() for h in loops[1:]]}
                       for loops in m.more_outlines] if m is not None else []),
            "label": p.label,
            "support": float(p.support),
            "n_points": int(len(p.points)) if p.points is not None else 0,
            "fragments_seen": [int(f) for f in p.fragments_seen],
        })
    config = result.config.to_dict() if hasattr(result.config, "to_dict") else result.config
    return _jsonable({
        "format": "planarrecon-planes",
        "version": 1,
        "sequence": getattr(result, "sequence_name", None),
        "geometry_backend": getattr(result, "backend", None),
        "cancelled": bool(getattr(result, "cancelled", False)),
        "world_from_input": np.asarray(result.world_from_input, float),
        "keyframe_indices": [int(k) for k in result.keyframe_indices],
        "config": config,
        "timings": result.timings,
        "warnings": list(getattr(result, "warnings", [])),
        "polygon_source": mesh_source,
        "planes": planes_out,
    })


def write_planes_json(path: str | Path, result: Any, meshes: list[PlaneMesh], mesh_source: str) -> Path:
    data = planes_json_dict(result, meshes, mesh_source)
    return write_bytes_atomic(path, (json.dumps(data, indent=1) + "\n").encode("utf-8"))


def write_planes_ply(path: str | Path, planes: list[Plane]) -> Path:
    """Binary PLY point cloud of every plane's support points projected onto it, uint32 ``plane_id``."""
    pts, ids = [], []
    for p in planes:
        if p.points is None or len(p.points) == 0:
            continue
        pts.append(project_to_plane(p.points, p.normal, p.offset))
        ids.append(np.full(len(p.points), int(p.id), np.uint32))
    v = np.vstack(pts) if pts else np.zeros((0, 3))
    i = np.concatenate(ids) if ids else np.zeros(0, np.uint32)
    return write_bytes_atomic(path, ply_bytes(v, {"plane_id": i}))


def write_planes_mesh_ply(path: str | Path, meshes: list[PlaneMesh]) -> Path:
    """All plane polygons as one binary PLY triangle mesh with a uint32 face property ``plane_id``."""
    verts, faces, ids, base = [], [], [], 0
    for m in meshes:
        if len(m.faces) == 0:
            continue
        verts.append(np.asarray(m.vertices, float))
        faces.append(np.asarray(m.faces, np.int64) + base)
        ids.append(np.full(len(m.faces), int(m.plane_id), np.uint32))
        base += len(m.vertices)
    v = np.vstack(verts) if verts else np.zeros((0, 3))
    f = np.vstack(faces) if faces else np.zeros((0, 3), np.int64)
    i = np.concatenate(ids) if ids else np.zeros(0, np.uint32)
    return write_bytes_atomic(path, ply_bytes(v, faces=f, face_props={"plane_id": i}))


def write_outputs(result: Any, out_dir: str | Path, meshes: list[PlaneMesh] | None = None) -> dict[str, Path]:
    """Write planes.json, planes.ply and planes_mesh.ply of ``result`` into ``out_dir``.

    ``meshes``: plane polygons; built with ``build_meshes`` (core.mesh or the fallback) when None.
    Returns {file name: path}.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    source = "given"
    if meshes is None:
        meshes, source = build_meshes(result.planes, getattr(result.config, "mesh", None))
    return {
        "planes.json": write_planes_json(out / "planes.json", result, meshes, source),
        "planes.ply": write_planes_ply(out / "planes.ply", result.planes),
        "planes_mesh.ply": write_planes_mesh_ply(out / "planes_mesh.ply", meshes),
    }
