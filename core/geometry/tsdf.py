"""TSDF fusion of depth maps into a sparse voxel volume (the 'depth' geometry backend).

Grid: the global grid aligned at the world origin; voxel ``c`` (int64 (3,)) is the grid
point ``c * voxel_size_m`` (world metres, z up). Only voxels near observed surfaces are
allocated: valid depth pixels (on a grid of pixels finer than a voxel at the far end of
the depth range) are back-projected, their voxels are kept, and that set
is dilated by ``band_voxels`` along each axis (a cube neighbourhood), then clipped to
the fragment box. Each allocated voxel is then projected into every depth map and
fused with the usual projective TSDF rule (truncation ``truncation_m``, one unit of
weight per observation, observations more than ``truncation_m`` behind the surface
ignored). Everything runs vectorised in torch on the configured device.

Pixel convention: ``K`` maps a camera point to continuous image coordinates in which
pixel (col, row) covers [col, col+1) x [row, row+1), i.e. its centre is at
(col + 0.5, row + 0.5). ``PIXEL_CENTRE_OFFSET`` holds that 0.5.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from .fragments import FragmentBounds

#: continuous image coordinate of the centre of pixel 0 (see the module docstring)
PIXEL_CENTRE_OFFSET = 0.5

# voxel coords are packed into one int64 key: 21 bits per axis, offset so keys stay >= 0
_BITS = 21
_COORD_OFFSET = 1 << (_BITS - 1)  # coords must lie in [-2**20, 2**20) voxels (about +-42 km at 4 cm)
_MASK = (1 << _BITS) - 1
#: key increment of one voxel step along x, y, z
AXIS_STRIDES = (1 << (2 * _BITS), 1 << _BITS, 1)

#: voxel x view samples handled at once while integrating (bounds the temporary memory)
_SAMPLES_PER_CHUNK = 1 << 20
#: allocation on a dense occupancy grid of the fragment box (plus the band) up to this many voxels (one
#: byte each); larger boxes use the sorted sparse keys
_DENSE_BOX_MAX_VOXELS = 1 << 24


def pack_coords(coords: torch.Tensor) -> torch.Tensor:
    """(M, 3) int64 voxel coords -> (M,) int64 keys; a step along axis a adds ``AXIS_STRIDES[a]``."""
    c = coords.to(torch.int64) + _COORD_OFFSET
    return (c[:, 0] << (2 * _BITS)) | (c[:, 1] << _BITS) | c[:, 2]


def unpack_keys(keys: torch.Tensor) -> torch.Tensor:
    """(M,) int64 keys -> (M, 3) int64 voxel coords (inverse of ``pack_coords``)."""
    x = (keys >> (2 * _BITS)) & _MASK
    y = (keys >> _BITS) & _MASK
    z = keys & _MASK
    return torch.stack([x, y, z], dim=1) - _COORD_OFFSET


@dataclass
class SparseVolume:
    """A sparse TSDF volume on the global grid.

    coords:       (M, 3) int64 voxel indices; world position = coords * voxel_size_m.
    tsdf:         (M,) float32 signed distance / truncation_m, in [-1, 1]; > 0 in front of
                  the surface (free space, the side the cameras saw), < 0 behind it.
    weight:       (M,) float32 number of depth observations fused (> 0 for every voxel).
    voxel_size_m: grid spacing, metres.
    truncation_m: TSDF truncation distance, metres.
    bounds:       the fragment box the voxels were clipped to (None when not clipped).
    """

    coords: np.ndarray
    tsdf: np.ndarray
    weight: np.ndarray
    voxel_size_m: float
    truncation_m: float
    bounds: FragmentBounds | None = None
    stats: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return int(len(self.coords))

    @property
    def is_empty(self) -> bool:
        return len(self.coords) == 0

    @property
    def points_m(self) -> np.ndarray:
        """(M, 3) float64 world positions of the voxels, metres."""
        return self.coords.astype(np.float64) * self.voxel_size_m

    @staticmethod
    def empty(voxel_size_m: float, truncation_m: float, bounds: FragmentBounds | None = None) -> "SparseVolume":
        return SparseVolume(np.zeros((0, 3), np.int64), np.zeros(0, np.float32), np.zeros(0, np.float32),
                            float(voxel_size_m), float(truncation_m), bounds)


@dataclass
class DepthView:
    """One depth map with its camera: depth_m (h, w) float32 metres along camera z, 0 = invalid;
    K (3, 3) intrinsics of the depth image, pixels; pose_c2w (4, 4) camera-to-world."""

    depth_m: np.ndarray
    K: np.ndarray
    pose_c2w: np.ndarray


def _valid_depth(depth: torch.Tensor, min_depth_m: float, max_depth_m: float) -> torch.Tensor:
    return torch.isfinite(depth) & (depth > min_depth_m) & (depth <= max_depth_m)


def allocation_stride_px(K: np.ndarray, voxel_size_m: float, max_depth_m: float) -> int:
    """Pixel step for allocating voxels: the largest step whose footprint at ``max_depth_m`` on a
    surface facing the camera is at most one voxel (the dilation band closes gaps on slanted ones)."""
    f = float(min(K[0, 0], K[1, 1]))
    return max(1, int(np.floor(voxel_size_m * f / max(max_depth_m, 1e-6))))


@dataclass
class _ViewBatch:
    """Depth views of one image size stacked for batched work (torch, one device).

    depth (V, H, W) float32 with invalid depth set to 0; fx, fy, cx, cy (V,) float64 pixels;
    R (V, 3, 3) and t (V, 3) float64 camera-to-world; stride: allocation pixel step."""

    depth: torch.Tensor
    fx: torch.Tensor
    fy: torch.Tensor
    cx: torch.Tensor
    cy: torch.Tensor
    R: torch.Tensor
    t: torch.Tensor
    stride: int


def _view_batches(views: list[DepthView], dev: torch.device, voxel_size_m: float, min_depth_m: float,
                  max_depth_m: float) -> list[_ViewBatch]:
    """The views grouped by depth image size (usually one group)."""
    groups: dict[tuple[int, int], list[DepthView]] = {}
    for v in views:
        groups.setdefault(tuple(np.shape(v.depth_m)[:2]), []).append(v)
    batches = []
    for group in groups.values():
        depth = torch.as_tensor(np.stack([np.asarray(v.depth_m, np.float32) for v in group]), device=dev)
        depth = torch.where(_valid_depth(depth, min_depth_m, max_depth_m), depth, torch.zeros_like(depth))
        K = torch.as_tensor(np.stack([np.asarray(v.K, np.float64) for v in group]), device=dev)
        pose = torch.as_tensor(np.stack([np.asarray(v.pose_c2w, np.float64) for v in group]), device=dev)
        stride = min(allocation_stride_px(np.asarray(v.K, np.float64), voxel_size_m, max_depth_m) for v in group)
        batches.append(_ViewBatch(depth, K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2], pose[:, :3, :3],
                                  pose[:, :3, 3], stride))
    return batches


def _surface_voxel_keys(b: _ViewBatch, voxel_size_m: float) -> torch.Tensor:
    """Unique keys of the voxels holding the back-projected valid pixels of a view batch (every
    ``b.stride``-th pixel along rows and columns)."""
    coords = _surface_voxel_coords(b, voxel_size_m)
    return torch.unique(pack_coords(coords)) if coords.shape[0] else torch.zeros(0, dtype=torch.int64,
                                                                                 device=b.depth.device)


def _surface_voxel_coords(b: _ViewBatch, voxel_size_m: float) -> torch.Tensor:
    """Voxel coordinates (N, 3) int64 of the back-projected valid pixels of a view batch (every
    ``b.stride``-th pixel along rows and columns), repeated where pixels share a voxel."""
    s = b.stride
    sub = b.depth[:, ::s, ::s]  # (V, hs, ws)
    valid = (sub > 0).reshape(sub.shape[0], -1)
    if not bool(valid.any()):
        return torch.zeros((0, 3), dtype=torch.int64, device=b.depth.device)
    n_views, hs, ws = sub.shape
    dt = torch.float64
    cols = torch.arange(ws, device=sub.device, dtype=dt) * s + PIXEL_CENTRE_OFFSET
    rows = torch.arange(hs, device=sub.device, dtype=dt) * s + PIXEL_CENTRE_OFFSET
    xn = (cols[None, :] - b.cx[:, None]) / b.fx[:, None]  # (V, ws)
    yn = (rows[None, :] - b.cy[:, None]) / b.fy[:, None]  # (V, hs)
    z = sub.to(dt)
    cam = torch.stack([xn[:, None, :] * z, yn[:, :, None] * z, z], dim=1).reshape(n_views, 3, -1)
    world = torch.bmm(b.R, cam) + b.t[:, :, None]  # (V, 3, hs*ws)
    pts = world.permute(0, 2, 1)[valid]  # (N, 3) valid pixels only
    return torch.round(pts / voxel_size_m).to(torch.int64)


def _allocate_in_box(batches: list[_ViewBatch], voxel_size_m: float, lo: np.ndarray, hi: np.ndarray,
                     band_voxels: int) -> tuple[torch.Tensor, int]:
    """The voxels of the box lo <= c <= hi within ``band_voxels`` (a cube) of a surface voxel, as
    (M, 3) int64 coordinates in ascending key order, and the number of surface voxels within the band
    of the box: the result of the sparse allocation, on a dense occupancy grid of the box (no sort)."""
    dev = batches[0].depth.device
    b = int(max(band_voxels, 0))
    lo_t = torch.as_tensor(np.asarray(lo) - b, dtype=torch.int64, device=dev)
    shape = torch.as_tensor(np.asarray(hi) - np.asarray(lo) + 1 + 2 * b, dtype=torch.int64, device=dev)
    occupied = torch.zeros(tuple(int(s) for s in shape), dtype=torch.bool, device=dev)
    for batch in batches:
        c = _surface_voxel_coords(batch, voxel_size_m) - lo_t
        c = c[((c >= 0) & (c < shape)).all(dim=1)]
        occupied[c[:, 0], c[:, 1], c[:, 2]] = True
    n_surface = int(occupied.sum().item())
    grid = occupied
    for axis in range(3):                       # the cube, one axis at a time: OR of shifted copies
        out = grid.clone()
        n = grid.shape[axis]
        for step in range(1, b + 1):
            if step >= n:
                break
            out.narrow(axis, step, n - step).logical_or_(grid.narrow(axis, 0, n - step))
            out.narrow(axis, 0, n - step).logical_or_(grid.narrow(axis, step, n - step))
        grid = out
    inner = grid[b:grid.shape[0] - b, b:grid.shape[1] - b, b:grid.shape[2] - b]
    coords = torch.nonzero(inner) + torch.as_tensor(np.asarray(lo), dtype=torch.int64, device=dev)
    return coords, n_surface


def dilate_keys(keys: torch.Tensor, radius_voxels: int) -> torch.Tensor:
    """All keys within a cube of +-radius voxels of ``keys`` (separable: one axis at a time)."""
    if radius_voxels <= 0 or keys.numel() == 0:
        return keys
    steps = torch.arange(-radius_voxels, radius_voxels + 1, dtype=torch.int64, device=keys.device)
    for stride in AXIS_STRIDES:
        keys = torch.unique((keys[:, None] + steps[None, :] * stride).reshape(-1))
    return keys


def _sample_depth_at(depth: torch.Tensor, view: torch.Tensor, u: torch.Tensor, v: torch.Tensor,
                     discontinuity_m: float) -> torch.Tensor:
    """Depth of views (V, H, W) at samples (S,) given as view index and continuous pixel-centre
    coordinates u, v (pixel centre = integer) inside the image (-0.5 < u < W - 0.5, -0.5 < v < H - 0.5),
    float32 (S,).

    Bilinear where all four neighbours are valid (> 0) and within ``discontinuity_m`` of each
    other, nearest pixel elsewhere; 0 where invalid.
    """
    n_views, h, w = depth.shape
    flat = depth.reshape(-1)
    base = view * (h * w)

    def at(row: torch.Tensor, col: torch.Tensor) -> torch.Tensor:
        return flat[base + row * w + col]

    u0f, v0f = torch.floor(u), torch.floor(v)
    fu, fv = u - u0f, v - v0f
    u0 = torch.clamp(u0f, 0, w - 1).to(torch.int64)
    v0 = torch.clamp(v0f, 0, h - 1).to(torch.int64)
    u1 = torch.clamp(u0 + 1, max=w - 1)
    v1 = torch.clamp(v0 + 1, max=h - 1)
    d00, d01, d10, d11 = at(v0, u0), at(v0, u1), at(v1, u0), at(v1, u1)
    # the nearest pixel is one of the four corners (inside the image, rounding never leaves them)
    left = torch.clamp(torch.round(u), 0, w - 1).to(torch.int64) == u0
    top = torch.clamp(torch.round(v), 0, h - 1).to(torch.int64) == v0
    d_near = torch.where(left, torch.where(top, d00, d10), torch.where(top, d01, d11))
    lo = torch.minimum(torch.minimum(d00, d01), torch.minimum(d10, d11))
    hi = torch.maximum(torch.maximum(d00, d01), torch.maximum(d10, d11))
    ok = ((u0f >= 0) & (v0f >= 0) & (u0f + 1 <= w - 1) & (v0f + 1 <= h - 1)
          & (lo > 0) & ((hi - lo) < discontinuity_m))
    d_bi = (d00 * (1 - fu) * (1 - fv) + d01 * fu * (1 - fv) + d10 * (1 - fu) * fv + d11 * fu * fv)
    return torch.where(ok, d_bi, d_near)


def _integrate_batch(b: _ViewBatch, pts: torch.Tensor, truncation_m: float, min_depth_m: float):
    """Sum of truncated observations and number of observations of voxels ``pts`` (C, 3) float64
    world metres over the views of a batch: (obs_sum (C,) float64, count (C,) float64).

    Only the (view, voxel) pairs in front of the camera and inside its image sample the depth map."""
    rel = [pts[None, :, a] - b.t[:, a, None] for a in range(3)]                 # (V, C) each
    # R^T (p - t) per view, written out (a batched 3 x 3 product is slow on CPU)
    x, y, z = (rel[0] * b.R[:, 0, c, None] + rel[1] * b.R[:, 1, c, None] + rel[2] * b.R[:, 2, c, None]
               for c in range(3))
    n_views, h, w = b.depth.shape
    front = z > min_depth_m
    zs = torch.where(front, z, torch.ones_like(z))
    u = (b.fx[:, None] * x / zs + b.cx[:, None] - PIXEL_CENTRE_OFFSET).to(torch.float32)
    v = (b.fy[:, None] * y / zs + b.cy[:, None] - PIXEL_CENTRE_OFFSET).to(torch.float32)
    seen = front & (u > -0.5) & (u < w - 0.5) & (v > -0.5) & (v < h - 0.5)
    view, voxel = torch.nonzero(seen, as_tuple=True)
    d = _sample_depth_at(b.depth, view, u[view, voxel], v[view, voxel], discontinuity_m=truncation_m)
    sdf = d.to(torch.float64) - z[view, voxel]
    upd = (d > 0) & (sdf >= -truncation_m)
    obs = torch.clamp(sdf / truncation_m, max=1.0)
    obs_sum = torch.zeros(pts.shape[0], dtype=torch.float64, device=pts.device)
    count = torch.zeros(pts.shape[0], dtype=torch.float64, device=pts.device)
    obs_sum.index_add_(0, voxel[upd], obs[upd])
    count.index_add_(0, voxel[upd], torch.ones_like(obs[upd]))
    return obs_sum, count


def integrate_tsdf(views: list[DepthView], voxel_size_m: float, truncation_m: float, max_depth_m: float,
                   bounds: FragmentBounds | None = None, device: str | torch.device = "cpu",
                   min_depth_m: float = 0.05, band_voxels: int = 2) -> SparseVolume:
    """Fuse depth views into a sparse TSDF volume (see the module docstring).

    voxel_size_m, truncation_m, max_depth_m, min_depth_m: metres. Depth outside
    (min_depth_m, max_depth_m] counts as invalid. ``bounds``: keep only voxels inside this box.
    ``band_voxels``: allocation half-width around observed surface voxels, in voxels.
    Every observation has weight 1, so the fused value is the mean of the truncated observations.
    Returns an empty volume (no error) when no view has valid depth.
    """
    dev = torch.device(device)
    vs = float(voxel_size_m)
    trunc = float(truncation_m)
    batches = _view_batches(views, dev, vs, min_depth_m, max_depth_m) if views else []

    # 1. allocate: voxels of observed surface points, dilated into a band, clipped to the box
    if batches and bounds is not None and \
            int(np.prod(np.asarray(bounds.hi) - np.asarray(bounds.lo) + 1 + 2 * band_voxels)) <= _DENSE_BOX_MAX_VOXELS:
        coords, n_surface = _allocate_in_box(batches, vs, bounds.lo, bounds.hi, int(band_voxels))
        return _fuse(batches, coords, vs, trunc, min_depth_m, bounds, {"surface_voxels": n_surface})
    key_sets = [_surface_voxel_keys(b, vs) for b in batches]
    surface_keys = torch.unique(torch.cat(key_sets)) if key_sets else torch.zeros(0, dtype=torch.int64, device=dev)
    stats = {"surface_voxels": int(surface_keys.numel())}
    if surface_keys.numel() == 0:
        vol = SparseVolume.empty(vs, trunc, bounds)
        vol.stats = {**stats, "allocated_voxels": 0, "observed_voxels": 0}
        return vol
    coords = unpack_keys(dilate_keys(surface_keys, int(band_voxels)))
    if bounds is not None:
        lo = torch.as_tensor(bounds.lo, dtype=torch.int64, device=dev)
        hi = torch.as_tensor(bounds.hi, dtype=torch.int64, device=dev)
        coords = coords[((coords >= lo) & (coords <= hi)).all(dim=1)]
    return _fuse(batches, coords, vs, trunc, min_depth_m, bounds, stats)


def _fuse(batches: list[_ViewBatch], coords: torch.Tensor, vs: float, trunc: float, min_depth_m: float,
          bounds: FragmentBounds | None, stats: dict) -> SparseVolume:
    """Integrate every view into every allocated voxel ``coords`` (M, 3), in chunks of voxels."""
    dev = coords.device
    stats["allocated_voxels"] = int(coords.shape[0])
    if coords.shape[0] == 0:
        vol = SparseVolume.empty(vs, trunc, bounds)
        vol.stats = {**stats, "observed_voxels": 0}
        return vol
    obs_sum = torch.zeros(coords.shape[0], dtype=torch.float64, device=dev)
    count = torch.zeros(coords.shape[0], dtype=torch.float64, device=dev)
    for b in batches:
        chunk = max(1, _SAMPLES_PER_CHUNK // b.depth.shape[0])
        for start in range(0, coords.shape[0], chunk):
            pts = coords[start:start + chunk].to(torch.float64) * vs
            s_part, c_part = _integrate_batch(b, pts, trunc, min_depth_m)
            obs_sum[start:start + chunk] += s_part
            count[start:start + chunk] += c_part

    keep = count > 0
    stats["observed_voxels"] = int(keep.sum().item())
    tsdf = (obs_sum[keep] / count[keep]).to(torch.float32)
    return SparseVolume(coords=coords[keep].cpu().numpy(), tsdf=tsdf.cpu().numpy(),
                        weight=count[keep].to(torch.float32).cpu().numpy(), voxel_size_m=vs, truncation_m=trunc,
                        bounds=bounds, stats=stats)
