"""Learned tracking: attention over plane descriptors and Sinkhorn with a dustbin (PlanarRecon, Sec. 3.4).

The map's matching (``core.track.plane_map``) finds the candidate map planes of a fragment through
the global voxel hash (so the work stays local) and describes every (fragment plane, candidate)
pair: voxel overlap, angle, offset, centroid distance, sizes (``pair_features``). The geometric
rule gates and costs those numbers by hand; :class:`PlaneMatcher` learns the decision instead:

* each plane gets a descriptor (``plane_descriptors``: how vertical it is, its size, how often
  the map saw it), embedded by an MLP;
* one self-attention layer within the fragment's planes and within the candidates, one
  cross-attention layer between them (so a plane's score knows its competitors);
* a pair MLP over both embeddings and the pair's features gives a score per pair; a learned
  dustbin score stands for "no match"; log-domain Sinkhorn normalises the (P + 1) x (C + 1) matrix
  into assignment probabilities (SuperGlue's optimal-transport layer, as the paper).

One-to-one matches are the mutual best pairs with probability above ``match_probability``; a
further fragment plane joins its best candidate when that pair's score beats the dustbin (a plane
the fragment saw in pieces), as the geometric rule lets pieces join their cheapest candidate.

Trained (``core.track.learned_train``) on the matching problems of reconstructions of synthetic
rooms, labelled with the rooms' ground-truth plane ids. Weights are small (tens of KB) and ship as
``weights/plane_matcher.pt`` next to this module.
"""

from __future__ import annotations

import pickle
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from ..errors import InputError

SHIPPED_MATCHER = Path(__file__).resolve().parent / "weights" / "plane_matcher.pt"
#: pair feature channels of ``pair_features``
N_PAIR_FEATURES = 13
#: plane descriptor channels of ``plane_descriptors``
N_DESCRIPTOR = 4


@dataclass
class MatchInputs:
    """One fragment's matching problem. Fragment planes (P) and candidate map planes (C), world frame.

    normals (., 3) unit; offsets (.,) metres (``n . x + d = 0``); voxels (.,) support voxels;
    centroids (., 3) metres (mean support point); c_seen (C,) fragments that saw each candidate;
    overlap_voxels (P, C): fragment voxels with the candidate in their 27-neighbourhood;
    offset_m (P, C): their mean signed distance to the candidate plane; feasible / cost (P, C):
    the geometric rule's gates and cost (``matching.match_cost``).
    """

    f_normals: np.ndarray
    f_offsets: np.ndarray
    f_voxels: np.ndarray
    f_centroids: np.ndarray
    c_normals: np.ndarray
    c_offsets: np.ndarray
    c_voxels: np.ndarray
    c_centroids: np.ndarray
    c_seen: np.ndarray
    overlap_voxels: np.ndarray
    offset_m: np.ndarray
    feasible: np.ndarray
    cost: np.ndarray
    #: only for matchers that ask for them (``wants_points``; training data): support points per plane
    f_points: list | None = None
    c_points: list | None = None


def plane_descriptors(normals: np.ndarray, voxels: np.ndarray, seen: np.ndarray | None = None) -> np.ndarray:
    """(N, 4) float32: |n_z| (0 wall .. 1 floor), log size, log fragments seen (0 for fragment
    planes), and 1 for map planes / 0 for fragment planes. Invariant to yaw and translation."""
    n = len(normals)
    is_map = seen is not None
    seen = np.zeros(n) if seen is None else np.asarray(seen, np.float64)
    return np.column_stack([np.abs(normals[:, 2]), np.log1p(voxels) / 5.0, np.log1p(seen) / 2.0,
                            np.full(n, float(is_map))]).astype(np.float32)


