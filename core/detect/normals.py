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


def _weighted_pca(nb: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Eigenvalues (Q, 3) ascending, eigenvectors (Q, 3, 3) and weight sums (Q,) of the weighted
    covariances of the point sets nb (Q, K, 3) with weights w (Q, K)."""
    cnt = w.sum(1)
    mean = np.einsum("nk,nkc->nc", w, nb) / cnt[:, None]
    cen = nb - mean[:, None, :]
    cov = np.matmul((cen * w[:, :, None]).transpose(0, 2, 1), cen) / cnt[:, None, None]
    evals, evecs = np.linalg.eigh(cov)
    return evals, evecs, cnt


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
    nb = points[np.where(valid, nbr_idx, rows)]                    # (N, k, 3)
    nb = np.concatenate([points[:, None, :], nb], axis=1)           # the point itself counts too
    w = np.concatenate([np.ones((n, 1)), valid.astype(np.float64)], axis=1)
    evals, evecs, cnt = _weighted_pca(nb, w)
    normals = _oriented(evecs[:, :, 0], orient_by)
    total = evals.sum(1)
    variation = np.divide(evals[:, 0], total, out=np.ones(n), where=total > 1e-18)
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
    nb = points[np.where(valid, idx, query[:, None])]                  # (Q, k + 1, 3)
    evals, evecs, cnt = _weighted_pca(nb, valid.astype(np.float64))
    normals = _oriented(evecs[:, :, 0], orient_by)
    few = cnt < 5
    normals[few] = orient_by[few]
    return normals
