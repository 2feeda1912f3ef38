"""The global plane map: tracking fragment planes into it and fusing them.

State: a block-sparse voxel hash (voxel -> plane id, one plane per voxel) and, per map plane, its
support voxels with one fused point each (the running mean of every point observed in that voxel)
and how often each voxel was observed. Per fragment (``integrate``):

1. the fragment planes are reduced to one point per voxel;
2. matching: map planes that own a voxel in the one-voxel neighbourhood of those voxels are the only
   candidates (hash look-ups, never a loop over the map); cost from the voxel overlap (over the
   smaller plane), the normal angle and the offset between the fragment points and the map plane,
   gated by TrackConfig; one-to-one assignment (Hungarian), then unassigned fragment planes with a
   feasible candidate join it (a plane the fragment saw in pieces);
3. fusion: the fragment points are averaged into the map plane's voxels; a voxel owned by another plane
   changes owner only if its new point lies clearly closer to the new plane; the plane is refit
   (robust, Huber) from the union of its support points weighted by observation count, and support
   points that end up far from it are dropped; unmatched fragment planes become new map planes;
4. map planes touched by this fragment that touch each other (26-neighbourhood), agree in normal and
   offset and fit one plane together are merged; the larger, older plane keeps its id;
5. coplanar planes that do not touch merge across the gap between them where something in front hid it,
   and pieces of the floor, the ceiling or a wall across short gaps (the floor and the ceiling across
   longer ones the cameras did not see through): ``_merge_across_gaps``.

Support points placed along depthless rays (``FragmentPlane.inferred``, core.detect.far_walls) are
flagged per voxel: a measured point replaces such a point instead of being averaged with it, and
``drop_seen_through`` removes those that later depth maps see through (core.track.free_space).

Planes are ``normal . x + offset = 0``, unit normals, metres, world frame (z up).
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ..config import TrackConfig
from ..labels import LEVEL_ROOM_LABELS, ROOM_SURFACE_LABELS, label_planes
from ..planes import Plane
from .matching import assign, fragment_voxels, match_cost, overlap_table
from .voxel_grid import BlockVoxelGrid, pack, unpack, voxel_coords


@dataclass
class MapUpdate:
    """What one ``integrate`` call changed.

    added:      ids of new map planes.
    updated:    ids of existing planes whose parameters or support changed.
    removed:    ids of existing planes that disappeared (merged into another, or lost all support).
    candidates: ids of the map planes the fragment was matched against (found through the voxel hash).
    matches:    fragment plane index -> map plane id it ended up in (fragment planes that were dropped
                are absent).
    """

    added: list[int]
    updated: list[int]
    removed: list[int]
    candidates: list[int] = field(default_factory=list)
    matches: dict[int, int] = field(default_factory=dict)


@dataclass
class _Record:
    """A map plane and its support: sorted voxel keys, one fused point per voxel, observation counts,
    and whether some depth measured the voxel's point (False: inferred along depthless rays only)."""

    id: int
    normal: np.ndarray
    offset: float
    keys: np.ndarray
    points: np.ndarray
    counts: np.ndarray
    measured: np.ndarray
    fragments_seen: list[int]
    cache: Plane | None = None

    def keep(self, mask: np.ndarray) -> None:
        """Keep only the support voxels where mask (K,) bool is True."""
        self.keys, self.points, self.counts, self.measured = \
            self.keys[mask], self.points[mask], self.counts[mask], self.measured[mask]
        self.cache = None


def fit_plane(points: np.ndarray, weights: np.ndarray, reference_normal: np.ndarray, huber_scale_m: float,
              trim_m: float, iterations: int = 3, fixed_normal: bool = False) -> tuple[np.ndarray, float]:
    """Robust weighted plane fit (Huber IRLS, points beyond ``trim_m`` ignored); the normal is oriented
    like ``reference_normal``, or is ``reference_normal`` (unit) itself with ``fixed_normal`` (only the
    offset is fitted). Returns (unit normal, offset in metres)."""
    w = weights.astype(np.float64)
    n, d = reference_normal, 0.0
    for it in range(iterations + 1):
        if it > 0:
            r = np.abs(points @ n + d)
            rw = np.minimum(1.0, huber_scale_m / np.maximum(r, 1e-12))
            rw[r > trim_m] = 0.0
            w = weights * rw
            if w.sum() <= 0:
                break
        c = (w[:, None] * points).sum(0) / w.sum()
        if not fixed_normal:
            q = points - c
            cov = (w[:, None] * q).T @ q / w.sum()
            n_new = np.linalg.eigh(cov)[1][:, 0]
            n = n_new if n_new @ reference_normal >= 0 else -n_new
        d = float(-n @ c)
    return n / np.linalg.norm(n), d


