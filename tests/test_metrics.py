"""Evaluation metrics (core/eval): hand-made cases with known answers."""

from __future__ import annotations

import argparse
import itertools
import json
import math

import numpy as np
import pytest

from planarrecon_blender.core.errors import InputError
from planarrecon_blender.core.eval import command, loading, metrics

# ----------------------------------------------------------------------------- helpers


def quad(corner, u, v, plane_id):
    """Two triangles spanning corner, corner+u, corner+u+v, corner+v (own vertices)."""
    c, u, v = (np.asarray(a, dtype=np.float64) for a in (corner, u, v))
    verts = np.array([c, c + u, c + u + v, c + v])
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    return verts, faces, np.full(2, plane_id)


def subdivided_quad(corner, u, v, plane_id, n=3):
    """The same rectangle as ``quad`` as an n x n grid of cells (a different triangulation)."""
    c, u, v = (np.asarray(a, dtype=np.float64) for a in (corner, u, v))
    s = np.linspace(0.0, 1.0, n + 1)
    verts = np.array([c + a * u + b * v for b in s for a in s])
    faces = []
    for j in range(n):
        for i in range(n):
            a, b = j * (n + 1) + i, j * (n + 1) + i + 1
            d, e = a + n + 1, b + n + 1
            faces += [[a, b, e], [a, e, d]]
    return verts, np.array(faces), np.full(len(faces), plane_id)


def join(*parts):
    verts, faces, labels, base = [], [], [], 0
    for v, f, lab in parts:
        verts.append(v)
        faces.append(f + base)
        labels.append(lab)
        base += len(v)
    return np.concatenate(verts), np.concatenate(faces), np.concatenate(labels)


def room(lo=(0.0, 0.0, 0.0), hi=(2.0, 1.5, 1.2), ids=(1, 2, 3, 4, 5, 6), maker=quad):
    """An axis-aligned box room: floor, ceiling and four walls, one plane id each."""
    (x0, y0, z0), (x1, y1, z1) = lo, hi
    dx, dy, dz = x1 - x0, y1 - y0, z1 - z0
    return join(
        maker((x0, y0, z0), (dx, 0, 0), (0, dy, 0), ids[0]),  # floor
        maker((x0, y0, z1), (dx, 0, 0), (0, dy, 0), ids[1]),  # ceiling
        maker((x0, y0, z0), (dx, 0, 0), (0, 0, dz), ids[2]),  # wall y = y0
        maker((x0, y1, z0), (dx, 0, 0), (0, 0, dz), ids[3]),  # wall y = y1
        maker((x0, y0, z0), (0, dy, 0), (0, 0, dz), ids[4]),  # wall x = x0
        maker((x1, y0, z0), (0, dy, 0), (0, 0, dz), ids[5]),  # wall x = x1
    )


def floor_and_table(z_shift=0.0, floor_ids=(1,), table_id=2):
    """A 2 x 2 m floor at z = 0 (split at x = 0 when two ids are given) and a 1 x 1 m top at z = 0.8."""
    parts = []
    if len(floor_ids) == 1:
        parts.append(quad((-1, -1, z_shift), (2, 0, 0), (0, 2, 0), floor_ids[0]))
    else:
        parts.append(quad((-1, -1, z_shift), (1, 0, 0), (0, 2, 0), floor_ids[0]))
        parts.append(quad((0, -1, z_shift), (1, 0, 0), (0, 2, 0), floor_ids[1]))
    parts.append(quad((-0.5, -0.5, 0.8 + z_shift), (1, 0, 0), (0, 1, 0), table_id))
    return join(*parts)


