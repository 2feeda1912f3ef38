"""The PlanarRecon tab of the 3D viewport sidebar: sequence, settings, reconstruct, progress, result."""

from __future__ import annotations

import bpy

from . import preferences
from . import dependencies as deps


def _result_collection(context):
    settings = context.scene.planarrecon
    if not settings.sequence_name:
        return None
    return bpy.data.collections.get(f"PlanarRecon {settings.sequence_name}")


class PLANARRECON_PT_main(bpy.types.Panel):
    bl_idname = "PLANARRECON_PT_main"
    bl_label = "PlanarRecon"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "PlanarRecon"

    def draw(self, context):
        layout = self.layout
        settings = context.scene.planarrecon
        run = context.window_manager.planarrecon_run

        missing = deps.missing_required(preferences.cached_status())
        if missing:
            box = layout.box()
            box.alert = True
            box.label(text="Missing: " + ", ".join(d.module for d in missing), icon="ERROR")
            box.label(text="Install them in the add-on preferences")

        col = layout.column(align=True)
        col.prop(settings, "sequence_path", text="")
        op = col.operator("planarrecon.import_sequence", text="Import Sequence", icon="IMPORT")
        if settings.sequence_path:
            op.directory = settings.sequence_path
        op.create_cameras = settings.create_cameras
        if settings.sequence_name:
            info = f"{settings.sequence_name}: {settings.frame_count} frames"
            if settings.has_depth:
                info += ", depth"
            if settings.skipped_frames:
                info += f", {settings.skipped_frames} skipped"
            layout.label(text=info, icon="IMAGE_DATA")

        row = layout.row()
        row.enabled = not run.running and bool(settings.sequence_path)
        row.scale_y = 1.4
        row.operator("planarrecon.reconstruct", text="Reconstruct Planes", icon="MESH_GRID")

        if run.running:
            layout.progress(factor=run.progress, type="BAR", text=run.status or "Running")
            layout.label(text="Esc in the viewport cancels (what is built is kept)", icon="INFO")
        elif run.status:
            layout.label(text=run.status)

        coll = _result_collection(context)
        if coll is not None:
            layout.label(text=f"{coll.name}: {len(coll.objects)} planes", icon="OUTLINER_COLLECTION")


class PLANARRECON_PT_settings(bpy.types.Panel):
    bl_idname = "PLANARRECON_PT_settings"
    bl_label = "Settings"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "PlanarRecon"
    bl_parent_id = "PLANARRECON_PT_main"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        layout.use_property_decorate = False
        settings = context.scene.planarrecon
        layout.prop(settings, "geometry")
        layout.prop(settings, "device")
        col = layout.column(align=True, heading="Keyframes")
        col.prop(settings, "keyframe_mode", text="")
        col.prop(settings, "keyframe_translation_m", text="Distance")
        col.prop(settings, "keyframe_rotation_deg", text="Angle")
        layout.prop(settings, "voxel_size_m")
        layout.prop(settings, "far_walls")
        col = layout.column(align=True, heading="Mesh")
        col.prop(settings, "lowpoly_tolerance_m")
        col.prop(settings, "texel_size_m")
        col.prop(settings, "max_texture_px")
        col.prop(settings, "fill_hidden")
        layout.prop(settings, "create_cameras")
        col = layout.column(align=True, heading="Capture Scale")
        col.prop(settings, "capture_scale", text="Metres per Unit")
        row = col.row()
        row.active = settings.capture_scale == 0.0  # the height matters only to the estimate
        row.prop(settings, "camera_height_m")


classes = (PLANARRECON_PT_main, PLANARRECON_PT_settings)
