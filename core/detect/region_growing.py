"""Graph steps of fragment plane detection: voxel adjacency, connected components, label propagation
against fitted planes, and merging of adjacent coplanar labels. Everything is vectorised over points
or point pairs; labels are int64 with -1 = unassigned.
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix, csr_matrix
from scipy.sparse.csgraph import connected_components

from .refit import LabelPlanes


def adjacency_pairs(nbr_idx: np.ndarray, nbr_dist: np.ndarray, radius_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Point pairs (i, j), i < j, closer than ``radius_m`` (from a k-NN table)."""
    n, k = nbr_idx.shape
    ok = (nbr_idx >= 0) & (nbr_dist <= radius_m)
    pi = np.repeat(np.arange(n), k)[ok.ravel()]
    pj = nbr_idx.ravel()[ok.ravel()]
    lo, hi = np.minimum(pi, pj), np.maximum(pi, pj)
    key = np.unique(lo * n + hi)
    return key // n, key % n


def strict_edges(pi: np.ndarray, pj: np.ndarray, points: np.ndarray, normals: np.ndarray,
                 flat: np.ndarray, cos_edge: float, edge_distance_m: float) -> np.ndarray:
    """Mask of the pairs that may seed a plane together: both points flat, normals within the edge angle,
    each point within ``edge_distance_m`` of the other's tangent plane."""
    d = points[pj] - points[pi]
    ni, nj = normals[pi], normals[pj]
    return (flat[pi] & flat[pj]
            & (np.einsum("ec,ec->e", ni, nj) > cos_edge)
            & (np.abs(np.einsum("ec,ec->e", ni, d)) < edge_distance_m)
            & (np.abs(np.einsum("ec,ec->e", nj, d)) < edge_distance_m))


def compact(labels: np.ndarray, min_size: int = 1) -> np.ndarray:
    """Renumber labels 0..L-1 by decreasing size; labels smaller than ``min_size`` become -1."""
    out = np.full(len(labels), -1, np.int64)
    m = labels >= 0
    if not m.any():
        return out
    uniq, inv, cnt = np.unique(labels[m], return_inverse=True, return_counts=True)
    order = np.argsort(-cnt, kind="stable")
    rank = np.empty(len(uniq), np.int64)
    rank[order] = np.arange(len(uniq))
    new = rank[inv]
    new[cnt[inv] < min_size] = -1
    # ranks stay dense because small labels sort last
    out[m] = new
    return out


def components(n: int, pi: np.ndarray, pj: np.ndarray, edge_mask: np.ndarray, node_mask: np.ndarray,
               min_size: int) -> np.ndarray:
    """Connected components of the nodes in ``node_mask`` over the masked edges; smaller ones -> -1."""
    keep = edge_mask & np.take(node_mask, pi) & np.take(node_mask, pj)
    _, lab = connected_components(_graph(n, pi[keep], pj[keep]), directed=True, connection="weak")
    lab = lab.astype(np.int64)
    lab[~node_mask] = -1
    return compact(lab, min_size)


def _graph(n: int, pi: np.ndarray, pj: np.ndarray) -> csr_matrix:
    """The (n, n) sparse graph of the edges pi -> pj, built directly in CSR form when pi is ascending
    (as adjacency_pairs gives it: no sort)."""
    if len(pi) > 1 and not (pi[1:] >= pi[:-1]).all():
        order = np.argsort(pi, kind="stable")
        pi, pj = pi[order], pj[order]
    indptr = np.zeros(n + 1, np.int64)
    np.cumsum(np.bincount(pi, minlength=n), out=indptr[1:])
    return csr_matrix((np.ones(len(pi), np.int8), pj, indptr), shape=(n, n))


def split_disconnected(labels: np.ndarray, pi: np.ndarray, pj: np.ndarray, min_size: int) -> np.ndarray:
    """Give every spatially connected part of a label its own label; parts under ``min_size`` -> -1."""
    same = np.take(labels, pi) == np.take(labels, pj)
    return components(len(labels), pi, pj, same, labels >= 0, min_size)


def neighbour_table(nbr_idx: np.ndarray, nbr_ok: np.ndarray) -> np.ndarray:
    """(N, K) neighbour indices with N (one past the last point) where ``nbr_ok`` is False: a lookup
    into any per-point array extended by one "no neighbour" entry (see _extended)."""
    n = len(nbr_idx)
    dtype = np.int32 if n < 2 ** 31 - 1 else np.int64
    return np.where(nbr_ok, nbr_idx, n).astype(dtype)


