"""PlanarRecon for Blender: posed image sequence -> one textured mesh object per plane.

Importing this package does not import bpy or any heavy dependency; Blender
calls ``register()``, which loads the Blender side.
"""


def register() -> None:
    from . import addon

    addon.register()


def unregister() -> None:
    from . import addon

    addon.unregister()
