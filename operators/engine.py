"""Lazy access to the engine from the Blender side.

The engine (core) needs scipy, opencv, ... which may not be installed in Blender's Python; it is
imported only when an operator runs, and a missing package becomes a message that says what to
install, instead of an add-on that fails to enable.
"""

from __future__ import annotations

from types import SimpleNamespace

from ..dependencies import describe_missing_module

_BASE_PACKAGE = __package__.rsplit(".", 1)[0]


class EngineUnavailable(Exception):
    """The engine (or one of its Python dependencies) cannot be imported; the message says why."""


def _prepare_path() -> None:
    try:
        from ..preferences import ensure_dependency_path

        ensure_dependency_path()
    except Exception:  # noqa: BLE001 - outside Blender's UI (e.g. no preferences): use sys.path as it is
        pass


def _explain(exc: ModuleNotFoundError) -> EngineUnavailable:
    if exc.name and exc.name.startswith(_BASE_PACKAGE):
        return EngineUnavailable(f"this build of the add-on lacks the engine module {exc.name}")
    return EngineUnavailable(describe_missing_module(exc))


def load_reader():
    """``open_sequence(path) -> FrameSequence`` of the engine."""
    _prepare_path()
    try:
        from ..core.io.open import open_sequence
    except ModuleNotFoundError as exc:
        raise _explain(exc) from exc
    return open_sequence


def load_engine() -> SimpleNamespace:
    """The engine's entry points: open_sequence, Reconstructor, build_plane_meshes, bake_textures,
    select_keyframes."""
    _prepare_path()
    try:
        from ..core.io.open import open_sequence
        from ..core.pipeline import Reconstructor
        from ..core.mesh.build import build_plane_meshes
        from ..core.texture.bake import bake_textures
    except ModuleNotFoundError as exc:
        raise _explain(exc) from exc
    return SimpleNamespace(open_sequence=open_sequence, Reconstructor=Reconstructor,
                           build_plane_meshes=build_plane_meshes, bake_textures=bake_textures)


def select_keyframes(poses, translation_m: float, rotation_deg: float) -> list[int]:
    """The engine's keyframe rule (core.geometry.keyframes) on (N, 4, 4) camera-to-world poses."""
    _prepare_path()
    try:
        from ..core.geometry.keyframes import select_keyframes as select
    except ModuleNotFoundError as exc:
        raise _explain(exc) from exc
    return select(poses, translation_m, rotation_deg)
