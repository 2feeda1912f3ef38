"""``bpy.ops.planarrecon.reconstruct``: run the engine and build one mesh object per plane.

With INVOKE_DEFAULT (the panel button) a worker thread runs the engine and never touches bpy: it
pushes messages into a queue. A modal timer on the main thread drains the queue and creates or
updates the plane objects as each fragment finishes; Esc asks the worker to stop and keeps what
was built. In background mode (``bpy.app.background``, no event loop: timers and modal handlers
never run) the operator runs synchronously in ``execute()``.

Messages (plain Python, made in the worker): Opened, FragmentBuilt, Finished, Failed, then Done.
"""

from __future__ import annotations

import queue
import threading
import time
import traceback
from dataclasses import dataclass, field
from typing import Any, Callable

import bpy
from bpy.props import EnumProperty, StringProperty

from ..props import DEVICE_ITEMS, GEOMETRY_ITEMS, recon_config_from_settings
from . import blender_objects as bo
from .engine import EngineUnavailable, load_engine
from .textures import encode_png

# ----------------------------------------------------------------------------------------------
# messages from the worker


@dataclass
class Opened:
    name: str
    path: str
    frames: int
    has_depth: bool


@dataclass
class FragmentBuilt:
    """One fragment was fused: (re)built meshes of the planes it added or changed, and removed ids.
    ``meshes`` is None when the run builds no live meshes (synchronous runs: nobody sees them)."""

    fragment_index: int
    frames_done: int
    frames_total: int
    planes: list
    meshes: list | None
    removed: list[int]
    map_size: int
    timings_ms: dict = field(default_factory=dict)


@dataclass
class Finished:
    """The run ended. ``cancelled``: stopped early, planes/meshes are None (the live objects stay).
    ``pngs``: plane id -> the baked image encoded as PNG (in the worker, so packing is cheap)."""

    cancelled: bool
    planes: list | None = None
    meshes: list | None = None
    result: Any = None
    pngs: dict = field(default_factory=dict)


@dataclass
class Failed:
    message: str
    details: str


@dataclass
class Done:
    """Always the last message."""


def produce(engine, path: str, config, emit: Callable[[Any], None], is_cancelled: Callable[[], bool],
            bake: bool = True, live_meshes: bool = True) -> None:
    """Run the engine on the sequence at ``path`` and describe what happens as messages.

    No bpy here: this runs in the worker thread. With ``live_meshes`` the meshes of changed planes
    are built after every fragment (untextured, for the live view); at the end every plane is
    meshed and textured, and the textures are encoded as PNG for cheap packing.
    """
    from ..core.errors import CancelledError, PlanarReconError

    try:
        sequence = engine.open_sequence(path)
        emit(Opened(name=sequence.name, path=str(path), frames=len(sequence), has_depth=bool(sequence.has_depth)))
        reconstructor = engine.Reconstructor(config)
        live: dict[int, Any] = {}
        cancelled = False
        try:
            for update in reconstructor.run(sequence, cancel=is_cancelled):
                # update.planes is a snapshot of the whole map: ids that left it are gone (merged or dropped)
                snapshot = {int(plane.id): plane for plane in update.planes}
                removed = sorted((set(live) - set(snapshot)) | {int(i) for i in update.removed})
                live = snapshot
                changed_ids = list(dict.fromkeys(int(i) for i in (*update.added, *update.updated) if int(i) in live))
                changed = [live[i] for i in changed_ids]
                meshes = None
                if live_meshes:
                    meshes = list(engine.build_plane_meshes(changed, config.mesh)) if changed else []
                emit(FragmentBuilt(fragment_index=int(update.fragment_index), frames_done=int(update.frames_done),
                                   frames_total=int(update.frames_total), planes=changed, meshes=meshes,
                                   removed=removed, map_size=len(live),
                                   timings_ms=dict(getattr(update, "timings_ms", {}) or {})))
                if is_cancelled():
                    cancelled = True
                    break
        except CancelledError:
            cancelled = True
        if cancelled or is_cancelled():
            emit(Finished(cancelled=True))
            return
        result = reconstructor.result
        planes = list(result.planes)
        meshes = list(engine.build_plane_meshes(planes, config.mesh))
        if bake and meshes:
            baked = engine.bake_textures(meshes, sequence, list(result.keyframe_indices), config.mesh)
            if baked is not None:
                meshes = list(baked)
        pngs = {}
        for mesh in meshes:
            if mesh.image is not None and not is_cancelled():
                png = encode_png(mesh.image)
                if png is not None:
                    pngs[int(mesh.plane_id)] = png
        emit(Finished(cancelled=False, planes=planes, meshes=meshes, result=result, pngs=pngs))
    except PlanarReconError as exc:
        emit(Failed(message=str(exc), details=traceback.format_exc()))
    except Exception as exc:  # noqa: BLE001 - reported to the user, with the traceback on the console
        emit(Failed(message=f"{type(exc).__name__}: {exc}", details=traceback.format_exc()))
    finally:
        emit(Done())


