"""Low-poly simplification of a dense boundary ring with a metric tolerance.

Douglas-Peucker keeps the corner points of the traced contour; the regularisation then re-fits a
straight line to the contour points of every kept edge, turns edges that are within a few degrees
of the ring's dominant direction (or its right angle) exactly onto it, merges neighbouring edges
that lie on one line and re-joins neighbours at their intersections. A rectangle comes out as
exactly 4 vertices and an L-shaped room as 6, with square corners.
"""

from __future__ import annotations

import numpy as np

from .polygon import clean_ring, consecutive_intersections, distance_to_rings, ring_is_simple, signed_area


def douglas_peucker_closed(ring: np.ndarray, tolerance_m: float) -> np.ndarray:
    """Indices (sorted) of the vertices of a closed ring kept by Douglas-Peucker at ``tolerance_m``."""
    r = np.asarray(ring, float)
    n = len(r)
    if n <= 3:
        return np.arange(n)
    far = int(np.argmax(np.linalg.norm(r - r[0], axis=1)))
    keep = np.zeros(n, bool)
    keep[0] = keep[far] = True
    stack = [(0, far), (far, n)]  # index n stands for vertex 0 again
    while stack:
        a, b = stack.pop()
        if b - a < 2:
            continue
        pa, pb = r[a % n], r[b % n]
        seg = r[a + 1:b]
        d = pb - pa
        L = np.linalg.norm(d)
        if L < 1e-12:
            dist = np.linalg.norm(seg - pa, axis=1)
        else:
            dist = np.abs(d[0] * (seg[:, 1] - pa[1]) - d[1] * (seg[:, 0] - pa[0])) / L
        k = int(np.argmax(dist))
        if dist[k] > tolerance_m:
            m = a + 1 + k
            keep[m] = True
            stack.append((a, m))
            stack.append((m, b))
    return np.flatnonzero(keep)


def _wrap_angle(a: np.ndarray | float) -> np.ndarray | float:
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def _segment_points(contour: np.ndarray, a: int, b: int) -> np.ndarray:
    n = len(contour)
    if b <= a:
        b += n
    return contour[np.arange(a, b + 1) % n]


def _refine_direction(lines: list[dict], theta0: float, tol_ang: float) -> float:
    """Least-squares dominant direction: the angle that best fits the contour points of every edge
    near theta0 (mod 90 degrees) with one line per edge. Closed form: with the points' scatter
    matrices summed over edges along theta0 (C_a) and across it (C_b), the best direction is the
    leading eigenvector of C_a - C_b."""
    C = np.zeros((2, 2))
    for line in lines:
        th = np.arctan2(line["dir"][1], line["dir"][0])
        k = np.round((th - theta0) / (np.pi / 2))
        if abs(_wrap_angle(th - (theta0 + k * np.pi / 2))) >= tol_ang:
            continue
        C += line["scatter"] if int(k) % 2 == 0 else -line["scatter"]
    w, v = np.linalg.eigh(C)
    d = v[:, int(np.argmax(w))]
    theta = float(np.arctan2(d[1], d[0]))
    theta = theta0 + _wrap_angle(4 * (theta - theta0)) / 4  # the same axis family, nearest theta0
    return theta if abs(theta - theta0) < tol_ang else theta0


def regularise(contour: np.ndarray, keep_idx: np.ndarray, tolerance_m: float,
               angle_tol_deg: float = 12.0, dominant_rad: float | None = None,
               axis_prior_deg: float = 0.0) -> np.ndarray | None:
    """Re-fit the Douglas-Peucker edges of ``contour`` (dense ring, (M, 2)) given by ``keep_idx``.
    Returns the regularised ring or None when it is not a valid simple ring."""
    n = len(keep_idx)
    if n < 3:
        return None
    dp = contour[keep_idx]
    tol_ang = np.radians(angle_tol_deg)
    lines: list[dict] = []  # point, dir, weight (metres of contour), on_axis, start, end
    for s in range(n):
        pts = _segment_points(contour, int(keep_idx[s]), int(keep_idx[(s + 1) % n]))
        chord = pts[-1] - pts[0]
        L = float(np.linalg.norm(chord))
        if L < 1e-9:
            continue
        c = pts - pts.mean(axis=0)
        _, _, vt = np.linalg.svd(c, full_matrices=False)
        d = vt[0] if vt[0] @ chord > 0 else -vt[0]
        lines.append(dict(point=pts.mean(axis=0), dir=d, weight=L, on_axis=False, start=pts[0], end=pts[-1],
                          scatter=c.T @ c))
    # edges shorter than twice the tolerance are noise at this level of detail: their neighbours
    # are re-joined (or stepped) instead
    long_lines = [line for line in lines if line["weight"] >= 2.0 * tolerance_m]
    if len(long_lines) >= 3:
        lines = long_lines
    if len(lines) < 3:
        return None
    if dominant_rad is None:
        th = np.array([np.arctan2(l["dir"][1], l["dir"][0]) for l in lines])
        w = np.array([l["weight"] for l in lines])
        theta0 = float(np.angle((w * np.exp(4j * th)).sum()) / 4)
        theta0 = _refine_direction(lines, theta0, tol_ang)
        if abs(theta0) < np.radians(axis_prior_deg):
            theta0 = 0.0  # the plane's own u axis (horizontal on walls) when that close
    else:
        theta0 = float(dominant_rad)
    for line in lines:  # edges near the dominant axes are turned exactly onto them
        th = np.arctan2(line["dir"][1], line["dir"][0])
        k = np.round((th - theta0) / (np.pi / 2))
        if abs(_wrap_angle(th - (theta0 + k * np.pi / 2))) < tol_ang:
            ax = theta0 + k * np.pi / 2
            line["dir"] = np.array([np.cos(ax), np.sin(ax)])
            line["on_axis"] = True
    ring, lines, edge_len = _join(lines, tolerance_m, tol_ang, signed_area(dp))
    if ring is None:
        return None
    # greedily drop short edges while the ring stays within tolerance of the contour
    while len(lines) > 3:
        order = [s for s in np.argsort(edge_len) if edge_len[s] < 10.0 * tolerance_m]
        for s in order:
            trial, trial_lines, trial_len = _join(lines[:s] + lines[s + 1:], tolerance_m, tol_ang, signed_area(dp))
            if trial is not None and len(trial) < len(ring) and _fit_error(contour, trial) <= 1.5 * tolerance_m:
                ring, lines, edge_len = trial, trial_lines, trial_len
                break
        else:
            break
    return ring


