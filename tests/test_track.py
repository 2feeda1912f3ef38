"""Tracking and fusion of fragment planes into the global plane map."""

from __future__ import annotations

import numpy as np
import pytest

from planarrecon_blender.core.config import DetectConfig, TrackConfig
from planarrecon_blender.core.detect.planes import FragmentPlane, detect_fragment_planes
from planarrecon_blender.core.track.plane_map import MapUpdate, PlaneMap
from tests.test_detect import VOXEL, Face, angle_deg, room_cloud, sample_face


# ----------------------------------------------------------------------------- helpers
def fit(points: np.ndarray, ref_normal: np.ndarray) -> tuple[np.ndarray, float]:
    c = points.mean(0)
    n = np.linalg.eigh((points - c).T @ (points - c))[1][:, 0]
    n = n if n @ ref_normal >= 0 else -n
    return n, float(-n @ c)


def fragment_from_points(points: np.ndarray, ref_normal: np.ndarray) -> FragmentPlane:
    """A fragment plane as detection would return it: least-squares plane of noisy points."""
    n, d = fit(points.astype(np.float64), ref_normal)
    return FragmentPlane(normal=n, offset=d, points=points.astype(np.float32), support=len(points))


def sector_mask(points: np.ndarray, centre_xy, heading_deg: float, half_width_deg: float) -> np.ndarray:
    ang = np.degrees(np.arctan2(points[:, 1] - centre_xy[1], points[:, 0] - centre_xy[0]))
    diff = (ang - heading_deg + 180.0) % 360.0 - 180.0
    return np.abs(diff) <= half_width_deg


def room_fragments(cloud, headings, half_width_deg=60.0, min_points=40, bias=None):
    """Per heading: the fragment planes of the room faces that fall in that viewing sector.
    ``bias`` = (fragment number, face gid, metres): shift that face's points along its normal there."""
    centre = (2.0, 1.5)
    frags = []
    for k, h in enumerate(headings):
        m = sector_mask(cloud.points, centre, h, half_width_deg)
        planes = []
        for f in cloud.faces:
            sel = m & (cloud.gt == f.gid)
            if sel.sum() < min_points:
                continue
            pts = cloud.points[sel].astype(np.float64)
            if bias is not None and bias[0] == k and bias[1] == f.gid:
                pts = pts + bias[2] * f.normal
            planes.append((f.gid, fragment_from_points(pts, f.normal)))
        frags.append(planes)
    return frags


def face_of_plane(plane, faces) -> int:
    """GT face whose rectangle holds most of the plane's support points (within 3 cm)."""
    best, best_n = -1, 0
    for f in faces:
        q = plane.points.astype(np.float64) - f.origin
        a, b, h = q @ f.u, q @ f.v, q @ f.normal
        inside = (np.abs(h) < 0.03) & (a > -0.05) & (a < f.size_u + 0.05) & (b > -0.05) & (b < f.size_v + 0.05)
        if inside.sum() > best_n:
            best, best_n = f.gid, int(inside.sum())
    return best


@pytest.fixture(scope="module")
def cloud():
    return room_cloud(seed=11, clutter=False)


