"""Training fragments for the neural backend and their ground truth.

A :class:`Fragment` is what one training step sees: the keyframes of one fragment (colour, depth,
per-pixel plane ids, intrinsics, camera-to-world poses) and the table of the plane instances
(ids, unit normals, offsets, world frame ``n . x + d = 0``). Fragments come from the analytic
rooms of :mod:`.rooms` (``room_fragment``, saved with ``save_fragment`` as ``.npz``) or from a
``planarrecon synth`` scene folder (``synth_fragments``).

:class:`FragmentTargets` turns a fragment into per-voxel targets at any voxel centres of the
fragment's local frame (see :func:`local_frame`), as the official code does:

* occupancy: projective TSDF of the fragment's depth maps (depth beyond ``max_depth_m`` ignored)
  with truncation ``3 x`` the level's voxel size; occupied = ``|tsdf| < 0.999`` and observed in at
  least 2 views;
* plane label: the plane id of the nearest labelled surface point (back-projected depth with a
  plane id, one point per 2 cm) within 0.36 m, else -1;
* normal: the plane's unit normal turned towards the fragment's cameras; its anchor (nearest
  anchor normal) and residual (normal - anchor);
* distance: the signed distance along that normal from the voxel centre to the plane, metres;
* offset: the plane's centroid (mean of its surface points in the fragment, one per 4 cm) minus
  the voxel centre, metres.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree

from ..errors import InputError

#: labelled voxels lie within this distance of a labelled surface point, metres (official value)
LABEL_RADIUS_M = 0.36
#: occupied: |tsdf| below this (and seen in >= 2 views)
OCCUPIED_TSDF = 0.999


@dataclass
class Fragment:
    """One fragment of keyframes with ground truth.

    images:  (V, H, W, 3) uint8 RGB.   depth_m: (V, H, W) float32 metres along z, 0 = invalid.
    plane_ids: (V, H, W) int32 plane id per pixel, 0 = none / not planar.
    K:       (V, 3, 3) float64 intrinsics, pixels (pixel centres at +0.5).
    poses:   (V, 4, 4) float64 camera-to-world (world metres, z up; OpenCV camera axes).
    table_ids (P,) int64, table_normals (P, 3) unit, table_offsets (P,) metres: the planes, world.
    """

    images: np.ndarray
    depth_m: np.ndarray
    plane_ids: np.ndarray
    K: np.ndarray
    poses: np.ndarray
    table_ids: np.ndarray
    table_normals: np.ndarray
    table_offsets: np.ndarray
    name: str = ""

    @property
    def n_views(self) -> int:
        return int(self.images.shape[0])


def save_fragment(path: str | Path, frag: Fragment) -> Path:
    """Write a fragment as a compressed .npz (depth in millimetres, uint16), atomically."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp.npz")
    depth_mm = np.clip(np.round(frag.depth_m * 1000.0), 0, 65535).astype(np.uint16)
    np.savez_compressed(tmp, images=frag.images, depth_mm=depth_mm, plane_ids=frag.plane_ids.astype(np.uint16),
                        K=frag.K, poses=frag.poses, table_ids=frag.table_ids, table_normals=frag.table_normals,
                        table_offsets=frag.table_offsets, name=np.array(frag.name))
    os.replace(tmp, path)
    return path


def load_fragment(path: str | Path) -> Fragment:
    """Read a fragment written by ``save_fragment`` (InputError naming the file when it is not one)."""
    path = Path(path)
    try:
        with np.load(path) as z:
            frag = Fragment(images=z["images"], depth_m=z["depth_mm"].astype(np.float32) / 1000.0,
                            plane_ids=z["plane_ids"].astype(np.int32), K=z["K"].astype(np.float64),
                            poses=z["poses"].astype(np.float64), table_ids=z["table_ids"].astype(np.int64),
                            table_normals=z["table_normals"].astype(np.float64),
                            table_offsets=z["table_offsets"].astype(np.float64), name=str(z["name"]))
    except (OSError, KeyError, ValueError) as exc:
        raise InputError(f"not a training fragment ({exc})", path) from exc
    v = frag.images.shape[0]
    if (frag.images.ndim != 4 or frag.depth_m.shape != frag.images.shape[:3] or frag.plane_ids.shape != frag.images.shape[:3]
            or frag.K.shape != (v, 3, 3) or frag.poses.shape != (v, 4, 4)):
        raise InputError("training fragment arrays have inconsistent shapes", path)
    return frag


