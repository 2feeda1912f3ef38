"""Wall offsets from their floor edges (core/detect/edge_refine.py) on analytic renders."""

import numpy as np
import pytest

from planarrecon_blender.core.config import EdgeRefineConfig
from planarrecon_blender.core.detect.edge_refine import prepare_colour_views, refine_wall_offsets

from .scenes import fragment_plane_on, intrinsics, look_at, render, room_scene

W, H = 320, 240


def _views(quads, n_views: int = 7):
    """Keyframes walking 0.6 m sideways, 2.8 m in front of the back wall (y = 3), looking at it and at
    the floor in front of it."""
    K = intrinsics(W, H)
    poses = [look_at(np.array([1.7 + x, 0.2, 1.3]), np.array([1.9 + x, 3.0, 0.9]))
             for x in np.linspace(0.0, 0.6, n_views)]
    colors = [render(quads, K, p, W, H)[0] for p in poses]
    return prepare_colour_views(colors, [K] * n_views, poses, max_width_px=640)


def _face(quads, axis: int, sign: float, at: float):
    return next(q for q in quads if q.normal[axis] * sign > 0.99 and abs(q.origin[axis] - at) < 0.01)


def _scene(seed: int = 3):
    quads = room_scene(seed=seed, table=False, textureless_walls=True)
    return quads, _face(quads, 1, -1.0, 3.0), _face(quads, 2, 1.0, 0.0)   # back wall (normal -y), floor


@pytest.mark.parametrize("shift_m", [0.15, -0.2, 0.1, -0.3])
def test_a_textureless_wall_placed_off_moves_to_its_floor_edge(shift_m):
    quads, wall, floor = _scene()
    rng = np.random.default_rng(0)
    planes = [fragment_plane_on(wall, shift_m, rng), fragment_plane_on(floor, 0.0, rng)]
    (moved, floor_out), (report, floor_report) = refine_wall_offsets(planes, _views(quads), EdgeRefineConfig())
    assert report.lines == 1                                 # the floor edge (the ceiling is out of view)
    assert abs(moved.offset - wall.offset) < 0.02, (moved.offset, wall.offset, report)
    assert report.contrast_after > report.contrast_before
    assert np.allclose(moved.points.astype(float) @ wall.normal + wall.offset, 0.0, atol=0.025)
    assert floor_out is planes[1] and floor_report.shift_m == 0.0     # floors are not walls


@pytest.mark.parametrize("shift_m", [0.04, -0.07])
def test_a_wall_a_few_centimetres_off_is_never_moved_away(shift_m):
    """Its edge still lies within a few pixels of the projected line: the contrast there is most of the
    peak's, below min_ratio of it, so the wall stays (or moves towards its surface)."""
    quads, wall, floor = _scene()
    rng = np.random.default_rng(2)
    planes = [fragment_plane_on(wall, shift_m, rng), fragment_plane_on(floor, 0.0, rng)]
    (moved, _), _ = refine_wall_offsets(planes, _views(quads), EdgeRefineConfig())
    assert abs(moved.offset - wall.offset) <= abs(shift_m) + 1e-6


def test_a_wall_at_its_edge_stays():
    quads, wall, floor = _scene(seed=4)
    rng = np.random.default_rng(1)
    planes = [fragment_plane_on(wall, 0.0, rng), fragment_plane_on(floor, 0.0, rng)]
    (moved, _), (report, _) = refine_wall_offsets(planes, _views(quads), EdgeRefineConfig())
    assert abs(moved.offset - wall.offset) < 0.01, report
    assert report.contrast_before >= EdgeRefineConfig().min_contrast   # the edge is there, and already met


def test_no_colour_step_no_move():
    """A floor of the wall's own colour shows no edge: the wall keeps its offset."""
    quads, wall, floor = _scene()
    floor.texture = np.broadcast_to(wall.texture[0, 0], floor.texture.shape).copy()
    rng = np.random.default_rng(0)
    planes = [fragment_plane_on(wall, 0.15, rng), fragment_plane_on(floor, 0.0, rng)]
    (moved, _), (report, _) = refine_wall_offsets(planes, _views(quads), EdgeRefineConfig())
    assert moved is planes[0] and report.shift_m == 0.0


def test_without_a_floor_or_when_skipped_the_wall_stays():
    quads, wall, floor = _scene()
    rng = np.random.default_rng(0)
    off = fragment_plane_on(wall, 0.15, rng)
    views = _views(quads)
    (alone,), (report,) = refine_wall_offsets([off], views, EdgeRefineConfig())
    assert alone is off and report.lines == 0
    planes = [off, fragment_plane_on(floor, 0.0, rng)]
    (skipped, _), _ = refine_wall_offsets(planes, views, EdgeRefineConfig(), skip=[True, False])
    assert skipped is off