# ----------------------------------------------------------------------------- tests
def test_room_in_overlapping_fragments_gives_one_stable_plane_per_face(cloud):
    headings = np.arange(0, 360, 45.0)
    frags = room_fragments(cloud, headings)
    pm = PlaneMap(VOXEL, TrackConfig())
    id_face: dict[int, int] = {}          # every id ever used -> the one face it stands for
    floor_errors = []
    first_floor_id = None
    for k, planes in enumerate(frags):
        upd = pm.integrate([p for _, p in planes], k)
        assert isinstance(upd, MapUpdate)
        for j, (gid, _) in enumerate(planes):
            mid = upd.matches[j]
            assert id_face.setdefault(mid, gid) == gid, f"id {mid} stands for faces {id_face[mid]} and {gid}"
            if gid == 0:
                first_floor_id = first_floor_id or mid
                assert mid == first_floor_id     # seen by every fragment: one id throughout
                floor_errors.append(abs(pm.plane(mid).offset - cloud.faces[0].offset))
        for rid in upd.removed:                  # pieces of a face seen apart merge once they touch
            assert rid in id_face
            assert any(id_face.get(m) == id_face[rid] for m in upd.updated + upd.added)
        assert set(upd.added).isdisjoint(upd.updated) and set(upd.removed).isdisjoint(upd.updated)
    final = pm.planes()
    assert len(final) == len(cloud.faces)
    assert sorted(id_face[p.id] for p in final) == [f.gid for f in cloud.faces]
    for p in final:
        gid = face_of_plane(p, cloud.faces)
        assert id_face[p.id] == gid
        f = cloud.faces[gid]
        assert angle_deg(p.normal, f.normal) < 1.0
        assert abs(p.offset - f.offset) < 0.01
        assert p.points.dtype == np.float32 and len(p.points) == int(p.support)
        assert np.abs(p.points @ p.normal + p.offset).max() < 1e-4     # projected onto the plane
        assert p.fragments_seen == sorted(p.fragments_seen) and len(p.fragments_seen) >= 1
    # the two coplanar table tops stay two planes
    tops = [p.id for p in final if id_face[p.id] > 5 and p.normal[2] > 0.9]
    assert len(tops) == 2
    # every voxel belongs to one plane
    keys = np.concatenate([pm.support_voxels(p.id) for p in final])
    assert len(np.unique(keys, axis=0)) == len(keys)
    # the floor's parameters converge: fused over 8 views, it is at least as good as the first view
    assert floor_errors[-1] <= floor_errors[0] + 1e-4 and floor_errors[-1] < 0.003
    by_face = {id_face[p.id]: p for p in final}
    assert by_face[0].label == "floor" and by_face[1].label == "ceiling"
    assert {by_face[g].label for g in (2, 3, 4, 5)} == {"wall"}
    assert pm.plane(by_face[0].id).fragments_seen == list(range(len(frags)))


def test_plane_seen_at_a_wrong_offset_is_fused_not_duplicated(cloud):
    headings = [0.0, 40.0, 80.0, 120.0]
    wall = 5  # x = W wall, seen from heading 0
    frags = room_fragments(cloud, headings, bias=(1, wall, 0.03))
    pm = PlaneMap(VOXEL, TrackConfig())
    ids = []
    for k, planes in enumerate(frags):
        upd = pm.integrate([p for _, p in planes], k)
        j = [g for g, _ in planes].index(wall) if wall in [g for g, _ in planes] else None
        if j is not None:
            ids.append(upd.matches[j])
    assert len(ids) >= 3 and len(set(ids)) == 1
    walls = [p for p in pm.planes() if face_of_plane(p, cloud.faces) == wall]
    assert len(walls) == 1
    f = cloud.faces[wall]
    off = walls[0].offset - f.offset
    # fused: between the true plane and the biased one, much closer to the truth (3 unbiased views)
    assert abs(off) < 0.015


def test_map_planes_that_grow_into_each_other_merge():
    rng = np.random.default_rng(4)
    wall = Face(0, np.zeros(3), np.array([1.0, 0, 0]), np.array([0, 0, 1.0]), 3.0, 2.0, np.array([0, -1.0, 0]))
    pts, _ = sample_face(wall, rng)
    x = pts[:, 0]
    pm = PlaneMap(VOXEL, TrackConfig())
    left = pm.integrate([fragment_from_points(pts[x < 1.0], wall.normal)], 0)
    right = pm.integrate([fragment_from_points(pts[x > 2.0], wall.normal)], 1)
    assert len(left.added) == 1 and len(right.added) == 1 and len(pm) == 2   # not touching yet: two planes
    a, b = left.added[0], right.added[0]
    middle = pm.integrate([fragment_from_points(pts[(x > 0.9) & (x < 2.1)], wall.normal)], 2)
    assert len(pm) == 1
    survivor = pm.planes()[0]
    assert {survivor.id} | set(middle.removed) == {a, b} and len(middle.removed) == 1
    assert survivor.id in middle.updated and not middle.added
    assert angle_deg(survivor.normal, wall.normal) < 0.5 and abs(survivor.offset - wall.offset) < 0.005
    assert survivor.fragments_seen == [0, 1, 2]
    assert len(survivor.points) == len(np.unique(np.floor(pts / VOXEL), axis=0))


