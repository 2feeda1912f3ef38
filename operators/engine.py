"""Lazy access to the engine from the Blender side.

The engine (core) needs scipy, opencv, ... which may not be installed in Blender's Python; it is
imported only when an operator runs, and a missing package becomes a message that says what to
install, instead of an add-on that fails to enable.
"""

from __future__ import annotations

import threading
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
    """The engine's entry points: open_sequence, Reconstructor, build_plane_meshes, bake_textures."""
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


def sequence_keyframes(sequence, mode: str, translation_m: float, rotation_deg: float) -> list[int]:
    """The engine's keyframe rule (core.geometry.keyframes) on a sequence: the keyframe ``mode``
    (auto | motion | all | photos) with the motion rule's thresholds (metres, degrees)."""
    _prepare_path()
    try:
        from ..core.geometry.keyframes import select_keyframes, sequence_keyframe_thresholds
    except ModuleNotFoundError as exc:
        raise _explain(exc) from exc
    return select_keyframes(sequence.poses, *sequence_keyframe_thresholds(sequence, mode, translation_m, rotation_deg))


_preload_lock = threading.Lock()
_preload_thread: threading.Thread | None = None


def preload_engine_async(loader=None, extra=None) -> threading.Thread | None:
    """Import the engine (torch, scipy, ...: seconds) in a background thread, once, so that the first
    Reconstruct click does not freeze the UI while it imports. ``loader`` (default: load_engine) and
    ``extra`` (a callable run after it, e.g. the worker's own imports) may fail: the click that needs
    them then meets the same error and reports it. Returns the thread (None when one already ran)."""
    global _preload_thread
    with _preload_lock:
        if _preload_thread is not None:
            return None

        def run() -> None:
            try:
                (loader or load_engine)()
                if extra is not None:
                    extra()
            except Exception:  # noqa: BLE001 - reported by the operator that needs the engine
                pass

        _preload_thread = threading.Thread(target=run, name="planarrecon-preload", daemon=True)
        _preload_thread.start()
        return _preload_thread


def scale_reader_options(path: str, settings) -> dict:
    """Reader keyword arguments from the scene's capture-scale settings (``capture_scale``: metres
    per unit, 0 = from depth or estimated; ``camera_height_m``: the estimate's camera height) for
    the capture at ``path``. Only readers of captures without metric scale (COLMAP,
    transforms.json) take them; for metric captures, and at the defaults, this is {}."""
    from ..core.io.metric_scale import DEFAULT_CAMERA_HEIGHT_M
    from ..core.io.open import reader_options_accepted

    options = {}
    scale = float(getattr(settings, "capture_scale", 0.0) or 0.0)
    height = float(getattr(settings, "camera_height_m", DEFAULT_CAMERA_HEIGHT_M) or DEFAULT_CAMERA_HEIGHT_M)
    if scale > 0:
        options["scale"] = scale
    if abs(height - DEFAULT_CAMERA_HEIGHT_M) > 1e-6:
        options["camera_height_m"] = height
    return reader_options_accepted(path, options) if options else {}


def with_scale_settings(open_sequence, settings):
    """``open_sequence`` that applies the scene's capture-scale settings (see scale_reader_options)."""
    if settings is None:
        return open_sequence

    def open_with_settings(path):
        options = scale_reader_options(str(path), settings)
        return open_sequence(path, **options) if options else open_sequence(path)

    return open_with_settings


class EngineWithScaleSettings:
    """An engine whose ``open_sequence`` applies the scene's capture-scale settings; every other
    entry point is the wrapped engine's."""

    def __init__(self, engine, settings):
        self._engine = engine
        self.open_sequence = with_scale_settings(engine.open_sequence, settings)

    def __getattr__(self, name):
        return getattr(self._engine, name)
