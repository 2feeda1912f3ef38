"""Render the README picture: the bundled sample's planes in Blender, made by the add-on itself.

    .venv/bin/python docs/render_picture.py [--out docs/room0_blender.png] [--keyframe-out PNG]

Through the bpy module, the way a user would use the add-on: build the extension zip, install it into a
temporary extensions repository, enable it with addon_utils, import samples/room0 with
``bpy.ops.planarrecon.import_sequence``, reconstruct with ``bpy.ops.planarrecon.reconstruct``
(synchronous in background mode), hide the ceiling and the near walls (by the planes' custom
property ``label`` and their normals) so the room is seen from above like a dollhouse, add an
overview camera looking down diagonally at the remaining planes, framed to fit them, and render with
Workbench (texture colours; flat light by default, so the baked textures show as they are) or
Cycles (a sun, few samples). Default size 960x540.

``--keyframe-out`` also writes a second picture: the input photo of a keyframe beside the planes
rendered from that keyframe's camera. ``--blend`` saves the reconstructed scene (before the render
set-up); ``--from-blend`` renders such a file again without reconstructing.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import io
import math
import os
import shutil
import sys
import tempfile
import zipfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
REPO_MODULE = "planarrecon_docs"
ADDON_MODULE = f"bl_ext.{REPO_MODULE}.planarrecon_blender"


def parse_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must be WxH, got {text!r}") from None
    if w < 16 or h < 16:
        raise argparse.ArgumentTypeError(f"size too small: {text!r}")
    return w, h


def parse_color(text: str) -> tuple[float, float, float]:
    try:
        rgb = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"colour must be R,G,B, got {text!r}") from None
    if len(rgb) != 3 or not all(0.0 <= v <= 1.0 for v in rgb):
        raise argparse.ArgumentTypeError(f"colour must be three numbers in 0..1, got {text!r}")
    return rgb


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sequence", type=Path, default=ROOT / "samples" / "room0", help="posed sequence (samples/room0)")
    p.add_argument("--out", type=Path, default=ROOT / "docs" / "room0_blender.png", help="overview PNG")
    p.add_argument("--keyframe-out", type=Path, default=None,
                   help="also write a keyframe's photo beside the planes rendered from its camera")
    p.add_argument("--keyframe", type=int, default=None, help="keyframe camera number (default: the middle one)")
    p.add_argument("--blend", type=Path, default=None, help="also save the reconstructed scene as this .blend")
    p.add_argument("--from-blend", type=Path, default=None,
                   help="render a scene saved with --blend instead of installing the add-on and reconstructing")
    p.add_argument("--size", type=parse_size, default=(960, 540), help="overview size WxH in pixels (960x540)")
    p.add_argument("--render-engine", choices=("workbench", "cycles"), default="workbench")
    p.add_argument("--light", choices=("flat", "studio"), default="flat",
                   help="Workbench lighting: studio (shaded) or flat (the baked texture colours as they are)")
    p.add_argument("--background", type=parse_color, default=(0.05, 0.06, 0.08),
                   help="world colour, linear R,G,B in 0..1 (0.05,0.06,0.08: dark slate)")
    p.add_argument("--samples", type=int, default=16, help="Cycles samples (16)")
    p.add_argument("--geometry", choices=("AUTO", "DEPTH", "MVS", "NEURAL"), default="AUTO")
    p.add_argument("--elevation", type=float, default=55.0, help="overview camera elevation, degrees (55)")
    p.add_argument("--azimuth", type=float, default=None,
                   help="overview camera azimuth, degrees counter-clockwise from +x (default: the side the "
                        "walls face, weighted by their area)")
    p.add_argument("--lens", type=float, default=35.0, help="overview camera focal length, mm (35)")
    return p.parse_args(argv)


# ----------------------------------------------------------------------------------------------
# the add-on, installed as a user would (zip -> extensions repository -> enable)


def load_build_addon():
    spec = importlib.util.spec_from_file_location("build_addon", ROOT / "build_addon.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@contextlib.contextmanager
def installed_extension():
    """Build the zip, unpack it into a temporary user extensions repository and enable it; yields the
    enabled module. Disables it and removes the repository afterwards."""
    import addon_utils
    import bpy

    tmp = Path(tempfile.mkdtemp(prefix="planarrecon_docs_"))
    repo = None
    try:
        zip_path = load_build_addon().build_zip(ROOT, tmp / "dist")
        repo_dir = tmp / "repo"
        with zipfile.ZipFile(zip_path) as zf:
            zf.extractall(repo_dir / "planarrecon_blender")
        repo = bpy.context.preferences.extensions.repos.new(
            name="PlanarRecon docs", module=REPO_MODULE, custom_directory=str(repo_dir), source="USER")
        module = addon_utils.enable(ADDON_MODULE, default_set=True, handle_error=None)
        if module is None:
            raise RuntimeError(f"could not enable {ADDON_MODULE}")
        print(f"enabled {module.__name__} from {zip_path.name}", flush=True)
        yield module
    finally:
        with contextlib.redirect_stdout(io.StringIO()):
            if addon_utils.check(ADDON_MODULE)[1]:
                addon_utils.disable(ADDON_MODULE, default_set=True)
            if repo is not None:
                bpy.context.preferences.extensions.repos.remove(repo)
        shutil.rmtree(tmp, ignore_errors=True)


# ----------------------------------------------------------------------------------------------
# scene set-up


def plane_objects(collection) -> list:
    return sorted((ob for ob in collection.objects if "plane_id" in ob), key=lambda ob: int(ob["plane_id"]))


def world_vertices(objects) -> np.ndarray:
    """(N, 3) world coordinates (metres) of all vertices of ``objects``."""
    chunks = []
    for ob in objects:
        mesh = ob.data
        co = np.empty(len(mesh.vertices) * 3, np.float64)
        mesh.vertices.foreach_get("co", co)
        M = np.array(ob.matrix_world, dtype=np.float64)
        chunks.append(co.reshape(-1, 3) @ M[:3, :3].T + M[:3, 3])
    return np.concatenate(chunks) if chunks else np.zeros((0, 3))


def look_at_matrix(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """4x4 matrix_world of a Blender camera at ``eye`` looking at ``target`` (z up, no roll)."""
    back = eye - target
    back /= np.linalg.norm(back)
    right = np.cross(np.array([0.0, 0.0, 1.0]), back)
    right /= np.linalg.norm(right)
    up = np.cross(back, right)
    M = np.eye(4)
    M[:3, 0], M[:3, 1], M[:3, 2], M[:3, 3] = right, up, back, eye
    return M


def view_extent(points: np.ndarray, eye: np.ndarray, rotation: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(min, max) of the points' image-plane tangents (x / depth, y / depth) seen from ``eye``.

    ``rotation``: 3x3 camera-to-world rotation of a Blender camera (columns right, up, back)."""
    local = (points - eye) @ rotation
    depth = -local[:, 2]
    tangents = local[:, :2] / depth[:, None]
    return tangents.min(axis=0), tangents.max(axis=0)


