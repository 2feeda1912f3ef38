"""Plane fits: many labelled planes at once (weighted moments by bincount), robust reweighting,
and the planarity statistics that reject curved clutter.

Planes are ``normal . x + offset = 0`` with unit normals; coordinates in metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_PAIRS = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))


@dataclass
class LabelPlanes:
    """Plane fits of labels 0..L-1.

    normals (L, 3) unit, offsets (L,) metres, centroids (L, 3) metres, covariances (L, 3, 3) weighted
    (m^2), eigenvalues (L, 3) of those, ascending, weight (L,) total fit weight (0 = empty label).
    """

    normals: np.ndarray
    offsets: np.ndarray
    centroids: np.ndarray
    covariances: np.ndarray
    eigenvalues: np.ndarray
    weight: np.ndarray

    def distances(self, points: np.ndarray, labels: np.ndarray) -> np.ndarray:
        """Signed distance of each point to its label's plane, metres (labels must be >= 0)."""
        return np.einsum("nc,nc->n", self.normals[labels], points) + self.offsets[labels]


def fit_label_planes(points: np.ndarray, labels: np.ndarray, weights: np.ndarray, n_labels: int,
                     orient_by: np.ndarray | None = None) -> LabelPlanes:
    """Weighted least-squares planes (smallest covariance eigenvector) of every label at once.

    Points with label < 0 or weight 0 are ignored. With ``orient_by`` (N, 3), each normal is flipped
    to agree with the weighted mean of those vectors over its label.
    """
    m = (labels >= 0) & (weights > 0)
    lab, w, p = labels[m], weights[m], points[m]
    wsum = np.bincount(lab, weights=w, minlength=n_labels)
    safe = np.where(wsum > 0, wsum, 1.0)
    mean = np.stack([np.bincount(lab, weights=w * p[:, c], minlength=n_labels) for c in range(3)], 1) / safe[:, None]
    # second moments about the label means (two-pass, for precision far from the origin)
    q = p - mean[lab]
    cov = np.zeros((n_labels, 3, 3))
    for a, b in _PAIRS:
        s = np.bincount(lab, weights=w * q[:, a] * q[:, b], minlength=n_labels) / safe
        cov[:, a, b] = s
        cov[:, b, a] = s
    evals, evecs = np.linalg.eigh(cov)
    normals = evecs[:, :, 0].copy()
    if orient_by is not None:
        ref = np.stack([np.bincount(lab, weights=w * orient_by[m, c], minlength=n_labels) for c in range(3)], 1)
        sign = np.sign(np.einsum("lc,lc->l", normals, ref))
        normals *= np.where(sign == 0, 1.0, sign)[:, None]
    offsets = -np.einsum("lc,lc->l", normals, mean)
    return LabelPlanes(normals, offsets, mean, cov, np.maximum(evals, 0.0), wsum)


def robust_weights(residual_m: np.ndarray, huber_scale_m: float, trim_m: float) -> np.ndarray:
    """Huber weights min(1, scale/|r|), zero beyond ``trim_m``."""
    a = np.abs(residual_m)
    w = np.minimum(1.0, huber_scale_m / np.maximum(a, 1e-12))
    w[a > trim_m] = 0.0
    return w


def fit_label_planes_robust(points: np.ndarray, labels: np.ndarray, weights: np.ndarray, n_labels: int,
                            orient_by: np.ndarray | None, huber_scale_m: float, trim_m: float,
                            iterations: int = 3) -> LabelPlanes:
    """Iteratively reweighted least squares (Huber, trimmed) for every label at once.

    A label whose trimmed weight vanishes keeps its previous fit.
    """
    fit = fit_label_planes(points, labels, weights, n_labels, orient_by)
    has = labels >= 0
    for _ in range(iterations):
        r = np.zeros(len(points))
        r[has] = fit.distances(points[has], labels[has])
        w = weights * robust_weights(r, huber_scale_m, trim_m)
        w[~has] = 0.0
        new = fit_label_planes(points, labels, w, n_labels, orient_by)
        keep = new.weight <= 0
        for name in ("normals", "offsets", "centroids", "covariances", "eigenvalues"):
            getattr(new, name)[keep] = getattr(fit, name)[keep]
        # keep the orientation stable across iterations
        flip = np.einsum("lc,lc->l", new.normals, fit.normals) < 0
        new.normals[flip] *= -1
        new.offsets[flip] *= -1
        new.weight = np.where(keep, fit.weight, new.weight)
        fit = new
    return fit


def plane_basis(normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors (u, v) with u x v = normal."""
    helper = np.array([1.0, 0.0, 0.0]) if abs(normal[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(helper, normal)
    u /= np.linalg.norm(u)
    v = np.cross(normal, u)
    return u, v


@dataclass
class Planarity:
    """How planar one point set is, against its fitted plane.

    rms_m:            RMS point-to-plane distance, metres.
    curvature_per_m:  largest |principal curvature| of the shape operator estimated from how the point
                      normals turn across the plane (least squares of the normals' tangential components
                      on the plane coordinates), 1/metres; 0 when too few normals are usable. A cylinder
                      of radius R gives 1/R, a plane (noise only) about 0.
    width_m:          width of the point set (sqrt(12 x) of its middle covariance eigenvalue x), metres.
    area_m2:          area of the occupied cells (side = cell_m) of the points projected on the plane.
    """

    rms_m: float
    curvature_per_m: float
    width_m: float
    area_m2: float


def planarity(points: np.ndarray, point_normals: np.ndarray, normal_usable: np.ndarray, normal: np.ndarray,
              offset: float, cell_m: float) -> Planarity:
    """Residual, curvature, width and area statistics of ``points`` (N, 3) against the plane.

    point_normals (N, 3) unit; normal_usable (N,) bool marks the normals that describe the surface
    locally (not blended across a crease) and may enter the curvature estimate.
    """
    h = points @ normal + offset
    rms = float(np.sqrt(np.mean(h * h))) if len(h) else 0.0
    u_axis, v_axis = plane_basis(normal)
    c = points - points.mean(0)
    uv = np.stack([c @ u_axis, c @ v_axis], 1)
    cells = np.unique(np.floor(uv / cell_m).astype(np.int64), axis=0)
    area = float(len(cells) * cell_m * cell_m)
    width = float(np.sqrt(12.0 * max(np.linalg.eigvalsh(uv.T @ uv / max(len(uv), 1))[0], 0.0)))
    kappa = 0.0
    use = normal_usable
    if use.sum() >= 10:
        nt = np.stack([point_normals[use] @ u_axis, point_normals[use] @ v_axis], 1)
        design = np.concatenate([uv[use], np.ones((int(use.sum()), 1))], 1)
        jac = np.linalg.lstsq(design, nt, rcond=None)[0][:2]        # d(n_t) / d(u, v)
        kappa = float(np.max(np.abs(np.linalg.eigvalsh(0.5 * (jac + jac.T)))))
    return Planarity(rms, kappa, width, area)
