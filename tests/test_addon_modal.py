"""The interactive path of the reconstruct operator: worker thread + queue + modal timer.

Background mode has no event loop, so the test drives the operator's own invoke()/modal()/cancel()
(the ReconstructModal mix-in the operator class inherits) with fake TIMER / ESC events and a fake
context whose window manager records timers and progress; Blender data is real."""

from __future__ import annotations

import threading
import time

import pytest

bpy = pytest.importorskip("bpy")

from tests import test_addon_common as common  # noqa: E402
from tests.test_addon_common import FakeEvent  # noqa: E402


@pytest.fixture(scope="module")
def ext():
    return common.enabled_extension()


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    return common.write_room_sequence(tmp_path_factory.mktemp("seq") / "room", n_frames=12)


@pytest.fixture
def rec(ext, monkeypatch):
    module = common.ext_module("operators.reconstruct")
    monkeypatch.setattr(module, "is_headless", lambda context: False)
    return module


@pytest.fixture
def scene(ext, room):
    scene = common.clean_scene()
    bpy.ops.planarrecon.import_sequence(directory=str(room[0]), create_cameras=False)
    return scene


def make_operator(rec):
    class FakeOperator(rec.ReconstructModal):
        """Stands in for the registered operator (Blender creates those itself): same mix-in, same code."""

        def __init__(self):
            self.directory, self.geometry, self.device = "", "AUTO", "CPU"
            self.reports: list = []

        def report(self, kinds, message):
            self.reports.append((set(kinds), message))

    return FakeOperator()


