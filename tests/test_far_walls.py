"""Walls beyond the depth sensor's range, from their top edge in the colour images (core/detect/far_walls.py)."""

import numpy as np

from planarrecon_blender.core.config import FarWallConfig, TrackConfig
from planarrecon_blender.core.detect.edge_refine import prepare_colour_views
from planarrecon_blender.core.detect.far_walls import DepthRays, _edge_extent, _ray_counts, find_far_walls
from planarrecon_blender.core.detect.planes import FragmentPlane
from planarrecon_blender.core.track.free_space import seen_through
from planarrecon_blender.core.track.plane_map import PlaneMap

from .scenes import look_at

H, W, F = 240, 320, 230.0
K = np.array([[F, 0.0, W / 2], [0.0, F, H / 2], [0.0, 0.0, 1.0]])
CEILING_M = 2.7
RANGE_M = 5.0
COLOURS = {"floor": (110, 90, 70), "ceiling": (235, 235, 235), "wall": (190, 170, 150), "window": (40, 60, 90)}


def _pose(x: float, yaw_deg: float) -> np.ndarray:
    """Camera at (x, 0, 1.5) looking level along +y turned by yaw_deg about z (OpenCV axes)."""
    eye = np.array([x, 0.0, 1.5])
    a = np.radians(yaw_deg)
    return look_at(eye, eye + np.array([np.sin(a), np.cos(a), 0.0]))


def _room(far_wall_m: float):
    """Planes (normal towards the cameras, offset, name): floor, ceiling, side walls x = +-3, back wall
    y = -2, far wall y = far_wall_m."""
    return [(np.array([0.0, 0.0, 1.0]), 0.0, "floor"), (np.array([0.0, 0.0, -1.0]), CEILING_M, "ceiling"),
            (np.array([-1.0, 0.0, 0.0]), 3.0, "wall"), (np.array([1.0, 0.0, 0.0]), 3.0, "wall"),
            (np.array([0.0, 1.0, 0.0]), 2.0, "wall"), (np.array([0.0, -1.0, 0.0]), far_wall_m, "far")]


def _render(pose: np.ndarray, far_wall_m: float, window: bool, recess_m: float = 0.0):
    """(rgb (H, W, 3) uint8, depth (H, W) metres with nothing beyond RANGE_M, plane index per pixel).
    ``window``: a dark window in the far wall (x in [-2, 2], z in [0.9, 2.4]) that returns no depth, or
    with ``recess_m`` > 0 a recess that deep (its back measured, its sides left out)."""
    v, u = np.meshgrid(np.arange(H) + 0.5, np.arange(W) + 0.5, indexing="ij")
    rays_c = np.linalg.inv(K) @ np.stack([u.ravel(), v.ravel(), np.ones(H * W)])
    rays_w = (pose[:3, :3] @ rays_c).T
    c = pose[:3, 3]
    planes = _room(far_wall_m)
    t = np.full((len(planes), H * W), np.inf)
    for k, (n, d, _) in enumerate(planes):
        den = rays_w @ n
        tk = -(n @ c + d) / np.where(np.abs(den) > 1e-9, den, np.nan)
        t[k] = np.where(np.isfinite(tk) & (tk > 0), tk, np.inf)
    which = np.argmin(t, 0)
    z = t[which, np.arange(H * W)]                     # rays have camera z = 1: t is the z-depth
    points = c + rays_w * z[:, None]
    names = [name if name != "far" else "wall" for _, _, name in planes]
    rgb = np.array([COLOURS[names[k]] for k in which], np.uint8)
    depth = np.where(z <= RANGE_M, z, 0.0)
    if window:
        hole = (which == 5) & (np.abs(points[:, 0]) < 2.0) & (points[:, 2] > 0.9) & (points[:, 2] < 2.4)
        rgb[hole] = COLOURS["window"]
        back = (far_wall_m + recess_m - c[1]) / rays_w[:, 1]
        depth[hole] = np.where(back[hole] <= RANGE_M, back[hole], 0.0) if recess_m > 0 else 0.0
    return rgb.reshape(H, W, 3), depth.reshape(H, W).astype(np.float32), which, points


def _fragment(far_wall_m: float, window: bool = False, far_wall_hole: bool = False):
    """(fragment planes from the measured depth, colours, depths, poses) of five keyframes;
    ``far_wall_hole``: the far wall has no depth anywhere (a stereo hole, whatever its distance)."""
    colours, depths, poses, planes_pts = [], [], [], {}
    for x, yaw in [(-0.6, -8.0), (-0.3, -3.0), (0.0, 0.0), (0.3, 4.0), (0.6, 9.0)]:
        pose = _pose(x, yaw)
        rgb, depth, which, points = _render(pose, far_wall_m, window)
        if far_wall_hole:
            depth = np.where(which.reshape(H, W) == 5, 0.0, depth).astype(np.float32)
        colours.append(rgb)
        depths.append(depth)
        poses.append(pose)
        seen = depth.reshape(-1) > 0
        for k in np.unique(which[seen]):
            planes_pts.setdefault(int(k), []).append(points[seen & (which == k)][::7])
    room = _room(far_wall_m)
    fragment = [FragmentPlane(normal=room[k][0], offset=room[k][1], points=np.concatenate(p).astype(np.float32),
                              support=sum(len(q) for q in p)) for k, p in planes_pts.items()]
    return fragment, colours, depths, poses


