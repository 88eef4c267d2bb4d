"""Sampling tables of the deployed head: where each query reads the TPV planes, with what weight.

The faithful head upsamples each plane x2 (bilinear, align_corners=False) and then samples it at
the query (bilinear grid_sample, border padding, align_corners=False). Both steps are separable
linear interpolations whose weights sum to 1, so along one axis of partition length n (neck
output length m = n / 2) the two compose into at most 3 consecutive taps of the neck output:

    sample x = clip(q - 0.5, 0, n - 1), taps u0 = floor(x), u1 = min(u0 + 1, n - 1)
    upsample u -> s = max((u + 0.5) / 2 - 0.5, 0), taps l0 = floor(s), l1 = min(l0 + 1, m - 1)

and a plane's sample is the outer product of its two axes' taps (at most 3 x 3). The tables are
computed in float64 and depend only on the query positions and the partition: per frame for
segmentation, once per model for the fixed occupancy grid, where the query grid is separable
(rho and phi depend on the column (x, y) only, z on the height only).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from .config import PLANE_AXES, PLANES, PointOccConfig
from .preprocess import occupancy_queries

#: Taps per axis of the composed upsample + sample.
AXIS_TAPS = 3
#: A grid_head call's rows of each table (`grid_chunks`) are padded to a multiple of this many,
#: so providers that prepare a kernel per input shape see a few shapes, not one per call.
ROW_ALIGN = 16


def tap_count(n: int) -> int:
    """Taps per query along an axis of partition length n."""
    return min(AXIS_TAPS, n // 2)


def axis_taps(q: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Composed x2 upsampling + border sampling along one axis.

    Args:
        q: [Q] continuous query coordinates in partition cells (cell i spans [i, i + 1)).
        n: partition length of the axis (even); the plane before upsampling has n // 2 cells.

    Returns:
        int64 [Q, T] neck-output indices (consecutive) and float32 [Q, T] weights summing to 1,
        T = min(3, n // 2).
    """
    m = n // 2
    taps = tap_count(n)
    x = np.clip(np.asarray(q, np.float64) - 0.5, 0.0, n - 1)
    u0 = np.floor(x).astype(np.int64)
    frac = x - u0
    sources, weights = [], []
    for u, wu in ((u0, 1.0 - frac), (np.minimum(u0 + 1, n - 1), frac)):
        s = np.maximum((u + 0.5) / 2.0 - 0.5, 0.0)
        l0 = np.floor(s).astype(np.int64)
        b = s - l0
        sources += [l0, np.minimum(l0 + 1, m - 1)]
        weights += [wu * (1.0 - b), wu * b]
    src = np.stack(sources, 1)  # (Q, 4)
    wsrc = np.stack(weights, 1)  # (Q, 4)
    base = np.clip(src.min(1), 0, m - taps)  # (Q,)
    index = base[:, None] + np.arange(taps)  # (Q, T)
    weight = np.zeros(index.shape, np.float64)
    rows = np.arange(len(base))
    for k in range(src.shape[1]):
        np.add.at(weight, (rows, src[:, k] - base), wsrc[:, k])
    return index, weight.astype(np.float32)


