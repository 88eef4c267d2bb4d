"""Max pooling of points into slots as a tree of duplicate-free gathers.

The projector pools point features into (occupied cell, group) slots by max. A scatter with
reduction does that in one operator, but onnxruntime's ScatterElements(max) runs on one thread
(most of the paper occupancy model's projector time: docs/graphs.md, "Projector") and its
ScatterND(max) is not thread-safe with repeated indices (microsoft/onnxruntime #18048: wrong
maxima). Max is associative, so the same maxima come from a tree of gathers:

    level 1: each slot's points (sorted by slot) in runs of ARITY, a run padded with its own first
             point -> one row per run = max of the run's rows
    level l: the rows of every slot that still has more than one, again in runs of ARITY
    ...
    level POOL_DEPTH: every slot still holding several rows, in one run as wide as the widest
             (each padded with its own first row), so no slot is ever too full: the width is
             ARITY unless a slot holds more than ARITY ** POOL_DEPTH points (the level's width
             is a dynamic axis of the graph)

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
#: The points one slot can hold in a model directory of format 3, whose last level is ARITY
#: wide; later exports take any number.
FIXED_TREE_POINTS = ARITY**POOL_DEPTH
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

    Returns:
        POOL_DEPTH levels of width ARITY, the last one wider where a slot holds more than
        ARITY ** POOL_DEPTH points.
    """
    num_slots = num_cells * groups
    order = np.argsort(point_slot, kind="stable")
    slot = point_slot[order]
    keep = slot < num_slots
    src, grp = order[keep], slot[keep]  # input rows of the level, sorted by slot
    final = np.full(num_slots, -1, np.int64)
    levels: list[np.ndarray] = []
    offset = 0  # first row of this level in the concatenated table
    for depth in range(1, POOL_DEPTH + 1):
        n = len(grp)
        if n == 0:
            levels.append(np.zeros((DUMMY_ROWS, ARITY), np.int64))
            offset += DUMMY_ROWS
            continue
        starts = np.flatnonzero(np.r_[True, grp[1:] != grp[:-1]])  # (G,)
        counts = np.diff(np.r_[starts, n])
        # the last level takes each slot's rows in one run, as wide as the fullest slot
        arity = ARITY if depth < POOL_DEPTH else max(ARITY, int(counts.max()))
        member_group = np.repeat(np.arange(len(starts)), counts)
        rank = np.arange(n) - starts[member_group]
        runs = -(-counts // arity)  # ceil
        first_run = np.r_[0, np.cumsum(runs)[:-1]]
        out_row = first_run[member_group] + rank // arity
        table = np.empty((int(runs.sum()), arity), np.int64)
        lead = rank % arity == 0
        table[out_row[lead]] = src[lead, None]  # pad every run with its first row
        table[out_row, rank % arity] = src
        done = runs == 1
        final[grp[starts[done]]] = offset + first_run[done]
        # next level: the runs of slots that still have several rows
        again = np.repeat(~done, runs)
        src = np.flatnonzero(again)
        grp = np.repeat(grp[starts], runs)[again]
        if len(table) < DUMMY_ROWS:
            table = np.concatenate([table, np.zeros((DUMMY_ROWS - len(table), arity), np.int64)])
        levels.append(table)
        offset += len(table)
    assert not len(grp)  # the last level closed every slot
    final[final < 0] = offset  # the zero row
    return PoolTree(tuple(levels), final.reshape(num_cells, groups))


__all__ = ["ARITY", "POOL_DEPTH", "PoolTree", "pool_tree"]
