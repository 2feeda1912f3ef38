"""core.neural.cluster: mean-shift on synthetic clusters and plane fitting of clusters."""

import numpy as np
import pytest
import torch

from planarrecon_blender.core.eval.metrics import rand_index
from planarrecon_blender.core.neural.cluster import (MeanShiftConfig, cluster_voxels, fit_cluster_planes,
                                                     mean_shift)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def blobs(centres, n, sigma, seed=0):
    g = torch.Generator().manual_seed(seed)
    c = torch.as_tensor(centres, dtype=torch.float32)
    x = torch.cat([ci + sigma * torch.randn(n, c.shape[1], generator=g) for ci in c])
    truth = torch.arange(len(c)).repeat_interleave(n)
    return x, truth


def test_mean_shift_recovers_separated_clusters_exactly():
    centres = [[0, 0, 0, 0, 0, 0], [4, 0, 0, 0, 0, 0], [0, 4, 0, 3, 0, 0], [0, 0, -4, 0, 0, 5]]
    x, truth = blobs(centres, 400, 0.25)
    labels, modes = mean_shift(x, torch.ones(len(x)), MeanShiftConfig())
    assert len(modes) == 4 and bool((labels >= 0).all())
    assert rand_index(truth.numpy(), labels.numpy()) == 1.0
    # each mode sits at its cluster's centre
    for k in range(4):
        members = x[labels == k]
        assert torch.allclose(modes[k], members.mean(0), atol=0.1)


def test_mean_shift_is_deterministic_and_drops_small_and_far_points():
    x, _ = blobs([[0] * 6, [5] * 6], 300, 0.2, seed=1)
    stray = torch.tensor([[20.0] * 6, [-20.0] * 6])
    tiny, _ = blobs([[0, 9, 0, 0, 0, 0]], 8, 0.05, seed=2)                  # 8 points < min_voxels
    pts = torch.cat([x, stray, tiny])
    a, _ = mean_shift(pts, torch.ones(len(pts)), MeanShiftConfig(min_voxels=20))
    b, _ = mean_shift(pts, torch.ones(len(pts)), MeanShiftConfig(min_voxels=20))
    assert torch.equal(a, b)
    assert set(a[:600].tolist()) == {0, 1}
    assert bool((a[600:] == -1).all())


def test_zero_weight_points_do_not_form_clusters():
    x, _ = blobs([[0] * 6, [5] * 6], 300, 0.2, seed=3)
    w = torch.ones(len(x))
    w[300:] = 0.0
    labels, modes = mean_shift(x, w, MeanShiftConfig())
    assert len(modes) == 1 and bool((labels[:300] == 0).all())


def test_cluster_voxels_separates_coplanar_surfaces_by_their_votes():
    # two table tops at the same height (same normal) 1.5 m apart: only the centroid votes differ
    g = torch.Generator().manual_seed(4)
    n = torch.tensor([[0.0, 0.0, 1.0]]).repeat(600, 1) + 0.03 * torch.randn(600, 3, generator=g)
    n = n / n.norm(dim=1, keepdim=True)
    votes = torch.cat([torch.tensor([0.0, 0.0, 0.75]).repeat(300, 1), torch.tensor([1.5, 0.0, 0.75]).repeat(300, 1)])
    votes = votes + 0.05 * torch.randn(600, 3, generator=g)
    labels = cluster_voxels(n, votes, torch.ones(600))
    truth = np.repeat([0, 1], 300)
    assert rand_index(truth, labels.numpy()) == 1.0
    # and a wall next to the floor, same vote: split by the normal
    n2 = torch.cat([torch.tensor([[0.0, 0.0, 1.0]]).repeat(300, 1), torch.tensor([[1.0, 0.0, 0.0]]).repeat(300, 1)])
    labels2 = cluster_voxels(n2, torch.zeros(600, 3), torch.ones(600))
    assert rand_index(truth, labels2.numpy()) == 1.0


def test_fit_cluster_planes_gives_the_plane_and_a_robust_offset():
    rng = np.random.default_rng(5)
    normal = np.array([0.0, 0.6, 0.8])
    d = -1.2
    e1, e2 = np.array([1.0, 0, 0]), np.cross(normal, [1.0, 0, 0])
    uv = rng.uniform(-1, 1, (200, 2))
    pts = -d * normal + uv[:, :1] * e1 + uv[:, 1:] * e2
    pts[:20] += 0.5 * normal                                               # 10 % outliers off the plane
    pts2 = rng.uniform(-1, 1, (50, 3)) * [1, 1, 0] + [0, 0, 2.0]           # a second cluster: z = 2
    P = np.vstack([pts, pts2])
    N = np.vstack([np.repeat(normal[None], 200, 0), np.repeat([[0.0, 0, 1]], 50, 0)])
    labels = np.r_[np.zeros(200, int), np.ones(50, int), ]
    n_fit, d_fit = fit_cluster_planes(P, N, labels, np.ones(len(P)))
    assert np.allclose(n_fit[0], normal) and np.isclose(d_fit[0], d, atol=1e-9)   # the median ignores outliers
    assert np.allclose(n_fit[1], [0, 0, 1]) and np.isclose(d_fit[1], -2.0)