def room_fragment(seed: int, width: int = 256, height: int = 192, n_views: int = 9) -> Fragment:
    """An analytic room (``rooms.random_room(seed)``) seen by a random keyframe walk."""
    from .rooms import intrinsics, keyframe_walk, plane_table, random_room, render

    rng = np.random.default_rng(seed + 7919)
    quads, info = random_room(seed)
    poses = keyframe_walk(info, n_views, rng)
    K = intrinsics(width, height, rng.uniform(55, 75))
    imgs, depths, ids = [], [], []
    for p in poses:
        c, d, i = render(quads, K, p, width, height)
        noise = rng.normal(0, rng.uniform(0, 4), size=c.shape)            # sensor noise, a little
        gain = rng.uniform(0.85, 1.15)                                     # exposure changes
        imgs.append(np.clip(c.astype(np.float32) * gain + noise, 0, 255).astype(np.uint8))
        depths.append(d)
        ids.append(i.astype(np.int32))
    t_ids, t_n, t_d = plane_table(quads)
    return Fragment(np.stack(imgs), np.stack(depths), np.stack(ids), np.repeat(K[None], n_views, 0), poses,
                    t_ids, t_n, t_d, name=f"room{seed}")


def synth_fragments(scene_dir: str | Path, n_views: int = 9, translation_m: float = 0.1,
                    rotation_deg: float = 15.0, max_fragments: int | None = None) -> list[Fragment]:
    """Fragments of a ``planarrecon synth`` scene (keyframes by the pipeline's rule, 9 per fragment;
    a shorter tail is dropped); plane ids from gt/instance/N.png, planes from gt/planes.json."""
    import cv2

    from ..geometry.keyframes import KeyframeSelector
    from ..io.scannet import open_scannet_sequence

    scene_dir = Path(scene_dir)
    seq = open_scannet_sequence(scene_dir, estimate_up=False)
    if not seq.has_depth:
        raise InputError("the synth scene has no depth images", scene_dir)
    planes_path = scene_dir / "gt" / "planes.json"
    try:
        doc = json.loads(planes_path.read_text())
        recs = doc["planes"]
        t_ids = np.array([int(r["id"]) for r in recs], np.int64)
        t_n = np.array([r["normal"] for r in recs], np.float64).reshape(-1, 3)
        t_d = np.array([float(r["offset"]) for r in recs], np.float64)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise InputError(f"cannot read the ground-truth planes ({exc})", planes_path) from exc
    selector = KeyframeSelector(translation_m, rotation_deg)
    keys = [i for i in range(len(seq)) if selector.feed(i, seq.poses[i])]
    out = []
    for start in range(0, len(keys) - n_views + 1, n_views):
        frames = [seq.frame(i) for i in keys[start:start + n_views]]
        imgs, depths, ids, Ks = [], [], [], []
        for f in frames:
            h, w = f.color.shape[:2]
            inst_path = scene_dir / "gt" / "instance" / f"{f.name}.png"
            inst = cv2.imread(str(inst_path), cv2.IMREAD_UNCHANGED)
            if inst is None:
                raise InputError("missing or unreadable instance mask", inst_path)
            d = np.asarray(f.depth_m, np.float32)
            if d.shape != (h, w):
                d = cv2.resize(d, (w, h), interpolation=cv2.INTER_NEAREST)
            if inst.shape[:2] != (h, w):
                inst = cv2.resize(inst, (w, h), interpolation=cv2.INTER_NEAREST)
            imgs.append(f.color)
            depths.append(d)
            ids.append(inst.astype(np.int32))
            Ks.append(f.K_color)
        out.append(Fragment(np.stack(imgs), np.stack(depths), np.stack(ids), np.stack(Ks),
                            np.stack([f.pose for f in frames]), t_ids, t_n, t_d,
                            name=f"{scene_dir.name}_{start // n_views}"))
        if max_fragments is not None and len(out) >= max_fragments:
            break
    return out


# --------------------------------------------------------------------------- local frame

