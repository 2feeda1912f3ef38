"""Training data and training of the learned matcher (core.track.learned).

``collect_problems(scene, backend)`` reconstructs a synthetic scene with the geometric tracker and
records every fragment's matching problem (``MatchInputs``), labelled with ground truth: a plane's
id is the majority ground-truth plane id of its support points (nearest GT sample within 5 cm),
0 when no id holds half of them. A fragment plane's positive is the candidate with its id and the
largest overlap (one per candidate: the larger fragment plane wins; the others are pieces).

``train_matcher(problems)`` fits :class:`learned.PlaneMatcher` with SuperGlue's loss (negative
log of the Sinkhorn probability of the true matches and of the dustbins of the unmatched planes)
plus a binary loss on every pair's score against the dustbin (same id or not, which is what lets
pieces join).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from scipy.spatial import cKDTree

from .learned import MatchInputs, PlaneMatcher, decide, tensors
from .matching import assign

#: support points farther than this from every GT sample get no id, metres
LABEL_DISTANCE_M = 0.05


@dataclass
class Problem:
    """One labelled matching problem: network inputs, the GT id per plane and the true pairs."""

    f_desc: torch.Tensor
    c_desc: torch.Tensor
    pairs: torch.Tensor
    f_gt: np.ndarray
    c_gt: np.ndarray
    match: np.ndarray      # (P,) positive candidate column or -1
    same: np.ndarray       # (P, C) bool: same GT id (> 0)
    geometric: np.ndarray  # (P,) the geometric rule's column or -1
    scene: str = ""


class _Recorder:
    """A matcher that decides like the geometric rule and keeps every problem it saw."""

    wants_points = True

    def __init__(self):
        self.problems: list[MatchInputs] = []

    def assign(self, inp: MatchInputs):
        self.problems.append(inp)
        return assign(np.where(inp.feasible, inp.cost, 1e6), inp.feasible)


def majority_ids(points: list[np.ndarray], gt_tree: cKDTree, gt_labels: np.ndarray) -> np.ndarray:
    """Per point set: the GT plane id held by at least half of its points (nearest GT sample within
    ``LABEL_DISTANCE_M``), else 0."""
    out = np.zeros(len(points), np.int64)
    for k, pts in enumerate(points):
        if len(pts) == 0:
            continue
        d, idx = gt_tree.query(pts, distance_upper_bound=LABEL_DISTANCE_M)
        ids = np.where(np.isfinite(d), gt_labels[np.minimum(idx, len(gt_labels) - 1)], 0)
        vals, counts = np.unique(ids, return_counts=True)
        j = int(np.argmax(counts))
        if vals[j] > 0 and counts[j] >= 0.5 * len(pts):
            out[k] = int(vals[j])
    return out


def label_problem(inp: MatchInputs, gt_tree: cKDTree, gt_labels: np.ndarray, scene: str = "") -> Problem:
    f_gt = majority_ids(inp.f_points, gt_tree, gt_labels)
    c_gt = majority_ids(inp.c_points, gt_tree, gt_labels)
    same = (f_gt[:, None] == c_gt[None, :]) & (f_gt[:, None] > 0)
    ov = np.where(same, inp.overlap_voxels, -1.0)
    match = np.where(same.any(1), ov.argmax(1), -1)
    # one fragment plane per candidate: the largest keeps it, the others are pieces (dustbin rows)
    order = np.argsort(-inp.f_voxels, kind="stable")
    used: set[int] = set()
    for i in order:
        j = int(match[i])
        if j >= 0:
            if j in used:
                match[i] = -1
            used.add(j)
    fd, cd, pairs = tensors(inp)
    geometric, _ = assign(np.where(inp.feasible, inp.cost, 1e6), inp.feasible)
    return Problem(fd, cd, pairs, f_gt, c_gt, match, same, geometric, scene)


def collect_problems(scene_dir: str | Path, geometry: str = "depth", max_frames: int | None = None,
                     log: Callable[[str], None] | None = None) -> list[Problem]:
    """Reconstruct a synth scene (geometric tracking) and return its labelled matching problems
    (fragments with at least one candidate)."""
    from ..config import ReconConfig
    from ..eval.evaluate import sample_ground_truth
    from ..eval.loading import load_ground_truth
    from ..io.scannet import open_scannet_sequence
    from ..pipeline import Reconstructor
    from .plane_map import PlaneMap

    scene_dir = Path(scene_dir)
    cfg = ReconConfig(geometry=geometry, max_frames=max_frames)
    recorder = _Recorder()
    plane_map = PlaneMap(cfg.voxel_size_m, cfg.track)
    plane_map.matcher = recorder
    rec = Reconstructor(cfg, plane_map=plane_map)
    for _ in rec.run(open_scannet_sequence(scene_dir, estimate_up=False)):
        pass
    _, gt_points, gt_labels, _ = sample_ground_truth(load_ground_truth(scene_dir), 400.0, 0.02, 0)
    tree = cKDTree(gt_points)
    out = [label_problem(p, tree, np.asarray(gt_labels), scene_dir.name) for p in recorder.problems
           if p.overlap_voxels.shape[1] > 0]
    if log is not None:
        pos = sum(int((p.match >= 0).sum()) for p in out)
        log(f"{scene_dir.name} ({geometry}): {len(out)} problems, {pos} true matches")
    return out


def problem_loss(model: PlaneMatcher, pr: Problem) -> torch.Tensor:
    logp, scores = model.log_assignment(pr.f_desc, pr.c_desc, pr.pairs)
    p, c = scores.shape
    rows = np.arange(p)
    m = pr.match
    terms = [logp[rows[m >= 0], m[m >= 0]], logp[rows[m < 0], c]]
    matched_cols = np.zeros(c, bool)
    matched_cols[m[m >= 0]] = True
    terms.append(logp[p, np.nonzero(~matched_cols)[0]])
    nll = -torch.cat(terms).mean()
    bce = torch.nn.functional.binary_cross_entropy_with_logits(
        scores - model.dustbin, torch.as_tensor(pr.same, dtype=torch.float32))
    return nll + bce


def train_matcher(problems: list[Problem], steps: int = 3000, seed: int = 0, lr: float = 3e-3,
                  log: Callable[[str], None] | None = None) -> PlaneMatcher:
    """Fit a PlaneMatcher on labelled problems (one problem per step, seeded order; Adam, lr halved
    at 60 % and 85 % of the steps)."""
    torch.manual_seed(seed)
    model = PlaneMatcher()
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.MultiStepLR(opt, [int(0.6 * steps), int(0.85 * steps)], 0.5)
    rng = np.random.default_rng(seed)
    running = 0.0
    for step in range(steps):
        pr = problems[int(rng.integers(len(problems)))]
        loss = problem_loss(model, pr)
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 5.0)
        opt.step()
        sched.step()
        running += float(loss.detach())
        if log is not None and (step + 1) % 500 == 0:
            log(f"step {step + 1}: loss {running / 500:.4f}")
            running = 0.0
    return model.eval()


def match_accuracy(decisions: Callable[[Problem], np.ndarray], problems: list[Problem]) -> dict:
    """Pair decisions against ground truth over problems: ``decisions(problem) -> column (P,)``.
    A fragment plane's decision is right when it joins a candidate of its GT id, or joins none
    when no candidate has its id. Returns precision and recall of the joins, and accuracy."""
    tp = fp = fn = right = total = 0
    for pr in problems:
        col = decisions(pr)
        has = pr.same.any(1)
        joined = col >= 0
        ok = np.zeros(len(col), bool)
        ok[joined] = pr.same[np.nonzero(joined)[0], col[joined]]
        tp += int(ok.sum())
        fp += int((joined & ~ok).sum())
        fn += int((~joined & has).sum())
        right += int(ok.sum() + (~joined & ~has).sum())
        total += len(col)
    return {"precision": tp / max(tp + fp, 1), "recall": tp / max(tp + fn, 1), "accuracy": right / max(total, 1),
            "decisions": total}


def learned_decisions(model: PlaneMatcher, match_probability: float = 0.2) -> Callable[[Problem], np.ndarray]:
    """``decisions`` for ``match_accuracy``: the columns the matcher ``model`` chooses."""

    def run(pr: Problem) -> np.ndarray:
        with torch.no_grad():
            logp, scores = model.log_assignment(pr.f_desc, pr.c_desc, pr.pairs)
        return decide(logp, scores, model.dustbin, match_probability)[0]

    return run
