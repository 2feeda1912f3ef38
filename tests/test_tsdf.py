"""TSDF fusion into the sparse volume, and surface points taken from it."""

import numpy as np
import pytest
import torch

from planarrecon_blender.core.geometry.fragments import fragment_bounds
from planarrecon_blender.core.geometry.surface import surface_points
from planarrecon_blender.core.geometry.tsdf import (DepthView, SparseVolume, integrate_tsdf, pack_coords,
                                                     unpack_keys)
from tests.scenes import intrinsics, orbit_poses, render, room_scene

VOXEL = 0.04
TRUNC = 3 * VOXEL
MAX_DEPTH = 4.5


def true_plane_of_points(points, quads, K, pose, width, height):
    """The plane id under each point's pixel in an exact id render (0 = none)."""
    _, _, ids = render(quads, K, pose, width, height)
    cam = (points - pose[:3, 3]) @ pose[:3, :3]
    u = np.floor(K[0, 0] * cam[:, 0] / cam[:, 2] + K[0, 2]).astype(int)
    v = np.floor(K[1, 1] * cam[:, 1] / cam[:, 2] + K[1, 2]).astype(int)
    ok = (cam[:, 2] > 0) & (u >= 0) & (u < width) & (v >= 0) & (v < height)
    out = np.zeros(len(points), int)
    out[ok] = ids[v[ok], u[ok]]
    return out, ids


def fuse_one(quads, pose, width, height, depth_scale=1):
    """Fuse one analytic depth frame, optionally rendered at 1/depth_scale of the color size."""
    dw, dh = width // depth_scale, height // depth_scale
    K_depth = intrinsics(dw, dh)
    _, depth, _ = render(quads, K_depth, pose, dw, dh)
    bounds = fragment_bounds([pose], [K_depth], [(dw, dh)], MAX_DEPTH, VOXEL)
    return integrate_tsdf([DepthView(depth, K_depth, pose)], VOXEL, TRUNC, MAX_DEPTH, bounds), bounds


@pytest.mark.parametrize("depth_scale", [1, 2])
def test_surface_points_of_one_frame_lie_on_the_true_planes(depth_scale):
    quads = room_scene(seed=0)
    by_id = {q.plane_id: q for q in quads}
    w, h = 160, 120
    pose = orbit_poses(8)[3]
    vol, bounds = fuse_one(quads, pose, w, h, depth_scale)
    assert not vol.is_empty
    assert vol.coords.dtype == np.int64 and vol.coords.shape[1] == 3
    assert bounds.contains(vol.coords).all()
    assert (vol.weight > 0).all() and (np.abs(vol.tsdf) <= 1 + 1e-6).all()

    pts, normals, weights = surface_points(vol)
    assert pts.dtype == np.float32 and normals.shape == pts.shape and weights.shape == (len(pts),)
    assert len(pts) > 500
    pid, ids = true_plane_of_points(pts.astype(float), quads, intrinsics(w, h), pose, w, h)
    on = pid > 0
    assert on.mean() > 0.95
    n_true = np.array([by_id[i].normal for i in pid[on]])
    d_true = np.array([by_id[i].offset for i in pid[on]])
    err = np.abs(np.einsum("ij,ij->i", pts[on], n_true) + d_true)
    assert np.median(err) < 0.01
    cos = np.einsum("ij,ij->i", normals[on], n_true)
    assert np.median(cos) > 0.99  # same direction: normals face the camera side (room normals point inwards)
    assert (cos > 0.9).mean() > 0.9
    # every plane covering a good part of the image gets surface points, about one per voxel face of area
    for plane_id in np.unique(ids):
        if plane_id and (ids == plane_id).mean() > 0.1:
            assert (pid == plane_id).sum() > 50


def test_tsdf_sign_and_distance_in_front_of_a_wall():
    # a single wall x = 2 facing -x, camera at the origin looking along +x
    quads = [q for q in room_scene(seed=0, size=(2.0, 4.0, 3.0), table=False) if np.allclose(q.normal, [-1, 0, 0])]
    pose = np.eye(4)
    pose[:3, :3] = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float)
    pose[:3, 3] = [0.0, 2.0, 1.5]
    vol, _ = fuse_one(quads, pose, 160, 120)
    x = vol.points_m[:, 0]
    central = (np.abs(vol.points_m[:, 1] - 2.0) < 0.2) & (np.abs(vol.points_m[:, 2] - 1.5) < 0.2)
    sdf_m = vol.tsdf * vol.truncation_m
    # in front of the wall the signed distance is 2 - x (clamped at the truncation), behind it negative
    sel = central & (np.abs(2.0 - x) < TRUNC * 0.9)
    assert sel.sum() > 20
    np.testing.assert_allclose(sdf_m[sel], 2.0 - x[sel], atol=2e-3)
    # nothing far behind the wall was observed
    assert (x[central] <= 2.0 + TRUNC + 1e-6).all()


def test_empty_depth_gives_an_empty_volume():
    K = intrinsics(64, 48)
    pose = orbit_poses(4)[0]
    views = [DepthView(np.zeros((48, 64), np.float32), K, pose)]
    vol = integrate_tsdf(views, VOXEL, TRUNC, MAX_DEPTH)
    assert vol.is_empty and vol.coords.shape == (0, 3) and vol.tsdf.shape == (0,) and vol.weight.shape == (0,)
    pts, normals, weights = surface_points(vol)
    assert pts.shape == (0, 3) and normals.shape == (0, 3) and weights.shape == (0,)
    # depth beyond the range counts as invalid too; and no views at all is fine
    far = [DepthView(np.full((48, 64), 9.0, np.float32), K, pose)]
    assert integrate_tsdf(far, VOXEL, TRUNC, MAX_DEPTH).is_empty
    assert integrate_tsdf([], VOXEL, TRUNC, MAX_DEPTH).is_empty
    assert len(surface_points(SparseVolume.empty(VOXEL, TRUNC))[0]) == 0