def write_ply(path, vertices, faces, face_ids=None, vertex_ids=None, fmt="binary_little_endian"):
    """A minimal PLY writer (binary or ascii) with optional uint32 plane_id properties."""
    path.parent.mkdir(parents=True, exist_ok=True)
    header = [f"ply", f"format {fmt} 1.0", f"element vertex {len(vertices)}",
              "property float x", "property float y", "property float z"]
    if vertex_ids is not None:
        header.append("property uint plane_id")
    header += [f"element face {len(faces)}", "property list uchar int vertex_indices"]
    if face_ids is not None:
        header.append("property uint plane_id")
    header.append("end_header")
    head = ("\n".join(header) + "\n").encode()
    if fmt == "ascii":
        rows = []
        for i, p in enumerate(vertices):
            rows.append(" ".join(f"{x:.9g}" for x in p) + (f" {vertex_ids[i]}" if vertex_ids is not None else ""))
        for i, f in enumerate(faces):
            rows.append(f"{len(f)} " + " ".join(str(int(k)) for k in f)
                        + (f" {face_ids[i]}" if face_ids is not None else ""))
        path.write_bytes(head + ("\n".join(rows) + "\n").encode())
        return path
    o = "<" if fmt == "binary_little_endian" else ">"
    vfields = [("x", o + "f4"), ("y", o + "f4"), ("z", o + "f4")] + (
        [("plane_id", o + "u4")] if vertex_ids is not None else [])
    vt = np.zeros(len(vertices), dtype=vfields)
    vt["x"], vt["y"], vt["z"] = np.asarray(vertices).T
    if vertex_ids is not None:
        vt["plane_id"] = vertex_ids
    k = np.asarray(faces).shape[1] if len(faces) else 3
    ffields = [("n", "u1"), ("idx", o + "i4", (k,))] + ([("plane_id", o + "u4")] if face_ids is not None else [])
    ft = np.zeros(len(faces), dtype=ffields)
    ft["n"] = k
    if len(faces):
        ft["idx"] = faces
    if face_ids is not None:
        ft["plane_id"] = face_ids
    path.write_bytes(head + vt.tobytes() + ft.tobytes())
    return path


def write_gt_scene(scene_dir, vertices, faces, face_labels):
    """A synth-style scene: gt/mesh.ply with per-vertex plane ids (vertices not shared)."""
    vertex_ids = np.zeros(len(vertices), dtype=np.uint32)
    vertex_ids[faces.ravel()] = np.repeat(face_labels, 3)
    write_ply(scene_dir / "gt" / "mesh.ply", vertices, faces, vertex_ids=vertex_ids)
    return scene_dir


def write_prediction(pred_dir, vertices, faces, face_labels):
    write_ply(pred_dir / "planes_mesh.ply", vertices, faces, face_ids=np.asarray(face_labels, dtype=np.uint32))
    return pred_dir


def evaluate_dirs(pred_dir, gt_dir, **kw):
    gt = loading.load_ground_truth(gt_dir)
    pred = loading.load_prediction(pred_dir)
    return metrics.evaluate_meshes(pred.vertices, pred.faces, pred.face_labels,
                                   gt.vertices, gt.faces, gt.face_labels, **kw)


def eval_args(pred, gt, *extra):
    parser = argparse.ArgumentParser()
    command.add_arguments(parser)
    return parser.parse_args([str(pred), str(gt), *extra])


# ----------------------------------------------------------------------------- brute force references


def brute_rand_index(g, p):
    agree = total = 0
    for i, j in itertools.combinations(range(len(g)), 2):
        agree += (g[i] == g[j]) == (p[i] == p[j])
        total += 1
    return agree / total


def brute_voi(g, p):
    n = len(g)
    joint, pg, pp = {}, {}, {}
    for a, b in zip(g, p):
        joint[(a, b)] = joint.get((a, b), 0) + 1 / n
        pg[a] = pg.get(a, 0) + 1 / n
        pp[b] = pp.get(b, 0) + 1 / n
    h_g_given_p = -sum(v * math.log2(v / pp[b]) for (a, b), v in joint.items())
    h_p_given_g = -sum(v * math.log2(v / pg[a]) for (a, b), v in joint.items())
    return h_g_given_p + h_p_given_g, h_g_given_p, h_p_given_g


def brute_covering(g, p):
    n = len(g)
    regions_g = {a: {i for i in range(n) if g[i] == a} for a in set(g)}
    regions_p = {b: {i for i in range(n) if p[i] == b} for b in set(p)}

    def cover(src, dst):
        return sum(len(r) * max(len(r & s) / len(r | s) for s in dst.values()) for r in src.values()) / n

    cg, cp = cover(regions_g, regions_p), cover(regions_p, regions_g)
    return (cg + cp) / 2, cg, cp


# ----------------------------------------------------------------------------- label-array metrics


@pytest.mark.parametrize("seed", range(8))
def test_segmentation_metrics_match_brute_force(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 40))
    g = rng.integers(0, rng.integers(1, 6), n) * 300 + 1  # ids above 255 too
    p = rng.integers(0, rng.integers(1, 7), n) * 97
    assert metrics.rand_index(g, p) == pytest.approx(brute_rand_index(list(g), list(p)), abs=1e-12)
    assert metrics.variation_of_information(g, p) == pytest.approx(brute_voi(list(g), list(p)), abs=1e-12)
    assert metrics.segmentation_covering(g, p) == pytest.approx(brute_covering(list(g), list(p)), abs=1e-12)


