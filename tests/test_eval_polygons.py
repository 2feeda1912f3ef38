"""The large-plane report: is each GT plane > 0.25 m^2 one predicted polygon of <= 16 vertices?"""

from __future__ import annotations

import numpy as np

from planarrecon_blender.core.eval.metrics import sample_surface
from planarrecon_blender.core.eval.polygons import large_plane_report, polygon_stats


def quad(x0, x1, y0, y1, z=0.0):
    v = np.array([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]], float)
    return v, np.array([[0, 1, 2], [0, 2, 3]])


def mesh(*parts):
    """parts: (vertices, faces, label) -> one labelled mesh."""
    vs, fs, ls, base = [], [], [], 0
    for v, f, label in parts:
        vs.append(v)
        fs.append(f + base)
        ls.append(np.full(len(f), label))
        base += len(v)
    return np.vstack(vs), np.vstack(fs), np.concatenate(ls)


def fan(n_vertices, radius=0.6):
    """A convex n-gon in z = 0 as a triangle fan (no centre vertex)."""
    a = np.linspace(0, 2 * np.pi, n_vertices, endpoint=False)
    v = np.stack([radius * np.cos(a), radius * np.sin(a), np.zeros(n_vertices)], 1)
    f = np.array([[0, i, i + 1] for i in range(1, n_vertices - 1)])
    return v, f


def samples(v, f, labels):
    return sample_surface(v, f, labels, 40_000.0, 0.02, 0)


def test_polygon_stats_counts_pieces_and_distinct_corners():
    a = quad(0, 1, 0, 1)
    b = quad(2, 3, 0, 1)
    v, f, lab = mesh((*a, 7), (*b, 7), (*quad(0, 1, 2, 3), 9))
    stats = polygon_stats(v, f, lab)
    assert stats[7] == (2, 8, 4)
    assert stats[9] == (1, 4, 4)
    # the same quad with every triangle's corners duplicated still has 4 corners and is one piece
    tri = v[f[lab == 9]].reshape(-1, 3)
    stats_dup = polygon_stats(tri, np.arange(len(tri)).reshape(-1, 3), np.full(2, 9))
    assert stats_dup[9] == (1, 4, 4)


def test_polygon_stats_separates_the_outer_boundary_from_holes():
    # a 2 x 2 square with a 1 x 1 square hole, triangulated as a frame of 8 triangles
    outer = [[0, 0], [2, 0], [2, 2], [0, 2]]
    inner = [[0.5, 0.5], [1.5, 0.5], [1.5, 1.5], [0.5, 1.5]]
    v = np.array([[x, y, 0.0] for x, y in outer + inner])
    f = []
    for i in range(4):
        j = (i + 1) % 4
        f += [[i, j, 4 + j], [i, 4 + j, 4 + i]]
    stats = polygon_stats(v, np.array(f), np.full(8, 3))
    assert stats[3] == (1, 8, 4)


def test_report_statuses():
    # GT: a 2 x 1 m floor (id 1), a 1 x 1 m plane (id 2) and a 0.2 m2 one (id 3, too small to count)
    gv, gf, gl = mesh((*quad(0, 2, 0, 1), 1), (*quad(0, 1, 3, 4, 1.0), 2), (*quad(5, 5.4, 0, 0.5), 3))
    g_pts, g_lab = samples(gv, gf, gl)
    areas = {1: 2.0, 2: 1.0, 3: 0.2}

    def report(pv, pf, pl):
        p_pts, p_lab = samples(pv, pf, pl)
        return large_plane_report(g_pts, g_lab, areas, p_pts, p_lab, polygon_stats(pv, pf, pl))

    perfect = report(gv, gf, gl)
    assert perfect["n_large"] == 2 and perfect["n_ok"] == 2 and perfect["ok_fraction"] == 1.0
    assert [p["gt_id"] for p in perfect["planes"]] == [1, 2]  # largest first, id 3 not counted

    # the floor split into two halves: 'split'; plane 2 missing: 'missing'
    split = report(*mesh((*quad(0, 1, 0, 1), 1), (*quad(1, 2, 0, 1), 4)))
    status = {p["gt_id"]: p["status"] for p in split["planes"]}
    assert status == {1: "split", 2: "missing"}
    assert split["n_ok"] == 0 and split["status_counts"]["split"] == 1 and split["status_counts"]["missing"] == 1

    # one predicted plane for the floor but in two pieces (a gap in the middle): 'fragmented'
    frag = report(*mesh((*quad(0, 0.98, 0, 1), 1), (*quad(1.02, 2, 0, 1), 1)))
    assert {p["gt_id"]: p["status"] for p in frag["planes"]}[1] == "fragmented"


def test_report_vertex_limit():
    # a GT disc of area ~1.1 m2; predicted as a 12-gon (ok) or as a 24-gon (too many vertices)
    gv, gf = fan(64)
    g_pts, g_lab = samples(gv, gf, np.ones(len(gf), int))
    area = {1: 1.1}
    for n, expected in ((12, "ok"), (24, "too_many_vertices")):
        pv, pf = fan(n)
        pl = np.ones(len(pf), int)
        p_pts, p_lab = samples(pv, pf, pl)
        r = large_plane_report(g_pts, g_lab, area, p_pts, p_lab, polygon_stats(pv, pf, pl))
        assert r["planes"][0]["status"] == expected, (n, r["planes"][0])
        assert r["planes"][0]["vertices"] == n and r["planes"][0]["outer_vertices"] == n


def test_report_with_empty_prediction():
    gv, gf, gl = mesh((*quad(0, 2, 0, 1), 1))
    g_pts, g_lab = samples(gv, gf, gl)
    r = large_plane_report(g_pts, g_lab, {1: 2.0}, np.zeros((0, 3)), np.zeros(0, int), {})
    assert r["n_large"] == 1 and r["n_ok"] == 0 and r["planes"][0]["status"] == "missing"
