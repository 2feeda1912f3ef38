"""Observed-GT evaluation (core/eval/visibility.py, evaluate.py): a small rendered scene with a plane
no camera sees and a panel that hides part of a wall, checked against an analytic ray-cast reference."""

from __future__ import annotations

import argparse
import json

import cv2
import numpy as np
import pytest

from planarrecon_blender.core.errors import InputError
from planarrecon_blender.core.eval import command, evaluate, loading, metrics, visibility
from planarrecon_blender.core.io.scannet import write_scannet_frame, write_scannet_intrinsics
from tests.scenes import Quad, intrinsics, look_at, render
from tests.test_metrics import join, quad, write_gt_scene, write_prediction

W, H = 160, 120
DENSITY, VOXEL = 10_000.0, 0.04  # coarse sampling keeps the tests fast
X, Y, Z = np.eye(3)

# (plane id, origin, u axis, v axis, size u, size v), metres, z up
PLANES = [
    (1, (0.0, 0.0, 0.0), X, Y, 3.0, 4.0),   # floor
    (2, (0.0, 4.0, 0.0), X, Z, 3.0, 2.5),   # far wall, partly behind the panel
    (3, (0.0, 0.0, 0.0), X, Z, 3.0, 2.5),   # wall behind both cameras: never seen
    (4, (1.2, 2.5, 0.9), X, Z, 0.6, 0.6),   # free-standing panel in front of the far wall
]
EYES = [np.array([1.3, 1.0, 1.2]), np.array([1.7, 1.0, 1.2])]
TARGET = np.array([1.5, 4.0, 1.0])


def scene_quads(ids=(1, 2, 3, 4)) -> list[Quad]:
    tex = np.full((8, 8, 3), 128, np.uint8)
    return [Quad(i, np.array(o, float), u.copy(), v.copy(), su, sv, tex)
            for i, o, u, v, su, sv in PLANES if i in ids]


def scene_mesh(ids=(1, 2, 3, 4), id_offset=0):
    return join(*[quad(o, u * su, v * sv, i + id_offset) for i, o, u, v, su, sv in PLANES if i in ids])


def camera_poses() -> list[np.ndarray]:
    return [look_at(eye, TARGET) for eye in EYES]


def write_scene(root, with_masks=True):
    """gt/mesh.ply, pose/, intrinsic/, color/ and (optionally) gt/instance/ of the two-camera scene."""
    write_gt_scene(root, *scene_mesh())
    K = intrinsics(W, H)
    write_scannet_intrinsics(root, K, K)
    for i, pose in enumerate(camera_poses()):
        color, depth, ids = render(scene_quads(), K, pose, W, H)
        write_scannet_frame(root, i, color, depth, pose, color_format="png")
        if with_masks:
            (root / "gt" / "instance").mkdir(parents=True, exist_ok=True)
            assert cv2.imwrite(str(root / "gt" / "instance" / f"{i}.png"), ids.astype(np.uint16))
    return root


def gt_samples(scene):
    gt = loading.load_ground_truth(scene)
    return metrics.sample_surface(gt.vertices, gt.faces, gt.face_labels, DENSITY, VOXEL, seed=0)


def reference_seen(points, labels, quads, poses, K, margin_px=0.0):
    """Analytic visibility: in front, inside the image (shrunk by margin_px), and no other quad cuts the
    segment camera -> point. Independent of the masks."""
    seen = np.zeros(len(points), bool)
    for pose in poses:
        R, c = pose[:3, :3], pose[:3, 3]
        cam = (points - c) @ R
        z = cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = K[0, 0] * cam[:, 0] / z + K[0, 2]
            v = K[1, 1] * cam[:, 1] / z + K[1, 2]
        ok = (z > 0) & (u >= margin_px) & (u < W - margin_px) & (v >= margin_px) & (v < H - margin_px)
        d = points - c
        for q in quads:
            denom = d @ q.normal
            with np.errstate(divide="ignore", invalid="ignore"):
                t = ((q.origin - c) @ q.normal) / denom
            p = c + d * t[:, None]
            a, b = (p - q.origin) @ q.u_axis, (p - q.origin) @ q.v_axis
            blocks = (labels != q.plane_id) & (t > 1e-6) & (t < 1 - 1e-6) & (a >= 0) & (a <= q.size_u) \
                & (b >= 0) & (b <= q.size_v)
            ok &= ~blocks
        seen |= ok
    return seen


def away_from_edges(points, labels, margin_m):
    """(N,) bool: points farther than margin_m from their own quad's border (a grazing pixel at a corner
    may show the neighbouring plane)."""
    inner = np.zeros(len(points), bool)
    for q in scene_quads():
        sel = labels == q.plane_id
        a, b = (points[sel] - q.origin) @ q.u_axis, (points[sel] - q.origin) @ q.v_axis
        inner[sel] = (a > margin_m) & (a < q.size_u - margin_m) & (b > margin_m) & (b < q.size_v - margin_m)
    return inner