def _extended(values: np.ndarray, fill) -> np.ndarray:
    """``values`` (N,) with one more entry ``fill``, for lookups through a neighbour_table."""
    return np.concatenate([values, np.asarray([fill], values.dtype)])


def propagate(labels: np.ndarray, nbr_idx: np.ndarray, nbr_ok: np.ndarray, points: np.ndarray,
              pca_normals: np.ndarray, input_normals: np.ndarray, flat: np.ndarray, fit: LabelPlanes,
              plane_ok: np.ndarray, distance_m: float, cos_normal: float, own_bonus_m: float,
              rows: np.ndarray | None = None) -> np.ndarray:
    """One step of label growth/competition.

    Every point picks, among its own label and its neighbours' labels, the plane it is nearest to,
    provided the distance is under ``distance_m`` and its input normal (and, where the point is
    ``flat``, its PCA normal too) is within the normal angle of the plane. Near creases the PCA
    neighbourhood spans two surfaces, so only the input normal is tested there. The current label
    wins ties by ``own_bonus_m``. A point that fits none becomes -1. Labels thus only spread to
    adjacent points, so separated coplanar surfaces stay apart. ``rows``: only these points are
    re-evaluated (the others keep their label); None = all.
    """
    return _propagate(labels, neighbour_table(nbr_idx, nbr_ok), points, pca_normals, input_normals, flat, fit,
                      plane_ok, distance_m, cos_normal, own_bonus_m, rows)


def _propagate(labels, table, points, pca_normals, input_normals, flat, fit: LabelPlanes, plane_ok,
               distance_m: float, cos_normal: float, own_bonus_m: float, rows: np.ndarray | None) -> np.ndarray:
    """propagate over a neighbour_table."""
    new = labels.copy()
    if rows is None:
        rows, nb_rows = np.arange(len(labels)), table
    else:
        nb_rows = np.take(table, rows, axis=0)
    if len(rows) == 0:
        return new
    nb_lab = np.take(_extended(labels, -1), nb_rows)                          # (R, K), -1: none / free
    own = np.take(labels, rows)
    labelled_nb = nb_lab >= 0
    # interior points (every neighbour shares their label) only re-test their own plane; free points
    # without a labelled neighbour have nothing to test and stay free
    frontier = np.where(own >= 0, (labelled_nb & (nb_lab != own[:, None])).any(1), labelled_nb.any(1))
    inner = np.flatnonzero(~frontier & (own >= 0))
    if len(inner):
        fits = _fits(own[inner][:, None], rows[inner], points, pca_normals, input_normals, flat, fit, plane_ok,
                     distance_m, cos_normal)[1][:, 0]
        new[rows[inner]] = np.where(fits, own[inner], -1)
    front = np.flatnonzero(frontier)
    if len(front):
        cand = np.concatenate([own[front][:, None], nb_lab[front]], axis=1)    # (F, K+1)
        dist, ok = _fits(cand, rows[front], points, pca_normals, input_normals, flat, fit, plane_ok, distance_m,
                         cos_normal)
        score = np.where(ok, dist, np.inf)
        score[:, 0] -= own_bonus_m
        best = np.argmin(score, axis=1)
        idx = np.arange(len(front))
        new[rows[front]] = np.where(ok[idx, best], cand[idx, best], -1)
    return new


def grow(labels: np.ndarray, nbr_idx: np.ndarray, nbr_ok: np.ndarray, points: np.ndarray,
         pca_normals: np.ndarray, input_normals: np.ndarray, flat: np.ndarray, fit: LabelPlanes,
         plane_ok: np.ndarray, distance_m: float, cos_normal: float, own_bonus_m: float, steps: int,
         table: np.ndarray | None = None) -> np.ndarray:
    """``steps`` propagation steps against fixed planes. A point's step depends only on its own and its
    neighbours' labels, so after the first step only the points where one of those changed are
    re-evaluated (the same result as evaluating all), and a step that changes nothing ends the growth.
    ``table``: neighbour_table(nbr_idx, nbr_ok), when the caller already has it."""
    table = neighbour_table(nbr_idx, nbr_ok) if table is None else table
    rows = None
    for _ in range(max(1, steps)):
        new = _propagate(labels, table, points, pca_normals, input_normals, flat, fit, plane_ok,
                         distance_m, cos_normal, own_bonus_m, rows)
        changed = new != labels
        labels = new
        if not changed.any():
            break
        rows = np.flatnonzero(changed | np.take(_extended(changed, False), table).any(1))
    return labels


