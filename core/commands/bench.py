"""``planarrecon bench``: speed and quality on held-out synthetic rooms, peers side by side.

The scenes are generated with seeds that were never used while tuning (1000 and
up by default), reconstructed with each backend in its own process (so peak
memory is that run's), scored with the metrics of ``planarrecon eval``, and the
Open3D peers are run on the very surface points our depth backend fused. One
markdown table of medians over the scenes is printed (and written with --out).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenes-dir", default="out/bench/scenes", help="where synth scenes are made and reused")
    parser.add_argument("--work-dir", default="out/bench/runs", help="reconstructions and logs")
    parser.add_argument("--seeds", default="1001,1002,1003", help="comma-separated synth seeds (held out from tuning)")
    parser.add_argument("--frames", type=int, default=120, help="frames per synth scene")
    parser.add_argument("--size", default="640x480", help="synth image size WxH")
    parser.add_argument("--synth-engine", default="cycles", choices=["cycles", "workbench", "preview"],
                        help="colour renderer of the generated scenes (depth and GT are exact with every engine)")
    parser.add_argument("--trajectory", default="walk", choices=["walk", "photos"],
                        help="the synth scenes' camera path: walk (a video, default) or photos (a set of still "
                             "photos, reconstructed with --keyframes photos)")
    parser.add_argument("--backends", default="depth,mvs", help="comma-separated backends to run")
    parser.add_argument("--ablations", action="store_true",
                        help="with the neural backend, also the paper's ablation rows (without the plane branch, "
                             "without the voting branch, without learned tracking)")
    parser.add_argument("--no-peers", action="store_true", help="skip the Open3D peers")
    parser.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    parser.add_argument("--long-frames", type=int, default=0, metavar="N",
                        help="also run the long-sequence check: one N-frame synth room (e.g. 1000) per backend, "
                             "peak memory and ms per keyframe of the first vs the last 10 fragments")
    parser.add_argument("--long-seed", type=int, default=1010, help="seed of the long-sequence room (1010)")
    parser.add_argument("--ui-ticks", metavar="SEQ", default=None,
                        help="also measure the Blender add-on's main-thread milliseconds per modal timer tick while "
                             "it reconstructs SEQ with the real engine (bpy module; e.g. samples/room0)")
    parser.add_argument("--out", metavar="FILE", help="also write the table and the per-scene rows (JSON) here")


def run(args: argparse.Namespace) -> int:
    from dataclasses import asdict

    from ..bench import runner

    scenes_dir, work = Path(args.scenes_dir), Path(args.work_dir)
    scenes_dir.mkdir(parents=True, exist_ok=True)
    work.mkdir(parents=True, exist_ok=True)
    seeds = [int(s) for s in args.seeds.split(",") if s.strip()]  # --seeds '' runs only the long check
    backends = [b.strip() for b in args.backends.split(",") if b.strip()]
    rows = []
    for seed in seeds:
        print(f"scene seed {seed}", flush=True)
        scene = runner.ensure_scene(scenes_dir, seed, args.frames, args.size, work, args.synth_engine,
                                    args.trajectory)
        photo_args = ["--keyframes", "photos"] if args.trajectory == "photos" else []
        for backend in backends:
            row = runner.reconstruct_row(scene, work, backend, args.device, photo_args)
            rows.append(row)
            print(f"  {backend}: {row.metrics or row.note}", flush=True)
            if backend == "depth" and row.metrics and not args.no_peers:
                for peer in runner.peer_rows(scene, work, row):
                    rows.append(peer)
                    print(f"  {peer.method}: {peer.metrics}", flush=True)
            if backend == "neural" and args.ablations:
                for label, extra in runner.NEURAL_ABLATIONS.items():
                    rows.append(runner.reconstruct_row(scene, work, "neural", args.device, extra + photo_args, label))
                    print(f"  {label}: {rows[-1].metrics or rows[-1].note}", flush=True)
    table = runner.median_table(rows) if rows else ""
    long_rows = []
    if args.long_frames > 0:
        print(f"long sequence: seed {args.long_seed}, {args.long_frames} frames", flush=True)
        scene = runner.ensure_scene(scenes_dir, args.long_seed, args.long_frames, args.size, work, args.synth_engine)
        for backend in backends:
            long_rows.append(runner.long_sequence_row(scene, work, backend, args.device))
            print(f"  {backend}: {long_rows[-1]}", flush=True)
        table += ("\n\n" if table else "") + runner.long_sequence_table(long_rows)
    ui_row = None
    if args.ui_ticks:
        from ..bench.ui_ticks import ui_tick_row

        print(f"UI ticks: {args.ui_ticks}", flush=True)
        ui_row = ui_tick_row(Path(args.ui_ticks), work / "ui_ticks")
        table += ("\n\n" if table else "") + (
            "| UI ticks on | ticks | max ms | p95 ms | median ms | ticks over 50 ms | planes | wall s |\n"
            "|---|---|---|---|---|---|---|---|\n"
            f"| {Path(args.ui_ticks).name} | {ui_row['ticks']} | {ui_row['max_ms']:.1f} | {ui_row['p95_ms']:.2f} | "
            f"{ui_row['median_ms']:.2f} | {ui_row['ticks_over_50ms']} | {ui_row['planes']} | {ui_row['wall_s']:.0f} |")
    print()
    print(table)
    if args.out:
        Path(args.out).write_text(json.dumps({"table": table, "rows": [asdict(r) for r in rows],
                                              "long_rows": long_rows, "ui_ticks": ui_row}, indent=1))
    return 0
