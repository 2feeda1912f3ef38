"""Blender data from the engine's records: plane mesh objects, materials, packed images, cameras.

Everything here runs on Blender's main thread and is fast: meshes, UVs and pixels are written with
``foreach_set`` from numpy arrays (no per-vertex Python loops). World: the engine's z-up metric
world; Blender cameras get ``matrix_world = c2w @ diag(1, -1, -1, 1)`` (OpenCV -> Blender axes).
"""

from __future__ import annotations

import json
from typing import Iterable

import bpy
import numpy as np
from mathutils import Matrix

#: OpenCV camera axes (x right, y down, z forward) -> Blender camera axes (x right, y up, looking along -z)
CV_TO_BLENDER_CAMERA = np.diag([1.0, -1.0, -1.0, 1.0])
#: viewport / untextured colours per plane label (linear RGBA)
LABEL_COLORS = {
    "floor": (0.45, 0.32, 0.22, 1.0),
    "ceiling": (0.85, 0.85, 0.8, 1.0),
    "wall": (0.6, 0.65, 0.7, 1.0),
    "horizontal": (0.35, 0.55, 0.35, 1.0),
    "other": (0.7, 0.5, 0.6, 1.0),
}
#: largest side of a camera background image made from a frame array, pixels
BACKGROUND_MAX_PX = 640
PLANE_ID_KEY = "plane_id"
OWNER_KEY = "planarrecon"  # marks data created here, so replacing a collection removes only ours


def result_collection_name(sequence_name: str) -> str:
    return f"PlanarRecon {sequence_name}"


def cameras_collection_name(sequence_name: str) -> str:
    return f"PlanarRecon {sequence_name} Cameras"


def plane_object_name(plane_id: int) -> str:
    return f"Plane.{int(plane_id):03d}"


# ----------------------------------------------------------------------------------------------
# collections


def remove_collection(collection: bpy.types.Collection) -> None:
    """Remove a collection with its objects and the meshes, cameras, materials and images they use
    that nothing else uses."""
    objects = list(collection.all_objects)
    data = [ob.data for ob in objects if ob.data is not None]
    materials = {slot.material for ob in objects for slot in ob.material_slots if slot.material is not None}
    images = set()
    for mat in materials:
        if mat.node_tree is not None:
            images.update(n.image for n in mat.node_tree.nodes if n.type == "TEX_IMAGE" and n.image is not None)
    for ob in objects:
        if ob.type == "CAMERA":
            images.update(bg.image for bg in ob.data.background_images if bg.image is not None)
    children = list(collection.children_recursive)
    bpy.data.batch_remove(objects)
    bpy.data.batch_remove([d for d in data if d.users == 0])
    bpy.data.batch_remove([m for m in materials if m.users == 0])
    bpy.data.batch_remove([i for i in images if i.users == 0 and i.get(OWNER_KEY)])
    bpy.data.batch_remove(children + [collection])


def replace_collection(scene: bpy.types.Scene, name: str) -> bpy.types.Collection:
    """A new, empty collection ``name`` linked to the scene; an existing one of that name is removed
    first (with its objects), so running twice never duplicates."""
    old = bpy.data.collections.get(name)
    if old is not None:
        remove_collection(old)
    collection = bpy.data.collections.new(name)
    collection[OWNER_KEY] = True
    scene.collection.children.link(collection)
    return collection


# ----------------------------------------------------------------------------------------------
# meshes, images, materials


def fill_mesh(mesh: bpy.types.Mesh, vertices: np.ndarray, faces: np.ndarray, uv: np.ndarray | None = None,
              uv_name: str = "UVMap") -> bpy.types.Mesh:
    """Replace ``mesh``'s geometry: vertices (V, 3) metres, triangles (F, 3) vertex indices,
    optional per-vertex uv (V, 2). Flat shaded; one UV layer."""
    V = np.ascontiguousarray(vertices, dtype=np.float32).reshape(-1, 3)
    F = np.ascontiguousarray(faces, dtype=np.int32).reshape(-1, 3)
    if F.size and (F.min() < 0 or F.max() >= len(V)):
        raise ValueError(f"face indices out of range 0..{len(V) - 1}")
    mesh.clear_geometry()
    mesh.vertices.add(len(V))
    mesh.vertices.foreach_set("co", V.ravel())
    mesh.loops.add(F.size)
    mesh.loops.foreach_set("vertex_index", F.ravel())
    mesh.polygons.add(len(F))
    mesh.polygons.foreach_set("loop_start", np.arange(0, F.size, 3, dtype=np.int32))
    if uv is not None:
        UV = np.ascontiguousarray(uv, dtype=np.float32).reshape(-1, 2)
        if len(UV) != len(V):
            raise ValueError(f"uv has {len(UV)} rows for {len(V)} vertices")
        layer = mesh.uv_layers.new(name=uv_name)
        layer.data.foreach_set("uv", UV[F.ravel()].ravel())
    mesh.update(calc_edges=True)
    return mesh


