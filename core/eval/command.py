"""``planarrecon eval PRED GT``: score one reconstruction against one ground truth.

PRED is a reconstruction folder (``planes_mesh.ply``), a synthetic scene folder
(its ``gt/mesh.ply``, so ``planarrecon eval SCENE SCENE`` scores the GT against
itself) or a mesh file; GT is a scene folder with ``gt/mesh.ply``. The metrics
and their protocol are described in ``metrics.py``.

When the GT scene has ``gt/instance/`` masks, ``pose/`` and intrinsics, the GT is
cropped to the surface those frames observed (``visibility.py``); ``--full-gt``
evaluates against the whole GT mesh. The output names the GT set used.
"""

from __future__ import annotations

import argparse
import json
import math


def _positive_float(text: str) -> float:
    value = float(text)
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text!r}")
    return value


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {text!r}")
    return value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("pred", help="prediction: reconstruction folder (planes_mesh.ply), scene folder or .ply file")
    parser.add_argument("gt", help="ground truth: scene folder with gt/mesh.ply, or the .ply file")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    parser.add_argument("--out", metavar="FILE", help="also write the JSON result to FILE")
    parser.add_argument("--threshold", type=_positive_float, default=0.05, help="precision/recall distance in metres (0.05)")
    parser.add_argument("--voxel", type=_positive_float, default=0.02, help="downsampling voxel in metres (0.02)")
    parser.add_argument("--density", type=_positive_float, default=40_000.0,
                        help="surface samples per square metre before downsampling (40000 = 4 per cm2)")
    parser.add_argument("--top-k", type=_positive_int, default=20, help="largest GT planes in the per-plane metrics (20)")
    parser.add_argument("--seed", type=int, default=0, help="sampling seed (0)")
    parser.add_argument("--full-gt", action="store_true",
                        help="evaluate against the whole GT mesh, also surface no frame observed")
    parser.add_argument("--frame-stride", type=_positive_int, default=1,
                        help="use every N-th frame to decide which GT surface was observed (1)")
    parser.add_argument("--max-depth", type=_positive_float, default=None, metavar="METRES",
                        help="count GT surface as observed only within this camera depth (no limit)")


def _fmt(value, scale: float = 1.0, digits: int = 4) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    return f"{value * scale:.{digits}f}"


def _two_columns(label: str, observed, full, scale: float = 1.0, digits: int = 4, unit: str = "") -> str:
    return f"  {label:<8} {_fmt(observed, scale, digits):>8} {_fmt(full, scale, digits):>10}{unit}"


