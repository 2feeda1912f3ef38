"""``bpy.ops.planarrecon.reconstruct``: run the engine and build one mesh object per plane.

With INVOKE_DEFAULT (the panel button) a worker thread runs the engine and never touches bpy: it
pushes messages into a queue. A modal timer on the main thread drains the queue and creates or
updates the plane objects as each fragment finishes, a few at a time: each message becomes small
steps (one per object), and one tick runs steps for at most ``tick_budget_s`` before giving the UI
back. Esc asks the worker to stop and keeps what was built. In background mode
(``bpy.app.background``, no event loop: timers and modal handlers never run) the operator runs
synchronously in ``execute()``, every step at once.

Messages (plain Python, made in the worker): Opened, Preparing (work before the first fragment: a photo
set's stereo), FragmentBuilt, Finished, Failed, then Done.
"""

from __future__ import annotations

import importlib
import queue
import threading
import time
import traceback
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable

import bpy
from bpy.props import EnumProperty, StringProperty

from ..props import DEVICE_ITEMS, GEOMETRY_ITEMS, recon_config_from_settings
from . import blender_objects as bo
from .engine import EngineUnavailable, EngineWithScaleSettings, load_engine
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
class Preparing:
    """Work before the first fragment that takes long (a photo set's stereo): ``step`` is what runs,
    ``fraction`` how much of it is done (0-1). Sent when the whole percent changes."""

    step: str
    fraction: float

    @property
    def milestone(self) -> tuple[str, int]:
        """(step, tenths done): what a log prints once."""
        return self.step, int(10 * self.fraction + 1e-9)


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
    from ..core.io.frames import keyframe_centres

    try:
        sequence = engine.open_sequence(path)
        emit(Opened(name=sequence.name, path=str(path), frames=len(sequence), has_depth=bool(sequence.has_depth)))
        reconstructor = engine.Reconstructor(config)
        live: dict[int, Any] = {}
        cancelled = False
        sent: list = [None]

        def preparing(step: str, fraction: float) -> None:  # from the engine's threads, one call at a time
            key = (step, int(100 * fraction + 1e-9))
            if key != sent[0]:
                sent[0] = key
                emit(Preparing(step=step, fraction=float(fraction)))

        try:
            for update in reconstructor.run(sequence, cancel=is_cancelled, progress=preparing):
                # update.planes is a snapshot of the whole map: ids that left it are gone (merged or dropped)
                snapshot = {int(plane.id): plane for plane in update.planes}
                removed = sorted((set(live) - set(snapshot)) | {int(i) for i in update.removed})
                live = snapshot
                changed_ids = list(dict.fromkeys(int(i) for i in (*update.added, *update.updated) if int(i) in live))
                changed = [live[i] for i in changed_ids]
                meshes = None
                if live_meshes:
                    # only the changed planes are meshed; the unchanged ones still hide parts of them (context)
                    centres = keyframe_centres(sequence, getattr(reconstructor, "keyframe_indices", []))
                    meshes = list(engine.build_plane_meshes(changed, config.mesh, camera_centres_m=centres,
                                                            context=list(live.values()))) if changed else []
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
        meshes = list(engine.build_plane_meshes(planes, config.mesh,
                                                camera_centres_m=keyframe_centres(sequence, result.keyframe_indices)))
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
    """Turns worker messages into Blender objects in the collection "PlanarRecon <sequence>".

    ``enqueue(message)`` turns a message into small queued steps (one per plane object created,
    updated or removed, plus the bookkeeping around them); ``run_steps(budget_s)`` runs them in
    order until the budget is used, so the modal timer can spread a big result over several ticks.
    ``apply(message)`` does both at once (the synchronous paths)."""

    def __init__(self, scene: bpy.types.Scene, path: str, config):
        self.scene_name = scene.name
        self.path = path
        self.config = config
        self.sequence_name = ""
        self.objects: bo.PlaneObjects | None = None
        self.frames_done = 0
        self.frames_total = 0
        self.fragments = 0
        self.preparing: Preparing | None = None
        self.live_plane_count = 0
        self.final_done = 0
        self.final_total = 0
        self.error: str | None = None
        self.error_details = ""
        self.cancelled = False
        self.finished = False
        self.done = False
        #: (kind, step) in order; kind is "opened", "preparing", "fragment", "final", "failed" or "done"
        self._steps: deque[tuple[str, Callable[[], None]]] = deque()
        self._step_estimate_s = 0.0

    @property
    def progress(self) -> float:
        if self.finished:
            return 1.0
        if self.preparing is not None and self.fragments == 0:
            return self.preparing.fraction
        return self.frames_done / self.frames_total if self.frames_total else 0.0

    @property
    def plane_count(self) -> int:
        return len(self.objects.plane_ids) if self.objects is not None else 0

    @property
    def pending(self) -> int:
        """Steps queued and not run yet."""
        return len(self._steps)

    @property
    def status_text(self) -> str:
        if self.error:
            return f"Failed: {self.error}"
        if not self.sequence_name:
            return "Opening the sequence"
        if self.finished:
            return f"{self.plane_count} planes" + (" (cancelled)" if self.cancelled else "")
        if self.final_total:
            return f"{self.sequence_name}: textured planes {self.final_done}/{self.final_total}"
        if self.preparing is not None and self.fragments == 0:
            return f"{self.sequence_name}: {self.preparing.step} {100 * self.preparing.fraction:.0f} %"
        return (f"{self.sequence_name}: fragment {self.fragments}, {self.frames_done}/{self.frames_total} frames, "
                f"{max(self.plane_count, self.live_plane_count)} planes")

    # -- running the steps

    def apply(self, message) -> None:
        """Apply ``message`` completely, now (with whatever was still queued before it)."""
        self.enqueue(message)
        self.run_steps()

    def run_steps(self, budget_s: float | None = None, min_steps: int = 1) -> dict[str, int]:
        """Run queued steps in order: all of them, or (with ``budget_s``, seconds) ``min_steps`` and then
        more while the next one is expected to end within the budget (expected: the recent step
        durations, which grow while the worker competes for the interpreter). Returns how many steps
        of each kind ran."""
        start = time.perf_counter()
        ran: dict[str, int] = {}
        count = 0
        while self._steps:
            if (budget_s is not None and count >= min_steps
                    and time.perf_counter() - start + self._step_estimate_s > budget_s):
                break
            kind, step = self._steps.popleft()
            t0 = time.perf_counter()
            step()
            took = time.perf_counter() - t0
            self._step_estimate_s = max(took, 0.7 * self._step_estimate_s + 0.3 * took)
            ran[kind] = ran.get(kind, 0) + 1
            count += 1
        return ran

    def _push(self, kind: str, step: Callable[[], None]) -> None:
        self._steps.append((kind, step))

    # -- messages -> steps (no Blender data is touched until the steps run)

    def enqueue(self, message) -> None:
        """Queue the steps that apply ``message``."""
        if isinstance(message, Opened):
            self._push("opened", lambda: self._open(message))
        elif isinstance(message, Preparing):
            self._push("preparing", lambda: setattr(self, "preparing", message))
        elif isinstance(message, FragmentBuilt):
            self._push("fragment", lambda: self._count_fragment(message))
            if message.meshes is None:
                return
            meshes = {int(m.plane_id): m for m in message.meshes}
            for plane in message.planes:
                mesh = meshes.get(int(plane.id))
                if mesh is None or len(mesh.faces) == 0:
                    self._push("fragment", lambda pid=int(plane.id): self.objects.remove(pid))
                else:
                    self._push("fragment", lambda plane=plane, mesh=mesh: self.objects.upsert(plane, mesh))
            for pid in message.removed:
                self._push("fragment", lambda pid=int(pid): self.objects.remove(pid))
        elif isinstance(message, Finished):
            if not message.cancelled:
                meshes = {int(m.plane_id): m for m in message.meshes if len(m.faces)}
                planes = [p for p in message.planes if int(p.id) in meshes]
                self._push("final", lambda: self._start_final({int(p.id) for p in planes}))
                for plane in planes:
                    pid = int(plane.id)
                    self._push("final", lambda plane=plane, mesh=meshes[pid], png=message.pngs.get(pid):
                               self._final_upsert(plane, mesh, png))
            self._push("final", lambda: self._finish(message))
        elif isinstance(message, Failed):
            self._push("failed", lambda: self._fail(message))
        elif isinstance(message, Done):
            self._push("done", self._done)

    # -- the steps

    def _open(self, message: Opened) -> None:
        self.sequence_name = message.name
        self.frames_total = message.frames
        scene = bpy.data.scenes[self.scene_name]
        collection = bo.replace_collection(scene, bo.result_collection_name(message.name))
        self.objects = bo.PlaneObjects(collection)

    def _count_fragment(self, message: FragmentBuilt) -> None:
        self.fragments += 1
        self.frames_done, self.frames_total = message.frames_done, message.frames_total
        self.live_plane_count = message.map_size

    def _start_final(self, keep: set[int]) -> None:
        """Queue, first, the removal of every object not in the final result (one step each)."""
        self.final_done, self.final_total = 0, len(keep)
        drop = [pid for pid in self.objects.plane_ids if pid not in keep]
        self._steps.extendleft(reversed([("final", lambda pid=pid: self.objects.remove(pid)) for pid in drop]))

    def _final_upsert(self, plane, mesh, png: bytes | None) -> None:
        self.objects.upsert(plane, mesh, png)
        self.final_done += 1

    def _finish(self, message: Finished) -> None:
        self.finished = True
        self.cancelled = message.cancelled
        bo.tag_result(self.objects.collection, sequence_name=self.sequence_name, sequence_path=self.path,
                      result=message.result, config=self.config, cancelled=message.cancelled)

    def _fail(self, message: Failed) -> None:
        self.error, self.error_details = message.message, message.details

    def _done(self) -> None:
        self.done = True


