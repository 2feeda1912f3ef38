"""The modal operator's main-thread work is incremental: a big result is spread over several timer ticks,
each tick is timed; and the tick benchmark (operators/tick_bench.py) runs with the real engine.

Background mode has no event loop, so the modal tests drive the operator's own invoke()/modal() with fake
TIMER events and a fake context (as tests/test_addon_modal.py); Blender data is real."""

from __future__ import annotations

import dataclasses
import json
import time

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from tests import test_addon_common as common  # noqa: E402
from tests.test_addon_common import FakeEvent  # noqa: E402
# the modal tests' fixtures: ``rec`` (the operator module, interactive) and ``scene`` (this module's
# room imported into a clean scene; ``room`` below resolves for them here)
from tests.test_addon_modal import make_operator, rec, scene  # noqa: E402,F401

N_PLANES = 60


@pytest.fixture(scope="module")
def ext():
    return common.enabled_extension()


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    return common.write_room_sequence(tmp_path_factory.mktemp("seq") / "room", n_frames=8)


def many_quads(quads, n: int) -> list:
    """``n`` textured quads (ids 1..n): the room's faces repeated, each copy shifted a little along its
    normal, with small textures so that the test stays fast."""
    out = []
    for k in range(n):
        q = quads[k % len(quads)]
        shift = 0.01 * (k // len(quads)) * q.normal
        out.append(dataclasses.replace(q, plane_id=k + 1, origin=q.origin + shift,
                                       texture=np.ascontiguousarray(q.texture[::8, ::8])))
    return out


def plane_objects():
    coll = bpy.data.collections.get("PlanarRecon room")
    return [] if coll is None else sorted(coll.objects, key=lambda o: o["plane_id"])


def test_a_big_result_is_applied_over_several_ticks(ext, rec, scene, room, monkeypatch):
    engine = common.FakeEngine(many_quads(room[1], N_PLANES), fragments=3, package=ext.package)
    monkeypatch.setattr(rec, "load_engine", lambda: engine)
    monkeypatch.setattr(rec.ReconstructModal, "tick_budget_s", 0.001)
    op, ctx = make_operator(rec), common.fake_context(scene)
    assert op.invoke(ctx, FakeEvent("NONE")) == {"RUNNING_MODAL"}
    results, objects_seen = [], []
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        results.append(op.modal(ctx, FakeEvent("TIMER")))
        objects_seen.append(len(plane_objects()))
        if results[-1] != {"RUNNING_MODAL"}:
            break
        time.sleep(0.002)
    assert results[-1] == {"FINISHED"}
    assert op.modal(ctx, FakeEvent("MOUSEMOVE")) == {"PASS_THROUGH"}  # not a tick: not timed
    assert len(op.tick_seconds) == len(op.tick_applied) == len(results)
    assert all(s > 0 for s in op.tick_seconds)

    final_per_tick = [a.get("final", 0) for a in op.tick_applied]
    fragment_per_tick = [a.get("fragment", 0) for a in op.tick_applied]
    assert sum(final_per_tick) >= N_PLANES + 1  # one upsert per plane, then tagging the result
    assert max(final_per_tick) < N_PLANES  # no single tick built all the textured planes
    assert sum(1 for n in final_per_tick if n) >= 3
    assert sum(fragment_per_tick) > max(fragment_per_tick)  # the live fragments were spread too
    # the live objects appeared one by one (each fragment adds 20 planes)
    assert len(set(objects_seen)) > 10

    obs = plane_objects()
    assert [o["plane_id"] for o in obs] == list(range(1, N_PLANES + 1))  # the spurious live plane 999 is gone
    images = [next((n.image for n in o.data.materials[0].node_tree.nodes if n.type == "TEX_IMAGE"), None) for o in obs]
    assert all(i is not None and i.packed_file is not None for i in images)
    coll = bpy.data.collections["PlanarRecon room"]
    assert coll["planes"] == N_PLANES and not coll["cancelled"]
    assert any("INFO" in kinds and f"Reconstructed {N_PLANES} planes" in msg for kinds, msg in op.reports)
    assert ctx.window_manager.planarrecon_run.progress == pytest.approx(1.0)
    op._job.thread.join(5)


def test_steps_touch_blender_data_only_when_they_run(ext, rec, scene, room):
    engine = common.FakeEngine(room[1], package=ext.package)
    planes = [engine.plane(q.plane_id) for q in room[1]]
    meshes = engine.build_plane_meshes(planes, None)
    applier = rec.SceneApplier(scene, str(room[0]), None)
    applier.enqueue(rec.Opened(name="room", path=str(room[0]), frames=8, has_depth=True))
    applier.enqueue(rec.FragmentBuilt(fragment_index=0, frames_done=4, frames_total=8, planes=planes, meshes=meshes,
                                      removed=[], map_size=len(planes)))
    applier.enqueue(rec.Done())
    assert applier.pending == 1 + 1 + len(planes) + 1 and "PlanarRecon room" not in bpy.data.collections
    assert applier.run_steps(budget_s=0.0) == {"opened": 1}  # a spent budget still runs one step
    assert "PlanarRecon room" in bpy.data.collections and not plane_objects()
    assert applier.run_steps(budget_s=0.0, min_steps=0) == {}
    ran = applier.run_steps(budget_s=0.0, min_steps=3)
    assert ran == {"fragment": 3} and applier.fragments == 1 and len(plane_objects()) == 2
    assert not applier.done
    assert applier.run_steps() == {"fragment": len(planes) - 2, "done": 1}
    assert applier.done and applier.pending == 0 and len(plane_objects()) == len(planes)


def _engine_present() -> bool:
    import importlib.util

    return all(importlib.util.find_spec(f"planarrecon_blender.{m}") is not None
               for m in ("core.pipeline", "core.mesh.build", "core.texture.bake", "operators.tick_bench"))


@pytest.mark.slow
@pytest.mark.skipif(not _engine_present(), reason="the engine is not complete in this tree")
def test_tick_bench_with_the_real_engine(tmp_path):
    """``python -m planarrecon_blender.operators.tick_bench`` in a child process (it registers the add-on
    itself), through core.bench.ui_ticks; the numbers are only checked for sanity, not for speed."""
    from planarrecon_blender.core.bench.ui_ticks import ui_tick_row

    seq = common.write_room_sequence(tmp_path / "small", n_frames=6, width=80, height=60)[0]
    row = ui_tick_row(seq, tmp_path / "bench", timer_step_s=0.02)
    assert row["result"] == ["FINISHED"] and row["error"] is None
    assert row["planes"] > 0 and row["fragments"] > 0
    assert row["ticks"] > 0 and row["busy_ticks"] > 0
    assert row["max_ms"] >= row["p95_ms"] >= row["median_ms"] > 0
    assert row["worst_tick"]["ms"] == row["max_ms"]
    assert set(row["worst_tick"]["applied"]) <= {"opened", "fragment", "final", "failed", "done"}
    assert row["wall_s"] > 0 and row["peak_mb"] > 0
    assert json.loads((tmp_path / "bench" / "ui_ticks.json").read_text())["ticks"] == row["ticks"]
