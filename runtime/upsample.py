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
neighbours (the 2x2x2 block {i - 1, i} or {i, i + 1} per axis, clamped). Where one class is the
argmax of all 8, it is the argmax of every convex combination of them (and the first of any
tie, like argmax), so `occupancy_argmax` interpolates only the fine voxels whose block is mixed
and copies the block's class elsewhere: exact, and most blocks of a real scene are uniform.
"""

from __future__ import annotations

import itertools
import os
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor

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


def _axis_taps(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per fine index f in [0, 2n): its block s = (f + 1) // 2 in [0, n], the block's coarse
    taps s - 1 and s clamped to [0, n - 1], and the first tap's weight (0.25 for even f = 2i,
    whose taps are i - 1 and i; 0.75 for odd f = 2i + 1, whose taps are i and i + 1)."""
    f = np.arange(2 * n)
    block = (f + 1) // 2
    first = np.where(f % 2 == 0, 0.25, 0.75).astype(np.float32)
    return block, np.clip(block - 1, 0, n - 1), np.minimum(block, n - 1), first


def occupancy_argmax(
    coarse: np.ndarray, chunk: int = 1 << 16, threads: int | None = None
) -> np.ndarray:
    """Coarse logits (K, X, Y, Z) -> uint8 labels (2X, 2Y, 2Z) of the x2 trilinear upsampling.

    Fastest when the logits lie channel-last in memory ((K, X, Y, Z) as a transposed view of an
    (X, Y, Z, K) array, as the pipeline's grid head writes them). The mixed blocks' voxels are
    interpolated `chunk` at a time on `threads` threads (default: one per CPU; numpy releases
    the GIL), each chunk writing its own voxels.
    """
    cl = np.ascontiguousarray(np.moveaxis(coarse, 0, -1))  # (X, Y, Z, K), no copy if already
    size = cl.shape[:3]
    label = cl.argmax(-1).astype(np.uint8)  # (X, Y, Z)
    padded = np.pad(label, 1, mode="edge")  # block s holds padded s and s + 1 on each axis
    corner = padded[:-1, :-1, :-1]  # (X + 1, Y + 1, Z + 1)
    uniform = np.ones(corner.shape, bool)
    for d in np.ndindex(2, 2, 2):
        uniform &= padded[tuple(slice(o, o + n + 1) for o, n in zip(d, size))] == corner
    taps = [_axis_taps(n) for n in size]
    blocks = np.ix_(*(t[0] for t in taps))
    out = corner[blocks]  # (2X, 2Y, 2Z): each fine voxel's block class
    mixed = np.flatnonzero(~uniform[blocks])  # fine voxels whose block is not uniform
    fine = np.unravel_index(mixed, out.shape)
    flat, rows = out.reshape(-1), cl.reshape(-1, cl.shape[3])  # rows: (X*Y*Z, K)
    strides = (size[1] * size[2], size[2], 1)

    def interpolate(a: int) -> None:
        part = [f[a : a + chunk] for f in fine]
        # per axis, the two (flat offset, weight) taps of each voxel
        axes = [
            ((lo[f] * st, w[f]), (hi[f] * st, 1 - w[f]))
            for f, (_, lo, hi, w), st in zip(part, taps, strides)
        ]
        acc = 0
        for (ox, wx), (oy, wy), (oz, wz) in itertools.product(*axes):
            acc = acc + rows.take(ox + oy + oz, axis=0) * (wx * wy * wz)[:, None]  # (n, K)
        flat[mixed[a : a + chunk]] = acc.argmax(1)

    starts = range(0, len(mixed), chunk)
    workers = threads or os.cpu_count() or 1
    if workers > 1 and len(starts) > 1:
        with ThreadPoolExecutor(min(workers, len(starts))) as pool:
            list(pool.map(interpolate, starts))
    else:
        for a in starts:
            interpolate(a)
    return out
