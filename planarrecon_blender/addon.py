"""Blender registration: settings, preferences, operators, panels and the File > Import entry.

Nothing heavy is imported here: the engine and its dependencies load when an operator runs.
"""

from __future__ import annotations

import bpy

from . import panels, preferences, props
from .operators import import_sequence, reconstruct

_classes = (*import_sequence.classes, *reconstruct.classes, *panels.classes)


def register() -> None:
    props.register()
    preferences.register()
    for cls in _classes:
        bpy.utils.register_class(cls)
    bpy.types.TOPBAR_MT_file_import.append(import_sequence.menu_import)


def unregister() -> None:
    bpy.types.TOPBAR_MT_file_import.remove(import_sequence.menu_import)
    for cls in reversed(_classes):
        bpy.utils.unregister_class(cls)
    preferences.unregister()
    props.unregister()
