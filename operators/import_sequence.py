"""``bpy.ops.planarrecon.import_sequence``: File > Import > Posed Image Sequence.

Opens the sequence with the engine's reader (which checks it and raises InputError naming the
file), stores it as the scene's sequence, and optionally adds one camera per keyframe with its
image as background, in the collection "PlanarRecon <name> Cameras".
"""

from __future__ import annotations

import os

import bpy
from bpy.props import BoolProperty, StringProperty

from . import blender_objects as bo
from .engine import EngineUnavailable, load_reader, preload_engine_async, sequence_keyframes, with_scale_settings


def import_sequence(context, path: str, create_cameras: bool, open_sequence=None):
    """Open ``path``, store it in ``context.scene.planarrecon`` (when registered), add keyframe cameras.

    Returns (sequence, keyframe indices or [], cameras collection or None). Raises the reader's
    InputError, or EngineUnavailable when the engine cannot be imported."""
    scene = context.scene
    settings = getattr(scene, "planarrecon", None)
    open_sequence = with_scale_settings(open_sequence or load_reader(), settings)
    sequence = open_sequence(path)
    mode, translation_m, rotation_deg = "auto", 0.1, 15.0
    if settings is not None:
        settings.sequence_path = path
        settings.sequence_name = sequence.name
        settings.frame_count = len(sequence)
        settings.skipped_frames = len(sequence.skipped_invalid_pose)
        settings.has_depth = bool(sequence.has_depth)
        mode = settings.keyframe_mode.lower()
        translation_m, rotation_deg = settings.keyframe_translation_m, settings.keyframe_rotation_deg
    keyframes: list[int] = []
    collection = None
    if create_cameras:
        keyframes = sequence_keyframes(sequence, mode, translation_m, rotation_deg)
        collection = bo.create_keyframe_cameras(scene, sequence, keyframes)
        collection["sequence_path"] = path
    return sequence, keyframes, collection


class PLANARRECON_OT_import_sequence(bpy.types.Operator):
    """Import a posed image sequence (color frames with camera poses, optionally depth)"""

    bl_idname = "planarrecon.import_sequence"
    bl_label = "Import Posed Image Sequence"
    bl_options = {"REGISTER", "UNDO", "PRESET"}

    directory: StringProperty(name="Sequence Folder", subtype="DIR_PATH",
                              description="The sequence folder (ScanNet layout: color/, pose/, intrinsic/, ...)")
    filepath: StringProperty(name="File", subtype="FILE_PATH", options={"SKIP_SAVE", "HIDDEN"},
                             description="A sequence given as a single file (a capture archive, transforms.json)")
    filter_folder: BoolProperty(default=True, options={"HIDDEN", "SKIP_SAVE"})
    create_cameras: BoolProperty(name="Create Cameras", default=True,
                                 description="Add one camera per keyframe with its image as background")

    def _path(self) -> str:
        if self.filepath and os.path.isfile(bpy.path.abspath(self.filepath)):
            return bpy.path.abspath(self.filepath)
        directory = bpy.path.abspath(self.directory)
        return os.path.normpath(directory) if directory else ""

    def execute(self, context):
        path = self._path()
        if not path:
            self.report({"ERROR"}, "No sequence folder given")
            return {"CANCELLED"}
        try:
            from ..core.errors import PlanarReconError
        except ModuleNotFoundError:  # pragma: no cover - a broken build
            PlanarReconError = Exception  # noqa: N806
        try:
            sequence, keyframes, _ = import_sequence(context, path, self.create_cameras)
        except EngineUnavailable as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        except PlanarReconError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        for message in list(getattr(sequence, "warnings", []))[:6]:  # e.g. the estimated scale, dropped frames
            self.report({"WARNING"}, message)
        if not bpy.app.background:  # the user will reconstruct next: import the engine meanwhile
            from .reconstruct import import_worker_modules

            preload_engine_async(extra=import_worker_modules)
        extra = f", {len(keyframes)} keyframe cameras" if self.create_cameras else ""
        skipped = len(sequence.skipped_invalid_pose)
        self.report({"INFO"}, f"Imported {sequence.name}: {len(sequence)} frames"
                    + (f" ({skipped} skipped: invalid pose)" if skipped else "") + extra)
        return {"FINISHED"}

    def invoke(self, context, event):
        settings = getattr(context.scene, "planarrecon", None)
        if settings is not None and not self.properties.is_property_set("create_cameras"):
            self.create_cameras = settings.create_cameras
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}


def menu_import(self, context):
    self.layout.operator(PLANARRECON_OT_import_sequence.bl_idname, text="Posed Image Sequence")


classes = (PLANARRECON_OT_import_sequence,)
