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


def _striped(quad, band_m: float):
    """The quad with horizontal bands of two colours band_m high: a wall with a colour step at every
    height."""
    import dataclasses

    h, w = quad.texture.shape[:2]
    up_is_v = abs(quad.v_axis[2]) > 0.9
    n, size = (h, quad.size_v) if up_is_v else (w, quad.size_u)
    band = (np.arange(n) / n * size / band_m).astype(int) % 2
    colour = np.where(band[:, None] == 1, np.array([200, 190, 170]), np.array([70, 80, 90])).astype(np.uint8)
    texture = colour[:, None, :] if up_is_v else colour[None, :, :]
    return dataclasses.replace(quad, texture=np.ascontiguousarray(np.broadcast_to(texture, (h, w, 3))))


def test_walls_that_rest_on_their_texture_vote_for_the_ceiling_when_striped_walls_hide_its_edge():
    """Side walls striped every 6 cm have steps at every height, so the walls' summed top-edge curve
    shows no clear step. The back wall's offset rests on its own texture (the caller's skip): its own
    curve has a clear step at the true height, and it wins; so it does as the best-supported wall with
    a clear step when no wall is known to be textured."""
    quads = room_scene(seed=3, size=(4.0, 5.0, 2.5), table=False, textureless_walls=False)
    sides = (_face(quads, 0, 1.0, 0.0), _face(quads, 0, -1.0, 4.0))
    quads = [_striped(q, 0.06) if any(q is s for s in sides) else q for q in quads]
    back, left, right = _face(quads, 1, -1.0, 5.0), _face(quads, 0, 1.0, 0.0), _face(quads, 0, -1.0, 4.0)
    floor, ceiling = _face(quads, 2, 1.0, 0.0), _face(quads, 2, -1.0, 2.5)
    views = _far_views(quads, 3.5)
    rng = np.random.default_rng(3)
    planes = [fragment_plane_on(q, 0.0, rng) for q in (back, left, right, floor)] + \
        [fragment_plane_on(ceiling, 0.06, rng)]                       # 6 cm below the true 2.5 m
    # the striped walls have no clear step of their own, so the back wall decides: by its texture
    # (the caller's skip), or, without one, as the best-supported wall with a clear step
    (*_, moved), (*_, report) = refine_wall_offsets(planes, views, EdgeRefineConfig(),
                                                   skip=[True, True, True, False, False])
    assert abs(float(np.median(moved.points[:, 2])) - 2.5) < 0.015, report
    (*_, moved), (*_, report) = refine_wall_offsets(planes, views, EdgeRefineConfig())
    assert abs(float(np.median(moved.points[:, 2])) - 2.5) < 0.015, report


def test_textured_walls_vote_takes_the_weighted_median_of_clear_steps():
    from planarrecon_blender.core.detect.edge_refine import textured_walls_vote

    config = EdgeRefineConfig()
    heights = 2.4 + 0.01 * np.arange(31)                             # current height 2.55 at index 15
    count = np.full(31, 5.0)

    def wall(peak: int, contrast: float, base: float = 10.0):
        c = np.full(31, base)
        c[peak] = contrast
        return c * count, count

    big, small, noisy = wall(20, 90.0), wall(8, 80.0), wall(3, 30.0, base=20.0)   # noisy: 1.5 x its median
    # the big wall's vote outweighs the small one's; the noisy one does not vote
    assert textured_walls_vote(heights, [big, small, noisy], [5000, 1000, 9000], 15, config) == pytest.approx(2.6)
    assert textured_walls_vote(heights, [big, small], [1000, 5000], 15, config) == pytest.approx(2.48)
    assert textured_walls_vote(heights, [noisy], [9000], 15, config) is None
    # a step at the end of the range, or too weak, does not vote
    assert textured_walls_vote(heights, [wall(30, 90.0)], [5000], 15, config) is None
    assert textured_walls_vote(heights, [wall(20, 20.0, base=2.0)], [5000], 15, config) is None
    # at the current height the textured walls together show nearly as strong a step: no move
    at_current = wall(15, 100.0, base=40.0)                            # 2.5 x its median: no vote of its own
    assert textured_walls_vote(heights, [big, at_current], [5000, 5000], 15, config) is None
    assert textured_walls_vote(heights, [big, wall(15, 30.0, base=20.0)], [5000, 5000], 15, config) == pytest.approx(2.6)


