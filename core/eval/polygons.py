"""Do the large GT planes come out as one clean low-poly polygon each?

The meshing target: every GT plane larger than 0.25 m^2 appears as one polygon of
at most 16 vertices. "Appears as one polygon" is measured on the sampled surfaces
(world metres, like the other metrics):

* the GT plane's (observed) points within ``threshold_m`` of the prediction are
  its *covered* points; a plane with less than ``min_covered`` of its points
  covered is ``missing``;
* the predicted plane holding most of the covered points is its *match*; when it
  holds less than ``min_share`` of them the GT plane is ``split`` over several
  predicted planes;
* the match's mesh must be one connected polygon (``pieces`` = 1) whose outer boundary has
  at most ``max_vertices`` corners (holes such as windows are counted apart, in
  ``vertices``); otherwise the plane is ``fragmented`` or ``too_many_vertices``; else ``ok``.

A predicted plane that also covers a neighbouring GT plane (a door merged into its
wall) still counts as ``ok`` for the larger one; ``merged_share`` (the share of the
match's points nearest to this GT plane) is reported so that case is visible.
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

MIN_AREA_M2 = 0.25
MAX_VERTICES = 16


def boundary_edges(tri: np.ndarray) -> np.ndarray:
    """(E, 2) vertex ids (sorted per edge) of the edges used by one triangle only of ``tri`` (F, 3)."""
    e = np.sort(np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]]), axis=1)
    edges, count = np.unique(e, axis=0, return_counts=True)
    return edges[count == 1]


def weld_by_position(vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(positions (P, 3), position id of each vertex (V,)): vertices (V, 3) metres identified by their
    position rounded to 0.1 mm, so that a mesh duplicating vertices per triangle shares its edges."""
    _, first, position_of = np.unique(np.round(vertices / 1e-4).astype(np.int64), axis=0, return_index=True,
                                      return_inverse=True)
    return vertices[first], position_of.reshape(-1)


def _outer_loop_vertices(tri: np.ndarray, uniq_positions: np.ndarray) -> int:
    """Corners on the longest boundary loop of one connected piece (its outer boundary).

    ``tri`` (F, 3) local vertex ids; boundary edges are the edges used by one triangle only.
    """
    boundary = boundary_edges(tri)
    if len(boundary) == 0:
        return 0
    n = int(tri.max()) + 1
    graph = coo_matrix((np.ones(len(boundary)), (boundary[:, 0], boundary[:, 1])), shape=(n, n))
    _, loop_of = connected_components(graph, directed=False)
    on_boundary = np.unique(boundary)
    lengths = np.linalg.norm(uniq_positions[boundary[:, 0]] - uniq_positions[boundary[:, 1]], axis=1)
    perimeter = np.bincount(loop_of[boundary[:, 0]], weights=lengths, minlength=n)
    outer = int(np.argmax(perimeter))
    return int(np.sum(loop_of[on_boundary] == outer))


def polygon_stats(vertices: np.ndarray, faces: np.ndarray, face_labels: np.ndarray) -> dict[int, tuple[int, int, int]]:
    """Per label: (connected pieces, distinct vertices, vertices of the outer boundary) of its faces.

    Vertices are identified by position (rounded to 0.1 mm), so a mesh that duplicates vertices per
    triangle still counts each corner once. The outer boundary is the longest boundary loop of the
    largest piece; the other loops are holes (windows, doors).
    """
    vertices = np.asarray(vertices, np.float64).reshape(-1, 3)
    faces = np.asarray(faces, np.int64).reshape(-1, 3)
    face_labels = np.asarray(face_labels, np.int64).reshape(-1)
    if len(faces) == 0:
        return {}
    positions, vertex_key = weld_by_position(vertices)
    stats: dict[int, tuple[int, int, int]] = {}
    order = np.argsort(face_labels, kind="stable")
    labels_sorted = face_labels[order]
    starts = np.flatnonzero(np.r_[True, labels_sorted[1:] != labels_sorted[:-1]])
    ends = np.r_[starts[1:], len(order)]
    for s, e in zip(starts, ends):
        keys_f = vertex_key[faces[order[s:e]]]  # (f, 3) position ids of this label's triangles
        uniq, local = np.unique(keys_f.reshape(-1), return_inverse=True)
        local = local.reshape(-1, 3)
        rows = np.r_[local[:, 0], local[:, 1]]
        cols = np.r_[local[:, 1], local[:, 2]]
        graph = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(len(uniq), len(uniq)))
        pieces, piece_of = connected_components(graph, directed=False)
        biggest = np.bincount(piece_of[local[:, 0]], minlength=pieces).argmax()
        outer = _outer_loop_vertices(local[piece_of[local[:, 0]] == biggest], positions[uniq])
        stats[int(labels_sorted[s])] = (int(pieces), int(len(uniq)), outer)
    return stats