def test_identical_labelings_are_perfect():
    g = np.array([3, 3, 3, 7, 7, 9, 9, 9, 9])
    p = g * 1000 + 5  # a relabelling
    s = metrics.segmentation_metrics(g, p)
    assert s["ri"] == 1.0 and s["voi_bits"] == 0.0 and s["sc"] == 1.0


def test_split_closed_form_on_labels():
    g = np.array([1] * 6 + [2] * 4)
    p = np.array([10] * 3 + [11] * 3 + [2] * 4)
    voi, h_gp, h_pg = metrics.variation_of_information(g, p)
    assert h_gp == 0.0
    assert h_pg == pytest.approx(0.6, abs=1e-12)  # 1 bit x 6/10 of the points
    assert voi == pytest.approx(0.6, abs=1e-12)
    # covering: GT plane 1 best IoU 0.5 (weight 6), plane 2 IoU 1 (weight 4); pred halves IoU 0.5
    sc, cg, cp = metrics.segmentation_covering(g, p)
    assert cg == pytest.approx((6 * 0.5 + 4) / 10) and cp == pytest.approx((3 * 0.5 + 3 * 0.5 + 4) / 10)


def test_labels_above_255_stay_distinct():
    g = np.array([256] * 5 + [512] * 5)
    assert metrics.segmentation_metrics(g, g)["voi_bits"] == 0.0
    # a uint8 wrap would merge 1 and 257 and give VOI = 1 bit here
    p = np.array([1] * 5 + [257] * 5)
    s = metrics.segmentation_metrics(g, p)
    assert s["voi_bits"] == 0.0 and s["sc"] == 1.0 and s["ri"] == 1.0
    merged = metrics.segmentation_metrics(g, np.full(10, 1))
    assert merged["voi_bits"] == pytest.approx(1.0)


def test_voxel_downsample_keeps_point_nearest_centre_and_is_deterministic():
    pts = np.array([[0.001, 0.001, 0.001], [0.011, 0.009, 0.010], [0.019, 0.0, 0.0], [0.05, 0.05, 0.05]])
    lab = np.array([1, 2, 3, 4])
    out_p, out_l = metrics.voxel_downsample(pts, lab, 0.02)
    assert sorted(out_l.tolist()) == [2, 4]
    rng = np.random.default_rng(1)
    many = rng.random((5000, 3))
    a = metrics.voxel_downsample(many, np.arange(5000), 0.1)
    halves = [metrics.voxel_downsample(many[:2500], np.arange(2500), 0.1),
              metrics.voxel_downsample(many[2500:], np.arange(2500, 5000), 0.1)]
    b = metrics.voxel_downsample(np.concatenate([h[0] for h in halves]),
                                 np.concatenate([h[1] for h in halves]), 0.1)
    assert np.array_equal(np.sort(a[1]), np.sort(b[1]))  # chunked == at once
    assert len(a[1]) == len(np.unique(np.floor(many / 0.1), axis=0))


def test_plane_on_voxel_boundary_is_one_layer():
    v, f, lab = quad((2.0, 0.0, 0.0), (0, 1.0, 0), (0, 0, 1.0), 1)  # wall at x = 2.0 exactly
    pts, _ = metrics.sample_surface(v, f, lab, 40_000, 0.02, seed=0)
    assert len(np.unique(np.floor(np.round(pts[:, 0], 6) / 0.02))) == 1
    assert 2400 <= len(pts) <= 2500  # 50 x 50 voxels, nearly all filled


# ----------------------------------------------------------------------------- whole evaluation on meshes


def test_perfect_prediction_scene_against_itself(tmp_path):
    scene = write_gt_scene(tmp_path / "scene", *room())
    r = evaluate_dirs(scene, scene)
    g, s, p = r["geometry"], r["segmentation"], r["per_plane"]
    assert not r["empty_prediction"]
    assert g["fscore"] == 1.0 and g["precision"] == 1.0 and g["recall"] == 1.0 and g["acc_m"] == 0.0
    assert s["sc"] == 1.0 and s["voi_bits"] == 0.0 and s["ri"] == 1.0
    assert p["n_planes"] == 6 and p["fidelity_m"] == 0.0 and p["accuracy_m"] == 0.0
    assert [q["gt_id"] for q in p["planes"]] == [q["pred_id"] for q in p["planes"]]


