"""The corner-gap metric of the meshes (core/eval/corners.py)."""

import numpy as np
import pytest

from planarrecon_blender.core.eval.corners import corner_gaps


def _quad(corners) -> tuple[np.ndarray, np.ndarray]:
    v = np.asarray(corners, float)
    return v, np.array([[0, 1, 2], [0, 2, 3]])


def _mesh(quads) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    vertices, faces, labels = [], [], []
    for pid, (v, f) in enumerate(quads, start=1):
        faces.append(f + sum(len(x) for x in vertices))
        vertices.append(v)
        labels.append(np.full(len(f), pid))
    return np.concatenate(vertices), np.concatenate(faces), np.concatenate(labels)


FLOOR = _quad([[0, 0, 0], [4, 0, 0], [4, 3, 0], [0, 3, 0]])


def _wall(bottom_z: float, y: float = 0.0):
    return _quad([[0, y, bottom_z], [4, y, bottom_z], [4, y, 2.5], [0, y, 2.5]])


def test_a_wall_on_the_floor_meets_it_without_a_gap():
    result = corner_gaps(*_mesh([FLOOR, _wall(0.0)]))
    assert result["pairs"] == 1 and result["gaps"] == 0 and result["gap_area_m2"] == 0.0


def test_a_wall_that_stops_above_the_floor_leaves_a_gap_of_that_height():
    result = corner_gaps(*_mesh([FLOOR, _wall(0.12)]))
    assert result["pairs"] == 1 and result["gaps"] == 1
    (a, b, length, gap), = result["gaps_list"]
    assert (a, b) == (1, 2) and gap == pytest.approx(0.12, abs=1e-6) and length == pytest.approx(4.0, abs=0.11)
    assert result["gap_area_m2"] == pytest.approx(4.0 * 0.12, rel=0.05)


def test_a_floor_that_runs_through_the_wall_counts_as_a_gap_too():
    """The wall stands 8 cm inside the floor's edge: the floor pokes through it."""
    result = corner_gaps(*_mesh([FLOOR, _wall(0.0, y=0.08)]))
    assert result["gaps"] == 1 and result["gaps_list"][0][3] == pytest.approx(0.08, abs=1e-6)


def test_far_apart_or_parallel_planes_are_no_pair():
    ceiling = _quad([[0, 0, 2.5], [4, 0, 2.5], [4, 3, 2.5], [0, 3, 2.5]])
    far_wall = _quad([[0, 9, 0], [4, 9, 0], [4, 9, 2.5], [0, 9, 2.5]])        # 6 m beyond the floor's edge
    assert corner_gaps(*_mesh([FLOOR, ceiling]))["pairs"] == 0
    assert corner_gaps(*_mesh([FLOOR, far_wall]))["pairs"] == 0
    small = _quad([[0, 0, 0], [0.5, 0, 0], [0.5, 0, 0.5], [0, 0, 0.5]])      # 0.25 m2 < min_area_m2
    assert corner_gaps(*_mesh([FLOOR, small]))["pairs"] == 0
