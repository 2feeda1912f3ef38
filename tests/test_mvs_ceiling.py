"""The ceiling's height from the walls' top edges (core/geometry/mvs_ceiling.py), and the layout fill of
a ceiling strip whose rim is the walls' new fills (mvs_layout.layout_fills, ``second``)."""

import numpy as np

from planarrecon_blender.core.geometry.mvs_ceiling import CeilingEdgeConfig, ceiling_from_wall_tops

WALL_RGB = (200, 190, 180)
FLOOR_RGB = (120, 100, 80)
H, W, F = 240, 320, 230.0
K = np.array([[F, 0.0, W / 2], [0.0, F, H / 2], [0.0, 0.0, 1.0]])
# the room: floor z = 0, far wall y = 4, side walls x = +-3 (world n . X + d = 0, n towards the camera)
WALLS = [(np.array([0.0, -1.0, 0.0]), 4.0), (np.array([-1.0, 0.0, 0.0]), 3.0), (np.array([1.0, 0.0, 0.0]), 3.0)]


def _pose(x: float, yaw_deg: float) -> np.ndarray:
    """Camera at (x, 0, 1.5) looking level along +y turned by yaw_deg about z (OpenCV axes)."""
    a = np.radians(yaw_deg)
    fwd = np.array([np.sin(a), np.cos(a), 0.0])
    right = np.array([np.cos(a), -np.sin(a), 0.0])
    pose = np.eye(4)
    pose[:3, :3] = np.stack([right, [0.0, 0.0, -1.0], fwd], 1)
    pose[:3, 3] = [x, 0.0, 1.5]
    return pose