class ReconstructionJob:
    """The worker thread and its message queue."""

    def __init__(self, engine, path: str, config, bake: bool = True):
        self.messages: queue.Queue = queue.Queue()
        self._cancel = threading.Event()
        self.thread = threading.Thread(target=produce, name="planarrecon-reconstruct", daemon=True,
                                       args=(engine, path, config, self.messages.put, self._cancel.is_set, bake))

    def start(self) -> None:
        self.thread.start()

    def cancel(self) -> None:
        self._cancel.set()

    @property
    def cancel_requested(self) -> bool:
        return self._cancel.is_set()

    def next_message(self):
        """The next message, or None when the queue is empty right now."""
        try:
            return self.messages.get_nowait()
        except queue.Empty:
            return None


# ----------------------------------------------------------------------------------------------
# main thread: messages -> Blender data


class SceneApplier:
    """Turns worker messages into Blender objects in the collection "PlanarRecon <sequence>"."""

    def __init__(self, scene: bpy.types.Scene, path: str, config):
        self.scene_name = scene.name
        self.path = path
        self.config = config
        self.sequence_name = ""
        self.objects: bo.PlaneObjects | None = None
        self.frames_done = 0
        self.frames_total = 0
        self.fragments = 0
        self.live_plane_count = 0
        self.error: str | None = None
        self.error_details = ""
        self.cancelled = False
        self.finished = False
        self.done = False

    @property
    def progress(self) -> float:
        if self.finished:
            return 1.0
        return self.frames_done / self.frames_total if self.frames_total else 0.0

    @property
    def plane_count(self) -> int:
        return len(self.objects.plane_ids) if self.objects is not None else 0

    @property
    def status_text(self) -> str:
        if self.error:
            return f"Failed: {self.error}"
        if not self.sequence_name:
            return "Opening the sequence"
        if self.finished:
            return f"{self.plane_count} planes" + (" (cancelled)" if self.cancelled else "")
        return (f"{self.sequence_name}: fragment {self.fragments}, {self.frames_done}/{self.frames_total} frames, "
                f"{max(self.plane_count, self.live_plane_count)} planes")

    def apply(self, message) -> None:
        if isinstance(message, Opened):
            self.sequence_name = message.name
            self.frames_total = message.frames
            scene = bpy.data.scenes[self.scene_name]
            collection = bo.replace_collection(scene, bo.result_collection_name(message.name))
            self.objects = bo.PlaneObjects(collection)
        elif isinstance(message, FragmentBuilt):
            self.fragments += 1
            self.frames_done, self.frames_total = message.frames_done, message.frames_total
            self.live_plane_count = message.map_size
            if message.meshes is None:
                return
            meshes = {int(m.plane_id): m for m in message.meshes}
            for plane in message.planes:
                mesh = meshes.get(int(plane.id))
                if mesh is None or len(mesh.faces) == 0:
                    self.objects.remove(int(plane.id))
                else:
                    self.objects.upsert(plane, mesh)
            for pid in message.removed:
                self.objects.remove(pid)
        elif isinstance(message, Finished):
            self.finished = True
            self.cancelled = message.cancelled
            if not message.cancelled:
                meshes = {int(m.plane_id): m for m in message.meshes if len(m.faces)}
                planes = [p for p in message.planes if int(p.id) in meshes]
                self.objects.keep_only(int(p.id) for p in planes)
                for plane in planes:
                    self.objects.upsert(plane, meshes[int(plane.id)], message.pngs.get(int(plane.id)))
            bo.tag_result(self.objects.collection, sequence_name=self.sequence_name, sequence_path=self.path,
                          result=message.result, config=self.config, cancelled=message.cancelled)
        elif isinstance(message, Failed):
            self.error, self.error_details = message.message, message.details
        elif isinstance(message, Done):
            self.done = True


def is_headless(context) -> bool:
    """No event loop: run synchronously (bpy.app.background, or no window to put a timer on)."""
    return bool(bpy.app.background) or getattr(context, "window", None) is None


