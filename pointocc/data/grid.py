"""Occupancy grids: checking them, the cell holding a point, the voxel centres (numpy only).

A grid is `occ_size` [X, Y, Z] voxels over `occ_range` (x_min, y_min, z_min, x_max, y_max, z_max)
in metres, indexed [x, y, z].
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

#: When resampling, a voxel centre this close (in target cells) below a target face counts as on
#: it, so centres that lie on a face in exact arithmetic all go to the upper cell despite rounding.
FACE_TOLERANCE = 1e-6


def check_occ_grid(
    occ_size: Sequence[int], occ_range: Sequence[float]
) -> tuple[tuple[int, int, int], tuple[float, ...]]:
    """`occ_size` as three positive ints and `occ_range` as six floats, max > min per axis.

    Raises:
        ValueError: naming what was expected and what was found.
    """
    size = tuple(int(n) for n in occ_size)
    if len(size) != 3 or min(size) < 1 or any(n != s for n, s in zip(size, occ_size)):
        raise ValueError(f"occ_size must be three positive ints [X, Y, Z], found {occ_size}")
    bounds = tuple(float(v) for v in occ_range)
    if len(bounds) != 6 or not np.isfinite(bounds).all():
        raise ValueError(
            f"occ_range must be six finite floats (x_min, y_min, z_min, x_max, y_max, z_max), "
            f"found {occ_range}"
        )
    if any(hi <= lo for lo, hi in zip(bounds[:3], bounds[3:])):
        raise ValueError(f"occ_range {bounds} needs max > min on every axis")
    return size, bounds


def _cell_of(
    centres: np.ndarray, occ_size: tuple[int, int, int], occ_range: tuple[float, ...]
) -> tuple[np.ndarray, np.ndarray]:
    """Target cell of metric points: half-open cells, faces within `FACE_TOLERANCE` snap up.

    Args:
        centres: float64 [V, 3] metric (x, y, z).
        occ_size, occ_range: the target grid (checked by `check_occ_grid`).

    Returns:
        (bool [V] inside the grid, int64 [V'] flat index [X, Y, Z] of the inside points).
    """
    lo, hi, n = np.array(occ_range[:3]), np.array(occ_range[3:]), np.array(occ_size)
    cell = np.floor((centres - lo) / ((hi - lo) / n) + FACE_TOLERANCE).astype(np.int64)
    inside = ((cell >= 0) & (cell < n)).all(axis=1)
    return inside, np.ravel_multi_index(tuple(cell[inside].T), occ_size)


def grid_axes(occ_size: tuple[int, int, int], occ_range: Sequence[float]) -> list[np.ndarray]:
    """Voxel centre coordinates of a grid along x, y, z: float64 [X], [Y], [Z] (metres)."""
    lo, hi = np.asarray(occ_range[:3], np.float64), np.asarray(occ_range[3:], np.float64)
    step = (hi - lo) / np.asarray(occ_size)
    return [lo[a] + (np.arange(occ_size[a]) + 0.5) * step[a] for a in range(3)]


def transform_grid(axes: Sequence[np.ndarray], matrix: np.ndarray) -> list[np.ndarray]:
    """The centres of a grid moved by a [4, 4] matrix, by broadcasting (no [N, 3] array).

    Args:
        axes: the centre coordinates along x, y, z, float [X], [Y], [Z] (`grid_axes`).
        matrix: float [4, 4], source frame -> destination frame.

    Returns:
        [x', y', z']: float64 [X, Y, Z] each, the destination coordinates of every centre.
    """
    x, y, z = axes[0][:, None, None], axes[1][None, :, None], axes[2][None, None, :]
    return [matrix[a, 0] * x + matrix[a, 1] * y + matrix[a, 2] * z + matrix[a, 3] for a in range(3)]
