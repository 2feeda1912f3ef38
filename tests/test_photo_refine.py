"""Photometric refinement of plane offsets (core/detect/photo_refine.py) on analytic renders."""

import numpy as np
import pytest

from planarrecon_blender.core.config import PhotoRefineConfig
from planarrecon_blender.core.detect.photo_refine import prepare_views, refine_plane_offsets

from .scenes import fragment_plane_on, intrinsics, look_at, render, room_scene

W, H = 320, 240


def _views(quads, n_views: int = 7):
    """Keyframes walking 0.6 m sideways, 3 m in front of the back wall (y = 3), looking at it."""
    K = intrinsics(W, H)
    poses = [look_at(np.array([1.7 + x, 0.2, 1.3]), np.array([1.9 + x, 3.0, 1.1]))
             for x in np.linspace(0.0, 0.6, n_views)]
    colors = [render(quads, K, p, W, H)[0] for p in poses]
    return prepare_views(colors, [K] * n_views, poses, max_width_px=640)


def _back_wall(quads):
    return next(q for q in quads if abs(q.normal[1]) > 0.99 and q.origin[1] > 2.9)


@pytest.mark.parametrize("shift_m", [0.15, -0.22, 0.06])
def test_a_wall_placed_off_moves_back_onto_its_surface(shift_m):
    quads = room_scene(seed=3, table=False)
    wall = _back_wall(quads)
    plane = fragment_plane_on(wall, shift_m, np.random.default_rng(0))
    (moved,), (report,) = refine_plane_offsets([plane], _views(quads), PhotoRefineConfig())
    assert report.points >= 100
    assert abs(moved.offset - wall.offset) < 0.015, (moved.offset, wall.offset, report)
    assert report.cost_after < report.cost_before
    # the support points moved with the plane: they lie on it again
    assert np.abs(moved.points @ moved.normal + moved.offset).max() < 0.02
    assert np.allclose(np.abs(moved.points.astype(float) @ wall.normal + wall.offset), 0.0, atol=0.02)


def test_a_wall_in_the_right_place_stays():
    quads = room_scene(seed=4, table=False)
    wall = _back_wall(quads)
    plane = fragment_plane_on(wall, 0.0, np.random.default_rng(1))
    (moved,), (report,) = refine_plane_offsets([plane], _views(quads), PhotoRefineConfig())
    assert abs(moved.offset - wall.offset) < 0.01
    assert report.points >= 100


def test_a_textureless_wall_keeps_its_offset():
    """No texture, no evidence: the offset the stereo and layout gave stays (not a random move)."""
    quads = room_scene(seed=3, table=False, textureless_walls=True)
    wall = _back_wall(quads)
    plane = fragment_plane_on(wall, 0.15, np.random.default_rng(0))
    (moved,), (report,) = refine_plane_offsets([plane], _views(quads), PhotoRefineConfig())
    assert moved is plane
    assert report.shift_m == 0.0 and report.points == 0


def test_a_plane_no_other_keyframe_sees_is_kept():
    quads = room_scene(seed=3, table=False)
    wall = _back_wall(quads)
    plane = fragment_plane_on(wall, 0.15, np.random.default_rng(0))
    (moved,), (report,) = refine_plane_offsets([plane], _views(quads, n_views=1), PhotoRefineConfig())
    assert moved is plane and report.shift_m == 0.0


def _picture_in_front(quads, wall, gap_m: float, rng):
    """A textured 1.4 x 1.0 m board gap_m in front of the wall (parallel to it)."""
    from .scenes import Quad, noise_texture

    origin = wall.origin + 1.2 * wall.u_axis + 0.8 * wall.v_axis + gap_m * wall.normal
    return quads + [Quad(len(quads) + 1, origin, wall.u_axis.copy(), wall.v_axis.copy(), 1.4, 1.0,
                         noise_texture(1.4, 1.0, rng))]


@pytest.mark.parametrize("share", [0.5, 0.0])
def test_a_textureless_wall_is_not_pulled_onto_a_board_in_front_of_it(share):
    """The few textured points of a uniform wall are a board 30 cm in front of it: the wall stays; without
    the textured-share rule it would jump onto the board."""
    rng = np.random.default_rng(5)
    quads = room_scene(seed=3, table=False, textureless_walls=True)
    wall = _back_wall(quads)
    quads = _picture_in_front(quads, wall, 0.3, rng)
    plane = fragment_plane_on(wall, 0.0, np.random.default_rng(0), n_points=4000)
    config = PhotoRefineConfig(min_textured_share=share)
    (moved,), (report,) = refine_plane_offsets([plane], _views(quads), config)
    if share > 0:
        assert moved is plane and report.shift_m == 0.0
    else:
        assert abs(moved.offset - (wall.offset - 0.3)) < 0.03, report
