"""Fragment plane detection on synthetic surface point clouds (4 cm sampling, 5 mm noise, noisy normals)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
from scipy.spatial import cKDTree

from planarrecon_blender.core.config import DetectConfig
from planarrecon_blender.core.detect.planes import FragmentPlane, detect_fragment_planes
from planarrecon_blender.core.errors import InputError

VOXEL = 0.04


# ----------------------------------------------------------------------------- synthetic clouds
@dataclass
class Face:
    """A GT rectangle: origin + a*u + b*v, 0 <= a <= size_u, 0 <= b <= size_v; normal = the observed side."""

    gid: int
    origin: np.ndarray
    u: np.ndarray
    v: np.ndarray
    size_u: float
    size_v: float
    normal: np.ndarray

    @property
    def offset(self) -> float:
        return float(-self.normal @ self.origin)


@dataclass
class Cloud:
    points: np.ndarray    # (N, 3) float32
    normals: np.ndarray   # (N, 3) float32
    weights: np.ndarray   # (N,) float32
    gt: np.ndarray        # (N,) int64 face id, or -1 (sphere) / -2 (cylinder) / -3 (outlier)
    faces: list[Face]


def tilt_normals(n: np.ndarray, rng: np.random.Generator, lo_deg: float, hi_deg: float) -> np.ndarray:
    """Rotate each unit normal by a random angle in [lo, hi] degrees about a random tangent axis."""
    ang = np.radians(rng.uniform(lo_deg, hi_deg, len(n)))
    r = rng.normal(size=(len(n), 3))
    t = r - np.einsum("nc,nc->n", r, n)[:, None] * n
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    return n * np.cos(ang)[:, None] + t * np.sin(ang)[:, None]


def sample_face(face: Face, rng, spacing=VOXEL, noise_m=0.005, normal_deg=(5.0, 10.0), exclude=None):
    a = np.arange(spacing / 2, face.size_u, spacing)
    b = np.arange(spacing / 2, face.size_v, spacing)
    A, B = (g.ravel() for g in np.meshgrid(a, b, indexing="ij"))
    A = A + rng.uniform(-0.25, 0.25, A.size) * spacing
    B = B + rng.uniform(-0.25, 0.25, B.size) * spacing
    p = face.origin + A[:, None] * face.u + B[:, None] * face.v
    if exclude is not None:
        p = p[~exclude(p)]
    p = p + rng.normal(0, noise_m, len(p))[:, None] * face.normal
    n = tilt_normals(np.tile(face.normal, (len(p), 1)), rng, *normal_deg)
    return p, n


def box_faces(lo, hi, first_gid: int, inward: bool, skip_bottom: bool) -> list[Face]:
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    ex = hi - lo
    X, Y, Z = np.eye(3)
    s = -1.0 if inward else 1.0
    spec = [("bottom", lo, X, Y, ex[0], ex[1], -Z), ("top", lo + ex[2] * Z, X, Y, ex[0], ex[1], Z),
            ("front", lo, X, Z, ex[0], ex[2], -Y), ("back", lo + ex[1] * Y, X, Z, ex[0], ex[2], Y),
            ("left", lo, Y, Z, ex[1], ex[2], -X), ("right", lo + ex[0] * X, Y, Z, ex[1], ex[2], X)]
    faces = []
    for name, o, u, v, su, sv, n in spec:
        if skip_bottom and name == "bottom":
            continue
        faces.append(Face(first_gid + len(faces), o, u, v, su, sv, s * n))
    return faces


def room_cloud(seed: int = 0, size=(4.0, 3.0, 2.5), clutter: bool = True, tables: bool = True,
               noise_m: float = 0.005, normal_deg=(5.0, 10.0), outlier_fraction: float = 0.0) -> Cloud:
    """A box room (inward normals), two tables of equal height (tops coplanar, 0.3 m apart), a sphere and
    a floor-to-ceiling cylinder. Every surface sampled at 4 cm with Gaussian noise along the normal."""
    rng = np.random.default_rng(seed)
    W, D, H = size
    faces = box_faces([0, 0, 0], [W, D, H], 0, inward=True, skip_bottom=False)
    footprints = []
    if tables:
        for x0 in (0.8, 0.8 + 0.8 + 0.3):
            lo, hi = np.array([x0, 1.6, 0.0]), np.array([x0 + 0.8, 2.2, 0.75])
            faces += box_faces(lo, hi, len(faces), inward=False, skip_bottom=True)
            footprints.append((lo, hi))

    def under_tables(p):
        m = np.zeros(len(p), bool)
        for lo, hi in footprints:
            m |= (p[:, 0] > lo[0]) & (p[:, 0] < hi[0]) & (p[:, 1] > lo[1]) & (p[:, 1] < hi[1]) & (p[:, 2] < 0.01)
        return m

    pts, nrm, gt = [], [], []
    for f in faces:
        p, n = sample_face(f, rng, noise_m=noise_m, normal_deg=normal_deg,
                           exclude=under_tables if f.gid == 0 else None)
        pts.append(p), nrm.append(n), gt.append(np.full(len(p), f.gid))
    if clutter:
        # sphere of radius 0.3 m resting on the floor
        c, r = np.array([0.7, 0.7, 0.3]), 0.3
        k = int(4 * np.pi * r * r / VOXEL ** 2)
        d = rng.normal(size=(k, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        pts.append(c + d * (r + rng.normal(0, noise_m, (k, 1)))), nrm.append(tilt_normals(d, rng, *normal_deg))
        gt.append(np.full(k, -1))
        # floor-to-ceiling column of radius 0.2 m
        cx, cy, rc = 3.3, 0.7, 0.2
        k = int(2 * np.pi * rc * H / VOXEL ** 2)
        t = rng.uniform(0, 2 * np.pi, k)
        z = rng.uniform(0, H, k)
        radial = np.stack([np.cos(t), np.sin(t), np.zeros(k)], 1)
        p = np.array([cx, cy, 0.0]) + radial * (rc + rng.normal(0, noise_m, (k, 1)))
        p[:, 2] = z
        pts.append(p), nrm.append(tilt_normals(radial, rng, *normal_deg)), gt.append(np.full(k, -2))
    if outlier_fraction > 0:
        k = int(outlier_fraction * sum(len(p) for p in pts))
        pts.append(rng.uniform([0, 0, 0], [W, D, H], (k, 3)))
        nrm.append(tilt_normals(np.tile([0.0, 0.0, 1.0], (k, 1)), rng, 0, 90)), gt.append(np.full(k, -3))
    P = np.concatenate(pts).astype(np.float32)
    N = np.concatenate(nrm).astype(np.float32)
    return Cloud(P, N, np.ones(len(P), np.float32), np.concatenate(gt).astype(np.int64), faces)


# ----------------------------------------------------------------------------- scoring
def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(a @ b, -1.0, 1.0))))


def score(cloud: Cloud, planes: list[FragmentPlane]):
    """Per detected plane: its GT ids (by exact point lookup). Returns (majority gt per plane,
    purity per plane, {face gid: [plane indices whose majority it is]}, coverage per face)."""
    tree = cKDTree(cloud.points)
    majority, purity, by_face = [], [], {f.gid: [] for f in cloud.faces}
    covered = np.zeros(len(cloud.points), bool)
    for k, pl in enumerate(planes):
        d, i = tree.query(pl.points)
        assert d.max() < 1e-6, "output points must be input points"
        ids, cnt = np.unique(cloud.gt[i], return_counts=True)
        g = int(ids[np.argmax(cnt)])
        majority.append(g)
        purity.append(cnt.max() / cnt.sum())
        if g >= 0:
            by_face[g].append(k)
        covered[i] = True
    coverage = {f.gid: covered[cloud.gt == f.gid].mean() for f in cloud.faces}
    return majority, purity, by_face, coverage, covered


# ----------------------------------------------------------------------------- tests
@pytest.fixture(scope="module")
def room():
    cloud = room_cloud(seed=3)
    planes = detect_fragment_planes(cloud.points, cloud.normals, cloud.weights, VOXEL, DetectConfig())
    return cloud, planes


def test_every_face_is_one_accurate_plane(room):
    cloud, planes = room
    majority, purity, by_face, coverage, _ = score(cloud, planes)
    for f in cloud.faces:
        assert len(by_face[f.gid]) == 1, f"face {f.gid} -> planes {by_face[f.gid]}"
        pl = planes[by_face[f.gid][0]]
        assert angle_deg(pl.normal, f.normal) < 3.0, (f.gid, pl.normal, f.normal)
        assert abs(pl.offset - f.offset) < 0.02, (f.gid, pl.offset, f.offset)
        assert coverage[f.gid] > 0.85, (f.gid, coverage[f.gid])
    assert min(purity) > 0.95
    assert len(planes) == len(cloud.faces)


def test_curved_clutter_is_rejected(room):
    cloud, planes = room
    majority, _, _, _, covered = score(cloud, planes)
    assert all(g >= 0 for g in majority), majority
    for g in (-1, -2):  # sphere, cylinder: (almost) none of their points in any plane
        assert covered[cloud.gt == g].mean() < 0.05, (g, covered[cloud.gt == g].mean())


def test_coplanar_table_tops_stay_separate(room):
    cloud, planes = room
    _, _, by_face, _, _ = score(cloud, planes)
    tops = [f for f in cloud.faces if f.gid > 5 and f.normal[2] > 0.9]
    assert len(tops) == 2 and abs(tops[0].offset - tops[1].offset) < 1e-9
    a, b = by_face[tops[0].gid], by_face[tops[1].gid]
    assert len(a) == 1 and len(b) == 1 and a[0] != b[0]


def test_points_belong_to_at_most_one_plane(room):
    cloud, planes = room
    allp = np.concatenate([p.points for p in planes])
    assert len(np.unique(allp, axis=0)) == len(allp)
    for p in planes:
        assert p.points.dtype == np.float32 and p.points.shape[1] == 3
        assert abs(np.linalg.norm(p.normal) - 1) < 1e-9 and p.normal.dtype == np.float64
        assert p.support >= DetectConfig().min_voxels
        assert np.abs(p.points @ p.normal + p.offset).max() < DetectConfig().distance_threshold_m
        # normals face the observed side: for the room faces, towards the room's interior
    assert [p.support for p in planes] == sorted((p.support for p in planes), reverse=True)


def test_curved_clutter_is_rejected_when_it_breaks_into_strips():
    """At 1 cm noise the column falls apart into narrow near-planar strips; their normals still turn
    across them, so the curvature test must reject them (without it, about ten strips survive)."""
    cloud = room_cloud(seed=0, size=(3.0, 2.5, 2.4), tables=False, noise_m=0.01, normal_deg=(5.0, 15.0))
    planes = detect_fragment_planes(cloud.points, cloud.normals, cloud.weights, VOXEL, DetectConfig())
    majority, _, by_face, _, covered = score(cloud, planes)
    assert all(g >= 0 for g in majority), majority
    assert covered[cloud.gt == -2].mean() < 0.05 and covered[cloud.gt == -1].mean() < 0.05
    assert all(len(by_face[f.gid]) == 1 for f in cloud.faces)


@pytest.mark.parametrize("crease_deg", [8.0, 20.0])
def test_shallow_crease_gives_two_planes(crease_deg):
    """Two 2 m x 2 m planes meeting at a shallow angle: region growing leaks across the crease; the
    split step must recover both planes."""
    rng = np.random.default_rng(1)
    a = np.radians(crease_deg)
    f0 = Face(0, np.zeros(3), np.eye(3)[0], np.eye(3)[1], 2.0, 2.0, np.eye(3)[2])
    f1 = Face(1, np.array([2.0, 0.0, 0.0]), np.array([np.cos(a), 0.0, np.sin(a)]), np.eye(3)[1], 2.0, 2.0,
              np.array([-np.sin(a), 0.0, np.cos(a)]))
    parts = [sample_face(f, rng) for f in (f0, f1)]
    cloud = Cloud(np.concatenate([p for p, _ in parts]).astype(np.float32),
                  np.concatenate([n for _, n in parts]).astype(np.float32),
                  np.ones(sum(len(p) for p, _ in parts), np.float32),
                  np.concatenate([np.full(len(p), k) for k, (p, _) in enumerate(parts)]), [f0, f1])
    planes = detect_fragment_planes(cloud.points, cloud.normals, cloud.weights, VOXEL, DetectConfig())
    majority, purity, by_face, coverage, _ = score(cloud, planes)
    assert len(planes) == 2 and sorted(majority) == [0, 1]
    for f in (f0, f1):
        pl = planes[by_face[f.gid][0]]
        assert angle_deg(pl.normal, f.normal) < 1.0 and coverage[f.gid] > 0.9
    assert min(purity) > 0.95


def test_outliers_and_normal_orientation():
    cloud = room_cloud(seed=5, size=(3.0, 2.5, 2.4), tables=False, outlier_fraction=0.05,
                       noise_m=0.008)
    planes = detect_fragment_planes(cloud.points, cloud.normals, cloud.weights, VOXEL, DetectConfig())
    majority, purity, by_face, coverage, covered = score(cloud, planes)
    for f in cloud.faces:
        assert len(by_face[f.gid]) == 1
        pl = planes[by_face[f.gid][0]]
        assert pl.normal @ f.normal > np.cos(np.radians(3.0))   # same side, not flipped
        assert abs(pl.offset - f.offset) < 0.02
    assert covered[cloud.gt == -3].mean() < 0.2  # only outliers lying within the walls' band join them


def test_empty_and_tiny_inputs():
    cfg = DetectConfig()
    z = np.zeros((0, 3), np.float32)
    assert detect_fragment_planes(z, z, np.zeros(0, np.float32), VOXEL, cfg) == []
    rng = np.random.default_rng(0)
    p = rng.uniform(0, 1, (20, 3)).astype(np.float32)
    assert detect_fragment_planes(p, p, np.ones(20, np.float32), VOXEL, cfg) == []
    # non-finite points are ignored, not fatal
    f = Face(0, np.zeros(3), np.eye(3)[0], np.eye(3)[1], 1.0, 1.0, np.eye(3)[2])
    pp, nn = sample_face(f, rng)
    pp[::50] = np.nan
    planes = detect_fragment_planes(pp.astype(np.float32), nn.astype(np.float32),
                                    np.ones(len(pp), np.float32), VOXEL, cfg)
    assert len(planes) == 1 and np.isfinite(planes[0].points).all()


def test_bad_shapes_raise_input_error():
    cfg = DetectConfig()
    with pytest.raises(InputError):
        detect_fragment_planes(np.zeros((5, 2), np.float32), np.zeros((5, 2), np.float32),
                               np.ones(5, np.float32), VOXEL, cfg)
    with pytest.raises(InputError):
        detect_fragment_planes(np.zeros((5, 3), np.float32), np.zeros((5, 3), np.float32),
                               np.ones(4, np.float32), VOXEL, cfg)


def rough_far_wall(rng, noise_m: float = 0.02):
    """A 3 m x 2.4 m wall (z = 0, normal +z) whose left third is sampled cleanly and whose right two
    thirds look like a far surface in noisy depth: 2 cm position noise and input normals tilted by
    20-45 degrees. Plus a clean floor at right angles along its lower edge."""
    wall_clean = Face(0, np.zeros(3), np.eye(3)[0], np.eye(3)[1], 1.0, 2.4, np.eye(3)[2])
    wall_rough = Face(0, np.array([1.0, 0.0, 0.0]), np.eye(3)[0], np.eye(3)[1], 2.0, 2.4, np.eye(3)[2])
    floor = Face(1, np.array([0.0, 0.0, 0.02]), np.eye(3)[0], np.eye(3)[2], 3.0, 1.5, np.eye(3)[1])
    parts = [sample_face(wall_clean, rng), sample_face(wall_rough, rng, noise_m=noise_m, normal_deg=(20.0, 45.0)),
             sample_face(floor, rng)]
    gt = np.concatenate([np.full(len(parts[0][0]), 0), np.full(len(parts[1][0]), 0), np.full(len(parts[2][0]), 1)])
    rough = np.concatenate([np.zeros(len(parts[0][0]), bool), np.ones(len(parts[1][0]), bool),
                            np.zeros(len(parts[2][0]), bool)])
    cloud = Cloud(np.concatenate([p for p, _ in parts]).astype(np.float32),
                  np.concatenate([n for _, n in parts]).astype(np.float32),
                  np.ones(len(gt), np.float32), gt.astype(np.int64), [wall_clean, floor])
    return cloud, rough


def test_rough_far_surface_is_absorbed_by_the_plane_next_to_it():
    """Noisy far depth makes a wall rough at the voxel scale: its fine normals fail the normal test,
    so region growing stops at the clean part. The absorption step lets the accepted wall take the
    rough part by the normal of a wider neighbourhood, without taking floor points or moving the plane."""
    cloud, rough = rough_far_wall(np.random.default_rng(3))
    kept = []
    for steps in (0, DetectConfig().absorb_steps):
        config = DetectConfig(absorb_steps=steps, coarse_pass=False)
        planes = detect_fragment_planes(cloud.points, cloud.normals, cloud.weights, VOXEL, config)
        majority, purity, by_face, coverage, covered = score(cloud, planes)
        assert len(by_face[0]) >= 1 and len(by_face[1]) == 1
        wall = planes[by_face[0][0]]
        assert angle_deg(wall.normal, np.eye(3)[2]) < 3.0 and abs(wall.offset) < 0.01
        assert min(purity) > 0.97
        kept.append(covered[rough].mean())
    assert kept[0] < 0.6, kept       # without absorption most of the rough part is lost ...
    assert kept[1] > 0.9, kept       # ... with it, nearly all of it joins the wall



def rough_face_cloud(face: Face, rng, noise_m: float = 0.02) -> Cloud:
    p, n = sample_face(face, rng, noise_m=noise_m, normal_deg=(20.0, 45.0))
    return Cloud(p.astype(np.float32), n.astype(np.float32), np.ones(len(p), np.float32),
                 np.full(len(p), face.gid, np.int64), [face])


def test_coarse_pass_finds_a_plane_seen_only_in_noisy_depth():
    """A window pane 1.2 m x 1 m seen only far away (2.5 cm noise, normals 20-45 deg off), with no clean
    plane next to it: the voxel-scale pass finds no seed; the coarse pass finds the plane."""
    pane = Face(0, np.zeros(3), np.eye(3)[0], np.eye(3)[2], 1.2, 1.0, -np.eye(3)[1])
    cloud = rough_face_cloud(pane, np.random.default_rng(5), noise_m=0.025)
    fine_only = detect_fragment_planes(cloud.points, cloud.normals, cloud.weights, VOXEL, DetectConfig(coarse_pass=False))
    assert score(cloud, fine_only)[4].mean() < 0.3
    planes = detect_fragment_planes(cloud.points, cloud.normals, cloud.weights, VOXEL, DetectConfig())
    majority, purity, by_face, coverage, covered = score(cloud, planes)
    assert len(by_face[0]) == 1 and coverage[0] > 0.85
    pl = planes[by_face[0][0]]
    assert angle_deg(pl.normal, pane.normal) < 3.0 and abs(pl.offset - pane.offset) < 0.01


def test_coarse_pass_rejects_noisy_curved_clutter():
    """The sphere and the column of the room at 2 cm noise: rough at the voxel scale, but their wide
    normals still turn across them, so the coarse pass must not make planes of them."""
    cloud = room_cloud(seed=2, size=(3.0, 2.5, 2.4), tables=False, noise_m=0.02, normal_deg=(20.0, 45.0))
    planes = detect_fragment_planes(cloud.points, cloud.normals, cloud.weights, VOXEL, DetectConfig())
    majority, _, by_face, _, covered = score(cloud, planes)
    assert all(g >= 0 for g in majority), majority
    assert covered[cloud.gt == -2].mean() < 0.1 and covered[cloud.gt == -1].mean() < 0.1
    assert all(len(by_face[f.gid]) >= 1 for f in cloud.faces)


def test_coarse_pass_runs_when_the_first_pass_finds_no_region_at_all():
    """A fragment that saw nothing but one far, rough pane (3 cm noise): the voxel-scale pass has no
    seed anywhere, and the coarse pass must still run."""
    pane = Face(0, np.zeros(3), np.eye(3)[0], np.eye(3)[2], 1.2, 1.0, -np.eye(3)[1])
    cloud = rough_face_cloud(pane, np.random.default_rng(5), noise_m=0.03)
    assert detect_fragment_planes(cloud.points, cloud.normals, cloud.weights, VOXEL, DetectConfig(coarse_pass=False)) == []
    planes = detect_fragment_planes(cloud.points, cloud.normals, cloud.weights, VOXEL, DetectConfig())
    majority, purity, by_face, coverage, covered = score(cloud, planes)
    assert len(by_face[0]) == 1 and coverage[0] > 0.8


def test_incremental_growth_equals_full_propagation_steps():
    """grow re-evaluates only the points whose own or neighbours' labels changed: the same labels as
    running propagate over every point at every step."""
    from planarrecon_blender.core.detect.normals import knn_neighbourhoods, pca_normals
    from planarrecon_blender.core.detect.refit import fit_label_planes
    from planarrecon_blender.core.detect.region_growing import grow, propagate

    rng = np.random.default_rng(5)
    # two walls meeting at a corner plus a box, 2 cm voxels, 5 mm noise
    u, v = np.meshgrid(np.arange(0, 1.2, 0.02), np.arange(0, 1.0, 0.02))
    a = np.stack([u.ravel(), np.zeros(u.size), v.ravel()], 1)
    b = np.stack([np.zeros(u.size), u.ravel(), v.ravel()], 1)
    c = rng.uniform([0.3, 0.3, 0.0], [0.6, 0.6, 0.3], (800, 3))
    x = np.concatenate([a, b, c]) + rng.normal(0, 0.005, (2 * u.size + 800, 3))
    nbr_idx, nbr_dist = knn_neighbourhoods(x, 12, 0.06)
    normals, variation = pca_normals(x, nbr_idx, np.zeros_like(x))
    flat = variation < 0.02
    labels = np.full(len(x), -1)
    labels[: u.size: 7] = 0          # sparse seeds on both walls
    labels[u.size:2 * u.size: 7] = 1
    fit = fit_label_planes(x, labels, np.ones(len(x)), 2, normals)
    nbr_ok = (nbr_idx >= 0) & (nbr_dist <= 0.05)
    args = (nbr_idx, nbr_ok, x, normals, normals, flat, fit, np.ones(2, bool), 0.03, np.cos(np.radians(25)), 0.001)
    full = labels
    for steps in range(1, 9):
        full = propagate(full, *args)
        assert np.array_equal(grow(labels, *args, steps=steps), full)
    seeds = (labels >= 0).sum()
    assert (full >= 0).sum() > 2 * seeds                                    # the walls did grow
    assert np.array_equal(propagate(full, *args), full)                     # ... to a fixed point: the early exit ran


def test_closed_form_smallest_eigenpairs_match_lapack():
    """The vectorised 3 x 3 solver of the PCA normals against numpy's eigh, degenerate matrices included."""
    from planarrecon_blender.core.detect.normals import smallest_eigenpairs

    rng = np.random.default_rng(2)
    a = rng.normal(size=(3000, 3, 3))
    a = a @ a.transpose(0, 2, 1)
    rot, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    a[0] = 2.0 * np.eye(3)                                                  # isotropic
    a[1] = rot @ np.diag([1e-7, 1.0, 1.0]) @ rot.T                          # a disc (a flat patch)
    a[2] = rot @ np.diag([1e-7, 1e-7, 1.0]) @ rot.T                         # a line
    a[3] = np.zeros((3, 3))
    u = rng.normal(size=(50, 3))
    a[4:54] = u[:, :, None] * u[:, None, :]                                 # rank 1
    lam, vec = smallest_eigenpairs(a[:, 0, 0], a[:, 0, 1], a[:, 0, 2], a[:, 1, 1], a[:, 1, 2], a[:, 2, 2])
    ref = np.linalg.eigh(a)[0][:, 0]
    scale = np.maximum(np.abs(np.linalg.eigh(a)[0]).max(1), 1e-12)
    assert np.all(np.abs(lam - ref) <= 1e-7 * scale)
    assert np.allclose(np.linalg.norm(vec, axis=1), 1.0)
    residual = np.linalg.norm(np.einsum("nij,nj->ni", a, vec) - lam[:, None] * vec, axis=1)
    assert np.all(residual <= 1e-7 * scale)
    assert abs(vec[1] @ rot[:, 0]) > 1 - 1e-12                              # the disc's normal
    assert abs(vec[2] @ rot[:, 2]) < 1e-9                                   # orthogonal to the line


