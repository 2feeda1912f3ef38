"""Point neighbourhoods, voxel down-sampling and PCA normals for fragment plane detection.

All coordinates are world metres (or metres relative to a local origin); normals are unit vectors.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree


@dataclass
class VoxelCloud:
    """One point per occupied voxel: the mean of the input points that fall into it.

    points:   (M, 3) float64 mean position, metres.
    normals:  (M, 3) float64 unit mean of the input normals (zero where they cancel).
    weights:  (M,) float64 sum of the input weights.
    counts:   (M,) int64 input points per voxel.
    inverse:  (N,) int64 voxel index of every input point.
    """

    points: np.ndarray
    normals: np.ndarray
    weights: np.ndarray
    counts: np.ndarray
    inverse: np.ndarray


def voxel_downsample(points: np.ndarray, normals: np.ndarray, weights: np.ndarray,
                     voxel_size_m: float) -> VoxelCloud:
    """Average points, normals and weights per voxel of a grid anchored at the world origin."""
    coords = np.floor(points / voxel_size_m).astype(np.int64)
    _, first, inverse, counts = np.unique(coords, axis=0, return_index=True, return_inverse=True,
                                          return_counts=True)
    inverse = inverse.reshape(-1)
    m = len(first)
    w = np.maximum(weights.astype(np.float64), 1e-6)
    wsum = np.bincount(inverse, weights=w, minlength=m)
    mean = np.stack([np.bincount(inverse, weights=w * points[:, c], minlength=m) for c in range(3)], 1)
    mean /= wsum[:, None]
    nsum = np.stack([np.bincount(inverse, weights=w * normals[:, c], minlength=m) for c in range(3)], 1)
    nlen = np.linalg.norm(nsum, axis=1, keepdims=True)
    nmean = np.divide(nsum, nlen, out=np.zeros_like(nsum), where=nlen > 1e-12)
    return VoxelCloud(mean, nmean, np.bincount(inverse, weights=weights.astype(np.float64), minlength=m),
                      counts.astype(np.int64), inverse)


def knn_neighbourhoods(points: np.ndarray, k: int, radius_m: float) -> tuple[np.ndarray, np.ndarray]:
    """The k nearest neighbours of every point within ``radius_m`` (the point itself excluded).

    Returns ``idx`` (N, k) int64 with -1 where fewer neighbours exist and ``dist`` (N, k) metres (inf there).
    """
    n = len(points)
    k_eff = min(k + 1, n)
    tree = cKDTree(points)
    dist, idx = tree.query(points, k=k_eff, distance_upper_bound=radius_m, workers=-1)
    if k_eff == 1:
        dist, idx = dist[:, None], idx[:, None]
    idx = idx.astype(np.int64)
    if k_eff > 1 and (idx[:, 0] == np.arange(n)).all():
        # the usual case: every point is its own first match (no duplicate points)
        idx, dist = np.ascontiguousarray(idx[:, 1:]), np.ascontiguousarray(dist[:, 1:])
        invalid = idx >= n
        idx[invalid] = -1
        dist[invalid] = np.inf
    else:
        invalid = (idx >= n) | (idx == np.arange(n)[:, None])
        idx[invalid] = -1
        dist[invalid] = np.inf
        # drop one column: the self match (or the farthest neighbour when a duplicate came first)
        order = np.argsort(invalid, axis=1, kind="stable")[:, : k_eff - 1]
        idx = np.take_along_axis(idx, order, 1)
        dist = np.take_along_axis(dist, order, 1)
    if idx.shape[1] < k:
        pad = k - idx.shape[1]
        idx = np.pad(idx, ((0, 0), (0, pad)), constant_values=-1)
        dist = np.pad(dist, ((0, 0), (0, pad)), constant_values=np.inf)
    return idx, dist


def smallest_eigenpairs(cxx: np.ndarray, cxy: np.ndarray, cxz: np.ndarray, cyy: np.ndarray, cyz: np.ndarray,
                        czz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Smallest eigenvalue (N,) and a unit eigenvector (N, 3) of each symmetric 3 x 3 matrix given by
    its six entries (each (N,)), in closed form (vectorised; numpy's batched eigh costs a LAPACK call
    per matrix).

    Eigenvalues by the trigonometric solution of the characteristic cubic (Smith 1961); the vector is
    the largest cross product of two rows of (A - lambda I). Where the smallest eigenvalue is not
    simple (an isotropic or a linear point set) any unit vector of its eigenspace may come out.
    """
    q = (cxx + cyy + czz) / 3.0
    off = cxy * cxy + cxz * cxz + cyz * cyz
    a, b, c = cxx - q, cyy - q, czz - q
    p = np.sqrt((a * a + b * b + c * c + 2.0 * off) / 6.0)
    ps = np.where(p > 0, p, 1.0)
    # det(B) / 2 of B = (A - q I) / p
    det = (a * (b * c - cyz * cyz) - cxy * (cxy * c - cyz * cxz) + cxz * (cxy * cyz - b * cxz)) / (ps ** 3)
    phi = np.arccos(np.clip(0.5 * det, -1.0, 1.0)) / 3.0
    lam = np.where(p > 0, q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0), q)
    r0 = np.stack([cxx - lam, cxy, cxz], 1)
    r1 = np.stack([cxy, cyy - lam, cyz], 1)
    r2 = np.stack([cxz, cyz, czz - lam], 1)
    crosses = np.stack([np.cross(r0, r1), np.cross(r0, r2), np.cross(r1, r2)], 1)   # (N, 3, 3)
    norm2 = np.einsum("nkc,nkc->nk", crosses, crosses)
    best = np.argmax(norm2, axis=1)
    pick = np.arange(len(best))
    length = np.sqrt(norm2[pick, best])
    scale2 = (np.einsum("nc,nc->n", r0, r0) + np.einsum("nc,nc->n", r1, r1) + np.einsum("nc,nc->n", r2, r2))
    # A - lambda I of rank <= 1 (a double smallest eigenvalue, or A = lambda I): its rows' cross
    # products vanish, and a vector orthogonal to its largest row lies in the eigenspace
    flat = length <= 1e-12 * scale2 + 1e-300
    vec = crosses[pick, best] / np.where(flat, 1.0, length)[:, None]
    if flat.any():
        rows = np.stack([r0[flat], r1[flat], r2[flat]], 1)
        big = rows[np.arange(int(flat.sum())), np.argmax(np.einsum("nkc,nkc->nk", rows, rows), axis=1)]
        helper = np.where(np.abs(big[:, :1]) < 0.9 * np.linalg.norm(big, axis=1, keepdims=True),
                          np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 1.0, 0.0]]))
        v = np.cross(big, helper)
        vn = np.linalg.norm(v, axis=1, keepdims=True)
        vec[flat] = np.where(vn > 1e-300, v / np.maximum(vn, 1e-300), np.array([[0.0, 0.0, 1.0]]))
    return lam, vec


