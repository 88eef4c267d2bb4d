"""OpenOccupancy-nuScenes ground truth as dense labels (numpy only).

Its sparse `[z, y, x, cls]` rows become labels on its own 512 x 512 x 40 grid
(`openoccupancy_dense`) or on any other grid (`openoccupancy_resampled`).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .grid import _cell_of, check_occ_grid

#: OpenOccupancy-nuScenes grid size [x, y, z] (0.2 m voxels over [-51.2, -51.2, -5, 51.2, 51.2, 3]).
OPENOCCUPANCY_SIZE: tuple[int, int, int] = (512, 512, 40)

#: OpenOccupancy-nuScenes metric range (x_min, y_min, z_min, x_max, y_max, z_max), LiDAR frame.
OPENOCCUPANCY_RANGE: tuple[float, float, float, float, float, float] = (
    -51.2, -51.2, -5.0, 51.2, 51.2, 3.0,
)  # fmt: skip


def _openoccupancy_rows(rows: np.ndarray, size: tuple[int, int, int]) -> np.ndarray:
    """Checked OpenOccupancy rows as int64 [N, 4] (z, y, x, cls) for a grid of `size` [X, Y, Z]."""
    rows = np.asarray(rows)
    if rows.ndim != 2 or rows.shape[1] != 4:
        raise ValueError(f"OpenOccupancy rows must be [N, 4] (z, y, x, cls), found {rows.shape}")
    rows = rows.astype(np.int64)
    if rows.shape[0] == 0:
        return rows
    z, y, x, cls = rows.T
    for name, v, n in (("x", x, size[0]), ("y", y, size[1]), ("z", z, size[2])):
        if v.min() < 0 or v.max() >= n:
            raise ValueError(
                f"OpenOccupancy {name} indices must be in 0..{n - 1} for a grid of {size}, found "
                f"{int(v.min())}..{int(v.max())}"
            )
    if cls.min() < 0 or cls.max() >= 255:
        raise ValueError(f"OpenOccupancy classes must be in 0..254, found {cls.min()}..{cls.max()}")
    return rows


def _majority(
    index: np.ndarray, cls: np.ndarray, noise_last: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """The most frequent class per index, ties going to the smallest class id.

    Args:
        index: int64 [N] voxel index of every vote.
        cls: int64 [N] class of every vote, 0..254 (0 = noise).
        noise_last: rank noise (0) below every other class, so it wins only where it is alone.

    Returns:
        (int64 [V] sorted unique indices, int64 [V] their winning class).
    """
    pairs, counts = np.unique(index * 256 + cls, return_counts=True)
    pi, pc = pairs // 256, pairs % 256
    noise_rank = (pc == 0) if noise_last else np.zeros(len(pc), bool)
    order = np.lexsort((pc, -counts, noise_rank, pi))  # per index: best rank, most votes, smallest
    pi, pc = pi[order], pc[order]
    first = np.ones(len(pi), bool)
    first[1:] = pi[1:] != pi[:-1]
    return pi[first], pc[first]


def _as_label(cls: np.ndarray) -> np.ndarray:
    """OpenOccupancy classes (int [V]) as labels (uint8 [V]): noise 0 -> 255 (ignore)."""
    return np.where(cls == 0, 255, cls).astype(np.uint8)


def openoccupancy_dense(
    rows: np.ndarray, size: tuple[int, int, int] = OPENOCCUPANCY_SIZE
) -> np.ndarray:
    """Dense OpenOccupancy labels from its sparse `[z, y, x, cls]` rows.

    Voxels without a row are empty (0); class 0 (noise) becomes 255 (ignore). When several rows
    name the same voxel the most frequent class wins, ties going to the smallest class id.

    Args:
        rows: integer [N, 4], rows [z, y, x, cls] (the `occupancy/<lidar_token>.npy` content).
        size: grid size [X, Y, Z].

    Returns:
        uint8 [X, Y, Z], 0 = empty, 1..16 classes, 255 = ignore.
    """
    rows = _openoccupancy_rows(rows, size)
    sx, sy, sz = size
    out = np.zeros((sx, sy, sz), np.uint8)
    if rows.shape[0] == 0:
        return out
    z, y, x, cls = rows.T
    voxel, winner = _majority((x * sy + y) * sz + z, cls)
    out.reshape(-1)[voxel] = _as_label(winner)
    return out


def openoccupancy_resampled(
    rows: np.ndarray, occ_size: Sequence[int], occ_range: Sequence[float]
) -> np.ndarray:
    """OpenOccupancy labels resampled onto any grid `occ_size` over `occ_range`.

    The rows index the native grid (`OPENOCCUPANCY_SIZE` over `OPENOCCUPANCY_RANGE`). First every
    native voxel gets its label as in `openoccupancy_dense` (duplicate rows: majority, ties to the
    smallest class, noise included). Then each labelled native voxel votes, by its metric centre,
    for the target voxel holding that centre (cells are half-open [min, max); a centre on a face,
    up to `FACE_TOLERANCE` cells, goes to the upper cell; centres outside `occ_range` are dropped).
    Each target voxel takes:
        - the most frequent non-noise class among its votes, ties to the smallest class id, when
          at least one vote is not noise (noise never outvotes a class);
        - 255 (ignore) when all its votes are noise;
        - 0 (empty) when it has no vote.
    On the native grid every target voxel holds exactly one native voxel, so the result equals
    `openoccupancy_dense(rows)`.

    Args:
        rows: integer [N, 4], rows [z, y, x, cls] into the native 512 x 512 x 40 grid.
        occ_size: target grid size [X, Y, Z].
        occ_range: target range (x_min, y_min, z_min, x_max, y_max, z_max), LiDAR frame, metres.

    Returns:
        uint8 [X, Y, Z], 0 = empty, 1..16 classes, 255 = ignore.
    """
    size, bounds = check_occ_grid(occ_size, occ_range)
    rows = _openoccupancy_rows(rows, OPENOCCUPANCY_SIZE)
    out = np.zeros(size, np.uint8)
    if rows.shape[0] == 0:
        return out
    z, y, x, cls = rows.T
    sx, sy, sz = OPENOCCUPANCY_SIZE
    voxel, label = _majority((x * sy + y) * sz + z, cls)  # one label per native voxel
    native = np.stack(np.unravel_index(voxel, OPENOCCUPANCY_SIZE), axis=1)  # [V, 3] (x, y, z)
    lo, hi = np.array(OPENOCCUPANCY_RANGE[:3]), np.array(OPENOCCUPANCY_RANGE[3:])
    centres = lo + (native + 0.5) * ((hi - lo) / np.array(OPENOCCUPANCY_SIZE))  # [V, 3] metres
    inside, target = _cell_of(centres, size, bounds)
    if target.size == 0:
        return out
    target, winner = _majority(target, label[inside], noise_last=True)
    out.reshape(-1)[target] = _as_label(winner)
    return out