def format_table(result: dict) -> str:
    """A short human-readable table of ``result`` (as returned by ``evaluate_paths``).

    With the observed GT, geometry and segmentation show two columns: the observed
    GT (the result) and the full GT (for comparison).
    """
    g, s, p, c = result["geometry"], result["segmentation"], result["per_plane"], result["counts"]
    lines = [
        f"pred: {result.get('pred_path') or '(none)'}",
        f"gt:   {result.get('gt_path')}",
        f"gt set: {result.get('gt_set_description') or result.get('gt_set', 'full')}",
    ]
    if result["empty_prediction"]:
        lines.append("EMPTY PREDICTION: no planar faces to evaluate")
    if result.get("gt_set") == "observed":
        fg, fs = result["full_gt"]["geometry"], result["full_gt"]["segmentation"]
        lines += [
            f"points  pred {c['pred_points']}  gt {c['gt_points']} observed of {c['gt_points_full']} "
            f"({100 * result['observed_fraction']:.1f}%)   planes  pred {c['pred_planes']}  "
            f"gt {c['gt_planes']} observed of {c['gt_planes_full']}",
            "",
            f"geometry (threshold {g['threshold_m'] * 100:g} cm)   observed GT    full GT",
            _two_columns("Acc", g["acc_m"], fg["acc_m"], 100, 2, " cm   mean pred->gt (both: full GT)"),
            _two_columns("Comp", g["comp_m"], fg["comp_m"], 100, 2, " cm   mean gt->pred"),
            _two_columns("Chamfer", g["chamfer_m"], fg["chamfer_m"], 100, 2, " cm"),
            _two_columns("Prec", g["precision"], fg["precision"], unit="        (both: full GT)"),
            _two_columns("Recall", g["recall"], fg["recall"]),
            _two_columns("F-score", g["fscore"], fg["fscore"]),
            "segmentation (planar GT points)",
            _two_columns("RI", s["ri"], fs["ri"], unit="        higher is better"),
            _two_columns("VOI", s["voi_bits"], fs["voi_bits"], unit="        bits, lower is better"),
            _two_columns("SC", s["sc"], fs["sc"], unit="        higher is better"),
        ]
    else:
        lines += [
            f"points  pred {c['pred_points']}  gt {c['gt_points']}   planes  pred {c['pred_planes']}  gt {c['gt_planes']}",
            "",
            f"geometry (threshold {g['threshold_m'] * 100:g} cm)",
            f"  Acc      {_fmt(g['acc_m'], 100, 2):>8} cm   mean pred->gt",
            f"  Comp     {_fmt(g['comp_m'], 100, 2):>8} cm   mean gt->pred",
            f"  Chamfer  {_fmt(g['chamfer_m'], 100, 2):>8} cm",
            f"  Prec     {_fmt(g['precision']):>8}",
            f"  Recall   {_fmt(g['recall']):>8}",
            f"  F-score  {_fmt(g['fscore']):>8}",
            "segmentation (planar GT points)",
            f"  RI       {_fmt(s['ri']):>8}   higher is better",
            f"  VOI      {_fmt(s['voi_bits']):>8}   bits, lower is better "
            f"(H(G|P) {_fmt(s['h_gt_given_pred_bits'])}, H(P|G) {_fmt(s['h_pred_given_gt_bits'])})",
            f"  SC       {_fmt(s['sc']):>8}   higher is better "
            f"(GT by pred {_fmt(s['sc_gt_covered_by_pred'])}, pred by GT {_fmt(s['sc_pred_covered_by_gt'])})",
        ]
    lines += [
        f"per plane ({p['n_planes']} largest GT planes, of top {p['top_k']})",
        f"  Fidelity {_fmt(p['fidelity_m'], 100, 2):>8} cm   GT plane -> matched pred plane",
        f"  Accuracy {_fmt(p['accuracy_m'], 100, 2):>8} cm   matched pred plane -> GT plane",
        f"  Chamfer  {_fmt(p['planar_chamfer_m'], 100, 2):>8} cm",
    ]
    lp = result.get("large_planes")
    if lp and lp["n_large"]:
        counts = ", ".join(f"{k} {v}" for k, v in lp["status_counts"].items() if v and k != "ok")
        lines.append(f"large planes (> {lp['min_area_m2']:g} m2): {lp['n_ok']} of {lp['n_large']} are one polygon "
                     f"of <= {lp['max_vertices']} vertices" + (f" (not: {counts})" if counts else ""))
    cg = result.get("corner_gaps")
    if cg and cg["pairs"]:
        lines.append(f"corners: {cg['gaps']} of {cg['pairs']} pairs of meeting planes leave a gap over "
                     f"{100 * cg['settings']['gap_m']:g} cm ({cg['gap_area_m2']:.2f} m2 of gap)")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    import sys

    from .evaluate import evaluate_paths
    from .loading import write_json_atomic

    result = evaluate_paths(
        args.pred, args.gt,
        observed_gt=not args.full_gt, frame_stride=args.frame_stride, max_depth_m=args.max_depth,
        density_per_m2=args.density, voxel_m=args.voxel, threshold_m=args.threshold,
        top_k=args.top_k, seed=args.seed,
    )
    text = json.dumps(result, indent=2, allow_nan=False)
    if args.out:
        write_json_atomic(args.out, text + "\n")
    if args.json:
        print(f"gt set: {result['gt_set_description']}", file=sys.stderr)
        print(text)
    else:
        print(format_table(result))
    return 0
