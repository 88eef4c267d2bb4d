"""The segmentation augmentation of the paper's recipe (numpy), applied to the points only:
rotation about z by U[-pi, pi), a random flip of x and/or y, an xy scale U(0.95, 1.05) and a
translation N(0, 0.1) m per axis. (The original occupancy config enables augmentation but its
loader never applies it; occupancy training here is not augmented by default either.)

`augment_occupancy` (opt-in, `pointocc train --occ-augment`) is not the original's: one of the
8 symmetries of the square occupancy grid (a flip of x and/or y, then a swap of x and y), applied
to the points and the ground-truth grid together. Each maps voxels onto voxels exactly, so the
labels need no resampling; it needs a grid centred on the sensor in x and y (and square for the
swap), which OpenOccupancy's and the presets' grids are."""

from __future__ import annotations

import numpy as np

SCALE_RANGE = (0.95, 1.05)
TRANSLATION_STD = 0.1


def augment_points(points: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Return a transformed copy of points [N, C>=3] (columns 3.. unchanged)."""
    out = points.copy()
    angle = rng.uniform(-np.pi, np.pi)
    c, s = np.cos(angle), np.sin(angle)
    x, y = out[:, 0].copy(), out[:, 1].copy()
    out[:, 0], out[:, 1] = c * x - s * y, s * x + c * y
    flip = rng.integers(0, 4)  # 0 none, 1 x, 2 y, 3 both
    if flip & 1:
        out[:, 0] = -out[:, 0]
    if flip & 2:
        out[:, 1] = -out[:, 1]
    out[:, :2] *= rng.uniform(*SCALE_RANGE)
    out[:, :3] += rng.normal(0.0, TRANSLATION_STD, 3).astype(out.dtype)
    return out


def check_occupancy_symmetric(occ_size, occ_range) -> None:
    """Raise unless the grid maps onto itself under the flips and the swap of x and y."""
    x0, y0, _, x1, y1, _ = occ_range
    if not (x0 == -x1 and y0 == -y1 and occ_size[0] == occ_size[1] and x1 == y1):
        raise ValueError(
            "occupancy augmentation needs a square grid centred on the sensor in x and y; "
            f"found occ_size {tuple(occ_size)}, occ_range {tuple(occ_range)}"
        )


def augment_occupancy(
    points: np.ndarray, occupancy: np.ndarray, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Points [N, C>=3] and labels [X, X, Z] -> both under one random grid symmetry (copies).

    Voxel i along x has centre x0 + (i + 0.5) d; with x0 = -x1 its mirror -centre is the centre
    of voxel X - 1 - i, so negating x reverses the grid's first axis exactly (likewise y), and
    swapping x and y transposes the grid's first two axes.
    """
    out, occ = points.copy(), occupancy
    flip = rng.integers(0, 4)  # bit 0: x, bit 1: y
    swap = rng.integers(0, 2)
    if flip & 1:
        out[:, 0], occ = -out[:, 0], occ[::-1]
    if flip & 2:
        out[:, 1], occ = -out[:, 1], occ[:, ::-1]
    if swap:
        out[:, [0, 1]] = out[:, [1, 0]]
        occ = occ.transpose(1, 0, 2)
    return out, np.ascontiguousarray(occ)
