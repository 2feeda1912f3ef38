"""Render a synthetic room's colour frames with Blender (Cycles on the CPU) through bpy.

bpy is imported inside the functions only. The Blender scene is built from the very
same triangles as the ground truth (``scene_mesh.build_scene_mesh``): one mesh object
per material, vertices never shared between plane instances, metric UVs on planar
faces, object coordinates on clutter. The camera reproduces the pinhole K exactly
(square pixels; the principal point through the lens shift) and is placed with
matrix_world = c2w @ diag(1, -1, -1, 1). Colour frames are written as 8-bit PNGs;
sensor noise and JPEG encoding are applied afterwards (noise.py, gt.py).

``mode='id'`` renders a flat emission image whose colour encodes each pixel's plane id
(one sample at the pixel centre): tests use it to prove the Blender camera, poses and
geometry agree with the ray-cast ground truth.
"""

from __future__ import annotations

import contextlib
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from .materials import MaterialSpec, linear_to_srgb, srgb_to_linear
from .scene_mesh import SceneMesh


@dataclass
class RenderSettings:
    """How frames are rendered.

    samples:       Cycles samples per pixel.
    denoise:       OpenImageDenoise on the result (when the build has it).
    motion_blur:   camera motion blur over ``shutter`` frames (the path between frames).
    seed:          Cycles sampling seed.
    threads:       0 = all cores.
    engine:        'CYCLES' or 'WORKBENCH' (flat studio lighting, image textures only; fast).
    max_bounces:   light bounces (indirect light), kept low for speed.
    """

    samples: int = 4
    denoise: bool = True
    motion_blur: bool = False
    shutter: float = 0.5
    seed: int = 0
    threads: int = 0
    engine: str = "CYCLES"
    max_bounces: int = 2
    denoise_quality: str = "FAST"


def id_palette(max_id: int) -> np.ndarray:
    """(max_id + 1, 3) distinct sRGB uint8 colours per plane id; id 0 (clutter) is black."""
    rng = np.random.default_rng(12345)
    pal = rng.integers(24, 232, size=(max_id + 1, 3)).astype(np.uint8)
    pal[0] = 0
    return pal


def _socket(sockets, identifier: str):
    for s in sockets:
        if s.identifier == identifier:
            return s
    raise KeyError(identifier)