class ReconstructModal:
    """invoke / modal / execute / cancel of the reconstruct operator, as a plain mix-in class so that
    tests can drive it with fake events and a fake context."""

    #: seconds of main-thread work per timer tick before giving the UI back
    tick_budget_s = 0.05
    timer_step_s = 0.1

    _job: ReconstructionJob | None = None
    _applier: SceneApplier | None = None
    _timer = None

    # -- helpers

    def _explicit(self, name: str) -> bool:
        props = getattr(self, "properties", None)
        return bool(props is not None and props.is_property_set(name))

    def _prepare(self, context):
        """(engine, path, config), or None after reporting the problem."""
        run_state = getattr(context.window_manager, "planarrecon_run", None)
        if run_state is not None and run_state.running and not is_headless(context):
            self.report({"ERROR"}, "A reconstruction is already running")
            return None
        settings = context.scene.planarrecon
        path = bpy.path.abspath(self.directory or settings.sequence_path)
        if not path:
            self.report({"ERROR"}, "No sequence: import one first (File > Import > Posed Image Sequence)")
            return None
        config = recon_config_from_settings(
            settings,
            geometry=self.geometry if self._explicit("geometry") else None,
            device=self.device if self._explicit("device") else None)
        try:
            engine = load_engine()
        except EngineUnavailable as exc:
            self.report({"ERROR"}, str(exc))
            return None
        return engine, path, config

    def _set_ui(self, context, running: bool, text: str | None) -> None:
        run_state = getattr(context.window_manager, "planarrecon_run", None)
        if run_state is not None:
            run_state.running = running
            run_state.progress = self._applier.progress if self._applier is not None else 0.0
            run_state.status = text or ""
        workspace = getattr(context, "workspace", None)
        if workspace is not None:
            workspace.status_text_set(None if text is None else f"PlanarRecon: {text}")
        area = getattr(context, "area", None)
        if area is not None:
            area.header_text_set(None if text is None else f"PlanarRecon: {text}")
        screen = getattr(context, "screen", None)
        for a in (screen.areas if screen is not None else ()):
            a.tag_redraw()

    def _result(self) -> set[str]:
        applier = self._applier
        built = applier.plane_count
        if applier.error:
            print("PlanarRecon:", applier.error_details)
            self.report({"ERROR"}, f"Reconstruction failed: {applier.error}"
                        + (f" (kept {built} planes)" if built else ""))
            return {"FINISHED"} if applier.objects is not None else {"CANCELLED"}
        if applier.cancelled:
            self.report({"WARNING"}, f"Reconstruction cancelled: kept {built} planes")
        else:
            self.report({"INFO"}, f"Reconstructed {built} planes from {applier.sequence_name}")
        return {"FINISHED"}

    # -- synchronous path

    def execute(self, context):
        prepared = self._prepare(context)
        if prepared is None:
            return {"CANCELLED"}
        engine, path, config = prepared
        self._applier = applier = SceneApplier(context.scene, path, config)

        def apply(message):
            applier.apply(message)
            if isinstance(message, (FragmentBuilt, Finished)) and bpy.app.background:
                print(f"PlanarRecon: {applier.status_text}", flush=True)

        produce(engine, path, config, emit=apply, is_cancelled=lambda: False, live_meshes=False)
        return self._result()

    # -- interactive path

    def invoke(self, context, event):
        if is_headless(context):
            return self.execute(context)
        prepared = self._prepare(context)
        if prepared is None:
            return {"CANCELLED"}
        engine, path, config = prepared
        self._applier = SceneApplier(context.scene, path, config)
        self._job = ReconstructionJob(engine, path, config)
        self._job.start()
        wm = context.window_manager
        self._timer = wm.event_timer_add(self.timer_step_s, window=context.window)
        wm.progress_begin(0, 100)
        self._set_ui(context, True, "starting (Esc to cancel)")
        wm.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        if event.type == "ESC" and getattr(event, "value", "PRESS") == "PRESS":
            if self._job.cancel_requested:  # second Esc: stop waiting for the worker
                self._applier.cancelled = True
                return self._finish(context)
            self._job.cancel()
            self._set_ui(context, True, "cancelling after the current step ...")
            return {"RUNNING_MODAL"}
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        start = time.perf_counter()
        while True:
            message = self._job.next_message()
            if message is None:
                break
            self._applier.apply(message)
            if self._applier.done:
                return self._finish(context)
            if time.perf_counter() - start > self.tick_budget_s:
                break
        context.window_manager.progress_update(100.0 * self._applier.progress)
        hint = "cancelling ..." if self._job.cancel_requested else "Esc to cancel"
        self._set_ui(context, True, f"{self._applier.status_text} ({hint})")
        return {"RUNNING_MODAL"}

    def _stop_ui(self, context) -> None:
        wm = context.window_manager
        if self._timer is not None:
            wm.event_timer_remove(self._timer)
            self._timer = None
        wm.progress_end()
        self._set_ui(context, False, None)

    def _finish(self, context):
        self._stop_ui(context)
        run_state = getattr(context.window_manager, "planarrecon_run", None)
        if run_state is not None:
            run_state.status = self._applier.status_text
            run_state.progress = self._applier.progress
        return self._result()

    def cancel(self, context):
        """Blender ends the operator (file load, quit): stop the worker, keep what exists."""
        if self._job is not None:
            self._job.cancel()
        self._stop_ui(context)


class PLANARRECON_OT_reconstruct(ReconstructModal, bpy.types.Operator):
    """Reconstruct the imported sequence as one textured mesh object per plane"""

    bl_idname = "planarrecon.reconstruct"
    bl_label = "Reconstruct Planes"
    bl_options = {"REGISTER", "UNDO"}

    geometry: EnumProperty(name="Geometry", items=GEOMETRY_ITEMS, default="AUTO",
                           description="Geometry backend (default: the scene's PlanarRecon setting)")
    device: EnumProperty(name="Device", items=DEVICE_ITEMS, default="CPU",
                         description="Engine device (default: the scene's PlanarRecon setting)")
    directory: StringProperty(name="Sequence", subtype="DIR_PATH", options={"SKIP_SAVE"},
                              description="Sequence to reconstruct (default: the scene's imported sequence)")


classes = (PLANARRECON_OT_reconstruct,)