def _render(pose: np.ndarray, ceiling_m: float, ceiling_rgb) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(rgb (H, W, 3) uint8, world points (H*W, 3), plane index per pixel (0 floor, 1 ceiling, 2.. walls))."""
    v, u = np.meshgrid(np.arange(H) + 0.5, np.arange(W) + 0.5, indexing="ij")
    rays_c = np.linalg.inv(K) @ np.stack([u.ravel(), v.ravel(), np.ones(H * W)])
    rays_w = (pose[:3, :3] @ rays_c).T
    c = pose[:3, 3]
    planes = [(np.array([0.0, 0.0, 1.0]), 0.0), (np.array([0.0, 0.0, -1.0]), ceiling_m)] + WALLS
    t = np.full((len(planes), H * W), np.inf)
    for k, (n, d) in enumerate(planes):
        den = rays_w @ n
        tk = -(n @ c + d) / np.where(np.abs(den) > 1e-9, den, np.nan)
        t[k] = np.where(np.isfinite(tk) & (tk > 0), tk, np.inf)
    which = np.argmin(t, 0)
    points = c + rays_w * t[which, np.arange(H * W)][:, None]
    colours = np.array([FLOOR_RGB, ceiling_rgb] + [WALL_RGB] * len(WALLS), np.uint8)
    return colours[which].reshape(H, W, 3), points, which


def _scene(ceiling_m: float, ceiling_rgb):
    images, Ks, poses, points = {}, {}, {}, {}
    for i, (x, yaw) in enumerate([(-0.5, -10.0), (0.0, 0.0), (0.5, 12.0)]):
        poses[i] = _pose(x, yaw)
        images[i], pts, which = _render(poses[i], ceiling_m, ceiling_rgb)
        points[i] = pts[which >= 2]          # depth on the walls only (a textureless ceiling has none)
        Ks[i] = K
    return images, Ks, poses, points


def test_ceiling_height_from_the_walls_top_edges():
    """Uniform walls under a brighter uniform ceiling at 2.70 m: found within 2 cm."""
    images, Ks, poses, points = _scene(2.70, (235, 235, 235))
    height, stats = ceiling_from_wall_tops(WALLS, images, Ks, poses, points, CeilingEdgeConfig())
    assert height is not None, stats
    assert abs(height - 2.70) < 0.02, height
    assert stats["ceiling_walls"] >= 3


def test_no_ceiling_without_an_edge():
    """Ceiling and walls of one colour: no edge, no height (the layout then has no ceiling, as before)."""
    images, Ks, poses, points = _scene(2.70, WALL_RGB)
    height, _ = ceiling_from_wall_tops(WALLS, images, Ks, poses, points, CeilingEdgeConfig())
    assert height is None


def test_a_door_top_is_not_the_ceiling():
    """A dark door 1 m wide and 2.1 m high in the far wall (4 m wide seen, 6 m in all) and a dark picture
    band on a side wall: their tops are strong edges along less than half of their walls, so the median
    along each line ignores them and the ceiling at 2.70 m is found."""
    images, Ks, poses, points = _scene(2.70, (225, 225, 225))
    for i in images:
        _, pts, which = _render(poses[i], 2.70, (225, 225, 225))
        door = (which == 2) & (np.abs(pts[:, 0] - 0.3) < 0.5) & (pts[:, 2] < 2.1)
        picture = (which == 3) & (pts[:, 1] > 1.0) & (pts[:, 1] < 2.0) & (pts[:, 2] > 1.2) & (pts[:, 2] < 2.2)
        images[i].reshape(-1, 3)[door | picture] = (60, 40, 30)
    height, stats = ceiling_from_wall_tops(WALLS, images, Ks, poses, points, CeilingEdgeConfig())
    assert height is not None and abs(height - 2.70) < 0.02, (height, stats)


def test_furniture_tops_near_eye_height_are_not_searched():
    """An edge all along the walls 0.45 m above the cameras (the top of furniture seen against them, or
    a low band) is below the search range; with no other edge there is no ceiling."""
    images, Ks, poses, points = _scene(1.95, (235, 235, 235))
    height, _ = ceiling_from_wall_tops(WALLS, images, Ks, poses, points, CeilingEdgeConfig())
    assert height is None
    assert ceiling_from_wall_tops(WALLS, images, Ks, poses, points, CeilingEdgeConfig(min_above_camera_m=0.3))[0] \
        is not None


def test_an_edge_at_door_height_over_the_floor_is_not_searched():
    """Cameras at 1.5 m and an edge all along the walls at 2.20 m (the walls' colour changes there,
    like the tops of a row of wardrobes): within the range above the cameras, but under the 2.25 m a
    room is high at least. With the layout's floor the search starts above it and finds no ceiling;
    without a floor it takes the edge."""
    images, Ks, poses, points = _scene(2.20, (235, 235, 235))
    assert ceiling_from_wall_tops(WALLS, images, Ks, poses, points, CeilingEdgeConfig(), floor_z_m=0.0)[0] is None
    height, _ = ceiling_from_wall_tops(WALLS, images, Ks, poses, points, CeilingEdgeConfig())
    assert height is not None and abs(height - 2.20) < 0.02, height
    # a real ceiling above the bound is still found with the floor known
    images, Ks, poses, points = _scene(2.70, (235, 235, 235))
    height, _ = ceiling_from_wall_tops(WALLS, images, Ks, poses, points, CeilingEdgeConfig(), floor_z_m=0.0)
    assert height is not None and abs(height - 2.70) < 0.02, height


def test_walls_that_agree_give_the_ceiling_the_average_misses():
    """A furniture front 3 m away that the layout took for a wall (its "top edge" at 2.40 m projects onto
    the far wall's real top edge) is counted in every keyframe and pulls the average over all walls at
    the ceiling's 2.70 m below the contrast needed (raised here to 60 so that one such front is
    enough). The three real walls' own curves agree on 2.70 m, and that wins; the front with a single
    real wall gives no ceiling (two walls, two heights)."""
    images, Ks, poses, points = _scene(2.70, (215, 215, 215))
    xs, zs = np.meshgrid(np.linspace(-1.0, 1.0, 20), np.linspace(0.1, 1.0, 10))
    front = np.stack([xs.ravel(), np.full(xs.size, 3.0), zs.ravel()], 1)
    for i in points:
        points[i] = np.concatenate([points[i], front])
    phantom = (np.array([0.0, -1.0, 0.0]), 3.0)
    cfg = CeilingEdgeConfig(min_contrast=60.0)

    height, stats = ceiling_from_wall_tops(WALLS + [phantom], images, Ks, poses, points, cfg)
    assert stats["ceiling_contrast"] < 60.0, stats     # the average alone has no clear peak
    assert stats["ceiling_agreeing_walls"], stats
    assert height is not None and abs(height - 2.70) < 0.02, (height, stats)

    assert ceiling_from_wall_tops(WALLS[:1] + [phantom], images, Ks, poses, points, cfg)[0] is None
    assert ceiling_from_wall_tops(WALLS + [phantom], images, Ks, poses, points,
                                  CeilingEdgeConfig(min_contrast=60.0, min_agreeing=99))[0] is None


def test_the_best_seen_wall_outweighs_a_far_wall_placed_too_far():
    """The layout placed the far wall (truly at y = 4) at y = 5 from a few depths. Its line at 3.00 m
    projects onto the real ceiling edge at 2.70 m (from the cameras at 1.5 m: 1.5 / 5 = 1.2 / 4), so its
    own curve steps at 3.00, the highest clear step of the average, where the side walls' lines lie on
    the ceiling. The side walls, seen by thousands of depths, step at 2.70 and win; without the rule
    (dominance out of reach) the average's 3.00 stays."""
    images, Ks, poses, points = _scene(2.70, (235, 235, 235))
    xs, zs = np.meshgrid(np.linspace(-1.0, 1.0, 10), np.linspace(0.2, 1.0, 5))
    far = np.stack([xs.ravel(), np.full(xs.size, 5.0), zs.ravel()], 1)    # 50 depths on the misplaced wall
    for i in points:
        points[i] = np.concatenate([points[i][np.abs(points[i][:, 1] - 4.0) > 0.05], far])
    walls = [(np.array([0.0, -1.0, 0.0]), 5.0)] + WALLS[1:]

    height, stats = ceiling_from_wall_tops(walls, images, Ks, poses, points, CeilingEdgeConfig(dominance=1e9))
    assert height is not None and abs(height - 3.00) < 0.03, (height, stats)
    height, stats = ceiling_from_wall_tops(walls, images, Ks, poses, points, CeilingEdgeConfig())
    assert stats["ceiling_dominant_wall"], stats
    assert height is not None and abs(height - 2.70) < 0.02, (height, stats)


