"""Matching fragment planes to map planes: voxel overlap through the global hash, gates, assignment.

Only map planes that own a voxel in the one-voxel neighbourhood of the fragment planes' voxels are
candidates, so the work per fragment depends on the fragment, not on the size of the map.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from .voxel_grid import BlockVoxelGrid, pack, unpack, voxel_coords

_INFEASIBLE = 1e6


@dataclass
class FragmentVoxels:
    """The fragment planes' points reduced to one mean point per voxel; a voxel shared by two fragment
    planes goes to the one whose plane its point lies closer to.

    coords (V, 3) int64, keys (V,) int64, points (V, 3) float64 metres, plane (V,) int64 index of the
    fragment plane, counts (V,) input points averaged into the voxel, measured (V,) bool: some of them
    were measured (the others were inferred along depthless rays, and a measured point in the voxel
    outweighs them: only the measured ones are averaged).
    """

    coords: np.ndarray
    keys: np.ndarray
    points: np.ndarray
    plane: np.ndarray
    counts: np.ndarray
    measured: np.ndarray


def fragment_voxels(normals: np.ndarray, offsets: np.ndarray, points: list[np.ndarray],
                    voxel_size_m: float, inferred: list[np.ndarray | None] | None = None) -> FragmentVoxels:
    """Voxelise fragment planes. normals (P, 3), offsets (P,), points: P arrays (Ni, 3) world metres;
    inferred: per plane None or (Ni,) bool, the points that no depth measured (None: all measured)."""
    sizes = np.array([len(p) for p in points], np.int64)
    if sizes.sum() == 0:
        e = np.zeros((0, 3))
        return FragmentVoxels(e.astype(np.int64), np.zeros(0, np.int64), e, np.zeros(0, np.int64),
                              np.zeros(0), np.zeros(0, bool))
    pts = np.concatenate([np.asarray(p, np.float64).reshape(-1, 3) for p in points])
    inferred = inferred or [None] * len(points)
    measured = np.concatenate([np.ones(n, bool) if f is None else ~np.asarray(f, bool).reshape(n)
                               for n, f in zip(sizes.tolist(), inferred)])
    plane = np.repeat(np.arange(len(points)), sizes)
    keys = pack(voxel_coords(pts, voxel_size_m))
    # mean point per (voxel, plane); keys use all 63 bits, so group by sorting, not by a combined key
    order = np.lexsort((plane, keys))
    ks, ps = keys[order], plane[order]
    start = np.ones(len(order), bool)
    start[1:] = (ks[1:] != ks[:-1]) | (ps[1:] != ps[:-1])
    group = np.cumsum(start) - 1
    inv = np.empty(len(order), np.int64)
    inv[order] = group
    n_groups = int(group[-1]) + 1
    n_measured = np.bincount(inv, weights=measured, minlength=n_groups)
    w = np.where(measured | (n_measured[inv] == 0), 1.0, 0.0)     # inferred points count where none was measured
    cnt = np.bincount(inv, weights=w, minlength=n_groups)
    mean = np.stack([np.bincount(inv, weights=w * pts[:, c], minlength=n_groups) for c in range(3)], 1) / cnt[:, None]
    vkey, vplane = ks[start], ps[start]
    dist = np.abs(np.einsum("vc,vc->v", normals[vplane], mean) + offsets[vplane])
    # per voxel keep the plane with the smallest distance
    order = np.lexsort((dist, vkey))
    first = np.ones(len(order), bool)
    first[1:] = vkey[order][1:] != vkey[order][:-1]
    keep = order[first]
    keep = keep[np.argsort(vkey[keep], kind="stable")]
    return FragmentVoxels(unpack(vkey[keep]), vkey[keep], mean[keep], vplane[keep], cnt[keep].astype(float),
                          n_measured[keep] > 0)


@dataclass
class OverlapTable:
    """Fragment planes (rows) x candidate map planes (columns).

    candidates (C,) map plane ids; overlap_voxels (P, C) fragment voxels with the map plane in their
    27-neighbourhood; offset_m (P, C) mean signed distance of those voxels' points to the map plane.
    """

    candidates: np.ndarray
    overlap_voxels: np.ndarray
    offset_m: np.ndarray


def overlap_table(fv: FragmentVoxels, n_planes: int, grid: BlockVoxelGrid,
                  plane_params) -> OverlapTable:
    """Count, for every fragment plane and every map plane found around its voxels, the overlapping voxels.

    ``plane_params(ids) -> (normals (C, 3), offsets (C,))`` gives the candidates' planes.
    """
    owners = grid.owners_around(fv.coords)                               # (V, 27)
    v_idx = np.repeat(np.arange(len(fv.keys)), owners.shape[1])
    own = owners.ravel().astype(np.int64)
    m = own > 0
    if not m.any():
        z = np.zeros((n_planes, 0))
        return OverlapTable(np.zeros(0, np.int64), z, z)
    pair = np.unique(v_idx[m] * (int(own.max()) + 1) + own[m])          # unique (voxel, owner)
    pv, po = pair // (int(own.max()) + 1), pair % (int(own.max()) + 1)
    cand, ci = np.unique(po, return_inverse=True)
    ci = ci.reshape(-1)
    normals, offsets = plane_params(cand)
    sd = np.einsum("ec,ec->e", normals[ci], fv.points[pv]) + offsets[ci]
    flat = fv.plane[pv] * len(cand) + ci
    counts = np.bincount(flat, minlength=n_planes * len(cand)).reshape(n_planes, len(cand)).astype(float)
    sums = np.bincount(flat, weights=sd, minlength=n_planes * len(cand)).reshape(n_planes, len(cand))
    offset = np.divide(sums, counts, out=np.zeros_like(sums), where=counts > 0)
    return OverlapTable(cand.astype(np.int64), counts, offset)


def match_cost(table: OverlapTable, frag_normals: np.ndarray, frag_voxels: np.ndarray, cand_normals: np.ndarray,
               cand_voxels: np.ndarray, max_angle_deg: float, max_offset_m: float,
               min_overlap: float) -> tuple[np.ndarray, np.ndarray]:
    """Cost (P, C) in [0, 3] and feasibility mask: overlap ratio (over the smaller plane), angle and
    offset, each scaled by its gate. Normals are compared with their sign (facing sides must agree)."""
    small = np.minimum(frag_voxels[:, None], cand_voxels[None, :]).astype(float)
    overlap = np.clip(table.overlap_voxels / np.maximum(small, 1.0), 0.0, 1.0)
    cos = np.clip(frag_normals @ cand_normals.T, -1.0, 1.0)
    angle = np.degrees(np.arccos(cos))
    offset = np.abs(table.offset_m)
    feasible = (overlap >= min_overlap) & (angle <= max_angle_deg) & (offset <= max_offset_m) \
        & (table.overlap_voxels > 0)
    cost = (1.0 - overlap) + angle / max(max_angle_deg, 1e-9) + offset / max(max_offset_m, 1e-9)
    return np.where(feasible, cost, _INFEASIBLE), feasible


def assign(cost: np.ndarray, feasible: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One-to-one assignment (Hungarian) over the feasible pairs; then every unassigned fragment plane
    with a feasible candidate joins its cheapest one (a plane the fragment saw in pieces).

    Returns ``column`` (P,) the chosen candidate column or -1, and ``primary`` (P,) bool: chosen by the
    one-to-one assignment.
    """
    p = cost.shape[0]
    column = np.full(p, -1, np.int64)
    primary = np.zeros(p, bool)
    if cost.size == 0:
        return column, primary
    rows, cols = linear_sum_assignment(cost)
    ok = feasible[rows, cols]
    column[rows[ok]] = cols[ok]
    primary[rows[ok]] = True
    rest = (column < 0) & feasible.any(1)
    column[rest] = np.argmin(cost[rest], axis=1)
    return column, primary