def _make_material(bpy, spec: MaterialSpec):
    mat = bpy.data.materials.new(spec.name)
    nt = mat.node_tree
    nodes, links = nt.nodes, nt.links
    bsdf = nodes.get("Principled BSDF")
    out = nodes.get("Material Output")
    mat.diffuse_color = (*[float(x) for x in linear_to_srgb(spec.mean_color)], 1.0)
    if spec.kind == "emission":
        nodes.remove(bsdf)
        em = nodes.new("ShaderNodeEmission")
        em.inputs["Color"].default_value = (*spec.color_a, 1.0)
        em.inputs["Strength"].default_value = float(spec.emission)
        links.new(em.outputs["Emission"], out.inputs["Surface"])
        return mat
    bsdf.inputs["Roughness"].default_value = float(spec.roughness)
    if spec.kind == "plain":
        bsdf.inputs["Base Color"].default_value = (*spec.color_a, 1.0)
        return mat
    coord = nodes.new("ShaderNodeTexCoord")
    mapping = nodes.new("ShaderNodeMapping")
    mapping.inputs["Scale"].default_value = (spec.scale, spec.scale, spec.scale)
    links.new(coord.outputs["Object" if spec.coords == "object" else "UV"], mapping.inputs["Vector"])
    vec = mapping.outputs["Vector"]

    def mix_by(fac_socket):
        mul = nodes.new("ShaderNodeMath")
        mul.operation = "MULTIPLY"
        mul.inputs[1].default_value = float(spec.contrast)
        links.new(fac_socket, mul.inputs[0])
        mix = nodes.new("ShaderNodeMix")
        mix.data_type = "RGBA"
        links.new(mul.outputs[0], _socket(mix.inputs, "Factor_Float"))
        _socket(mix.inputs, "A_Color").default_value = (*spec.color_a, 1.0)
        _socket(mix.inputs, "B_Color").default_value = (*spec.color_b, 1.0)
        links.new(_socket(mix.outputs, "Result_Color"), bsdf.inputs["Base Color"])

    if spec.kind == "noise":
        tex = nodes.new("ShaderNodeTexNoise")
        tex.inputs["Scale"].default_value = 1.0
        tex.inputs["Detail"].default_value = float(spec.detail)
        links.new(vec, tex.inputs["Vector"])
        mix_by(tex.outputs["Fac"])
    elif spec.kind == "voronoi":
        tex = nodes.new("ShaderNodeTexVoronoi")
        tex.inputs["Scale"].default_value = 1.0
        links.new(vec, tex.inputs["Vector"])
        mix_by(tex.outputs["Distance"])
    elif spec.kind == "wave":
        tex = nodes.new("ShaderNodeTexWave")
        tex.inputs["Scale"].default_value = 1.0
        tex.inputs["Distortion"].default_value = 4.0
        links.new(vec, tex.inputs["Vector"])
        mix_by(tex.outputs["Fac"])
    elif spec.kind == "brick":
        tex = nodes.new("ShaderNodeTexBrick")
        tex.inputs["Scale"].default_value = 1.0
        tex.inputs["Color1"].default_value = (*spec.color_a, 1.0)
        tex.inputs["Color2"].default_value = (*spec.color_b, 1.0)
        tex.inputs["Mortar"].default_value = (*spec.color_c, 1.0)
        tex.inputs["Mortar Size"].default_value = 0.015
        links.new(vec, tex.inputs["Vector"])
        links.new(tex.outputs["Color"], bsdf.inputs["Base Color"])
    elif spec.kind == "checker":
        tex = nodes.new("ShaderNodeTexChecker")
        tex.inputs["Scale"].default_value = 1.0
        tex.inputs["Color1"].default_value = (*spec.color_a, 1.0)
        tex.inputs["Color2"].default_value = (*spec.color_b, 1.0)
        links.new(vec, tex.inputs["Vector"])
        links.new(tex.outputs["Color"], bsdf.inputs["Base Color"])
    elif spec.kind == "image":
        h, w = spec.image.shape[:2]
        img = bpy.data.images.new(f"{spec.name}_img", w, h, alpha=False)
        rgba = np.ones((h, w, 4), np.float32)
        rgba[..., :3] = spec.image[::-1].astype(np.float32) / 255.0  # Blender rows run bottom-up
        img.pixels.foreach_set(rgba.ravel())
        img.pack()
        tex = nodes.new("ShaderNodeTexImage")
        tex.image = img
        tex.interpolation = "Linear"
        links.new(vec, tex.inputs["Vector"])
        links.new(tex.outputs["Color"], bsdf.inputs["Base Color"])
    else:
        raise ValueError(f"unknown material kind {spec.kind!r}")
    return mat


def _id_material(bpy):
    mat = bpy.data.materials.new("plane_id_emission")
    nt = mat.node_tree
    nodes, links = nt.nodes, nt.links
    nodes.remove(nodes.get("Principled BSDF"))
    attr = nodes.new("ShaderNodeAttribute")
    attr.attribute_name = "id_color"
    em = nodes.new("ShaderNodeEmission")
    em.inputs["Strength"].default_value = 1.0
    links.new(attr.outputs["Color"], em.inputs["Color"])
    links.new(em.outputs["Emission"], nodes.get("Material Output").inputs["Surface"])
    return mat


def _add_mesh_object(bpy, name: str, verts: np.ndarray, tris: np.ndarray, uv: np.ndarray, smooth: np.ndarray,
                     material, id_colors: np.ndarray | None = None):
    me = bpy.data.meshes.new(name)
    n_v, n_t = len(verts), len(tris)
    me.vertices.add(n_v)
    me.vertices.foreach_set("co", verts.astype(np.float32).ravel())
    me.loops.add(3 * n_t)
    me.loops.foreach_set("vertex_index", tris.astype(np.int32).ravel())
    me.polygons.add(n_t)
    me.polygons.foreach_set("loop_start", (3 * np.arange(n_t)).astype(np.int32))
    me.polygons.foreach_set("loop_total", np.full(n_t, 3, np.int32))
    me.polygons.foreach_set("use_smooth", smooth.astype(bool))
    uv_layer = me.uv_layers.new(name="UVMap")
    uv_layer.data.foreach_set("uv", uv[tris].astype(np.float32).ravel())
    if id_colors is not None:
        attr = me.color_attributes.new("id_color", "FLOAT_COLOR", "CORNER")
        rgba = np.ones((n_t, 3, 4), np.float32)
        rgba[..., :3] = id_colors[:, None, :]
        attr.data.foreach_set("color", rgba.ravel())
    me.update(calc_edges=True)
    me.validate()
    me.materials.append(material)
    ob = bpy.data.objects.new(name, me)
    bpy.context.scene.collection.objects.link(ob)
    return ob