def mesh_from_arrays(name: str, vertices: np.ndarray, faces: np.ndarray,
                     uv: np.ndarray | None = None) -> bpy.types.Mesh:
    mesh = bpy.data.meshes.new(name)
    return fill_mesh(mesh, vertices, faces, uv)


def image_from_array(name: str, rgb: np.ndarray, pack: bool = True) -> bpy.types.Image:
    """A Blender image from an HxWx3 (or HxWx4) uint8 sRGB array (row 0 = top), packed into the .blend."""
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] not in (3, 4) or rgb.dtype != np.uint8:
        raise ValueError(f"image must be HxWx3 uint8, got {rgb.dtype} {rgb.shape}")
    h, w = rgb.shape[:2]
    image = bpy.data.images.new(name, width=w, height=h, alpha=False)
    rgba = np.ones((h, w, 4), dtype=np.float32)
    rgba[..., :3] = rgb[::-1, :, :3] * np.float32(1.0 / 255.0)  # Blender rows run bottom to top
    image.pixels.foreach_set(rgba.ravel())
    image[OWNER_KEY] = True
    if pack:
        image.pack()
    return image


def image_from_png(name: str, png: bytes, width: int, height: int) -> bpy.types.Image:
    """A Blender image packed from PNG bytes (already encoded, e.g. by the worker thread): no pixel
    copy or encoding on the main thread. The image decodes from the packed data when first used."""
    image = bpy.data.images.new(name, width=int(width), height=int(height), alpha=False)
    image.source = "FILE"
    image.filepath_raw = f"//{bpy.path.clean_name(name)}.png"
    image.pack(data=png, data_len=len(png))
    image[OWNER_KEY] = True
    return image


def _principled(node_tree):
    return next(n for n in node_tree.nodes if n.type == "BSDF_PRINCIPLED")


def new_node_material(name: str) -> bpy.types.Material:
    mat = bpy.data.materials.new(name)
    if bpy.app.version < (5, 0, 0) or mat.node_tree is None:
        mat.use_nodes = True  # deprecated in 5.0, where a new material already has its node tree
    return mat


def plane_material(name: str, image: bpy.types.Image | None, color=(0.7, 0.7, 0.7, 1.0)) -> bpy.types.Material:
    """Principled BSDF material; with an image, an Image Texture drives Base Color."""
    mat = new_node_material(name)
    mat.diffuse_color = color
    mat[OWNER_KEY] = True
    nt = mat.node_tree
    bsdf = _principled(nt)
    bsdf.inputs["Roughness"].default_value = 0.9
    if image is None:
        bsdf.inputs["Base Color"].default_value = color
    else:
        tex = nt.nodes.new("ShaderNodeTexImage")
        tex.image = image
        tex.interpolation = "Linear"
        tex.extension = "EXTEND"
        tex.location = (bsdf.location.x - 320, bsdf.location.y)
        nt.links.new(tex.outputs["Color"], bsdf.inputs["Base Color"])
    return mat


def material_image(mat: bpy.types.Material | None) -> bpy.types.Image | None:
    if mat is None or mat.node_tree is None:
        return None
    return next((n.image for n in mat.node_tree.nodes if n.type == "TEX_IMAGE"), None)


# ----------------------------------------------------------------------------------------------
# plane objects