def test_grouped_plane_fits_match_per_label_least_squares():
    """fit_label_planes (all labels in one weighted pass) against one eigen-decomposition per label."""
    from planarrecon_blender.core.detect.refit import fit_label_planes

    rng = np.random.default_rng(4)
    x = rng.normal(size=(600, 3)) * [2.0, 1.0, 0.01] + [100.0, -50.0, 3.0]   # far from the origin
    labels = rng.integers(-1, 5, 600)
    labels[labels == 3] = -1                                                 # label 3 empty
    w = rng.uniform(0.0, 2.0, 600)
    fit = fit_label_planes(x, labels, w, 5, orient_by=np.tile([0.0, 0.0, -1.0], (600, 1)))
    for lab in range(5):
        m = labels == lab
        if not m.any():
            assert fit.weight[lab] == 0
            continue
        mean = (w[m, None] * x[m]).sum(0) / w[m].sum()
        cov = ((x[m] - mean) * w[m, None]).T @ (x[m] - mean) / w[m].sum()
        evals, evecs = np.linalg.eigh(cov)
        n = evecs[:, 0] if evecs[2, 0] < 0 else -evecs[:, 0]
        assert np.allclose(fit.centroids[lab], mean, atol=1e-9)
        assert np.allclose(fit.covariances[lab], cov, atol=1e-9)
        assert np.allclose(fit.normals[lab], n, atol=1e-9)
        assert abs(fit.offsets[lab] + n @ mean) < 1e-8