def large_plane_report(
    gt_points: np.ndarray,
    gt_labels: np.ndarray,
    gt_area_m2: dict[int, float],
    pred_points: np.ndarray,
    pred_labels: np.ndarray,
    pred_polygons: dict[int, tuple[int, int]],
    *,
    min_area_m2: float = MIN_AREA_M2,
    max_vertices: int = MAX_VERTICES,
    threshold_m: float = 0.05,
    min_covered: float = 0.5,
    min_share: float = 0.8,
) -> dict:
    """Status of every GT plane larger than ``min_area_m2`` (see the module docstring).

    ``gt_points`` / ``gt_labels``: the (observed) GT samples; ``gt_area_m2``: the
    (observed) area of each GT plane; ``pred_polygons``: ``polygon_stats`` of the
    prediction's mesh. Returns ``n_large``, ``n_ok``, ``ok_fraction`` (None when
    there is no large plane), counts per status and one entry per large plane.
    """
    gt_points = np.asarray(gt_points, np.float64).reshape(-1, 3)
    gt_labels = np.asarray(gt_labels, np.int64).reshape(-1)
    pred_points = np.asarray(pred_points, np.float64).reshape(-1, 3)
    pred_labels = np.asarray(pred_labels, np.int64).reshape(-1)
    large = sorted((int(k) for k, a in gt_area_m2.items() if a > min_area_m2), key=lambda k: -gt_area_m2[k])
    planes = []
    if large and len(pred_points):
        d_comp, nearest = cKDTree(pred_points).query(gt_points, workers=-1)
        gt_of_pred = gt_labels[cKDTree(gt_points).query(pred_points, workers=-1)[1]]
    for gid in large:
        mine = gt_labels == gid
        entry = {"gt_id": gid, "gt_area_m2": round(float(gt_area_m2[gid]), 4), "covered": 0.0, "pred_id": None,
                 "share": 0.0, "merged_share": None, "pieces": None, "outer_vertices": None, "vertices": None,
                 "status": "missing"}
        planes.append(entry)
        if not len(pred_points) or not mine.any():
            continue
        covered = mine & (d_comp <= threshold_m)
        entry["covered"] = round(float(covered.sum() / mine.sum()), 4)
        if entry["covered"] < min_covered:
            continue
        ids, counts = np.unique(pred_labels[nearest[covered]], return_counts=True)
        best = int(np.argmax(counts))
        pid = int(ids[best])
        entry["pred_id"] = pid
        entry["share"] = round(float(counts[best] / counts.sum()), 4)
        entry["merged_share"] = round(float(np.mean(gt_of_pred[pred_labels == pid] == gid)), 4)
        pieces, n_vertices, n_outer = pred_polygons.get(pid, (0, 0, 0))
        entry["pieces"], entry["vertices"], entry["outer_vertices"] = pieces, n_vertices, n_outer
        if entry["share"] < min_share:
            entry["status"] = "split"
        elif pieces != 1:
            entry["status"] = "fragmented"
        elif n_outer > max_vertices:
            entry["status"] = "too_many_vertices"
        else:
            entry["status"] = "ok"
    statuses = [p["status"] for p in planes]
    n_ok = statuses.count("ok")
    return {
        "min_area_m2": float(min_area_m2),
        "max_vertices": int(max_vertices),
        "n_large": len(planes),
        "n_ok": n_ok,
        "ok_fraction": (n_ok / len(planes)) if planes else None,
        "status_counts": {s: statuses.count(s) for s in ("ok", "missing", "split", "fragmented", "too_many_vertices")},
        "planes": planes,
    }