def _far_walls(fragment, colours, depths, poses, map_planes=()):
    Ks = [K] * len(colours)
    return find_far_walls(fragment, list(map_planes), colours, Ks, depths, Ks, poses, 0.04, FarWallConfig())


def test_a_wall_beyond_the_depth_range_is_found_by_its_top_edge():
    """Far wall at y = 6.5 m (depth stops at 5 m): a wall facing the cameras is added within 15 cm (one
    pixel of the top edge is about 10 cm at that distance), and the floor and ceiling reach towards it."""
    fragment, colours, depths, poses = _fragment(6.5)
    assert all(abs(float(p.normal @ [0.0, -1.0, 0.0])) < 0.9 for p in fragment)   # the depth never saw it
    planes, found = _far_walls(fragment, colours, depths, poses)
    assert len(found) == 1, found
    wall = planes[-1]
    assert float(wall.normal @ [0.0, -1.0, 0.0]) > 0.99
    assert abs(float(wall.offset) - 6.5) < 0.15, wall.offset
    assert np.all(np.abs(wall.points[:, 1] - wall.offset) < 1e-3)
    assert wall.inferred is not None and wall.inferred.all()         # no depth measured any of it
    assert wall.points[:, 2].min() < 0.5 and wall.points[:, 2].max() > CEILING_M - 0.5
    floor_before = next(p for p in fragment if p.normal[2] > 0.9)
    floor_after = next(p for p in planes if p.normal[2] > 0.9)
    assert floor_after.points[:, 1].max() > floor_before.points[:, 1].max() + 0.5
    assert floor_after.points[:, 1].max() <= wall.offset + 0.05


def test_a_known_wall_beyond_the_depth_range_keeps_its_plane_and_gains_support():
    """The far wall at 6.5 m is already in the map (a 2 m x 1.5 m patch placed at 6.45 m, as an earlier
    fragment might have left it): this fragment's top edge finds that wall, which keeps its plane and
    gains this fragment's depthless rays across its width, flagged inferred, on the plane through its
    points."""
    fragment, colours, depths, poses = _fragment(6.5)
    xs, zs = np.meshgrid(np.arange(-1.0, 1.0, 0.05), np.arange(0.5, 2.0, 0.05))
    patch = np.stack([xs.ravel(), np.full(xs.size, 6.45), zs.ravel()], 1).astype(np.float32)
    known = FragmentPlane(normal=np.array([0.0, -1.0, 0.0]), offset=6.45, points=patch, support=len(patch))
    planes, found = _far_walls(fragment, colours, depths, poses, [known])
    assert len(found) == 1 and found[0]["known"], found
    wall = planes[-1]
    assert len(planes) == len(fragment) + 1
    assert np.allclose(wall.normal, known.normal) and abs(wall.offset - known.offset) < 1e-6
    assert np.all(np.abs(wall.points[:, 1] - 6.45) < 1e-3) and wall.inferred.all()
    assert wall.points[:, 0].max() - wall.points[:, 0].min() > 4.0      # the room is 6 m wide


def test_a_measured_far_wall_adds_nothing():
    """Far wall at 4.5 m, within the depth range: nothing to add."""
    fragment, colours, depths, poses = _fragment(4.5)
    planes, found = _far_walls(fragment, colours, depths, poses)
    assert found == [] and len(planes) == len(fragment)


def test_no_wall_behind_a_window_in_a_measured_wall():
    """A large dark window without depth in the measured far wall at 4.5 m: no wall is added behind it."""
    fragment, colours, depths, poses = _fragment(4.5, window=True)
    planes, found = _far_walls(fragment, colours, depths, poses)
    assert found == [] and len(planes) == len(fragment)