def test_knn_with_duplicate_points_excludes_only_the_point_itself():
    """A duplicate point may come before the point itself in the k-d tree's answer; it is still a
    neighbour, and the point itself never is."""
    from planarrecon_blender.core.detect.normals import knn_neighbourhoods

    rng = np.random.default_rng(1)
    x = rng.uniform(0, 1, (200, 3))
    x = np.concatenate([x, x[:20]])                                          # 20 duplicates
    idx, dist = knn_neighbourhoods(x, 6, 0.5)
    assert not (idx == np.arange(len(x))[:, None]).any()
    assert all((idx[i] == 200 + i).any() and (idx[200 + i] == i).any() for i in range(20))
    unique = x[:200]
    idx_u, dist_u = knn_neighbourhoods(unique, 6, 0.5)
    d_ref, i_ref = cKDTree(unique).query(unique, k=7, distance_upper_bound=0.5)
    assert np.array_equal(idx_u, np.where(i_ref[:, 1:] < 200, i_ref[:, 1:], -1))
    assert np.allclose(np.where(np.isfinite(dist_u), dist_u, -1), np.where(np.isfinite(d_ref[:, 1:]), d_ref[:, 1:], -1))


def test_components_do_not_depend_on_the_order_of_the_pairs():
    """The graph is built in CSR form directly from ascending pairs; other orders are sorted first."""
    from planarrecon_blender.core.detect.region_growing import components

    rng = np.random.default_rng(3)
    n = 300
    pi, pj = rng.integers(0, n, 400), rng.integers(0, n, 400)
    lo, hi = np.minimum(pi, pj), np.maximum(pi, pj)
    key = np.unique(lo * n + hi)
    pi, pj = key // n, key % n                                          # ascending, as adjacency_pairs gives
    edge = rng.random(len(pi)) < 0.7
    node = rng.random(n) < 0.9
    ref = components(n, pi, pj, edge, node, 2)
    perm = rng.permutation(len(pi))
    assert np.array_equal(components(n, pi[perm], pj[perm], edge[perm], node, 2), ref)
    # the same partition as a plain union-find over the kept edges
    parent = np.arange(n)

    def root(a):
        while parent[a] != a:
            a = parent[a]
        return a
    for a, b, e in zip(pi, pj, edge):
        if e and node[a] and node[b]:
            parent[root(a)] = root(b)
    roots = np.array([root(a) for a in range(n)])
    sizes = np.bincount(roots[node], minlength=n)
    for a in range(n):
        for b in range(a + 1, n):
            if ref[a] >= 0 and ref[b] >= 0:
                assert (ref[a] == ref[b]) == (roots[a] == roots[b])
        assert (ref[a] >= 0) == (node[a] and sizes[roots[a]] >= 2)
