"""Streamed trilinear x2 upsampling and argmax of coarse occupancy logits, in numpy.

Trilinear interpolation with align_corners=False and an integer factor 2 is separable, and along
one axis of length n it is, for coarse index i (neighbours clamped to [0, n - 1]):
    fine[2 i]     = 0.25 * coarse[i - 1] + 0.75 * coarse[i]
    fine[2 i + 1] = 0.75 * coarse[i]     + 0.25 * coarse[i + 1]
(the fine sample 2 i + t sits at coarse coordinate i - 0.25 + 0.5 t). The volume is processed in
slabs along x with one coarse plane of halo on each side, so at most
(K, 2 * slab, 2 * Y, 2 * Z) floats exist at a time, never the full (K, 2X, 2Y, 2Z) tensor
(713 MB for OpenOccupancy).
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


def occupancy_argmax(coarse: np.ndarray, slab: int = 8) -> np.ndarray:
    """Coarse logits (K, X, Y, Z) -> uint8 labels (2X, 2Y, 2Z) of the x2 trilinear upsampling."""
    k, nx, ny, nz = coarse.shape
    out = np.empty((2 * nx, 2 * ny, 2 * nz), np.uint8)
    for x0, fine in upsample_slabs(coarse, slab):
        out[x0 : x0 + fine.shape[1]] = fine.argmax(axis=0)
    return out
