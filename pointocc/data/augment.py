"""The segmentation augmentation of the paper's recipe (numpy), applied to the points only:
rotation about z by U[-pi, pi), a random flip of x and/or y, an xy scale U(0.95, 1.05) and a
translation N(0, 0.1) m per axis. (The original occupancy config enables augmentation but its
loader never applies it; occupancy training here is not augmented by default either.)

`augment_occupancy` (opt-in, `pointocc train --occ-augment`) is not the original's: one of the
8 symmetries of the square occupancy grid (a flip of x and/or y, then a swap of x and y), applied
to the points and the ground-truth grid together. Each maps voxels onto voxels exactly, so the
labels need no resampling; it needs a grid centred on the sensor in x and y (and square for the
swap), which OpenOccupancy's and the presets' grids are.

`mix_sectors` (opt-in, `pointocc train --occ-mix P`, not the original's either) puts a random
azimuth sector of another scene, points and ground-truth columns, in a scene's place."""

from __future__ import annotations

import numpy as np

from .grid import grid_axes

SCALE_RANGE = (0.95, 1.05)
SECTOR_WIDTH = (np.pi / 4, np.pi)  # radians, the swapped sector's width is drawn uniformly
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


def grid_symmetry_points(points: np.ndarray, k: int) -> np.ndarray:
    """Points [N, C>=3] under grid symmetry k in 0..7 (a copy): bit 0 negates x, bit 1 negates
    y, then bit 2 swaps x and y."""
    out = points.copy()
    if k & 1:
        out[:, 0] = -out[:, 0]
    if k & 2:
        out[:, 1] = -out[:, 1]
    if k & 4:
        out[:, [0, 1]] = out[:, [1, 0]]
    return out


def grid_symmetry(grid: np.ndarray, k: int, first: int = 0) -> np.ndarray:
    """A grid whose axes first, first + 1 are x, y under grid symmetry k (a view).

    Voxel i along x has centre x0 + (i + 0.5) d; with x0 = -x1 its mirror -centre is the centre
    of voxel X - 1 - i, so negating x reverses the x axis exactly (likewise y), and swapping x
    and y transposes the two axes."""
    if k & 1:
        grid = np.flip(grid, first)
    if k & 2:
        grid = np.flip(grid, first + 1)
    if k & 4:
        grid = np.swapaxes(grid, first, first + 1)
    return grid


def undo_grid_symmetry(grid: np.ndarray, k: int, first: int = 0) -> np.ndarray:
    """The inverse of `grid_symmetry`: the swap undone first, then the flips (a view)."""
    if k & 4:
        grid = np.swapaxes(grid, first, first + 1)
    return grid_symmetry(grid, k & 3, first)


def augment_occupancy(
    points: np.ndarray, occupancy: np.ndarray, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Points [N, C>=3] and labels [X, X, Z] -> both under one random grid symmetry (copies)."""
    flip = rng.integers(0, 4)  # bit 0: x, bit 1: y
    swap = rng.integers(0, 2)
    k = int(flip) | int(swap) << 2
    return grid_symmetry_points(points, k), np.ascontiguousarray(grid_symmetry(occupancy, k))


def in_sector(xy: np.ndarray, start: float, width: float) -> np.ndarray:
    """bool [N]: the azimuth of xy [N, 2] lies in [start, start + width) (mod 2 pi)."""
    phi = np.arctan2(xy[:, 1], xy[:, 0])
    return np.mod(phi - start, 2 * np.pi) < width


def swap_sector(
    points: np.ndarray,
    occupancy: np.ndarray,
    other_points: np.ndarray,
    other_occupancy: np.ndarray,
    start: float,
    width: float,
    occ_range,
) -> tuple[np.ndarray, np.ndarray]:
    """Scene A (points [N, C], labels [X, Y, Z]) with the sector [start, start + width) of
    scene B in its place: A's points outside it, then B's inside; each label column from the
    scene whose sector holds the column's centre. Returns new arrays (points [N', C])."""
    if other_occupancy.shape != occupancy.shape:
        raise ValueError(
            f"both scenes' grids must have one shape, got {occupancy.shape} and "
            f"{other_occupancy.shape}"
        )
    keep = ~in_sector(points[:, :2], start, width)
    take = in_sector(other_points[:, :2], start, width)
    out = np.concatenate([points[keep], other_points[take]])
    xc, yc, _ = grid_axes(occupancy.shape, occ_range)
    centres = np.stack(np.meshgrid(xc, yc, indexing="ij"), axis=-1).reshape(-1, 2)
    column = in_sector(centres, start, width).reshape(len(xc), len(yc), 1)
    return out, np.where(column, other_occupancy, occupancy)


def mix_sectors(
    points: np.ndarray,
    occupancy: np.ndarray,
    other_points: np.ndarray,
    other_occupancy: np.ndarray,
    rng: np.random.Generator,
    occ_range,
) -> tuple[np.ndarray, np.ndarray]:
    """`swap_sector` with a sector drawn from rng: start U[-pi, pi), width U(SECTOR_WIDTH)."""
    start = rng.uniform(-np.pi, np.pi)
    width = rng.uniform(*SECTOR_WIDTH)
    return swap_sector(points, occupancy, other_points, other_occupancy, start, width, occ_range)