def set_plane_properties(ob: bpy.types.Object, plane, plane_mesh=None) -> None:
    """Custom properties as in planes.json: plane_id, normal, offset, area (m2), label, ..."""
    normal = np.asarray(plane.normal, dtype=np.float64).reshape(3)
    ob[PLANE_ID_KEY] = int(plane.id)
    ob["normal"] = [float(x) for x in normal]
    ob["offset"] = float(plane.offset)
    ob["area"] = float(plane_mesh.area) if plane_mesh is not None else 0.0
    ob["label"] = str(getattr(plane, "label", "other"))
    ob["support"] = float(getattr(plane, "support", 0.0))
    centroid = getattr(plane, "centroid", None)
    if centroid is not None:
        ob["centroid"] = [float(x) for x in np.asarray(centroid, dtype=np.float64).reshape(3)]
    ob["fragments_seen"] = [int(x) for x in getattr(plane, "fragments_seen", [])]


class PlaneObjects:
    """The plane objects of one result collection, keyed by plane id; creates, updates and removes them."""

    def __init__(self, collection: bpy.types.Collection):
        self.collection_name = collection.name
        self._names: dict[int, str] = {}
        for ob in collection.objects:
            if PLANE_ID_KEY in ob:
                self._names[int(ob[PLANE_ID_KEY])] = ob.name

    @property
    def collection(self) -> bpy.types.Collection:
        return bpy.data.collections[self.collection_name]

    def object(self, plane_id: int) -> bpy.types.Object | None:
        name = self._names.get(int(plane_id))
        return None if name is None else bpy.data.objects.get(name)

    @property
    def plane_ids(self) -> list[int]:
        return sorted(i for i in self._names if self.object(i) is not None)

    def upsert(self, plane, plane_mesh, png: bytes | None = None) -> bpy.types.Object:
        """Create or update the object of ``plane`` from ``plane_mesh`` (vertices, faces, uv, image).

        ``png``: the mesh's image already encoded as PNG (faster than packing the array)."""
        pid = int(plane.id)
        name = plane_object_name(pid)
        label = str(getattr(plane, "label", "other"))
        color = LABEL_COLORS.get(label, LABEL_COLORS["other"])
        uv = plane_mesh.uv if plane_mesh.uv is not None else None
        image = None
        if plane_mesh.image is not None and uv is not None:
            if png is not None:
                h, w = plane_mesh.image.shape[:2]
                image = image_from_png(name, png, w, h)
            else:
                image = image_from_array(name, plane_mesh.image)
        ob = self.object(pid)
        if ob is None:
            mesh = mesh_from_arrays(name, plane_mesh.vertices, plane_mesh.faces, uv)
            ob = bpy.data.objects.new(name, mesh)
            self.collection.objects.link(ob)
            self._names[pid] = ob.name
        else:
            fill_mesh(ob.data, plane_mesh.vertices, plane_mesh.faces, uv)
            self._drop_materials(ob)
        mat = plane_material(name, image, color)
        ob.data.materials.append(mat)
        ob.color = color
        set_plane_properties(ob, plane, plane_mesh)
        return ob

    def _drop_materials(self, ob: bpy.types.Object) -> None:
        mats = [m for m in ob.data.materials if m is not None]
        ob.data.materials.clear()
        images = [material_image(m) for m in mats]
        bpy.data.batch_remove([m for m in mats if m.users == 0 and m.get(OWNER_KEY)])
        bpy.data.batch_remove([i for i in images if i is not None and i.users == 0 and i.get(OWNER_KEY)])

    def remove(self, plane_id: int) -> None:
        ob = self.object(plane_id)
        self._names.pop(int(plane_id), None)
        if ob is None:
            return
        mesh = ob.data
        self._drop_materials(ob)
        bpy.data.objects.remove(ob)
        if mesh.users == 0:
            bpy.data.meshes.remove(mesh)

    def keep_only(self, plane_ids: Iterable[int]) -> None:
        keep = {int(i) for i in plane_ids}
        for pid in [i for i in self._names if i not in keep]:
            self.remove(pid)


def tag_result(collection: bpy.types.Collection, *, sequence_name: str, sequence_path: str, result=None,
               config=None, cancelled: bool = False) -> None:
    """Record the run on the collection: world_from_input (16 floats, row-major), keyframes, timings."""
    collection["sequence_name"] = sequence_name
    collection["sequence_path"] = sequence_path
    collection["cancelled"] = bool(cancelled)
    collection["planes"] = sum(1 for ob in collection.objects if PLANE_ID_KEY in ob)
    if result is not None:
        wfi = getattr(result, "world_from_input", None)
        if wfi is not None:
            collection["world_from_input"] = [float(x) for x in np.asarray(wfi, dtype=np.float64).ravel()]
        keys = getattr(result, "keyframe_indices", None)
        if keys is not None:
            collection["keyframes"] = len(keys)
        timings = getattr(result, "timings", None)
        if timings is not None:
            collection["timings_json"] = json.dumps(timings, default=float)
    if config is not None and hasattr(config, "to_dict"):
        collection["config_json"] = json.dumps(config.to_dict(), default=str)


