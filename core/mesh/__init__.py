"""Plane meshing: outline, low-poly simplification, snapping, triangulation and UVs."""

from .build import build_plane_meshes

__all__ = ["build_plane_meshes"]