def test_fusing_several_views_agrees_with_the_planes_and_accumulates_weight():
    quads = room_scene(seed=2)
    by_id = {q.plane_id: q for q in quads}
    w, h = 160, 120
    K = intrinsics(w, h)
    poses = orbit_poses(60)[:6]  # 6 degree steps: the views overlap
    views = [DepthView(render(quads, K, p, w, h)[1], K, p) for p in poses]
    bounds = fragment_bounds(poses, [K] * 6, [(w, h)] * 6, MAX_DEPTH, VOXEL)
    vol = integrate_tsdf(views, VOXEL, TRUNC, MAX_DEPTH, bounds)
    assert vol.weight.max() == 6
    pts, normals, weights = surface_points(vol)
    assert weights.max() == 6
    d = np.stack([np.abs(pts @ q.normal + q.offset) for q in quads], 1)
    assert np.median(d.min(axis=1)) < 0.01
    nearest = d.argmin(axis=1)
    n_true = np.stack([quads[i].normal for i in nearest])
    assert np.median(np.einsum("ij,ij->i", normals, n_true)) > 0.99
    assert set(by_id) >= {quads[i].plane_id for i in np.unique(nearest)}


def test_pack_unpack_roundtrip_with_negative_coords():
    c = torch.tensor([[0, 0, 0], [-5, 7, -1], [1000, -1000, 3], [-(2 ** 20), 2 ** 20 - 1, 0]], dtype=torch.int64)
    assert torch.equal(unpack_keys(pack_coords(c)), c)
    # a step along z changes the key by one
    assert (pack_coords(c + torch.tensor([0, 0, 1])) - pack_coords(c)).tolist() == [1, 1, 1, 1]



@pytest.mark.parametrize("band", [0, 2])
def test_dense_box_allocation_equals_the_sparse_keys(monkeypatch, band):
    """Allocation on a dense grid of the fragment box gives the volume of the sorted sparse keys (the
    same voxels, values and order), also where the box cuts the surface."""
    from planarrecon_blender.core.geometry import tsdf as tsdf_module

    quads = room_scene(seed=2)
    w, h = 160, 120
    K = intrinsics(w, h)
    poses = orbit_poses(60)[:4]
    views = [DepthView(render(quads, K, p, w, h)[1], K, p) for p in poses]
    full = fragment_bounds(poses, [K] * 4, [(w, h)] * 4, MAX_DEPTH, VOXEL)
    mid_x = int(np.median(integrate_tsdf(views, VOXEL, TRUNC, MAX_DEPTH, full).coords[:, 0]))
    cut = type(full)(np.array([mid_x, full.lo[1], full.lo[2]]), full.hi, VOXEL)   # cuts the room's surface
    for bounds in (full, cut):
        dense = integrate_tsdf(views, VOXEL, TRUNC, MAX_DEPTH, bounds, band_voxels=band)
        monkeypatch.setattr(tsdf_module, "_DENSE_BOX_MAX_VOXELS", 0)
        sparse = integrate_tsdf(views, VOXEL, TRUNC, MAX_DEPTH, bounds, band_voxels=band)
        monkeypatch.undo()
        assert len(dense) > 500
        assert np.array_equal(dense.coords, sparse.coords)
        assert np.array_equal(dense.tsdf, sparse.tsdf) and np.array_equal(dense.weight, sparse.weight)
        assert dense.stats["allocated_voxels"] == sparse.stats["allocated_voxels"]


def test_depth_sampling_bilinear_or_nearest_up_to_the_image_border():
    """Bilinear where the four pixels are valid and close, else the nearest pixel (which is one of the
    four, also at the border), against a per-sample reference."""
    from planarrecon_blender.core.geometry.tsdf import _sample_depth_at

    rng = np.random.default_rng(0)
    depth = rng.uniform(1.0, 1.05, (2, 7, 9)).astype(np.float32)
    depth[0, 3, 4] = 0.0                                                    # a hole
    depth[1, :, 5:] += 1.0                                                  # a depth edge
    n = 4000
    view = rng.integers(0, 2, n)
    u = rng.uniform(-0.4999, 9 - 0.5001, n).astype(np.float32)
    v = rng.uniform(-0.4999, 7 - 0.5001, n).astype(np.float32)
    u[:8] = [-0.49, 8.49, 0.5, 7.5, 3.5, -0.01, 8.0, 4.5]                   # borders and exact halves
    got = _sample_depth_at(torch.from_numpy(depth), torch.from_numpy(view), torch.from_numpy(u),
                           torch.from_numpy(v), discontinuity_m=0.12).numpy()
    for k in range(n):
        d = depth[view[k]]
        x0, y0 = int(np.floor(u[k])), int(np.floor(v[k]))
        near = d[min(max(int(np.round(v[k])), 0), 6), min(max(int(np.round(u[k])), 0), 8)]
        if 0 <= x0 and 0 <= y0 and x0 + 1 <= 8 and y0 + 1 <= 6:
            q = d[y0:y0 + 2, x0:x0 + 2]
            if q.min() > 0 and q.max() - q.min() < 0.12:
                fu, fv = u[k] - x0, v[k] - y0
                bi = (q[0, 0] * (1 - fu) * (1 - fv) + q[0, 1] * fu * (1 - fv) + q[1, 0] * (1 - fu) * fv
                      + q[1, 1] * fu * fv)
                assert abs(got[k] - bi) < 1e-5
                continue
        assert got[k] == near
