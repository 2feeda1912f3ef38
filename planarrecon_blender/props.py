"""Scene settings (``context.scene.planarrecon``) and run state (``context.window_manager.planarrecon_run``).

The defaults come from the engine's ``ReconConfig`` (a plain dataclass module, cheap to import),
so Blender and the command line start from the same numbers.
"""

from __future__ import annotations

import bpy
from bpy.props import BoolProperty, EnumProperty, FloatProperty, IntProperty, PointerProperty, StringProperty

from .core.config import MeshConfig, ReconConfig
from .core.io.metric_scale import DEFAULT_CAMERA_HEIGHT_M as _CAMERA_HEIGHT_M

_RECON = ReconConfig()
_MESH = MeshConfig()

GEOMETRY_ITEMS = (
    ("AUTO", "Auto", "Depth fusion when the sequence has depth, else the best RGB-only backend"),
    ("DEPTH", "Depth", "TSDF fusion of the sensor depth frames"),
    ("MVS", "Multi-View Stereo", "Plane-sweep stereo depth from the RGB keyframes, then TSDF fusion"),
    ("NEURAL", "Neural", "The PlanarRecon network (needs PyTorch)"),
)
KEYFRAME_MODE_ITEMS = (
    ("AUTO", "Auto", "Every photo of a set of still photos (COLMAP, transforms.json), the motion rule for videos"),
    ("MOTION", "Motion", "A keyframe after the camera moved the keyframe distance or turned the keyframe angle"),
    ("ALL", "All Frames", "Every frame is a keyframe"),
    ("PHOTOS", "Photo Set", "Every frame is a keyframe, taken as a set of still photos: RGB-only stereo picks "
     "its partners from the whole set"),
)
DEVICE_ITEMS = (
    ("CPU", "CPU", "Run the engine on the CPU"),
    ("CUDA", "CUDA", "Run the engine on an NVIDIA GPU (needs a CUDA build of PyTorch)"),
)


class PlanarReconSettings(bpy.types.PropertyGroup):
    """Settings of one scene: the imported sequence and the reconstruction parameters."""

    sequence_path: StringProperty(
        name="Sequence", subtype="DIR_PATH",
        description="Posed image sequence: a folder (ScanNet layout, transforms.json, COLMAP, ...) or a capture file")
    sequence_name: StringProperty(name="Name", description="Name of the imported sequence")
    frame_count: IntProperty(name="Frames", min=0, description="Valid frames of the imported sequence")
    skipped_frames: IntProperty(name="Skipped", min=0, description="Frames skipped because their pose was invalid")
    has_depth: BoolProperty(name="Has Depth", description="The imported sequence has depth frames")
    geometry: EnumProperty(name="Geometry", items=GEOMETRY_ITEMS, default="AUTO",
                           description="How the fragment geometry is reconstructed")
    device: EnumProperty(name="Device", items=DEVICE_ITEMS, default="CPU")
    keyframe_mode: EnumProperty(name="Keyframes", items=KEYFRAME_MODE_ITEMS, default=_RECON.keyframe_mode.upper(),
                                description="Which frames become keyframes")
    keyframe_translation_m: FloatProperty(
        name="Keyframe Distance", subtype="DISTANCE", unit="LENGTH", min=0.0, soft_max=1.0,
        default=_RECON.keyframe_translation_m,
        description="A frame becomes a keyframe after the camera moved this far from the last keyframe (metres)")
    keyframe_rotation_deg: FloatProperty(
        name="Keyframe Angle", min=0.0, max=180.0, default=_RECON.keyframe_rotation_deg,
        description="... or turned this much (degrees)")
    voxel_size_m: FloatProperty(
        name="Voxel Size", subtype="DISTANCE", unit="LENGTH", min=0.005, soft_max=0.2, precision=3,
        default=_RECON.voxel_size_m, description="Finest voxel size of the fragment volumes (metres)")
    texel_size_m: FloatProperty(
        name="Texel Size", subtype="DISTANCE", unit="LENGTH", min=0.001, soft_max=0.1, precision=3,
        default=_MESH.texel_size_m, description="Texture density: metres per texel of the baked plane images")
    max_texture_px: IntProperty(
        name="Max Texture Size", min=16, max=8192, default=_MESH.max_texture_px,
        description="Largest side of one plane's texture (pixels)")
    lowpoly_tolerance_m: FloatProperty(
        name="Low-Poly Tolerance", subtype="DISTANCE", unit="LENGTH", min=0.0, soft_max=0.2, precision=3,
        default=_MESH.lowpoly_tolerance_m, description="How far a simplified plane outline may deviate (metres)")
    fill_hidden: BoolProperty(
        name="Fill Hidden Areas", default=True,
        description="Close the parts of planes hidden behind other planes (the floor under a bed, the wall "
                    "behind a wardrobe or under a desk); openings the cameras saw through stay open")
    far_walls: BoolProperty(
        name="Walls Beyond Depth Range", default=True,
        description="Find the walls past the depth sensor's range (a far wall of a large room), or those the "
                    "RGB-only stereo leaves empty, by their top edge in the colour images")
    create_cameras: BoolProperty(
        name="Create Cameras", default=True,
        description="On import, add one camera per keyframe with its image as background")
    capture_scale: FloatProperty(
        name="Capture Scale", min=0.0, soft_max=10.0, precision=4, default=0.0,
        description="Metres per unit of a capture without metric scale (COLMAP, transforms.json made from "
                    "COLMAP). 0: from its depth maps, else estimated from the camera height")
    camera_height_m: FloatProperty(
        name="Camera Height", subtype="DISTANCE", unit="LENGTH", min=0.2, soft_max=3.0, precision=2,
        default=_CAMERA_HEIGHT_M,
        description="How high the camera was held above the floor: the scale estimate of captures without "
                    "metric scale assumes this (metres)")


