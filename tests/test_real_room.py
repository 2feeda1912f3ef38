"""The real captured room (shared/data/real_room_colmap): 35 photos with a COLMAP model (binary and
text) and an instant-ngp transforms.json made from it. Both imports must come out upright and
agree with each other up to the uniform scale between the two files (about 0.6865) as read, and
in metres once each estimates its scale from the cameras' height above the floor."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest

from planarrecon_blender.core.io.colmap import open_colmap_sequence, read_colmap_model
from planarrecon_blender.core.io.convert import InputWarning, apply_points, umeyama_similarity
from planarrecon_blender.core.io.open import open_sequence
from planarrecon_blender.core.io.transforms_json import open_transforms_sequence
from planarrecon_blender.core.io.upright import angle_between_deg

ROOM = Path(__file__).parents[2] / "shared" / "data" / "real_room_colmap"
pytestmark = pytest.mark.skipif(not (ROOM / "sparse" / "0").is_dir(), reason="real_room_colmap data not present")

Z = np.array([0.0, 0.0, 1.0])


def quiet(fn, *args, **kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", InputWarning)
        return fn(*args, **kwargs)


@pytest.fixture(scope="module")
def colmap_seq():
    """As read: the model's own units (no scale estimate)."""
    return quiet(open_colmap_sequence, ROOM, estimate_scale=False)


@pytest.fixture(scope="module")
def transforms_seq():
    return quiet(open_transforms_sequence, ROOM / "transforms.json", estimate_scale=False)


@pytest.fixture(scope="module")
def points_model():
    _, _, (ids, xyz) = read_colmap_model(ROOM / "sparse" / "0")
    return xyz


def ransac_planes(points: np.ndarray, threshold: float, count: int, seed: int = 0,
                  hypotheses: int = 1500) -> list[tuple[int, np.ndarray]]:
    """The ``count`` largest planes found one after another: (inliers, unit normal), each from
    ``hypotheses`` random point triples scored at once."""
    rng = np.random.default_rng(seed)
    rest = points
    planes = []
    for _ in range(count):
        triples = rest[rng.integers(0, len(rest), size=(hypotheses, 3))]
        normals = np.cross(triples[:, 1] - triples[:, 0], triples[:, 2] - triples[:, 0])
        length = np.linalg.norm(normals, axis=1)
        ok = length > 1e-12
        normals = normals[ok] / length[ok, None]
        offsets = np.einsum("ij,ij->i", normals, triples[ok, 0])
        scores = (np.abs(rest @ normals.T - offsets) < threshold).sum(axis=0)
        k = int(np.argmax(scores))
        inliers = np.abs(rest @ normals[k] - offsets[k]) < threshold
        q = rest[inliers]
        normal = np.linalg.svd(q - q.mean(axis=0))[2][2]
        planes.append((int(inliers.sum()), normal))
        rest = rest[~inliers]
    return planes


def test_colmap_import_binary_and_text(colmap_seq):
    with pytest.warns(InputWarning, match="no metric scale"):
        text = open_colmap_sequence(ROOM / "text", estimate_scale=False)
    seq = colmap_seq
    assert len(seq) == 35 and not seq.has_depth and seq.metric_scale == ""
    assert seq.frame_names == [f"{i:04d}" for i in range(1, 36)]
    assert seq.color_size == (1920, 1080)
    assert np.allclose(seq.K_color, [[903.3096914819945, 0, 959.5738541657016], [0, 904.1146220896455, 544.0907729519863],
                                     [0, 0, 1]])
    assert len(seq.distortions) == 1 and seq.distortions[0].model == "opencv"  # near-zero, still undistorted
    assert np.allclose(text.poses, seq.poses, atol=1e-9) and np.allclose(text.world_from_input, seq.world_from_input)
    assert seq.report["points3D"] == 5740
    frame = seq.frame(0)
    assert frame.color.shape == (1080, 1920, 3) and frame.depth_m is None