def frame_points(points: np.ndarray, direction: np.ndarray, tan_half_x: float, tan_half_y: float,
                 margin: float = 1.06) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Place a camera looking along -``direction`` so that ``points`` (N, 3 metres) fill the view.

    The camera looks at the points' bounding-box centre; its distance is bisected until the points'
    extent (centred with the lens shift) fills the field of view (half-angle tangents tan_half_x,
    tan_half_y) up to ``margin``. Returns (eye, 3x3 rotation, centre of the extent in tangents, which
    the caller turns into a lens shift)."""
    center = (points.min(axis=0) + points.max(axis=0)) / 2.0
    rotation = look_at_matrix(center + direction, center)[:3, :3]
    local = (points - center) @ rotation
    radius = float(np.linalg.norm(points - center, axis=1).max())

    def fill(distance: float) -> tuple[float, np.ndarray]:
        lo, hi = view_extent(points, center + distance * direction, rotation)
        half = (hi - lo) / 2.0
        return float(max(half[0] / tan_half_x, half[1] / tan_half_y)), (lo + hi) / 2.0

    near = float(local[:, 2].max()) + 0.3  # every point at least 0.3 m in front of the camera
    far = near + 4.0 * radius / min(tan_half_x, tan_half_y)
    if fill(near)[0] <= 1.0 / margin:
        far = near
    for _ in range(40):
        mid = (near + far) / 2.0
        near, far = (near, mid) if fill(mid)[0] <= 1.0 / margin else (mid, far)
    distance = far
    return center + distance * direction, rotation, fill(distance)[1]


def default_azimuth_deg(objects, cameras, center: np.ndarray) -> float:
    """Azimuth (degrees from +x, counter-clockwise seen from above) to look into the room from: the side
    the walls face, their inward normals summed weighted by area (walls facing each other cancel), else
    the side of the keyframe cameras, else 225."""
    walls = [ob for ob in objects if ob.get("label") == "wall"]
    facing = sum((float(ob["area"]) * np.array(ob["normal"], np.float64)[:2] for ob in walls), np.zeros(2))
    if np.linalg.norm(facing) < 1e-6 and cameras:
        cam_pos = np.array([np.array(c.matrix_world.translation) for c in cameras])
        facing = (cam_pos.mean(axis=0) - center)[:2]
    if np.linalg.norm(facing) < 1e-6:
        return 225.0
    return math.degrees(math.atan2(facing[1], facing[0]))


def view_direction(azimuth_deg: float, elevation_deg: float) -> np.ndarray:
    """Unit vector from the scene towards the camera (z up)."""
    az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
    return np.array([math.cos(az) * math.cos(el), math.sin(az) * math.cos(el), math.sin(el)])


def walls_facing_away(objects, direction: np.ndarray) -> list:
    """Wall planes whose inward normal points away from a camera in ``direction``: the near walls, seen
    from outside, which a dollhouse view leaves out."""
    return [ob for ob in objects if ob.get("label") == "wall"
            and float(np.dot(np.array(ob["normal"], np.float64)[:2], direction[:2])) < 0.0]


def add_overview_camera(scene, objects, direction: np.ndarray, lens_mm: float, width: int, height: int):
    """A perspective camera looking along -``direction`` at ``objects``, framed to fit their vertices."""
    import bpy
    from mathutils import Matrix

    verts = world_vertices(objects)
    cam = bpy.data.cameras.new("Overview")
    cam.lens = lens_mm
    cam.sensor_fit = "AUTO"
    cam.sensor_width = 36.0
    cam.clip_start = 0.05
    cam.clip_end = 200.0
    tan_half_long = cam.sensor_width / 2.0 / lens_mm
    aspect = width / height
    tan_x, tan_y = (tan_half_long, tan_half_long / aspect) if aspect >= 1 else (tan_half_long * aspect, tan_half_long)
    eye, rotation, offset = frame_points(verts, direction, tan_x, tan_y)
    # the lens shift is in units of the sensor's larger side, which spans 2 tan_half_long in tangents
    cam.shift_x, cam.shift_y = (float(v) for v in offset / (2.0 * tan_half_long))
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = rotation, eye
    ob = bpy.data.objects.new("Overview", cam)
    ob.matrix_world = Matrix(M.tolist())
    scene.collection.objects.link(ob)
    lo, hi = verts.min(axis=0), verts.max(axis=0)
    print(f"overview camera {np.linalg.norm(eye - (lo + hi) / 2):.1f} m from the centre of the planes' "
          f"{hi[0] - lo[0]:.1f} x {hi[1] - lo[1]:.1f} x {hi[2] - lo[2]:.1f} m box", flush=True)
    return ob


def setup_render(scene, engine: str, samples: int, width: int, height: int, light: str = "flat",
                 background: tuple[float, float, float] = (0.05, 0.06, 0.08)):
    """Render settings: PNG, Standard view transform; Workbench (texture colours, ``light``) or Cycles
    (a sun, ``samples``, denoised); ``background``: the world colour, linear RGB. Returns the sun
    object (Cycles) or None."""
    import bpy

    scene.render.resolution_x, scene.render.resolution_y = width, height
    scene.render.resolution_percentage = 100
    scene.render.image_settings.file_format = "PNG"
    scene.render.image_settings.color_mode = "RGB"
    scene.render.image_settings.compression = 90
    scene.view_settings.view_transform = "Standard"
    scene.render.film_transparent = False
    world = scene.world or bpy.data.worlds.new("World")
    scene.world = world
    if engine == "workbench":
        scene.render.engine = "BLENDER_WORKBENCH"
        shading = scene.display.shading
        shading.light = light.upper()
        shading.color_type = "TEXTURE"
        shading.show_backface_culling = False
        shading.show_cavity = True
        shading.cavity_type = "WORLD"
        shading.show_shadows = False
        world.color = background
        scene.render.dither_intensity = 0.0
        scene.display.render_aa = "16"
        return None
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = samples
    scene.cycles.use_denoising = True
    world.color = background
    if world.node_tree is not None:
        bg = next((n for n in world.node_tree.nodes if n.type == "BACKGROUND"), None)
        if bg is not None:
            bg.inputs["Color"].default_value = (*background, 1.0)
            bg.inputs["Strength"].default_value = 0.6
    sun = bpy.data.lights.new("Sun", "SUN")
    sun.energy = 3.0
    sun.angle = math.radians(10)
    sun_ob = bpy.data.objects.new("Sun", sun)
    scene.collection.objects.link(sun_ob)
    return sun_ob


def render_to(scene, camera, path: Path, width: int, height: int) -> Path:
    """Render ``camera`` at width x height into ``path`` (written to a temporary name, then renamed)."""
    import bpy

    scene.camera = camera
    scene.render.resolution_x, scene.render.resolution_y = width, height
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.partial.png")
    scene.render.filepath = str(tmp)
    bpy.ops.render.render(write_still=True)
    os.replace(tmp, path)
    return path


def side_by_side(photo_path: Path, render_path: Path, out: Path) -> None:
    """Photo | render, each at the photo's size, a white gap between; PNG written atomically."""
    import cv2

    photo = cv2.imread(str(photo_path), cv2.IMREAD_COLOR)
    render = cv2.imread(str(render_path), cv2.IMREAD_COLOR)
    if photo is None or render is None:
        raise RuntimeError(f"cannot read {photo_path if photo is None else render_path}")
    render = cv2.resize(render, (photo.shape[1], photo.shape[0]), interpolation=cv2.INTER_AREA)
    gap = np.full((photo.shape[0], 8, 3), 255, np.uint8)
    ok, data = cv2.imencode(".png", np.hstack([photo, gap, render]))
    if not ok:
        raise RuntimeError("PNG encoding failed")
    tmp = out.with_name(f".{out.stem}.partial.png")
    tmp.write_bytes(data.tobytes())
    os.replace(tmp, out)