def test_ray_counts_of_one_ray_per_kind():
    """Rays along +y from the origin at heights within a 0-3 m band: one without depth, one measured at
    4 m, one measured at 2 m on a wall parallel to the candidates; candidates at 1, 3 and 5 m."""
    origins = np.array([[0.0, 0.0, 1.5]] * 3)
    dirs = np.array([[0.0, 1.0, 0.0]] * 3)
    rays = DepthRays(origins, dirs, np.array([0.0, 4.0, 2.0]))
    grid = np.array([1.0, 3.0, 5.0])
    no_depth, on_wall, hidden, behind = _ray_counts(rays, np.array([0.0, 1.0, 0.0]), 0.0, 3.0, grid, 0.03, 0.1,
                                                    np.array([False, False, True]))
    assert no_depth.tolist() == [1, 1, 1]
    # the 4 m ray: hidden by candidates at 1 and 3 m, in front of the one at 5 m (counts nowhere)
    assert hidden.tolist() == [2, 1, 0]
    assert on_wall.tolist() == [0, 0, 0]
    # the 2 m ray on a parallel wall: candidates at 3 and 5 m stand behind it
    assert behind.tolist() == [0, 1, 1]


def test_depth_that_later_sees_through_the_far_wall_removes_that_support():
    """The wall at 6.5 m is found from afar (its support: every depthless ray that meets it, across a
    window recess the colour images do not show). Cameras 3.5 m from it then measure the recess 30 cm
    behind the wall (x in [-2, 2], z in [0.9, 2.4]): the wall's support there goes, the rest stays."""
    fragment, colours, depths, poses = _fragment(6.5)
    planes, found = _far_walls(fragment, colours, depths, poses)
    assert len(found) == 1, found
    plane_map = PlaneMap(0.04, TrackConfig())
    plane_map.integrate(planes, 0)
    wall_id = next(p.id for p in plane_map.planes() if float(p.normal @ [0.0, -1.0, 0.0]) > 0.99)

    def in_window(pts: np.ndarray, inset_m: float) -> np.ndarray:
        return (np.abs(pts[:, 0]) < 2.0 - inset_m) & (pts[:, 2] > 0.9 + inset_m) & (pts[:, 2] < 2.4 - inset_m)

    before = plane_map.plane(wall_id).points
    assert in_window(before, 0.1).sum() > 100
    near_poses = [look_at(np.array([x, 3.0, 1.5]), np.array([x, 4.0, 1.5])) for x in (-1.0, -0.5, 0.0, 0.5, 1.0)]
    near_depths = [_render(pose, 6.5, True, recess_m=0.3)[1] for pose in near_poses]
    cfg = FarWallConfig()
    changed, removed = plane_map.drop_seen_through(
        lambda pts: seen_through(pts, near_depths, [K] * len(near_poses), near_poses, cfg.overrule_margin_m,
                                 cfg.overrule_rel_tol, cfg.overrule_min_views))
    assert wall_id in changed and removed == []
    after = plane_map.plane(wall_id).points
    assert in_window(after, 0.1).sum() == 0
    outside = ~in_window(before, -0.1)
    assert (~in_window(after, -0.1)).sum() == outside.sum()
    # the freed voxels belong to no plane any more
    assert (plane_map.owner_of(before[in_window(before, 0.1)]) == 0).all()


def test_the_support_reaches_as_far_as_the_top_edge_shows_unless_a_side_wall_stands_there():
    """The far wall at 6.5 m runs from x = -3 to 3 (the side walls). Given a measured extent of only
    [-1, 1] m along it and no side wall, its top edge widens that to the corners (within 30 cm: it
    runs 25 cm past them here, where the line still falls near the side walls' own top edges in the
    images); with the side wall x = -3 known and the extent's end 10 cm from it, that end stays."""
    fragment, colours, depths, poses = _fragment(6.5)
    views = prepare_colour_views(colours, [K] * len(colours), poses, 640)
    u = np.array([0.0, 1.0, 0.0])          # the wall's normal is -u; along it t = -x
    cfg = FarWallConfig()
    lo, hi = _edge_extent(views, depths, [K] * len(depths), u, 6.5, CEILING_M, -1.0, 1.0, 60.0, [], cfg)
    assert abs(lo + 3.0) < 0.3 and abs(hi - 3.0) < 0.3, (lo, hi)
    side = FragmentPlane(normal=np.array([1.0, 0.0, 0.0]), offset=3.0, points=np.zeros((0, 3), np.float32),
                         support=0)       # x = -3, that is t = 3
    lo, hi = _edge_extent(views, depths, [K] * len(depths), u, 6.5, CEILING_M, -1.0, 2.9, 60.0, [side], cfg)
    assert hi == 2.9 and abs(lo + 3.0) < 0.3, (lo, hi)


