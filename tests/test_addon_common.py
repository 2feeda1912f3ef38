"""Shared helpers of the add-on tests (no tests here): the built extension, installed into a temporary
extensions repository and enabled through addon_utils; a tiny ScanNet-layout sequence rendered from
tests/scenes.py; a fake engine that follows the engine's contract with exact planes.

Everything runs with the bpy module in background mode.
"""

from __future__ import annotations

import atexit
import contextlib
import io
import importlib
import importlib.util
import shutil
import tempfile
import threading
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
REPO_MODULE = "planarrecon_test"
ADDON_MODULE = f"bl_ext.{REPO_MODULE}.planarrecon_blender"

_STATE: dict = {}


def load_build_addon():
    spec = importlib.util.spec_from_file_location("build_addon", ROOT / "build_addon.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def enabled_extension() -> SimpleNamespace:
    """Build the zip, unpack it into a temporary user extensions repository, enable it (once per process;
    enabled again if something disabled it since).

    Returns SimpleNamespace(module, package, zip_path, repo_dir)."""
    bpy = pytest.importorskip("bpy")
    import addon_utils

    state = _STATE.get("ext")
    if state is None:
        tmp = Path(tempfile.mkdtemp(prefix="planarrecon_ext_"))
        zip_path = load_build_addon().build_zip(ROOT, tmp / "dist")
        repo_dir = tmp / "repo"
        with zipfile.ZipFile(zip_path) as zf:
            zf.extractall(repo_dir / "planarrecon_blender")
        state = SimpleNamespace(module=None, package=ADDON_MODULE, zip_path=zip_path, repo_dir=repo_dir)
        _STATE["ext"] = state

        def cleanup():
            try:
                with contextlib.redirect_stdout(io.StringIO()):  # removing the repo disables it a second time
                    if addon_utils.check(ADDON_MODULE)[1]:
                        addon_utils.disable(ADDON_MODULE, default_set=True)
                    repos = bpy.context.preferences.extensions.repos
                    for repo in [r for r in repos if r.module == REPO_MODULE]:
                        repos.remove(repo)
            except Exception:  # noqa: BLE001 - interpreter shutting down
                pass
            shutil.rmtree(tmp, ignore_errors=True)

        atexit.register(cleanup)
    if state.module is None or not addon_utils.check(ADDON_MODULE)[1] or ADDON_MODULE not in bpy.context.preferences.addons:
        repos = bpy.context.preferences.extensions.repos
        if not any(r.module == REPO_MODULE for r in repos):
            repos.new(name="PlanarRecon test", module=REPO_MODULE, custom_directory=str(state.repo_dir), source="USER")
        state.module = addon_utils.enable(ADDON_MODULE, default_set=True, handle_error=None)
        assert state.module is not None, "addon_utils.enable returned None"
        state.package = state.module.__name__
    return state


def ext_module(name: str):
    """A submodule of the enabled extension, e.g. ext_module('operators.reconstruct')."""
    return importlib.import_module(f"{enabled_extension().package}.{name}")


def clean_scene():
    import bpy

    bpy.ops.wm.read_homefile(use_empty=True, use_factory_startup=True)
    return bpy.context.scene


# ----------------------------------------------------------------------------------------------
# a tiny sequence on disk


def write_room_sequence(folder: Path, n_frames: int = 12, width: int = 96, height: int = 72, seed: int = 0,
                        table: bool = False) -> tuple[Path, list, np.ndarray, np.ndarray]:
    """A ScanNet-layout folder of an analytic room (tests/scenes.py). Returns (folder, quads, K, poses)."""
    from planarrecon_blender.core.io.scannet import write_scannet_frame, write_scannet_intrinsics
    from tests.scenes import intrinsics, orbit_poses, render, room_scene

    quads = room_scene(seed=seed, table=table)
    poses = orbit_poses(n_frames)
    K = intrinsics(width, height)
    folder.mkdir(parents=True, exist_ok=True)
    for i, pose in enumerate(poses):
        color, depth, _ = render(quads, K, pose, width, height)
        write_scannet_frame(folder, i, color, depth, pose, color_format="png")
    write_scannet_intrinsics(folder, K, K)
    return folder, quads, K, poses


# ----------------------------------------------------------------------------------------------
# a fake engine following the contract, with the exact planes of the analytic room


@dataclass
class FakeUpdate:
    fragment_index: int
    keyframe_indices: list
    frames_done: int
    frames_total: int
    planes: list
    added: list
    updated: list
    removed: list
    timings_ms: dict = field(default_factory=dict)


@dataclass
class FakeResult:
    planes: list
    keyframe_indices: list
    world_from_input: np.ndarray
    config: object
    timings: dict


class FakeEngine:
    """open_sequence = the real reader; Reconstructor yields the analytic room's planes over a few
    fragments (one plane is added, then removed, to exercise removals); meshes are the exact quads;
    textures are the quads' own textures. ``gate``: a threading.Event the run waits on after each
    fragment (to test cancelling while the worker is busy). ``preparing``: (step, fraction) pairs told
    to run()'s progress before the first fragment (a photo set's stereo), after which the run waits on
    ``preparing_gate`` when one is given. Records the threads it ran in."""

    def __init__(self, quads, fragments: int = 3, gate: threading.Event | None = None,
                 package: str = "planarrecon_blender", preparing: tuple = (),
                 preparing_gate: threading.Event | None = None):
        self.core = lambda name: importlib.import_module(f"{package}.core.{name}")
        open_sequence = self.core("io.open").open_sequence
        self.quads = {q.plane_id: q for q in quads}
        self.fragments = fragments
        self.gate = gate
        self.preparing, self.preparing_gate = list(preparing), preparing_gate
        self.threads: set[str] = set()
        #: the plane ids passed as context to each live (per-fragment) meshing
        self.contexts: list[list[int]] = []
        self.open_sequence = open_sequence
        engine = self

        class Reconstructor:
            def __init__(self, config):
                self.config = config
                self._planes: dict = {}
                self._keys: list = []
                self._wfi = np.eye(4)

            def run(self, sequence, cancel=None, progress=None):
                return engine._run(self, sequence, cancel, progress)

            @property
            def result(self):
                return FakeResult(planes=list(self._planes.values()), keyframe_indices=list(self._keys),
                                  world_from_input=self._wfi, config=self.config, timings={"total_ms": 1.0})

        self.Reconstructor = Reconstructor

    def plane(self, pid: int):
        Plane = self.core("planes").Plane

        q = self.quads[pid]
        corners = np.array([q.origin, q.origin + q.size_u * q.u_axis,
                            q.origin + q.size_u * q.u_axis + q.size_v * q.v_axis, q.origin + q.size_v * q.v_axis])
        label = "floor" if q.normal[2] > 0.9 else "ceiling" if q.normal[2] < -0.9 else "wall"
        return Plane(id=pid, normal=q.normal, offset=q.offset, points=corners.astype(np.float32),
                     support=100.0, label=label, fragments_seen=[0])

    def _run(self, recon, sequence, cancel, progress=None):
        select_keyframes = self.core("geometry.keyframes").select_keyframes
        self.threads.add(threading.current_thread().name)
        recon._wfi = np.asarray(sequence.world_from_input)
        keys = select_keyframes(sequence.poses, recon.config.keyframe_translation_m,
                                recon.config.keyframe_rotation_deg)
        ids = sorted(self.quads)
        chunks = np.array_split(np.array(ids), self.fragments)
        extra_id = 999
        n = len(sequence)
        for step, fraction in self.preparing:
            if progress is not None:
                progress(step, fraction)
        if self.preparing and self.preparing_gate is not None:
            self.preparing_gate.wait(timeout=10)
        for k, chunk in enumerate(chunks):
            if cancel is not None and cancel():
                return
            added = [int(i) for i in chunk]
            updated = [ids[0]] if k > 0 else []
            removed = []
            for pid in added:
                recon._planes[pid] = self.plane(pid)
            if k == 0:  # a spurious plane, removed by the next fragment
                spurious = self.plane(ids[0])
                spurious.id = extra_id
                recon._planes[extra_id] = spurious
                added.append(extra_id)
            elif extra_id in recon._planes:
                del recon._planes[extra_id]
                removed.append(extra_id)
            recon._keys = keys[: max(1, len(keys) * (k + 1) // len(chunks))]
            yield FakeUpdate(k, recon._keys, frames_done=n * (k + 1) // len(chunks), frames_total=n,
                             planes=list(recon._planes.values()), added=added, updated=updated, removed=removed)
            if self.gate is not None:
                self.gate.wait(timeout=10)

    def build_plane_meshes(self, planes, mesh_config, camera_centres_m=None, context=None):
        if camera_centres_m is not None:
            self.camera_centres = camera_centres_m  # the final meshes get the keyframe cameras
        if context is not None:
            self.contexts.append(sorted(int(p.id) for p in context))
        PlaneMesh = self.core("planes").PlaneMesh
        self.threads.add(threading.current_thread().name)
        out = []
        for p in planes:
            pts = np.asarray(p.points, np.float64)
            out.append(PlaneMesh(plane_id=p.id, vertices=pts, faces=np.array([[0, 1, 2], [0, 2, 3]]),
                                 uv=np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float32)))
        return out

    def bake_textures(self, meshes, sequence, keyframe_indices, mesh_config):
        self.threads.add(threading.current_thread().name)
        for m in meshes:
            q = self.quads.get(int(m.plane_id))
            if q is not None:
                # uv (0, 0) is the image's bottom-left (OpenGL / glTF-after-flip convention): row 0 = top = v 1
                m.image = np.ascontiguousarray(q.texture[::-1])
        return meshes


class FakeEvent:
    def __init__(self, type_: str, value: str = "PRESS"):
        self.type = type_
        self.value = value


class FakeWindowManager:
    """Records timer / progress calls; holds the add-on's run state like the real WindowManager."""

    def __init__(self):
        self.calls: list = []
        self.planarrecon_run = SimpleNamespace(running=False, progress=0.0, status="")
        self.handlers: list = []

    def event_timer_add(self, step, window=None):
        self.calls.append(("timer_add", step))
        return object()

    def event_timer_remove(self, timer):
        self.calls.append(("timer_remove",))

    def modal_handler_add(self, op):
        self.handlers.append(op)
        return True

    def progress_begin(self, lo, hi):
        self.calls.append(("progress_begin", lo, hi))

    def progress_update(self, value):
        self.calls.append(("progress_update", value))

    def progress_end(self):
        self.calls.append(("progress_end",))


class FakeWorkspace:
    def __init__(self):
        self.texts: list = []

    def status_text_set(self, text):
        self.texts.append(text)


def fake_context(scene):
    return SimpleNamespace(scene=scene, window=object(), window_manager=FakeWindowManager(),
                           workspace=FakeWorkspace(), area=None, screen=None)