def keyframe_photo(camera, sequence: Path) -> Path:
    """The input photo shown as the keyframe camera's background (as imported), else color/<frame>.jpg|png."""
    import bpy

    for bg in camera.data.background_images:
        if bg.image is not None and bg.image.filepath:
            path = Path(bpy.path.abspath(bg.image.filepath))
            if path.is_file():
                return path
    for suffix in (".jpg", ".png"):
        path = sequence / "color" / f"{camera['frame_name']}{suffix}"
        if path.is_file():
            return path
    raise RuntimeError(f"no photo found for keyframe camera {camera.name}")


def reconstruct_sample(sequence: Path, geometry: str):
    """Import ``sequence`` with the add-on's operator and reconstruct it; (scene, plane objects, cameras)."""
    import bpy

    bpy.ops.wm.read_homefile(use_empty=True, use_factory_startup=True)
    scene = bpy.context.scene
    result = bpy.ops.planarrecon.import_sequence(directory=str(sequence), create_cameras=True)
    if result != {"FINISHED"}:
        raise RuntimeError(f"import failed: {result}")
    settings = scene.planarrecon
    print(f"imported {settings.sequence_name}: {settings.frame_count} frames, depth: {settings.has_depth}",
          flush=True)
    result = bpy.ops.planarrecon.reconstruct(geometry=geometry, device="CPU")
    if result != {"FINISHED"}:
        raise RuntimeError(f"reconstruct failed: {result}")
    return scene_result(scene)


