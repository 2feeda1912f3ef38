"""The layout as one triangle soup: what Blender renders and what gt/mesh.ply stores.

Vertices are never shared between plane instances (each planar face has its own),
so every triangle's plane id is well defined; clutter meshes keep their own shared
vertices (plane id 0).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .geometry import to_3d, triangulate


@dataclass
class SceneMesh:
    """vertices (V, 3) world metres; faces (F, 3) int64 counter-clockwise seen from the visible side;
    uv (V, 2) metric face coordinates (or [0, 1] on 'fit' faces; 0 on clutter);
    vertex_plane_id (V,) / face_plane_id (F,) uint32 (0 = not planar);
    face_material (F,) index into material_names; face_smooth (F,) bool (clutter)."""

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    vertex_plane_id: np.ndarray
    face_plane_id: np.ndarray
    face_material: np.ndarray
    material_names: list[str]
    face_smooth: np.ndarray


def build_scene_mesh(layout) -> SceneMesh:
    """Triangulate every planar face (exactly covering its polygon) and append the clutter meshes."""
    names = sorted(layout.materials)
    index = {n: i for i, n in enumerate(names)}
    V, F, UV, VID, FID, FM, FS = [], [], [], [], [], [], []
    base = 0
    for f in layout.faces:
        v2, tris = triangulate(f.outer, f.holes)
        if f.uv_fit:
            lo, hi = f.outer.min(axis=0), f.outer.max(axis=0)
            uv = (v2 - lo) / np.maximum(hi - lo, 1e-12)
        else:
            uv = v2
        V.append(to_3d(v2, f.origin, f.e1, f.e2))
        UV.append(uv)
        F.append(tris + base)
        VID.append(np.full(len(v2), f.id))
        FID.append(np.full(len(tris), f.id))
        FM.append(np.full(len(tris), index[f.material]))
        FS.append(np.zeros(len(tris), bool))
        base += len(v2)
    for c in layout.clutter:
        V.append(c.vertices)
        UV.append(np.zeros((len(c.vertices), 2)))
        F.append(c.faces + base)
        VID.append(np.zeros(len(c.vertices)))
        FID.append(np.zeros(len(c.faces)))
        FM.append(np.full(len(c.faces), index[c.material]))
        FS.append(np.full(len(c.faces), bool(c.smooth)))
        base += len(c.vertices)
    return SceneMesh(
        vertices=np.concatenate(V).astype(np.float64),
        faces=np.concatenate(F).astype(np.int64),
        uv=np.concatenate(UV).astype(np.float64),
        vertex_plane_id=np.concatenate(VID).astype(np.uint32),
        face_plane_id=np.concatenate(FID).astype(np.uint32),
        face_material=np.concatenate(FM).astype(np.int64),
        material_names=names,
        face_smooth=np.concatenate(FS),
    )
