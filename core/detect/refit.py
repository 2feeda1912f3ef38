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
        return (np.einsum("nc,nc->n", np.take(self.normals, labels, axis=0), points)
                + np.take(self.offsets, labels))


@dataclass
class LabelGroups:
    """The labelled points of one labelling, grouped by label, with the per-point terms of their
    plane fits, so that every reweighted fit of the same labelling (the robust refit) is one weighted
    sum per label.

    rows (M,): indices of the points with label >= 0, sorted by label (stable); labels (M,) their
    labels; starts (L + 1,) where each label's rows begin; anchors (L, 3) one point of each label
    (metres), about which the moments are taken (precision); terms (10 or 13, M): 1, q, the six
    products q_a q_b of q = point - anchor, and the orientation vectors when given.
    """

    rows: np.ndarray
    labels: np.ndarray
    starts: np.ndarray
    anchors: np.ndarray
    terms: np.ndarray

    @classmethod
    def of(cls, points: np.ndarray, labels: np.ndarray, n_labels: int,
           orient_by: np.ndarray | None = None) -> "LabelGroups":
        rows = np.flatnonzero(labels >= 0)
        rows = rows[np.argsort(labels[rows], kind="stable")]
        lab = labels[rows]
        starts = np.searchsorted(lab, np.arange(n_labels + 1))
        p = np.take(points, rows, axis=0).astype(np.float64)
        anchors = np.zeros((n_labels, 3))
        nonempty = starts[1:] > starts[:-1]
        anchors[nonempty] = p[starts[:-1][nonempty]]
        q = (p - np.take(anchors, lab, axis=0)).T                     # (3, M)
        terms = np.empty((10 if orient_by is None else 13, len(rows)))
        terms[0] = 1.0
        terms[1:4] = q
        for k, (i, j) in enumerate(_PAIRS):
            np.multiply(q[i], q[j], out=terms[4 + k])
        if orient_by is not None:
            terms[10:13] = np.take(orient_by, rows, axis=0).T
        return cls(rows, lab, starts, anchors, terms)

    @property
    def n_labels(self) -> int:
        return len(self.starts) - 1

    def sums(self, values: np.ndarray) -> np.ndarray:
        """Per-label sums (L, C) of ``values`` (C, M), given in the order of ``rows``."""
        out = np.zeros((self.n_labels, values.shape[0]))
        nonempty = self.starts[1:] > self.starts[:-1]
        if nonempty.any():
            out[nonempty] = np.add.reduceat(values, self.starts[:-1][nonempty], axis=1).T
        return out

    def fit(self, weights: np.ndarray) -> LabelPlanes:
        """Weighted least-squares planes of every label; ``weights`` (M,) in the order of ``rows``."""
        n_labels = self.n_labels
        s = self.sums(self.terms * weights[None, :])
        wsum = s[:, 0]
        safe = np.where(wsum > 0, wsum, 1.0)
        mean_q = s[:, 1:4] / safe[:, None]
        second = s[:, 4:10] / safe[:, None]
        cov = np.empty((n_labels, 3, 3))
        for k, (a, b) in enumerate(_PAIRS):
            cov[:, a, b] = cov[:, b, a] = second[:, k] - mean_q[:, a] * mean_q[:, b]
        evals, evecs = np.linalg.eigh(cov)
        normals = evecs[:, :, 0].copy()
        if self.terms.shape[0] > 10:
            sign = np.sign(np.einsum("lc,lc->l", normals, s[:, 10:13]))
            normals *= np.where(sign == 0, 1.0, sign)[:, None]
        mean = self.anchors + mean_q
        offsets = -np.einsum("lc,lc->l", normals, mean)
        return LabelPlanes(normals, offsets, mean, cov, np.maximum(evals, 0.0), wsum)


def fit_label_planes(points: np.ndarray, labels: np.ndarray, weights: np.ndarray, n_labels: int,
                     orient_by: np.ndarray | None = None) -> LabelPlanes:
    """Weighted least-squares planes (smallest covariance eigenvector) of every label at once.

    Points with label < 0 or weight 0 are ignored. With ``orient_by`` (N, 3), each normal is flipped
    to agree with the weighted mean of those vectors over its label.
    """
    g = LabelGroups.of(points, labels, n_labels, orient_by)
    return g.fit(np.maximum(np.take(weights, g.rows).astype(np.float64), 0.0))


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
    g = LabelGroups.of(points, labels, n_labels, orient_by)
    w0 = np.maximum(np.take(weights, g.rows).astype(np.float64), 0.0)
    fit = g.fit(w0)
    p, lab = np.take(points, g.rows, axis=0), g.labels
    for _ in range(iterations):
        new = g.fit(w0 * robust_weights(fit.distances(p, lab), huber_scale_m, trim_m))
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
    cells = np.floor(uv / cell_m).astype(np.int64)
    cells -= cells.min(0) if len(cells) else 0
    n_cells = len(np.unique(cells[:, 0] * (int(cells[:, 1].max(initial=0)) + 1) + cells[:, 1]))
    area = float(n_cells * cell_m * cell_m)
    width = float(np.sqrt(12.0 * max(np.linalg.eigvalsh(uv.T @ uv / max(len(uv), 1))[0], 0.0)))
    kappa = 0.0
    use = normal_usable
    if use.sum() >= 10:
        nt = np.stack([point_normals[use] @ u_axis, point_normals[use] @ v_axis], 1)
        design = np.concatenate([uv[use], np.ones((int(use.sum()), 1))], 1)
        jac = np.linalg.lstsq(design, nt, rcond=None)[0][:2]        # d(n_t) / d(u, v)
        kappa = float(np.max(np.abs(np.linalg.eigvalsh(0.5 * (jac + jac.T)))))
    return Planarity(rms, kappa, width, area)
