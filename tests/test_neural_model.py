"""core.neural data targets, model stages and losses on tiny analytic fragments."""

import numpy as np
import pytest
import torch

from planarrecon_blender.core.neural.data import (FragmentTargets, anchor_normals, load_fragment, local_frame,
                                                  room_fragment, save_fragment)
from planarrecon_blender.core.neural.losses import total_loss
from planarrecon_blender.core.neural.model import (N_LEVELS, ModelConfig, PlanarReconNet, backproject,
                                                   decode_voxels, prepare_input)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def tiny_config(**kw) -> ModelConfig:
    """A model small enough for unit tests (64x48 input, 8-channel volumes, 2 m boxes)."""
    base = dict(image_width=64, image_height=48, backbone_channels=(8, 8, 8), level_channels=(8, 8, 8),
                max_depth_m=2.0, train_max_survivors=(600, 600), eval_max_survivors=(2000, 3000))
    base.update(kw)
    return ModelConfig(**base)


def tiny_fragment(seed: int = 3, n_views: int = 3):
    return room_fragment(seed, width=96, height=72, n_views=n_views)


@pytest.fixture(scope="module")
def frag():
    return tiny_fragment()


def test_fragment_round_trip(tmp_path, frag):
    p = save_fragment(tmp_path / "f.npz", frag)
    g = load_fragment(p)
    assert np.array_equal(g.images, frag.images) and np.array_equal(g.plane_ids, frag.plane_ids)
    assert np.abs(g.depth_m - frag.depth_m).max() <= 0.0005 + 1e-6
    assert np.allclose(g.poses, frag.poses) and np.array_equal(g.table_ids, frag.table_ids)