def _far_views(quads, distance_m: float, n_views: int = 7):
    """640 x 480 keyframes walking 0.6 m sideways at distance_m from the back wall (y = 5), looking
    level at it: its floor and ceiling edges are both in view."""
    w, h = 640, 480
    K = intrinsics(w, h)
    poses = [look_at(np.array([1.7 + x, 5.0 - distance_m, 1.3]), np.array([1.7 + x, 5.0, 1.2]))
             for x in np.linspace(0.0, 0.6, n_views)]
    colors = [render(quads, K, p, w, h)[0] for p in poses]
    return prepare_colour_views(colors, [K] * n_views, poses, max_width_px=640)


def _far_scene(seed: int = 3):
    quads = room_scene(seed=seed, size=(4.0, 5.0, 2.5), table=False, textureless_walls=True)
    return quads, _face(quads, 1, -1.0, 5.0), _face(quads, 2, 1.0, 0.0), _face(quads, 2, -1.0, 2.5)


def test_a_far_wall_beyond_the_search_range_moves_to_its_ceiling_edge():
    """4.6 m away, a wall 42 cm in front of itself (more than search_m) moves by its ceiling edge:
    there its edges move by a few pixels per decimetre."""
    quads, wall, floor, ceiling = _far_scene()
    rng = np.random.default_rng(0)
    config = EdgeRefineConfig()
    planes = [fragment_plane_on(wall, 0.42, rng), fragment_plane_on(floor, 0.0, rng),
              fragment_plane_on(ceiling, 0.0, rng)]
    (moved, _, _), (report, _, _) = refine_wall_offsets(planes, _far_views(quads, 4.6), config)
    assert 0.42 > config.search_m
    assert report.px_per_m * config.search_m < config.search_px, report      # far enough for the wider search
    assert abs(moved.offset - wall.offset) < 0.04, (moved.offset, wall.offset, report)   # 1 px = 3 cm
    # without a ceiling the floor edge alone does not reach that far: the wall stays
    views = _far_views(quads, 4.6)
    (alone, _), _ = refine_wall_offsets(planes[:2], views, config)
    assert alone is planes[0]


def test_a_near_wall_is_never_searched_beyond_the_range():
    """1.6 m away the edges move by many pixels per decimetre: a wall 42 cm off is left alone (its
    stereo would not be that far off; a step that far is something else)."""
    quads, wall, floor, ceiling = _far_scene()
    rng = np.random.default_rng(1)
    planes = [fragment_plane_on(wall, 0.42, rng), fragment_plane_on(floor, 0.0, rng),
              fragment_plane_on(ceiling, 0.0, rng)]
    (moved, _, _), (report, _, _) = refine_wall_offsets(planes, _far_views(quads, 1.6), EdgeRefineConfig())
    assert moved is planes[0], report


@pytest.mark.parametrize("lift_m", [0.05, -0.06])
def test_a_ceiling_a_few_centimetres_off_moves_to_the_walls_top_edge(lift_m):
    """The ceiling's height from stereo is off by 5-6 cm: the back wall's top edge puts it right, and the
    wall (placed right) is not pulled off by the wrong height. A ceiling at its height stays."""
    quads, wall, floor, ceiling = _far_scene()
    rng = np.random.default_rng(3)
    views = _far_views(quads, 3.5)
    planes = [fragment_plane_on(wall, 0.0, rng), fragment_plane_on(floor, 0.0, rng),
              fragment_plane_on(ceiling, -lift_m, rng)]                  # along the ceiling's normal (down)
    (moved_wall, _, moved_ceiling), (_, _, ceiling_report) = refine_wall_offsets(planes, views, EdgeRefineConfig())
    height = float(np.median(moved_ceiling.points[:, 2]))
    assert abs(height - 2.5) < 0.015, (height, ceiling_report)
    assert abs(moved_ceiling.offset - ceiling.offset) < 0.015 and abs(ceiling_report.shift_m + lift_m) < 0.015
    assert abs(moved_wall.offset - wall.offset) < 0.03
    # searched nowhere (ceiling_search_m = 0) the ceiling keeps its height
    (_, _, kept), _ = refine_wall_offsets(planes, views, EdgeRefineConfig(ceiling_search_m=0.0))
    assert kept is planes[2]
    # at its height it stays
    planes[2] = fragment_plane_on(ceiling, 0.0, rng)
    (_, _, same), (_, _, report) = refine_wall_offsets(planes, views, EdgeRefineConfig())
    assert same is planes[2] and report.shift_m == 0.0