# ----------------------------------------------------------------------------------------------
# cameras


def blender_camera_matrix(c2w_cv: np.ndarray) -> Matrix:
    """matrix_world of a Blender camera for an OpenCV camera-to-world pose."""
    return Matrix((np.asarray(c2w_cv, dtype=np.float64) @ CV_TO_BLENDER_CAMERA).tolist())


def set_camera_intrinsics(cam: bpy.types.Camera, K: np.ndarray, width: int, height: int) -> None:
    """Lens, sensor and shift from the pinhole K (pixels) of a width x height image.

    Sensor fit AUTO with a 36 mm sensor along the larger image side; the principal point offset
    becomes shift_x/shift_y (fractions of the larger side). fx and fy are assumed (nearly) equal.
    """
    K = np.asarray(K, dtype=np.float64)
    side = float(max(width, height))
    f_px = K[0, 0] if width >= height else K[1, 1]
    cam.sensor_fit = "AUTO"
    cam.sensor_width = 36.0
    cam.lens = float(f_px * cam.sensor_width / side)
    cam.shift_x = float((width / 2.0 - K[0, 2]) / side)
    cam.shift_y = float((K[1, 2] - height / 2.0) / side)


def background_image_from_array(name: str, rgb: np.ndarray) -> bpy.types.Image:
    step = max(1, int(np.ceil(max(rgb.shape[:2]) / BACKGROUND_MAX_PX)))
    return image_from_array(name, np.ascontiguousarray(rgb[::step, ::step]), pack=True)


def camera_object(name: str, c2w_cv: np.ndarray, K: np.ndarray, width: int, height: int,
                  image: bpy.types.Image | None = None) -> bpy.types.Object:
    cam = bpy.data.cameras.new(name)
    set_camera_intrinsics(cam, K, width, height)
    cam.clip_start = 0.02
    cam.clip_end = 100.0
    cam.display_size = 0.15
    if image is not None:
        cam.show_background_images = True
        bg = cam.background_images.new()
        bg.image = image
        bg.frame_method = "STRETCH"
        bg.alpha = 0.7
    ob = bpy.data.objects.new(name, cam)
    ob.matrix_world = blender_camera_matrix(c2w_cv)
    ob["fx"], ob["fy"], ob["cx"], ob["cy"] = (float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))
    return ob


def create_keyframe_cameras(scene: bpy.types.Scene, sequence, keyframe_indices: list[int],
                            with_images: bool = True) -> bpy.types.Collection:
    """One camera per keyframe, its color image as background, in "PlanarRecon <name> Cameras".

    Images come from the reader's ``color_paths`` when it has them (loaded lazily from disk),
    else from the frame arrays (downscaled to BACKGROUND_MAX_PX and packed)."""
    collection = replace_collection(scene, cameras_collection_name(sequence.name))
    width, height = sequence.color_size
    color_paths = getattr(sequence, "color_paths", None)
    K_color = getattr(sequence, "K_color", None)
    poses = sequence.poses
    for n, i in enumerate(keyframe_indices):
        frame = None
        K = K_color
        if K is None or (with_images and color_paths is None):
            frame = sequence.frame(int(i))
            K = frame.K_color
        name = f"Cam.{n:03d}"
        image = None
        if with_images:
            if color_paths is not None:
                image = bpy.data.images.load(str(color_paths[int(i)]), check_existing=True)
                image[OWNER_KEY] = True
            else:
                image = background_image_from_array(name, frame.color)
        ob = camera_object(name, poses[int(i)], K, width, height, image)
        ob["frame_index"] = int(i)
        frame_names = getattr(sequence, "frame_names", None)
        ob["frame_name"] = str(frame_names[int(i)]) if frame_names is not None else str(i)
        collection.objects.link(ob)
        if scene.camera is None:
            scene.camera = ob
    scene.render.resolution_x, scene.render.resolution_y = int(width), int(height)
    scene.render.resolution_percentage = 100
    return collection