def eval_args(pred, gt, *extra):
    parser = argparse.ArgumentParser()
    command.add_arguments(parser)
    return parser.parse_args([str(pred), str(gt), "--density", str(DENSITY), "--voxel", str(VOXEL), *extra])


# ----------------------------------------------------------------------------- pure projection


def test_points_seen_in_frame_pixel_convention():
    K = np.array([[100.0, 0, 4.0], [0, 100.0, 3.0], [0, 0, 1]])
    ids = np.zeros((6, 8), np.uint16)
    ids[1, 2] = 5  # pixel column 2, row 1 covers u in [2, 3), v in [1, 2)
    pose = np.eye(4)

    def at(u, v, z=2.0):  # the camera-frame point that projects to (u, v) at depth z
        return [(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z]

    pts = np.array([at(2.5, 1.5), at(2.0, 1.0), at(2.999, 1.999), at(3.0, 1.5), at(2.5, 2.0),
                    at(2.5, 1.5, -2.0), at(2.5, 1.5), at(2.5, 1.5, 9.0)])
    labels = np.array([5, 5, 5, 5, 5, 5, 6, 5])
    seen = visibility.points_seen_in_frame(pts, labels, pose, K, ids)
    assert seen.tolist() == [True, True, True, False, False, False, False, True]
    capped = visibility.points_seen_in_frame(pts, labels, pose, K, ids, max_depth_m=5.0)
    assert capped.tolist() == [True, True, True, False, False, False, False, False]
    # the same points in a moved camera's world (not those exactly on a pixel edge: float rounding)
    T = look_at(np.array([1.0, -2.0, 0.5]), np.array([3.0, 1.0, 0.0]))
    keep = [0, 2, 5, 6, 7]
    world = pts[keep] @ T[:3, :3].T + T[:3, 3]
    assert np.array_equal(visibility.points_seen_in_frame(world, labels[keep], T, K, ids), seen[keep])


def test_labels_in_image_prefilter():
    ids = np.array([[0, 3], [7, 7]], np.uint16)
    assert visibility.labels_in_image(np.array([3, 4, 7, 100_000]), ids).tolist() == [True, False, True, False]
    assert visibility.labels_in_image(np.array([3, 1 << 40]), ids).tolist() == [True, False]


def test_geometry_with_observed_mask_on_points():
    gt = np.array([[0.0, 0, 0], [1.0, 0, 0], [5.0, 0, 0], [6.0, 0, 0]])
    observed = np.array([True, True, False, False])
    pred = np.array([[0.0, 0, 0.01], [1.0, 0, 0.01], [5.0, 0, 0.02], [3.0, 0, 0]])  # last one far from any GT
    g = metrics.geometry_metrics(pred, gt, 0.05, gt_observed=observed)
    assert g["precision"] == 0.75 and g["recall"] == 1.0 and g["comp_m"] == pytest.approx(0.01)
    full = metrics.geometry_metrics(pred, gt, 0.05)
    assert full["precision"] == 0.75 and full["recall"] == 0.75 and full["acc_m"] == g["acc_m"]
    r = metrics.evaluate_samples(pred, np.array([1, 1, 2, 3]), gt, np.array([1, 1, 2, 2]), gt_observed=observed)
    assert r["geometry"] == g and r["full_gt"]["geometry"] == full and r["observed_fraction"] == 0.5
    with pytest.raises(ValueError, match="observed GT is empty"):
        metrics.geometry_metrics(pred, gt, 0.05, gt_observed=np.zeros(4, bool))


# ----------------------------------------------------------------------------- the crop on a rendered scene


def test_observed_mask_matches_analytic_visibility(tmp_path):
    scene = write_scene(tmp_path / "scene")
    pts, lab = gt_samples(scene)
    frames, reason = visibility.find_visibility_frames(scene / "gt" / "mesh.ply")
    assert reason == "" and len(frames) == 2 and frames.color_size == (W, H)
    seen = visibility.observed_mask(pts, lab, frames)
    K = intrinsics(W, H)
    ref = reference_seen(pts, lab, scene_quads(), camera_poses(), K)
    assert np.mean(seen == ref) > 0.98  # disagreements: within a pixel of an edge
    # the wall behind the cameras is cropped entirely
    assert not seen[lab == 3].any() and (lab == 3).sum() > 100
    # the part of the far wall hidden behind the panel from both cameras: x in [1.1, 1.9], z in [0.6, 1.8]
    wall = lab == 2
    hidden = wall & (pts[:, 0] > 1.2) & (pts[:, 0] < 1.8) & (pts[:, 2] > 0.7) & (pts[:, 2] < 1.7)
    assert hidden.sum() > 50 and not seen[hidden].any()
    assert not ref[hidden].any()
    # well inside the view and not hidden: seen
    clear = reference_seen(pts, lab, scene_quads(), camera_poses(), K, margin_px=3.0)
    shadow_margin = wall & (pts[:, 0] > 0.95) & (pts[:, 0] < 2.05) & (pts[:, 2] > 0.5) & (pts[:, 2] < 1.9)
    sure = clear & ~shadow_margin & (lab != 4) & away_from_edges(pts, lab, 0.05)
    assert sure.sum() > 500 and seen[sure].all()
    assert seen[lab == 4].mean() > 0.9  # the panel itself
    # every frame's mask agrees: the other stride / depth options only remove observations
    first_only = visibility.observed_mask(pts, lab, frames, stride=2)
    assert not (first_only & ~seen).any() and first_only.sum() < seen.sum()
    near = visibility.observed_mask(pts, lab, frames, max_depth_m=2.0)
    assert not near[wall].any() and near[lab == 4].any()  # far wall at depth ~3 m, panel at ~1.5 m


def test_prediction_without_the_unseen_plane_has_full_recall_on_observed_gt(tmp_path):
    scene = write_scene(tmp_path / "scene")
    pred = write_prediction(tmp_path / "pred", *scene_mesh(ids=(1, 2, 4), id_offset=100))
    r = evaluate.evaluate_paths(pred, scene, density_per_m2=DENSITY, voxel_m=VOXEL)
    assert r["gt_set"] == "observed" and r["gt_set_description"] == "observed GT (2 frames)"
    g, full = r["geometry"], r["full_gt"]["geometry"]
    assert g["recall"] == 1.0 and g["precision"] == 1.0 and g["fscore"] == 1.0
    assert full["recall"] < 0.85 and full["precision"] == 1.0  # the unseen wall is ~27% of the GT area
    assert 0.2 < r["observed_fraction"] < 0.8
    c = r["counts"]
    assert c["gt_points"] < c["gt_points_full"] and c["gt_planes"] == 3 and c["gt_planes_full"] == 4
    assert r["segmentation"]["sc"] > 0.97 and r["full_gt"]["segmentation"]["sc"] < r["segmentation"]["sc"]
    assert {p["gt_id"] for p in r["per_plane"]["planes"]} == {1, 2, 4}
    assert r["per_plane"]["fidelity_m"] < 0.03
    json.dumps(r, allow_nan=False)


def test_precision_uses_the_full_gt_and_recall_the_observed_gt(tmp_path):
    scene = write_scene(tmp_path / "scene")
    # predict only the unseen wall (correct, but never observed): precise, yet recalls nothing observed
    pred = write_prediction(tmp_path / "pred", *scene_mesh(ids=(3,)))
    r = evaluate.evaluate_paths(pred, scene, density_per_m2=DENSITY, voxel_m=VOXEL)
    assert r["geometry"]["precision"] == 1.0
    assert r["geometry"]["recall"] < 0.1  # only observed floor points along the shared edge
    # a plane far from any GT surface counts against precision
    stray = quad((0.5, 2.0, 2.0), (1.0, 0, 0), (0, 1.0, 0), 9)
    pred2 = write_prediction(tmp_path / "pred2", *join(scene_mesh(), stray))
    r2 = evaluate.evaluate_paths(pred2, scene, density_per_m2=DENSITY, voxel_m=VOXEL)
    assert r2["geometry"]["precision"] < 0.99 and r2["geometry"]["recall"] == 1.0


def test_scene_against_itself_stays_perfect(tmp_path, capsys):
    scene = write_scene(tmp_path / "scene")
    assert command.run(eval_args(scene, scene, "--json")) == 0
    out = capsys.readouterr()
    r = json.loads(out.out)
    assert "observed GT (2 frames)" in out.err
    assert r["gt_set"] == "observed" and r["observed_fraction"] < 0.8
    g, s, p = r["geometry"], r["segmentation"], r["per_plane"]
    assert g["precision"] == 1.0 and g["recall"] == 1.0 and g["fscore"] == 1.0
    assert g["acc_m"] == 0.0 and g["comp_m"] == 0.0
    assert s["sc"] == 1.0 and s["voi_bits"] == 0.0 and s["ri"] == 1.0
    assert p["fidelity_m"] == 0.0 and p["accuracy_m"] == 0.0
    assert [q["gt_id"] for q in p["planes"]] == [q["pred_id"] for q in p["planes"]]
    assert r["full_gt"]["geometry"]["fscore"] == 1.0


def test_full_gt_flag_restores_the_old_numbers(tmp_path, capsys):
    scene = write_scene(tmp_path / "scene")
    pred = write_prediction(tmp_path / "pred", *scene_mesh(ids=(1, 2, 4)))
    assert command.run(eval_args(pred, scene, "--json", "--full-gt")) == 0
    full = json.loads(capsys.readouterr().out)
    gt, pr = loading.load_ground_truth(scene), loading.load_prediction(pred)
    old = metrics.evaluate_meshes(pr.vertices, pr.faces, pr.face_labels, gt.vertices, gt.faces, gt.face_labels,
                                  density_per_m2=DENSITY, voxel_m=VOXEL)
    assert full["gt_set"] == "full" and full["gt_set_description"] == "full GT (--full-gt)"
    for key in ("geometry", "segmentation", "per_plane", "counts"):
        assert full[key] == json.loads(json.dumps(old[key])), key
    assert full["geometry"]["recall"] < 0.85
    # the observed run keeps the same full-GT geometry and segmentation on the side
    assert command.run(eval_args(pred, scene, "--json")) == 0
    observed = json.loads(capsys.readouterr().out)
    assert observed["full_gt"] == {"geometry": full["geometry"], "segmentation": full["segmentation"]}
    assert observed["geometry"]["recall"] == 1.0
    # the table shows both columns and names the GT set
    assert command.run(eval_args(pred, scene)) == 0
    table = capsys.readouterr().out
    assert "gt set: observed GT (2 frames)" in table and "full GT" in table


def test_without_masks_the_full_gt_is_used(tmp_path):
    scene = write_scene(tmp_path / "scene", with_masks=False)
    r = evaluate.evaluate_paths(scene, scene, density_per_m2=DENSITY, voxel_m=VOXEL)
    assert r["gt_set"] == "full" and r["observed_fraction"] is None and "full_gt" not in r
    assert r["gt_set_description"].startswith("full GT (no gt/instance/")
    assert r["geometry"]["fscore"] == 1.0


def test_cache_gives_the_same_mask(tmp_path):
    evaluate.clear_cache()
    scene = write_scene(tmp_path / "scene")
    pred = write_prediction(tmp_path / "pred", *scene_mesh(ids=(1, 2)))
    a = evaluate.evaluate_paths(pred, scene, density_per_m2=DENSITY, voxel_m=VOXEL)
    b = evaluate.evaluate_paths(pred, scene, density_per_m2=DENSITY, voxel_m=VOXEL)
    assert a["visibility"]["cached"] is False and b["visibility"]["cached"] is True
    for key in ("geometry", "segmentation", "per_plane", "counts", "full_gt"):
        assert a[key] == b[key]
    c = evaluate.evaluate_paths(pred, scene, density_per_m2=DENSITY, voxel_m=VOXEL, frame_stride=2)
    assert c["visibility"]["cached"] is False and c["visibility"]["frames"] == 1
    assert c["counts"]["gt_points"] < a["counts"]["gt_points"]
    evaluate.clear_cache()


def test_bad_visibility_inputs(tmp_path):
    scene = write_scene(tmp_path / "scene")
    pts, lab = gt_samples(scene)
    mask = scene / "gt" / "instance" / "1.png"
    cv2.imwrite(str(mask), np.zeros((H, W, 3), np.uint8))
    frames, _ = visibility.find_visibility_frames(scene / "gt" / "mesh.ply")
    with pytest.raises(InputError, match="1.png") as info:
        visibility.observed_mask(pts, lab, frames)
    assert "uint16" in str(info.value)
    cv2.imwrite(str(mask), np.zeros((H // 2, W // 2), np.uint16))
    with pytest.raises(InputError, match="80x60"):
        visibility.observed_mask(pts, lab, frames)
    # cameras behind the scene looking away from it: nothing observed is an error, not a silent full-GT score
    away = tmp_path / "away"
    write_scene(away)
    for i in range(2):
        eye = EYES[i] - [0, 10, 0]
        pose = look_at(eye, eye - [0, 1, 0])
        (away / "pose" / f"{i}.txt").write_text("\n".join(" ".join(f"{v:.9f}" for v in row) for row in pose) + "\n")
    with pytest.raises(InputError, match="--full-gt"):
        evaluate.evaluate_paths(away, away, density_per_m2=DENSITY, voxel_m=VOXEL)
    # lost tracking (inf pose) skips the frame; a pose file missing for a mask is skipped too
    (away / "pose" / "0.txt").write_text("inf inf inf inf\n" * 4)
    (away / "pose" / "1.txt").unlink()
    frames, reason = visibility.find_visibility_frames(away / "gt" / "mesh.ply")
    assert frames is None and "no usable frame" in reason
