"""UI responsiveness of the Blender add-on: main-thread milliseconds per modal timer tick while the
reconstruct operator runs the real engine (operators/tick_bench.py, in a child process with the bpy module).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from ..errors import PlanarReconError
from .runner import run_measured

TICK_BENCH = [sys.executable, "-m", "planarrecon_blender.operators.tick_bench"]


def ui_tick_row(sequence: Path, out_dir: Path, timer_step_s: float = 0.1) -> dict:
    """Run the tick benchmark on ``sequence``; its JSON (ticks, max_ms, p95_ms, median_ms, worst_tick,
    wall_s, planes, ...) plus ``process_wall_s`` and ``peak_mb`` of the child process.

    Writes ``out_dir/ui_ticks.json`` and ``out_dir/ui_ticks.log``; raises PlanarReconError naming the log
    when the run fails."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    out, log = out_dir / "ui_ticks.json", out_dir / "ui_ticks.log"
    out.unlink(missing_ok=True)
    cmd = TICK_BENCH + [str(sequence), "--out", str(out), "--timer-step", str(timer_step_s)]
    code, wall_s, peak_mb = run_measured(cmd, log)
    if code != 0 or not out.is_file():
        detail = ""
        if out.is_file():
            detail = f": {json.loads(out.read_text()).get('error')}"
        raise PlanarReconError(f"the UI tick benchmark on {sequence} failed (exit {code}{detail}; log: {log})")
    row = json.loads(out.read_text())
    row.update(process_wall_s=wall_s, peak_mb=peak_mb)
    return row
