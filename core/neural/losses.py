"""Training losses of the fragment network (official ``FragNet.compute_loss``; notes Sec. 1.7).

Per level, over the level's voxels:
* occupancy: BCE with logits, positive weight ``1.5 * N_neg / N_pos``;
* on voxels that are occupied and carry a plane label:
  * anchor class: cross-entropy over the anchor normals;
  * residual: smooth-L1 between 20 x the predicted residual of the GT anchor and 20 x the GT residual;
  * distance: L1 between slog(pred) and slog(GT distance / distance_scale_m), slog(x) = sign(x) ln(1 + |x|);
* finest level only, voting: L1 of (pred - GT offset) summed over xyz, averaged over voxels, plus
  the mean of -cos(pred, GT) (PointGroup-style).
Level loss = the sum of its terms (weight 1 each); total = sum over levels of LEVEL_WEIGHTS[l] x level loss.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from .model import LevelOutput

LEVEL_WEIGHTS = (1.0, 0.8, 0.64)
POS_WEIGHT = 1.5


def slog(x: torch.Tensor) -> torch.Tensor:
    """sign(x) * ln(1 + |x|)."""
    return torch.sign(x) * torch.log1p(x.abs())


def level_losses(out: LevelOutput, distance_scale_m: float) -> dict[str, torch.Tensor]:
    """The loss terms of one level (scalars; zero where a term has no voxels)."""
    h, gt = out.heads, out.targets
    dev = h["occ"].device
    occ_gt = gt["occupied"].to(dev).float()
    n_pos = occ_gt.sum()
    n_neg = occ_gt.numel() - n_pos
    pos_weight = POS_WEIGHT * n_neg / n_pos.clamp(min=1.0) if n_pos > 0 else torch.tensor(1.0, device=dev)
    terms = {"occ": F.binary_cross_entropy_with_logits(h["occ"], occ_gt, pos_weight=pos_weight)}
    zero = h["occ"].sum() * 0.0
    m = gt["occupied"].to(dev) & (gt["label"].to(dev) >= 0)
    if bool(m.any()):
        anchor = gt["anchor"].to(dev)[m]
        terms["cls"] = F.cross_entropy(h["cls"][m], anchor)
        res = h["res"][m][torch.arange(len(anchor), device=dev), anchor]
        terms["res"] = F.smooth_l1_loss(20.0 * res, 20.0 * gt["residual"].to(dev)[m])
        terms["dist"] = F.l1_loss(slog(h["dist"][m]), slog(gt["distance_m"].to(dev)[m] / distance_scale_m))
        if "offset" in h:
            pred = h["offset"][m]
            ref = gt["offset_m"].to(dev)[m]
            terms["offset"] = (pred - ref).abs().sum(1).mean()
            cos = F.cosine_similarity(pred, ref, dim=1, eps=1e-6)
            terms["offset_dir"] = -cos.mean()
    else:
        for k in ("cls", "res", "dist") + (("offset", "offset_dir") if "offset" in h else ()):
            terms[k] = zero
    return terms


def total_loss(outputs: list[LevelOutput], distance_scale_m: float) -> tuple[torch.Tensor, dict[str, float]]:
    """Weighted sum over the levels, and every term as a float (``l<level>_<term>``) for logging."""
    total = None
    log: dict[str, float] = {}
    for out in outputs:
        terms = level_losses(out, distance_scale_m)
        level = sum(terms.values())
        total = LEVEL_WEIGHTS[out.level] * level if total is None else total + LEVEL_WEIGHTS[out.level] * level
        for k, v in terms.items():
            log[f"l{out.level}_{k}"] = float(v.detach())
    if total is None:
        raise ValueError("the network produced no level (no voxel was seen by enough views)")
    log["total"] = float(total.detach())
    return total, log