def test_transforms_import(transforms_seq):
    seq = transforms_seq
    assert len(seq) == 35 and not seq.has_depth and seq.metric_scale == ""
    assert any("does not record its unit" in w for w in seq.warnings)
    assert seq.report["up_points"] > 1000  # the COLMAP model beside the file, aligned by image names
    # colmap2nerf's z (the mean camera up) leans with the cameras' pitch: about 9 degrees off
    assert seq.up_info["applied"] is True and 7.0 < seq.up_info["angle_to_z_deg"] < 11.0
    kind = quiet(open_sequence, ROOM)  # the folder holds both: transforms.json is read
    assert kind.format == "transforms.json"


def test_imports_are_upright(colmap_seq, transforms_seq, points_model):
    for seq in (colmap_seq, transforms_seq):
        # cameras held level: their x axes horizontal within a few degrees
        roll = np.degrees(np.arcsin(np.abs(seq.poses[:, 2, 0])))
        assert np.median(roll) < 2.5 and roll.max() < 6.0, roll
    # the room's large planes in the engine world (a pool of RANSAC planes, several seeds and
    # thresholds): the wall-like ones vertical, the floor-like ones horizontal. The 9 degree lean of
    # transforms.json's own z would put the walls about 9 degrees off.
    pts = apply_points(colmap_seq.world_from_input, points_model)
    centre = np.median(pts, axis=0)
    dist = np.linalg.norm(pts - centre, axis=1)
    pts = pts[dist < np.percentile(dist, 95)]
    pool = [p for seed in (0, 1) for thr in (0.15, 0.25) for p in ransac_planes(pts, thr, 6, seed=seed)]
    weights = np.array([k for k, _ in pool], dtype=float)
    tilt = np.array([angle_between_deg(n if n[2] >= 0 else -n, Z) for _, n in pool])
    walls, floors = tilt > 75, tilt < 15
    assert walls.sum() >= 8 and floors.sum() >= 1, tilt
    wall_error = np.average(90 - tilt[walls], weights=weights[walls])
    assert wall_error < 3.5, (wall_error, tilt)
    big = weights >= 600  # the best-supported planes (about 1000 points each) are walls
    assert big.sum() >= 2 and np.abs(90 - tilt[big]).max() < 1.5, (tilt, weights)
    # horizontal surfaces get few sparse points here (white ceiling, clutter on the floor): a weak check
    assert tilt[floors].min() < 10.0, tilt
    # the same planes in transforms.json's own world (colmap engine -> transforms engine -> file): there
    # the walls lean (by up to the file's 9 degrees, depending on their direction)
    S = umeyama_similarity(colmap_seq.poses[:, :3, 3], transforms_seq.poses[:, :3, 3])
    c_to_t = S[:3, :3] / np.cbrt(np.linalg.det(S[:3, :3]))
    T = transforms_seq.world_from_input[:3, :3]
    file_from_engine = (T / np.cbrt(np.linalg.det(T))).T
    raw_tilt = np.array([angle_between_deg(file_from_engine @ c_to_t @ n, Z) for _, n in pool])
    assert np.average(np.abs(90 - raw_tilt[walls]), weights=weights[walls]) > wall_error + 1.5


