"""The benchmark: synthetic rooms not used while tuning, every backend and peer, one table.

Every reconstruction runs in its own process so that its peak memory (max RSS)
is its own. Scenes are generated once into ``scenes_dir`` and reused.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import PlanarReconError

CLI = [sys.executable, "-m", "planarrecon_blender.core.cli"]


@dataclass
class Row:
    """One method on one scene."""

    method: str
    scene: str
    metrics: dict[str, Any]
    ms_per_keyframe: dict[str, float] = field(default_factory=dict)
    peak_mb: float | None = None
    n_planes: int = 0
    n_keyframes: int = 0
    note: str = ""


def run_measured(cmd: list[str], log_path: Path) -> tuple[int, float, float]:
    """Run ``cmd``; returns (exit code, wall seconds, peak RSS in MB of that process)."""
    t0 = time.perf_counter()
    with open(log_path, "wb") as log:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)
        _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    code = os.waitstatus_to_exitcode(status)
    proc.returncode = code
    return code, wall, usage.ru_maxrss / 1024.0  # ru_maxrss is in KiB on Linux


def ensure_scene(scenes_dir: Path, seed: int, frames: int, size: str, log_dir: Path, engine: str = "cycles",
                 trajectory: str = "walk") -> Path:
    """Generate synth scene ``seed`` (colour by ``engine``, camera path ``trajectory``: walk | photos)
    unless it is already there."""
    suffix = ("" if engine == "cycles" else f"_{engine}") + ("" if trajectory == "walk" else f"_{trajectory}")
    scene = scenes_dir / f"seed{seed:04d}_{frames}f_{size}{suffix}"
    if (scene / "gt" / "mesh.ply").exists():
        return scene
    code, wall, _ = run_measured(CLI + ["synth", "--seed", str(seed), "--out", str(scene), "--frames", str(frames),
                                        "--size", size, "--engine", engine, "--trajectory", trajectory],
                                 log_dir / f"synth_{seed}.log")
    if code != 0:
        raise PlanarReconError(f"synth of seed {seed} failed (log: {log_dir / f'synth_{seed}.log'})")
    print(f"  generated {scene.name} in {wall:.0f} s", flush=True)
    return scene


def evaluate(pred_dir: Path, scene: Path) -> dict[str, Any]:
    """The metrics of ``planarrecon eval`` for one prediction folder (observed GT, as the command)."""
    from ..eval.evaluate import evaluate_paths

    return evaluate_paths(pred_dir, scene)


def summarise_metrics(result: dict[str, Any]) -> dict[str, Any]:
    g, s, p = result["geometry"], result["segmentation"], result["per_plane"]
    large = result.get("large_planes") or {}
    return {"F": g["fscore"], "P": g["precision"], "R": g["recall"], "Acc_cm": _cm(g["acc_m"]),
            "Comp_cm": _cm(g["comp_m"]), "VOI": s["voi_bits"], "RI": s["ri"], "SC": s["sc"],
            "plane_chamfer_cm": _cm(p.get("planar_chamfer_m")),
            "large_one_polygon": large.get("ok_fraction"), "large_planes": large.get("n_large"),
            "corner_gaps": (result.get("corner_gaps") or {}).get("gaps")}


def _cm(x):
    return None if x is None else 100.0 * x


#: the neural backend's ablation rows (the paper's Table 4): row label -> reconstruct arguments
NEURAL_ABLATIONS = {"neural w/o plane branch": ["--neural-variant", "no_plane_branch"],
                    "neural w/o voting branch": ["--neural-variant", "no_voting_branch"],
                    "neural w/o learned tracking": ["--no-learned-tracking"]}


def reconstruct_row(scene: Path, out_root: Path, backend: str, device: str, extra: list[str],
                    label: str | None = None) -> Row:
    """Reconstruct ``scene`` with ``backend`` (plus ``extra`` arguments) in a child process, then
    evaluate; the row is called ``label`` (default: the backend)."""
    label = label or backend
    out = out_root / scene.name / label.replace(" ", "_").replace("/", "")
    out.mkdir(parents=True, exist_ok=True)
    cmd = CLI + ["reconstruct", str(scene), "--out", str(out), "--geometry", backend, "--device", device,
                 "--quiet", "--save-surface", "--texture-report"] + extra
    code, wall, peak = run_measured(cmd, out / "reconstruct.log")
    if code != 0:
        return Row(label, scene.name, {}, note=f"failed (exit {code}, see {out / 'reconstruct.log'})")
    info = json.loads((out / "planes.json").read_text())
    timings = info.get("timings", {})
    n_kf = max(1, int(timings.get("keyframes", 0) or 0))
    stages = {k[:-3] if k.endswith("_ms") else k: v / n_kf for k, v in timings.get("stages_ms", {}).items()}
    stages["total"] = float(timings.get("total_ms", wall * 1000.0)) / n_kf
    metrics = summarise_metrics(evaluate(out, scene))
    tq_path = out / "texture_quality.json"
    if tq_path.exists():
        tq = json.loads(tq_path.read_text())
        metrics.update(tex_PSNR_dB=tq.get("psnr_db"), tex_PSNR_exp_dB=tq.get("psnr_exposure_db"), tex_SSIM=tq.get("ssim"),
                       tris_per_plane=tq.get("triangles_per_plane_median"), texturing_s=tq.get("texturing_s"))
    return Row(label, scene.name, metrics, stages, peak, len(info.get("planes", [])), n_kf)


def peer_rows(scene: Path, out_root: Path, ours: Row) -> list[Row]:
    """Open3D peers on the fused surface our depth backend saw (``surface.npz``)."""
    from ..io.export import write_planes_mesh_ply, build_meshes
    from . import peers

    src = out_root / scene.name / ours.method
    surf = np.load(src / "surface.npz")
    points, normals = surf["points"].astype(np.float64), surf["normals"].astype(np.float64)
    rows = []
    for name, fn in (("o3d-seq-ransac", peers.sequential_ransac), ("o3d-planar-patches", peers.planar_patches)):
        planes, seconds = fn(points, normals)
        out = out_root / scene.name / name
        out.mkdir(parents=True, exist_ok=True)
        meshes, _ = build_meshes(planes)
        write_planes_mesh_ply(out / "planes_mesh.ply", meshes)
        ms = {"detect+track": 1000.0 * seconds / max(1, ours.n_keyframes)}
        if name == "o3d-planar-patches" and "fragment" in surf.files:
            # the same detector run the way ours runs: once per fragment, on that fragment's points only
            # (no tracking; a time reference, the quality columns are those of the run on the union)
            frag = surf["fragment"]
            per_fragment_s = sum(fn(points[frag == f], normals[frag == f])[1] for f in np.unique(frag))
            ms["detect per fragment"] = 1000.0 * per_fragment_s / max(1, ours.n_keyframes)
        rows.append(Row(name, scene.name, summarise_metrics(evaluate(out, scene)), ms, None, len(planes),
                        ours.n_keyframes, note=f"on {len(points)} fused surface points of '{ours.method}'"))
    return rows


def median_table(rows: list[Row]) -> str:
    """Markdown table: per method, the median over scenes of every column."""
    methods = list(dict.fromkeys(r.method for r in rows))
    cols = ["F", "P", "R", "Acc_cm", "Comp_cm", "VOI", "RI", "SC", "plane_chamfer_cm", "large_one_polygon",
            "corner_gaps", "tex_PSNR_dB", "tex_PSNR_exp_dB", "tex_SSIM", "tris_per_plane", "texturing_s"]
    stage_cols = list(dict.fromkeys(k for r in rows for k in r.ms_per_keyframe))
    head = ["method", "scenes"] + cols + [f"ms/kf {s}" for s in stage_cols] + ["peak MB", "planes"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for m in methods:
        mine = [r for r in rows if r.method == m and r.metrics]
        if not mine:
            lines.append(f"| {m} | 0 | " + " | ".join("-" for _ in head[2:]) + " |")
            continue

        def med(values):
            values = [v for v in values if v is not None]
            return statistics.median(values) if values else None

        cells = [m, str(len(mine))]
        cells += [_f(med([r.metrics.get(c) for r in mine]), 1 if c == "corner_gaps" else 3) for c in cols]
        cells += [_f(med([r.ms_per_keyframe.get(s) for r in mine]), 1) for s in stage_cols]
        cells += [_f(med([r.peak_mb for r in mine]), 0), _f(med([r.n_planes for r in mine]), 0)]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _f(x, digits: int = 3) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


def long_sequence_row(scene: Path, out_root: Path, backend: str, device: str, n_fragments: int = 10) -> dict[str, Any]:
    """One long reconstruction (no texturing): peak memory and how the cost of a fragment evolves.

    Returns the run's peak RSS (MB), wall seconds, keyframes, fragments, map planes at the end, and the
    engine's milliseconds per keyframe over the first and the last ``n_fragments`` full fragments
    (the tail fragment, which may be shorter, is left out) with their ratio (last / first).
    """
    out = out_root / scene.name / f"{backend}_long"
    out.mkdir(parents=True, exist_ok=True)
    cmd = CLI + ["reconstruct", str(scene), "--out", str(out), "--geometry", backend, "--device", device,
                 "--quiet", "--no-texture"]
    code, wall, peak = run_measured(cmd, out / "reconstruct.log")
    if code != 0:
        return {"scene": scene.name, "backend": backend, "note": f"failed (exit {code}, see {out / 'reconstruct.log'})"}
    timings = json.loads((out / "planes.json").read_text()).get("timings", {})
    frags = timings.get("per_fragment", [])
    full = [f for f in frags if f.get("keyframes", 0) == max((g.get("keyframes", 0) for g in frags), default=0)]

    def ms_per_keyframe(part: list[dict]) -> float | None:
        kf = sum(f["keyframes"] for f in part)
        return sum(f["total_ms"] for f in part) / kf if kf else None

    first, last = ms_per_keyframe(full[:n_fragments]), ms_per_keyframe(full[-n_fragments:])
    return {"scene": scene.name, "backend": backend, "peak_mb": peak, "wall_s": wall,
            "frames": timings.get("frames_read"), "keyframes": timings.get("keyframes"),
            "fragments": timings.get("fragments"), "map_planes": frags[-1].get("map_planes") if frags else 0,
            "first_ms_per_kf": first, "last_ms_per_kf": last,
            "last_over_first": (last / first) if first and last else None, "n_fragments_compared": n_fragments}


def long_sequence_table(rows: list[dict[str, Any]]) -> str:
    """Markdown table of ``long_sequence_row`` results."""
    head = ["scene", "backend", "frames", "keyframes", "fragments", "map planes", "peak MB", "wall s",
            "ms/kf first 10 fragments", "ms/kf last 10", "last / first"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        if "note" in r:
            lines.append(f"| {r['scene']} | {r['backend']} | {r['note']} |" + " |" * (len(head) - 3))
            continue
        lines.append("| " + " | ".join([r["scene"], r["backend"], str(r["frames"]), str(r["keyframes"]),
                                        str(r["fragments"]), str(r["map_planes"]), _f(r["peak_mb"], 0),
                                        _f(r["wall_s"], 0), _f(r["first_ms_per_kf"], 1), _f(r["last_ms_per_kf"], 1),
                                        _f(r["last_over_first"], 2)]) + " |")
    return "\n".join(lines)