def _setup_camera(bpy, scene, K: np.ndarray, width: int, height: int):
    if abs(K[0, 0] - K[1, 1]) > 1e-6 * K[0, 0] or abs(K[0, 1]) > 1e-12:
        raise ValueError("the Blender camera needs square pixels and no skew (fx == fy, K[0,1] == 0)")
    cam = bpy.data.cameras.new("camera")
    cam.lens_unit = "MILLIMETERS"
    size = max(width, height)
    cam.sensor_fit = "HORIZONTAL" if width >= height else "VERTICAL"
    cam.sensor_width = cam.sensor_height = 36.0
    cam.lens = float(K[0, 0]) * 36.0 / size
    cam.shift_x = float((width / 2.0 - K[0, 2]) / size)
    cam.shift_y = float((K[1, 2] - height / 2.0) / size)
    cam.clip_start = 0.01
    cam.clip_end = 200.0
    ob = bpy.data.objects.new("camera", cam)
    scene.collection.objects.link(ob)
    scene.camera = ob
    return ob


@contextlib.contextmanager
def _quiet_stdout(enabled: bool = True):
    """Silence Blender's per-frame progress lines (written by C code to file descriptor 1)."""
    if not enabled:
        yield
        return
    sys.stdout.flush()
    saved = os.dup(1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)


def _blender_matrix(c2w: np.ndarray):
    import mathutils

    M = np.asarray(c2w, dtype=np.float64) @ np.diag([1.0, -1.0, -1.0, 1.0])
    return mathutils.Matrix([list(map(float, row)) for row in M])