def test_colmap_and_transforms_agree_up_to_scale(colmap_seq, transforms_seq):
    c, t = colmap_seq, transforms_seq
    assert c.frame_names == t.frame_names
    S = umeyama_similarity(c.poses[:, :3, 3], t.poses[:, :3, 3])
    scale = float(np.cbrt(np.linalg.det(S[:3, :3])))
    R = S[:3, :3] / scale
    assert abs(scale - 0.6865) < 0.002, scale
    assert angle_between_deg(R @ Z, Z) < 0.5  # both upright: they differ by a turn about z
    mapped = c.poses[:, :3, 3] @ S[:3, :3].T + S[:3, 3]
    spread = np.sqrt(((t.poses[:, :3, 3] - t.poses[:, :3, 3].mean(axis=0)) ** 2).sum(axis=1).mean())
    assert np.sqrt(((mapped - t.poses[:, :3, 3]) ** 2).sum(axis=1).mean()) < 1e-4 * spread
    rel = np.einsum("ij,njk->nik", R, c.poses[:, :3, :3])
    cos = (np.einsum("nij,nij->n", rel, t.poses[:, :3, :3]) - 1.0) / 2.0
    assert np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))).max() < 0.05
    # the same photo, intrinsics and distortion: the same undistorted frame
    a, b = c.frame(17), t.frame(17)
    assert np.allclose(a.K_color, b.K_color)
    assert np.array_equal(a.color, b.color)


def test_estimated_scale_is_the_same_from_both_files():
    """The two files differ by a uniform scale (0.6865); each estimates its own from the cameras'
    height above the floor of the same sparse points, so both come out in the same metres."""
    with pytest.warns(InputWarning, match="estimated [0-9.]+ m per unit"):
        c = open_colmap_sequence(ROOM)
    t = quiet(open_transforms_sequence, ROOM / "transforms.json")
    assert c.metric_scale == t.metric_scale == "estimated"
    S = umeyama_similarity(c.poses[:, :3, 3], t.poses[:, :3, 3])
    assert float(np.cbrt(np.linalg.det(S[:3, :3]))) == pytest.approx(1.0, abs=0.01)
    for seq in (c, t):
        info = seq.report["scale_estimate"]
        # a room of plausible height (the floor and ceiling from the sparse points' extent)
        assert 1.8 < info["room_height_m"] < 3.5, info
    # and both land in the same room frame (walls along x / y from the photos' lines, the floor below
    # the first camera at the origin): the same poses, to rounding
    assert c.report["room_frame"]["walls_aligned"] and t.report["room_frame"]["walls_aligned"]
    assert np.abs(c.poses - t.poses).max() < 1e-6
    assert np.allclose(c.poses[0][:2, 3], 0.0) and 1.2 < c.poses[0][2, 3] < 1.8