def absorb(labels: np.ndarray, accepted: np.ndarray, nbr_idx: np.ndarray, nbr_ok: np.ndarray,
           points: np.ndarray, normals: np.ndarray, free: np.ndarray, fit: LabelPlanes, distance_m: float,
           cos_normal: float, max_steps: int) -> np.ndarray:
    """Grow the accepted labels into the ``free`` points, one ring of adjacent points per step, until
    nothing changes or ``max_steps``: a free point joins the nearest plane among its neighbours'
    accepted labels that it lies within ``distance_m`` of, with ``normals`` (N, 3) within the angle.
    Only free points change; the planes are not refitted (the rough points do not move them)."""
    labels = labels.copy()
    free = free.copy()
    table = neighbour_table(nbr_idx, nbr_ok)
    for _ in range(max(0, max_steps)):
        rows = np.flatnonzero(free)
        if len(rows) == 0:
            break
        nb = np.take(_extended(labels, -1), np.take(table, rows, axis=0))
        nb = np.where((nb >= 0) & np.take(accepted, np.maximum(nb, 0)), nb, -1)
        has = (nb >= 0).any(1)
        rows, nb = rows[has], nb[has]
        if len(rows) == 0:
            break
        safe = np.maximum(nb, 0)
        pn = fit.normals[safe]                                              # (F, K, 3)
        p, n = points[rows], normals[rows]
        dist = np.abs(np.einsum("fkc,fc->fk", pn, p) + fit.offsets[safe])
        ok = (nb >= 0) & (dist < distance_m) & (np.einsum("fkc,fc->fk", pn, n) > cos_normal)
        score = np.where(ok, dist, np.inf)
        best = np.argmin(score, axis=1)
        take = np.isfinite(score[np.arange(len(rows)), best])
        if not take.any():
            break
        labels[rows[take]] = nb[np.arange(len(rows)), best][take]
        free[rows[take]] = False
    return labels


def _fits(cand: np.ndarray, idx: np.ndarray, points, pca_normals, input_normals, flat, fit: LabelPlanes,
          plane_ok, distance_m: float, cos_normal: float) -> tuple[np.ndarray, np.ndarray]:
    """Distance of points ``idx`` to the candidate planes ``cand`` (F, C) and whether each candidate passes."""
    valid = cand >= 0
    safe = np.where(valid, cand, 0)
    valid &= np.take(plane_ok, safe)
    # per coordinate (contiguous (F, C) planes: faster than strided (F, C, 3) arithmetic)
    pn = [np.take(np.ascontiguousarray(fit.normals[:, c]), safe) for c in range(3)]   # 3 x (F, C)
    p, ni, npca = (np.take(a, idx, axis=0) for a in (points, input_normals, pca_normals))
    dist = np.abs(pn[0] * p[:, 0:1] + pn[1] * p[:, 1:2] + pn[2] * p[:, 2:3] + np.take(fit.offsets, safe))
    cos_in = pn[0] * ni[:, 0:1] + pn[1] * ni[:, 1:2] + pn[2] * ni[:, 2:3]
    cos_pca = pn[0] * npca[:, 0:1] + pn[1] * npca[:, 1:2] + pn[2] * npca[:, 2:3]
    ok = valid & (dist < distance_m) & (cos_in > cos_normal) & ((cos_pca > cos_normal) | ~np.take(flat, idx)[:, None])
    return dist, ok


def merge_coplanar(labels: np.ndarray, pi: np.ndarray, pj: np.ndarray, points: np.ndarray, fit: LabelPlanes,
                   cos_merge: float, merge_distance_m: float, min_contact: int,
                   rms_factor: float = 1.3, rms_slack_m: float = 0.002) -> np.ndarray:
    """Union adjacent labels whose planes agree: normals within the merge angle, along their shared
    border each side's points within ``merge_distance_m`` (plus both regions' RMS residuals) of the
    other plane (mean), and the union still one plane (its RMS at most ``rms_factor`` times the worse
    part's RMS plus ``rms_slack_m``)."""
    la, lb = labels[pi], labels[pj]
    cross = (la >= 0) & (lb >= 0) & (la != lb)
    if not cross.any():
        return labels
    a, b = la[cross], lb[cross]
    i, j = pi[cross], pj[cross]
    swap = a > b
    a, b = np.where(swap, b, a), np.where(swap, a, b)
    i, j = np.where(swap, j, i), np.where(swap, i, j)                  # i has label a, j label b
    n_lab = int(labels.max()) + 1
    pair, inv, cnt = np.unique(a * n_lab + b, return_inverse=True, return_counts=True)
    da = np.abs(np.einsum("ec,ec->e", fit.normals[b], points[i]) + fit.offsets[b])
    db = np.abs(np.einsum("ec,ec->e", fit.normals[a], points[j]) + fit.offsets[a])
    mean_d = np.bincount(inv, weights=0.5 * (da + db), minlength=len(pair)) / cnt
    pa, pb = pair // n_lab, pair % n_lab
    cos = np.einsum("ec,ec->e", fit.normals[pa], fit.normals[pb])
    # the border test allows for the regions' own noise (their RMS residuals)
    rms_a = np.sqrt(np.maximum(fit.eigenvalues[pa, 0], 0.0))
    rms_b = np.sqrt(np.maximum(fit.eigenvalues[pb, 0], 0.0))
    ok = (cnt >= min_contact) & (cos > cos_merge) & (mean_d < merge_distance_m + rms_a + rms_b)
    if ok.any():
        rms_part = np.maximum(rms_a, rms_b)
        ok[ok] &= union_rms(fit, pa[ok], pb[ok]) <= rms_factor * rms_part[ok] + rms_slack_m
    if not ok.any():
        return labels
    g = coo_matrix((np.ones(int(ok.sum()), np.int8), (pa[ok], pb[ok])), shape=(n_lab, n_lab))
    _, root = connected_components(g, directed=True, connection="weak")
    out = labels.copy()
    m = labels >= 0
    out[m] = root[labels[m]]
    return compact(out)