def test_the_best_supported_wall_with_a_clear_step_gives_the_ceiling():
    """Walls placed off their offsets see the ceiling edge at wrong heights: when the sum shows no
    clear step, the wall with the most points among those with a clear step of their own decides,
    unless its own curve at the current height is nearly as strong."""
    from planarrecon_blender.core.detect.edge_refine import best_supported_wall_height

    config = EdgeRefineConfig()
    heights = 2.4 + 0.01 * np.arange(31)                             # current height 2.55 at index 15
    count = np.full(31, 5.0)

    def wall(peak: int, contrast: float, base: float = 10.0, at_current: float | None = None):
        c = np.full(31, base)
        c[peak] = contrast
        if at_current is not None:
            c[15] = at_current
        return c * count, count

    near, far, blurred = wall(20, 70.0), wall(8, 90.0), wall(3, 30.0, base=20.0)   # blurred: 1.5 x its median
    # the wall with the most points wins, whatever its contrast; one without a clear step never does
    assert best_supported_wall_height(heights, [near, far, blurred], [5000, 2000, 9000], 15, config) == pytest.approx(2.6)
    assert best_supported_wall_height(heights, [near, far], [2000, 5000], 15, config) == pytest.approx(2.48)
    assert best_supported_wall_height(heights, [blurred], [9000], 15, config) is None
    # its own step at the current height is more than 1 / ceiling_min_gain of the peak: no move
    assert best_supported_wall_height(heights, [wall(20, 70.0, at_current=50.0)], [5000], 15, config) is None
    assert best_supported_wall_height(heights, [wall(20, 70.0, at_current=40.0)], [5000], 15, config) == pytest.approx(2.6)
    # unseen walls (no counts) are skipped
    assert best_supported_wall_height(heights, [(np.zeros(31), np.zeros(31))], [5000], 15, config) is None


def test_the_ceiling_stays_where_the_best_supported_wall_steps_even_if_a_small_textured_wall_votes():
    """The walls' sum peaks at the current height but not clearly; a small textured plane (a piece
    of furniture) steps 9 cm lower. The large wall steps at the current height too, so the ceiling
    stays; without the large wall the textured plane's vote moves it."""
    from planarrecon_blender.core.detect.edge_refine import ceiling_height_from_curves

    config = EdgeRefineConfig()
    heights = 2.8 + 0.01 * np.arange(31)                             # current height 2.95 at index 15
    count = np.full(31, 5.0)

    def wall(peak: int, contrast: float, base: float = 10.0):
        c = np.full(31, base)
        c[peak - 1:peak + 2] = [0.6 * contrast, contrast, 0.6 * contrast]
        return c * count, count

    large, small = wall(15, 80.0), wall(6, 60.0)
    flat = (np.full(31, 38.0) * count, count)                        # a uniform wall: no step of its own
    curves, n_points = [large, small, flat], [5000, 240, 3000]
    assert ceiling_height_from_curves(heights, curves, n_points, [False, True, False], 15, config) is None
    assert ceiling_height_from_curves(heights, [small, flat], [240, 3000], [True, False], 15, config) == \
        pytest.approx(2.86)
    # the large wall stepping elsewhere: it decides (the small one is outvoted by support, not texture)
    moved = [wall(21, 80.0), small, flat]
    assert ceiling_height_from_curves(heights, moved, n_points, [False, False, False], 15, config) == \
        pytest.approx(3.01)
