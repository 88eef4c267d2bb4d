"""The projector over chunks of points, in memory that does not grow with the sweep's activations.

The whole-sweep projector graph holds every point's point-MLP activations and a gather tree as
wide as the points at once (kilobytes per point: docs/performance.md, "Memory"). The
split projector (`pointocc.model.deploy.split`) computes the same planes chunk by chunk:

    1. for each batch norm l of the point MLP in turn (its statistics need those of the norms
       before it), point_stats{l} over every chunk: the chunks' means and sums of squared
       deviations, merged in float64 by the pairwise update of Chan, Golub and LeVeque
       -> mean_l, var_l (biased, as the original's BatchNorm1d)
    2. point_features over every chunk with all statistics -> max(0, MLP) (n, C), pooled at once
       into the slots of each plane by max (`pool_max`; exact in any order, and every slot
       starts at 0, spconv's floor)
    3. planes on the pooled slots -> hw, wd, dh

Memory: the slot tables (M_p * K + 1, C) per plane plus one chunk's activations, whatever the
number of points. Time: each layer of the point MLP before its last batch norm runs once more
per norm after it (the first Linear four times, the 128 -> 256 Linear twice), the last Linear
once.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from .config import PLANES, PointOccConfig
from .contract import NORM_WIDTHS
from .preprocess import PreparedPoints

#: Points per chunk: with onnxruntime's memory arena kept between calls (twice as fast as
#: releasing it), 2^15 points keep a chunk's activations near 0.2 GB per graph; as fast per
#: point as 2^14 to 2^17 (`benchmarks/memory.py`). A multiple of the statistics' 512-row block.
POINT_CHUNK = 1 << 15
#: Sweeps of more points than this run through the split projector when the model directory has
#: it (`Pipeline(point_chunk=...)` chooses otherwise); fewer run through the whole-sweep graph.
SPLIT_ABOVE = 1 << 19
#: Rows of each run that `run_max` takes one shift at a time.
DIRECT_ROWS = 8


def chunk_bounds(n: int, chunk: int) -> list[tuple[int, int]]:
    """[a, b) row ranges of `chunk` rows covering n >= 2 rows, none shorter than 2 (the batch
    statistics' minimum): a 1-row tail joins the chunk before it."""
    if chunk < 2:
        raise ValueError(f"point_chunk must be at least 2 points, got {chunk}")
    bounds = [(a, min(a + chunk, n)) for a in range(0, n, chunk)]
    if len(bounds) > 1 and bounds[-1][1] - bounds[-1][0] < 2:
        bounds[-2:] = [(bounds[-2][0], n)]
    return bounds


def merge_moments(
    counts: np.ndarray, means: list[np.ndarray], m2s: list[np.ndarray]
) -> tuple[np.ndarray, np.ndarray]:
    """The sweep's (mean, biased variance), float32 (C,), from each chunk's count, mean (C,) and
    sum of squared deviations from its own mean (C,): mean = sum n_i mean_i / N and
    M2 = sum M2_i + sum n_i (mean_i - mean)^2, in float64."""
    n = counts.astype(np.float64)[:, None]  # (chunks, 1)
    mu = np.stack(means).astype(np.float64)  # (chunks, C)
    total = n.sum()
    mean = (n * mu).sum(0) / total
    m2 = np.stack(m2s).astype(np.float64).sum(0) + (n * (mu - mean) ** 2).sum(0)
    return mean.astype(np.float32), (m2 / total).astype(np.float32)


def run_max(rows: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """Max of each run of rows (R, C) starting at `starts` (G,), ascending, the last run ending
    at R -> (G, C): the first DIRECT_ROWS rows of every run by shifted maxima (most runs are
    that short, and numpy's reduceat costs microseconds per run), the rest of the longer runs by
    reduceat."""
    counts = np.diff(np.r_[starts, len(rows)])  # (G,)
    out = rows[starts]  # (G, C)
    live = np.arange(len(starts))
    for k in range(1, DIRECT_ROWS):
        live = live[counts[live] > k]
        if not live.size:
            return out
        out[live] = np.maximum(out[live], rows[starts[live] + k])
    long = live[counts[live] > DIRECT_ROWS]
    if long.size:
        ends = starts[long] + counts[long]
        bounds = np.stack([starts[long] + DIRECT_ROWS, ends], 1).ravel()  # (start, end) pairs
        if bounds[-1] == len(rows):
            bounds = bounds[:-1]  # reduceat runs the last segment to the end by itself
        tails = np.maximum.reduceat(rows, bounds, axis=0)[::2]  # (long, C)
        out[long] = np.maximum(out[long], tails)
    return out


def pool_max(table: np.ndarray, features: np.ndarray, slot: np.ndarray) -> None:
    """table[s] = max(table[s], max of the features of the points in slot s), in place.

    Args:
        table: float32 (S + 1, C), the slots and, last, the sink of points pooled nowhere.
        features: float32 (n, C).
        slot: int64 (n,) in [0, S].
    """
    order = np.argsort(slot, kind="stable")
    sorted_slot = slot[order]
    starts = np.flatnonzero(np.r_[True, sorted_slot[1:] != sorted_slot[:-1]])  # (G,)
    runs = run_max(features[order], starts)  # (G, C)
    rows = sorted_slot[starts]  # (G,) distinct
    table[rows] = np.maximum(table[rows], runs)


#: run(graph name, {input name: array}) -> the graph's outputs in contract order.
Run = Callable[[str, dict[str, np.ndarray]], list[np.ndarray]]


def sweep_statistics(run: Run, features: np.ndarray, bounds) -> dict[str, np.ndarray]:
    """{mean_l, var_l} of every batch norm l over the sweep: point_stats{l} over the chunks
    `bounds`, with the statistics of the norms before l, merged."""
    counts = np.array([b - a for a, b in bounds])
    stats: dict[str, np.ndarray] = {}
    for i in range(len(NORM_WIDTHS)):
        moments = [run(f"point_stats{i}", {"features": features[a:b], **stats}) for a, b in bounds]
        stats[f"mean{i}"], stats[f"var{i}"] = merge_moments(
            counts, [m[0] for m in moments], [m[1] for m in moments]
        )
    return stats


def pooled_slots(
    run: Run, prepared: PreparedPoints, config: PointOccConfig, bounds, stats
) -> dict[str, np.ndarray]:
    """The planes graph's feed: point_features over the chunks, pooled into every plane's
    slots -> {p}_grouped (M_p, K * C), {p}_cells (M_p,)."""
    c, k = config.point_channels, config.groups
    tables = {
        p: np.zeros((len(prepared.slots[p].cells) * k + 1, c), np.float32) for p in PLANES
    }  # (M_p * K + 1, C): slots, then the sink
    for a, b in bounds:
        f = run("point_features", {"features": prepared.features[a:b], **stats})[0]  # (n, C)
        for p in PLANES:
            pool_max(tables[p], f, prepared.slots[p].point_slot[a:b])
        del f
    feed = {}
    for p in PLANES:
        cells = prepared.slots[p].cells
        feed[f"{p}_grouped"] = tables[p][:-1].reshape(len(cells), k * c)  # a view, no copy
        feed[f"{p}_cells"] = cells
    return feed


def split_planes(run: Run, prepared: PreparedPoints, config: PointOccConfig, chunk: int):
    """The projector's three planes [hw, wd, dh] by the split graphs, `chunk` points a call."""
    bounds = chunk_bounds(prepared.num_points, chunk)
    stats = sweep_statistics(run, prepared.features, bounds)
    return run("planes", pooled_slots(run, prepared, config, bounds, stats))