class PlanarReconRunState(bpy.types.PropertyGroup):
    """Progress of the running reconstruction, shown in the panel (not saved with undo steps)."""

    running: BoolProperty(name="Running", options={"SKIP_SAVE"})
    progress: FloatProperty(name="Progress", min=0.0, max=1.0, subtype="FACTOR", options={"SKIP_SAVE"})
    status: StringProperty(name="Status", options={"SKIP_SAVE"})


def recon_config_from_settings(settings, geometry: str | None = None, device: str | None = None):
    """The engine's ReconConfig for these scene settings; geometry/device ('AUTO', 'CPU', ...) override them."""
    import dataclasses

    mesh = dataclasses.replace(_MESH, lowpoly_tolerance_m=float(settings.lowpoly_tolerance_m),
                               texel_size_m=float(settings.texel_size_m),
                               max_texture_px=int(settings.max_texture_px),
                               fill_hidden_m=_MESH.fill_hidden_m if getattr(settings, "fill_hidden", True) else 0.0)
    return dataclasses.replace(
        ReconConfig(),
        geometry=(geometry or settings.geometry).lower(),
        device=(device or settings.device).lower(),
        keyframe_mode=str(getattr(settings, "keyframe_mode", "AUTO")).lower(),
        keyframe_translation_m=float(settings.keyframe_translation_m),
        keyframe_rotation_deg=float(settings.keyframe_rotation_deg),
        voxel_size_m=float(settings.voxel_size_m),
        mesh=mesh,
        far_walls=dataclasses.replace(ReconConfig().far_walls, enabled=bool(getattr(settings, "far_walls", True))),
    )


classes = (PlanarReconSettings, PlanarReconRunState)


def register() -> None:
    for cls in classes:
        bpy.utils.register_class(cls)
    bpy.types.Scene.planarrecon = PointerProperty(type=PlanarReconSettings)
    bpy.types.WindowManager.planarrecon_run = PointerProperty(type=PlanarReconRunState)


def unregister() -> None:
    del bpy.types.WindowManager.planarrecon_run
    del bpy.types.Scene.planarrecon
    for cls in reversed(classes):
        bpy.utils.unregister_class(cls)
