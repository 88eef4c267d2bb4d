"""Plain numpy references of the projector's pooling, for tests: the faithful scatter-max and the
gather tree of `pointocc_runtime.pooling` evaluated as the projector graph evaluates it."""

from __future__ import annotations

import numpy as np

from pointocc_runtime.pooling import PoolTree


def pool_reference(features: np.ndarray, point_slot: np.ndarray, num_slots: int) -> np.ndarray:
    """Scatter-max of features [N, C] into num_slots slots [num_slots, C], 0 where empty; points
    with point_slot >= num_slots (the sink) are pooled nowhere."""
    out = np.full((num_slots, features.shape[1]), -np.inf, features.dtype)
    keep = point_slot < num_slots
    np.maximum.at(out, point_slot[keep], features[keep])
    out[np.isneginf(out)] = 0
    return out


def pool_with_tree(features: np.ndarray, tree: PoolTree) -> np.ndarray:
    """The tree's pooling of features [N, C] -> [M * K, C], level by level as the graph does."""
    rows, outs = features, []
    for level in tree.levels:
        rows = rows[level].max(axis=1)
        outs.append(rows)
    table = np.concatenate(outs + [np.zeros((1, features.shape[1]), features.dtype)])
    return table[tree.rows.ravel()]