def test_a_mostly_inferred_wall_does_not_guide_the_stereo_of_later_fragments():
    """The mvs stereo fills a fragment's holes with the map's room planes (core.geometry.mvs_layout). A
    wall the far-wall search placed from afar is left out of them until measured points make up half of
    its support: else it would steer the later fragments' fills onto itself, and they would then count
    as measured where it stands."""
    from planarrecon_blender.core.config import ReconConfig, TrackConfig
    from planarrecon_blender.core.pipeline import Reconstructor
    from planarrecon_blender.core.track.plane_map import PlaneMap

    rng = np.random.default_rng(3)
    xs, zs = np.meshgrid(np.arange(0.0, 2.0, 0.02), np.arange(0.0, 2.0, 0.02))
    wall_pts = np.stack([xs.ravel(), np.full(xs.size, 4.0), zs.ravel()], 1) + rng.normal(0, 0.003, (xs.size, 3))
    xs, ys = np.meshgrid(np.arange(0.0, 2.0, 0.02), np.arange(0.0, 3.0, 0.02))
    floor_pts = np.stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)], 1) + rng.normal(0, 0.003, (xs.size, 3))
    rec = Reconstructor(ReconConfig(geometry="mvs"))
    rec.plane_map = PlaneMap(0.04, TrackConfig())
    rec.plane_map.integrate([
        FragmentPlane(np.array([0.0, 0.0, 1.0]), 0.0, floor_pts.astype(np.float32), len(floor_pts)),
        FragmentPlane(np.array([0.0, -1.0, 0.0]), 4.0, wall_pts.astype(np.float32), len(wall_pts),
                      inferred=np.ones(len(wall_pts), bool))], 0)
    assert {p.label for p in rec.plane_map.planes()} == {"floor", "wall"}
    normals = [tuple(np.round(n, 3)) for n, _ in rec._room_planes()]
    assert normals == [(0.0, 0.0, 1.0)]
    # measured over its whole extent, the wall is one of the room planes
    rec.plane_map.integrate([FragmentPlane(np.array([0.0, -1.0, 0.0]), 4.0, wall_pts.astype(np.float32),
                                           len(wall_pts))], 1)
    assert len(rec._room_planes()) == 2


def test_a_wall_the_stereo_left_empty_is_found_with_the_stereo_settings():
    """A uniform far wall 3.5 m away, well within the depth maps' range, that the stereo left as a hole
    (every pixel of it without depth). With ``for_stereo`` it is found by its top edge and supported by
    its hole rays between floor and ceiling, and the floor and ceiling stay as they were (a stereo hole
    in front of the wall may be furniture); the depth settings would extend them."""
    fragment, colours, depths, poses = _fragment(3.5, far_wall_hole=True)
    assert all(abs(float(p.normal @ [0.0, -1.0, 0.0])) < 0.9 for p in fragment)   # the stereo never saw it
    Ks = [K] * len(colours)
    planes, found = find_far_walls(fragment, [], colours, Ks, depths, Ks, poses, 0.04, FarWallConfig().for_stereo())
    assert len(found) == 1 and not found[0]["known"], found
    wall = planes[-1]
    assert float(wall.normal @ [0.0, -1.0, 0.0]) > 0.99 and abs(float(wall.offset) - 3.5) < 0.1, wall.offset
    assert wall.points[:, 2].min() < 0.3 and wall.points[:, 2].max() > CEILING_M - 0.3
    assert len(planes) == len(fragment) + 1 and all(p is q for p, q in zip(planes, fragment))  # levels as they were
    planes_depth, _ = find_far_walls(fragment, [], colours, Ks, depths, Ks, poses, 0.04, FarWallConfig())
    assert any(p is not q for p, q in zip(planes_depth, fragment))


def test_with_the_stereo_settings_a_known_wall_grows_only_when_it_was_inferred_too():
    """The far wall of the stereo test (a hole at 3.5 m) is already in the map as a 1 m x 1 m patch. With
    ``for_stereo`` that known wall is left as it is when it was measured (stereo points may be a few
    centimetres off); when the map marks it mostly inferred (found by its top edge before), it gains
    the hole rays across its width, on its plane."""
    from planarrecon_blender.core.planes import Plane

    fragment, colours, depths, poses = _fragment(3.5, far_wall_hole=True)
    xs, zs = np.meshgrid(np.arange(-0.5, 0.5, 0.04), np.arange(1.0, 2.0, 0.04))
    patch = np.stack([xs.ravel(), np.full(xs.size, 3.49), zs.ravel()], 1).astype(np.float32)
    known = Plane(id=7, normal=np.array([0.0, -1.0, 0.0]), offset=3.49, points=patch, support=float(len(patch)),
                  label="wall")
    Ks = [K] * len(colours)
    stereo = FarWallConfig().for_stereo()
    planes, found = find_far_walls(fragment, [known], colours, Ks, depths, Ks, poses, 0.04, stereo)
    assert found == [] and len(planes) == len(fragment)
    planes, found = find_far_walls(fragment, [known], colours, Ks, depths, Ks, poses, 0.04, stereo,
                                   inferred_map_ids=frozenset({7}))
    assert len(found) == 1 and found[0]["known"], found
    wall = planes[-1]
    assert np.all(np.abs(wall.points[:, 1] - 3.49) < 1e-3) and wall.inferred.all()
    assert wall.points[:, 0].max() - wall.points[:, 0].min() > 2.0