def local_frame(poses_c2w: np.ndarray) -> np.ndarray:
    """(4, 4) local_from_world of a fragment: the gravity-aligned frame of its middle keyframe.

    Origin at the middle camera's centre; z = world up; y = the camera's viewing direction
    projected onto the horizontal plane (x when the camera looks straight down or up); x = y x z.
    """
    mid = np.asarray(poses_c2w, np.float64)[len(poses_c2w) // 2]
    fwd = mid[:3, 2].copy()
    fwd[2] = 0.0
    if np.linalg.norm(fwd) < 1e-6:
        fwd = mid[:3, 0].copy()
        fwd[2] = 0.0
    fwd /= np.linalg.norm(fwd)
    up = np.array([0.0, 0.0, 1.0])
    right = np.cross(fwd, up)
    R = np.stack([right, fwd, up])            # rows: local axes in world coordinates
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ mid[:3, 3]
    return T


def anchor_normals(n_horizontal: int = 4) -> np.ndarray:
    """(2 + n_horizontal, 3) unit anchor normals in the local frame: up, down, then horizontal
    directions evenly spaced from +x (the paper's six: 2 horizontal planes, 4 vertical ones)."""
    a = np.arange(n_horizontal) * 2 * np.pi / n_horizontal
    hor = np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], axis=1)
    return np.vstack([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0], hor])