def test_local_frame_is_gravity_aligned_and_centred_on_the_middle_camera(frag):
    L = local_frame(frag.poses)
    R = L[:3, :3]
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-12) and np.isclose(np.linalg.det(R), 1.0)
    assert np.allclose(R[2], [0, 0, 1])                                  # local z = world up
    mid = frag.poses[len(frag.poses) // 2]
    assert np.allclose(L[:3, :3] @ mid[:3, 3] + L[:3, 3], 0, atol=1e-12)
    fwd_local = R @ mid[:3, 2]
    assert fwd_local[1] > 0 and abs(fwd_local[0]) < 1e-9                 # looks along +y


def test_targets_are_consistent_with_the_analytic_planes(frag):
    L = local_frame(frag.poses)
    T = FragmentTargets(frag, L, anchor_normals(), max_depth_m=3.0)
    n, d = T.plane_normals[T.point_row], T.plane_offsets[T.point_row]
    pts = torch.as_tensor(T.points, dtype=torch.float32)
    assert float(((pts * n).sum(1) + d).abs().max()) < 2e-3              # GT points lie on their planes
    # normals face the cameras
    cams = torch.as_tensor(T.camera_centres.mean(0), dtype=torch.float32)
    assert bool(((T.plane_normals @ cams + T.plane_offsets)[np.unique(T.point_row)] > 0).all())
    # voxels at the surface are occupied; halfway to the camera they are free
    r = T.at(pts, 0.04)
    assert float(r["occupied"].float().mean()) > 0.8
    assert float((r["label"] == torch.as_tensor(T.point_row)).float().mean()) > 0.95
    cam_of = torch.as_tensor(T.camera_centres[len(T.camera_centres) // 2], dtype=torch.float32)
    near_cam = 0.5 * (pts + cam_of)
    far = (near_cam - pts).norm(dim=1) > 0.5
    free = T.at(near_cam[far], 0.04)
    assert float(free["occupied"].float().mean()) < 0.05
    # distance targets move a voxel onto its plane, offsets point to the plane centroid
    g = torch.Generator().manual_seed(0)
    jitter = pts + 0.05 * torch.randn(pts.shape, generator=g)
    r = T.at(jitter, 0.04)
    m = r["label"] >= 0
    lab = r["label"][m]
    moved = jitter[m] + r["distance_m"][m, None] * r["normal"][m]
    assert float(((moved * T.plane_normals[lab]).sum(1) + T.plane_offsets[lab]).abs().max()) < 1e-4
    assert torch.allclose(jitter[m] + r["offset_m"][m], T.plane_centroids[lab], atol=1e-5)
    assert torch.allclose(T.anchors[r["anchor"][m]] + r["residual"][m], r["normal"][m], atol=1e-6)


def test_prepare_input_scales_intrinsics_and_bounds_the_cameras(frag):
    cfg = tiny_config()
    inp = prepare_input(frag.images, frag.K, frag.poses, cfg)
    assert inp.images.shape == (3, 3, 48, 64)
    assert float(inp.images.min()) >= -0.5 and float(inp.images.max()) <= 0.5
    assert np.isclose(float(inp.K[0, 0, 0]), frag.K[0, 0, 0] * 64 / 96)
    assert np.isclose(float(inp.K[0, 1, 2]), frag.K[0, 1, 2] * 48 / 72)
    lo = inp.origin.numpy()
    hi = lo + np.array(inp.dims) * cfg.voxel_m(0)
    cams = inp.cam_to_local[:, :3, 3].numpy()
    assert (cams >= lo - 1e-6).all() and (cams <= hi + 1e-6).all()


def test_backproject_averages_over_the_views_that_see_a_voxel(frag):
    cfg = tiny_config()
    inp = prepare_input(frag.images, frag.K, frag.poses, cfg)
    V = inp.images.shape[0]
    # a constant map per view: the mean over views is the mean of the view indices that see the voxel
    fmap = torch.arange(V, dtype=torch.float32)[:, None, None, None].expand(V, 1, 12, 16).contiguous()
    rgb = torch.zeros(V, 3, 12, 16)
    centres = inp.cam_to_local[:, :3, 3] + inp.cam_to_local[:, :3, 2] * 1.0   # 1 m in front of each camera
    feats, count = backproject(fmap, rgb, centres, inp, 3.0)
    assert feats.shape == (V, 2 * 1 + 8)
    R, t, K = inp.cam_to_local[:, :3, :3], inp.cam_to_local[:, :3, 3], inp.K
    for i in range(V):
        cam = torch.einsum("vji,vj->vi", R, centres[i] - t)                 # (V, 3): the point in each camera
        u = K[:, 0, 0] * cam[:, 0] / cam[:, 2] + K[:, 0, 2]
        v = K[:, 1, 1] * cam[:, 1] / cam[:, 2] + K[:, 1, 2]
        sees = (cam[:, 2] > 0.05) & (u >= 0) & (u <= 64) & (v >= 0) & (v <= 48)
        idx = torch.arange(V, dtype=torch.float32)[sees]
        assert int(count[i]) == int(sees.sum()) and sees[i]
        assert torch.isclose(feats[i, 0], idx.mean(), atol=1e-5)
        assert torch.isclose(feats[i, 1], ((idx - idx.mean()) ** 2).mean(), atol=1e-5)
        assert torch.isclose(feats[i, -1], sees.sum() / torch.tensor(float(V)))


def test_every_stage_has_the_documented_shapes(frag):
    torch.manual_seed(0)
    cfg = tiny_config()
    net = PlanarReconNet(cfg).train()
    inp = prepare_input(frag.images, frag.K, frag.poses, cfg)
    T = FragmentTargets(frag, inp.local_from_world, net.anchors.numpy(), cfg.max_depth_m)
    maps = net.backbone(inp.images)
    assert [tuple(m.shape) for m in maps] == [(3, 8, 12, 16), (3, 8, 6, 8), (3, 8, 3, 4)]
    outs = net(inp, T)
    assert len(outs) == N_LEVELS
    A = cfg.n_anchors
    for lv, o in enumerate(outs):
        n = len(o.coords)
        assert n > 0 and o.voxel_m == pytest.approx(cfg.voxel_m(lv))
        assert o.feats.shape == (n, cfg.level_channels[lv])
        assert o.heads["occ"].shape == (n,) and o.heads["cls"].shape == (n, A)
        assert o.heads["res"].shape == (n, A, 3) and o.heads["dist"].shape == (n,)
        assert ("offset" in o.heads) == (lv == N_LEVELS - 1)
        assert torch.allclose(o.centres, inp.origin + (o.coords.float() + 0.5) * o.voxel_m)
        if lv:
            # every voxel is a child of a survivor of the previous level
            parents = torch.div(o.coords, 2, rounding_mode="floor")
            prev = {tuple(c) for c in outs[lv - 1].coords.tolist()}
            assert all(tuple(p) in prev for p in parents.tolist())
    dec = decode_voxels(outs[-1], net.anchors, cfg.distance_scale_m)
    assert torch.allclose(dec["normal"].norm(dim=1), torch.ones(len(outs[-1].coords)), atol=1e-5)
    assert torch.allclose((dec["normal"] * dec["plane_point"]).sum(1) + dec["offset"],
                          torch.zeros(len(outs[-1].coords)), atol=1e-5)


def test_loss_decreases_when_fitting_one_fragment(frag):
    torch.manual_seed(0)
    cfg = tiny_config()
    net = PlanarReconNet(cfg).train()
    inp = prepare_input(frag.images, frag.K, frag.poses, cfg)
    T = FragmentTargets(frag, inp.local_from_world, net.anchors.numpy(), cfg.max_depth_m)
    opt = torch.optim.AdamW(net.parameters(), lr=3e-3, weight_decay=0.0)
    losses = []
    for _ in range(8):
        loss, log = total_loss(net(inp, T), cfg.distance_scale_m)
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), 5.0)
        opt.step()
        losses.append(log["total"])
    assert all(np.isfinite(losses))
    assert np.mean(losses[-2:]) < 0.75 * np.mean(losses[:2])


def test_downsampled_fragment_keeps_rays_depth_and_labels(frag):
    from planarrecon_blender.core.neural.data import downsample_fragment

    small = downsample_fragment(frag, 48, 36)                            # half of 96x72
    assert small.images.shape == (frag.n_views, 36, 48, 3)
    assert np.allclose(small.K[:, 0, 0], frag.K[:, 0, 0] / 2) and np.allclose(small.K[:, :2, 2], frag.K[:, :2, 2] / 2)
    # nearest neighbour: every kept label and depth comes from the full-size frame
    assert set(np.unique(small.plane_ids)) <= set(np.unique(frag.plane_ids))
    assert np.isin(small.depth_m[0], frag.depth_m[0]).all()
    # area averaging: the mean colour is kept
    assert abs(small.images.mean() - frag.images.mean()) < 1.0


def test_synth_room_fragments_are_written_with_consistent_ground_truth(tmp_path):
    from planarrecon_blender.core.neural.data import generate_synth_fragments

    paths = generate_synth_fragments(tmp_path, 1, first_seed=5, width=64, height=48, frames=45)
    assert paths, "a 45-frame synth room gives at least one fragment of 9 keyframes"
    f = load_fragment(paths[0])
    assert f.images.shape == (9, 48, 64, 3) and f.depth_m.shape == (9, 48, 64)
    labelled = f.plane_ids > 0
    assert labelled.mean() > 0.3 and np.isin(np.unique(f.plane_ids[labelled]), f.table_ids).all()
    # every labelled pixel's back-projected point lies on its plane (exact depth, no noise)
    v = 0
    ys, xs = np.nonzero(labelled[v] & (f.depth_m[v] > 0))
    z = f.depth_m[v, ys, xs]
    K, T = f.K[v], f.poses[v]
    cam = np.stack([(xs + 0.5 - K[0, 2]) / K[0, 0] * z, (ys + 0.5 - K[1, 2]) / K[1, 1] * z, z], 1)
    world = cam @ T[:3, :3].T + T[:3, 3]
    row = {int(i): k for k, i in enumerate(f.table_ids)}
    rows = np.array([row[int(i)] for i in f.plane_ids[v, ys, xs]])
    resid = np.abs(np.einsum("ij,ij->i", world, f.table_normals[rows]) + f.table_offsets[rows])
    assert np.median(resid) < 0.01
    assert generate_synth_fragments(tmp_path, 1, first_seed=5, width=64, height=48, frames=45) == paths  # kept