def union_rms(fit: LabelPlanes, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """RMS distance (metres) of the union of labels a[k] and b[k] to its own best plane, from the labels'
    weighted moments (no pass over the points)."""
    wa, wb = fit.weight[a], fit.weight[b]
    w = np.maximum(wa + wb, 1e-12)
    ma, mb = fit.centroids[a], fit.centroids[b]
    mu = (wa[:, None] * ma + wb[:, None] * mb) / w[:, None]
    da, db = ma - mu, mb - mu
    cu = (wa[:, None, None] * (fit.covariances[a] + da[:, :, None] * da[:, None, :])
          + wb[:, None, None] * (fit.covariances[b] + db[:, :, None] * db[:, None, :])) / w[:, None, None]
    return np.sqrt(np.maximum(np.linalg.eigvalsh(cu)[:, 0], 0.0))


def split_nonplanar(labels: np.ndarray, points: np.ndarray, pca_normals: np.ndarray, input_normals: np.ndarray,
                    flat: np.ndarray, fit: LabelPlanes, split_distance_m: float, cos_normal: float,
                    min_inlier_fraction: float, min_size: int, rng: np.random.Generator,
                    hypotheses: int = 32) -> np.ndarray:
    """Regions whose plane explains too few of their points (fewer than ``min_inlier_fraction`` within
    ``split_distance_m``: e.g. two surfaces meeting at a shallow crease that grew into one) keep only
    the inliers of their best oriented-point RANSAC plane; the other points are freed (-1)."""
    out = labels.copy()
    has = labels >= 0
    if not has.any():
        return out
    r = np.zeros(len(points))
    r[has] = np.abs(fit.distances(points[has], labels[has]))
    n_lab = int(labels.max()) + 1
    size = np.bincount(labels[has], minlength=n_lab)
    inl = np.bincount(labels[has], weights=(r[has] < split_distance_m).astype(float), minlength=n_lab)
    bad = np.flatnonzero((size >= 2 * min_size) & (inl < min_inlier_fraction * np.maximum(size, 1)))
    if len(bad) == 0:
        return out
    order = np.argsort(labels, kind="stable")
    starts = np.searchsorted(labels[order], np.arange(n_lab + 1))
    for lab in bad:
        members = order[starts[lab]:starts[lab + 1]]
        seeds = members[flat[members]]
        if len(seeds) < 3:
            continue
        pick = rng.choice(seeds, size=min(hypotheses, len(seeds)), replace=False)
        hn, hp = pca_normals[pick], points[pick]                        # (H, 3) oriented-point planes
        p, ni = points[members], input_normals[members]
        dist = np.abs(p @ hn.T - np.einsum("hc,hc->h", hn, hp)[None, :])  # (M, H)
        ok = (dist < split_distance_m) & (ni @ hn.T > cos_normal)
        best = int(np.argmax(ok.sum(0)))
        keep = ok[:, best]
        for _ in range(2):                                              # least-squares polish
            q = p[keep]
            if len(q) < 3:
                break
            c = q.mean(0)
            n = np.linalg.eigh((q - c).T @ (q - c))[1][:, 0]
            n = n if n @ hn[best] >= 0 else -n
            keep = (np.abs((p - c) @ n) < split_distance_m) & (ni @ n > cos_normal)
        out[members[~keep]] = -1
    return out
