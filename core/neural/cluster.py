"""Mean-shift clustering of per-voxel plane predictions into plane instances (paper Sec. 3.1,
"Voxel Clustering"; official bin mean-shift in the notes, Sec. 1.8).

Each voxel contributes the 6-D feature ``[normal / normal_bandwidth, vote / position_bandwidth]``
(unit normal, and the voxel shifted by its predicted centroid offset, metres), so the kernel has
bandwidth 1 in that space. Differences from the official code: the scales are fixed (not the
per-fragment range, which blows up noise in fragments that see one plane), the seeds are a
deterministic sample of the voxels (not a 5^6 bin grid), and every random choice uses a fixed
seed, so the same input gives the same clusters.

Steps, all vectorised (torch): sample up to ``max_points`` voxels and ``max_seeds`` seeds; shift
the seeds ``iterations`` times with a Gaussian kernel weighted by occupancy probability; drop seeds
with little kernel mass; merge converged seeds closer than ``merge_radius`` (connected components);
assign every voxel to its nearest mode, unassigned beyond ``assign_radius``; drop clusters under
``min_voxels``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch


@dataclass
class MeanShiftConfig:
    #: kernel scale of the normal part (unit vectors; 0.3 ~ 17 degrees)
    normal_bandwidth: float = 0.3
    #: kernel scale of the shifted position part, metres
    position_bandwidth: float = 0.3
    max_points: int = 3000
    max_seeds: int = 400
    iterations: int = 10
    #: seeds whose weighted kernel mass (sum of exp(-d^2 / 2) * weight) is below this are dropped
    min_seed_mass: float = 3.0
    #: converged seeds closer than this (scaled units) are one mode
    merge_radius: float = 0.5
    #: voxels farther than this from every mode (scaled units) stay unassigned
    assign_radius: float = 1.5
    #: smallest cluster kept, voxels
    min_voxels: int = 20
    seed: int = 0


def mean_shift(features: torch.Tensor, weights: torch.Tensor, cfg: MeanShiftConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """Cluster points (N, D) already divided by their bandwidths (kernel sigma 1), weights (N,) >= 0.

    Returns (labels (N,) int64, -1 = unassigned, consecutive from 0 by decreasing size;
    modes (K, D) in the same scaled units).
    """
    n = features.shape[0]
    dev = features.device
    empty = (torch.full((n,), -1, dtype=torch.int64, device=dev), features.new_zeros(0, features.shape[1]))
    if n == 0:
        return empty
    x = features.float()
    w = weights.float().clamp(min=0)
    gen = torch.Generator(device="cpu").manual_seed(cfg.seed)
    pick = torch.randperm(n, generator=gen)[: cfg.max_points].to(dev)
    px, pw = x[pick], w[pick]
    mass_scale = n / len(pick)                     # masses count all voxels, not only the sample
    seeds = px[torch.randperm(len(pick), generator=gen)[: cfg.max_seeds].to(dev)].clone()
    for _ in range(cfg.iterations):
        k = torch.exp(-0.5 * torch.cdist(seeds, px).pow(2)) * pw[None]
        seeds = (k @ px) / k.sum(1, keepdim=True).clamp(min=1e-12)
    mass = (torch.exp(-0.5 * torch.cdist(seeds, px).pow(2)) * pw[None]).sum(1) * mass_scale
    seeds, mass = seeds[mass >= cfg.min_seed_mass], mass[mass >= cfg.min_seed_mass]
    if len(seeds) == 0:
        return empty
    # merge converged seeds: connected components of the "closer than merge_radius" graph
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    close = (torch.cdist(seeds, seeds) < cfg.merge_radius).cpu().numpy()
    _, comp = connected_components(coo_matrix(close), directed=False)
    comp_t = torch.as_tensor(comp, dtype=torch.int64, device=dev)
    n_modes = int(comp.max()) + 1
    msum = torch.zeros(n_modes, device=dev).index_add_(0, comp_t, mass)
    modes = torch.zeros(n_modes, x.shape[1], device=dev).index_add_(0, comp_t, seeds * mass[:, None])
    modes = modes / msum[:, None].clamp(min=1e-12)
    # assign every voxel to its nearest mode (chunked: N can be large)
    labels = torch.empty(n, dtype=torch.int64, device=dev)
    for s in range(0, n, 65536):
        d = torch.cdist(x[s:s + 65536], modes)
        dmin, arg = d.min(1)
        labels[s:s + 65536] = torch.where(dmin <= cfg.assign_radius, arg, torch.full_like(arg, -1))
    # order clusters by size, drop small ones
    counts = torch.bincount(labels[labels >= 0], minlength=n_modes)
    order = torch.argsort(counts, descending=True)
    keep = order[counts[order] >= cfg.min_voxels]
    remap = torch.full((n_modes,), -1, dtype=torch.int64, device=dev)
    remap[keep] = torch.arange(len(keep), device=dev)
    labels = torch.where(labels >= 0, remap[labels.clamp(min=0)], labels)
    return labels, modes[keep]


def cluster_voxels(normals: torch.Tensor, votes: torch.Tensor, weights: torch.Tensor,
                   cfg: MeanShiftConfig | None = None) -> torch.Tensor:
    """Plane instance labels (N,) (-1 = none) of voxels with unit normals (N, 3), centroid votes
    (N, 3) metres and weights (N,) (occupancy probabilities)."""
    cfg = cfg or MeanShiftConfig()
    feats = torch.cat([normals / cfg.normal_bandwidth, votes / cfg.position_bandwidth], 1)
    labels, _ = mean_shift(feats, weights, cfg)
    return labels


def fit_cluster_planes(points: np.ndarray, normals: np.ndarray, labels: np.ndarray,
                       weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per cluster k = 0..K-1: unit normal (K, 3) = normalised weighted mean of the members' normals,
    offset (K,) = -weighted median of ``normal . point`` over the members (``n . x + d = 0``)."""
    K = int(labels.max()) + 1 if len(labels) and labels.max() >= 0 else 0
    out_n = np.zeros((K, 3))
    out_d = np.zeros(K)
    m = labels >= 0
    lab, pts, nrm, w = labels[m], points[m], normals[m], weights[m]
    for ax in range(3):
        out_n[:, ax] = np.bincount(lab, weights=nrm[:, ax] * w, minlength=K)
    out_n /= np.maximum(np.linalg.norm(out_n, axis=1, keepdims=True), 1e-12)
    proj = -(pts * out_n[lab]).sum(1)
    order = np.lexsort((proj, lab))
    lab_s, proj_s, w_s = lab[order], proj[order], w[order]
    cw = np.cumsum(w_s)
    starts = np.searchsorted(lab_s, np.arange(K))
    ends = np.searchsorted(lab_s, np.arange(K), side="right")
    before = np.where(starts > 0, cw[np.maximum(starts - 1, 0)], 0.0)
    half = before + 0.5 * (cw[np.maximum(ends - 1, 0)] - before)
    med_idx = np.searchsorted(cw, half)                         # first member past half the weight
    med_idx = np.clip(med_idx, starts, np.maximum(ends - 1, starts))
    out_d = proj_s[med_idx] if K else out_d
    return out_n, out_d
