"""Plane-sweep MVS backend (core/geometry/mvs.py) against exact depth from the analytic renderer."""

from __future__ import annotations

import threading

import numpy as np
import pytest
import torch

from planarrecon_blender.core.errors import InputError
from planarrecon_blender.core.geometry import mvs
from planarrecon_blender.core.geometry import mvs_sweep as sweep
from planarrecon_blender.core.geometry.mvs import MvsConfig, StereoView, estimate_depth_maps, run_mvs
from tests.scenes import intrinsics, look_at, render, room_scene

WIDTH, HEIGHT = 320, 240  # input size; the stereo works at 160x120 internally
N_KEYFRAMES = 5


def line_poses(n: int = N_KEYFRAMES, step_m: float = 0.15) -> list[np.ndarray]:
    """A camera walking sideways 15 cm per keyframe at 1.4 m, looking down at the back wall, floor and table."""
    return [look_at(np.array([1.2 + step_m * i, 0.8 + 0.03 * i, 1.4]),
                    np.array([2.2 + step_m * i, 3.0, 0.05 * np.sin(i)])) for i in range(n)]


def render_keyframes(quads, poses):
    K = intrinsics(WIDTH, HEIGHT)
    out = [render(quads, K, T, WIDTH, HEIGHT) for T in poses]
    return [o[0] for o in out], [o[1] for o in out], [o[2] for o in out], K


def yaw_transform(deg: float) -> np.ndarray:
    T = np.eye(4)
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    T[:2, :2] = [[c, -s], [s, c]]
    return T


def depth_errors(pred: list[np.ndarray], gt: list[np.ndarray], mask: list[np.ndarray] | None = None):
    """(fraction of GT pixels (within mask) with a depth, relative errors of those)."""
    n_valid, n_all, rel = 0, 0, []
    for i, (d, g) in enumerate(zip(pred, gt)):
        m = g > 0 if mask is None else (g > 0) & mask[i]
        v = m & (d > 0)
        n_all += int(m.sum())
        n_valid += int(v.sum())
        rel.append(np.abs(d[v] - g[v]) / g[v])
    return n_valid / max(1, n_all), np.concatenate(rel)


@pytest.fixture(scope="module")
def textured_room():
    quads = room_scene(seed=0)
    poses = line_poses()
    colors, depths, ids, K = render_keyframes(quads, poses)
    result = run_mvs(colors, [K] * len(poses), poses)
    return dict(quads=quads, poses=poses, colors=colors, depths=depths, ids=ids, K=K, result=result)


@pytest.mark.slow
def test_textured_room_depth_is_dense_and_accurate(textured_room):
    res, gt = textured_room["result"], textured_room["depths"]
    assert len(res.depth_maps) == N_KEYFRAMES
    for d in res.depth_maps:
        assert d.shape == (HEIGHT, WIDTH) and d.dtype == np.float32
        assert np.all(np.isfinite(d)) and d.min() >= 0 and d.max() <= 3.0 + 1e-4
    valid, rel = depth_errors(res.depth_maps, gt)
    # measured on this scene: 65% valid, median 0.55%, 94.8% within 2%, 99.6% within 5%
    assert valid > 0.55
    assert np.median(rel) < 0.008
    assert np.mean(rel < 0.02) > 0.9
    assert np.mean(rel < 0.05) > 0.98
    assert np.all([(d > 0).mean() > 0.3 for d in res.depth_maps])  # every keyframe, not only the middle


@pytest.mark.slow
def test_keyframes_lent_by_the_previous_fragment_give_a_turn_on_the_spot_depth(textured_room):
    """A fragment that only turns where the previous one ended has no baseline of its own; the previous
    fragment's last keyframes (with their depth) are its stereo neighbours."""
    quads, poses, K, res = textured_room["quads"], textured_room["poses"], textured_room["K"], textured_room["result"]
    centre = poses[-1][:3, 3]
    turn = [look_at(centre, np.array([2.2 + 0.6 + 0.25 * a, 3.0, 0.0])) for a in (-1.0, 0.0, 1.0)]
    colors, gt, _, _ = render_keyframes(quads, turn)
    alone = run_mvs(colors, [K] * 3, turn)
    assert not any(d.any() for d in alone.depth_maps)
    lent = [StereoView(textured_room["colors"][i], K, poses[i], res.depth_maps[i]) for i in (2, 3, 4)]
    helped = run_mvs(colors, [K] * 3, turn, previous=lent)
    assert all(nb and min(nb) >= 3 for nb in helped.neighbours)  # matched against lent keyframes 2 and 3
    valid, rel = depth_errors(helped.depth_maps, gt)
    # measured: 68% valid, median 0.58%, 99.8% within 5%
    assert valid > 0.5 and np.median(rel) < 0.01 and np.mean(rel < 0.05) > 0.97, (valid, np.median(rel))
    assert not any(d.any() for d in run_mvs(colors, [K] * 3, turn, previous=lent,
                                            config=MvsConfig(previous_keyframes=0)).depth_maps)


@pytest.mark.slow
def test_floor_and_walls_are_recovered(textured_room):
    """The floor seen at a slant and the walls, not only the fronto-parallel parts."""
    quads, res, gt, ids = textured_room["quads"], textured_room["result"], textured_room["depths"], textured_room["ids"]
    floor_id = [q.plane_id for q in quads[:6] if q.normal[2] > 0.9]
    wall_ids = [q.plane_id for q in quads[:6] if abs(q.normal[2]) < 0.1]
    for plane_ids in (floor_id, wall_ids):  # measured: floor 54% valid, 99.0% within 5%; walls 62%, 99.8%
        valid, rel = depth_errors(res.depth_maps, gt, [np.isin(i, plane_ids) for i in ids])
        assert valid > 0.45
        assert np.mean(rel < 0.05) > 0.97


@pytest.mark.slow
def test_textureless_walls_become_holes_not_wrong_depths():
    quads = room_scene(seed=0, textureless_walls=True)
    poses = line_poses()
    colors, depths, ids, K = render_keyframes(quads, poses)
    from planarrecon_blender.core.geometry.mvs import MvsConfig, PlanarFillConfig

    # the plane sweep alone (no piecewise-planar fill): textureless walls stay holes
    maps = estimate_depth_maps(colors, [K] * len(poses), poses,
                               config=MvsConfig(planar_fill=PlanarFillConfig(enabled=False)))
    walls = [q.plane_id for q in quads[:6] if abs(q.normal[2]) < 0.1]
    wall_valid, _ = depth_errors(maps, depths, [np.isin(i, walls) for i in ids])
    textured_valid, _ = depth_errors(maps, depths, [~np.isin(i, walls) for i in ids])
    _, rel = depth_errors(maps, depths)
    # measured: 1.5% of the wall pixels kept, a rim next to the textured table (edge fattening);
    # 98.4% of all kept pixels within 5%
    assert wall_valid < 0.03
    assert textured_valid > 0.55  # floor and table still come back (measured 69%)
    assert np.mean(rel < 0.05) > 0.96  # what is kept is right
    assert np.median(rel) < 0.008


