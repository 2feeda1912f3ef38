"""Surface points from a sparse TSDF volume: what fragment plane detection consumes.

For every voxel near the zero crossing, the TSDF gradient is taken by central
differences over the six axis neighbours (found through a sorted-key lookup, no
Python loop over voxels; one-sided where only one neighbour is usable, and with a
truncated neighbour where none is: surfaces seen at grazing angles have a projective
band thinner than a voxel). The voxel's
grid point is moved onto the surface by one Newton step along the gradient,
``p = x - f(x) grad f / |grad f|^2`` with f the signed distance in metres (exact for
a planar field, also where the projective TSDF is stretched), and kept when that
step is at most ``max_step_voxels`` voxels long. The normal is the unit gradient,
pointing from behind the surface towards the observed free space.
"""

from __future__ import annotations

import numpy as np
import torch

from .tsdf import AXIS_STRIDES, SparseVolume, pack_coords

#: neighbours with |tsdf| at or above this are truncated and unusable for gradients
_TRUNCATED = 0.999


def _lookup(sorted_keys: torch.Tensor, query: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Index into ``sorted_keys`` of each query key and whether it was found."""
    idx = torch.searchsorted(sorted_keys, query)
    idx_c = torch.clamp(idx, max=max(sorted_keys.numel() - 1, 0))
    found = (idx < sorted_keys.numel()) & (sorted_keys[idx_c] == query)
    return idx_c, found


def surface_points(volume: SparseVolume, device: str | torch.device = "cpu", max_step_voxels: float = 0.5,
                   min_weight: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points on the zero level set of the volume, with normals and fusion weights.

    Returns points (N, 3) float32 world metres, normals (N, 3) float32 unit vectors
    (towards free space), weights (N,) float32 (the voxel's observation count).
    About one point per voxel-sized patch of surface (``max_step_voxels`` = 0.5 keeps a
    slab one voxel thick around the surface).
    """
    empty = (np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32), np.zeros(0, np.float32))
    if volume.is_empty:
        return empty
    dev = torch.device(device)
    vs = float(volume.voxel_size_m)
    trunc = float(volume.truncation_m)
    coords = torch.as_tensor(volume.coords, dtype=torch.int64, device=dev)
    tsdf = torch.as_tensor(volume.tsdf, dtype=torch.float32, device=dev)
    weight = torch.as_tensor(volume.weight, dtype=torch.float32, device=dev)

    keys = pack_coords(coords)
    keys, order = torch.sort(keys)
    coords, tsdf, weight = coords[order], tsdf[order], weight[order]
    observed = weight >= min_weight
    usable = observed & (tsdf.abs() < _TRUNCATED)

    # candidates: usable voxels whose own distance is under one voxel (cheap pre-filter)
    sdf_m = tsdf * trunc
    cand = torch.nonzero(usable & (sdf_m.abs() < vs * 1.5), as_tuple=True)[0]
    if cand.numel() == 0:
        return empty
    ck, f0 = keys[cand], sdf_m[cand]

    grad = torch.zeros(cand.numel(), 3, dtype=torch.float32, device=dev)
    ok = torch.ones(cand.numel(), dtype=torch.bool, device=dev)
    for axis, stride in enumerate(AXIS_STRIDES):
        ip, fp = _lookup(keys, ck + stride)
        im, fm = _lookup(keys, ck - stride)
        # truncated neighbours (observed, |tsdf| = 1) are a fallback for a one-sided difference: where the
        # surface is seen at a grazing angle the projective band is thinner than a voxel across it
        tp = fp & observed[ip] & ~usable[ip]
        tm = fm & observed[im] & ~usable[im]
        fp = fp & usable[ip]
        fm = fm & usable[im]
        sp, sm = sdf_m[ip], sdf_m[im]
        central = (sp - sm) / (2 * vs)
        forward = (sp - f0) / vs
        backward = (f0 - sm) / vs
        g = torch.where(fp & fm, central, torch.where(fp, forward, backward))
        fallback = ~(fp | fm)
        g = torch.where(fallback & tp, forward, torch.where(fallback & tm, backward, g))
        grad[:, axis] = g
        ok &= fp | fm | tp | tm

    gnorm2 = (grad * grad).sum(dim=1)
    ok &= gnorm2 > 1e-4
    gnorm2 = torch.clamp(gnorm2, min=1e-12)
    step = -(f0 / gnorm2)[:, None] * grad  # metres
    ok &= torch.linalg.norm(step, dim=1) <= max_step_voxels * vs

    pts = coords[cand].to(torch.float64) * vs + step.to(torch.float64)
    normals = grad / torch.sqrt(gnorm2)[:, None]
    return (pts[ok].to(torch.float32).cpu().numpy(), normals[ok].cpu().numpy().astype(np.float32),
            weight[cand][ok].cpu().numpy().astype(np.float32))
