"""Metric scale from the cameras' height above the floor (core/io/metric_scale.py)."""

import numpy as np
import pytest

from planarrecon_blender.core.io.metric_scale import scale_from_camera_height


def _room_points(units_per_m: float, rng: np.random.Generator, n: int = 3000) -> np.ndarray:
    """Points on a 4 x 3 x 2.5 m box room (floor z = 0), in units of 1/units_per_m metres."""
    u = rng.uniform(0, 1, size=(n, 3)) * [4.0, 3.0, 2.5]
    face = rng.integers(0, 4, size=n)
    u[face == 0, 2] = 0.0          # floor
    u[face == 1, 2] = 2.5          # ceiling
    u[face == 2, 0] = 0.0          # walls
    u[face == 3, 1] = 3.0
    return u * units_per_m


def test_scale_from_camera_height_recovers_the_unit():
    rng = np.random.default_rng(0)
    units_per_m = 7.3
    pts = _room_points(units_per_m, rng)
    cams = np.column_stack([rng.uniform(1, 3, 20), rng.uniform(1, 2, 20), rng.normal(1.5, 0.05, 20)]) * units_per_m
    # a few points below the floor (reflections, mismatches) must not move the floor
    pts = np.vstack([pts, [[1.0, 1.0, -3.0 * units_per_m]] * 10])
    scale, report = scale_from_camera_height(pts, cams, camera_height_m=1.5)
    assert scale * units_per_m == pytest.approx(1.0, rel=0.03)
    assert report["room_height_m"] == pytest.approx(2.5, rel=0.05)
    # the estimate follows the assumed height linearly
    scale_12, _ = scale_from_camera_height(pts, cams, camera_height_m=1.2)
    assert scale_12 / scale == pytest.approx(0.8, rel=1e-9)


def test_scale_from_camera_height_refuses_what_it_cannot_tell():
    rng = np.random.default_rng(1)
    cams = np.array([[1.0, 1.0, 1.5]])
    scale, report = scale_from_camera_height(_room_points(1.0, rng, n=20), cams)
    assert scale is None and "at least" in report["failed"]
    # cameras under every point (e.g. the world upside down): no floor below them
    pts = _room_points(1.0, rng) + [0, 0, 3.0]
    scale, report = scale_from_camera_height(pts, cams)
    assert scale is None and "not above" in report["failed"]
    with pytest.raises(ValueError):
        scale_from_camera_height(pts, cams, camera_height_m=0.0)
