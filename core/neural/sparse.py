"""Sparse 3D convolution in pure torch: a coordinate hash of sorted int64 keys + ``torch.searchsorted``.

A :class:`SparseTensor` holds active voxels ``coords`` (N, 4) int64 ``[batch, x, y, z]`` (integer
lattice indices of one resolution level) and their features ``feats`` (N, C). Convolutions gather
neighbour features through a neighbour table (N_out, K) of row indices into ``feats`` (missing
neighbours point at an extra zero row), so one kernel application is one matrix product
``(N_out, K * C_in) @ (K * C_in, C_out)``; autograd differentiates through the gathers.

* :class:`SubMConv3d`: submanifold convolution, output sites = input sites (odd kernel, centred).
  Equals a dense ``conv3d(padding=k // 2)`` of the zero-filled grid, read at the active sites.
* :class:`DownConv3d`: kernel 2, stride 2: output sites = ``floor(c / 2)`` of the inputs. Equals a
  dense ``conv3d(kernel_size=2, stride=2)`` read at the active coarse sites.
* :class:`UpConv3d`: transposed kernel 2, stride 2 onto given fine sites (e.g. a skip connection's):
  each fine site gets ``W[offset]^T x[parent]``. Equals a dense ``conv_transpose3d(kernel_size=2,
  stride=2)`` read at those sites.

Neighbour tables are cached on the tensor (shared by every tensor with the same coords through
:meth:`SparseTensor.with_feats`), so a stack of convolutions at one level builds them once.
"""

from __future__ import annotations

import itertools
import math

import torch
from torch import nn

# key layout: 10 bits batch, 3 x 17 bits coordinate (offset so keys stay >= 0)
_COORD_BITS = 17
_COORD_OFFSET = 1 << (_COORD_BITS - 1)   # coords must lie in [-65536, 65536)
_BATCH_BITS = 10


def pack_keys(coords: torch.Tensor) -> torch.Tensor:
    """(N, 4) int64 ``[batch, x, y, z]`` -> (N,) int64 keys; order of keys = lexicographic order."""
    c = coords.to(torch.int64)
    b = c[:, 0]
    xyz = c[:, 1:] + _COORD_OFFSET
    return (((b << _COORD_BITS | xyz[:, 0]) << _COORD_BITS | xyz[:, 1]) << _COORD_BITS) | xyz[:, 2]


def unpack_keys(keys: torch.Tensor) -> torch.Tensor:
    """(N,) int64 keys -> (N, 4) int64 ``[batch, x, y, z]`` (inverse of ``pack_keys``)."""
    mask = (1 << _COORD_BITS) - 1
    z = (keys & mask) - _COORD_OFFSET
    y = ((keys >> _COORD_BITS) & mask) - _COORD_OFFSET
    x = ((keys >> (2 * _COORD_BITS)) & mask) - _COORD_OFFSET
    b = keys >> (3 * _COORD_BITS)
    return torch.stack([b, x, y, z], dim=1)


def coords_in_range(coords: torch.Tensor) -> bool:
    """Whether every coordinate fits the key layout."""
    if coords.numel() == 0:
        return True
    xyz = coords[:, 1:]
    b = coords[:, 0]
    return bool((xyz >= -_COORD_OFFSET).all() and (xyz < _COORD_OFFSET).all()
                and (b >= 0).all() and (b < (1 << _BATCH_BITS)).all())


class CoordHash:
    """Look-up of voxel keys in a sorted key array."""

    def __init__(self, coords: torch.Tensor):
        keys = pack_keys(coords)
        self.sorted_keys, self.order = torch.sort(keys)
        self.n = int(keys.numel())

    def find(self, coords: torch.Tensor) -> torch.Tensor:
        """(M,) int64 row index of each query coord (M, 4), or -1 where it is not active."""
        if self.n == 0 or coords.numel() == 0:
            return torch.full((coords.shape[0],), -1, dtype=torch.int64, device=coords.device)
        q = pack_keys(coords)
        pos = torch.searchsorted(self.sorted_keys, q)
        pos_c = pos.clamp(max=self.n - 1)
        hit = self.sorted_keys[pos_c] == q
        return torch.where(hit, self.order[pos_c], torch.full_like(pos_c, -1))