@pytest.mark.slow
def test_wall_direction_is_found_in_a_rotated_world(textured_room):
    """The same images with the world turned 25 degrees about z: the wall yaw follows, quality stays."""
    T = yaw_transform(25.0)
    poses = [T @ P for P in textured_room["poses"]]
    res = run_mvs(textured_room["colors"], [textured_room["K"]] * N_KEYFRAMES, poses)
    assert res.wall_yaw_estimated
    assert abs((res.wall_yaw_deg - 25.0 + 45.0) % 90.0 - 45.0) < 1.0
    base = textured_room["result"]
    assert abs((base.wall_yaw_deg + 45.0) % 90.0 - 45.0) < 1.0
    valid, rel = depth_errors(res.depth_maps, textured_room["depths"])
    valid0, _ = depth_errors(base.depth_maps, textured_room["depths"])
    assert valid > 0.9 * valid0
    assert np.mean(rel < 0.05) > 0.98


@pytest.mark.slow
def test_torch_only_path_matches(textured_room, monkeypatch):
    """The code path used on CUDA (avg_pool2d box filters instead of OpenCV), run here on the CPU."""
    monkeypatch.setattr(sweep, "USE_OPENCV_BOX", False)
    res = run_mvs(textured_room["colors"], [textured_room["K"]] * N_KEYFRAMES, textured_room["poses"])
    valid, rel = depth_errors(res.depth_maps, textured_room["depths"])
    valid0, _ = depth_errors(textured_room["result"].depth_maps, textured_room["depths"])
    assert abs(valid - valid0) < 0.03 and np.mean(rel < 0.05) > 0.98
    same = [(a > 0) & (b > 0) for a, b in zip(res.depth_maps, textured_room["result"].depth_maps)]
    diff = np.concatenate([np.abs(a[m] - b[m]) / b[m] for a, b, m in zip(res.depth_maps,
                                                                        textured_room["result"].depth_maps, same)])
    assert np.median(diff) < 1e-3  # only the image borders of the box filter differ


def test_sweeps_in_threads_give_the_same_depth_as_one_after_the_other(textured_room, monkeypatch):
    """MvsConfig.sweep_workers runs the references' sweeps in threads; each sweep is independent of the
    others, so the depth maps must be identical to the last bit."""
    threads = []
    sweep_family = mvs._sweep_family

    def recording(*args, **kwargs):
        threads.append(threading.current_thread().name)
        return sweep_family(*args, **kwargs)

    monkeypatch.setattr(mvs, "_sweep_family", recording)
    args = (textured_room["colors"], [textured_room["K"]] * N_KEYFRAMES, textured_room["poses"])
    one = run_mvs(*args, config=MvsConfig(sweep_workers=1))
    assert set(threads) == {threading.current_thread().name}
    threads.clear()
    three = run_mvs(*args, config=MvsConfig(sweep_workers=3))
    assert len({t for t in threads if t.startswith("planarrecon-sweep")}) >= 2
    assert sum(int((d > 0).sum()) for d in one.depth_maps) > 0.3 * one.depth_maps[0].size * N_KEYFRAMES
    for a, b in zip(one.depth_maps, three.depth_maps):
        assert np.array_equal(a, b)
    # the refinement on finer images (fine_scale) runs per reference in the same threads
    from planarrecon_blender.core.geometry.mvs_planar import PlanarFillConfig

    fine = [run_mvs(*args, config=MvsConfig(sweep_workers=k, fine_scale=2, planar_fill=PlanarFillConfig(enabled=False)))
            for k in (1, 3)]
    assert all(np.array_equal(a, b) for a, b in zip(*(r.depth_maps for r in fine)))
    assert not all(np.array_equal(a, b) for a, b in zip(fine[0].depth_maps, one.depth_maps))


def test_degenerate_inputs_return_zero_maps():
    K = intrinsics(64, 48)
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)
    pose = look_at(np.array([1.0, 1.0, 1.4]), np.array([2.0, 3.0, 1.0]))
    assert estimate_depth_maps([], [], []) == []
    one = estimate_depth_maps([img], [K], [pose])
    assert len(one) == 1 and one[0].shape == (48, 64) and one[0].dtype == np.float32 and not one[0].any()
    same = estimate_depth_maps([img, img.copy(), img.copy()], [K] * 3, [pose] * 3)  # no baseline
    assert len(same) == 3 and all(d.shape == (48, 64) and not d.any() for d in same)
    turned = pose.copy()
    turned[:3, :3] = pose[:3, :3] @ look_at(np.zeros(3), np.array([0.2, 0.0, 1.0]), up=(0, -1, 0))[:3, :3]
    assert not any(d.any() for d in estimate_depth_maps([img, img], [K, K], [pose, turned]))  # pure rotation
    lost = pose.copy()
    lost[0, 3] = np.nan
    assert not any(d.any() for d in estimate_depth_maps([img, img], [K, K], [pose, lost]))


def test_bad_input_raises_input_error():
    K = intrinsics(64, 48)
    img = np.zeros((48, 64, 3), np.uint8)
    pose = np.eye(4)
    with pytest.raises(InputError, match="match"):
        estimate_depth_maps([img, img], [K], [pose, pose])
    with pytest.raises(InputError, match="uint8"):
        estimate_depth_maps([img.astype(np.float32)], [K], [pose])
    with pytest.raises(InputError, match="size"):
        estimate_depth_maps([img, np.zeros((40, 64, 3), np.uint8)], [K, K], [pose, pose])
    with pytest.raises(InputError, match="4x4"):
        estimate_depth_maps([img], [K], [np.eye(3)])


def test_neighbours_need_baseline_and_overlap():
    K = intrinsics(160, 120)
    poses = [look_at(np.array([1.0 + 0.1 * i, 1.0, 1.4]), np.array([1.0 + 0.1 * i, 3.0, 1.0])) for i in range(4)]
    poses.append(look_at(np.array([1.0, 1.0, 1.4]), np.array([1.0, -1.0, 1.0])))  # looks the other way
    poses.append(poses[0].copy())  # same place as keyframe 0
    nb = mvs.select_neighbours([K] * 6, poses, (120, 160), 3.0, MvsConfig(max_neighbours=3))
    assert 4 not in nb[0] and 5 not in nb[0] and 0 not in nb[5] and nb[4] == []
    assert nb[0] == [3, 2, 1]  # longest baselines first, up to the target
    assert nb[1][0] == 3 and set(nb[1]) <= {0, 2, 3, 5} and set(nb[5]) == {1, 2, 3}


