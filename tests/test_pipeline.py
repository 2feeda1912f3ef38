"""The Reconstructor loop, its edge cases, the outputs and the reconstruct command.

The loop mechanics are tested with a tiny axis-aligned detector and map defined here (so they do
not depend on the real detector's tuning); the end-to-end tests use the real core.detect and
core.track modules and are skipped while those are not available.
"""

import argparse
import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from planarrecon_blender.core.config import ReconConfig
from planarrecon_blender.core.errors import InputError, PlanarReconError
from planarrecon_blender.core.io.export import label_planes, write_outputs
from planarrecon_blender.core.pipeline import FragmentUpdate, Reconstructor, ReconstructionResult
from planarrecon_blender.core.planes import Plane
from tests.scenes import MemorySequence, look_at, orbit_poses, room_scene

HAVE_DETECT = importlib.util.find_spec("planarrecon_blender.core.detect.planes") is not None
HAVE_TRACK = importlib.util.find_spec("planarrecon_blender.core.track.plane_map") is not None
needs_real = pytest.mark.skipif(not (HAVE_DETECT and HAVE_TRACK), reason="core.detect / core.track not available yet")

ROOM = (4.0, 3.0, 2.5)


# ----------------------------------------------------------------------------- a tiny stand-in detector and map

def axis_detector(points, normals, weights, voxel_size_m, config):
    """Group points whose normal is within 15 deg of a world axis direction, by 5 cm offset bins."""
    axes = np.vstack([np.eye(3), -np.eye(3)])
    cos = normals @ axes.T
    best = cos.argmax(axis=1)
    ok = cos.max(axis=1) > np.cos(np.radians(15))
    planes = []
    for a in range(6):
        sel = ok & (best == a)
        if sel.sum() < 30:
            continue
        d = -(points[sel] @ axes[a])
        bins = np.round(d / 0.05).astype(int)
        for b in np.unique(bins):
            m = bins == b
            if m.sum() >= 30:
                planes.append({"normal": axes[a], "offset": float(np.median(d[m])), "points": points[sel][m]})
    return planes


class DictMap:
    """Matches fragment planes to map planes by normal and offset; adds the rest."""

    def __init__(self):
        self._planes: list[Plane] = []
        self.calls: list[int] = []

    def integrate(self, fragment_planes, fragment_index):
        self.calls.append(fragment_index)
        added, updated = [], []
        for fp in fragment_planes:
            match = next((p for p in self._planes if p.normal @ fp["normal"] > 0.99
                          and abs(p.offset - fp["offset"]) < 0.05), None)
            if match is None:
                match = Plane(id=len(self._planes) + 1, normal=np.asarray(fp["normal"], float),
                              offset=fp["offset"], points=np.zeros((0, 3), np.float32))
                self._planes.append(match)
                added.append(match.id)
            else:
                updated.append(match.id)
            match.points = np.vstack([match.points, fp["points"]])
            match.support = float(len(match.points))
            match.fragments_seen = match.fragments_seen + [fragment_index]
        return {"added": added, "updated": updated, "removed": []}

    def planes(self):
        for p, label in zip(self._planes, label_planes(self._planes)):
            p.label = label
        return list(self._planes)


def stand_in(config=None, detector=axis_detector):
    return Reconstructor(config or ReconConfig(geometry="depth"), detector=detector, plane_map=DictMap())


def room_sequence(n=30, w=160, h=120, with_depth=True, poses=None, seed=0):
    return MemorySequence(room_scene(seed=seed, size=ROOM), orbit_poses(n) if poses is None else poses, w, h,
                          with_depth=with_depth)


ROOM_PLANES = {  # inward normals and offsets (n.x + d = 0) of the room's six faces
    "floor": ((0, 0, 1), 0.0), "ceiling": ((0, 0, -1), ROOM[2]),
    "x0": ((1, 0, 0), 0.0), "x1": ((-1, 0, 0), ROOM[0]), "y0": ((0, 1, 0), 0.0), "y1": ((0, -1, 0), ROOM[1]),
}


def find_plane(planes, normal, offset, angle_deg=5.0, offset_m=0.03):
    n = np.asarray(normal, float)
    for p in planes:
        if p.normal @ n > np.cos(np.radians(angle_deg)) and abs(p.offset - offset) < offset_m:
            return p
    return None


# ----------------------------------------------------------------------------- loop mechanics