def _fit_error(contour: np.ndarray, ring: np.ndarray) -> float:
    """How far the ring strays from the contour: 99th percentile of the contour's distances, metres
    (on at most about 500 evenly spaced contour points)."""
    step = max(1, len(contour) // 500)
    return float(np.percentile(distance_to_rings(contour[::step], [ring]), 99))


def _join(lines: list[dict], tolerance_m: float, tol_ang: float, sign: float):
    """Merge collinear neighbours, step parallel ones, intersect the rest. Returns (ring, lines,
    length of each line's edge) or (None, lines, None)."""
    lines = [dict(line) for line in lines]
    for _ in range(4 * len(lines) + 4):
        if len(lines) < 3:
            return None, lines, None
        changed = False
        m = len(lines)
        for s in range(m):
            a, b = lines[s], lines[(s + 1) % m]
            if a["dir"] @ b["dir"] < np.cos(tol_ang):
                continue
            normal = np.array([-a["dir"][1], a["dir"][0]])
            step = (b["point"] - a["point"]) @ normal
            if abs(step) < tolerance_m:  # one line: merge
                w = a["weight"] + b["weight"]
                if a["on_axis"] != b["on_axis"]:
                    d = a["dir"] if a["on_axis"] else b["dir"]
                else:
                    d = a["dir"] if a["weight"] >= b["weight"] else b["dir"]
                point = (a["point"] * a["weight"] + b["point"] * b["weight"]) / max(w, 1e-12)
                lines[s] = dict(point=point, dir=d, weight=w, on_axis=a["on_axis"] or b["on_axis"],
                                start=a["start"], end=b["end"])
                del lines[(s + 1) % m]
            else:  # a step between parallel lines: join them with a perpendicular edge
                junction = (a["end"] + b["start"]) / 2
                lines.insert(s + 1, dict(point=junction, dir=normal * np.sign(step), weight=0.0,
                                         on_axis=a["on_axis"], start=junction, end=junction))
            changed = True
            break
        if changed:
            continue
        verts = consecutive_intersections(np.array([line["point"] for line in lines], float),
                                          np.array([line["dir"] for line in lines], float), min_sin=1e-3)
        if verts is None:
            return None, lines, None
        # an edge whose direction flipped has collapsed: drop its line and re-join the neighbours
        edge = np.roll(verts, -1, axis=0) - verts
        flipped = [s for s in range(m) if edge[s] @ lines[s]["dir"] <= 1e-9]
        if flipped:
            del lines[min(flipped, key=lambda s: lines[s]["weight"])]
            continue
        ring = clean_ring(verts)
        if len(ring) < 3 or signed_area(ring) * sign <= 0 or not ring_is_simple(ring):
            return None, lines, None
        return ring, lines, np.linalg.norm(edge, axis=1)
    return None, lines, None


def simplify_ring(contour: np.ndarray, tolerance_m: float, angle_tol_deg: float = 12.0,
                  regularise_edges: bool = True, dominant_rad: float | None = None,
                  axis_prior_deg: float = 0.0) -> np.ndarray | None:
    """Low-poly version of a dense ring: regularised when that stays within twice the tolerance of
    the contour, else plain Douglas-Peucker. None when no valid ring of >= 3 vertices results."""
    c = np.asarray(contour, float)
    keep = douglas_peucker_closed(c, tolerance_m)
    if len(keep) < 3:
        return None
    plain = clean_ring(c[keep])
    plain_ok = len(plain) >= 3 and ring_is_simple(plain)
    if regularise_edges:
        reg = regularise(c, keep, tolerance_m, angle_tol_deg, dominant_rad, axis_prior_deg)
        if reg is not None:
            err = distance_to_rings(c, [reg]).max()
            area_ok = abs(abs(signed_area(reg)) - abs(signed_area(c))) <= 0.1 * abs(signed_area(c)) + 1e-9
            if err <= 2.0 * tolerance_m and area_ok:
                return reg
    return plain if plain_ok else None
