"""Blender registration: classes, menus, preferences (filled in by the add-on work)."""

import bpy  # noqa: F401


def register() -> None:
    pass


def unregister() -> None:
    pass
