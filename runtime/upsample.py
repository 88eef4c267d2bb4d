"""Trilinear x2 upsampling and argmax of coarse occupancy logits, in numpy.

Trilinear interpolation with align_corners=False and an integer factor 2 is separable, and along
one axis of length n it is, for coarse index i (neighbours clamped to [0, n - 1]):
    fine[2 i]     = 0.25 * coarse[i - 1] + 0.75 * coarse[i]
    fine[2 i + 1] = 0.75 * coarse[i]     + 0.25 * coarse[i + 1]
(the fine sample 2 i + t sits at coarse coordinate i - 0.25 + 0.5 t). The volume is processed in
slabs along x with one coarse plane of halo on each side, so at most
(K, 2 * slab, 2 * Y, 2 * Z) floats exist at a time, never the full (K, 2X, 2Y, 2Z) tensor
(713 MB for OpenOccupancy).

Labels need only the argmax, and a fine voxel's logits are a convex combination of its 8 coarse
neighbours: the fine voxels 2s - 1 and 2s of an axis both read the coarse s - 1 and s (clamped),
so the fine grid falls into blocks of 2 x 2 x 2 voxels that share their 8 coarse corners. Where
one class is the argmax of all 8, it is the argmax of every convex combination of them (and the
first of any tie, like argmax), so `occupancy_argmax` copies that class to the block; only a
mixed block is interpolated, its 8 fine voxels at once from one gather of its 8 corners. That
is exact, and most blocks of a real scene are uniform.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np


def upsample_axis_x2(x: np.ndarray, axis: int) -> np.ndarray:
    """Linear x2 upsampling along one axis, align_corners=False, edge-clamped."""
    n = x.shape[axis]
    prev = np.take(x, np.maximum(np.arange(n) - 1, 0), axis=axis)
    nxt = np.take(x, np.minimum(np.arange(n) + 1, n - 1), axis=axis)
    even = 0.25 * prev + 0.75 * x
    odd = 0.75 * x + 0.25 * nxt
    out = np.stack([even, odd], axis=axis + 1)  # (..., n, 2, ...)
    shape = list(x.shape)
    shape[axis] = 2 * n
    return out.reshape(shape)


def upsample_slabs(coarse: np.ndarray, slab: int = 8) -> Iterator[tuple[int, np.ndarray]]:
    """Yield (x0, fine logits (K, 2 * slab', 2Y, 2Z)) for consecutive x-slabs of (K, X, Y, Z)."""
    k, nx, ny, nz = coarse.shape
    for a in range(0, nx, slab):
        b = min(a + slab, nx)
        lo, hi = max(a - 1, 0), min(b + 1, nx)
        part = coarse[:, lo:hi]  # (K, hi-lo, Y, Z) with halo
        fine = upsample_axis_x2(part, 1)[:, 2 * (a - lo) : 2 * (a - lo) + 2 * (b - a)]
        # the halo planes only fed the x interpolation; y and z are whole
        fine = upsample_axis_x2(upsample_axis_x2(fine, 2), 3)
        yield 2 * a, fine


#: Per axis, the weights of a block's two fine voxels (rows t: fine 2s - 1, fine 2s) on its two
#: coarse taps (columns c: s - 1, s): fine 2s - 1 = 2(s - 1) + 1 is 0.75 / 0.25, fine 2s is
#: 0.25 / 0.75. A block's 8 fine voxels are `BLOCK_WEIGHTS` (8 x 8, (tx, ty, tz) x (cx, cy, cz))
#: times its 8 corners' logits.
AXIS_WEIGHTS = np.array([[0.75, 0.25], [0.25, 0.75]], np.float32)
BLOCK_WEIGHTS = np.kron(AXIS_WEIGHTS, np.kron(AXIS_WEIGHTS, AXIS_WEIGHTS))


def _corner_offsets(n: int, stride: int) -> np.ndarray:
    """(2, n + 1): flat offsets of block s's two coarse taps s - 1 and s along one axis, clamped
    to [0, n - 1] (the blocks s = 0 and s = n lie half outside the grid)."""
    s = np.arange(n + 1)
    return np.stack([np.clip(s - 1, 0, n - 1), np.minimum(s, n - 1)]) * stride


def occupancy_argmax(coarse: np.ndarray, chunk: int = 8192) -> np.ndarray:
    """Coarse logits (K, X, Y, Z) -> uint8 labels (2X, 2Y, 2Z) of the x2 trilinear upsampling.

    Works block by block: block s = (sx, sy, sz) in [0, X] x [0, Y] x [0, Z] holds the fine
    voxels 2s - 1 and 2s of each axis (those inside the grid), all interpolated from the same
    8 coarse corners s - 1 and s (clamped). A uniform block copies its class; a mixed one
    gathers its 8 corners once and gets its 8 fine voxels from one (8 x 8) product, `chunk`
    blocks at a time (one float32 matrix product through numpy's BLAS, then the argmax).

    Fastest when the logits lie channel-last in memory ((K, X, Y, Z) as a transposed view of an
    (X, Y, Z, K) array, as the pipeline's grid head writes them).
    """
    if chunk < 1:
        raise ValueError(f"chunk must be at least 1 block, got {chunk}")
    cl = np.ascontiguousarray(np.moveaxis(coarse, 0, -1))  # (X, Y, Z, K), no copy if already
    size, k = cl.shape[:3], cl.shape[3]
    label = cl.argmax(-1).astype(np.uint8)  # (X, Y, Z)
    padded = np.pad(label, 1, mode="edge")  # block s holds padded s and s + 1 on each axis
    corner = padded[:-1, :-1, :-1]  # (X + 1, Y + 1, Z + 1)
    uniform = np.ones(corner.shape, bool)
    for d in np.ndindex(2, 2, 2):
        uniform &= padded[tuple(slice(o, o + n + 1) for o, n in zip(d, size))] == corner
    # the fine grid with the half blocks' outer voxels, (2X + 2, 2Y + 2, 2Z + 2): fine voxel
    # 2s + t of each axis (t = 0, 1) belongs to block s; every block first takes its corner's
    # class (z repeated first, so the broadcast's inner rows are 2Z + 2 long)
    nx, ny, nz = size
    fy, fz = 2 * ny + 2, 2 * nz + 2
    full = np.empty((2 * nx + 2, fy, fz), np.uint8)
    full.reshape(nx + 1, 2, ny + 1, 2, fz)[...] = np.repeat(corner, 2, axis=2)[:, None, :, None]
    mixed = np.flatnonzero(~uniform)
    sx, sy, sz = np.unravel_index(mixed, corner.shape)
    first = 2 * sx * (fy * fz) + 2 * sy * fz + 2 * sz  # flat index of each mixed block's t = 0
    t = np.array(list(np.ndindex(2, 2, 2)))  # (8, 3) fine voxels in BLOCK_WEIGHTS' row order
    within = t[:, 0] * (fy * fz) + t[:, 1] * fz + t[:, 2]  # (8,)
    strides = (ny * nz, nz, 1)
    offsets = [_corner_offsets(n, st) for n, st in zip(size, strides)]  # per axis (2, n + 1)
    rows = cl.reshape(-1, k)  # (X*Y*Z, K)
    flat = full.reshape(-1)
    for a in range(0, len(mixed), chunk):
        taps = [o[:, si[a : a + chunk]] for o, si in zip(offsets, (sx, sy, sz))]  # (2, n) each
        corners = taps[0][:, None, None] + taps[1][None, :, None] + taps[2][None, None, :]
        logits = rows.take(corners.reshape(-1), axis=0).reshape(8, -1)  # (8 corners, n * K)
        fine = (BLOCK_WEIGHTS @ logits).reshape(8, -1, k)  # (8 fine voxels, n, K)
        flat[first[a : a + chunk][None, :] + within[:, None]] = fine.argmax(2)
    # fine index f = 2s + t - 1 along each axis: drop the half blocks' outer voxels
    return np.ascontiguousarray(full[1:-1, 1:-1, 1:-1])


def grid_labels(coarse: np.ndarray, ratio: int) -> np.ndarray:
    """Logits of the head's grid (K, X, Y, Z) -> uint8 labels of the full grid for a config's
    occ_coarse_ratio: 2 -> `occupancy_argmax` (x2 trilinear upsampling), 1 -> the argmax itself
    (the head answered the full grid; the first of any tie, like argmax)."""
    if ratio == 2:
        return occupancy_argmax(coarse)
    if ratio == 1:
        return np.moveaxis(coarse, 0, -1).argmax(-1).astype(np.uint8)
    raise ValueError(f"occupancy labels come from a grid coarsened by 1 or 2, not {ratio}")