def test_perfect_prediction_from_planes_mesh_with_other_ids(tmp_path):
    verts, faces, labels = room()
    scene = write_gt_scene(tmp_path / "scene", verts, faces, labels)
    pred = write_prediction(tmp_path / "pred", verts, faces, labels * 1000)  # same planes, other ids
    r = evaluate_dirs(pred, scene)
    assert r["geometry"]["fscore"] == 1.0
    assert r["segmentation"]["sc"] == 1.0 and r["segmentation"]["voi_bits"] == 0.0
    assert r["segmentation"]["ri"] == 1.0


def test_retriangulated_prediction_is_nearly_perfect(tmp_path):
    scene = write_gt_scene(tmp_path / "scene", *room())
    pred = write_prediction(tmp_path / "pred", *room(maker=subdivided_quad))
    r = evaluate_dirs(pred, scene)
    # other samples of the same surface: all within 5 cm; labels differ only along the room's edges
    assert r["geometry"]["fscore"] == 1.0
    assert r["geometry"]["acc_m"] < 0.01
    assert r["segmentation"]["sc"] > 0.97
    assert r["per_plane"]["fidelity_m"] < 0.01


def test_split_plane_voi_closed_form(tmp_path):
    scene = write_gt_scene(tmp_path / "scene", *floor_and_table())
    pred = write_prediction(tmp_path / "pred", *floor_and_table(floor_ids=(10, 11)))
    gt = loading.load_ground_truth(scene)
    gt_pts, gt_lab = metrics.sample_surface(gt.vertices, gt.faces, gt.face_labels)
    r = evaluate_dirs(pred, scene)
    s = r["segmentation"]
    n, n_floor = len(gt_lab), int(np.sum(gt_lab == 1))
    share = n_floor / n  # the floor's share of the GT points (0.8 by area)
    assert share == pytest.approx(0.8, abs=0.01)
    assert s["h_gt_given_pred_bits"] == 0.0
    # closed form: H(P|G) = share * H2(q), q = fraction of the floor's points on one side of x = 0
    q = np.sum((gt_lab == 1) & (gt_pts[:, 0] < 0)) / n_floor
    closed = share * -(q * math.log2(q) + (1 - q) * math.log2(1 - q))
    assert s["h_pred_given_gt_bits"] == pytest.approx(closed, abs=1e-3)
    assert s["voi_bits"] == pytest.approx(share * 1.0, abs=5e-3)  # equal halves: 1 bit x share
    assert r["geometry"]["fscore"] == 1.0


def test_prediction_shifted_10cm_along_normal(tmp_path):
    scene = write_gt_scene(tmp_path / "scene", *floor_and_table())
    pred = write_prediction(tmp_path / "pred", *floor_and_table(z_shift=0.10))
    r = evaluate_dirs(pred, scene)
    g, p = r["geometry"], r["per_plane"]
    assert g["precision"] == 0.0 and g["recall"] == 0.0 and g["fscore"] == 0.0
    assert g["acc_m"] >= 0.10 - 1e-6 and g["acc_m"] == pytest.approx(0.10, abs=0.005)
    assert g["comp_m"] >= 0.10 - 1e-6
    assert p["fidelity_m"] == pytest.approx(0.10, abs=0.005)
    assert [q["pred_id"] for q in p["planes"]] == [1, 2]  # each matched to its own shifted plane


@pytest.mark.parametrize("kind", ["no_file", "no_faces"])
def test_empty_prediction_gives_clear_result(tmp_path, kind):
    scene = write_gt_scene(tmp_path / "scene", *room())
    pred = tmp_path / "pred"
    pred.mkdir()
    if kind == "no_faces":
        write_prediction(pred, np.zeros((0, 3)), np.zeros((0, 3), dtype=int), np.zeros(0))
    r = evaluate_dirs(pred, scene)
    assert r["empty_prediction"] is True
    g, s, p = r["geometry"], r["segmentation"], r["per_plane"]
    assert g["fscore"] == 0.0 and g["precision"] == 0.0 and g["recall"] == 0.0
    assert g["acc_m"] is None and g["comp_m"] is None
    assert s["sc"] == 0.0 and s["ri"] is None and s["voi_bits"] is None
    assert p["fidelity_m"] is None
    json.dumps(r, allow_nan=False)


def test_mesh_ids_above_255_survive_reading(tmp_path):
    verts, faces, labels = floor_and_table(floor_ids=(256,), table_id=512)
    scene = write_gt_scene(tmp_path / "scene", verts, faces, labels)
    pred = write_prediction(tmp_path / "pred", verts, faces, labels)
    assert set(loading.load_prediction(pred).face_labels.tolist()) == {256, 512}
    assert set(loading.load_ground_truth(scene).face_labels.tolist()) == {256, 512}
    r = evaluate_dirs(pred, scene)
    assert r["counts"]["pred_planes"] == 2 and r["segmentation"]["voi_bits"] == 0.0