def test_box_mean_cpu_and_generic_paths_agree():
    x = torch.rand(3, 4, 20, 30) * 255
    fast = sweep.box_mean(x, 5)
    generic = sweep.box_mean(x.double(), 5).float()  # float64 takes the avg_pool2d path (as on CUDA)
    assert torch.allclose(fast[..., 2:-2, 2:-2], generic[..., 2:-2, 2:-2], atol=1e-3)
    strided = x.permute(1, 0, 2, 3)[1]  # non-contiguous view
    assert torch.allclose(sweep.box_mean(strided, 5), sweep.box_mean(strided.contiguous(), 5))


def test_parabola_refinement_finds_the_vertex():
    true_index = torch.tensor([[3.3, 6.75], [1.5, 4.0]])
    hyp = torch.arange(10.0)[:, None, None]
    costs = 0.05 * (hyp - true_index[None]) ** 2 + 0.1
    index, fitted, second, border = sweep.refine_argmin(costs)
    assert torch.allclose(index, true_index, atol=1e-4)
    assert torch.allclose(fitted, torch.full_like(fitted, 0.1), atol=1e-5)
    assert not border.any() and (second > fitted).all()


def test_plane_sweep_recovers_a_fronto_parallel_plane():
    """Sweep primitives alone: a textured plane at 1.7 m seen by a shifted camera."""
    rng = np.random.default_rng(3)
    H, W = 60, 80
    K = torch.tensor(intrinsics(W, H), dtype=torch.float32)
    tex = torch.from_numpy(rng.uniform(0, 255, (H // 4, W // 4)).astype(np.float32))
    ref = torch.nn.functional.interpolate(tex[None, None], size=(H, W), mode="bicubic", align_corners=False)[0, 0]
    src_from_ref = torch.eye(4)
    src_from_ref[0, 3] = -0.3  # the neighbour is 30 cm to the right
    # the neighbour's image of the plane z = 1.7: shift by disparity f * b / z
    disp = float(K[0, 0]) * 0.3 / 1.7
    grid_x = (torch.arange(W) + 0.5 + disp) / W * 2 - 1
    grid_y = (torch.arange(H) + 0.5) / H * 2 - 1
    gy, gx = torch.meshgrid(grid_y, grid_x, indexing="ij")
    src = torch.nn.functional.grid_sample(ref[None, None], torch.stack([gx, gy], -1)[None], align_corners=False,
                                          padding_mode="border")
    rays = sweep.pixel_rays(K, H, W)
    a, b = sweep.projection_terms(K, src_from_ref, rays)
    depths = (1.0 / torch.linspace(1 / 3.0, 1 / 0.5, 64))[:, None]
    costs = sweep.sweep_costs(ref, src, a[None], b[None], depths, None, window_px=5, best_k=1, chunk=16)
    index, _, _, _ = sweep.refine_argmin(costs)
    inv = 1 / 3.0 + index * (1 / 0.5 - 1 / 3.0) / 63
    rel = (1.0 / inv[5:-5, 20:-5] - 1.7).abs() / 1.7  # where the neighbour sees the plane
    assert torch.median(rel) < 0.005
    assert (rel < 0.02).float().mean() > 0.95


def test_geometric_consistency_drops_disagreeing_pixels(textured_room):
    """Exact depth maps agree with each other; a block pushed 8% back in one map is removed there only."""
    h, w = HEIGHT // 2, WIDTH // 2
    K = intrinsics(w, h)
    Kw = torch.tensor(K, dtype=torch.float32)
    gt = [torch.from_numpy(render(textured_room["quads"], K, P, w, h)[1]).reshape(-1)
          for P in textured_room["poses"][:3]]
    bad = gt[1].reshape(h, w).clone()
    bad[40:60, 60:90] *= 1.08
    depths = [gt[0], bad.reshape(-1), gt[2]]
    poses = [torch.tensor(P, dtype=torch.float32) for P in textured_room["poses"][:3]]
    rays = [sweep.pixel_rays(Kw, h, w)] * 3
    out = mvs.geometric_consistency(depths, [Kw] * 3, poses, rays, [[1, 2], [0, 2], [0, 1]], h, w, 0.015, 1)
    kept = (out[1] > 0).reshape(h, w)
    assert not kept[40:60, 60:90].any()
    assert kept[:, :50].float().mean() > 0.8  # the rest of the map survives where a neighbour sees it


def test_upsampling_keeps_holes_and_edges():
    d = torch.zeros(6, 8)
    d[:, :4] = 1.0
    d[:, 4:6] = 2.0  # a depth edge next to a hole (columns 6, 7)
    up = mvs.upsample_depth(d, 24, 32)
    assert up.shape == (24, 32)
    vals = set(np.unique(up.numpy()).round(6).tolist())
    assert vals <= {0.0, 1.0, 2.0}  # nothing interpolated across the edge or into the hole
    assert (up[:, 24:] == 0).all() and (up[:, :14] == 1.0).all()


def test_planar_fill_recovers_textureless_walls_with_right_depths():
    """The same textureless-wall room with the piecewise-planar fill (the default): wall pixels come
    back from their textured borders, and what is filled lies on the true surfaces."""
    quads = room_scene(seed=0, textureless_walls=True)
    poses = line_poses()
    colors, depths, ids, K = render_keyframes(quads, poses)
    maps = estimate_depth_maps(colors, [K] * len(poses), poses)
    walls = [q.plane_id for q in quads[:6] if abs(q.normal[2]) < 0.1]
    wall_valid, wall_rel = depth_errors(maps, depths, [np.isin(i, walls) for i in ids])
    _, rel = depth_errors(maps, depths)
    assert wall_valid > 0.2           # the sweep alone keeps < 3 % (test above)
    assert np.mean(wall_rel < 0.05) > 0.9
    assert np.mean(rel < 0.05) > 0.9


# ----------------------------------------------------------------------------------------------------------
# piecewise-planar densification (core/geometry/mvs_planar.py, mvs_layout.py) and line-based wall yaw


def _bordered_wall(border_m: float = 0.4):
    """A 4 m x 2.5 m wall at y = 3 facing the cameras: textured border, uniform grey inside."""
    from tests.scenes import Quad, noise_texture

    rng = np.random.default_rng(5)
    tex = noise_texture(4.0, 2.5, rng)
    b = int(border_m * 100)
    tex[b:-b, b:-b] = 150
    return Quad(1, np.array([0.0, 3.0, 0.0]), np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0]), 4.0, 2.5, tex)


def _fill_setup(width=160, height=120):
    """Reference and neighbour views of the bordered wall; 'stereo' depth only where the image is textured."""
    import cv2

    from planarrecon_blender.core.geometry.mvs_planar import NeighbourView

    wall = _bordered_wall()
    K = intrinsics(width, height)
    poses = [look_at(np.array([2.0 + dx, 0.2, 1.25]), np.array([2.0 + dx, 3.0, 1.25])) for dx in (0.0, 0.3)]
    out = [render([wall], K, T, width, height) for T in poses]
    colors = [o[0] for o in out]

    def textured(c):
        g = cv2.cvtColor(c, cv2.COLOR_RGB2GRAY).astype(np.float32)
        mu = cv2.blur(g, (5, 5))
        return np.sqrt(np.maximum(cv2.blur(g * g, (5, 5)) - mu * mu, 0)) > 2.0

    sparse = [np.where(textured(c), o[1], 0).astype(np.float32) for c, o in zip(colors, out)]
    rays = sweep.pixel_rays(torch.tensor(K, dtype=torch.float32), height, width).numpy().astype(np.float64)
    R = poses[0][:3, :3]
    up_cam = R.T @ np.array([0.0, 0.0, 1.0])
    axes_cam = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]]) @ R
    view = NeighbourView(colors[1].astype(np.float32), sparse[1], K, np.linalg.inv(poses[1]) @ poses[0],
                         np.ones(3, np.float32))
    return dict(colors=colors, depth=[o[1] for o in out], sparse=sparse, rays=rays, up_cam=up_cam,
                axes_cam=axes_cam, view=view, K=K)