def _weighted_pca(points: np.ndarray, idx: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Surface variation lambda_min / trace (Q,), the smallest-eigenvalue unit eigenvector (Q, 3) and the
    weight sums (Q,) of the weighted covariances of the point sets points[idx] (idx (Q, K)) with
    weights w (Q, K); per coordinate on (Q, K) arrays."""
    cnt = w.sum(1)
    safe = np.where(cnt > 0, cnt, 1.0)
    cen = []
    for c in range(3):
        xc = np.take(np.ascontiguousarray(points[:, c]), idx)
        cen.append(xc - (w * xc).sum(1)[:, None] / safe[:, None])
    wc = [w * cen[c] for c in range(3)]
    cxx, cxy, cxz = ((wc[0] * cen[c]).sum(1) / safe for c in range(3))
    cyy, cyz = ((wc[1] * cen[c]).sum(1) / safe for c in (1, 2))
    czz = (wc[2] * cen[2]).sum(1) / safe
    lam, vec = smallest_eigenpairs(cxx, cxy, cxz, cyy, cyz, czz)
    total = cxx + cyy + czz
    variation = np.divide(np.maximum(lam, 0.0), total, out=np.ones(len(cnt)), where=total > 1e-18)
    return variation, vec, cnt


def _oriented(normals: np.ndarray, orient_by: np.ndarray) -> np.ndarray:
    """normals (N, 3) flipped to agree with orient_by (N, 3), kept where that is zero or orthogonal."""
    sign = np.sign(np.einsum("nc,nc->n", normals, orient_by))
    return normals * np.where(sign == 0, 1.0, sign)[:, None]


def pca_normals(points: np.ndarray, nbr_idx: np.ndarray, orient_by: np.ndarray,
                min_neighbours: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Normals of the local covariance of each point and its neighbours.

    Returns ``normals`` (N, 3) unit, flipped to agree with ``orient_by`` (where that is non-zero),
    and ``variation`` (N,): the surface variation lambda_min / sum(lambda) in [0, 1/3]; 1.0 where
    fewer than ``min_neighbours`` neighbours exist (those normals fall back to ``orient_by``).
    """
    n = len(points)
    valid = nbr_idx >= 0
    rows = np.arange(n)[:, None]
    idx = np.concatenate([rows, np.where(valid, nbr_idx, rows)], axis=1)   # the point itself counts too
    w = np.concatenate([np.ones((n, 1)), valid.astype(np.float64)], axis=1)
    variation, vec, cnt = _weighted_pca(points, idx, w)
    normals = _oriented(vec, orient_by)
    few = cnt < min_neighbours + 1
    has_ref = np.linalg.norm(orient_by, axis=1) > 0.5
    normals[few & has_ref] = orient_by[few & has_ref]
    variation[few] = 1.0
    return normals, np.clip(variation, 0.0, 1.0)


def pca_normals_at(points: np.ndarray, query: np.ndarray, k: int, radius_m: float,
                   orient_by: np.ndarray) -> np.ndarray:
    """PCA normals (Q, 3) of the points ``query`` (indices into points (N, 3)) over their k nearest
    neighbours within ``radius_m`` (the point itself included), flipped to agree with ``orient_by``
    (Q, 3); rows with fewer than 4 neighbours get ``orient_by``."""
    if len(query) == 0:
        return np.zeros((0, 3))
    tree = cKDTree(points)
    dist, idx = tree.query(points[query], k=min(k + 1, len(points)), distance_upper_bound=radius_m, workers=-1)
    idx = np.asarray(idx, np.int64).reshape(len(query), -1)
    valid = idx < len(points)
    _, vec, cnt = _weighted_pca(points, np.where(valid, idx, query[:, None]), valid.astype(np.float64))
    normals = _oriented(vec, orient_by)
    few = cnt < 5
    normals[few] = orient_by[few]
    return normals