def test_one_update_per_fragment_with_growing_progress():
    seq = room_sequence(30)
    rec = stand_in()
    updates = list(rec.run(seq))
    res = rec.result
    nk = len(res.keyframe_indices)
    assert nk >= 10  # orbit of 30 frames: more than one fragment
    assert len(updates) == -(-nk // 9)
    assert [u.fragment_index for u in updates] == list(range(len(updates)))
    assert sum((u.keyframe_indices for u in updates), []) == res.keyframe_indices
    assert all(len(u.keyframe_indices) == 9 for u in updates[:-1]) and 1 <= len(updates[-1].keyframe_indices) <= 9
    done = [u.frames_done for u in updates]
    assert done == sorted(done) and all(u.frames_total == 30 for u in updates)
    assert res.complete and not res.cancelled and res.timings["frames_read"] == 30
    for u in updates:
        assert isinstance(u, FragmentUpdate)
        assert set(u.timings_ms) >= {"geometry", "detect", "track", "total"}
        assert u.n_surface_points > 100
    # the snapshot after each fragment holds the map at that time; ids added are in it
    assert len(updates[0].planes) == len(updates[0].added) > 0
    for u in updates:
        assert set(u.added) | set(u.updated) <= {p.id for p in u.planes}
    assert isinstance(res, ReconstructionResult)
    assert res.timings["keyframes"] == nk and res.timings["fragments"] == len(updates)
    assert res.timings["per_keyframe_ms"]["geometry"] > 0


def test_stand_in_map_finds_the_room_faces():
    # checks the geometry the loop hands to detection: the room's faces at the right place
    rec = stand_in()
    list(rec.run(room_sequence(30)))
    planes = rec.result.planes
    for name, (n, d) in ROOM_PLANES.items():
        if name == "ceiling":
            continue  # the orbit cameras look slightly down: the ceiling is barely seen
        assert find_plane(planes, n, d) is not None, name
    labels = {p.label for p in planes}
    assert {"floor", "wall"} <= labels


def test_cancel_keeps_the_planes_built_so_far():
    seq = room_sequence(30)
    rec = stand_in()
    state = {"fragments": 0}
    got = []
    for u in rec.run(seq, cancel=lambda: state["fragments"] >= 1):
        got.append(u)
        state["fragments"] += 1
    res = rec.result
    assert len(got) == 1 and res.cancelled and not res.complete
    assert len(res.planes) == len(got[0].planes) > 0
    assert res.keyframe_indices == got[0].keyframe_indices
    assert res.timings["frames_read"] < 30


def test_cancel_before_the_first_fragment_gives_an_empty_result():
    rec = stand_in()
    assert list(rec.run(room_sequence(30), cancel=lambda: True)) == []
    assert rec.result.cancelled and rec.result.planes == [] and rec.result.keyframe_indices == []


def test_backend_choice_and_errors():
    seq_rgb = room_sequence(5, with_depth=False)
    with pytest.raises(InputError, match="needs depth"):
        list(stand_in(ReconConfig(geometry="depth")).run(seq_rgb))
    with pytest.raises(PlanarReconError, match="not available yet"):
        list(stand_in(ReconConfig(geometry="neural")).run(room_sequence(5)))
    with pytest.raises(PlanarReconError, match="unknown geometry"):
        list(stand_in(ReconConfig(geometry="lidar")).run(room_sequence(5)))
    rec = stand_in(ReconConfig(geometry="auto"))
    list(rec.run(room_sequence(3)))
    assert rec.backend == "depth"


def test_auto_without_depth_runs_mvs():
    if importlib.util.find_spec("planarrecon_blender.core.geometry.mvs") is None:
        pytest.skip("core.geometry.mvs not available yet")
    # a short RGB-only sequence: the mvs backend runs, yields one fragment, and does not crash
    poses = orbit_poses(60, radius=0.3)[:6]
    rec = stand_in(ReconConfig(geometry="auto"))
    ups = list(rec.run(MemorySequence(room_scene(seed=0, size=ROOM), poses, 160, 120, with_depth=False)))
    assert rec.backend == "mvs" and len(ups) == 1


def test_mvs_fragments_get_the_room_wall_direction(monkeypatch):
    # the direction is estimated once per run, before the first fragment, and handed to every fragment's stereo
    from planarrecon_blender.core import pipeline

    calls, seen = [], []
    monkeypatch.setattr(pipeline, "room_wall_yaw_deg", lambda seq, n, k: calls.append((n, k)) or 12.5)
    real = pipeline._mvs_views
    rooms, lent = [], []
    monkeypatch.setattr(pipeline, "_mvs_views", lambda frames, dev, depth, yaw=None, room=(), previous=(), **kw:
                        seen.append(yaw) or rooms.append(room) or lent.append(list(previous)) or
                        real(frames, dev, depth, yaw, room, previous, **kw))
    poses = orbit_poses(60, radius=0.3)[:6]
    seq = MemorySequence(room_scene(seed=0, size=ROOM), poses, 160, 120, with_depth=False)
    rec = stand_in(ReconConfig(geometry="mvs", fragment_keyframes=3, keyframe_mode="all"))
    list(rec.run(seq))
    assert calls == [(6, 48)] and rec.room_wall_yaw_deg == 12.5 and set(seen) == {12.5}
    assert rooms[0] == ()       # the map's walls, floors and ceilings so far: none before the first fragment
    # the stereo of fragment 2 may also match against the last keyframes of fragment 1, with their depth
    assert lent[0] == [] and [v.pose_c2w.tolist() for v in lent[1]] == [p.tolist() for p in poses[:3]]
    assert all(v.depth_m.shape == (120, 160) and v.color.shape == (120, 160, 3) for v in lent[1])
    calls.clear(), seen.clear()
    rec = stand_in(ReconConfig(geometry="mvs", fragment_keyframes=3, room_wall_direction=False))
    list(rec.run(seq))
    assert calls == [] and rec.room_wall_yaw_deg is None and set(seen) == {None}


def test_mvs_depth_of_wide_photos_is_fused_at_640_px():
    """The stereo works at 160 px; a wide photo's depth comes back 640 px wide with its intrinsics
    scaled (K . X still lands on the same pixel), so a 4K photo costs the TSDF what a 640 px one does."""
    from planarrecon_blender.core import pipeline

    poses = orbit_poses(60, radius=0.3)[:3]
    seq = MemorySequence(room_scene(seed=0, size=ROOM), poses, 1280, 960, with_depth=False)
    frames = [seq.frame(i) for i in range(3)]
    views, lend = pipeline._mvs_views(frames, "cpu", 5.0)
    assert [v.depth_m.shape for v in views] == [(480, 640)] * 3 and any((v.depth_m > 0).any() for v in views)
    X = np.array([2.0, 1.0, 3.0])
    for v, f in zip(views, frames):
        u_full, u_small = f.K_color @ X, v.K @ X
        assert np.allclose(u_small[:2] / u_small[2], 0.5 * u_full[:2] / u_full[2])
    # the lent keyframes keep their full-size colour for the next fragment's stereo
    assert [sv.color.shape for sv in lend] == [(960, 1280, 3)] * 3 and lend[0].depth_m.shape == (480, 640)
    small = MemorySequence(room_scene(seed=0, size=ROOM), poses, 320, 240, with_depth=False)
    assert [v.depth_m.shape for v in pipeline._mvs_views([small.frame(i) for i in range(3)], "cpu", 5.0)[0]] \
        == [(240, 320)] * 3  # narrower input: its own size


def test_threads_option_reaches_the_mvs_sweeps(monkeypatch):
    """`reconstruct --threads N` (ReconConfig.sweep_threads) sets how many stereo sweeps run at once."""
    from planarrecon_blender.core import pipeline
    from planarrecon_blender.core.commands import reconstruct
    from planarrecon_blender.core.geometry import mvs

    workers = []
    real = mvs.estimate_depth_maps
    monkeypatch.setattr(mvs, "estimate_depth_maps", lambda *a, config=None, **kw:
                        workers.append(config.sweep_workers) or real(*a, config=config, **kw))
    poses = orbit_poses(60, radius=0.3)[:3]
    frames = [MemorySequence(room_scene(seed=0, size=ROOM), poses, 160, 120, with_depth=False).frame(i)
              for i in range(3)]
    pipeline._mvs_views(frames, "cpu", 5.0)
    pipeline._mvs_views(frames, "cpu", 5.0, sweep_threads=1)
    assert workers == [0, 1]  # 0: one per core
    parser = argparse.ArgumentParser()
    reconstruct.add_arguments(parser)
    assert reconstruct.config_from_args(parser.parse_args(["seq", "--out", "o"])).sweep_threads is None
    assert reconstruct.config_from_args(parser.parse_args(["seq", "--out", "o", "--threads", "2"])).sweep_threads == 2


class HoleySequence(MemorySequence):
    """Depth is all invalid on the frames listed in ``blank``."""

    def __init__(self, *a, blank=(), **k):
        super().__init__(*a, **k)
        self.blank = set(blank)

    def frame(self, i):
        f = super().frame(i)
        if i in self.blank:
            f.depth_m = np.zeros_like(f.depth_m)
        return f


def test_fragment_without_valid_depth_warns_and_continues():
    poses = orbit_poses(30)
    seq0 = room_sequence(30)
    rec0 = stand_in()
    ups0 = list(rec0.run(seq0))
    first = ups0[0].keyframe_indices
    seq = HoleySequence(room_scene(seed=0, size=ROOM), poses, 160, 120, blank=first)
    rec = stand_in()
    ups = list(rec.run(seq))
    assert len(ups) == len(ups0)
    assert ups[0].planes == [] and ups[0].n_surface_points == 0
    assert any("no valid depth" in m for m in ups[0].messages)
    assert len(ups[-1].planes) > 0
    assert any("no valid depth" in w for w in rec.result.warnings)
    assert rec.plane_map.calls[0] == 1  # fragment 0 was not handed to tracking


def test_fragment_without_planes_warns():
    rec = stand_in(detector=lambda *a: [])
    ups = list(rec.run(room_sequence(12)))
    assert all(u.planes == [] for u in ups)
    assert any("no planes detected" in m for m in ups[0].messages)
    assert rec.result.planes == [] and rec.result.complete


def test_sequence_shorter_than_one_fragment():
    rec = stand_in()
    ups = list(rec.run(room_sequence(30, poses=orbit_poses(30)[:5])))
    assert len(ups) == 1 and 1 < len(ups[0].keyframe_indices) < 9
    assert any("fewer than one fragment" in w for w in rec.result.warnings)
    assert len(rec.result.planes) > 0


def test_camera_that_never_moves_gives_one_keyframe_still_processed():
    pose = look_at(np.array([2.0, 1.5, 1.4]), np.array([4.0, 1.5, 0.8]))
    rec = stand_in()
    ups = list(rec.run(room_sequence(poses=np.stack([pose] * 20))))
    assert len(ups) == 1 and ups[0].keyframe_indices == [0]
    assert rec.result.keyframe_indices == [0]
    assert any("never moved" in w for w in rec.result.warnings)
    assert find_plane(rec.result.planes, (-1, 0, 0), ROOM[0]) is not None  # the wall it looks at


def test_still_photos_make_every_frame_a_keyframe():
    """keyframe_mode auto: every photo of a set of still photos, the motion rule for a video;
    "motion" and "all" force one rule whatever the sequence."""
    motion = stand_in()
    list(motion.run(room_sequence(45, poses=orbit_poses(90)[:45])))
    video_keys = motion.result.keyframe_indices
    assert 10 <= len(video_keys) < 30 and motion.result.timings["keyframe_rule"] == "moved 0.1 m or turned 15 deg"
    photos = room_sequence(45, poses=orbit_poses(90)[:45])
    photos.still_photos = True
    rec = stand_in()
    updates = list(rec.run(photos))
    assert rec.result.keyframe_indices == list(range(45)) and len(updates) == 5
    assert rec.result.timings["keyframe_rule"] == "every photo"
    rec = stand_in(ReconConfig(geometry="depth", keyframe_mode="motion"))
    list(rec.run(photos))
    assert rec.result.keyframe_indices == video_keys
    rec = stand_in(ReconConfig(geometry="depth", keyframe_mode="all"))
    list(rec.run(room_sequence(45, poses=orbit_poses(90)[:45])))
    assert rec.result.keyframe_indices == list(range(45)) and rec.result.timings["keyframe_rule"] == "every frame"


def test_max_frames_limits_the_read():
    rec = stand_in(ReconConfig(geometry="depth", max_frames=7))
    ups = list(rec.run(room_sequence(30)))
    assert ups[-1].frames_total == 7 and rec.result.timings["frames_read"] == 7
    assert max(rec.result.keyframe_indices) < 7


# ----------------------------------------------------------------------------- labels and outputs

def _plane(pid, n, d, pts):
    n = np.asarray(n, float)
    return Plane(id=pid, normal=n, offset=d, points=np.asarray(pts, np.float32), support=len(pts))


def _grid(origin, u, v, su, sv, step=0.1):
    a, b = np.meshgrid(np.arange(0, su + 1e-9, step), np.arange(0, sv + 1e-9, step))
    return np.asarray(origin) + a.reshape(-1, 1) * np.asarray(u) + b.reshape(-1, 1) * np.asarray(v)


def test_label_planes():
    X, Y, Z = np.eye(3)
    planes = [
        _plane(1, Z, 0.0, _grid([0, 0, 0], X, Y, 4, 3)),            # floor
        _plane(2, -Z, 2.5, _grid([0, 0, 2.5], X, Y, 4, 3)),         # ceiling
        _plane(3, X, 0.0, _grid([0, 0, 0], Y, Z, 3, 2.5)),          # wall
        _plane(4, Z, -0.75, _grid([2, 2, 0.75], X, Y, 1, 0.6)),     # table top
        _plane(5, -Y, 2.0, _grid([2, 2, 0], X, Z, 0.5, 0.5)),       # small vertical face
        _plane(6, (0.7071, 0, 0.7071), 0.0, _grid([0, 0, 0], Y, (-0.7071, 0, 0.7071), 1, 1)),  # slanted
    ]
    assert label_planes(planes) == ["floor", "ceiling", "wall", "horizontal", "other", "other"]
    assert label_planes([]) == []


def test_a_small_ceiling_piece_high_above_the_floor_is_the_ceiling():
    """RGB-only stereo often gives a uniform ceiling little support: the highest down-facing plane
    2 m or more above the floor is the ceiling when no down-facing plane is large; a shelf's or a
    table's underside is not, nor a small piece below a large ceiling."""
    from planarrecon_blender.core.labels import label_planes as label

    up, down, wall = (0, 0, 1.0), (0, 0, -1.0), (1.0, 0, 0)
    # floor, a ceiling strip of 0.3 m2 at 3.4 m, a shelf underside at 1.9 m, a table underside at 0.7 m
    normals = [up, down, down, down, wall]
    assert label([*normals], [0.0, 3.4, 1.9, 0.7, 0.0], [10.0, 0.3, 0.4, 0.4, 6.0]) == \
        ["floor", "ceiling", "horizontal", "horizontal", "wall"]
    # nothing 2 m above the floor: no ceiling; a speck below the smallest size: none either
    assert "ceiling" not in label([up, down], [0.0, 1.9], [10.0, 0.4])
    assert "ceiling" not in label([up, down], [0.0, 3.4], [10.0, 0.05])
    # without a floor there is nothing to measure the height from
    assert "ceiling" not in label([down], [3.4], [0.3])
    # a large ceiling decides as before: the small piece 0.5 m under it stays horizontal
    assert label([up, down, down], [0.0, 3.4, 2.9], [10.0, 5.0, 0.3]) == ["floor", "ceiling", "horizontal"]


def _read_ply(path):
    data = Path(path).read_bytes()
    head, body = data.split(b"end_header\n", 1)
    lines = head.decode().splitlines()
    assert lines[1] == "format binary_little_endian 1.0"
    elements, cur = [], None
    tmap = {"float": "<f4", "uint": "<u4", "int": "<i4", "uchar": "u1"}
    for ln in lines:
        t = ln.split()
        if t[0] == "element":
            cur = [t[1], int(t[2]), []]
            elements.append(cur)
        elif t[0] == "property":
            if t[1] == "list":
                cur[2].append(("n", "u1"))
                cur[2].append((t[4], "<i4", (3,)))
            else:
                cur[2].append((t[2], tmap[t[1]]))
    out, off = {}, 0
    for name, count, fields in elements:
        dt = np.dtype(fields)
        out[name] = np.frombuffer(body, dt, count, off)
        off += dt.itemsize * count
    assert off == len(body)
    return out


def test_write_outputs(tmp_path):
    rec = stand_in()
    list(rec.run(room_sequence(20)))
    res = rec.result
    paths = write_outputs(res, tmp_path)
    assert set(paths) == {"planes.json", "planes.ply", "planes_mesh.ply"}
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary files left
    js = json.loads((tmp_path / "planes.json").read_text())
    assert len(js["planes"]) == len(res.planes) > 0
    assert np.allclose(js["world_from_input"], np.eye(4))
    assert js["timings"]["keyframes"] == len(res.keyframe_indices)
    assert js["config"]["voxel_size_m"] == 0.04
    by_id = {p.id: p for p in res.planes}
    for jp in js["planes"]:
        p = by_id[jp["id"]]
        n, d = np.array(jp["normal"]), jp["offset"]
        assert abs(np.linalg.norm(n) - 1) < 1e-9
        poly = np.array(jp["boundary"])
        assert len(poly) >= 3 and np.abs(poly @ n + d).max() < 1e-6
        assert jp["area"] > 0 and jp["label"] == p.label and jp["fragments_seen"] == p.fragments_seen
        assert len(jp["centroid"]) == 3 and jp["support"] == p.support
    pts = _read_ply(tmp_path / "planes.ply")["vertex"]
    assert pts["plane_id"].dtype == np.dtype("<u4")
    assert len(pts) == sum(len(p.points) for p in res.planes)
    for pid in np.unique(pts["plane_id"]):
        p = by_id[int(pid)]
        xyz = np.stack([pts["x"], pts["y"], pts["z"]], 1)[pts["plane_id"] == pid].astype(float)
        assert np.abs(xyz @ p.normal + p.offset).max() < 1e-4  # projected onto the plane
    mesh = _read_ply(tmp_path / "planes_mesh.ply")
    assert set(np.unique(mesh["face"]["plane_id"])) <= set(by_id)
    assert len(mesh["face"]) > 0 and (mesh["face"]["vertex_indices"] < len(mesh["vertex"])).all()


def test_write_outputs_of_an_empty_result(tmp_path):
    rec = stand_in()
    list(rec.run(room_sequence(30), cancel=lambda: True))
    write_outputs(rec.result, tmp_path)
    assert json.loads((tmp_path / "planes.json").read_text())["planes"] == []
    assert len(_read_ply(tmp_path / "planes.ply")["vertex"]) == 0
    assert len(_read_ply(tmp_path / "planes_mesh.ply")["face"]) == 0


# ----------------------------------------------------------------------------- end to end with the real modules

@needs_real
def test_room_planes_with_the_real_detector_and_map():
    rec = Reconstructor(ReconConfig(geometry="depth"))
    ups = list(rec.run(room_sequence(30)))
    assert len(ups) == -(-len(rec.result.keyframe_indices) // 9)
    planes = rec.result.planes
    for name, (n, d) in ROOM_PLANES.items():
        if name == "ceiling":
            continue
        assert find_plane(planes, n, d) is not None, name
    assert [p.label for p in planes].count("wall") >= 4


@needs_real
def test_reconstruct_command_writes_outputs(tmp_path, capsys):
    from planarrecon_blender.core.cli import main
    from planarrecon_blender.core.io.scannet import write_scannet_frame, write_scannet_intrinsics

    seq = room_sequence(20)
    scene = tmp_path / "scene"
    for i in range(len(seq)):
        f = seq.frame(i)
        write_scannet_frame(scene, i, f.color, f.depth_m, f.pose, color_format="png")
    write_scannet_intrinsics(scene, seq.K)
    out = tmp_path / "out"
    rc = main(["reconstruct", str(scene), "--out", str(out), "--quiet", "--geometry", "depth"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "planes" in text and "keyframes" in text and "per keyframe" in text
    js = json.loads((out / "planes.json").read_text())
    assert len(js["planes"]) >= 4 and js["geometry_backend"] == "depth"
    assert (out / "planes.ply").exists() and (out / "planes_mesh.ply").exists()


# ----------------------------------------------------------------------------- the command with stand-ins

class InterruptingSequence(MemorySequence):
    """Raises KeyboardInterrupt (as Ctrl-C would) when frame ``stop_at`` is loaded."""

    stop_at = 10 ** 9

    def frame(self, i):
        if i >= self.stop_at:
            raise KeyboardInterrupt
        return super().frame(i)


@pytest.fixture
def stand_in_command(monkeypatch):
    """The reconstruct command with the stand-in detector and map, reading a given in-memory sequence."""
    from planarrecon_blender.core import pipeline
    from planarrecon_blender.core.io import open as open_module

    monkeypatch.setattr(pipeline, "_default_detector", lambda: axis_detector)
    monkeypatch.setattr(pipeline, "_default_plane_map", lambda voxel_size_m, track_config, backend="depth": DictMap())
    holder = {}
    monkeypatch.setattr(open_module, "open_sequence", lambda path, **kw: holder["seq"])
    return holder


def test_reconstruct_command_summary_and_max_frames(tmp_path, capsys, stand_in_command):
    from planarrecon_blender.core.cli import main

    stand_in_command["seq"] = room_sequence(30)
    rc = main(["reconstruct", "mem", "--out", str(tmp_path), "--quiet", "--max-frames", "20", "--voxel-size", "0.05",
               "--save-surface", "--no-fill-hidden"])
    assert rc == 0
    surf = np.load(tmp_path / "surface.npz")
    assert surf["points"].shape == surf["normals"].shape and len(surf["points"]) > 1000
    assert surf["weights"].shape == surf["fragment"].shape == (len(surf["points"]),)
    text = capsys.readouterr().out
    assert "planes (" in text and "from 20/20 frames (complete)" in text and "per keyframe" in text
    js = json.loads((tmp_path / "planes.json").read_text())
    assert js["config"]["voxel_size_m"] == 0.05 and js["config"]["max_frames"] == 20
    assert js["config"]["mesh"]["fill_hidden_m"] == 0.0
    assert max(js["keyframe_indices"]) < 20 and len(js["planes"]) > 0


def test_reconstruct_command_ctrl_c_writes_the_planes_so_far(tmp_path, capsys, stand_in_command):
    from planarrecon_blender.core.cli import main

    seq = InterruptingSequence(room_scene(seed=0, size=ROOM), orbit_poses(30), 160, 120)
    seq.stop_at = 22  # every frame of this orbit is a keyframe: two fragments done, a third begun
    stand_in_command["seq"] = seq
    rc = main(["reconstruct", "mem", "--out", str(tmp_path), "--quiet"])
    assert rc == 130
    captured = capsys.readouterr()
    assert "interrupted" in captured.err
    js = json.loads((tmp_path / "planes.json").read_text())
    assert len(js["planes"]) > 0
    assert js["keyframe_indices"] == list(range(18))  # the unfinished fragment is not reported
    assert js["cancelled"] is False and js["timings"]["frames_read"] < 30


def test_cuda_request_without_cuda_is_a_clear_error():
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    with pytest.raises(PlanarReconError, match="CUDA"):
        list(stand_in(ReconConfig(geometry="depth", device="cuda")).run(room_sequence(3)))


def test_stopping_the_iteration_keeps_the_fragments_yielded():
    rec = stand_in()
    gen = rec.run(room_sequence(30))
    first = next(gen)
    gen.close()  # the caller stops listening after one update
    res = rec.result
    assert res.keyframe_indices == first.keyframe_indices and not res.complete
    assert len(res.planes) == len(first.planes)


def test_fallback_polygons_when_core_mesh_is_missing(tmp_path, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "planarrecon_blender.core.mesh.build", None)  # import -> ImportError
    X, Y, Z = np.eye(3)
    planes = [_plane(1, Z, 0.0, _grid([0, 0, 0], X, Y, 2, 1)), _plane(2, -X, 2.0, _grid([2, 0, 0], Y, Z, 1, 1)),
              _plane(3, Z, -1.0, np.array([[0, 0, 1.0], [1, 0, 1.0]]))]  # two points: no polygon
    from planarrecon_blender.core.io.export import build_meshes

    meshes, source = build_meshes(planes)
    assert source == "fallback-convex-hull" and [m.plane_id for m in meshes] == [1, 2]
    assert meshes[0].area == pytest.approx(2.0) and meshes[1].area == pytest.approx(1.0)
    for m, p in zip(meshes, planes):
        tri = m.vertices[m.faces]
        face_n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        assert (face_n @ p.normal > 0).all()  # counter-clockwise seen from the normal side
    res = ReconstructionResult(planes=planes, keyframe_indices=[0], world_from_input=np.eye(4),
                               config=ReconConfig(), timings={})
    write_outputs(res, tmp_path)
    js = json.loads((tmp_path / "planes.json").read_text())
    assert js["polygon_source"] == "fallback-convex-hull"
    assert [len(p["boundary"]) for p in js["planes"]] == [4, 4, 0]
    assert set(_read_ply(tmp_path / "planes_mesh.ply")["face"]["plane_id"]) == {1, 2}


def test_room_planes_are_the_maps_walls_floors_and_ceilings():
    class Map:
        def planes(self):
            mk = lambda i, label: Plane(id=i, normal=np.array([0.0, 0.0, 1.0]), offset=-0.1 * i,
                                        points=np.zeros((0, 3), np.float32), support=1.0, label=label)
            return [mk(1, "floor"), mk(2, "horizontal"), mk(3, "wall"), mk(4, "other"), mk(5, "ceiling")]

    rec = Reconstructor(ReconConfig(), plane_map=Map())
    rec.plane_map = Map()      # what run() does with the plane_map argument
    assert [round(d, 3) for _, d in rec._room_planes()] == [-0.1, -0.3, -0.5]


def _two_spot_photo_set(width: int, height: int) -> MemorySequence:
    """Six photos of one wall: three turning on one spot, then three turning on another 0.8 m away."""
    targets = [np.array([x, 3.0, 0.9]) for x in (1.3, 2.0, 2.7)]
    poses = [look_at(np.array([1.4, 0.8, 1.4]), t) for t in targets] + \
            [look_at(np.array([2.2, 0.8, 1.4]), t) for t in targets]
    return MemorySequence(room_scene(seed=0, size=ROOM), np.stack(poses), width, height, with_depth=False)


def test_a_photo_set_takes_its_stereo_partners_from_the_whole_set():
    """Photos taken turning on a spot have no baseline among themselves. As a photo set (keyframe mode
    'photos', or 'auto' on a COLMAP model or transforms.json) every photo matches photos of the other
    spot; as plain frames ('all') the first fragment, one spot, gets no depth."""
    seq = _two_spot_photo_set(160, 120)
    points = {}
    for mode in ("all", "photos"):
        rec = stand_in(ReconConfig(geometry="mvs", fragment_keyframes=3, keyframe_mode=mode))
        points[mode] = [u.n_surface_points for u in rec.run(seq)]
        assert rec.keyframe_indices == list(range(6)) and rec.photo_set == (mode == "photos")
    assert points["all"][0] == 0 and min(points["photos"]) > 500, points
    seq.still_photos = True  # what the COLMAP and transforms.json readers set for up to 200 images
    rec = stand_in(ReconConfig(geometry="mvs", fragment_keyframes=3))
    assert min(u.n_surface_points for u in rec.run(seq)) > 500 and rec.photo_set


def test_photo_set_depth_is_accurate_and_fused_at_640_px():
    from planarrecon_blender.core import pipeline
    from tests.scenes import render

    seq = _two_spot_photo_set(1280, 960)
    views = pipeline._photo_set_views(seq, list(range(6)), "cpu", 5.0, None, None)
    assert sorted(views) == list(range(6))
    for i, v in views.items():
        assert v.depth_m.shape == (480, 640) and np.allclose(v.K, np.diag([0.5, 0.5, 1.0]) @ seq.K)
        _, gt, _ = render(seq.quads, v.K, seq.poses[i], 640, 480)
        ok = v.depth_m > 0
        rel = np.abs(v.depth_m[ok] - gt[ok]) / gt[ok]
        # measured: 42-89 % valid, median error 0.17-0.24 %, 98.2-99.9 % within 5 %
        assert ok.mean() > 0.3 and np.median(rel) < 0.01 and np.mean(rel < 0.05) > 0.95, \
            (i, ok.mean(), np.median(rel), np.mean(rel < 0.05))


def test_a_photo_set_stereo_can_be_cancelled():
    """The stereo of a whole photo set runs before the first fragment; a cancel stops it within a
    photo's sweep and leaves an empty, cancelled result."""
    seq = _two_spot_photo_set(160, 120)
    asked = []

    def cancel_during_the_stereo() -> bool:
        asked.append(1)
        return len(asked) > 8  # the 6 photos load, then the sweeps begin

    # one sweep thread, so the asks come in order (with more, the other threads' next asks stop them too)
    config = ReconConfig(geometry="mvs", fragment_keyframes=3, keyframe_mode="photos", sweep_threads=1)
    rec = stand_in(config)
    assert list(rec.run(seq, cancel=cancel_during_the_stereo)) == []
    assert rec.result.cancelled and rec.result.planes == [] and rec.result.keyframe_indices == []
    assert len(asked) == 9  # it stopped at the first "yes": the third photo's sweep never ran
    # the planar fill asks too, keyframe by keyframe: a "yes" to the stereo's last ask stops it
    from planarrecon_blender.core import pipeline

    stereo_asks = []
    pipeline._photo_set_views(seq, list(range(6)), "cpu", 5.0, None, 1, cancel=lambda: stereo_asks.append(1) or False)
    assert len(stereo_asks) > 6 + 2 * 6  # more than the loads and the two sweep passes: the fill's steps
    late = []
    rec = stand_in(config)
    assert list(rec.run(seq, cancel=lambda: late.append(1) or len(late) >= len(stereo_asks))) == []
    assert rec.result.cancelled and len(late) == len(stereo_asks)


def test_a_photo_set_stereo_reports_its_progress_before_the_first_fragment():
    """The photo set's stereo runs before any fragment, so the fragments' updates cannot show it:
    run(progress=...) is told the loading and then the stereo, each from 0 to 1 in order; a video is
    not a photo set and reports nothing there."""
    seq = _two_spot_photo_set(160, 120)
    told, updates_seen = [], []

    def progress(step: str, fraction: float) -> None:
        told.append((step, fraction, len(updates_seen)))

    rec = stand_in(ReconConfig(geometry="mvs", fragment_keyframes=3, keyframe_mode="photos"))
    for update in rec.run(seq, progress=progress):
        updates_seen.append(update)
    assert len(updates_seen) == 2 and told and all(seen == 0 for _, _, seen in told)
    steps = [s for s, _, _ in told]
    assert steps[0] == "loading the photos" and steps[-1] == "stereo of the photos"
    assert steps == sorted(steps, key=["loading the photos", "stereo of the photos"].index)
    for step in set(steps):
        fractions = [f for s, f, _ in told if s == step]
        assert fractions == sorted(fractions) and 0.0 <= fractions[0] and fractions[-1] <= 1.0
    stereo = [f for s, f, _ in told if s == "stereo of the photos"]
    # one report per photo and stage (2 sweeps, 4 fill loops) and the closing 1.0
    assert stereo[-1] == 1.0 and len(stereo) >= 6 * 6 and stereo[-2] == pytest.approx(1.0), stereo
    assert len([f for f in stereo if f < 0.5]) >= 6  # not all at the end: the sweeps come first
    quiet = []
    rec = stand_in(ReconConfig(geometry="mvs", fragment_keyframes=3, keyframe_mode="all"))
    list(rec.run(seq, progress=lambda s, f: quiet.append(s)))
    assert quiet == []


class _PortraitAmongLandscape(MemorySequence):
    """The two-spot photo set with photos 1 and 4 taken in portrait: the phone turned a quarter turn
    about its lens (the image 120x160 instead of 160x120, same focal length)."""

    def frame(self, i: int):
        from planarrecon_blender.core.io.frames import Frame
        from tests.scenes import render

        if i not in (1, 4):
            return super().frame(i)
        K = self.K.copy()
        K[0, 2], K[1, 2] = self.height / 2, self.width / 2
        turned = self._poses[i].copy()
        turned[:3, :3] = turned[:3, :3] @ np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
        color, _, _ = render(self.quads, K, turned, self.height, self.width)
        return Frame(index=i, name=str(i), color=color, K_color=K, pose=turned)


def test_a_photo_set_of_portrait_and_landscape_photos_is_matched_as_one():
    """The stereo needs one image size: portrait photos are turned to landscape with their cameras
    (and a photo of another size is resized), so every pixel keeps its ray and the depth is right."""
    from planarrecon_blender.core import pipeline
    from tests.scenes import render

    base = _two_spot_photo_set(160, 120)
    seq = _PortraitAmongLandscape(base.quads, base.poses, 160, 120, with_depth=False)
    assert seq.frame(1).color.shape == (160, 120, 3)
    views = pipeline._photo_set_views(seq, list(range(6)), "cpu", 5.0, None, None)
    for i, v in views.items():
        h, w = v.depth_m.shape
        assert (h, w) == (120, 160)
        _, gt, _ = render(seq.quads, v.K, v.pose_c2w, w, h)  # what the (turned) camera of the view sees
        ok = v.depth_m > 0
        rel = np.abs(v.depth_m[ok] - gt[ok]) / gt[ok]
        # measured: 45-63 % valid, median error 0.14-0.20 %, 98-100 % within 5 %
        assert ok.mean() > 0.3 and np.median(rel) < 0.01 and np.mean(rel < 0.05) > 0.95, \
            (i, ok.mean(), np.median(rel), np.mean(rel < 0.05))
    # the turned camera sees what the photo showed: its pixel (u', v') is the photo's (v, h - u')
    photo = seq.frame(4).color
    turned, _, _ = render(seq.quads, views[4].K, views[4].pose_c2w, 160, 120)
    assert np.mean(np.abs(turned.astype(int) - np.rot90(photo, -1).astype(int))) < 1.0  # measured: 0
    # the whole run: with partners from each photo's own fragment the mixed sizes were an InputError
    rec = stand_in(ReconConfig(geometry="mvs", fragment_keyframes=3, keyframe_mode="photos"))
    assert min(u.n_surface_points for u in rec.run(seq)) > 500
    with pytest.raises(InputError, match="must share one size"):
        list(stand_in(ReconConfig(geometry="mvs", fragment_keyframes=3, keyframe_mode="all")).run(seq))
    # a photo of another size is resized, its intrinsics scaled per axis
    from planarrecon_blender.core.geometry.mvs import one_image_size

    colors, Ks, poses = one_image_size([np.zeros((120, 160, 3), np.uint8)] * 2 +
                                                [np.zeros((90, 160, 3), np.uint8)], [base.K] * 3, list(base.poses[:3]))
    assert [c.shape for c in colors] == [(120, 160, 3)] * 3 and np.allclose(Ks[2], np.diag([1.0, 120 / 90, 1.0]) @ base.K)