def test_textureless_wall_with_textured_border_is_filled_at_the_right_depth():
    from planarrecon_blender.core.geometry import mvs_planar as planar

    s = _fill_setup()
    hole = (s["sparse"][0] <= 0) & (s["depth"][0] > 0)
    assert hole.mean() > 0.3  # the uniform inside has no stereo depth
    fills, stats = planar.propose_fills(s["sparse"][0], s["colors"][0], s["rays"], [s["view"]],
                                        planar.PlanarFillConfig(), min_depth_m=0.3, max_depth_m=6.0,
                                        up_cam=s["up_cam"], axes_cam=s["axes_cam"])
    dense = planar.apply_fills(s["sparse"][0], fills)
    filled = hole & (dense > 0)
    assert filled.sum() > 0.8 * hole.sum()
    rel = np.abs(dense[filled] - s["depth"][0][filled]) / s["depth"][0][filled]
    assert np.median(rel) < 0.005 and np.mean(rel < 0.02) > 0.98
    assert all(abs(abs(f.normal_cam @ s["axes_cam"][1]) - 1.0) < 1e-9 for f in fills)  # snapped onto the wall axis


def test_fill_that_hides_what_a_neighbour_sees_is_dropped():
    """The same wall, but the neighbour's stereo sees 1.5 m behind its uniform inside (an opening, not a
    wall): filling it would hide those measurements, so nothing is filled there."""
    from planarrecon_blender.core.geometry import mvs_planar as planar

    s = _fill_setup()
    seen_through = (s["view"].depth <= 0) & (np.arange(160)[None] % 3 == 0)  # a sparse set of far points
    s["view"].depth = np.where(seen_through, 4.5, s["view"].depth).astype(np.float32)
    fills, _ = planar.propose_fills(s["sparse"][0], s["colors"][0], s["rays"], [s["view"]],
                                    planar.PlanarFillConfig(), min_depth_m=0.3, max_depth_m=6.0,
                                    up_cam=s["up_cam"], axes_cam=s["axes_cam"])
    dense = planar.apply_fills(s["sparse"][0], fills)
    hole = (s["sparse"][0] <= 0) & (s["depth"][0] > 0)
    assert (hole & (dense > 0)).sum() < 0.05 * hole.sum()


def test_points_on_a_grazing_surface_do_not_hide_its_own_measurements():
    """A neighbour sees a ceiling at a grazing angle: its depth changes by ~20 % from one pixel row to the
    next. Points on that ceiling which project between pixel centres hide none of its measurements (the
    nearest pixel alone would say some lie behind them); points 20 % in front of it hide them all."""
    from planarrecon_blender.core.geometry import mvs_planar as planar

    h, w, f = 120, 160, 100.0
    K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]])
    v_c = np.arange(h) + 0.5
    y_n = (v_c - h / 2) / f                              # camera y of each row's ray (y down)
    ceiling_m = 0.2                                      # the plane y = -0.2 m, just above the camera
    depth = np.where(y_n < -0.02, -ceiling_m / np.minimum(y_n, -1e-9), 0.0)[:, None].repeat(w, 1)
    src_from_ref = np.eye(4)
    src_from_ref[0, 3] = 1.0                             # a 1 m baseline: the disparity tolerance stays small
    view = planar.NeighbourView(np.zeros((h, w, 3), np.float32), depth.astype(np.float32), K, src_from_ref,
                                np.ones(3, np.float32))
    cfg = planar.PlanarFillConfig()
    rows = np.arange(48, 58)                             # row boundaries above the centre: 2-7 m away
    u = np.full(len(rows), 80.3)
    v = rows.astype(float) + 0.02                        # just below the boundary: row `rows` is nearest
    z = -ceiling_m / ((v - h / 2) / f)                   # on the plane
    nearest = depth[np.round(v - 0.5).astype(int), 80]
    assert (nearest > z * (1 + cfg.free_space_rel_tol)).sum() >= 5   # the grazing case this is about
    met, behind = planar._hidden_measurements(u, v, z, view, h, w, cfg)
    assert met.all() and not behind.any()
    met, behind = planar._hidden_measurements(u, v, 0.8 * z, view, h, w, cfg)
    assert met.all() and behind.all()