def test_parallel_or_opposite_planes_are_not_matched():
    rng = np.random.default_rng(2)
    top = Face(0, np.array([0, 0, 0.75]), np.eye(3)[0], np.eye(3)[1], 1.0, 0.6, np.eye(3)[2])
    p, _ = sample_face(top, rng)
    pm = PlaneMap(VOXEL, TrackConfig())
    pm.integrate([fragment_from_points(p, top.normal)], 0)
    # the underside of a 4 cm slab: opposite normal, overlapping voxels
    under = p - np.array([0, 0, 0.04])
    upd = pm.integrate([fragment_from_points(under, -top.normal)], 1)
    assert len(upd.added) == 1 and len(pm) == 2
    # a shelf 15 cm above: same normal, no voxel overlap
    upd = pm.integrate([fragment_from_points(p + np.array([0, 0, 0.15]), top.normal)], 2)
    assert len(upd.added) == 1 and len(pm) == 3 and not upd.removed


def test_candidates_come_from_the_fragment_region_only():
    """The work of a fragment must not grow with the map: only planes near its voxels are candidates."""
    rng = np.random.default_rng(7)
    wall = Face(0, np.zeros(3), np.array([1.0, 0, 0]), np.array([0, 0, 1.0]), 1.0, 1.0, np.array([0, -1.0, 0]))
    base, _ = sample_face(wall, rng)

    def run(n_far: int) -> MapUpdate:
        pm = PlaneMap(VOXEL, TrackConfig())
        for k in range(n_far):       # far-away planes, 5 m apart
            off = np.array([10.0 + 5.0 * (k % 10), 5.0 * (k // 10), 0.0])
            pm.integrate([fragment_from_points(base + off, wall.normal)], k)
        pm.integrate([fragment_from_points(base[base[:, 0] < 0.6], wall.normal)], n_far)
        assert len(pm) == n_far + 1
        return pm.integrate([fragment_from_points(base[base[:, 0] > 0.4], wall.normal)], n_far + 1)

    small, large = run(0), run(60)
    assert len(small.candidates) == len(large.candidates) == 1
    assert len(large.updated) == 1 and not large.added and not large.removed


def test_planes_are_read_only_snapshots_and_empty_fragments_change_nothing(cloud):
    pm = PlaneMap(VOXEL, TrackConfig())
    upd = pm.integrate([], 0)
    assert upd.added == [] and upd.updated == [] and upd.removed == [] and pm.planes() == []
    frag = room_fragments(cloud, [0.0])[0]
    pm.integrate([p for _, p in frag], 1)
    before = pm.planes()
    with pytest.raises(ValueError):  # shared read-only arrays: a snapshot cannot change the map
        before[0].points[:] = 0.0
    with pytest.raises(ValueError):
        before[0].normal[:] = 0.0
    before[0].fragments_seen.append(99)
    assert pm.planes()[0].points is before[0].points  # no copy of the support per snapshot
    after = pm.plane(before[0].id)
    assert np.abs(after.points).max() > 0 and np.linalg.norm(after.normal) > 0.99
    assert 99 not in after.fragments_seen
    with pytest.raises(KeyError):
        pm.plane(12345)


def test_detection_and_tracking_end_to_end():
    """Detected (not synthesised) fragment planes of overlapping views make one map plane per face."""
    cloud = room_cloud(seed=21, size=(3.5, 3.0, 2.4), clutter=True, tables=False)
    cfg = DetectConfig()
    pm = PlaneMap(VOXEL, TrackConfig())
    for k, h in enumerate([0.0, 90.0, 180.0, 270.0]):
        m = sector_mask(cloud.points, (1.75, 1.5), h, 70.0)
        planes = detect_fragment_planes(cloud.points[m], cloud.normals[m], cloud.weights[m], VOXEL, cfg)
        pm.integrate(planes, k)
    final = pm.planes()
    gids = [face_of_plane(p, cloud.faces) for p in final]
    assert sorted(gids) == [f.gid for f in cloud.faces]
    for p, g in zip(final, gids):
        f = cloud.faces[g]
        assert angle_deg(p.normal, f.normal) < 2.0 and abs(p.offset - f.offset) < 0.02


def test_voxel_hash_round_trip_with_negative_coordinates(monkeypatch):
    from planarrecon_blender.core.track import voxel_grid
    from planarrecon_blender.core.track.voxel_grid import NEIGHBOURHOOD_27, BlockVoxelGrid, pack, unpack
    rng = np.random.default_rng(0)
    coords = np.unique(rng.integers(-70, 70, size=(3000, 3)), axis=0)
    ids = rng.integers(1, 50, size=len(coords)).astype(np.int32)
    grid = BlockVoxelGrid()
    grid.assign(coords, ids)
    assert np.array_equal(grid.lookup(coords), ids)
    assert np.array_equal(unpack(pack(coords)), coords)
    table = {tuple(c): int(i) for c, i in zip(coords.tolist(), ids)}
    probe = rng.integers(-72, 72, size=(200, 3))
    around = grid.owners_around(probe)
    expect = np.array([[table.get(tuple((p + o).tolist()), 0) for o in NEIGHBOURHOOD_27] for p in probe])
    assert np.array_equal(around, expect)
    # the same through the block lookup that serves voxels spread too wide for a dense box
    monkeypatch.setattr(voxel_grid, "_DENSE_MAX_VOXELS", 0)
    assert np.array_equal(grid.owners_around(probe), expect)
    monkeypatch.undo()
    grid.assign(coords[:100], 0)
    assert (grid.lookup(coords[:100]) == 0).all() and np.array_equal(grid.lookup(coords[100:]), ids[100:])


def test_matches_index_the_input_list():
    rng = np.random.default_rng(3)
    f = Face(0, np.zeros(3), np.eye(3)[0], np.eye(3)[1], 1.0, 1.0, np.eye(3)[2])
    p, _ = sample_face(f, rng)
    empty = FragmentPlane(normal=np.array([0, 0, 1.0]), offset=0.0, points=np.zeros((0, 3), np.float32), support=0)
    pm = PlaneMap(VOXEL, TrackConfig())
    upd = pm.integrate([empty, fragment_from_points(p, f.normal)], 0)
    assert list(upd.matches) == [1] and upd.added == [upd.matches[1]]


def _horizontal_patch(x0: float, x1: float, y0: float, y1: float, z: float, rng) -> np.ndarray:
    """Points (2 cm grid, 3 mm noise) on an up-facing rectangle at height z, metres."""
    xs, ys = np.meshgrid(np.arange(x0, x1, 0.02), np.arange(y0, y1, 0.02))
    pts = np.stack([xs.ravel(), ys.ravel(), np.full(xs.size, z)], 1)
    return pts + rng.normal(0, 0.003, pts.shape)


def test_coplanar_pieces_merge_across_a_hidden_gap_but_not_across_a_seen_through_one():
    rng = np.random.default_rng(7)
    up = np.array([0.0, 0.0, 1.0])
    # a floor cut in two by a box standing on it: the box top lies in front of the gap -> one floor
    pm = PlaneMap(VOXEL, TrackConfig())
    pm.integrate([fragment_from_points(_horizontal_patch(0.0, 1.0, 0.0, 1.0, 0.0, rng), up),
                  fragment_from_points(_horizontal_patch(0.9, 1.7, 0.0, 1.0, 0.5, rng), up)], 0)
    pm.integrate([fragment_from_points(_horizontal_patch(1.6, 2.6, 0.0, 1.0, 0.0, rng), up)], 1)
    heights = sorted(round(-p.offset / p.normal[2], 2) for p in pm.planes())
    assert heights == [0.0, 0.5]
    # two table tops at one height with the floor seen between them -> they stay two planes
    pm = PlaneMap(VOXEL, TrackConfig())
    pm.integrate([fragment_from_points(_horizontal_patch(0.0, 2.6, 0.0, 1.0, 0.0, rng), up),
                  fragment_from_points(_horizontal_patch(0.0, 1.0, 0.0, 1.0, 0.75, rng), up)], 0)
    pm.integrate([fragment_from_points(_horizontal_patch(1.6, 2.6, 0.0, 1.0, 0.75, rng), up)], 1)
    heights = sorted(round(-p.offset / p.normal[2], 2) for p in pm.planes())
    assert heights == [0.0, 0.75, 0.75]
    # the same gap in a wall, never observed (nothing in front, nothing behind): the pieces stay apart
    # (floors and ceilings merge across such gaps: see the next tests)
    facing = np.array([0.0, -1.0, 0.0])
    pm = PlaneMap(VOXEL, TrackConfig())
    pm.integrate([fragment_from_points(_wall_patch(0.0, 1.0, 0.0, 2.0, 0.0, rng), facing)], 0)
    pm.integrate([fragment_from_points(_wall_patch(1.6, 2.6, 0.0, 2.0, 0.0, rng), facing)], 1)
    assert len(pm) == 2 and all(p.label == "wall" for p in pm.planes())


def _wall_patch(x0: float, x1: float, z0: float, z1: float, y: float, rng) -> np.ndarray:
    """Points (2 cm grid, 3 mm noise) on a wall y = const facing -y, x and z ranges in metres."""
    xs, zs = np.meshgrid(np.arange(x0, x1, 0.02), np.arange(z0, z1, 0.02))
    pts = np.stack([xs.ravel(), np.full(xs.size, y), zs.ravel()], 1)
    return pts + rng.normal(0, 0.003, pts.shape)


def test_pieces_of_a_room_surface_merge_across_a_short_gap_whatever_it_shows():
    rng = np.random.default_rng(11)
    up = np.array([0.0, 0.0, 1.0])
    # a floor with a 0.3 m strip no camera saw: one floor
    pm = PlaneMap(VOXEL, TrackConfig())
    pm.integrate([fragment_from_points(_horizontal_patch(0.0, 1.5, 0.0, 1.5, 0.0, rng), up)], 0)
    pm.integrate([fragment_from_points(_horizontal_patch(1.8, 3.0, 0.0, 1.5, 0.0, rng), up)], 1)
    assert [p.label for p in pm.planes()] == ["floor"]
    # the same with the rule (and the longer one of floors and ceilings) off: two floors
    pm = PlaneMap(VOXEL, TrackConfig(gap_room_max_m=0.0, gap_level_max_m=0.0))
    pm.integrate([fragment_from_points(_horizontal_patch(0.0, 1.5, 0.0, 1.5, 0.0, rng), up)], 0)
    pm.integrate([fragment_from_points(_horizontal_patch(1.8, 3.0, 0.0, 1.5, 0.0, rng), up)], 1)
    assert len(pm) == 2
    # two table tops 0.3 m apart above the floor are not a room surface: they stay two planes
    pm = PlaneMap(VOXEL, TrackConfig())
    pm.integrate([fragment_from_points(_horizontal_patch(-1.0, 4.0, -1.0, 0.0, 0.0, rng), up),
                  fragment_from_points(_horizontal_patch(0.0, 1.0, 0.0, 1.0, 0.75, rng), up)], 0)
    pm.integrate([fragment_from_points(_horizontal_patch(1.3, 2.3, 0.0, 1.0, 0.75, rng), up)], 1)
    assert sorted(p.label for p in pm.planes()) == ["floor", "horizontal", "horizontal"]
    # a wall beside a door recessed 12 cm behind it: the piece left of the door and the piece right of
    # it with the lintel above the door, 0.3 m apart (a strip beside the door no camera saw): one wall
    facing = np.array([0.0, -1.0, 0.0])
    door = _wall_patch(1.45, 2.6, 0.0, 2.15, 0.12, rng)
    right = np.vstack([_wall_patch(1.6, 2.6, 2.2, 2.5, 0.0, rng), _wall_patch(2.6, 4.0, 0.0, 2.5, 0.0, rng)])
    for gap_room_max_m, n_walls in ((0.5, 1), (0.0, 2)):
        pm = PlaneMap(VOXEL, TrackConfig(gap_room_max_m=gap_room_max_m))
        pm.integrate([fragment_from_points(_wall_patch(0.0, 1.3, 0.0, 2.5, 0.0, rng), facing),
                      fragment_from_points(door, facing)], 0)
        pm.integrate([fragment_from_points(right, facing)], 1)
        walls = [p for p in pm.planes() if abs(p.offset) < 0.05]
        assert len(walls) == n_walls and all(p.label == "wall" for p in walls) and len(pm) == n_walls + 1
    # wall pieces either side of the door with no lintel, 1.1 m apart: they stay apart
    pm = PlaneMap(VOXEL, TrackConfig())
    pm.integrate([fragment_from_points(_wall_patch(0.0, 1.5, 0.0, 2.5, 0.0, rng), facing),
                  fragment_from_points(door, facing)], 0)
    pm.integrate([fragment_from_points(_wall_patch(2.6, 4.0, 0.0, 2.5, 0.0, rng), facing)], 1)
    assert len([p for p in pm.planes() if abs(p.offset) < 0.05]) == 2


def test_pieces_of_the_floor_or_ceiling_merge_across_a_long_gap_not_seen_through():
    rng = np.random.default_rng(12)
    up = np.array([0.0, 0.0, 1.0])
    floor = _horizontal_patch(-0.5, 5.5, -0.5, 3.0, 0.0, rng)
    # two strips of a ceiling 1.2 m apart (what an RGB-only capture gives above far walls): one ceiling
    a, b = _horizontal_patch(0.0, 2.0, 0.0, 2.5, 2.6, rng), _horizontal_patch(3.2, 5.0, 0.0, 2.5, 2.6, rng)
    for gap_level_max_m, n_ceilings in ((3.0, 1), (0.0, 2)):
        pm = PlaneMap(VOXEL, TrackConfig(gap_level_max_m=gap_level_max_m))
        pm.integrate([fragment_from_points(floor, up), fragment_from_points(a, -up)], 0)
        pm.integrate([fragment_from_points(b, -up)], 1)
        assert sorted(p.label for p in pm.planes()) == ["ceiling"] * n_ceilings + ["floor"]
    # ... but not where the cameras saw through the gap (a skylight's well above it)
    well = _horizontal_patch(2.1, 3.1, 0.2, 0.6, 3.2, rng)
    pm = PlaneMap(VOXEL, TrackConfig())
    pm.integrate([fragment_from_points(floor, up), fragment_from_points(a, -up), fragment_from_points(well, -up)], 0)
    pm.integrate([fragment_from_points(b, -up)], 1)
    assert len([p for p in pm.planes() if abs(p.offset - 2.6) < 0.05]) == 2
    # two table tops 1.2 m apart stay two planes: they are not the floor
    tops = [_horizontal_patch(0.0, 1.0, 0.0, 1.0, 0.75, rng), _horizontal_patch(2.2, 3.2, 0.0, 1.0, 0.75, rng)]
    pm = PlaneMap(VOXEL, TrackConfig())
    pm.integrate([fragment_from_points(floor, up), fragment_from_points(tops[0], up)], 0)
    pm.integrate([fragment_from_points(tops[1], up)], 1)
    assert sorted(p.label for p in pm.planes()) == ["floor", "horizontal", "horizontal"]


def _tilted_patch(x0: float, x1: float, y0: float, y1: float, z: float, tilt_deg: float, rng) -> np.ndarray:
    """Points (2 cm grid, 3 mm noise) of a rectangle at height z at its x0 edge, rising along x by tilt_deg."""
    xs, ys = np.meshgrid(np.arange(x0, x1, 0.02), np.arange(y0, y1, 0.02))
    zs = z + (xs - x0) * np.tan(np.radians(tilt_deg))
    pts = np.stack([xs.ravel(), ys.ravel(), zs.ravel()], 1)
    return pts + rng.normal(0, 0.003, pts.shape)


def test_horizontal_planes_nearly_parallel_to_the_floor_are_made_level():
    rng = np.random.default_rng(5)
    up = np.array([0.0, 0.0, 1.0])
    floor = _horizontal_patch(-1.0, 3.0, -1.0, 2.0, 0.0, rng)
    table = _tilted_patch(0.0, 1.2, 0.0, 0.8, 0.75, 1.0, rng)        # 1 degree off level
    ramp = _tilted_patch(1.6, 2.8, 0.0, 0.8, 0.3, 5.0, rng)          # a real slope
    ceiling = _tilted_patch(-1.0, 3.0, -1.0, 2.0, 2.6, -0.8, rng)     # 0.8 degree off, seen from below
    for level_snap_deg in (2.0, 0.0):
        pm = PlaneMap(VOXEL, TrackConfig(level_snap_deg=level_snap_deg))
        pm.integrate([fragment_from_points(floor, up), fragment_from_points(table, up), fragment_from_points(ramp, up),
                      fragment_from_points(ceiling, -up)], 0)
        planes = sorted(pm.planes(), key=lambda p: float(np.mean(p.points[:, 2])))
        assert [p.label for p in planes] == ["floor", "horizontal", "horizontal", "ceiling"]
        floor_n = planes[0].normal
        tilt = [angle_deg(p.normal, floor_n if p.normal @ floor_n > 0 else -floor_n) for p in planes[1:]]
        if level_snap_deg > 0:
            assert tilt[1] < 1e-6 and tilt[2] < 1e-6           # the table and the ceiling: level
            assert abs(tilt[0] - 5.0) < 0.3                      # the ramp keeps its slope
            # the level table's offset: its mean height (0.75 m + half the 1 degree rise over 1.2 m)
            assert abs(-planes[2].offset / planes[2].normal[2] - (0.75 + 0.6 * np.tan(np.radians(1.0)))) < 0.005
            assert angle_deg(floor_n, up) < 1e-6                 # a level floor is made exactly level
        else:
            assert abs(tilt[1] - 1.0) < 0.1 and abs(tilt[2] - 0.8) < 0.1
    # a world whose up axis is 3 degrees off: the floor keeps its tilt and the others are made parallel to it
    c, s_ = np.cos(np.radians(3.0)), np.sin(np.radians(3.0))
    turn = np.array([[1.0, 0.0, 0.0], [0.0, c, -s_], [0.0, s_, c]])
    pm = PlaneMap(VOXEL, TrackConfig())
    pm.integrate([fragment_from_points(floor @ turn.T, turn @ up), fragment_from_points(table @ turn.T, turn @ up),
                  fragment_from_points(ceiling @ turn.T, -(turn @ up))], 0)
    planes = sorted(pm.planes(), key=lambda p: float(np.mean(p.points @ (turn @ up))))
    assert abs(angle_deg(planes[0].normal, up) - 3.0) < 0.1
    assert angle_deg(planes[1].normal, planes[0].normal) < 1e-6 and angle_deg(-planes[2].normal, planes[0].normal) < 1e-6


def test_measured_points_replace_inferred_ones_and_only_inferred_support_can_be_seen_through():
    """A wall whose support was inferred along depthless rays (core.detect.far_walls), 2 cm off; a later
    fragment measures its left half 1 cm nearer (in the same voxels). Those voxels take the measured points (not an average with the
    inferred ones) and no seen-through test can remove them; the inferred right half can go, and a plane
    whose whole support goes is removed."""
    rng = np.random.default_rng(5)
    inferred_pts = _wall_patch(0.0, 2.0, 0.0, 2.0, 3.02, rng)
    measured_pts = _wall_patch(0.0, 1.0, 0.0, 2.0, 3.01, rng)
    n = np.array([0.0, -1.0, 0.0])
    plane_map = PlaneMap(VOXEL, TrackConfig())
    plane_map.integrate([FragmentPlane(n, 3.02, inferred_pts.astype(np.float32), len(inferred_pts),
                                       inferred=np.ones(len(inferred_pts), bool))], 0)
    plane_map.integrate([FragmentPlane(n, 3.01, measured_pts.astype(np.float32), len(measured_pts))], 1)
    (wall,) = plane_map.planes()
    left = wall.points[:, 0] < 1.0 - VOXEL
    assert left.sum() > 100
    # the measured half's voxels hold the measured points only: mean y within 3 mm of 3.01
    before = plane_map._records[wall.id]
    pts_left = before.points[before.points[:, 0] < 1.0 - VOXEL]
    assert abs(float(pts_left[:, 1].mean()) - 3.01) < 0.003
    tested = []

    def everything(pts):
        tested.append(pts)
        return np.ones(len(pts), bool)

    changed, removed = plane_map.drop_seen_through(everything)
    assert changed == [wall.id] and removed == []
    p_tested = np.concatenate(tested)          # only inferred voxels: not the left half's (its noisy rim aside)
    interior = (p_tested[:, 0] > VOXEL) & (p_tested[:, 0] < 1.0 - VOXEL) & (p_tested[:, 2] > VOXEL) \
        & (p_tested[:, 2] < 2.0 - VOXEL)
    assert p_tested[:, 0].max() > 1.5 and not interior.any()
    after = plane_map.plane(wall.id).points
    assert after[:, 0].max() < 1.0 + VOXEL and len(after) >= left.sum()
    # a wall with nothing but inferred support goes entirely
    other = _wall_patch(5.0, 7.0, 0.0, 2.0, 3.0, rng)
    plane_map.integrate([FragmentPlane(n, 3.0, other.astype(np.float32), len(other),
                                       inferred=np.ones(len(other), bool))], 2)
    new_id = max(p.id for p in plane_map.planes())
    changed, removed = plane_map.drop_seen_through(everything)
    assert removed == [new_id] and new_id not in {p.id for p in plane_map.planes()}


def test_a_measured_part_places_a_wall_whose_larger_support_was_inferred():
    """A wall inferred 5 cm behind the true one over 2 m x 2 m (placed by its top edge from afar); a later
    fragment measures 0.5 m x 2 m of it, in other voxels. The refit weighs inferred voxels at
    ``inferred_weight``: the wall goes through the measured points (median distance under 5 mm); with
    equal weights the inferred ones, 4 to 1, pull it off them by twice that. ``measured_fractions``
    tells how much of the wall was measured."""
    rng = np.random.default_rng(7)
    n = np.array([0.0, -1.0, 0.0])
    inferred_pts = _wall_patch(0.5, 2.5, 0.0, 2.0, 3.05, rng)
    measured_pts = _wall_patch(0.0, 0.5, 0.0, 2.0, 3.00, rng)

    def fused(config: TrackConfig) -> tuple[float, float]:
        plane_map = PlaneMap(VOXEL, config)
        plane_map.integrate([FragmentPlane(n, 3.05, inferred_pts.astype(np.float32), len(inferred_pts),
                                           inferred=np.ones(len(inferred_pts), bool))], 0)
        assert list(plane_map.measured_fractions().values()) == [0.0]
        plane_map.integrate([FragmentPlane(n, 3.00, measured_pts.astype(np.float32), len(measured_pts))], 1)
        (wall,) = plane_map.planes()
        off_measured = float(np.median(np.abs(measured_pts @ wall.normal + wall.offset)))
        return off_measured, plane_map.measured_fractions()[wall.id]

    off_weighted, share = fused(TrackConfig())
    off_equal, _ = fused(TrackConfig(inferred_weight=1.0))
    assert off_weighted < 0.005 and off_equal > 0.008, (off_weighted, off_equal)
    assert 0.15 < share < 0.4
