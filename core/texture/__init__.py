"""Texture baking from the keyframes and textured renders of the plane meshes."""

from .bake import bake_textures
from .preview import render_textured, write_preview_png

__all__ = ["bake_textures", "render_textured", "write_preview_png"]