def pair_features(inp: MatchInputs) -> np.ndarray:
    """(P, C, 13) float32 per pair, scaled to about unit range: overlap over the smaller, the
    fragment and the candidate plane; has-overlap flag; normal cosine; angle / 20 deg; |offset| and
    signed offset / 8 cm; fragment centroid's distance to the candidate plane / 10 cm; centroid
    distance / 1 m; log size ratio; geometric feasibility; geometric cost (clipped to 3)."""
    ov = inp.overlap_voxels.astype(np.float64)
    fv = np.maximum(inp.f_voxels.astype(np.float64), 1.0)[:, None]
    cv = np.maximum(inp.c_voxels.astype(np.float64), 1.0)[None, :]
    cos = np.clip(inp.f_normals @ inp.c_normals.T, -1.0, 1.0)
    angle = np.degrees(np.arccos(cos))
    to_plane = np.abs(inp.f_centroids @ inp.c_normals.T + inp.c_offsets[None, :])
    dist = np.linalg.norm(inp.f_centroids[:, None, :] - inp.c_centroids[None, :, :], axis=2)
    feats = [np.clip(ov / np.minimum(fv, cv), 0, 1), np.clip(ov / fv, 0, 1), np.clip(ov / cv, 0, 1),
             (ov > 0).astype(np.float64), cos, angle / 20.0, np.abs(inp.offset_m) / 0.08,
             np.clip(inp.offset_m / 0.08, -5, 5), np.minimum(to_plane / 0.1, 10.0), np.log1p(dist),
             np.log(fv / cv) / 3.0, inp.feasible.astype(np.float64), np.minimum(inp.cost, 3.0)]
    return np.stack(feats, axis=2).astype(np.float32)


def log_sinkhorn(scores: torch.Tensor, dustbin: torch.Tensor, iterations: int = 20) -> torch.Tensor:
    """Log assignment probabilities (P + 1, C + 1) of scores (P, C) with a dustbin row and column
    of score ``dustbin`` (SuperGlue's optimal transport: every real plane has mass 1, the dustbins
    take the rest)."""
    p, c = scores.shape
    z = torch.cat([torch.cat([scores, dustbin.expand(p, 1)], 1), dustbin.expand(1, c + 1)], 0)
    norm = -np.log(p + c)
    log_mu = torch.cat([torch.full((p,), norm), torch.tensor([np.log(c) + norm])]).to(z)
    log_nu = torch.cat([torch.full((c,), norm), torch.tensor([np.log(p) + norm])]).to(z)
    u, v = torch.zeros_like(log_mu), torch.zeros_like(log_nu)
    for _ in range(iterations):
        u = log_mu - torch.logsumexp(z + v[None, :], dim=1)
        v = log_nu - torch.logsumexp(z + u[:, None], dim=0)
    return z + u[:, None] + v[None, :] - norm


class PlaneMatcher(nn.Module):
    """Scores (P, C) of fragment planes against candidate map planes, and the dustbin score."""

    def __init__(self, width: int = 32, heads: int = 2, sinkhorn_iterations: int = 20):
        super().__init__()
        self.width = width
        self.sinkhorn_iterations = sinkhorn_iterations
        self.embed = nn.Sequential(nn.Linear(N_DESCRIPTOR, width), nn.ReLU(), nn.Linear(width, width))
        self.self_attn = nn.MultiheadAttention(width, heads, batch_first=True)
        self.cross_attn = nn.MultiheadAttention(width, heads, batch_first=True)
        self.norm1, self.norm2 = nn.LayerNorm(width), nn.LayerNorm(width)
        self.pair = nn.Sequential(nn.Linear(2 * width + N_PAIR_FEATURES, 64), nn.ReLU(),
                                  nn.Linear(64, 32), nn.ReLU(), nn.Linear(32, 1))
        self.dustbin = nn.Parameter(torch.tensor(0.0))

    def forward(self, f_desc: torch.Tensor, c_desc: torch.Tensor, pairs: torch.Tensor) -> torch.Tensor:
        """f_desc (P, 4), c_desc (C, 4), pairs (P, C, 13) -> scores (P, C)."""
        p = f_desc.shape[0]
        x = self.embed(torch.cat([f_desc, c_desc], 0))[None]                    # (1, P + C, W)
        # self-attention within each set (a block mask keeps fragment and map planes apart)
        group = torch.cat([torch.zeros(p, dtype=torch.bool), torch.ones(len(c_desc), dtype=torch.bool)])
        same = group[:, None] == group[None, :]
        x = self.norm1(x + self.self_attn(x, x, x, attn_mask=~same)[0])
        x = self.norm2(x + self.cross_attn(x, x, x, attn_mask=same)[0])         # ... then across
        f, c = x[0, :p], x[0, p:]
        grid = torch.cat([f[:, None, :].expand(-1, len(c), -1), c[None, :, :].expand(p, -1, -1), pairs], 2)
        return self.pair(grid)[..., 0]

    def log_assignment(self, f_desc, c_desc, pairs) -> tuple[torch.Tensor, torch.Tensor]:
        """(log P (P + 1, C + 1) after Sinkhorn, raw scores (P, C))."""
        scores = self.forward(f_desc, c_desc, pairs)
        return log_sinkhorn(scores, self.dustbin, self.sinkhorn_iterations), scores