def test_layout_fills_the_ceiling_strip_after_the_walls():
    """A far wall and the ceiling strip above it, one hole of one uniform region with no depth but a
    floor line: the wall takes the wall part (its rim: the floor's depths at its foot). The ceiling part's
    rim is the wall part: with the ceiling tested second it has the wall's new fill for support and is
    filled; tested together with the wall it has no depth on its rim and stays a hole."""
    from planarrecon_blender.core.geometry.mvs_layout import layout_fills
    from planarrecon_blender.core.geometry.mvs_planar import NeighbourView, PlanarFillConfig

    pose = _pose(0.0, 0.0)
    rgb, pts, which = _render(pose, 2.70, (235, 235, 235))
    rgb[:] = WALL_RGB                                      # one uniform region: walls and ceiling alike
    rgb.reshape(-1, 3)[which == 0] = FLOOR_RGB
    z_cam = ((pts - pose[:3, 3]) @ pose[:3, :3])[:, 2]
    depth = np.where(which == 0, z_cam, 0.0).reshape(H, W).astype(np.float32)   # stereo on the floor only
    labels = np.where(which == 0, 0, 1).reshape(H, W).astype(np.int32)
    v, u = np.meshgrid(np.arange(H) + 0.5, np.arange(W) + 0.5, indexing="ij")
    rays = np.linalg.inv(K) @ np.stack([u.ravel(), v.ravel(), np.ones(H * W)])
    src_from_ref = np.eye(4)
    src_from_ref[0, 3] = -0.05
    views = [NeighbourView(rgb.astype(np.float32), np.zeros((H, W), np.float32), K, src_from_ref,
                           np.ones(3, np.float32))]
    planes = WALLS + [(np.array([0.0, 0.0, -1.0]), 2.70)]
    ceiling = len(planes) - 1
    filled = {}
    for second in ((), (ceiling,)):
        fills, _ = layout_fills(depth, labels, [], rgb, rays, views, pose, planes, PlanarFillConfig(),
                                min_depth_m=0.3, max_depth_m=8.0, second=second)
        on_ceiling = [f for f in fills if f.normal_cam @ (pose[:3, :3].T @ np.array([0.0, 0.0, 1.0])) < -0.9]
        filled[second] = (sum(len(f.pixels) for f in fills), np.concatenate([f.pixels for f in on_ceiling])
                          if on_ceiling else np.zeros(0, int))
    assert filled[()][0] > 1000 and len(filled[()][1]) == 0          # the walls, not the ceiling
    ceiling_px = filled[(ceiling,)][1]
    assert len(ceiling_px) > 500
    assert np.mean(which[ceiling_px] == 1) > 0.95                    # and those pixels are the ceiling's


def test_nan_median_is_numpys_nanmedian():
    """The sort-based median over valid values gives np.nanmedian's numbers, all-NaN slices NaN."""
    import warnings

    from planarrecon_blender.core.geometry.mvs_ceiling import nan_median

    rng = np.random.default_rng(0)
    for shape, axis, dtype in [((9, 31, 40, 3), 2, np.float32), ((50, 7), 1, np.float64), ((6, 5), 0, np.float32)]:
        a = (rng.normal(size=shape) * 50).astype(dtype)
        a[rng.random(shape) < 0.4] = np.nan
        a[0] = np.nan
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            expected = np.nanmedian(a, axis=axis)
        got = nan_median(a, axis)
        assert got.dtype == expected.dtype and got.shape == expected.shape
        assert np.array_equal(got, expected, equal_nan=True)


def test_a_wall_that_never_saw_the_average_height_does_not_gainsay_it():
    """The rule of the best-seen wall on curves: a near wall (10 000 depths) steps at height index 10
    (a band, or a wardrobe's top) and a far one (300 depths) at 40. When the near wall's line at 40 was
    in view (counted) and flat, it wins; when its line was never in view that high, the far wall's 40
    stays."""
    from planarrecon_blender.core.geometry.mvs_ceiling import _dominant_wall_peak

    cfg = CeilingEdgeConfig()
    Z = 60
    near, far = np.full(Z, 2.0), np.full(Z, 2.0)
    near[10], far[40] = 80.0, 60.0
    count_far = np.ones(Z)
    depths = np.array([10000.0, 300.0])
    seen_high = np.ones(Z)
    assert _dominant_wall_peak(40, np.stack([near, far]), np.stack([seen_high, count_far]), depths, cfg) == 10
    seen_low = np.where(np.arange(Z) <= 20, 1.0, 0.0)
    assert _dominant_wall_peak(40, np.stack([near * seen_low, far]), np.stack([seen_low, count_far]), depths,
                               cfg) is None
    # the far wall's depths within a quarter of the near wall's: no dominance
    assert _dominant_wall_peak(40, np.stack([near, far]), np.stack([seen_high, count_far]),
                               np.array([1000.0, 300.0]), cfg) is None
