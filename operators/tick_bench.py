"""How long the reconstruct operator holds Blender's main thread per timer tick, with the real engine.

    python -m planarrecon_blender.operators.tick_bench SEQ [--out FILE.json] [--timer-step 0.1]

With the bpy module (background mode: no event loop), this does what Blender's window manager does
for the modal operator: invoke it, then send it a TIMER event every ``--timer-step`` seconds (sleeping
in between, so the worker thread runs as it would behind an idle UI) until it finishes. Blender data
is real; only the window manager (timer, progress, modal handler) and the operator shell are stand-ins.
Prints (and writes, with ``--out``) JSON: ticks, max / p95 / median ms per tick (the time inside the
operator's modal(); ``busy_*``: ticks that applied something), the worst tick and what it applied
("fragment": live planes, "final": textured planes), how late ticks started (``late_*``: sleep overshoot
plus waiting for the worker thread to release the interpreter lock, which Blender's UI would wait for as
well), total wall seconds, planes built.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import bpy

from .reconstruct import ReconstructModal

_PACKAGE = __package__.rsplit(".", 1)[0]


class TimerWindowManager:
    """The few window-manager calls the modal operator makes; holds the add-on's run state."""

    def __init__(self):
        self.planarrecon_run = SimpleNamespace(running=False, progress=0.0, status="")
        self.handlers: list = []

    def event_timer_add(self, step, window=None):
        return object()

    def event_timer_remove(self, timer):
        pass

    def modal_handler_add(self, op):
        self.handlers.append(op)
        return True

    def progress_begin(self, lo, hi):
        pass

    def progress_update(self, value):
        pass

    def progress_end(self):
        pass


def timer_context(scene) -> SimpleNamespace:
    """A context with a window (so the operator runs modal) and no areas to redraw."""
    return SimpleNamespace(scene=scene, window=object(), window_manager=TimerWindowManager(),
                           workspace=None, area=None, screen=None)


class BenchOperator(ReconstructModal):
    """The registered operator's mix-in with plain attributes (Blender makes real operator instances)."""

    def __init__(self):
        self.directory, self.geometry, self.device = "", "AUTO", "CPU"
        self.reports: list[tuple[set, str]] = []

    def report(self, kinds, message):
        self.reports.append((set(kinds), message))


class TimerEvent:
    type = "TIMER"
    value = "NOTHING"


def ensure_registered() -> bool:
    """Register the add-on of this package unless one is registered already; True when this call did."""
    if "planarrecon" in bpy.types.Scene.bl_rna.properties and hasattr(bpy.ops.planarrecon, "import_sequence"):
        return False
    import importlib

    importlib.import_module(_PACKAGE).register()
    return True


def percentile(values: list[float], q: float) -> float:
    """The q-th percentile (0..100) with linear interpolation, as numpy's default."""
    ordered = sorted(values)
    pos = (len(ordered) - 1) * q / 100.0
    lo = int(pos)
    hi = min(lo + 1, len(ordered) - 1)
    return ordered[lo] + (ordered[hi] - ordered[lo]) * (pos - lo)


def run_ticks(sequence: str, timer_step_s: float = 0.1, geometry: str = "AUTO", timeout_s: float = 1800.0) -> dict:
    """Import ``sequence`` into a fresh scene, run the modal reconstruct on timer ticks; the summary dict."""
    bpy.ops.wm.read_homefile(use_empty=True, use_factory_startup=True)
    scene = bpy.context.scene
    bpy.ops.planarrecon.import_sequence(directory=str(sequence), create_cameras=False)
    scene.planarrecon.geometry = geometry
    op, context = BenchOperator(), timer_context(scene)
    started = time.perf_counter()
    result = op.start_modal(context)
    invoke_s = time.perf_counter() - started
    if result != {"RUNNING_MODAL"}:
        raise RuntimeError(f"the operator did not start: {op.reports}")
    next_tick = time.perf_counter() + timer_step_s
    late_s = []  # how late each tick started: sleep overshoot + waiting for the worker to release the GIL
    while result == {"RUNNING_MODAL"}:
        if time.perf_counter() - started > timeout_s:
            op.cancel(context)
            raise RuntimeError(f"no result after {timeout_s:.0f} s")
        time.sleep(max(0.0, next_tick - time.perf_counter()))
        late_s.append(max(0.0, time.perf_counter() - next_tick))
        next_tick = max(next_tick + timer_step_s, time.perf_counter())  # a late tick is not made up for
        result = op.modal(context, TimerEvent())
    wall_s = time.perf_counter() - started
    op._job.thread.join(10.0)
    ms = [1000.0 * s for s in op.tick_seconds]
    worst = max(range(len(ms)), key=ms.__getitem__)
    busy = [m for m, applied in zip(ms, op.tick_applied) if applied]
    return {
        "sequence": str(sequence),
        "result": sorted(result),
        "error": op._applier.error,
        "ticks": len(ms),
        "busy_ticks": len(busy),
        "max_ms": max(ms),
        "p95_ms": percentile(ms, 95),
        "median_ms": statistics.median(ms),
        "busy_median_ms": statistics.median(busy) if busy else 0.0,
        "ticks_over_50ms": sum(m > 50.0 for m in ms),
        "worst_tick": {"index": worst, "ms": ms[worst], "applied": op.tick_applied[worst]},
        "late_max_ms": 1000.0 * max(late_s),
        "late_p95_ms": 1000.0 * percentile(late_s, 95),
        "tick_budget_ms": 1000.0 * op.tick_budget_s,
        "timer_step_s": timer_step_s,
        "invoke_ms": 1000.0 * invoke_s,
        "wall_s": wall_s,
        "fragments": op._applier.fragments,
        "planes": op._applier.plane_count,
    }


def write_json_atomic(path: Path, data: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.partial")
    tmp.write_text(json.dumps(data, indent=2) + "\n")
    os.replace(tmp, path)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m planarrecon_blender.operators.tick_bench",
                                     description="Main-thread ms per timer tick of the modal reconstruct operator")
    parser.add_argument("sequence", help="posed sequence folder (or capture file)")
    parser.add_argument("--out", type=Path, help="also write the JSON here")
    parser.add_argument("--timer-step", type=float, default=0.1, help="seconds between timer ticks (default 0.1)")
    parser.add_argument("--geometry", default="AUTO", choices=("AUTO", "DEPTH", "MVS", "NEURAL"))
    args = parser.parse_args(argv)
    registered = ensure_registered()
    try:
        summary = run_ticks(args.sequence, args.timer_step, args.geometry)
    finally:
        if registered:
            sys.modules[_PACKAGE].unregister()
    if args.out is not None:
        write_json_atomic(args.out, summary)
    print(json.dumps(summary, indent=2), flush=True)
    return 0 if summary["error"] is None and summary["result"] == ["FINISHED"] else 1


if __name__ == "__main__":
    sys.exit(main())