def render_frames(layout, mesh: SceneMesh, poses: np.ndarray, K: np.ndarray, width: int, height: int,
                  out_paths: list[Path], settings: RenderSettings, mode: str = "color",
                  progress: Callable[[int, int], None] | None = None, quiet: bool = True) -> None:
    """Render one 8-bit RGB PNG per pose to ``out_paths`` (mode 'color' or 'id').

    quiet: hide Blender's own progress output while rendering.
    """
    with _quiet_stdout(quiet):
        import bpy

        bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    scene.render.resolution_x = int(width)
    scene.render.resolution_y = int(height)
    scene.render.resolution_percentage = 100
    scene.render.pixel_aspect_x = scene.render.pixel_aspect_y = 1.0
    scene.render.image_settings.file_format = "PNG"
    scene.render.image_settings.color_mode = "RGB"
    scene.render.image_settings.color_depth = "8"
    scene.render.image_settings.compression = 0
    scene.render.use_persistent_data = True
    scene.render.threads_mode = "FIXED" if settings.threads > 0 else "AUTO"
    if settings.threads > 0:
        scene.render.threads = int(settings.threads)
    world = bpy.data.worlds.new("world")
    scene.world = world
    bg = world.node_tree.nodes.get("Background")
    if mode == "id":
        bg.inputs["Color"].default_value = (0, 0, 0, 1)
        bg.inputs["Strength"].default_value = 0.0
    else:
        bg.inputs["Color"].default_value = (0.05, 0.06, 0.08, 1)
        bg.inputs["Strength"].default_value = 1.0
    engine = "CYCLES" if mode == "id" else settings.engine.upper()
    scene.render.engine = "BLENDER_WORKBENCH" if engine == "WORKBENCH" else "CYCLES"
    vs = scene.view_settings
    if mode == "id":
        vs.view_transform = "Standard"
        vs.look = "None"
        vs.exposure = 0.0
        vs.gamma = 1.0
    else:
        try:
            vs.view_transform = "AgX"
            vs.look = layout.look
        except TypeError:
            vs.view_transform = "Standard"
        vs.exposure = float(layout.exposure)
    if scene.render.engine == "CYCLES":
        cy = scene.cycles
        cy.device = "CPU"
        cy.seed = int(settings.seed) % (2 ** 31)
        cy.use_animated_seed = True
        cy.use_adaptive_sampling = False
        if mode == "id":
            cy.samples = 1
            cy.use_denoising = False
            cy.filter_width = 0.01
            cy.max_bounces = 0
        else:
            cy.samples = int(settings.samples)
            cy.use_denoising = bool(settings.denoise)
            if settings.denoise:
                cy.denoiser = "OPENIMAGEDENOISE"
                cy.denoising_quality = settings.denoise_quality
                cy.denoising_prefilter = "FAST"
                cy.denoising_input_passes = "RGB_ALBEDO_NORMAL"
            cy.max_bounces = int(settings.max_bounces)
            cy.diffuse_bounces = min(2, int(settings.max_bounces))
            cy.glossy_bounces = 1
            cy.transmission_bounces = 0
            cy.volume_bounces = 0
            cy.transparent_max_bounces = 1
            cy.caustics_reflective = False
            cy.caustics_refractive = False
            cy.sample_clamp_indirect = 10.0
    else:
        shading = scene.display.shading
        shading.light = "STUDIO"
        shading.color_type = "TEXTURE"
        scene.display.render_aa = "8"

    # geometry, grouped by material
    if mode == "id":
        pal = srgb_to_linear(id_palette(int(mesh.face_plane_id.max(initial=0))) / 255.0).astype(np.float32)
        id_mat = _id_material(bpy)
    mats = {}
    for m_index, m_name in enumerate(mesh.material_names):
        sel = np.nonzero(mesh.face_material == m_index)[0]
        if len(sel) == 0:
            continue
        tris = mesh.faces[sel]
        used, inverse = np.unique(tris.ravel(), return_inverse=True)
        verts = mesh.vertices[used]
        uv = mesh.uv[used]
        local = inverse.reshape(-1, 3)
        if mode == "id":
            material = id_mat
            colors = pal[mesh.face_plane_id[sel]]
        else:
            if m_name not in mats:
                mats[m_name] = _make_material(bpy, layout.materials[m_name])
            material = mats[m_name]
            colors = None
        _add_mesh_object(bpy, f"mesh_{m_name}", verts, local, uv, mesh.face_smooth[sel], material, colors)
    if mode != "id":
        for L in layout.lights:
            ld = bpy.data.lights.new(L.name, type="AREA" if L.kind == "AREA" else "POINT")
            ld.energy = float(L.power_w)
            ld.color = tuple(float(c) for c in L.color)
            if L.kind == "AREA":
                ld.size = float(L.size_m)
            else:
                ld.shadow_soft_size = float(L.size_m)
            lo = bpy.data.objects.new(L.name, ld)
            lo.location = tuple(float(x) for x in L.position)
            lo.visible_camera = False
            scene.collection.objects.link(lo)

    cam = _setup_camera(bpy, scene, K, width, height)
    blur = settings.motion_blur and mode != "id" and len(poses) > 1
    scene.render.use_motion_blur = bool(blur)
    scene.frame_start, scene.frame_end = 0, max(0, len(poses) - 1)
    if blur:
        scene.render.motion_blur_shutter = float(settings.shutter)
        cam.rotation_mode = "QUATERNION"
        prev_q = None
        for i, T in enumerate(poses):
            M = _blender_matrix(T)
            loc, q, _ = M.decompose()
            if prev_q is not None and prev_q.dot(q) < 0:
                q.negate()
            prev_q = q
            cam.location = loc
            cam.rotation_quaternion = q
            cam.keyframe_insert("location", frame=i)
            cam.keyframe_insert("rotation_quaternion", frame=i)
    for i, T in enumerate(poses):
        if blur:
            scene.frame_set(i)
        else:
            scene.frame_set(i)
            cam.matrix_world = _blender_matrix(T)
        scene.render.filepath = str(out_paths[i])
        with _quiet_stdout(quiet):
            bpy.ops.render.render(write_still=True)
        if not os.path.exists(out_paths[i]):
            raise RuntimeError(f"Blender wrote no image to {out_paths[i]}")
        if progress is not None:
            progress(i + 1, len(poses))


def decode_id_image(rgb: np.ndarray, candidate_ids: np.ndarray, max_id: int, tol: float = 12.0) -> np.ndarray:
    """Plane ids from an 'id' render (H, W, 3) uint8 RGB: the nearest palette colour among
    ``candidate_ids`` (plus 0); -1 where no palette colour is within ``tol`` (anti-aliased edges)."""
    pal = id_palette(max_id).astype(np.float64)
    cand = np.unique(np.concatenate([[0], np.asarray(candidate_ids, np.int64)]))
    d = np.linalg.norm(rgb.reshape(-1, 1, 3).astype(np.float64) - pal[cand][None], axis=-1)
    best = np.argmin(d, axis=1)
    out = cand[best]
    out[d[np.arange(len(best)), best] > tol] = -1
    return out.reshape(rgb.shape[:2])