class PlaneMap:
    """The incremental global plane map (thread-safe: ``planes()`` may be called from another thread)."""

    def __init__(self, voxel_size_m: float, config: TrackConfig):
        if not voxel_size_m > 0:
            raise ValueError(f"voxel size must be positive metres, got {voxel_size_m}")
        self.voxel_size_m = float(voxel_size_m)
        self.config = config
        self._grid = BlockVoxelGrid()
        self._records: dict[int, _Record] = {}
        self._next_id = 1
        self._lock = threading.RLock()
        #: what horizontal planes are levelled to while a fragment is fused (``_level_reference``)
        self._level: tuple[int | None, np.ndarray] | None = None
        #: ids of the planes that have (or had) support voxels no depth measured
        self._with_inferred: set[int] = set()
        #: None: the geometric rule (gates + Hungarian); else an object with ``assign(MatchInputs)``
        #: (core.track.learned.LearnedMatcher)
        self.matcher = None

    # ------------------------------------------------------------------ queries
    def __len__(self) -> int:
        return len(self._records)

    def planes(self) -> list[Plane]:
        """Every map plane (sorted by id), labelled, with read-only arrays; safe to hand to another thread."""
        with self._lock:
            labels = self._labels()
            return [self._plane_copy(self._records[k], labels[k]) for k in sorted(self._records)]

    def plane(self, plane_id: int) -> Plane:
        """A copy of one map plane; KeyError if the id is not (or no longer) in the map."""
        with self._lock:
            rec = self._records[int(plane_id)]
            return self._plane_copy(rec, self._labels()[rec.id])

    def _labels(self) -> dict[int, str]:
        ids = sorted(self._records)
        recs = [self._records[k] for k in ids]
        cfg = self.config
        labels = label_planes([r.normal for r in recs], [r.offset for r in recs],
                              [len(r.keys) * self.voxel_size_m ** 2 for r in recs], angle_deg=cfg.label_angle_deg,
                              min_area_m2=cfg.label_min_area_m2, wall_min_area_m2=cfg.label_wall_min_area_m2)
        return dict(zip(ids, labels))

    def measured_fractions(self) -> dict[int, float]:
        """Per map plane id, the share of its support voxels that some depth measured (the others were
        inferred along depthless rays, core.detect.far_walls)."""
        with self._lock:
            return {k: float(r.measured.mean()) if len(r.measured) else 1.0 for k, r in self._records.items()}

    def support_voxels(self, plane_id: int) -> np.ndarray:
        """Integer voxel coordinates (K, 3) int64 of one plane's support voxels (voxel = floor(x / size))."""
        with self._lock:
            return unpack(self._records[int(plane_id)].keys)

    def owner_of(self, points_m: np.ndarray) -> np.ndarray:
        """Plane id owning the voxel of each world point (0 = none)."""
        with self._lock:
            return self._grid.lookup(voxel_coords(points_m, self.voxel_size_m))

    def _plane_copy(self, rec: _Record, label: str) -> Plane:
        """The plane as a ``Plane`` whose arrays are read-only and shared between copies: they are
        rebuilt (``rec.cache = None``) whenever the plane changes, so a snapshot of the whole map
        costs O(planes), not O(support points), per fragment."""
        if rec.cache is None:
            proj = (rec.points - (rec.points @ rec.normal + rec.offset)[:, None] * rec.normal[None, :]).astype(np.float32)
            normal = rec.normal.copy()
            proj.setflags(write=False)
            normal.setflags(write=False)
            rec.cache = Plane(id=rec.id, normal=normal, offset=float(rec.offset), points=proj,
                              support=float(len(rec.keys)), fragments_seen=list(rec.fragments_seen))
        c = rec.cache
        return Plane(id=c.id, normal=c.normal, offset=c.offset, points=c.points, support=c.support,
                     label=label, fragments_seen=list(rec.fragments_seen))

    # ------------------------------------------------------------------ integration
    def integrate(self, fragment_planes: list, fragment_index: int) -> MapUpdate:
        """Match, fuse and merge the planes of one fragment (``FragmentPlane`` records) into the map."""
        with self._lock:
            return self._integrate(fragment_planes, int(fragment_index))

    def _params(self, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        recs = [self._records[int(i)] for i in ids]
        if not recs:
            return np.zeros((0, 3)), np.zeros(0)
        return np.stack([r.normal for r in recs]), np.array([r.offset for r in recs])

    def _integrate(self, fragment_planes: list, fragment_index: int) -> MapUpdate:
        cfg = self.config
        # usable fragment planes (finite parameters, some finite points), with their index in the input
        orig_index, fps, f_points, f_inferred = [], [], [], []
        for k, p in enumerate(fragment_planes):
            n = np.asarray(p.normal, np.float64).reshape(3)
            pts = np.asarray(p.points, np.float64).reshape(-1, 3)
            finite = np.isfinite(pts).all(1)
            pts = pts[finite]
            if len(pts) and np.isfinite(n).all() and np.linalg.norm(n) > 0 and np.isfinite(p.offset):
                orig_index.append(k)
                fps.append(p)
                f_points.append(pts)
                flags = getattr(p, "inferred", None)
                f_inferred.append(None if flags is None else np.asarray(flags, bool).reshape(-1)[finite])
        if not fps:
            return MapUpdate([], [], [])
        f_normals = np.stack([np.asarray(p.normal, np.float64).reshape(3) for p in fps])
        scale = np.linalg.norm(f_normals, axis=1)
        f_normals /= scale[:, None]
        f_offsets = np.array([float(p.offset) for p in fps]) / scale
        fv = fragment_voxels(f_normals, f_offsets, f_points, self.voxel_size_m, f_inferred)
        f_voxels = np.bincount(fv.plane, minlength=len(fps))

        # ---- matching against the map planes found around the fragment's voxels
        table = overlap_table(fv, len(fps), self._grid, self._params)
        target = np.zeros(len(fps), np.int64)
        primary = np.zeros(len(fps), bool)
        if len(table.candidates):
            c_normals, _ = self._params(table.candidates)
            c_voxels = np.array([len(self._records[int(i)].keys) for i in table.candidates])
            cost, feasible = match_cost(table, f_normals, f_voxels, c_normals, c_voxels, cfg.match_angle_deg,
                                        cfg.match_offset_m, cfg.match_min_overlap)
            if self.matcher is None:
                column, primary = assign(cost, feasible)
            else:
                column, primary = self.matcher.assign(self._match_inputs(table, fv, f_normals, f_offsets, f_voxels,
                                                                         cost, feasible))
            target[column >= 0] = table.candidates[column[column >= 0]]

        first_new_id = self._next_id            # ids are never reused: smaller ids existed before
        touched: set[int] = set()
        created: set[int] = set()
        written: list[np.ndarray] = []          # voxel coords written this fragment (for merging)
        matches: dict[int, int] = {}

        order = np.lexsort((-f_voxels, ~primary, target == 0))   # matched first, primary first, big first
        starts = np.searchsorted(np.sort(fv.plane), np.arange(len(fps) + 1))
        by_plane = np.argsort(fv.plane, kind="stable")
        for i in order.tolist():
            sel = by_plane[starts[i]:starts[i + 1]]
            if len(sel) == 0:
                continue
            coords, keys, pts, measured = fv.coords[sel], fv.keys[sel], fv.points[sel], fv.measured[sel]
            tid = int(target[i])
            n_t, d_t = (self._records[tid].normal, self._records[tid].offset) if tid else (f_normals[i], f_offsets[i])
            owners = self._grid.lookup(coords).astype(np.int64)
            take = (owners == 0) | (owners == tid)
            other = ~take
            if other.any():
                oid = np.unique(owners[other])
                on, od = self._params(oid)
                k = np.searchsorted(oid, owners[other])
                d_old = np.abs(np.einsum("vc,vc->v", on[k], pts[other]) + od[k])
                d_new = np.abs(pts[other] @ n_t + d_t)
                take[other] = d_new + cfg.steal_margin_m < d_old
            if not take.any():
                continue
            if tid == 0:
                if take.sum() < cfg.min_new_plane_voxels:
                    continue
                tid = self._next_id
                self._next_id += 1
                self._records[tid] = _Record(tid, f_normals[i].copy(), float(f_offsets[i]), np.zeros(0, np.int64),
                                             np.zeros((0, 3)), np.zeros(0), np.zeros(0, bool), [])
                created.add(tid)
            stolen = take & (owners != 0) & (owners != tid)
            for oid in np.unique(owners[stolen]).tolist():
                self._remove_voxels(self._records[oid], keys[stolen & (owners == oid)])
                touched.add(oid)
            rec = self._records[tid]
            self._add_observations(rec, keys[take], pts[take], measured[take])
            if not measured[take].all():
                self._with_inferred.add(tid)
            if fragment_index not in rec.fragments_seen:
                rec.fragments_seen = sorted(rec.fragments_seen + [fragment_index])
            self._grid.assign(coords[take], tid)
            written.append(coords[take])
            touched.add(tid)
            matches[i] = tid

        # in a tilted world the main floor is refitted first (freely), and the others levelled to its new normal
        self._level = None
        first = self._level_reference()
        free = {first[0]} if first is not None and first[0] in touched else set()
        for pid in free:
            self._refit(pid)
        self._level = self._level_reference()
        for pid in sorted(touched - free):
            self._refit(pid)
        emptied = {pid for pid in touched if pid in self._records and len(self._records[pid].keys) == 0}
        for pid in emptied:
            del self._records[pid]

        alias = self._merge_touching(np.concatenate(written) if written else np.zeros((0, 3), np.int64),
                                     created)

        def resolve(x: int) -> int:
            while x in alias:
                x = alias[x]
            return x

        if cfg.gap_merge:
            alive = {resolve(t) for t in touched} - emptied
            alias.update(self._merge_across_gaps(sorted(t for t in alive if t in self._records), created))

        gone = emptied | set(alias)
        touched_now = {resolve(t) for t in touched | set(alias.values())} - gone
        return MapUpdate(added=sorted(t for t in created - gone),
                         updated=sorted(t for t in touched_now if t < first_new_id),
                         removed=sorted(t for t in gone if t < first_new_id),
                         candidates=[int(c) for c in table.candidates],
                         matches={orig_index[i]: resolve(t) for i, t in matches.items()
                                  if resolve(t) not in gone})

    def _match_inputs(self, table, fv, f_normals, f_offsets, f_voxels, cost, feasible):
        """The learned matcher's view of this fragment's matching problem (core.track.learned)."""
        from .learned import MatchInputs

        n_f = len(f_normals)
        cnt = np.maximum(np.bincount(fv.plane, minlength=n_f), 1).astype(float)
        f_cent = np.stack([np.bincount(fv.plane, weights=fv.points[:, k], minlength=n_f) for k in range(3)], 1) / cnt[:, None]
        recs = [self._records[int(i)] for i in table.candidates]
        c_normals, c_offsets = self._params(table.candidates)
        inp = MatchInputs(f_normals, f_offsets, f_voxels, f_cent, c_normals, c_offsets,
                          np.array([len(r.keys) for r in recs]), np.stack([r.points.mean(0) for r in recs]),
                          np.array([len(r.fragments_seen) for r in recs]), table.overlap_voxels, table.offset_m,
                          feasible, np.where(feasible, cost, 3.0))
        if getattr(self.matcher, "wants_points", False):
            inp.f_points = [fv.points[fv.plane == i] for i in range(n_f)]
            inp.c_points = [r.points.copy() for r in recs]
        return inp

    def drop_seen_through(self, is_seen_through: Callable[[np.ndarray], np.ndarray],
                          box_m: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[list[int], list[int]]:
        """Remove the support voxels that no depth measured (inferred along depthless rays) and that
        ``is_seen_through(points (K, 3)) -> (K,) bool`` says later depth maps saw through
        (core.track.free_space). Only the points inside ``box_m`` (world (lo, hi), metres) are tested.
        A plane left with fewer than ``min_new_plane_voxels`` voxels goes. Returns (ids of the planes
        changed, ids of the planes removed)."""
        changed, removed = [], []
        with self._lock:
            for pid in sorted(self._with_inferred):
                rec = self._records.get(pid)
                test = None if rec is None else ~rec.measured
                if test is None or not test.any():
                    self._with_inferred.discard(pid)
                    continue
                if box_m is not None:
                    test &= ((rec.points >= box_m[0]) & (rec.points <= box_m[1])).all(1)
                idx = np.flatnonzero(test)
                if len(idx) == 0:
                    continue
                drop = idx[np.asarray(is_seen_through(rec.points[idx]), bool)]
                if len(drop) == 0:
                    continue
                keep = np.ones(len(rec.keys), bool)
                keep[drop] = False
                self._grid.assign(unpack(rec.keys[drop]), 0)
                rec.keep(keep)
                if len(rec.keys) < self.config.min_new_plane_voxels:
                    self._grid.assign(unpack(rec.keys), 0)
                    del self._records[pid]
                    self._with_inferred.discard(pid)
                    removed.append(pid)
                else:
                    self._refit(pid)
                    changed.append(pid)
        return changed, removed

    # ------------------------------------------------------------------ support bookkeeping
    def _add_observations(self, rec: _Record, keys: np.ndarray, pts: np.ndarray, measured: np.ndarray) -> None:
        """Average new points into the voxels the record already has; append the others. A measured
        point replaces an inferred one (core.detect.far_walls), and an inferred one leaves a measured
        voxel as it is."""
        pos = np.searchsorted(rec.keys, keys)
        pos_c = np.minimum(pos, max(len(rec.keys) - 1, 0))
        found = (pos < len(rec.keys)) & (rec.keys[pos_c] == keys) if len(rec.keys) else np.zeros(len(keys), bool)
        if found.any():
            j, new_pts, new_measured = pos_c[found], pts[found], measured[found]
            old_measured = rec.measured[j]
            average = old_measured == new_measured
            c = rec.counts[j]
            rec.points[j[average]] = (rec.points[j[average]] * c[average, None] + new_pts[average]) \
                / (c[average] + 1.0)[:, None]
            rec.counts[j[average]] = c[average] + 1.0
            replace = new_measured & ~old_measured
            rec.points[j[replace]] = new_pts[replace]
            rec.counts[j[replace]] = 1.0
            rec.measured[j[replace]] = True
        if (~found).any():
            k = np.concatenate([rec.keys, keys[~found]])
            order = np.argsort(k, kind="stable")
            rec.keys = k[order]
            rec.points = np.concatenate([rec.points, pts[~found]])[order]
            rec.counts = np.concatenate([rec.counts, np.ones(int((~found).sum()))])[order]
            rec.measured = np.concatenate([rec.measured, measured[~found]])[order]
        rec.cache = None

    def _remove_voxels(self, rec: _Record, keys: np.ndarray) -> None:
        rec.keep(~np.isin(rec.keys, keys))

    def _level_reference(self) -> tuple[int | None, np.ndarray] | None:
        """What horizontal planes are levelled to: (None, +z) when the main floor (the up-facing map plane,
        within ``label_angle_deg`` of +z, with the most support, at least ``label_min_area_m2``) lies within
        ``level_snap_deg`` of level, the world's up being right; else (its id, its unit normal), so that a
        world whose up axis is a little off does not tilt every plane. None when there is no main floor
        or levelling is off."""
        cfg = self.config
        if cfg.level_snap_deg <= 0 or not self._records:
            return None
        cos_up = np.cos(np.radians(cfg.label_angle_deg))
        min_voxels = cfg.label_min_area_m2 / self.voxel_size_m ** 2
        best = max((r for r in self._records.values() if r.normal[2] >= cos_up and len(r.keys) >= min_voxels),
                   key=lambda r: (len(r.keys), -r.id), default=None)
        if best is None:
            return None
        n = best.normal / np.linalg.norm(best.normal)
        if n[2] >= np.cos(np.radians(cfg.level_snap_deg)):
            return None, np.array([0.0, 0.0, 1.0])
        return best.id, n

    def _fit_weights(self, rec: _Record) -> np.ndarray:
        """Per support voxel its weight in plane fits: its observation count, times ``inferred_weight``
        where no depth measured it."""
        return rec.counts * np.where(rec.measured, 1.0, self.config.inferred_weight)

    def _refit(self, pid: int) -> None:
        """Refit from the plane's support points (those no depth measured weigh ``inferred_weight``); drop
        (and free) support points far from the new plane.
        A horizontal plane within ``level_snap_deg`` of level (``_level_reference``: +z, or the main floor's
        normal in a tilted world) is made exactly level: only its offset is fitted."""
        rec = self._records.get(pid)
        if rec is None or len(rec.keys) < 3:
            return
        cfg = self.config
        weights = self._fit_weights(rec)
        n, d = fit_plane(rec.points, weights, rec.normal, cfg.huber_scale_m, cfg.max_support_distance_m)
        if self._level is not None and self._level[0] != pid:
            up = self._level[1]
            if abs(float(n @ up)) >= np.cos(np.radians(cfg.level_snap_deg)):
                n, d = fit_plane(rec.points, weights, up if n @ up > 0 else -up, cfg.huber_scale_m,
                                 cfg.max_support_distance_m, fixed_normal=True)
        far = np.abs(rec.points @ n + d) > cfg.max_support_distance_m
        if far.any() and (~far).sum() >= 3:
            self._grid.assign(unpack(rec.keys[far]), 0)
            rec.keep(~far)
        rec.normal, rec.offset = n, d
        rec.cache = None

    # ------------------------------------------------------------------ merging
    def _merge_touching(self, written: np.ndarray, created: set[int]) -> dict[int, int]:
        """Merge map planes that touch at the voxels written this fragment and are one plane.
        Returns absorbed id -> survivor id."""
        cfg = self.config
        alias: dict[int, int] = {}
        if len(written) == 0:
            return alias
        owners = self._grid.lookup(written).astype(np.int64)
        around = self._grid.owners_around(written).astype(np.int64)       # (V, 27)
        a = np.repeat(owners, 27)
        b = around.ravel()
        m = (a > 0) & (b > 0) & (a != b)
        if not m.any():
            return alias
        lo, hi = np.minimum(a[m], b[m]), np.maximum(a[m], b[m])
        big = int(hi.max()) + 1
        pair, cnt = np.unique(lo * big + hi, return_counts=True)
        order = np.argsort(-cnt, kind="stable")
        cos_merge = np.cos(np.radians(cfg.merge_angle_deg))
        written_keys = pack(written)

        def resolve(x: int) -> int:
            while x in alias:
                x = alias[x]
            return x

        def contact_close(src: _Record, dst: _Record) -> bool:
            """src's support points at the written voxels that touch dst lie near dst's plane (mean)."""
            rows = (owners == src.id) & (around == dst.id).any(1)
            if not rows.any():
                return True              # src wrote nothing next to dst this fragment
            keys = written_keys[rows]
            pos = np.clip(np.searchsorted(src.keys, keys), 0, max(len(src.keys) - 1, 0))
            found = src.keys[pos] == keys
            if not found.any():
                return True
            pts = src.points[pos[found]]
            return float(np.mean(np.abs(pts @ dst.normal + dst.offset))) <= cfg.merge_offset_m

        for k in order.tolist():
            if cnt[k] < cfg.merge_min_contact_voxels:
                break
            ia, ib = resolve(int(pair[k] // big)), resolve(int(pair[k] % big))
            if ia == ib or ia not in self._records or ib not in self._records:
                continue
            ra, rb = self._records[ia], self._records[ib]
            if ra.normal @ rb.normal < cos_merge:
                continue
            if not (contact_close(ra, rb) and contact_close(rb, ra)):
                continue
            pts = np.concatenate([ra.points, rb.points])
            wts = np.concatenate([self._fit_weights(ra), self._fit_weights(rb)])
            ref = ra.normal if len(ra.keys) >= len(rb.keys) else rb.normal
            n, d = fit_plane(pts, wts, ref, cfg.huber_scale_m, cfg.max_support_distance_m)
            rms = float(np.sqrt(np.average((pts @ n + d) ** 2, weights=wts)))
            if rms > cfg.merge_max_rms_m:
                continue
            survivor, absorbed = self._survivor(ra, rb, created)
            self._absorb(survivor, absorbed)
            alias[absorbed.id] = survivor.id
            owners[owners == absorbed.id] = survivor.id
            around[around == absorbed.id] = survivor.id
        return alias

    def _merge_across_gaps(self, ids: list[int], created: set[int]) -> dict[int, int]:
        """Merge coplanar map planes that do not touch when the gap between them was not seen through.

        For each plane touched this fragment and each other map plane with the same facing normal (within
        ``merge_angle_deg``), offset (``merge_offset_m``) and a joint fit within ``merge_max_rms_m``, the
        gap is the segment between their closest support points (in the plane). The gap counts as seen
        through where some third map plane lies behind it (along -normal, up to ``gap_look_behind_m``):
        the camera saw past the plane there, so the two pieces are separate surfaces (two table tops with
        the floor seen between them). The gap is hidden where a third plane lies in front of it or crosses
        it (up to ``gap_look_front_m``: furniture in front of a wall or on the floor). Mostly hidden and
        hardly seen through: the pieces are one plane. A gap that was simply never observed keeps the
        pieces apart, except between two pieces of one room surface (both labelled floor, ceiling or
        wall) at most ``gap_room_max_m`` apart: those merge whatever the gap shows (a recessed door
        seen behind a wall, a strip of floor no camera saw); and two pieces of the floor, or of the
        ceiling, at most ``gap_level_max_m`` apart merge when their gap was hardly seen through.
        Returns absorbed id -> survivor id.
        """
        cfg = self.config
        alias: dict[int, int] = {}
        if len(self._records) < 2 or not ids:
            return alias
        from scipy.spatial import cKDTree

        vs = self.voxel_size_m
        cos_merge = np.cos(np.radians(cfg.merge_angle_deg))
        t_behind = np.arange(2.0 * vs, cfg.gap_look_behind_m + 1e-9, vs)
        t_front = np.arange(0.0, cfg.gap_look_front_m + 1e-9, vs)
        labels = self._labels() if cfg.gap_room_max_m > 0 or cfg.gap_level_max_m > 0 else {}
        queue = list(ids)
        while queue:
            ia = queue.pop(0)
            if ia not in self._records:
                continue
            ra = self._records[ia]
            if len(ra.keys) < cfg.gap_merge_min_voxels:
                continue
            others = [r for r in self._records.values() if r.id != ia and len(r.keys) >= cfg.gap_merge_min_voxels]
            if not others:
                continue
            on = np.stack([r.normal for r in others])
            od = np.array([r.offset for r in others])
            # offsets compared at ra's centroid: distance of ra's centre to the other plane
            ca = np.average(ra.points, axis=0, weights=ra.counts)
            gate = (on @ ra.normal >= cos_merge) & (np.abs(on @ ca + od) <= cfg.merge_offset_m)
            if not gate.any():
                continue
            u_axis, v_axis = _plane_axes(ra.normal)
            uv_a = np.stack([ra.points @ u_axis, ra.points @ v_axis], 1)
            tree_a = cKDTree(uv_a)
            best = None
            for k in np.flatnonzero(gate).tolist():
                rb = others[k]
                cb = np.average(rb.points, axis=0, weights=rb.counts)
                if abs(ra.normal @ cb + ra.offset) > cfg.merge_offset_m:
                    continue
                uv_b = np.stack([rb.points @ u_axis, rb.points @ v_axis], 1)
                dist, near = tree_a.query(uv_b)
                jb = int(np.argmin(dist))
                pair = labels.get(ra.id) if labels.get(ra.id) == labels.get(rb.id) else None
                gap_m = float(dist[jb])
                if not (pair in ROOM_SURFACE_LABELS and gap_m <= cfg.gap_room_max_m):
                    seen, hidden = self._gap_view(ra, rb, ra.points[int(near[jb])], rb.points[jb], t_behind, t_front)
                    if seen > cfg.gap_max_seen_fraction:
                        continue
                    if not (pair in LEVEL_ROOM_LABELS and gap_m <= cfg.gap_level_max_m) \
                            and hidden < cfg.gap_min_hidden_fraction:
                        continue
                pts = np.concatenate([ra.points, rb.points])
                wts = np.concatenate([self._fit_weights(ra), self._fit_weights(rb)])
                ref = ra.normal if len(ra.keys) >= len(rb.keys) else rb.normal
                n, d = fit_plane(pts, wts, ref, cfg.huber_scale_m, cfg.max_support_distance_m)
                rms = float(np.sqrt(np.average((pts @ n + d) ** 2, weights=wts)))
                if rms > cfg.merge_max_rms_m:
                    continue
                if best is None or dist[jb] < best[0]:
                    best = (float(dist[jb]), rb)
            if best is None:
                continue
            survivor, absorbed = self._survivor(ra, best[1], created)
            self._absorb(survivor, absorbed)
            alias[absorbed.id] = survivor.id
            queue.append(survivor.id)          # it may now reach further pieces
        return alias

    def _gap_view(self, ra: _Record, rb: _Record, pa: np.ndarray, pb: np.ndarray, t_behind: np.ndarray,
                  t_front: np.ndarray) -> tuple[float, float]:
        """(seen, hidden): the fractions of the gap segment pa -> pb (support points of ra and rb) that
        have a third map plane behind them (seen through) and in front of them or crossing them (hidden);
        (1, 0) for a gap longer than ``gap_max_m``."""
        cfg = self.config
        vs = self.voxel_size_m
        n = ra.normal
        length = float(np.linalg.norm(pb - pa))
        if length > cfg.gap_max_m:
            return 1.0, 0.0
        s = np.arange(1.5 * vs, length - 1.5 * vs + 1e-9, vs)
        if len(s) == 0:
            s = np.array([0.5 * length])
        g = pa[None, :] + (s / max(length, 1e-9))[:, None] * (pb - pa)[None, :]
        g = g - (g @ n + ra.offset)[:, None] * n[None, :]

        def third_along(t: np.ndarray) -> np.ndarray:
            col = g[:, None, :] + t[None, :, None] * n[None, None, :]          # (S, T, 3)
            owners = self._grid.owners_around(voxel_coords(col.reshape(-1, 3), vs)).reshape(len(s), -1)
            return ((owners > 0) & (owners != ra.id) & (owners != rb.id)).any(1)

        return float(third_along(-t_behind).mean()), float(third_along(t_front).mean())

    @staticmethod
    def _survivor(ra: _Record, rb: _Record, created: set[int]) -> tuple[_Record, _Record]:
        """Planes that existed before this fragment keep their ids; then the larger; then the older."""
        ka = (ra.id not in created, len(ra.keys), -ra.id)
        kb = (rb.id not in created, len(rb.keys), -rb.id)
        return (ra, rb) if ka >= kb else (rb, ra)

    def _absorb(self, survivor: _Record, absorbed: _Record) -> None:
        k = np.concatenate([survivor.keys, absorbed.keys])
        order = np.argsort(k, kind="stable")
        survivor.keys = k[order]
        survivor.points = np.concatenate([survivor.points, absorbed.points])[order]
        survivor.counts = np.concatenate([survivor.counts, absorbed.counts])[order]
        survivor.measured = np.concatenate([survivor.measured, absorbed.measured])[order]
        if absorbed.id in self._with_inferred:
            self._with_inferred.add(survivor.id)
        survivor.fragments_seen = sorted(set(survivor.fragments_seen) | set(absorbed.fragments_seen))
        self._grid.assign(unpack(absorbed.keys), survivor.id)
        del self._records[absorbed.id]
        self._refit(survivor.id)


def _plane_axes(normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors spanning the plane with unit ``normal``."""
    helper = np.array([1.0, 0.0, 0.0]) if abs(normal[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(helper, normal)
    u /= np.linalg.norm(u)
    return u, np.cross(normal, u)