def tick_until_done(op, ctx, timeout_s: float = 30.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        result = op.modal(ctx, FakeEvent("TIMER"))
        if result != {"RUNNING_MODAL"}:
            return result
        time.sleep(0.01)
    raise AssertionError("the modal operator did not finish")


def plane_objects():
    coll = bpy.data.collections.get("PlanarRecon room")
    return [] if coll is None else sorted(coll.objects, key=lambda o: o["plane_id"])


def texture_of(ob):
    return next((n.image for n in ob.data.materials[0].node_tree.nodes if n.type == "TEX_IMAGE"), None)


def test_the_real_operator_class_uses_the_mixin(rec):
    op_class = rec.PLANARRECON_OT_reconstruct
    assert op_class.modal is rec.ReconstructModal.modal and op_class.invoke is rec.ReconstructModal.invoke
    assert issubclass(op_class, bpy.types.Operator)


def test_modal_run_builds_planes_on_the_main_thread(ext, rec, scene, room, monkeypatch):
    engine = common.FakeEngine(room[1], package=ext.package)
    monkeypatch.setattr(rec, "load_engine", lambda: engine)
    bo = common.ext_module("operators.blender_objects")
    upsert_threads = []
    real_upsert = bo.PlaneObjects.upsert
    monkeypatch.setattr(bo.PlaneObjects, "upsert",
                        lambda self, *a: (upsert_threads.append(threading.current_thread().name),
                                          real_upsert(self, *a))[1])
    op, ctx = make_operator(rec), common.fake_context(scene)
    assert op.invoke(ctx, FakeEvent("NONE")) == {"RUNNING_MODAL"}
    wm = ctx.window_manager
    assert wm.handlers == [op] and ("timer_add", op.timer_step_s) in wm.calls and ("progress_begin", 0, 100) in wm.calls
    assert wm.planarrecon_run.running
    assert op.modal(ctx, FakeEvent("MOUSEMOVE")) == {"PASS_THROUGH"}  # the UI keeps its events
    assert tick_until_done(op, ctx) == {"FINISHED"}

    obs = plane_objects()
    assert [o["plane_id"] for o in obs] == sorted(q.plane_id for q in room[1])
    assert all(texture_of(o) is not None and texture_of(o).packed_file is not None for o in obs)
    assert engine.threads == {"planarrecon-reconstruct"}  # the engine ran only in the worker
    assert upsert_threads and set(upsert_threads) == {threading.main_thread().name}
    progress = [c[1] for c in wm.calls if c[0] == "progress_update"]
    assert progress and progress == sorted(progress) and progress[-1] <= 100
    assert ("timer_remove",) in wm.calls and ("progress_end",) in wm.calls
    texts = ctx.workspace.texts
    assert any(t and t.startswith("PlanarRecon:") and "Esc to cancel" in t for t in texts)
    assert texts[-1] is None  # status bar cleared
    assert not wm.planarrecon_run.running and wm.planarrecon_run.progress == pytest.approx(1.0)
    assert any("INFO" in kinds and "Reconstructed 6 planes" in msg for kinds, msg in op.reports)
    assert not op._job.thread.is_alive()
    # each live (per-fragment) meshing was given the whole map so far as context, so the planes that
    # did not change still hide parts of the ones that did; the last map is the room's planes
    assert len(engine.contexts) == engine.fragments
    assert engine.contexts[-1] == sorted(q.plane_id for q in room[1])


def test_escape_cancels_and_keeps_what_was_built(ext, rec, scene, room, monkeypatch):
    gate = threading.Event()
    engine = common.FakeEngine(room[1], package=ext.package, gate=gate)
    monkeypatch.setattr(rec, "load_engine", lambda: engine)
    op, ctx = make_operator(rec), common.fake_context(scene)
    try:
        assert op.invoke(ctx, FakeEvent("NONE")) == {"RUNNING_MODAL"}
        deadline = time.monotonic() + 20
        while not plane_objects() and time.monotonic() < deadline:  # the first fragment appears live
            assert op.modal(ctx, FakeEvent("TIMER")) == {"RUNNING_MODAL"}
            time.sleep(0.01)
        first = [o["plane_id"] for o in plane_objects()]
        assert first == [1, 2, 999]
        assert all(texture_of(o) is None for o in plane_objects())  # live view: untextured until the end
        assert op.modal(ctx, FakeEvent("ESC")) == {"RUNNING_MODAL"}
        assert op._job.cancel_requested
        assert "cancelling" in ctx.workspace.texts[-1]
    finally:
        gate.set()  # let the worker reach its next cancel check
    assert tick_until_done(op, ctx) == {"FINISHED"}  # FINISHED: the kept objects get an undo step
    assert [o["plane_id"] for o in plane_objects()] == first
    assert bpy.data.collections["PlanarRecon room"]["cancelled"]
    assert any("WARNING" in kinds and "cancelled" in msg and "kept 3 planes" in msg for kinds, msg in op.reports)
    op._job.thread.join(5)
    assert not op._job.thread.is_alive()


def test_a_photo_sets_stereo_shows_its_progress_before_the_first_fragment(ext, rec, scene, room, monkeypatch):
    """The engine's work before its first fragment (a photo set's stereo) moves the bar and names
    itself in the status text; the fragments' frames take the bar over when they come."""
    gate = threading.Event()
    told = [("loading the photos", k / 10) for k in range(10)] + \
           [("stereo of the photos", k / 2000) for k in range(1001)]  # 0 ... 0.5 in steps of 0.05 %
    engine = common.FakeEngine(room[1], package=ext.package, preparing=told, preparing_gate=gate)
    monkeypatch.setattr(rec, "load_engine", lambda: engine)
    op, ctx = make_operator(rec), common.fake_context(scene)
    try:
        assert op.invoke(ctx, FakeEvent("NONE")) == {"RUNNING_MODAL"}
        deadline = time.monotonic() + 20
        while "stereo of the photos 50 %" not in (ctx.workspace.texts[-1] or "") and time.monotonic() < deadline:
            assert op.modal(ctx, FakeEvent("TIMER")) == {"RUNNING_MODAL"}
            time.sleep(0.01)
        assert ctx.workspace.texts[-1].startswith("PlanarRecon: room: stereo of the photos 50 %")
        assert ctx.window_manager.planarrecon_run.progress == pytest.approx(0.5)
        assert not plane_objects()
    finally:
        gate.set()
    assert tick_until_done(op, ctx) == {"FINISHED"}
    texts = [t for t in ctx.workspace.texts if t]
    assert any("fragment 3" in t for t in texts), texts
    assert len(plane_objects()) == len(room[1]) and ctx.window_manager.planarrecon_run.progress == pytest.approx(1.0)


def test_progress_before_the_first_fragment_is_sent_once_per_percent(ext, room):
    """The worker's queue gets one Preparing message per whole percent, not one per report."""
    module = common.ext_module("operators.reconstruct")
    config = common.ext_module("core.config").ReconConfig()
    told = [("stereo of the photos", k / 2000) for k in range(2001)]
    engine = common.FakeEngine(room[1], package=ext.package, preparing=told)
    messages = []
    module.produce(engine, str(room[0]), config, emit=messages.append, is_cancelled=lambda: False,
                   bake=False, live_meshes=False)
    preparing = [m for m in messages if isinstance(m, module.Preparing)]
    assert [round(100 * m.fraction) for m in preparing] == list(range(101))
    assert isinstance(messages[0], module.Opened) and isinstance(messages[1], module.Preparing)
    assert isinstance(messages[102], module.FragmentBuilt)  # after every Preparing message
    assert preparing[37].milestone == ("stereo of the photos", 3)


def test_second_escape_stops_waiting_for_a_busy_worker(ext, rec, scene, room, monkeypatch):
    gate = threading.Event()
    engine = common.FakeEngine(room[1], package=ext.package, gate=gate)
    monkeypatch.setattr(rec, "load_engine", lambda: engine)
    op, ctx = make_operator(rec), common.fake_context(scene)
    try:
        op.invoke(ctx, FakeEvent("NONE"))
        assert op.modal(ctx, FakeEvent("ESC")) == {"RUNNING_MODAL"}
        assert op.modal(ctx, FakeEvent("ESC")) == {"FINISHED"}
        assert ("timer_remove",) in ctx.window_manager.calls and ctx.workspace.texts[-1] is None
    finally:
        gate.set()
    op._job.thread.join(10)
    assert not op._job.thread.is_alive()


def test_worker_errors_are_reported(ext, rec, scene, room, monkeypatch, tmp_path):
    engine = common.FakeEngine(room[1], package=ext.package)
    monkeypatch.setattr(rec, "load_engine", lambda: engine)
    op, ctx = make_operator(rec), common.fake_context(scene)
    op.directory = str(tmp_path / "gone")
    assert op.invoke(ctx, FakeEvent("NONE")) == {"RUNNING_MODAL"}
    assert tick_until_done(op, ctx) == {"CANCELLED"}  # nothing was built
    errors = [msg for kinds, msg in op.reports if "ERROR" in kinds]
    assert errors and str(tmp_path / "gone") in errors[0] and "not found" in errors[0]
    assert ctx.workspace.texts[-1] is None and not ctx.window_manager.planarrecon_run.running


def test_blender_cancelling_the_operator_stops_the_worker(ext, rec, scene, room, monkeypatch):
    gate = threading.Event()
    engine = common.FakeEngine(room[1], package=ext.package, gate=gate)
    monkeypatch.setattr(rec, "load_engine", lambda: engine)
    op, ctx = make_operator(rec), common.fake_context(scene)
    op.invoke(ctx, FakeEvent("NONE"))
    op.cancel(ctx)
    gate.set()
    assert op._job.cancel_requested
    op._job.thread.join(10)
    assert not op._job.thread.is_alive()
    assert ("timer_remove",) in ctx.window_manager.calls and ("progress_end",) in ctx.window_manager.calls


def test_headless_invoke_runs_synchronously(ext, scene, room, monkeypatch):
    module = common.ext_module("operators.reconstruct")  # is_headless not patched: background mode
    engine = common.FakeEngine(room[1], package=ext.package)
    monkeypatch.setattr(module, "load_engine", lambda: engine)
    op, ctx = make_operator(module), common.fake_context(scene)
    assert op.invoke(ctx, FakeEvent("NONE")) == {"FINISHED"}
    assert ctx.window_manager.handlers == [] and not any(c[0] == "timer_add" for c in ctx.window_manager.calls)
    assert engine.threads == {threading.main_thread().name}
    assert len(plane_objects()) == len(room[1])
