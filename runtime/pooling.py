"""Max pooling of points into slots as a tree of duplicate-free gathers.

The projector pools point features into (occupied cell, group) slots by max. A scatter with
reduction does that in one operator, but onnxruntime's ScatterElements(max) runs on one thread at
about 23 ns per element (2.3 s of the paper occupancy model's 3.6 s projector on a 271k-point
sweep) and its ScatterND(max) is not thread-safe with repeated indices (microsoft/onnxruntime
#18048: wrong maxima). Max is associative, so the same maxima come from a tree of gathers:

    level 1: each slot's points (sorted by slot) in runs of ARITY, a run padded with its own first
             point -> one row per run = max of the run's rows
    level l: the rows of every slot that still has more than one, again in runs of ARITY
    ...      until every slot has one row (POOL_DEPTH levels: up to ARITY ** POOL_DEPTH points in
             a slot)

Every level only gathers (no write conflicts: threads are safe, results bitwise deterministic).
A level with nothing left to reduce gets two dummy rows, so no tensor is ever empty. `rows`
maps each (cell, group) slot to its final row in the concatenation of all levels' outputs plus
one zero row at the end (for slots without points).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

ARITY = 4
POOL_DEPTH = 8
#: Rows of a level that has nothing left to reduce (never an empty tensor).
DUMMY_ROWS = 2


@dataclass(frozen=True)
class PoolTree:
    """Attributes:
    levels: POOL_DEPTH int64 arrays [T_l, ARITY]: level l's rows index the rows of level l - 1
        (level 1: the points).
    rows: int64 [M, K], each slot's row in concat(level outputs) + [zero row].
    """

    levels: tuple[np.ndarray, ...]
    rows: np.ndarray


def pool_tree(point_slot: np.ndarray, num_cells: int, groups: int) -> PoolTree:
    """The gather tree of one plane.

    Args:
        point_slot: int64 [N] slot per point in [0, M * K]; M * K is the sink (pooled nowhere).
        num_cells: M occupied cells; groups: K.
    """
    num_slots = num_cells * groups
    order = np.argsort(point_slot, kind="stable")
    slot = point_slot[order]
    keep = slot < num_slots
    src, grp = order[keep], slot[keep]  # input rows of the level, sorted by slot
    final = np.full(num_slots, -1, np.int64)
    levels: list[np.ndarray] = []
    offset = 0  # first row of this level in the concatenated table
    for _ in range(POOL_DEPTH):
        n = len(grp)
        if n == 0:
            levels.append(np.zeros((DUMMY_ROWS, ARITY), np.int64))
            offset += DUMMY_ROWS
            continue
        starts = np.flatnonzero(np.r_[True, grp[1:] != grp[:-1]])  # (G,)
        counts = np.diff(np.r_[starts, n])
        member_group = np.repeat(np.arange(len(starts)), counts)
        rank = np.arange(n) - starts[member_group]
        runs = -(-counts // ARITY)  # ceil
        first_run = np.r_[0, np.cumsum(runs)[:-1]]
        out_row = first_run[member_group] + rank // ARITY
        table = np.empty((int(runs.sum()), ARITY), np.int64)
        lead = rank % ARITY == 0
        table[out_row[lead]] = src[lead, None]  # pad every run with its first row
        table[out_row, rank % ARITY] = src
        done = runs == 1
        final[grp[starts[done]]] = offset + first_run[done]
        # next level: the runs of slots that still have several rows
        again = np.repeat(~done, runs)
        src = np.flatnonzero(again)
        grp = np.repeat(grp[starts], runs)[again]
        if len(table) < DUMMY_ROWS:
            table = np.concatenate([table, np.zeros((DUMMY_ROWS - len(table), ARITY), np.int64)])
        levels.append(table)
        offset += len(table)
    if len(grp):
        raise ValueError(
            f"a pooling slot holds more than {ARITY**POOL_DEPTH:,} points; split the sweep or "
            "use a finer partition"
        )
    final[final < 0] = offset  # the zero row
    return PoolTree(tuple(levels), final.reshape(num_cells, groups))


def pool_reference(features: np.ndarray, point_slot: np.ndarray, num_slots: int) -> np.ndarray:
    """Scatter-max of features [N, C] into num_slots slots (0 where empty), for tests."""
    out = np.full((num_slots, features.shape[1]), -np.inf, features.dtype)
    keep = point_slot < num_slots
    np.maximum.at(out, point_slot[keep], features[keep])
    out[np.isneginf(out)] = 0
    return out


def pool_with_tree(features: np.ndarray, tree: PoolTree) -> np.ndarray:
    """The tree's pooling in numpy [M * K, C], for tests (the graph does the same)."""
    rows, outs = features, []
    for level in tree.levels:
        rows = rows[level].max(axis=1)
        outs.append(rows)
    table = np.concatenate(outs + [np.zeros((1, features.shape[1]), features.dtype)])
    return table[tree.rows.ravel()]


__all__ = ["ARITY", "POOL_DEPTH", "PoolTree", "pool_reference", "pool_tree", "pool_with_tree"]