#: engine modules the pipeline imports only when a run starts; the modal path imports them on the main
#: thread before starting the worker, as an import in the worker holds the interpreter lock for up to
#: a quarter of a second at a time (scipy.optimize), and the UI waits for it
WORKER_IMPORTS = ("..core.detect.planes", "..core.track.plane_map", "..core.geometry.mvs", "..core.neural.backend")


def import_worker_modules() -> None:
    """Import WORKER_IMPORTS now (cheap when done already); one that fails is left to the worker to report."""
    for name in WORKER_IMPORTS:
        try:
            importlib.import_module(name, __package__)
        except Exception:  # noqa: BLE001 - the worker meets the same error and reports it as a Failed message
            pass


def is_headless(context) -> bool:
    """No event loop: run synchronously (bpy.app.background, or no window to put a timer on)."""
    return bool(bpy.app.background) or getattr(context, "window", None) is None


class ReconstructModal:
    """invoke / modal / execute / cancel of the reconstruct operator, as a plain mix-in class so that
    tests can drive it with fake events and a fake context."""

    #: seconds of main-thread work per timer tick before giving the UI back: half of the 50 ms a tick may
    #: take, as a step can run longer than the recent ones while the worker competes for the interpreter
    tick_budget_s = 0.025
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
        # the same scale settings as the import, so planes and keyframe cameras agree
        engine = EngineWithScaleSettings(engine, settings)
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

        printed: list = [None]

        def apply(message):
            applier.apply(message)
            if not bpy.app.background:
                return
            if isinstance(message, Preparing) and message.milestone != printed[0]:
                printed[0] = message.milestone
                print(f"PlanarRecon: {applier.status_text}", flush=True)
            elif isinstance(message, (FragmentBuilt, Finished)):
                print(f"PlanarRecon: {applier.status_text}", flush=True)

        produce(engine, path, config, emit=apply, is_cancelled=lambda: False, live_meshes=False)
        return self._result()

    # -- interactive path

    def invoke(self, context, event):
        if is_headless(context):
            return self.execute(context)
        return self.start_modal(context)

    def start_modal(self, context):
        """Start the worker, the timer and the modal handler (the interactive path of invoke)."""
        prepared = self._prepare(context)
        if prepared is None:
            return {"CANCELLED"}
        engine, path, config = prepared
        import_worker_modules()
        self._applier = SceneApplier(context.scene, path, config)
        #: per modal TIMER call: main-thread seconds, and how many steps of each kind it ran
        self.tick_seconds: list[float] = []
        self.tick_applied: list[dict[str, int]] = []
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
        applied: dict[str, int] = {}
        try:
            return self._tick(context, start, applied)
        finally:
            self.tick_seconds.append(time.perf_counter() - start)
            self.tick_applied.append(applied)

    def _tick(self, context, start: float, applied: dict[str, int]):
        """One timer tick: take messages and run their steps until ``tick_budget_s`` is used."""
        applier = self._applier
        deadline = start + self.tick_budget_s
        while not applier.done:
            if not applier.pending:
                message = self._job.next_message()
                if message is None:
                    break
                applier.enqueue(message)
            ran = applier.run_steps(deadline - time.perf_counter(), min_steps=0 if applied else 1)
            for kind, n in ran.items():
                applied[kind] = applied.get(kind, 0) + n
            if applier.pending or time.perf_counter() >= deadline:
                break  # the budget is used
        if applier.done:
            return self._finish(context)
        context.window_manager.progress_update(100.0 * applier.progress)
        hint = "cancelling ..." if self._job.cancel_requested else "Esc to cancel"
        self._set_ui(context, True, f"{applier.status_text} ({hint})")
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
