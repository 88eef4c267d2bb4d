"""Point preprocessing: raw LiDAR points -> the projector's inputs and the head's queries.

Written once, in numpy, and used by both the deployed pipeline and the PyTorch model, so the two
always see identical integer indices (float-to-cell rounding can never differ between them).

All index bookkeeping happens here, on the host: onnxruntime's Unique is slow, and integer index
maths inside an exported graph is where exporters go wrong (docs/performance.md, "Facts about
onnxruntime").

Slot layout, per plane p with kept axes (a, b) of sizes (U, V) and pooled axis c:
    flat cell   = i_a * V + i_b                     in [0, U * V)
    group       = i_c // (size_c // K)              in [0, K), or >= K: in no group (dropped)
    cells       = sorted unique flat cells that hold at least one grouped point   [M]
    point_slot  = rank(flat cell in cells) * K + group, or M * K for a dropped point   [N]
so a buffer of M * K + 1 rows receives a scatter-max of the points, row M * K (the sink) is
discarded, and rows reshape to (M, K * C) with the group-major channel order of the original
(channel = g * C + c). The plane MLP then runs on the M occupied cells only. The deployed
projector does the same pooling by a tree of gathers built from point_slot (`pooling`).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from functools import cached_property
from typing import TypeVar

import numpy as np

from .config import PLANE_AXES, PLANES, PointOccConfig
from .pooling import PoolTree, pool_tree

T = TypeVar("T")

#: Points are clipped into [min, max - CLIP_EPS] before binning (the original's margin).
CLIP_EPS = 1e-3
FEATURES = 10


class PointsError(ValueError):
    """Input points that cannot be used; the message says what was expected and what was found."""


@dataclass(frozen=True)
class PointBounds:
    """Physical bounds of a valid point: beyond them a value is finite but absurd (a sensor
    fault or a mis-read file) and would overflow the point MLP's batch statistics, so a sweep
    holding such points is refused (or, with drop_invalid, loses them).

    Attributes:
        max_coordinate: metres; |x|, |y| and |z| above it are refused (a LiDAR sees < 300 m).
        intensity: (low, high) of column 4: nuScenes intensities are 0..255 and KITTI
            remissions 0..1. Another sensor's range needs its own bounds.
        max_fifth: |column 5| above it is refused (a ring index 0..127 or a time lag in s).
    """

    max_coordinate: float = 1000.0
    intensity: tuple[float, float] = (0.0, 255.0)
    max_fifth: float = 1000.0

    def invalid(self, points: np.ndarray) -> np.ndarray:
        """bool [N]: rows beyond the bounds or not finite, on the input's own dtype (before any
        cast to float32 could turn a large float64 into inf).

        One pass per column: a NaN fails every comparison and an Inf every finite bound, so
        only a column whose bound is infinite needs its own finiteness test.
        """
        cols = points.T  # (C, N) views of the columns
        limits = [(-self.max_coordinate, self.max_coordinate)] * 3 + [self.intensity]
        limits += [(-self.max_fifth, self.max_fifth)] * (points.shape[1] - 4)
        good = np.ones(points.shape[0], bool)
        with np.errstate(invalid="ignore"):
            for col, (lo, hi) in zip(cols, limits):
                good &= (col >= lo) & (col <= hi)
                if not (np.isfinite(lo) and np.isfinite(hi)):
                    good &= np.isfinite(col)
        return ~good

    def describe(self, points: np.ndarray, bad: np.ndarray) -> str:
        """What the invalid rows hold, for the error message."""
        rows = points[bad]
        parts = []
        finite = np.isfinite(rows).all(axis=1)
        if (~finite).any():
            parts.append(f"{int((~finite).sum())} hold NaN or Inf")
        rows = rows[finite]
        if len(rows):
            far = (np.abs(rows[:, :3]) > self.max_coordinate).any(axis=1)
            if far.any():
                parts.append(
                    f"{int(far.sum())} have a coordinate beyond {self.max_coordinate:g} m "
                    f"(largest |value| {float(np.abs(rows[:, :3]).max()):.3g})"
                )
            lo, hi = self.intensity
            out = (rows[:, 3] < lo) | (rows[:, 3] > hi)
            if out.any():
                parts.append(
                    f"{int(out.sum())} have an intensity outside [{lo:g}, {hi:g}] (found "
                    f"{float(rows[out, 3].min()):.3g} .. {float(rows[out, 3].max()):.3g})"
                )
            if rows.shape[1] > 4:
                fifth = np.abs(rows[:, 4]) > self.max_fifth
                if fifth.any():
                    parts.append(f"{int(fifth.sum())} have |column 5| > {self.max_fifth:g}")
        return "; ".join(parts)


DEFAULT_BOUNDS = PointBounds()
#: No physical bound, finiteness only (what `bounds=None` means).
FINITE_ONLY = PointBounds(np.inf, (-np.inf, np.inf), np.inf)


@dataclass(frozen=True)
class PlaneSlots:
    """Scatter targets of one plane (see the module docstring for the layout).

    Attributes:
        point_slot: int64 [N], each point's row in the (M * K + 1)-row pooling buffer.
        cells: int64 [M], the occupied flat plane cells, ascending.
        groups: K.
        tree: the same pooling as a tree of gathers (`pooling.pool_tree`), built on first use.
    """

    point_slot: np.ndarray
    cells: np.ndarray
    groups: int

    @cached_property
    def tree(self) -> PoolTree:
        return pool_tree(self.point_slot, len(self.cells), self.groups)


@dataclass(frozen=True)
class PreparedPoints:
    """Everything the model needs from one sweep.

    Attributes:
        features: float32 [N, 10] = [rho - rho_c, phi - phi_c, z - z_c, rho, phi, z, x, y,
            intensity, e], (rho_c, phi_c, z_c) the centre of the point's cell.
        cell: int64 [N, 3], the point's (rho, phi, z) cell after clipping into the range.
        queries: float32 [N, 3], continuous (rho, phi, z) cell coordinates for the head.
        slots: plane name -> PlaneSlots.
    """

    features: np.ndarray
    cell: np.ndarray
    queries: np.ndarray
    slots: dict[str, PlaneSlots]

    @property
    def num_points(self) -> int:
        return int(self.features.shape[0])


_EXECUTORS: dict[tuple[int, int], ThreadPoolExecutor] = {}


def per_plane(fn: Callable[[str], T], workers: int | None = None) -> dict[str, T]:
    """{plane: fn(plane)} for the three planes, up to `workers` at a time (None: one per core;
    1: in turn). The planes' index bookkeeping is whole-array numpy (sorts, gathers, cumulative
    sums), which releases the GIL, so the planes overlap on threads."""
    workers = min(len(PLANES), workers or os.cpu_count() or 1)
    if workers <= 1:
        return {p: fn(p) for p in PLANES}
    key = (os.getpid(), workers)  # a forked child (a data loader worker) needs its own threads
    if key not in _EXECUTORS:
        _EXECUTORS[key] = ThreadPoolExecutor(workers, thread_name_prefix="pointocc-planes")
    return dict(zip(PLANES, _EXECUTORS[key].map(fn, PLANES)))


def pool_trees(prepared: PreparedPoints, workers: int | None = None) -> dict[str, PoolTree]:
    """Every plane's pooling tree (`PlaneSlots.tree`), the missing ones built concurrently
    (`per_plane`) and cached on their slots as the property would cache them (its own lock
    would build them one after the other)."""

    def build(plane: str) -> PoolTree:
        slots = prepared.slots[plane]
        if "tree" not in vars(slots):
            vars(slots)["tree"] = pool_tree(slots.point_slot, len(slots.cells), slots.groups)
        return slots.tree

    return per_plane(build, workers)


def check_points(points: np.ndarray, bounds: PointBounds | None = DEFAULT_BOUNDS) -> np.ndarray:
    """Validate raw points and return them as float32 [N, 5] (a 4-column input gets e = 0).

    Args:
        points: [N, 4] (x, y, z, intensity) or [N, 5] (x, y, z, intensity, e) of a float dtype.
        bounds: refuse points beyond these (`PointBounds`); None checks finiteness only.

    Raises:
        PointsError: wrong type, rank, column count or dtype, fewer than 2 points, non-finite
            values, or values beyond the bounds.
    """
    if not isinstance(points, np.ndarray):
        raise PointsError(f"points must be a numpy array, got {type(points).__name__}")
    if points.ndim != 2 or points.shape[1] not in (4, 5):
        raise PointsError(
            f"points must have shape [N, 4] (x, y, z, intensity) or [N, 5] (+ ring or time lag), "
            f"got shape {list(points.shape)}"
        )
    if not np.issubdtype(points.dtype, np.floating):
        raise PointsError(
            f"points must be floating point (float32 or float64), got dtype {points.dtype}; "
            "integer arrays are refused because they are usually a mis-read file"
        )
    if points.shape[0] == 0:
        raise PointsError("points is empty (N = 0); PointOcc needs at least 2 points")
    if points.shape[0] < 2:
        raise PointsError(
            "points has 1 row; the point MLP normalises with batch statistics over the sweep "
            "and needs at least 2 points"
        )
    bad = (bounds or FINITE_ONLY).invalid(points)
    if bad.any():
        what = (bounds or FINITE_ONLY).describe(points, bad)
        raise PointsError(
            f"{int(bad.sum())} of {points.shape[0]} points are invalid: {what}. Fix the reader "
            "or the sensor, or drop them (Pipeline(drop_invalid=True), `--drop-invalid`; their "
            "labels are then 0), or pass bounds for this sensor (PointBounds)"
        )
    out = np.zeros((points.shape[0], 5), np.float32)
    out[:, : points.shape[1]] = points
    return out


def drop_invalid(
    points: np.ndarray, bounds: PointBounds | None = DEFAULT_BOUNDS
) -> tuple[np.ndarray, np.ndarray]:
    """Split off the rows that `check_points` would refuse: (kept rows, bool [N] mask of kept)."""
    keep = ~(bounds or FINITE_ONLY).invalid(points)
    return points[keep], keep


def drop_non_finite(points: np.ndarray) -> tuple[np.ndarray, int]:
    """Remove rows holding NaN or Inf; returns (kept rows, number dropped)."""
    keep = np.isfinite(points).all(axis=1)
    return points[keep], int((~keep).sum())


def cylindrical(xyz: np.ndarray) -> np.ndarray:
    """Cartesian [N, 3] -> (rho, phi, z) [N, 3] in the input's own float dtype.

    Points are float32, so rho and phi are computed in float32, as the original computes them
    (numpy on the float32 cloud) before binning; float64 here would move a point lying within
    float32 rounding of a cell edge into the neighbouring cell (29 of the 271,156 points of a
    real 10-sweep cloud, on phi edges). The occupancy queries are float64 grid centres, and so
    in the original.
    """
    rho = np.sqrt(xyz[:, 0] ** 2 + xyz[:, 1] ** 2)
    phi = np.arctan2(xyz[:, 1], xyz[:, 0])
    return np.stack([rho, phi, xyz[:, 2]], axis=1)


def to_cell_units(polar: np.ndarray, config: PointOccConfig) -> np.ndarray:
    """Cylindrical [N, 3] -> continuous cell coordinates [N, 3] (float64), clipped into range.

    Cell i spans [i, i + 1); values outside the range land in the border cells. The clip and the
    division run in float64 whatever the input's dtype (the original clips its float32 polar
    values against float64 bounds), so a point's cell is floor() of this.
    """
    lo = np.asarray(config.range_min, np.float64)
    hi = np.asarray(config.range_max, np.float64)
    cell = np.asarray(config.cell_size, np.float64)
    return (np.clip(polar, lo, hi - CLIP_EPS) - lo) / cell


def prepare_points(
    points: np.ndarray,
    config: PointOccConfig,
    bounds: PointBounds | None = DEFAULT_BOUNDS,
    workers: int | None = None,
) -> PreparedPoints:
    """Raw points -> features, cell indices, head queries and per-plane scatter slots.

    Args:
        points: float [N, 4] or [N, 5] in the LiDAR frame (x right, y forward, z up).
        config: the model's config (its partition and groups).
        bounds: points beyond these are refused (`check_points`).
        workers: threads for the three planes' slots (`per_plane`; None: one per core).

    Returns:
        PreparedPoints with N rows, in the order of the input.
    """
    pts = check_points(points, bounds)  # (N, 5) float32
    polar = cylindrical(pts[:, :3])  # (N, 3) float32, raw (unclipped)
    units = to_cell_units(polar, config)  # (N, 3) float64
    cell = np.floor(units).astype(np.int64)  # (N, 3)
    lo = np.asarray(config.range_min, np.float64)
    centre = (cell + 0.5) * np.asarray(config.cell_size, np.float64) + lo  # (N, 3) float64
    # written in place: the offsets are taken in float64 and rounded once to float32, and the
    # other columns are float32 values already
    features = np.empty((pts.shape[0], 10), np.float32)  # (N, 10)
    np.subtract(polar, centre, out=features[:, 0:3], casting="same_kind")
    features[:, 3:6] = polar
    features[:, 6:8] = pts[:, :2]
    features[:, 8:10] = pts[:, 3:5]
    slots = per_plane(lambda p: plane_slots(cell, p, config), workers)
    return PreparedPoints(features, cell, units.astype(np.float32), slots)


def plane_slots(cell: np.ndarray, plane: str, config: PointOccConfig) -> PlaneSlots:
    """Scatter slots of one plane from the points' (rho, phi, z) cells [N, 3]."""
    a, b, pooled = PLANE_AXES[plane]
    size_u, size_v = config.grid_size[a], config.grid_size[b]
    k = config.groups
    flat = cell[:, a] * size_v + cell[:, b]  # (N,)
    group = cell[:, pooled] // config.group_size(pooled)  # (N,)
    grouped = group < k  # False only for the dropped remainder cells
    occupied = np.zeros(size_u * size_v, dtype=bool)
    occupied[flat[grouped]] = True
    cells = np.flatnonzero(occupied).astype(np.int64)  # (M,) ascending
    rank = np.cumsum(occupied, dtype=np.int64) - 1  # flat cell -> its row among the occupied
    point_slot = np.full(cell.shape[0], cells.shape[0] * k, dtype=np.int64)  # sink by default
    point_slot[grouped] = rank[flat[grouped]] * k + group[grouped]
    return PlaneSlots(point_slot, cells, k)


def occupancy_queries(config: PointOccConfig) -> np.ndarray:
    """Centres of the coarse occupancy grid as continuous cylindrical cell coordinates.

    Returns:
        float32 [X * Y * Z, 3] (rho, phi, z) in cell units, C order over the coarse grid
        (x slowest, z fastest); e.g. 256 * 256 * 20 = 1,310,720 rows for OpenOccupancy.
    """
    # The original holds the range in float32: its voxel size is the float32 extent over the
    # grid size, and the centres are float64 from there (up to 7.6e-7 m from a float64 range).
    lo32 = np.asarray(config.occ_range[:3], np.float32)
    hi32 = np.asarray(config.occ_range[3:], np.float32)
    size = np.asarray(config.occ_coarse_size)
    lo = lo32.astype(np.float64)
    voxel = (hi32 - lo32).astype(np.float64) / size
    axes = [(np.arange(n) + 0.5) * v + m for n, v, m in zip(size, voxel, lo)]
    gx, gy, gz = np.meshgrid(*axes, indexing="ij")
    xyz = np.stack([gx.ravel(), gy.ravel(), gz.ravel()], axis=1)  # (Q, 3) float64
    return to_cell_units(cylindrical(xyz), config).astype(np.float32)
