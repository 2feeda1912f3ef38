"""PlanarRecon engine: posed image sequence -> low-poly plane map.

This package never imports bpy. Inside the Blender extension it is the
subpackage ``<addon>.core``; installed with pip it is ``planarrecon_blender.core``.
All imports inside it are relative so both work.
"""

__version__ = "0.1.0"