def tensors(inp: MatchInputs) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The network inputs of a matching problem."""
    return (torch.as_tensor(plane_descriptors(inp.f_normals, inp.f_voxels)),
            torch.as_tensor(plane_descriptors(inp.c_normals, inp.c_voxels, inp.c_seen)),
            torch.as_tensor(pair_features(inp)))


class LearnedMatcher:
    """The map's learned assignment: ``assign(inputs) -> (column (P,), primary (P,))`` as
    ``matching.assign`` returns (candidate column or -1; chosen one-to-one)."""

    def __init__(self, model: PlaneMatcher, match_probability: float = 0.2):
        self.model = model.eval()
        self.match_probability = float(match_probability)

    @classmethod
    def load(cls, path: str | Path | None = None) -> "LearnedMatcher":
        path = Path(path) if path is not None else SHIPPED_MATCHER
        try:
            ck = torch.load(path, map_location="cpu", weights_only=False)
            model = PlaneMatcher(**ck["config"])
            model.load_state_dict(ck["state_dict"])
        except (OSError, KeyError, RuntimeError, TypeError, ValueError, EOFError, pickle.UnpicklingError) as exc:
            raise InputError(f"not a plane matcher weights file ({exc})", path) from exc
        return cls(model, float(ck.get("match_probability", 0.2)))

    @torch.no_grad()
    def assign(self, inp: MatchInputs) -> tuple[np.ndarray, np.ndarray]:
        p, c = inp.overlap_voxels.shape
        if p == 0 or c == 0:
            return np.full(p, -1, np.int64), np.zeros(p, bool)
        logp, scores = self.model.log_assignment(*tensors(inp))
        return decide(logp, scores, self.model.dustbin, self.match_probability)


def decide(logp: torch.Tensor, scores: torch.Tensor, dustbin: torch.Tensor,
           match_probability: float = 0.2) -> tuple[np.ndarray, np.ndarray]:
    """(column (P,) or -1, primary (P,)) from the Sinkhorn log probabilities (P + 1, C + 1) and
    the raw scores (P, C): mutual best pairs above ``match_probability``, then pieces whose pair
    score beats the dustbin."""
    p, c = scores.shape
    column = np.full(p, -1, np.int64)
    primary = np.zeros(p, bool)
    if p == 0 or c == 0:
        return column, primary
    prob = logp[:p, :c].exp().detach().numpy()
    best_c = prob.argmax(1)
    best_p = prob.argmax(0)
    ok = (best_p[best_c] == np.arange(p)) & (prob[np.arange(p), best_c] > match_probability)
    column[ok] = best_c[ok]
    primary[ok] = True
    s = (scores - dustbin).detach().numpy()
    rest = (column < 0) & (s.max(1) > 0)
    column[rest] = s[rest].argmax(1)
    return column, primary


def save_matcher(path: str | Path, model: PlaneMatcher, info: dict | None = None,
                 match_probability: float = 0.2) -> Path:
    """Write the matcher's weights (config, state dict, threshold, info) atomically."""
    import io

    from ..io.atomic import write_bytes_atomic

    buf = io.BytesIO()
    torch.save({"format": "planarrecon-plane-matcher", "config": {"width": model.width,
                "heads": model.self_attn.num_heads, "sinkhorn_iterations": model.sinkhorn_iterations},
                "state_dict": model.state_dict(), "match_probability": match_probability, "info": info or {}}, buf)
    return write_bytes_atomic(path, buf.getvalue())