def plane_taps(qa: np.ndarray, qb: np.ndarray, na: int, nb: int) -> tuple[np.ndarray, np.ndarray]:
    """Taps of a plane (axes a, b) at queries: flat indices a * (nb // 2) + b of the neck output.

    Returns:
        int64 [Q, Ta * Tb] and float32 [Q, Ta * Tb].
    """
    ia, wa = axis_taps(qa, na)
    ib, wb = axis_taps(qb, nb)
    index = ia[:, :, None] * (nb // 2) + ib[:, None, :]
    weight = wa[:, :, None] * wb[:, None, :]
    return index.reshape(len(ia), -1), weight.reshape(len(ia), -1)


def point_tables(queries: np.ndarray, config: PointOccConfig) -> dict[str, np.ndarray]:
    """Head inputs for arbitrary queries [Q, 3] (rho, phi, z) in cells:
    {p}_index int64 [Q, T_p] and {p}_weight float32 [Q, T_p] for each plane."""
    out = {}
    for p in PLANES:
        a, b, _ = PLANE_AXES[p]
        index, weight = plane_taps(
            queries[:, a], queries[:, b], config.grid_size[a], config.grid_size[b]
        )
        out[f"{p}_index"], out[f"{p}_weight"] = index, weight
    return out


def sample_taps(q: np.ndarray, n: int, dtype=np.float32) -> tuple[np.ndarray, np.ndarray]:
    """Border bilinear sampling alone along an axis of length n: int64 [Q, 2], weights [Q, 2]
    (computed in float64, returned in `dtype`)."""
    x = np.clip(np.asarray(q, np.float64) - 0.5, 0.0, n - 1)
    u0 = np.floor(x).astype(np.int64)
    frac = x - u0
    index = np.stack([u0, np.minimum(u0 + 1, n - 1)], 1)
    return index, np.stack([1.0 - frac, frac], 1).astype(dtype)


def dense(index: np.ndarray, weight: np.ndarray, width: int, dtype=np.float32) -> np.ndarray:
    """Taps (Q, T) as a dense matrix (Q, width), summed in float64, returned in `dtype`."""
    out = np.zeros((len(index), width), np.float64)
    np.add.at(
        out, (np.repeat(np.arange(len(index)), index.shape[1]), index.ravel()), weight.ravel()
    )
    return out.astype(dtype)


def upsample_matrix(n: int) -> np.ndarray:
    """The x2 bilinear upsampling (align_corners=False) of an axis, (n, n // 2) float32."""
    m = n // 2
    s = np.maximum((np.arange(n) + 0.5) / 2.0 - 0.5, 0.0)
    l0 = np.floor(s).astype(np.int64)
    b = s - l0
    index = np.stack([l0, np.minimum(l0 + 1, m - 1)], 1)
    return dense(index, np.stack([1.0 - b, b], 1), m)


@dataclass(frozen=True)
class GridTables:
    """Sampling of the fixed coarse occupancy grid, separable into columns and heights.

    Per frame (the backbone graph of an occupancy model), WD and DH are resampled to the grid's
    heights and upsampled x2 along phi / rho: dense matrices, z_matrix (Z, z/2) (upsampling and
    sampling composed), up_phi (phi, phi/2), up_rho (rho, rho/2); stacked they form the grid
    table (phi + rho, Z * hidden). Per column (the grid head):

    Attributes:
        columns: per (x, y) column, C order: hw_index / hw_weight [X*Y, 9] (rho x phi taps of the
            neck output, composed), side_index / side_weight [X*Y, 4]: 2 phi taps into the WD
            rows of the grid table, then 2 rho taps into its DH rows (offset by phi).
    """

    columns: dict[str, np.ndarray]
    z_matrix: np.ndarray
    up_phi: np.ndarray
    up_rho: np.ndarray

    @property
    def num_columns(self) -> int:
        return len(self.columns["hw_index"])


@dataclass(frozen=True)
class GridChunk:
    """One grid_head call: the columns it answers, the rows of the frame's tables they read, and
    their taps over those rows.

    Attributes:
        columns: (G',) int64 flat column ids (C order of (x, y)); the call's first G' outputs.
        hw_rows: (R_hw,) int64 rows of tpv_hw that the columns read, ascending, padded with
            repeats of the first.
        side_rows: (R,) int64 rows of the grid table, the same way.
        feed: hw_index / hw_weight [G, 9] (as `GridTables.columns`, the index a position in
            hw_rows) and side_matrix [G, R] (each column's 4 side taps as a dense row over
            side_rows). G = G' except for a static head's last chunk, padded with copies of its
            first column.
    """

    columns: np.ndarray
    hw_rows: np.ndarray
    side_rows: np.ndarray
    feed: dict[str, np.ndarray]

    def inputs(
        self,
        tpv_hw: np.ndarray,
        grid_table: np.ndarray,
        out: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> dict[str, np.ndarray]:
        """The call's grid_head inputs, in contract order: its rows of the frame's tables,
        hw_table = tpv_hw[hw_rows] (R_hw, H) and side_table = grid_table[side_rows]
        (R, Z * H), then its taps. `out`: scratch arrays with at least R_hw and R rows to
        gather into (the tables are then views of them), reused from call to call."""
        if out is None:
            tables = tpv_hw[self.hw_rows], grid_table[self.side_rows]
        else:
            tables = tuple(
                np.take(src, rows, axis=0, out=buf[: len(rows)], mode="clip")  # in range
                for src, rows, buf in zip((tpv_hw, grid_table), (self.hw_rows, self.side_rows), out)
            )
        return {"hw_table": tables[0], "side_table": tables[1], **self.feed}


def local_rows(index: np.ndarray, width: int | None) -> tuple[np.ndarray, np.ndarray]:
    """(rows, position): the distinct rows that `index` reads, ascending and padded with repeats
    of the first to `width` (None: the next multiple of ROW_ALIGN), and each entry of `index`
    as a position in them."""
    local = np.unique(index)
    width = width if width is not None else -(-len(local) // ROW_ALIGN) * ROW_ALIGN
    if len(local) > width:
        raise ValueError(f"a grid_head call reads {len(local)} rows of a table, more than {width}")
    rows = np.concatenate([local, np.repeat(local[:1], width - len(local))])
    return rows.astype(np.int64), np.searchsorted(local, index).astype(np.int64)


def compact_groups(position: np.ndarray, size: int) -> list[np.ndarray]:
    """Split the points position (P, 2) into groups of `size` (one group may be smaller), each
    compact: recursive splits at a multiple of `size` along the wider coordinate range.

    The grid head's columns grouped this way by their (phi, rho) tap coordinates read few grid
    table rows per call (48 on average for 256 columns of OpenOccupancy, against 282 for
    consecutive columns in C order)."""
    groups, todo = [], [np.arange(len(position))]
    while todo:
        idx = todo.pop()
        if len(idx) <= size:
            groups.append(idx)
            continue
        p = position[idx]
        axis = int(np.ptp(p[:, 1]) > np.ptp(p[:, 0]))
        idx = idx[np.argsort(p[:, axis], kind="stable")]
        half = (len(idx) // size + 1) // 2 * size
        todo += [idx[half:], idx[:half]]  # the first half is split first
    return groups


def side_groups(tables: GridTables, chunk: int) -> list[np.ndarray]:
    """The grid's columns in compact groups of `chunk` by their phi and rho tap coordinates
    (first tap + second weight: continuous, in grid table rows)."""
    index, weight = tables.columns["side_index"], tables.columns["side_weight"]
    position = np.stack([index[:, 0] + weight[:, 1], index[:, 2] + weight[:, 3]], 1)
    return compact_groups(position, chunk)


def grid_chunks(
    tables: GridTables, chunk: int, rows: tuple[int, int] | None = None
) -> list[GridChunk]:
    """The grid head's calls: columns in compact groups of `chunk` (`compact_groups`), each with
    the rows of tpv_hw and of the grid table it reads (`local_rows`) and its taps over them.

    Args:
        tables: the grid's tables.
        chunk: columns per call.
        rows: a static head's fixed (R_hw, R) (`row_bounds`); its last chunk is also padded to
            `chunk` columns. None: both per call, rounded up to ROW_ALIGN.
    """
    columns = tables.columns
    hw_width, side_width = rows if rows is not None else (None, None)
    out = []
    for cols in side_groups(tables, chunk):
        if rows is not None and len(cols) < chunk:
            cols_fed = np.concatenate([cols, np.repeat(cols[:1], chunk - len(cols))])
        else:
            cols_fed = cols
        hw_rows, hw_index = local_rows(columns["hw_index"][cols_fed], hw_width)  # (G, 9)
        side_rows, side_slot = local_rows(columns["side_index"][cols_fed], side_width)  # (G, 4)
        feed = {
            "hw_index": hw_index,
            "hw_weight": columns["hw_weight"][cols_fed],
            "side_matrix": dense(side_slot, columns["side_weight"][cols_fed], len(side_rows)),
        }
        out.append(GridChunk(cols.astype(np.int64), hw_rows, side_rows, feed))
    return out


@lru_cache(maxsize=8)
def row_bounds(config: PointOccConfig, chunk: int) -> tuple[int, int]:
    """The most rows of tpv_hw and of the grid table that any call of `chunk` columns reads,
    each rounded up to ROW_ALIGN: a static grid head's fixed (R_hw, R)."""
    tables = grid_tables(config)
    groups = side_groups(tables, chunk)
    most = [
        max(len(np.unique(tables.columns[name][c])) for c in groups)
        for name in ("hw_index", "side_index")
    ]
    return tuple(-(-m // ROW_ALIGN) * ROW_ALIGN for m in most)


def grid_columns(queries: np.ndarray, heights: int) -> tuple[np.ndarray, np.ndarray]:
    """A query grid (C * Z, 3) in C order (column slowest) -> its columns' (rho, phi) (C, 2)
    and its heights' z (Z,), checking that it is separable (rho, phi per column, z per height),
    as the occupancy grid is."""
    q = np.asarray(queries).reshape(-1, heights, 3)  # (C, Z, 3)
    col, height = q[:, 0, :2], q[0, :, 2]
    if not (np.all(q[:, :, :2] == col[:, None]) and np.all(q[:, :, 2] == height)):
        raise ValueError(
            "the queries are not a separable grid (rho, phi per column, z per height), as "
            "occupancy_queries(config) is; sample other queries one by one"
        )
    return col, height


def grid_tables(config: PointOccConfig) -> GridTables:
    """The occupancy grid's tables; checks that the grid is separable as assumed."""
    col, height = grid_columns(occupancy_queries(config), config.occ_coarse_size[2])
    n_rho, n_phi, n_z = config.grid_size
    hw_index, hw_weight = plane_taps(col[:, 0], col[:, 1], n_rho, n_phi)
    phi_index, phi_weight = sample_taps(col[:, 1], n_phi)
    rho_index, rho_weight = sample_taps(col[:, 0], n_rho)
    columns = {
        "hw_index": hw_index,
        "hw_weight": hw_weight,
        "side_index": np.concatenate([phi_index, rho_index + n_phi], 1),
        "side_weight": np.concatenate([phi_weight, rho_weight], 1),
    }
    z_matrix = dense(*axis_taps(height, n_z), n_z // 2)
    return GridTables(columns, z_matrix, upsample_matrix(n_phi), upsample_matrix(n_rho))


__all__ = [
    "ROW_ALIGN",
    "GridChunk",
    "GridTables",
    "axis_taps",
    "compact_groups",
    "dense",
    "grid_chunks",
    "grid_columns",
    "grid_tables",
    "local_rows",
    "plane_taps",
    "point_tables",
    "sample_taps",
    "row_bounds",
    "side_groups",
    "tap_count",
    "upsample_matrix",
]