def kernel_offsets(kernel_size: int, device: torch.device | str = "cpu", centred: bool = True) -> torch.Tensor:
    """(K^3, 3) int64 offsets in C order over (x, y, z): index ``(i * k + j) * k + l`` is offset
    ``(i, j, l)`` (minus ``k // 2`` when centred), the order of a dense conv weight's last 3 dims."""
    r = range(kernel_size)
    off = torch.tensor(list(itertools.product(r, r, r)), dtype=torch.int64, device=device)
    return off - kernel_size // 2 if centred else off


class SparseTensor:
    """Active voxels ``coords`` (N, 4) int64 [batch, x, y, z] with features ``feats`` (N, C)."""

    def __init__(self, coords: torch.Tensor, feats: torch.Tensor, cache: dict | None = None):
        if coords.ndim != 2 or coords.shape[1] != 4:
            raise ValueError(f"coords must be (N, 4) [batch, x, y, z], got {tuple(coords.shape)}")
        if feats.shape[0] != coords.shape[0]:
            raise ValueError(f"{feats.shape[0]} feature rows for {coords.shape[0]} coords")
        self.coords = coords.to(torch.int64)
        self.feats = feats
        self.cache = cache if cache is not None else {}

    def __len__(self) -> int:
        return int(self.coords.shape[0])

    def with_feats(self, feats: torch.Tensor) -> "SparseTensor":
        """Same sites (and cached tables), new features."""
        return SparseTensor(self.coords, feats, self.cache)

    @property
    def hash(self) -> CoordHash:
        if "hash" not in self.cache:
            self.cache["hash"] = CoordHash(self.coords)
        return self.cache["hash"]

    def neighbour_table(self, kernel_size: int, dilation: int = 1) -> torch.Tensor:
        """(N, K^3) int64: row of the neighbour at each kernel offset, N (the zero row) where absent."""
        key = ("subm", kernel_size, dilation)
        if key not in self.cache:
            off = kernel_offsets(kernel_size, self.coords.device) * dilation
            q = self.coords[:, None, :].repeat(1, off.shape[0], 1)
            q[:, :, 1:] += off[None]
            idx = self.hash.find(q.reshape(-1, 4)).reshape(len(self), -1)
            self.cache[key] = torch.where(idx < 0, torch.full_like(idx, len(self)), idx)
        return self.cache[key]

    def coarse(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The stride-2 parent sites: (coarse coords (M, 4), parent row of each site (N,), child offset
        index 0..7 of each site (N,) = ox * 4 + oy * 2 + oz)."""
        if "coarse" not in self.cache:
            c = self.coords.clone()
            c[:, 1:] = torch.div(self.coords[:, 1:], 2, rounding_mode="floor")
            keys, inverse = torch.unique(pack_keys(c), return_inverse=True)
            parents = unpack_keys(keys)
            o = self.coords[:, 1:] - 2 * c[:, 1:]
            self.cache["coarse"] = (parents, inverse, o[:, 0] * 4 + o[:, 1] * 2 + o[:, 2])
        return self.cache["coarse"]


def _gather_rows(feats: torch.Tensor, table: torch.Tensor) -> torch.Tensor:
    """feats (N, C), table (M, K) rows in [0, N] (N = zero row) -> (M, K * C)."""
    padded = torch.cat([feats, feats.new_zeros(1, feats.shape[1])], dim=0)
    return padded[table].reshape(table.shape[0], -1)


def _init_weight(w: torch.Tensor, fan_in: int) -> None:
    bound = 1.0 / math.sqrt(max(1, fan_in))
    nn.init.uniform_(w, -bound * math.sqrt(3.0), bound * math.sqrt(3.0))


class SubMConv3d(nn.Module):
    """Submanifold convolution: same sites in and out. weight (K^3, C_in, C_out)."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3, bias: bool = False,
                 dilation: int = 1):
        super().__init__()
        if kernel_size % 2 != 1:
            raise ValueError("submanifold kernels must be odd")
        self.in_channels, self.out_channels = in_channels, out_channels
        self.kernel_size, self.dilation = kernel_size, dilation
        self.weight = nn.Parameter(torch.empty(kernel_size ** 3, in_channels, out_channels))
        _init_weight(self.weight, kernel_size ** 3 * in_channels)
        self.bias = nn.Parameter(torch.zeros(out_channels)) if bias else None

    def forward(self, x: SparseTensor) -> SparseTensor:
        table = x.neighbour_table(self.kernel_size, self.dilation)
        out = _gather_rows(x.feats, table) @ self.weight.reshape(-1, self.out_channels)
        if self.bias is not None:
            out = out + self.bias
        return x.with_feats(out)


