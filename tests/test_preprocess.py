"""Point preprocessing (`pointocc_runtime.preprocess`) against a per-point reference.

The reference below is written point by point: rho = sqrt(x^2 + y^2) and phi = atan2(y, x) with
numpy's float32 scalar operations on the float32 inputs (the original's numpy arithmetic on its
float32 cloud), then with Python's `math` module on Python floats: i = floor((clip(v, min,
max - 1e-3) - min) / cell), cell = (max - min) / size. Integer outputs (cells, slots) are compared
exactly; float32 outputs within FEATURE_RTOL / FEATURE_ATOL.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from pointocc_runtime import PointsError, check_points, get_config, prepare_points
from pointocc_runtime.pooling import pool_tree
from pointocc_runtime.preprocess import (
    DEFAULT_BOUNDS,
    FINITE_ONLY,
    PointBounds,
    occupancy_queries,
    pool_trees,
)

#: Float32 outputs are float64 results rounded once to float32 (relative error <= 2^-24); numpy's
#: arctan2 and math.atan2 may differ by one float64 ulp. 1e-6 covers both with margin.
FEATURE_RTOL = 1e-6
FEATURE_ATOL = 1e-6

#: The original's clip margin below each range maximum.
CLIP_EPS = 1e-3

#: Plane -> (kept axis 0, kept axis 1, pooled axis), axes numbered (rho, phi, z) = (0, 1, 2).
PLANE_AXES = {"hw": (0, 1, 2), "wd": (1, 2, 0), "dh": (2, 0, 1)}

CONFIGS = ["nano-occ", "nano-seg", "occ", "seg"]


# -------------------------------------------------------------------------------------------
# references


def reference_point(row: np.ndarray, config) -> tuple[list[int], list[float], list[float]]:
    """One point [5] (x, y, z, intensity, e) -> (cell [3], features [10], query [3])."""
    x32, y32 = row[0], row[1]  # np.float32 scalars
    rho, phi = np.sqrt(x32 * x32 + y32 * y32), np.arctan2(y32, x32)
    assert rho.dtype == phi.dtype == np.float32
    x, y, z, intensity, e = (float(v) for v in row)
    polar = (float(rho), float(phi), z)
    cell, rel, query = [], [], []
    for v, lo, hi, n in zip(polar, config.range_min, config.range_max, config.grid_size):
        size = (hi - lo) / n
        q = (min(max(v, lo), hi - CLIP_EPS) - lo) / size
        i = math.floor(q)
        cell.append(i)
        rel.append(v - ((i + 0.5) * size + lo))
        query.append(q)
    return cell, [*rel, *polar, x, y, intensity, e], query


def reference_slots(cells: list[list[int]], plane: str, config) -> tuple[list[int], list[int]]:
    """Per-point (rho, phi, z) cells -> (point_slot [N], occupied flat cells [M]) of one plane."""
    a, b, pooled = PLANE_AXES[plane]
    size_v = config.grid_size[b]
    k = config.groups
    group_size = config.grid_size[pooled] // k
    flat = [c[a] * size_v + c[b] for c in cells]
    group = [c[pooled] // group_size for c in cells]
    occupied = sorted({f for f, g in zip(flat, group) if g < k})
    rank = {f: r for r, f in enumerate(occupied)}
    sink = len(occupied) * k
    slots = [rank[f] * k + g if g < k else sink for f, g in zip(flat, group)]
    return slots, occupied


# -------------------------------------------------------------------------------------------
# test points


def edge_points(config) -> np.ndarray:
    """Hand-placed float32 [P, 5] points: cell boundaries, range edges, out of range, phi = +-pi."""
    (r_lo, p_lo, z_lo), (r_hi, _, z_hi) = config.range_min, config.range_max
    n_rho, n_phi, n_z = config.grid_size
    c_rho, c_phi, c_z = config.cell_size
    rows = []
    # rho exactly on cell edges (y = 0, x = k * cell, on both sides of the origin), and y = -0.0.
    for k in sorted({0, 1, 2, 3, 7, n_rho // 2, n_rho - 1, n_rho}):
        rows += [(k * c_rho, 0.0, 0.5), (-k * c_rho, 0.0, 0.5), (-k * c_rho, -0.0, -1.0)]
    # z exactly on every cell edge, at the minimum and the maximum.
    rows += [(10.0, 3.0, z_lo + k * c_z) for k in range(n_z + 1)]
    rows += [(4.0, -4.0, z_lo), (4.0, -4.0, z_hi)]
    # phi on cell edges (as close as float32 x, y allow), and the special angles.
    for k in sorted({1, 2, n_phi // 4, n_phi // 2 - 1, n_phi // 2 + 1, n_phi - 1}):
        phi = p_lo + k * c_phi
        rows.append((20.0 * math.cos(phi), 20.0 * math.sin(phi), 0.0))
    rows += [
        (7.0, 0.0, 0.0),
        (0.0, 7.0, 0.0),
        (0.0, -7.0, 0.0),
        (-7.0, 0.0, 0.0),
        (-7.0, -0.0, 0.0),
    ]
    rows += [(0.0, 0.0, 0.0), (-0.0, -0.0, -2.0)]
    # just inside and just outside the upper edges.
    rows += [(r_hi - 1e-4, 0.0, z_hi - 1e-4), (r_hi - 2e-3, 0.0, z_hi - 2e-3)]
    rows += [(r_hi + 1e-3, 0.0, z_hi + 1e-3), (0.0, -(r_hi - 1e-4), z_lo - 1e-4)]
    # out of range: rho > 50, z < -5, z > 3, and all at once.
    rows += [(70.0, 10.0, 0.0), (-40.0, -45.0, 1.0), (5.0, 5.0, -9.0), (-5.0, 5.0, 7.5)]
    rows += [(-60.0, 60.0, -20.0), (0.0, 120.0, 40.0), (r_lo + 1.0, 0.0, z_lo - 0.25)]
    xyz = np.asarray(rows, np.float64)
    extra = np.stack([np.linspace(0, 255, len(rows)), np.arange(len(rows)) % 32], axis=1)
    return np.concatenate([xyz, extra], axis=1).astype(np.float32)


def random_points(n: int, seed: int, config) -> np.ndarray:
    """float32 [n, 5]: uniform in the cylinder; 20% drawn from a wider one (rho to 80 m, z +-4 m
    beyond the range), so about 15% lie outside in rho or z."""
    rng = np.random.default_rng(seed)
    r_hi, z_lo, z_hi = config.range_max[0], config.range_min[2], config.range_max[2]
    rho = rng.uniform(0.0, r_hi, n)
    z = rng.uniform(z_lo, z_hi, n)
    out = rng.random(n) < 0.2
    rho[out] = rng.uniform(0.0, 1.6 * r_hi, out.sum())
    z[out] = rng.uniform(z_lo - 4.0, z_hi + 4.0, out.sum())
    phi = rng.uniform(-math.pi, math.pi, n)
    intensity = rng.uniform(0, 255, n)
    ring = rng.integers(0, 32, n)
    cols = [rho * np.cos(phi), rho * np.sin(phi), z, intensity, ring]
    return np.stack(cols, axis=1).astype(np.float32)


def sweep(config, n: int = 1500, seed: int = 0) -> np.ndarray:
    return np.concatenate([edge_points(config), random_points(n, seed, config)])


# -------------------------------------------------------------------------------------------
# features, cells, queries


@pytest.mark.parametrize("name", CONFIGS)
def test_prepare_points_matches_per_point_reference(name):
    """Cells equal the reference exactly; features and queries agree within FEATURE_RTOL/ATOL."""
    config = get_config(name)
    points = sweep(config)
    prepared = prepare_points(points, config)
    ref = [reference_point(row, config) for row in points]
    ref_cell = np.array([r[0] for r in ref], np.int64)
    ref_features = np.array([r[1] for r in ref], np.float64)
    ref_queries = np.array([r[2] for r in ref], np.float64)

    n = points.shape[0]
    assert prepared.num_points == n
    assert prepared.cell.dtype == np.int64 and prepared.cell.shape == (n, 3)
    assert prepared.features.dtype == np.float32 and prepared.features.shape == (n, 10)
    assert prepared.queries.dtype == np.float32 and prepared.queries.shape == (n, 3)
    np.testing.assert_array_equal(prepared.cell, ref_cell)
    np.testing.assert_allclose(
        prepared.features, ref_features, rtol=FEATURE_RTOL, atol=FEATURE_ATOL
    )
    np.testing.assert_allclose(prepared.queries, ref_queries, rtol=FEATURE_RTOL, atol=FEATURE_ATOL)
    # Every cell lies in the grid, and every query in [0, size - 1e-3 / cell].
    assert (prepared.cell >= 0).all() and (prepared.cell < np.array(config.grid_size)).all()
    assert (prepared.queries >= 0).all()
    assert (prepared.queries < np.array(config.grid_size, np.float32)).all()
    np.testing.assert_array_equal(np.floor(ref_queries).astype(np.int64), prepared.cell)


def test_exact_cell_edges_nano_occ():
    """nano-occ cells are exact binary fractions (rho 0.390625 m, z 0.5 m), so a point on an edge
    k * cell lies in cell k; the range maximum and beyond go to the last cell, below it to cell 0;
    phi = 0 is the middle phi edge -> cell 48; phi = +pi (y = 0, x < 0) is past max PI = 3.1415926
    -> last phi cell, and phi = -pi (y = -0.0, x < 0) is below -PI -> phi cell 0."""
    config = get_config("nano-occ")
    n_rho, n_phi, n_z = config.grid_size
    assert config.cell_size[0] == 0.390625 and config.cell_size[2] == 0.5
    ks = np.arange(n_rho + 1)
    xyz = np.stack([ks * 0.390625, np.zeros(n_rho + 1), np.full(n_rho + 1, 0.25)], axis=1)
    zs = np.arange(-5.0, 3.25, 0.5)  # -5, -4.5, ..., 3: every z edge
    xyz_z = np.stack([np.full(zs.size, 5.0), np.zeros(zs.size), zs], axis=1)
    pi_rows = np.array(
        [[-3.0, 0.0, 0.0], [-3.0, -0.0, 0.0], [-60.0, 0.0, -9.0], [-60.0, -0.0, 9.0]]
    )
    pts = np.concatenate([xyz, xyz_z, pi_rows])
    pts = np.concatenate([pts, np.zeros((pts.shape[0], 1))], axis=1).astype(np.float32)
    assert np.signbit(pts[-1, 1]) and np.signbit(pts[-3, 1])  # -0.0 survives the float32 cast
    cell = prepare_points(pts, config).cell

    np.testing.assert_array_equal(cell[: n_rho + 1, 0], np.minimum(ks, n_rho - 1))
    np.testing.assert_array_equal(cell[: n_rho + 1, 2], np.full(n_rho + 1, 10))  # z 0.25 -> 10
    # phi = 0 (y = 0, x >= 0) is the edge PI / (2 PI / 96) = 48 exactly in float64: cell 48.
    np.testing.assert_array_equal(cell[: n_rho + 1, 1], np.full(n_rho + 1, n_phi // 2))
    np.testing.assert_array_equal(cell[n_rho + 1 : -4, 2], [*range(16), 15])
    np.testing.assert_array_equal(cell[-4:, 1], [n_phi - 1, 0, n_phi - 1, 0])
    np.testing.assert_array_equal(cell[-4:, 0], [7, 7, n_rho - 1, n_rho - 1])  # 3 m / 0.390625
    np.testing.assert_array_equal(cell[-4:, 2], [10, 10, 0, n_z - 1])  # z 0 is edge 10


def test_out_of_range_points_are_clipped_not_dropped():
    """Points beyond rho 50 m, below z -5 m or above z 3 m keep their rows, land in the border
    cells, keep their raw polar values in features[:, 3:6] and get clipped queries."""
    config = get_config("nano-occ")
    pts = np.array(
        [[70.0, 0.0, 0.0, 1.0, 2.0], [3.0, 4.0, -9.0, 3.0, 4.0], [3.0, 4.0, 8.0, 5.0, 6.0]],
        np.float32,
    )
    prepared = prepare_points(pts, config)
    assert prepared.num_points == 3
    np.testing.assert_array_equal(prepared.cell[:, 0], [127, 12, 12])  # 5 m / 0.390625 = 12.8
    np.testing.assert_array_equal(prepared.cell[:, 2], [10, 0, 15])
    np.testing.assert_allclose(prepared.features[:, 3], [70.0, 5.0, 5.0], rtol=1e-6)
    np.testing.assert_allclose(prepared.features[:, 5], [0.0, -9.0, 8.0], rtol=1e-6)
    # rho - rho_c and z - z_c use the raw value against the border cell's centre.
    np.testing.assert_allclose(prepared.features[0, 0], 70.0 - 127.5 * 0.390625, rtol=1e-6)
    np.testing.assert_allclose(prepared.features[1, 2], -9.0 - (-4.75), rtol=1e-6)
    np.testing.assert_allclose(prepared.features[2, 2], 8.0 - 2.75, rtol=1e-6)
    np.testing.assert_allclose(prepared.queries[0, 0], (50.0 - CLIP_EPS) / 0.390625, rtol=1e-6)
    np.testing.assert_allclose(prepared.queries[1:, 2], [0.0, (8.0 - CLIP_EPS) / 0.5], rtol=1e-6)
    np.testing.assert_array_equal(prepared.features[:, 6:], pts[:, [0, 1, 3, 4]])


def test_four_columns_mean_e_zero_and_float64_is_accepted():
    """A [N, 4] input gives the same result as [N, 5] with e = 0; float64 input is accepted and
    gives the result of its float32 rounding."""
    config = get_config("nano-seg")
    pts5 = random_points(200, 3, config)
    pts5[:, 4] = 0.0
    a = prepare_points(pts5[:, :4].copy(), config)
    b = prepare_points(pts5, config)
    c = prepare_points(pts5.astype(np.float64), config)
    assert (a.features[:, 9] == 0).all()
    for other in (b, c):
        np.testing.assert_array_equal(a.features, other.features)
        np.testing.assert_array_equal(a.cell, other.cell)
        np.testing.assert_array_equal(a.queries, other.queries)
    np.testing.assert_array_equal(check_points(pts5[:, :4].copy()), pts5)


# -------------------------------------------------------------------------------------------
# slots


@pytest.mark.parametrize("name", CONFIGS)
def test_plane_slots_match_reference_and_invariants(name):
    """Per plane: cells = sorted unique flat cells of grouped points, point_slot = rank * K + group
    or the sink M * K, both equal to the reference exactly; the layout invariants hold."""
    config = get_config(name)
    points = sweep(config, seed=1)
    prepared = prepare_points(points, config)
    ref_cells = [reference_point(row, config)[0] for row in points]
    k = config.groups
    for plane, (a, b, pooled) in PLANE_AXES.items():
        slots = prepared.slots[plane]
        ref_slot, ref_occupied = reference_slots(ref_cells, plane, config)
        assert slots.point_slot.dtype == np.int64 and slots.cells.dtype == np.int64
        np.testing.assert_array_equal(slots.point_slot, ref_slot, err_msg=plane)
        np.testing.assert_array_equal(slots.cells, ref_occupied, err_msg=plane)

        m = slots.cells.shape[0]
        u, v = config.grid_size[a], config.grid_size[b]
        assert (np.diff(slots.cells) > 0).all(), "cells must be strictly ascending"
        assert slots.cells.min() >= 0 and slots.cells.max() < u * v
        assert slots.point_slot.min() >= 0 and slots.point_slot.max() <= m * k
        kept = slots.point_slot < m * k
        # Every occupied cell receives at least one point; each slot's cell and group agree.
        assert set(slots.point_slot[kept] // k) == set(range(m))
        flat = prepared.cell[:, a] * v + prepared.cell[:, b]
        group = prepared.cell[:, pooled] // (config.grid_size[pooled] // k)
        np.testing.assert_array_equal(slots.cells[slots.point_slot[kept] // k], flat[kept])
        np.testing.assert_array_equal(slots.point_slot[kept] % k, group[kept])
        np.testing.assert_array_equal(kept, group < k)


@pytest.mark.parametrize(
    ("name", "first_dropped"), [("nano-seg", 40), ("seg", 352)], ids=["nano-seg", "seg"]
)
def test_dropped_remainder_goes_to_the_sink(name, first_dropped):
    """phi 44 / 8 (nano-seg) and 360 / 16 (seg) leave phi cells >= 40 resp. >= 352 in no group:
    exactly those points get slot M * K in the dh plane (phi = +pi among them); no point is dropped
    from hw or wd, whose pooled sizes divide evenly."""
    config = get_config(name)
    points = sweep(config, seed=2)
    prepared = prepare_points(points, config)
    k = config.groups
    assert first_dropped == k * (config.grid_size[1] // k)
    dropped = prepared.cell[:, 1] >= first_dropped
    assert 10 < dropped.sum() < points.shape[0] // 2

    dh = prepared.slots["dh"]
    sink = dh.cells.shape[0] * k
    np.testing.assert_array_equal(dh.point_slot == sink, dropped)
    np.testing.assert_array_equal(dh.point_slot[dropped], np.full(dropped.sum(), sink))
    assert (dh.point_slot[~dropped] < sink).all()
    # The dh cells hold only the grouped points' (z, rho) cells.
    flat = prepared.cell[:, 2] * config.grid_size[0] + prepared.cell[:, 0]
    np.testing.assert_array_equal(dh.cells, np.unique(flat[~dropped]))
    for plane in ("hw", "wd"):
        slots = prepared.slots[plane]
        assert (slots.point_slot < slots.cells.shape[0] * k).all(), plane

    pi_point = np.array([[-3.0, 0.0, 0.0, 0.0], [10.0, 0.0, 0.0, 0.0]], np.float32)
    p = prepare_points(pi_point, config)
    assert p.cell[0, 1] == config.grid_size[1] - 1
    phi0_group = (config.grid_size[1] // 2) // (config.grid_size[1] // k)  # phi = 0: middle cell
    np.testing.assert_array_equal(p.slots["dh"].point_slot, [k, phi0_group])  # M = 1: sink = K
    assert p.slots["dh"].cells.shape == (1,)


def test_nano_seg_dropped_cell_holding_only_dropped_points_is_not_occupied():
    """A dh cell reached only by dropped points is not in `cells`; grouped points alone give M."""
    config = get_config("nano-seg")
    c_phi = config.cell_size[1]
    # Two points in (z, rho) cell A at phi cell 41 (dropped), one in cell B at phi cell 3.
    phis = [-math.pi + 41.5 * c_phi, -math.pi + 41.2 * c_phi, -math.pi + 3.5 * c_phi]
    rows = [(10.0 * math.cos(p), 10.0 * math.sin(p), 0.2, 0.0) for p in phis[:2]]
    rows.append((30.0 * math.cos(phis[2]), 30.0 * math.sin(phis[2]), -3.2, 0.0))
    prepared = prepare_points(np.array(rows, np.float32), config)
    np.testing.assert_array_equal(prepared.cell[:, 1], [41, 41, 3])
    dh = prepared.slots["dh"]
    z, rho = prepared.cell[2, 2], prepared.cell[2, 0]
    np.testing.assert_array_equal(dh.cells, [z * 64 + rho])
    np.testing.assert_array_equal(dh.point_slot, [8, 8, 3 // 5])


# -------------------------------------------------------------------------------------------
# input checks


@pytest.mark.parametrize(
    ("points", "match"),
    [
        (np.zeros(8, np.float32), r"shape \[N, 4\].*got shape \[8\]"),
        (np.zeros((2, 3, 4), np.float32), r"got shape \[2, 3, 4\]"),
        (
            np.zeros((6, 3), np.float32),
            r"shape \[N, 4\] \(x, y, z, intensity\).*got shape \[6, 3\]",
        ),
        (np.zeros((6, 6), np.float32), r"got shape \[6, 6\]"),
        (np.zeros((6, 4), np.int32), r"must be floating point.*got dtype int32"),
        (np.zeros((6, 5), np.int64), r"must be floating point.*got dtype int64"),
        (np.zeros((0, 4), np.float32), r"empty \(N = 0\)"),
        (np.zeros((1, 5), np.float32), r"1 row.*at least 2 points"),
        (
            np.array([[0, 0, np.nan, 0]] * 3, np.float32),
            r"3 of 3 points are invalid: 3 hold NaN or Inf",
        ),
        (
            np.array([[1, 2, 3, 4], [np.inf, 0, 0, 0]], np.float64),
            r"1 of 2 points are invalid: 1 hold NaN",
        ),
        ([[1.0, 2.0, 3.0, 4.0]] * 2, r"must be a numpy array, got list"),
    ],
    ids=[
        "rank1",
        "rank3",
        "cols3",
        "cols6",
        "int32",
        "int64",
        "empty",
        "one",
        "nan",
        "inf",
        "list",
    ],
)
def test_check_points_errors(points, match):
    """check_points refuses bad inputs with a PointsError that names what it found."""
    with pytest.raises(PointsError, match=match):
        check_points(points)
    with pytest.raises(PointsError, match=match):
        prepare_points(points, get_config("nano-occ"))


# -------------------------------------------------------------------------------------------
# occupancy queries


def reference_query(x: float, y: float, z: float, config) -> list[float]:
    rho, phi = math.sqrt(x * x + y * y), math.atan2(y, x)
    out = []
    for v, lo, hi, n in zip((rho, phi, z), config.range_min, config.range_max, config.grid_size):
        out.append((min(max(v, lo), hi - CLIP_EPS) - lo) / ((hi - lo) / n))
    return out


@pytest.fixture(scope="module")
def occ_queries():
    return occupancy_queries(get_config("occ"))


def test_occupancy_queries_shape_first_row_and_order(occ_queries):
    """occ: 256 x 256 x 20 = 1,310,720 queries; row 0 is the voxel centre (-51.0, -51.0, -4.8) m,
    i.e. rho = 72.1 m clipped to (50 - 1e-3) / (50 / 480) = 479.9904, phi = -3 pi / 4 -> cell
    45.00, z = 0.2 / 0.25 = 0.8; rows run in C order (x slowest, z fastest)."""
    config = get_config("occ")
    q = occ_queries
    assert q.shape == (1310720, 3) and q.dtype == np.float32
    first = [
        (50.0 - CLIP_EPS) / (50.0 / 480),
        (-3 * math.pi / 4 + 3.1415926) / (2 * 3.1415926 / 360),
        (-4.8 + 5.0) / 0.25,
    ]
    np.testing.assert_allclose(q[0], first, rtol=FEATURE_RTOL, atol=FEATURE_ATOL)
    np.testing.assert_allclose(q[0], [479.9904, 45.0, 0.8], atol=1e-4)

    rng = np.random.default_rng(0)
    idx = np.concatenate([[0, 19, 20, 5119, 5120, 1310719], rng.integers(0, 1310720, 300)])
    for row in idx:
        ix, rest = divmod(int(row), 256 * 20)
        iy, iz = divmod(rest, 20)
        x, y, z = -51.2 + (ix + 0.5) * 0.4, -51.2 + (iy + 0.5) * 0.4, -5.0 + (iz + 0.5) * 0.4
        np.testing.assert_allclose(
            q[row],
            reference_query(x, y, z, config),
            rtol=FEATURE_RTOL,
            atol=2e-5,
            err_msg=f"row {row} = ({ix}, {iy}, {iz})",
        )


def test_occupancy_queries_outer_ring_fraction(occ_queries):
    """The share of queries past rho cell 479 equals the exact count of 0.4 m column centres with
    rho > 479 * 50 / 480 m, and that share is 1 - pi r^2 / 102.4^2 = 0.2541 up to the lattice
    error (at most about 8 r / 0.4 of the 256^2 columns = 0.0153). The share clipped to the outer
    ring (rho > 50 m) is the "25%" of docs/model.md: 1 - pi 50^2 / 102.4^2 = 0.2510 +- 0.0153."""
    rho_units = occ_queries[:, 0]
    outer = (rho_units > 479).mean()
    clipped = (rho_units == np.float32((50.0 - CLIP_EPS) / (50.0 / 480))).mean()

    centres = [-51.2 + (i + 0.5) * 0.4 for i in range(256)]
    radii = [math.sqrt(x * x + y * y) for x in centres for y in centres]
    exact_outer = sum(r > 479 * 50.0 / 480 for r in radii) / 65536
    exact_clipped = sum(r > 50.0 - CLIP_EPS for r in radii) / 65536
    assert outer == exact_outer
    assert clipped == exact_clipped

    r_outer = 479 * 50.0 / 480
    bound = 8 * r_outer / 0.4 / 65536
    assert abs(outer - (1 - math.pi * r_outer**2 / 102.4**2)) < bound
    assert abs(clipped - (1 - math.pi * 50.0**2 / 102.4**2)) < bound
    assert 0.235 < clipped < 0.267


@pytest.mark.parametrize("workers", [1, 2, 3])
def test_planes_on_threads_give_the_serial_slots_and_trees(workers):
    """The planes' slots and pooling trees built on `workers` threads (`per_plane`,
    `pool_trees`) are exactly those built one plane after the other (workers = 1)."""
    config = get_config("nano-occ")
    points = sweep(config, n=4000, seed=3)
    serial = prepare_points(points, config, workers=1)
    threaded = prepare_points(points, config, workers=workers)
    trees = pool_trees(threaded, workers)
    for plane in PLANE_AXES:
        one, other = serial.slots[plane], threaded.slots[plane]
        np.testing.assert_array_equal(other.point_slot, one.point_slot, err_msg=plane)
        np.testing.assert_array_equal(other.cells, one.cells, err_msg=plane)
        expect = pool_tree(one.point_slot, len(one.cells), one.groups)
        assert trees[plane] is other.tree  # cached on the slots, as the property caches
        assert len(trees[plane].levels) == len(expect.levels)
        for got, want in zip(trees[plane].levels, expect.levels):
            np.testing.assert_array_equal(got, want, err_msg=plane)
        np.testing.assert_array_equal(trees[plane].rows, expect.rows, err_msg=plane)


def reference_invalid(points: np.ndarray, bounds: PointBounds) -> np.ndarray:
    """Row by row: a row is invalid if any value is NaN or Inf or beyond its bound."""
    out = []
    for row in points.tolist():
        bad = not all(math.isfinite(v) for v in row)
        bad |= any(abs(v) > bounds.max_coordinate for v in row[:3])
        bad |= not bounds.intensity[0] <= row[3] <= bounds.intensity[1]
        bad |= len(row) > 4 and abs(row[4]) > bounds.max_fifth
        out.append(bad)
    return np.array(out)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("columns", [4, 5])
def test_invalid_rows_match_a_row_by_row_reference(dtype, columns):
    """`PointBounds.invalid` (one pass per column) flags exactly the rows the row-wise reference
    flags: NaN, +-Inf and values just past or on each bound, under finite bounds, infinite ones
    (finiteness only) and half-infinite ones."""
    rng = np.random.default_rng(columns)
    points = rng.uniform(-1200, 1200, (400, columns)).astype(dtype)
    points[:, 3] = rng.uniform(-5, 260, 400)
    specials = [np.nan, np.inf, -np.inf, 1000.0, -1000.0, 1000.5, 255.0, 0.0, -0.5, 3.0]
    hit = rng.random(points.shape) < 0.08
    points[hit] = rng.choice(specials, int(hit.sum()))
    for bounds in (
        DEFAULT_BOUNDS,
        FINITE_ONLY,
        PointBounds(3.0, (0.0, 255.0), 3.0),
        PointBounds(np.inf, (0.0, np.inf), 1000.0),
    ):
        np.testing.assert_array_equal(
            bounds.invalid(points), reference_invalid(points, bounds), err_msg=str(bounds)
        )