def test_reconstruction_walls_floor_and_furniture_top(tmp_path):
    """RGB only (the mvs backend) at the estimated scale: walls vertical and at right angles to
    each other, one plane per wall, the floor the lowest horizontal plane, about the assumed camera
    height below the cameras, a ceiling above them, and a furniture top between the floor and the
    cameras."""
    from planarrecon_blender.core.config import ReconConfig
    from planarrecon_blender.core.io.export import build_meshes
    from planarrecon_blender.core.pipeline import Reconstructor

    seq = quiet(open_sequence, ROOM / "sparse" / "0")
    reconstructor = Reconstructor(ReconConfig(geometry="mvs"))
    for _ in reconstructor.run(seq):
        pass
    planes = reconstructor.result.planes
    meshes, _ = build_meshes(planes)
    area_of = {m.plane_id: m.area for m in meshes}
    normals = np.array([p.normal for p in planes])
    heights = np.array([p.centroid[2] for p in planes])
    areas = np.array([area_of.get(p.id, 0.0) for p in planes])
    tilt = np.array([angle_between_deg(n if n[2] >= 0 else -n, Z) for n in normals])
    # walls of at least half a square metre: the side wall is seen in few photos, its polygon 0.98-1.00 m2
    walls = np.flatnonzero((tilt > 87) & (areas > 0.5))
    flats = np.flatnonzero(tilt < 3)
    assert len(walls) >= 2 and len(flats) >= 2, (tilt, areas)
    for i in walls:  # the room frame puts the walls along the world axes (within the lines' precision)
        azimuth = np.degrees(np.arctan2(normals[i, 1], normals[i, 0])) % 90
        assert min(azimuth, 90 - azimuth) < 2.0, azimuth
    for i in walls:
        for j in walls:
            angle = angle_between_deg(normals[i], normals[j])
            assert min(angle, abs(angle - 90), abs(angle - 180)) < 3.0, (i, j, angle)
    assert any(abs(angle_between_deg(normals[i], normals[j]) - 90) < 3.0 for i in walls for j in walls)
    floor = flats[np.argmin(heights[flats])]
    assert abs(heights[floor]) < 0.1  # the origin is on the floor
    camera_z = float(np.median(seq.poses[:, 2, 3]))
    assert 1.2 < camera_z - heights[floor] < 1.8  # the 1.5 m prior, give or take the floor's fit
    # every photo is a keyframe (a set of still photos). A furniture top between the floor and the
    # cameras (the bed top, 0.4 m): from RGB-only stereo a piece of 0.1-0.2 m2 whose fit tilts by 5-7
    # deg, so level within 10 deg here. (The desk top, 0.67 m, came out as a 0.15 m2 piece when each
    # photo's stereo partners came from its own fragment; with partners from the whole set it is missing.)
    assert len(reconstructor.result.keyframe_indices) == len(seq) == 35
    tops = np.flatnonzero(tilt < 10)
    above = heights[tops] - heights[floor]
    assert ((above > 0.3) & (above < 1.1)).any(), above
    # the stereo partners come from the whole set: one ceiling over the cameras, and one plane per wall
    # (photos taken turning on one spot gave each fragment a copy of a wall, and no ceiling)
    ceilings = [i for i in flats if heights[i] - camera_z > 0.3 and areas[i] > 2.0]
    assert len(ceilings) >= 1, (heights[flats], areas[flats])
    for i in walls:
        for j in walls:
            if i < j and angle_between_deg(normals[i], normals[j]) < 5.0:
                gap = abs(float(normals[i] @ (np.asarray(planes[i].centroid) - np.asarray(planes[j].centroid))))
                assert gap > 0.3, (i, j, gap)  # two parallel walls: opposite sides, not copies


def test_photo_set_stereo_agrees_with_the_sparse_points():
    """The RGB-only depth of every photo (partners from the whole set) against COLMAP's triangulated
    points, which come from feature matches over all photos: an independent check on real images."""
    from planarrecon_blender.core.io.colmap import read_points3d_binary
    from planarrecon_blender.core.pipeline import _photo_set_views

    seq = quiet(open_sequence, ROOM / "sparse" / "0")
    views = _photo_set_views(seq, list(range(len(seq))), "cpu", 6.0, None, None)
    _, xyz = read_points3d_binary(ROOM / "sparse" / "0" / "points3D.bin")
    W = np.asarray(seq.world_from_input)
    points_w = xyz @ W[:3, :3].T + W[:3, 3]
    rel = []
    for v in views.values():
        T = np.linalg.inv(v.pose_c2w)
        p = points_w @ T[:3, :3].T + T[:3, 3]
        p = p[p[:, 2] > 0.2]
        u = np.floor(v.K[0, 0] * p[:, 0] / p[:, 2] + v.K[0, 2]).astype(int)
        r = np.floor(v.K[1, 1] * p[:, 1] / p[:, 2] + v.K[1, 2]).astype(int)
        h, w = v.depth_m.shape
        inside = (u >= 0) & (u < w) & (r >= 0) & (r < h)
        d = v.depth_m[r[inside], u[inside]]
        z = p[inside, 2]
        rel.append((d[d > 0] - z[d > 0]) / z[d > 0])
    rel = np.abs(np.concatenate(rel))
    # measured: 53431 points with depth, median error 1.7 %, 78 % within 5 % (partners from each
    # photo's own fragment instead: 34496 points, 1.8 %, 79 %); occluded points count as errors here
    assert len(rel) > 40000 and np.median(rel) < 0.025 and np.mean(rel < 0.05) > 0.7, \
        (len(rel), np.median(rel), np.mean(rel < 0.05))
