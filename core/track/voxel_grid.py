"""The global voxel -> plane-id hash of the plane map.

A block-sparse grid: a dict from block key to a dense int32 array of 16^3 voxels (0 = no plane).
Lookups and writes are vectorised over voxels; the Python-level work is one dict access per touched
block, so the cost of a query depends on the region it covers, never on the size of the map.
Voxel coordinates are integer indices ``floor(x / voxel_size_m)`` of world points (metres).
"""

from __future__ import annotations

import numpy as np

BLOCK_BITS = 4
BLOCK = 1 << BLOCK_BITS
_MASK = BLOCK - 1
_OFF = 1 << 20          # coordinates are packed in 21 bits each: +-2^20 voxels (+-42 km at 4 cm)

#: owners_around copies the box around its voxels into a dense array up to this many voxels (4 bytes each)
_DENSE_MAX_VOXELS = 1 << 23

#: the 26 neighbours and the voxel itself, (27, 3) int64
NEIGHBOURHOOD_27 = np.stack(np.meshgrid([-1, 0, 1], [-1, 0, 1], [-1, 0, 1], indexing="ij"), -1).reshape(-1, 3)


def pack(coords: np.ndarray) -> np.ndarray:
    """(M, 3) int64 voxel (or block) coordinates -> (M,) int64 keys; order-preserving per axis."""
    c = coords if coords.dtype == np.int64 else coords.astype(np.int64)
    return ((c[:, 0] + _OFF) << 42) | ((c[:, 1] + _OFF) << 21) | (c[:, 2] + _OFF)


def unpack(keys: np.ndarray) -> np.ndarray:
    """Inverse of :func:`pack`."""
    k = keys.astype(np.int64)
    return np.stack([(k >> 42) & 0x1FFFFF, (k >> 21) & 0x1FFFFF, k & 0x1FFFFF], 1) - _OFF


def voxel_coords(points_m: np.ndarray, voxel_size_m: float) -> np.ndarray:
    """Integer voxel coordinates (M, 3) int64 of world points (M, 3)."""
    return np.floor(np.asarray(points_m, np.float64) / voxel_size_m).astype(np.int64)


class BlockVoxelGrid:
    """Sparse map voxel -> plane id (int32, 0 = none)."""

    def __init__(self) -> None:
        self._blocks: dict[int, np.ndarray] = {}

    @property
    def n_blocks(self) -> int:
        return len(self._blocks)

    @staticmethod
    def _local_index(coords: np.ndarray) -> np.ndarray:
        local = coords & _MASK
        return (local[:, 0] << (2 * BLOCK_BITS)) | (local[:, 1] << BLOCK_BITS) | local[:, 2]

    def _stack(self, block_keys: np.ndarray) -> np.ndarray:
        """Dense copies (B, 4096) of the blocks with the given (sorted, unique) keys; zeros where absent."""
        stack = np.zeros((len(block_keys), BLOCK ** 3), np.int32)
        for b, key in enumerate(block_keys.tolist()):
            arr = self._blocks.get(key)
            if arr is not None:
                stack[b] = arr
        return stack

    def lookup(self, coords: np.ndarray) -> np.ndarray:
        """Plane id of each voxel (M, 3) int64 -> (M,) int32 (0 where none)."""
        coords = np.asarray(coords, np.int64).reshape(-1, 3)
        if len(coords) == 0 or not self._blocks:
            return np.zeros(len(coords), np.int32)
        ub, inv = np.unique(pack(coords >> BLOCK_BITS), return_inverse=True)
        return self._stack(ub)[inv.reshape(-1), self._local_index(coords)]

    def assign(self, coords: np.ndarray, ids: np.ndarray) -> None:
        """Set the plane id of voxels (0 clears). With repeated voxels, the last write wins."""
        coords = np.asarray(coords, np.int64).reshape(-1, 3)
        if len(coords) == 0:
            return
        ids = np.broadcast_to(np.asarray(ids, np.int32), (len(coords),))
        ub, inv = np.unique(pack(coords >> BLOCK_BITS), return_inverse=True)
        stack = self._stack(ub)
        stack[inv.reshape(-1), self._local_index(coords)] = ids
        for b, key in enumerate(ub.tolist()):
            if stack[b].any():
                self._blocks[key] = stack[b].copy()
            else:
                self._blocks.pop(key, None)

    def owners_around(self, coords: np.ndarray) -> np.ndarray:
        """Plane ids in the 27-neighbourhood of each voxel: (M, 27) int32."""
        coords = np.asarray(coords, np.int64).reshape(-1, 3)
        if len(coords) == 0 or not self._blocks:
            return np.zeros((len(coords), 27), np.int32)
        lo = coords.min(0) - 1
        shape = coords.max(0) + 2 - lo
        if int(np.prod(shape)) <= _DENSE_MAX_VOXELS:
            # a dense copy of the box around the voxels: the 27 lookups become index arithmetic
            dense = self._dense(lo, shape)
            flat = ((coords[:, 0] - lo[0]) * shape[1] + (coords[:, 1] - lo[1])) * shape[2] + (coords[:, 2] - lo[2])
            deltas = (NEIGHBOURHOOD_27[:, 0] * shape[1] + NEIGHBOURHOOD_27[:, 1]) * shape[2] + NEIGHBOURHOOD_27[:, 2]
            return np.take(dense, flat[:, None] + deltas[None, :])
        # a wide spread of voxels: the blocks that can hold a neighbour (those of the voxels, dilated
        # by one block)
        centre_blocks = unpack(np.unique(pack(coords >> BLOCK_BITS)))
        ub = np.unique(pack((centre_blocks[:, None, :] + NEIGHBOURHOOD_27[None]).reshape(-1, 3)))
        stack = self._stack(ub)
        nb = (coords[:, None, :] + NEIGHBOURHOOD_27[None, :, :]).reshape(-1, 3)
        rows = np.searchsorted(ub, pack(nb >> BLOCK_BITS))
        return stack[rows, self._local_index(nb)].reshape(len(coords), 27)

    def _dense(self, lo: np.ndarray, shape: np.ndarray) -> np.ndarray:
        """The plane ids of the voxel box [lo, lo + shape) as a flat (prod(shape),) int32 array (C order)."""
        dense = np.zeros(tuple(int(s) for s in shape), np.int32)
        b_lo = lo >> BLOCK_BITS
        b_hi = (lo + shape - 1) >> BLOCK_BITS
        grid = np.stack(np.meshgrid(*[np.arange(b_lo[a], b_hi[a] + 1) for a in range(3)], indexing="ij"), -1)
        blocks = grid.reshape(-1, 3)
        for b, key in zip(blocks, pack(blocks).tolist()):
            block = self._blocks.get(key)
            if block is None:
                continue
            origin = b << BLOCK_BITS
            src_lo = np.maximum(lo - origin, 0)
            src_hi = np.minimum(lo + shape - origin, BLOCK)
            d0 = origin + src_lo - lo
            d1 = d0 + src_hi - src_lo
            dense[d0[0]:d1[0], d0[1]:d1[1], d0[2]:d1[2]] = \
                block.reshape(BLOCK, BLOCK, BLOCK)[src_lo[0]:src_hi[0], src_lo[1]:src_hi[1], src_lo[2]:src_hi[2]]
        return dense.reshape(-1)