# ----------------------------------------------------------------------------- reading


@pytest.mark.parametrize("fmt", ["ascii", "binary_big_endian", "binary_little_endian"])
def test_ply_formats_round_trip(tmp_path, fmt):
    verts, faces, labels = floor_and_table(floor_ids=(70000,), table_id=3)
    path = write_ply(tmp_path / "m.ply", verts, faces, face_ids=labels.astype(np.uint32), fmt=fmt)
    mesh = loading.read_labelled_mesh(path)
    assert np.allclose(mesh.vertices, verts) and np.array_equal(mesh.faces, faces)
    assert mesh.face_labels.tolist() == labels.tolist()


def test_quads_are_fan_triangulated(tmp_path):
    verts = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], dtype=float)
    path = write_ply(tmp_path / "q.ply", verts, np.array([[0, 1, 2, 3]]), face_ids=np.array([4], np.uint32))
    mesh = loading.read_labelled_mesh(path)
    assert mesh.faces.tolist() == [[0, 1, 2], [0, 2, 3]] and mesh.face_labels.tolist() == [4, 4]


def test_vertex_ids_that_disagree_make_a_face_non_planar(tmp_path):
    verts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], dtype=float)
    path = write_ply(tmp_path / "g.ply", verts, np.array([[0, 1, 2], [1, 3, 2]]),
                     vertex_ids=np.array([5, 5, 5, 6], np.uint32))
    assert loading.read_labelled_mesh(path).face_labels.tolist() == [5, 0]


def test_bad_inputs_raise_input_error_naming_the_file(tmp_path):
    verts, faces, labels = room()
    no_ids = write_ply(tmp_path / "noids.ply", verts, faces)
    with pytest.raises(InputError, match="plane_id") as info:
        loading.read_labelled_mesh(no_ids)
    assert info.value.path == no_ids
    garbage = tmp_path / "garbage.ply"
    garbage.write_bytes(b"hello")
    with pytest.raises(InputError, match="garbage.ply"):
        loading.read_labelled_mesh(garbage)
    good = write_ply(tmp_path / "t.ply", verts, faces, face_ids=labels.astype(np.uint32))
    truncated = tmp_path / "truncated.ply"
    truncated.write_bytes(good.read_bytes()[:-10])
    with pytest.raises(InputError, match="truncated"):
        loading.read_labelled_mesh(truncated)
    with pytest.raises(InputError, match="missing.ply"):
        loading.read_labelled_mesh(tmp_path / "missing.ply")
    with pytest.raises(InputError, match="does not exist"):
        loading.load_ground_truth(tmp_path / "nowhere")
    with pytest.raises(InputError, match="does not exist"):
        loading.load_prediction(tmp_path / "nowhere")
    flat = write_gt_scene(tmp_path / "flat", verts, faces, np.zeros(len(faces), dtype=int))
    with pytest.raises(InputError, match="no planar faces"):
        loading.load_ground_truth(flat)


# ----------------------------------------------------------------------------- command line


def test_cli_json_and_out_file(tmp_path, capsys):
    scene = write_gt_scene(tmp_path / "scene", *floor_and_table())
    pred = write_prediction(tmp_path / "pred", *floor_and_table(floor_ids=(10, 11)))
    out = tmp_path / "res" / "eval.json"
    assert command.run(eval_args(pred, scene, "--json", "--out", str(out))) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed == json.loads(out.read_text())
    assert printed["geometry"]["fscore"] == 1.0 and printed["empty_prediction"] is False
    assert printed["pred_path"].endswith("planes_mesh.ply")
    assert not [p for p in out.parent.iterdir() if p.name != "eval.json"]  # no temp file left


def test_cli_table_and_errors(tmp_path, capsys):
    from planarrecon_blender.core.cli import main

    scene = write_gt_scene(tmp_path / "scene", *room())
    assert main(["eval", str(scene), str(scene)]) == 0
    table = capsys.readouterr().out
    assert "F-score" in table and "VOI" in table and "1.0000" in table
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["eval", str(empty), str(scene)]) == 0
    assert "EMPTY PREDICTION" in capsys.readouterr().out
    assert main(["eval", str(scene), str(tmp_path / "nowhere")]) == 2
    assert "does not exist" in capsys.readouterr().err