def scene_result(scene):
    """(scene, plane objects, keyframe cameras) of the reconstruction in ``scene``."""
    import bpy

    collections = [c for c in bpy.data.collections if c.name.startswith("PlanarRecon ") and "planes" in c]
    if not collections:
        raise RuntimeError("no PlanarRecon result collection in the scene")
    collection = collections[0]
    obs = plane_objects(collection)
    cams_coll = bpy.data.collections.get(f"{collection.name} Cameras")
    cameras = sorted(cams_coll.objects, key=lambda o: int(o["frame_index"])) if cams_coll is not None else []
    return scene, obs, cameras


def render_pictures(scene, obs, cameras, args) -> None:
    """Dollhouse overview into args.out; optionally the keyframe comparison into args.keyframe_out."""
    labels: dict[str, int] = {}
    for ob in obs:
        labels[ob["label"]] = labels.get(ob["label"], 0) + 1
    print(f"{len(obs)} plane objects: " + ", ".join(f"{k} {v}" for k, v in sorted(labels.items())), flush=True)
    # dollhouse: no ceiling, and no near walls (those whose inside faces away from the overview camera)
    azimuth = args.azimuth
    if azimuth is None:
        verts = world_vertices(obs)
        azimuth = default_azimuth_deg(obs, cameras, (verts.min(axis=0) + verts.max(axis=0)) / 2.0)
    direction = view_direction(azimuth, args.elevation)
    hidden = [ob for ob in obs if ob["label"] == "ceiling"] + walls_facing_away(obs, direction)
    for ob in hidden:
        ob.hide_render = True
        ob.hide_set(True)
    visible = [ob for ob in obs if ob not in hidden]
    if not visible:
        raise RuntimeError("no planes to show")
    print(f"overview from azimuth {azimuth:.0f} deg, elevation {args.elevation:.0f} deg; hidden: "
          + ", ".join(f"{ob.name} ({ob['label']})" for ob in hidden), flush=True)
    width, height = args.size
    sun = setup_render(scene, args.render_engine, args.samples, width, height, args.light, args.background)
    overview = add_overview_camera(scene, visible, direction, args.lens, width, height)
    if sun is not None:  # Cycles: light from over the camera's shoulder
        from mathutils import Matrix

        toward_sun = view_direction(azimuth + 30.0, min(args.elevation + 15.0, 85.0))
        sun.matrix_world = Matrix(look_at_matrix(toward_sun, np.zeros(3)).tolist())
    render_to(scene, overview, args.out, width, height)
    print(f"wrote {args.out} ({args.out.stat().st_size / 1024:.0f} KiB)", flush=True)
    if args.keyframe_out is not None:
        import cv2

        for ob in hidden:  # seen from inside the room, every plane belongs in the picture
            ob.hide_render = False
        if not cameras:
            raise RuntimeError("no keyframe cameras (import with create_cameras=True)")
        k = len(cameras) // 2 if args.keyframe is None else args.keyframe
        if not 0 <= k < len(cameras):
            raise SystemExit(f"--keyframe must be in 0..{len(cameras) - 1}")
        cam = cameras[k]
        photo = keyframe_photo(cam, args.sequence.resolve())
        h, w = cv2.imread(str(photo), cv2.IMREAD_COLOR).shape[:2]
        with tempfile.TemporaryDirectory(prefix="planarrecon_docs_") as tmp:
            view = render_to(scene, cam, Path(tmp) / "keyframe_view.png", w, h)
            side_by_side(photo, view, args.keyframe_out)
        print(f"wrote {args.keyframe_out} (keyframe camera {cam.name}, frame {cam['frame_name']})", flush=True)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    import bpy

    if args.from_blend is not None:  # re-render a scene saved with --blend (no add-on, no reconstruction)
        bpy.ops.wm.open_mainfile(filepath=str(args.from_blend.resolve()))
        render_pictures(*scene_result(bpy.context.scene), args)
        return 0
    with installed_extension():
        scene, obs, cameras = reconstruct_sample(args.sequence.resolve(), args.geometry)
        if args.blend is not None:
            bpy.ops.wm.save_as_mainfile(filepath=str(args.blend.resolve()), copy=True, compress=True)
            print(f"wrote {args.blend}", flush=True)
        render_pictures(scene, obs, cameras, args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