class DownConv3d(nn.Module):
    """Kernel 2, stride 2 convolution onto the parent sites floor(c / 2). weight (8, C_in, C_out)."""

    def __init__(self, in_channels: int, out_channels: int, bias: bool = False):
        super().__init__()
        self.in_channels, self.out_channels = in_channels, out_channels
        self.weight = nn.Parameter(torch.empty(8, in_channels, out_channels))
        _init_weight(self.weight, 8 * in_channels)
        self.bias = nn.Parameter(torch.zeros(out_channels)) if bias else None

    def forward(self, x: SparseTensor) -> SparseTensor:
        parents, inverse, k = x.coarse()
        table = torch.full((parents.shape[0], 8), len(x), dtype=torch.int64, device=x.coords.device)
        table[inverse, k] = torch.arange(len(x), device=x.coords.device)
        out = _gather_rows(x.feats, table) @ self.weight.reshape(-1, self.out_channels)
        if self.bias is not None:
            out = out + self.bias
        return SparseTensor(parents, out)


class UpConv3d(nn.Module):
    """Transposed kernel 2, stride 2 convolution from coarse sites onto fine ``target`` sites.

    weight (8, C_in, C_out); a fine site c gets ``x[floor(c / 2)] @ W[offset(c)]`` (zero, plus bias,
    where its parent is not active)."""

    def __init__(self, in_channels: int, out_channels: int, bias: bool = False):
        super().__init__()
        self.in_channels, self.out_channels = in_channels, out_channels
        self.weight = nn.Parameter(torch.empty(8, in_channels, out_channels))
        _init_weight(self.weight, in_channels)
        self.bias = nn.Parameter(torch.zeros(out_channels)) if bias else None

    def forward(self, x: SparseTensor, target: SparseTensor) -> SparseTensor:
        parents, _, k = target.coarse()
        rows = x.hash.find(parents)                         # parent site -> row of x (-1: absent)
        all_k = x.feats @ self.weight.permute(1, 0, 2).reshape(self.in_channels, -1)   # (M, 8 * C_out)
        all_k = torch.cat([all_k, all_k.new_zeros(1, all_k.shape[1])], dim=0).reshape(-1, 8, self.out_channels)
        _, inverse, _ = target.coarse()
        r = rows[inverse]
        r = torch.where(r < 0, torch.full_like(r, len(x)), r)
        out = all_k[r, k]
        if self.bias is not None:
            out = out + self.bias
        return target.with_feats(out)


def children(coords: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The 8 children (2c + o) of each site (N, 4): (child coords (8N, 4), parent row (8N,))."""
    off = kernel_offsets(2, coords.device, centred=False)          # (8, 3)
    ch = coords[:, None, :].repeat(1, 8, 1)
    ch[:, :, 1:] = 2 * ch[:, :, 1:] + off[None]
    parent = torch.arange(coords.shape[0], device=coords.device).repeat_interleave(8)
    return ch.reshape(-1, 4), parent


class SparseBNReLU(nn.Module):
    """BatchNorm1d + ReLU on the features."""

    def __init__(self, channels: int):
        super().__init__()
        self.bn = nn.BatchNorm1d(channels)

    def forward(self, x: SparseTensor) -> SparseTensor:
        return x.with_feats(torch.relu(self.bn(x.feats)))


class ConvBlock(nn.Module):
    """SubM conv -> BN -> ReLU."""

    def __init__(self, cin: int, cout: int, kernel_size: int = 3):
        super().__init__()
        self.conv = SubMConv3d(cin, cout, kernel_size)
        self.act = SparseBNReLU(cout)

    def forward(self, x: SparseTensor) -> SparseTensor:
        return self.act(self.conv(x))


class ResBlock(nn.Module):
    """Two SubM convs with a residual connection (1x1 projection when the width changes)."""

    def __init__(self, cin: int, cout: int):
        super().__init__()
        self.c1 = SubMConv3d(cin, cout)
        self.b1 = nn.BatchNorm1d(cout)
        self.c2 = SubMConv3d(cout, cout)
        self.b2 = nn.BatchNorm1d(cout)
        self.proj = nn.Linear(cin, cout, bias=False) if cin != cout else None

    def forward(self, x: SparseTensor) -> SparseTensor:
        h = torch.relu(self.b1(self.c1(x).feats))
        h = self.b2(self.c2(x.with_feats(h)).feats)
        skip = x.feats if self.proj is None else self.proj(x.feats)
        return x.with_feats(torch.relu(h + skip))