def test_one_edge_does_not_fix_a_plane():
    """Points of a single 3D line (a wall's edge) fit many planes: no plane is accepted; an L of two edges
    fixes one."""
    from planarrecon_blender.core.geometry import mvs_planar as planar

    rng = np.random.default_rng(0)
    K = intrinsics(160, 120)
    t = rng.uniform(-1.0, 1.0, 200)
    line = np.stack([t, np.full_like(t, -0.8), np.full_like(t, 3.0)], 1)       # a horizontal edge at z = 3
    corner = np.stack([np.full_like(t, 1.0), t * 0.8, np.full_like(t, 3.0)], 1)  # a vertical edge on the same plane
    up = np.array([0.0, -1.0, 0.0])
    axes = np.array([up, [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    cfg = planar.PlanarFillConfig()

    def pix(P):
        p = P @ K.T
        return p[:, :2] / p[:, 2:]

    assert planar.ransac_planes(line, pix(line), np.ones(len(line), bool), cfg, rng, up, axes) == []
    both = np.concatenate([line, corner])
    planes = planar.ransac_planes(both, pix(both), np.ones(len(both), bool), cfg, rng, up, axes)
    assert len(planes) == 1
    assert abs(abs(planes[0].normal_cam[2]) - 1.0) < 1e-6 and abs(abs(planes[0].offset_m) - 3.0) < 0.01


def _layout_camera_and_fill():
    """A camera 1.5 m up (world = camera axes shifted up; only the centres matter to the layout) and
    fill(n_w, coord): a 1000-pixel fill of the world plane n_w . X = coord, given in its frame."""
    from planarrecon_blender.core.geometry.mvs_planar import Fill

    pose = np.eye(4)
    pose[:3, 3] = [0.0, 0.0, 1.5]
    px = np.arange(1000)

    def fill(n_w, coord):
        n_w = np.asarray(n_w, float)
        return Fill(px, np.ones(1000, np.float32), n_w, float(-(coord - n_w @ pose[:3, 3])))

    return pose, fill


def test_layout_takes_the_farthest_planes_beyond_the_cameras():
    from planarrecon_blender.core.geometry import mvs_layout as layout
    from planarrecon_blender.core.geometry.mvs_planar import PlanarFillConfig

    pose, fill = _layout_camera_and_fill()
    fills = {0: [fill([0, 0, 1], 0.0), fill([0, 0, 1], 0.7),  # floor and a table top below the camera
                 fill([1, 0, 0], 2.0), fill([1, 0, 0], 3.0),  # a cabinet front, then the wall behind it
                 fill([0, 0, 1], 1.6)]}                        # above the camera but too close to be a ceiling
    axes = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    planes = layout.layout_planes(fills, {0: pose}, axes, 20000, PlanarFillConfig())
    got = sorted((tuple(np.round(n, 3)), round(d, 3)) for n, d in planes)
    # floor z = 0 (normal up, towards the camera) and wall x = 3 (normal -x); no ceiling
    assert got == sorted([((0.0, 0.0, 1.0), 0.0), ((-1.0, -0.0, -0.0), 3.0)])

    # a fragment that saw only the cabinet front: the wall behind it, known from earlier fragments, wins;
    # a known plane along none of the room's directions, or one between the cameras, is no candidate
    near = {0: [fill([0, 0, 1], 0.0), fill([1, 0, 0], 2.0)]}
    alone = layout.layout_planes(near, {0: pose}, axes, 20000, PlanarFillConfig())
    assert any(np.allclose(n, [-1, 0, 0]) and abs(d - 2.0) < 1e-9 for n, d in alone)
    known = [(np.array([-1.0, 0.0, 0.0]), 3.0), (np.array([0.6, 0.8, 0.0]), -1.0), (np.array([0.0, 1.0, 0.0]), 0.1)]
    planes = layout.layout_planes(near, {0: pose}, axes, 20000, PlanarFillConfig(), known_planes_w=known)
    got = sorted((tuple(np.round(n, 3)), round(d, 3)) for n, d in planes)
    assert got == sorted([((0.0, 0.0, 1.0), 0.0), ((-1.0, -0.0, -0.0), 3.0)])


def test_layout_ceiling_lies_a_room_height_above_the_floor():
    """A door's soffit, 2.03 m up, is above the cameras but no ceiling where the fragment has a floor
    (rooms are 2.3 m high and more); the ceiling at 2.4 m is taken over it. Without a floor the soffit
    is the only measure there is."""
    from planarrecon_blender.core.geometry import mvs_layout as layout
    from planarrecon_blender.core.geometry.mvs_planar import PlanarFillConfig

    pose, fill = _layout_camera_and_fill()
    axes = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    cfg = PlanarFillConfig()

    def ceilings(fl):
        planes = layout.layout_planes({0: fl}, {0: pose}, axes, 20000, cfg)
        return [round(d, 3) for n, d in planes if n[2] < -0.9]

    floor, soffit, ceiling = fill([0, 0, 1], 0.0), fill([0, 0, 1], 2.03), fill([0, 0, 1], 2.4)
    assert ceilings([floor, soffit]) == []
    assert ceilings([floor, soffit, ceiling]) == [2.4]
    assert ceilings([soffit]) == [2.03]


def test_wall_yaw_from_lines_follows_a_turned_world():
    """Uniform room surfaces (their edges are the straight lines) and a textured table; the world turned
    by 25 degrees turns the estimate with it. Noise textures alone give no direction (None)."""
    from planarrecon_blender.core.geometry.mvs_lines import wall_yaw_from_lines

    poses = line_poses(3)
    noisy, _, _, K = render_keyframes(room_scene(seed=0), poses)
    assert wall_yaw_from_lines(noisy, [K] * 3, poses)[0] is None
    quads = room_scene(seed=0, textureless_walls=True)
    for q in quads[:6]:
        q.texture[:] = q.texture.reshape(-1, 3).mean(0).astype(np.uint8)
    colors, _, _, K = render_keyframes(quads, poses)
    yaw0, _ = wall_yaw_from_lines(colors, [K] * 3, poses)
    turned = [yaw_transform(25.0) @ P for P in poses]
    yaw25, _ = wall_yaw_from_lines(colors, [K] * 3, turned)
    assert yaw0 is not None and abs((yaw0 + 45.0) % 90.0 - 45.0) < 1.0
    assert yaw25 is not None and abs((yaw25 - 25.0 + 45.0) % 90.0 - 45.0) < 1.0


def test_lines_between_colours_of_equal_brightness_are_found():
    """A room whose walls and floor differ in colour but not in brightness: the edges between them are
    lost in a grey image; line segments are found in each colour channel, so they still give the
    direction."""
    import cv2

    from planarrecon_blender.core.geometry.mvs_lines import horizontal_line_yaws, wall_yaw_from_lines

    poses = line_poses(3)
    quads = room_scene(seed=0, table=False)
    for i, q in enumerate(quads[:6]):  # grey 101.9 and 101.8: (0.299, 0.587, 0.114) . rgb
        q.texture[:] = (200, 60, 60) if i % 2 else (56, 134, 56)
    colors, _, _, K = render_keyframes(quads, poses)
    grey = cv2.cvtColor(colors[0], cv2.COLOR_RGB2GRAY)
    assert np.ptp(grey) <= 2  # no edge left in grey
    _, w_grey = horizontal_line_yaws(np.repeat(grey[..., None], 3, 2), K, poses[0])
    _, w_colour = horizontal_line_yaws(colors[0], K, poses[0])
    assert w_grey.sum() < 20 and w_colour.sum() > 300
    turned = [yaw_transform(25.0) @ P for P in poses]
    yaw25, _ = wall_yaw_from_lines(colors, [K] * 3, turned)
    assert yaw25 is not None and abs((yaw25 - 25.0 + 45.0) % 90.0 - 45.0) < 1.0


def test_room_direction_is_kept_where_the_fragment_lines_support_it(monkeypatch):
    """A fragment whose strongest lines are a turned crate (60 % of the length at 40 degrees) keeps the
    room's direction (10 degrees, 40 %); it takes its own only where its lines do not show the room's."""
    from planarrecon_blender.core.geometry import mvs_lines

    yaws = np.r_[np.full(60, 40.0), np.full(40, 10.5)]
    monkeypatch.setattr(mvs_lines, "horizontal_line_yaws", lambda color, K, pose: (yaws, np.full(100, 10.0)))
    frames = ([np.zeros((4, 4, 3), np.uint8)] * 2, [np.eye(3)] * 2, [np.eye(4)] * 2)
    own, _ = mvs_lines.wall_yaw_from_lines(*frames)
    assert own == pytest.approx(40.0, abs=0.6)
    lines = ([yaws] * 2, [np.full(100, 10.0)] * 2)
    assert 0.5 < mvs_lines.yaw_support(*lines, 10.2) < 0.8 and mvs_lines.yaw_support(*lines, 70.0) < 0.01
    kept, _ = mvs_lines.wall_yaw_from_lines(*frames, room_yaw_deg=10.2)
    assert kept == pytest.approx(10.2)
    other, _ = mvs_lines.wall_yaw_from_lines(*frames, room_yaw_deg=70.0)
    assert other == pytest.approx(40.0, abs=0.6)
    strict, _ = mvs_lines.wall_yaw_from_lines(*frames, room_yaw_deg=10.2, min_room_support=0.9)
    assert strict == pytest.approx(40.0, abs=0.6)


def _uniform_room_keyframes(poses):
    quads = room_scene(seed=0, textureless_walls=True)
    for q in quads[:6]:
        q.texture[:] = q.texture.reshape(-1, 3).mean(0).astype(np.uint8)
    colors, _, _, K = render_keyframes(quads, poses)
    return colors, K


@pytest.mark.slow
def test_room_wall_direction_fills_in_where_a_fragment_has_no_clear_lines():
    """Noise textures give no line direction: the room's direction from the sequence is swept instead of
    the stereo fallback; a fragment with clear lines of its own keeps them."""
    poses = line_poses(3)
    noisy, _, _, K = render_keyframes(room_scene(seed=0), poses)
    plain = run_mvs(noisy, [K] * 3, poses)
    given = run_mvs(noisy, [K] * 3, poses, config=MvsConfig(room_wall_yaw_deg=25.0))
    assert given.wall_yaw_deg == pytest.approx(25.0) and given.wall_yaw_estimated
    assert plain.wall_yaw_deg is None or abs((plain.wall_yaw_deg - 25.0 + 45.0) % 90.0 - 45.0) > 5.0
    colors, K = _uniform_room_keyframes(poses)
    own = run_mvs(colors, [K] * 3, poses, config=MvsConfig(room_wall_yaw_deg=25.0))
    assert abs((own.wall_yaw_deg + 45.0) % 90.0 - 45.0) < 1.0


def test_room_wall_yaw_from_frames_across_the_sequence():
    """The pipeline's room direction: line directions of frames sampled over the sequence, in a world turned
    by 25 degrees; a frame that fails to load is skipped."""
    from planarrecon_blender.core.io.frames import Frame
    from planarrecon_blender.core.pipeline import room_wall_yaw_deg

    poses = [yaw_transform(25.0) @ P for P in line_poses(4)]
    colors, K = _uniform_room_keyframes(line_poses(4))

    class Sequence:
        def frame(self, i):
            if i == 2:
                raise InputError("corrupt image", f"color/{i}.jpg")
            return Frame(index=i, name=str(i), color=colors[i], K_color=K, pose=poses[i])

    yaw = room_wall_yaw_deg(Sequence(), 4, 48)
    assert yaw is not None and abs((yaw - 25.0 + 45.0) % 90.0 - 45.0) < 1.0
    assert room_wall_yaw_deg(Sequence(), 0, 48) is None
    # the segments are found in threads: the same lines, in frame order, for any number of them
    from planarrecon_blender.core.geometry.mvs_lines import sequence_line_yaws
    one, three = sequence_line_yaws(Sequence(), 4, 48, workers=1), sequence_line_yaws(Sequence(), 4, 48, workers=3)
    assert len(one[0]) == 3 and all(len(y) > 0 for y in one[0])
    for a, b in zip(one[0] + one[1], three[0] + three[1]):
        np.testing.assert_array_equal(a, b)


def _layout_keyframe(hole_rgb, floor_rgb=(200, 190, 180), hole_labels=1):
    """One 80x60 keyframe 1.5 m above the floor z = 0, looking level along +y: stereo depth on the floor
    in rows 48-59 (`floor_rgb`: one colour, or one per row (12, 3)), a uniform region without depth above
    it (rows 0-47, `hole_rgb`: one colour or one per row (48, 3); `hole_labels`: its region id, or one
    per row) whose rays below the horizon run on to the floor behind it; one neighbour 5 cm to the side."""
    from planarrecon_blender.core.geometry.mvs_planar import NeighbourView

    h, w = 60, 80
    K = np.array([[30.0, 0.0, 40.0], [0.0, 30.0, 30.0], [0.0, 0.0, 1.0]])
    pose = np.eye(4)
    pose[:3, :3] = [[1, 0, 0], [0, 0, 1], [0, -1, 0]]  # camera x, y (down), z -> world x, -z, y
    pose[:3, 3] = [0.0, 0.0, 1.5]
    v, u = np.meshgrid(np.arange(h) + 0.5, np.arange(w) + 0.5, indexing="ij")
    rays = np.linalg.inv(K) @ np.stack([u.ravel(), v.ravel(), np.ones(h * w)])
    depth = np.zeros((h, w), np.float32)
    depth[48:] = (1.5 / rays[1].reshape(h, w))[48:]  # the floor, where camera y = 1.5 m
    labels = np.zeros((h, w), np.int32)
    labels[:48] = np.broadcast_to(np.asarray(hole_labels, np.int32).reshape(-1, 1), (48, w))
    rgb = np.zeros((h, w, 3), np.uint8)
    rgb[48:] = np.broadcast_to(np.asarray(floor_rgb, np.uint8).reshape(-1, 1, 3), (12, w, 3))
    rgb[:48] = np.broadcast_to(np.asarray(hole_rgb, np.uint8).reshape(-1, 1, 3), (48, w, 3))
    src_from_ref = np.eye(4)
    src_from_ref[0, 3] = -0.05
    view = NeighbourView(rgb.astype(np.float32), np.zeros((h, w), np.float32), K, src_from_ref,
                         np.ones(3, np.float32))
    return depth, labels, rgb, rays, [view], pose


@pytest.mark.parametrize("colour_test", [True, False])
def test_layout_floor_does_not_run_on_behind_a_uniform_wall(colour_test):
    """The floor's layout plane fills a uniform hole of the floor's colour (the floor going on, far away),
    but not a grey wall standing on it whose rays would meet the floor behind it; without the colour test
    (layout_max_colour_diff = 0) the wall is wrongly filled with the floor."""
    from planarrecon_blender.core.geometry.mvs_layout import layout_fills
    from planarrecon_blender.core.geometry.mvs_planar import PlanarFillConfig

    cfg = PlanarFillConfig() if colour_test else PlanarFillConfig(layout_max_colour_diff=0.0)
    floor = [(np.array([0.0, 0.0, 1.0]), 0.0)]
    filled = {}
    for name, colour in (("floor colour", (196, 186, 176)), ("grey wall", (130, 125, 120))):
        depth, labels, rgb, rays, views, pose = _layout_keyframe(colour)
        fills, _ = layout_fills(depth, labels, [], rgb, rays, views, pose, floor, cfg,
                                min_depth_m=0.3, max_depth_m=6.0)
        filled[name] = sum(len(f.pixels) for f in fills)
    assert filled["floor colour"] > 500  # rows 38-47: the floor up to 6 m
    if colour_test:
        assert filled["grey wall"] == 0
    else:
        assert filled["grey wall"] > 500


def test_layout_floor_colour_test_is_local_to_the_rim():
    """A shaded floor (dark near the camera, brighter towards the hole, as under a window or a lamp)
    runs on into a hole of the colour it has at the hole's rim: filled, although that colour is far
    (more than layout_max_colour_diff) from the floor's mean colour in the keyframe."""
    from planarrecon_blender.core.geometry.mvs_layout import layout_fills
    from planarrecon_blender.core.geometry.mvs_planar import PlanarFillConfig

    cfg = PlanarFillConfig()
    rows = np.linspace(0.0, 1.0, 12)[:, None]  # row 48 (next to the hole) .. row 59 (nearest the camera)
    floor = np.round((1 - rows) * [170, 140, 90] + rows * [90, 65, 30])
    hole = (172, 142, 92)
    assert np.abs(floor.mean(0) - hole).max() > cfg.layout_max_colour_diff
    depth, labels, rgb, rays, views, pose = _layout_keyframe(hole, floor)
    fills, _ = layout_fills(depth, labels, [], rgb, rays, views, pose, [(np.array([0.0, 0.0, 1.0]), 0.0)], cfg,
                            min_depth_m=0.3, max_depth_m=6.0)
    assert sum(len(f.pixels) for f in fills) > 500


def test_layout_floor_takes_the_floor_part_of_a_hole_and_not_the_wall_on_it():
    """One hole joins two uniform regions: a grey wall (rows 30-39, below the horizon) standing on the
    floor's continuation in the floor's colour (rows 40-47). Along the hole's rim on the floor plane the
    colour goes on without a step; each region on its own, the floor part is filled and the wall is not
    (its rim on the floor plane has no measured depth)."""
    from planarrecon_blender.core.geometry.mvs_layout import layout_fills
    from planarrecon_blender.core.geometry.mvs_planar import PlanarFillConfig

    rows = np.arange(48)
    wall = rows < 40
    hole_rgb = np.where(wall[:, None], [[130, 125, 120]], [[200, 190, 180]])
    depth, labels, rgb, rays, views, pose = _layout_keyframe(hole_rgb, hole_labels=np.where(wall, 1, 2))
    fills, _ = layout_fills(depth, labels, [], rgb, rays, views, pose, [(np.array([0.0, 0.0, 1.0]), 0.0)],
                            PlanarFillConfig(), min_depth_m=0.3, max_depth_m=6.0)
    filled_rows = np.concatenate([f.pixels for f in fills]) // 80 if fills else np.zeros(0, int)
    assert len(filled_rows) > 300 and filled_rows.min() >= 40      # the floor's part, rows 40-47
    assert not np.any(filled_rows < 40)                              # and none of the wall


def test_sweep_costs_stay_finite_where_a_neighbour_is_saturated():
    """A neighbour whose right three quarters are blown out (255 everywhere, a window or a lamp) and a
    textured reference: every hypothesis gets a finite cost. Flat windows' variance rounds slightly
    negative; before the clamp 5135 of the 76800 costs here were NaN (and a NaN wins the argmin, so
    those pixels were lost whatever their true match)."""
    H, W = 60, 80
    rng = np.random.default_rng(1)
    ref = torch.from_numpy((rng.random((H, W)) * 255).astype(np.float32))
    src = np.full((H, W), 255.0, np.float32)
    src[:, :20] = rng.random((H, 20)) * 255
    src = torch.from_numpy(src)[None, None].repeat(2, 1, 1, 1)
    K = torch.tensor([[60.0, 0, 40], [0, 60, 30], [0, 0, 1]])
    rays = sweep.pixel_rays(K, H, W)
    terms = []
    for v in range(2):
        src_from_ref = torch.eye(4)
        src_from_ref[0, 3] = 0.1 * (v + 1)
        terms.append(sweep.projection_terms(K, src_from_ref, rays))
    a, b = torch.stack([x for x, _ in terms]), torch.stack([y for _, y in terms])
    costs = sweep.sweep_costs(ref, src, a, b, torch.linspace(0.5, 3, 16)[:, None], None, window_px=5,
                              best_k=1, chunk=2)
    assert torch.isfinite(costs).all()
    assert float(costs.min()) >= 0.0 and float(costs.max()) <= 2.0


def _checker_floor_views(baseline_m=0.9):
    """A 160x120 keyframe 1.5 m above a checkered floor (0.25 m squares of two colours), looking level
    along +y, with a striped panel (0.8 x 0.9 m) standing 2.5 m ahead; and one neighbour `baseline_m` to
    the right. Rendered with 3x3 supersampling. Stereo depth only on rows 110-119 (the floor next to the
    camera); rows 76-109 are textured pixels (label 0) without depth, rows 0-75 one uniform region.
    Returns (depth, labels, rgb, rays, views, pose, true floor depth (h, w), panel mask (h, w))."""
    from planarrecon_blender.core.geometry.mvs_planar import NeighbourView

    h, w, ss = 120, 160, 3
    K = np.array([[60.0, 0.0, 80.0], [0.0, 60.0, 60.0], [0.0, 0.0, 1.0]])
    R = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])  # camera x, y (down), z -> world x, -z, y

    def shoot(centre):
        v, u = np.meshgrid((np.arange(h * ss) + 0.5) / ss, (np.arange(w * ss) + 0.5) / ss, indexing="ij")
        d = R @ np.linalg.inv(K) @ np.stack([u.ravel(), v.ravel(), np.ones(u.size)])  # world rays, camera z = 1
        t_floor = np.where(d[2] < -1e-9, -centre[2] / np.minimum(d[2], -1e-9), np.inf)
        t_panel = np.where(d[1] > 1e-9, (2.5 - centre[1]) / np.maximum(d[1], 1e-9), np.inf)
        hit = centre[:, None] + d * t_panel
        t_panel[(np.abs(hit[0]) > 0.4) | (hit[2] < 0) | (hit[2] > 0.9)] = np.inf
        on_floor = centre[:, None] + d * np.where(np.isfinite(t_floor), t_floor, 0.0)
        squares = (np.floor(on_floor[0] / 0.25) + np.floor(on_floor[1] / 0.25)) % 2
        col = np.where(np.isfinite(t_floor)[:, None],
                       np.where(squares[:, None] > 0, [[150.0, 60, 50]], [[60.0, 60, 130]]), [[128.0, 128, 128]])
        stripes = np.floor(np.where(np.isfinite(t_panel), hit[0], 0.0) / 0.04) % 2
        panel = t_panel < t_floor
        col[panel] = np.where(stripes[panel, None] > 0, [[230.0, 230, 230]], [[40.0, 40, 40]])
        img = col.reshape(h, ss, w, ss, 3).mean((1, 3))
        depth_floor = np.where(np.isfinite(t_floor), t_floor, 0.0).reshape(h, ss, w, ss)[:, ss // 2, :, ss // 2]
        return np.round(img).astype(np.uint8), depth_floor, panel.reshape(h, ss, w, ss).any((1, 3))

    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = R, [0.0, 0.0, 1.5]
    rgb, floor_depth, panel = shoot(np.array([0.0, 0.0, 1.5]))
    src_rgb, _, _ = shoot(np.array([baseline_m, 0.0, 1.5]))
    v, u = np.meshgrid(np.arange(h) + 0.5, np.arange(w) + 0.5, indexing="ij")
    rays = np.linalg.inv(K) @ np.stack([u.ravel(), v.ravel(), np.ones(h * w)])
    depth = np.zeros((h, w), np.float32)
    depth[110:] = floor_depth[110:]  # the ray parameter is the camera z-depth (rays have z = 1)
    labels = np.zeros((h, w), np.int32)
    labels[:76] = 1
    src_from_ref = np.eye(4)
    src_from_ref[0, 3] = -baseline_m
    view = NeighbourView(src_rgb.astype(np.float32), np.zeros((h, w), np.float32), K, src_from_ref,
                         np.ones(3, np.float32))
    return depth, labels, rgb, rays, [view], pose, floor_depth, panel


@pytest.mark.parametrize("textured", [True, False])
def test_layout_floor_fills_a_textured_floor_but_not_a_textured_panel_on_it(textured):
    """A tiled floor's textured pixels get no stereo depth (the repeating squares are ambiguous) and are
    no uniform region: the floor's layout plane fills them, each pixel checked against the neighbour, but
    not the striped panel standing on it (through the floor plane its stripes land elsewhere in the
    neighbour). With layout_textured off they stay empty."""
    from planarrecon_blender.core.geometry.mvs_layout import layout_fills
    from planarrecon_blender.core.geometry.mvs_planar import PlanarFillConfig

    depth, labels, rgb, rays, views, pose, floor_depth, panel = _checker_floor_views()
    fills, _ = layout_fills(depth, labels, [], rgb, rays, views, pose, [(np.array([0.0, 0.0, 1.0]), 0.0)],
                            PlanarFillConfig(layout_textured=textured), min_depth_m=0.3, max_depth_m=6.0)
    filled = np.zeros(120 * 160, np.float32)
    for f in fills:
        filled[f.pixels] = f.depth_m
    filled = filled.reshape(120, 160)
    floor_px = np.zeros((120, 160), bool)
    floor_px[81:110] = True  # within 6 m
    floor_px &= ~panel
    if not textured:
        assert not (filled[76:110] > 0).any()
        return
    got = floor_px & (filled > 0)
    assert got.sum() > 0.8 * floor_px.sum(), (got.sum(), floor_px.sum())
    np.testing.assert_allclose(filled[got], floor_depth[got], rtol=0.01)
    assert (filled[panel] > 0).sum() < 0.2 * panel.sum(), ((filled[panel] > 0).sum(), panel.sum())


def test_photo_optimum_offset_points_from_a_plane_slightly_off_towards_the_true_one():
    """The tiled floor of _checker_floor_views through the true floor plane, and through planes 5 and
    10 cm too high and 5 cm too low: the colours agree best at the true plane (vertex near 0 steps)
    and, for a plane off, on its side towards the truth (the step is one pixel of disparity, 6-8 cm
    here)."""
    from planarrecon_blender.core.geometry.mvs_planar import photo_optimum_offset, plane_depth

    depth, labels, rgb, rays, views, pose, floor_depth, panel = _checker_floor_views()
    mask = np.zeros((120, 160), bool)
    mask[81:110] = True
    px = np.flatnonzero((mask & ~panel).reshape(-1))
    colours = rgb.reshape(-1, 3)[px].astype(np.float32)
    R, t = pose[:3, :3], pose[:3, 3]
    found = {}
    for height_m in (0.0, 0.05, 0.1, -0.05):
        n_cam, d_cam = R.T @ np.array([0.0, 0.0, 1.0]), -height_m + t[2]
        dz, _ = plane_depth(n_cam, d_cam, rays[:, px])
        found[height_m], step_m = photo_optimum_offset((rays[:, px] * dz).T, colours, views, 120, 160, d_cam)
        assert 0.05 < step_m < 0.09
    assert abs(found[0.0]) < 0.2, found
    assert found[0.05] > 0.5 and found[0.1] > found[0.05], found  # too high: the colours want it lower
    assert found[-0.05] < -0.5, found


@pytest.mark.slow
def test_fine_refinement_sharpens_the_depth(textured_room):
    """The per-pixel refinement on images twice the working size (fine_scale 2) against the sweep's own
    subpixel fit (fine_scale 1), stereo alone (no planar fill). Measured: within 1 % 0.74 -> 0.85, median
    0.55 % -> 0.38 %."""
    from planarrecon_blender.core.geometry.mvs_planar import PlanarFillConfig

    colors, poses, K, gt = (textured_room[k] for k in ("colors", "poses", "K", "depths"))
    stats = {}
    for scale in (1, 2):
        cfg = MvsConfig(fine_scale=scale, planar_fill=PlanarFillConfig(enabled=False))
        res = run_mvs(colors, [K] * len(poses), poses, config=cfg)
        valid, rel = depth_errors(res.depth_maps, gt)
        stats[scale] = (valid, np.median(rel), np.mean(rel < 0.01))
    assert stats[2][1] < 0.85 * stats[1][1]
    assert stats[2][2] > stats[1][2] + 0.05
    assert stats[2][0] > 0.95 * stats[1][0]  # no coverage lost