def table_rows(table_ids: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """(N,) int64 row of each id in ``table_ids`` (-1 where the id is not in the table)."""
    if len(table_ids) == 0 or len(ids) == 0:
        return np.full(len(ids), -1, np.int64)
    order = np.argsort(table_ids, kind="stable")
    sorted_ids = table_ids[order]
    pos = np.clip(np.searchsorted(sorted_ids, ids), 0, len(sorted_ids) - 1)
    return np.where(sorted_ids[pos] == ids, order[pos], -1).astype(np.int64)


def _voxel_keys(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """(N,) int64 key of the voxel of each point (N, 3) metres (+-20 km range at 1 cm)."""
    c = np.floor(points / voxel_m).astype(np.int64) + (1 << 20)
    return (c[:, 0] << 42) | (c[:, 1] << 21) | c[:, 2]


class FragmentTargets:
    """Per-voxel ground truth of one fragment, queried at voxel centres of its local frame (metres).

    Build once per fragment; ``at(centres, voxel_size_m)`` is vectorised torch/scipy.
    """

    def __init__(self, frag: Fragment, local_from_world: np.ndarray, anchors: np.ndarray,
                 max_depth_m: float = 3.0, truncation_voxels: float = 3.0, min_views: int = 2,
                 label_radius_m: float = LABEL_RADIUS_M):
        self.anchors = torch.as_tensor(anchors, dtype=torch.float32)
        self.max_depth_m = float(max_depth_m)
        self.truncation_voxels = float(truncation_voxels)
        self.min_views = min(int(min_views), frag.n_views)
        self.label_radius_m = float(label_radius_m)
        L = np.asarray(local_from_world, np.float64)
        c2l = L[None] @ frag.poses                                 # (V, 4, 4) camera-to-local
        self.R = torch.as_tensor(c2l[:, :3, :3], dtype=torch.float32)
        self.t = torch.as_tensor(c2l[:, :3, 3], dtype=torch.float32)
        self.K = torch.as_tensor(frag.K, dtype=torch.float32)
        depth = np.where((frag.depth_m > 0) & (frag.depth_m <= max_depth_m), frag.depth_m, 0.0)
        self.depth = torch.as_tensor(depth, dtype=torch.float32)
        self.camera_centres = c2l[:, :3, 3]

        # planes in the local frame, oriented towards the cameras
        n_w = np.asarray(frag.table_normals, np.float64).reshape(-1, 3)
        n_w = n_w / np.maximum(np.linalg.norm(n_w, axis=1, keepdims=True), 1e-12)
        n_l = n_w @ L[:3, :3].T
        d_l = np.asarray(frag.table_offsets, np.float64) - n_l @ L[:3, 3]
        side = n_l @ self.camera_centres.mean(0) + d_l
        flip = np.where(side < 0, -1.0, 1.0)
        n_l, d_l = n_l * flip[:, None], d_l * flip

        # labelled surface points (local frame), one per 2 cm voxel
        pts, pid = self._surface_points(frag, c2l, depth)
        prow = table_rows(np.asarray(frag.table_ids, np.int64), pid)
        keep = prow >= 0
        pts, prow = pts[keep], prow[keep]
        self.points = pts
        self.point_row = prow
        self.tree = cKDTree(pts) if len(pts) else None
        # per-plane centroid of its points, one per 4 cm voxel
        cent = np.zeros((len(frag.table_ids), 3))
        if len(pts):
            key = _voxel_keys(pts, 0.04) * 4096 + prow          # one point per (4 cm voxel, plane)
            _, first = np.unique(key, return_index=True)
            cnt = np.bincount(prow[first], minlength=len(cent)).astype(np.float64)
            for ax in range(3):
                cent[:, ax] = np.bincount(prow[first], weights=pts[first, ax], minlength=len(cent))
            cent /= np.maximum(cnt, 1)[:, None]
        self.plane_normals = torch.as_tensor(n_l, dtype=torch.float32)
        self.plane_offsets = torch.as_tensor(d_l, dtype=torch.float32)
        self.plane_centroids = torch.as_tensor(cent, dtype=torch.float32)
        self.table_ids = np.asarray(frag.table_ids, np.int64)

    @staticmethod
    def _surface_points(frag: Fragment, c2l: np.ndarray, depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Back-projected pixels with depth and a plane id, local frame, one per 2 cm voxel."""
        V, H, W = depth.shape
        uu, vv = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
        pts, ids = [], []
        for v in range(V):
            ok = (depth[v] > 0) & (frag.plane_ids[v] > 0)
            if not ok.any():
                continue
            z = depth[v][ok]
            K = frag.K[v]
            cam = np.stack([(uu[ok] - K[0, 2]) / K[0, 0] * z, (vv[ok] - K[1, 2]) / K[1, 1] * z, z], 1)
            pts.append(cam @ c2l[v, :3, :3].T + c2l[v, :3, 3])
            ids.append(frag.plane_ids[v][ok])
        if not pts:
            return np.zeros((0, 3)), np.zeros(0, np.int64)
        p = np.concatenate(pts)
        i = np.concatenate(ids).astype(np.int64)
        _, first = np.unique(_voxel_keys(p, 0.02), return_index=True)
        return p[first], i[first]

    def tsdf(self, centres: torch.Tensor, truncation_m: float) -> tuple[torch.Tensor, torch.Tensor]:
        """Projective TSDF (N,) in [-1, 1] and observation count (N,) at local centres (N, 3)."""
        cam = torch.einsum("vji,vnj->vni", self.R, centres[None] - self.t[:, None])   # R^T (x - t)
        z = cam[..., 2]
        zs = torch.where(z > 0.05, z, torch.ones_like(z))
        u = self.K[:, 0, 0, None] * cam[..., 0] / zs + self.K[:, 0, 2, None]
        v = self.K[:, 1, 1, None] * cam[..., 1] / zs + self.K[:, 1, 2, None]
        V, H, W = self.depth.shape
        col = torch.floor(u).long()
        row = torch.floor(v).long()
        inside = (z > 0.05) & (col >= 0) & (col < W) & (row >= 0) & (row < H)
        flat = (torch.arange(V)[:, None] * H * W + row.clamp(0, H - 1) * W + col.clamp(0, W - 1))
        d = torch.where(inside, self.depth.reshape(-1)[flat], torch.zeros_like(z))
        sdf = d - z
        obs = inside & (d > 0) & (sdf >= -truncation_m)
        val = torch.clamp(sdf / truncation_m, -1.0, 1.0)
        count = obs.sum(0)
        tsdf = torch.where(count > 0, (val * obs).sum(0) / count.clamp(min=1), torch.ones_like(count, dtype=val.dtype))
        return tsdf, count

    def at(self, centres: torch.Tensor, voxel_size_m: float) -> dict[str, torch.Tensor]:
        """Targets at local voxel centres (N, 3) metres of a level with ``voxel_size_m`` voxels:
        occupied (N,) bool, tsdf (N,), label (N,) int64 row of the plane table or -1, normal (N, 3),
        anchor (N,) int64, residual (N, 3), distance_m (N,), offset_m (N, 3) (zero where unlabelled)."""
        centres = centres.detach().float().cpu()
        tsdf, count = self.tsdf(centres, self.truncation_voxels * voxel_size_m)
        occupied = (tsdf.abs() < OCCUPIED_TSDF) & (count >= self.min_views)
        label = torch.full((len(centres),), -1, dtype=torch.int64)
        if self.tree is not None and len(centres):
            dist, idx = self.tree.query(centres.numpy().astype(np.float64), k=1,
                                        distance_upper_bound=self.label_radius_m)
            hit = np.isfinite(dist)
            lab = np.full(len(centres), -1, np.int64)
            lab[hit] = self.point_row[idx[hit]]
            label = torch.as_tensor(lab)
        has = label >= 0
        li = label.clamp(min=0)
        normal = torch.where(has[:, None], self.plane_normals[li] if len(self.plane_normals) else
                             torch.zeros(len(centres), 3), torch.zeros(len(centres), 3))
        offset_d = self.plane_offsets[li] if len(self.plane_offsets) else torch.zeros(len(centres))
        distance = torch.where(has, -((normal * centres).sum(1) + offset_d), torch.zeros(len(centres)))
        anchor = (normal @ self.anchors.T).argmax(1)
        residual = torch.where(has[:, None], normal - self.anchors[anchor], torch.zeros(len(centres), 3))
        cent = self.plane_centroids[li] if len(self.plane_centroids) else torch.zeros(len(centres), 3)
        offset = torch.where(has[:, None], cent - centres, torch.zeros(len(centres), 3))
        return {"occupied": occupied, "tsdf": tsdf, "label": label, "normal": normal, "anchor": anchor,
                "residual": residual, "distance_m": distance, "offset_m": offset}


def list_fragment_files(folder: str | Path) -> list[Path]:
    """The training fragments (*.npz) of a folder, sorted."""
    return sorted(p for p in Path(folder).glob("*.npz") if not p.name.endswith(".tmp.npz"))


def generate_room_fragments(folder: str | Path, count: int, first_seed: int = 0, width: int = 256,
                            height: int = 192, log=None) -> list[Path]:
    """Write ``count`` analytic room fragments ``room<seed>.npz`` into ``folder`` (existing ones kept)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for seed in range(first_seed, first_seed + count):
        path = folder / f"room{seed:05d}.npz"
        if not path.exists():
            save_fragment(path, room_fragment(seed, width, height))
            if log is not None:
                log(f"wrote {path.name}")
        out.append(path)
    return out


def downsample_fragment(frag: Fragment, width: int, height: int) -> Fragment:
    """The fragment at ``width x height``: colour by area averaging (as the network's input
    resize does), depth and plane ids by nearest neighbour, intrinsics scaled (pixel centres +0.5)."""
    import cv2

    h, w = frag.images.shape[1:3]
    if (w, h) == (width, height):
        return frag
    s = np.diag([width / w, height / h, 1.0])
    imgs = np.stack([cv2.resize(im, (width, height), interpolation=cv2.INTER_AREA) for im in frag.images])
    depth = np.stack([cv2.resize(d, (width, height), interpolation=cv2.INTER_NEAREST) for d in frag.depth_m])
    ids = np.stack([cv2.resize(i.astype(np.int32), (width, height), interpolation=cv2.INTER_NEAREST)
                    for i in frag.plane_ids])
    return Fragment(imgs, depth, ids, s[None] @ frag.K, frag.poses, frag.table_ids, frag.table_normals,
                    frag.table_offsets, name=frag.name)


def generate_synth_fragments(folder: str | Path, count: int, first_seed: int = 0, width: int = 256,
                             height: int = 192, frames: int = 90, render_scale: int = 2, log=None) -> list[Path]:
    """Write the fragments of ``count`` rendered synth rooms (seeds ``first_seed`` ...) into ``folder``
    as ``synth<seed>_<k>.npz``; rooms whose files exist are skipped.

    Each room is a ``planarrecon synth`` scene (the numpy 'preview' renderer: shaded materials, a
    headlight, sensor noise; exact depth) of ``frames`` frames at ``render_scale`` times the
    training size, split into fragments by the pipeline's keyframe rule and area-downsampled to
    ``width x height``, as the network sees bench frames. The scene folder itself is temporary.
    """
    import shutil
    import tempfile

    from ..synth.generate import SynthOptions, synthesize

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    out: list[Path] = []
    for seed in range(first_seed, first_seed + count):
        done = sorted(folder.glob(f"synth{seed:05d}_*.npz"))
        if done:
            out.extend(done)
            continue
        tmp = Path(tempfile.mkdtemp(prefix=f"synth{seed}_"))
        try:
            opts = SynthOptions(seed=seed, frames=frames, width=width * render_scale, height=height * render_scale,
                                depth_noise=False, engine="preview", overwrite=True)
            synthesize(tmp / "scene", opts, log=lambda _msg: None)
            for k, frag in enumerate(synth_fragments(tmp / "scene")):
                frag = downsample_fragment(frag, width, height)
                frag.name = f"synth{seed}_{k}"
                out.append(save_fragment(folder / f"synth{seed:05d}_{k}.npz", frag))
            if log is not None:
                log(f"wrote the fragments of synth room {seed}")
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    return out
