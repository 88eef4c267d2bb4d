"""The projector split into six graphs, for sweeps too large to hold at once.

The whole-sweep projector (`projector.DeployProjector`) keeps every point's activations of the
point MLP (64, 128, 256 and C floats, several of them alive at once) and a gather tree as wide
as the points, so a frame's peak grows by kilobytes per point (docs/performance.md, "Memory").
The split computes the same
function over chunks of points, in bounded memory:

    point_stats{l}  features (n, 10) of one chunk + the statistics of the batch norms before
                    norm l -> the chunk's mean and sum of squared deviations of norm l's
                    input (l = 0..3, norms of width 10, 64, 128, 256)
    point_features  features (n, 10) + the sweep's statistics -> max(0, point MLP) (n, C)
    planes          per plane the pooled slots (M_p, K * C) and the occupied cells (M_p,)
                    -> hw, wd, dh, the faithful `Projector.dense_plane`

The runtime (`pointocc_runtime.split`) runs point_stats0..3 over every chunk in turn, merges
the chunks' moments (the pairwise update of Chan, Golub and LeVeque, in float64), pools each
chunk's features into the slots by max (exact in any order, floored at 0 as spconv's max-pool)
and runs planes once. The statistics differ from the whole-sweep ones by float rounding only.

Proved by tests/test_split.py: `test_split_projector_equals_the_faithful_one` (these modules in
PyTorch, chunk by chunk, against `projector.Projector`) and the runtime's split path against the
whole-sweep graph.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from pointocc_runtime.config import PLANES

from ..projector import BatchStatNorm, Projector
from .projector import block_padded, padded_sum


def norm_widths(mlp: nn.Sequential) -> tuple[int, ...]:
    """The widths of the point MLP's batch norms, in order: (10, 64, 128, 256)."""
    return tuple(m.num_features for m in mlp if isinstance(m, BatchStatNorm))


def chunk_moments(x: Tensor, n: int) -> tuple[Tensor, Tensor]:
    """(mean (C,), sum of squared deviations from it (C,)) over the rows of x (n, C).

    The rows are padded to whole STAT_BLOCK blocks with copies of row 0, kept out of the sums
    by a 0/1 mask: the two-level sums of the whole-sweep projector (`padded_sum`)."""
    x, mask = block_padded(x)  # (n + pad, C)
    mean = padded_sum(x, mask) / n
    centred = x - mean
    return mean, padded_sum(centred * centred, mask)


class SplitPointMLP(nn.Module):
    """The point MLP on one chunk, its batch norms given the sweep's statistics.

    moments=l is the point_stats{l} graph: (mean, sum of squared deviations) of norm l's input
    over the chunk, the layers before it run with the statistics of norms 0..l-1 (the layers
    from norm l on are not run); moments=None is point_features: max(0, MLP) (n, C) with every
    norm's statistics, the floor the pooling applies.
    """

    def __init__(self, mlp: nn.Sequential, moments: int | None):
        super().__init__()
        self.layers = nn.ModuleList(mlp)
        self.moments = moments

    def forward(self, features: Tensor, *stats: Tensor):
        """features (n, 10), n >= 2; stats: mean_i (C_i,), var_i (C_i,) for every norm i before
        norm `moments` (all of them for point_features)."""
        n = features.shape[0]
        x, norm = features, 0
        for layer in self.layers:
            if not isinstance(layer, BatchStatNorm):
                x = layer(x)
                continue
            if norm == self.moments:
                return chunk_moments(x, n)
            mean, var = stats[2 * norm], stats[2 * norm + 1]
            x = F.batch_norm(x, mean, var, layer.weight, layer.bias, False, 0.0, layer.eps)
            norm += 1
        return torch.relu(x)


class SplitPlanes(nn.Module):
    """The planes graph: pooled slots -> the three planes, the faithful plane MLPs."""

    def __init__(self, projector: Projector):
        super().__init__()
        self.projector = projector

    def forward(self, *inputs: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Per plane grouped (M_p, K * C) and cells (M_p,) -> hw (1, C, rho, phi),
        wd (1, C, phi, z), dh (1, C, z, rho)."""
        return tuple(
            self.projector.dense_plane(p, inputs[2 * i], inputs[2 * i + 1])
            for i, p in enumerate(PLANES)
        )


def split_graphs(projector: Projector) -> dict[str, nn.Module]:
    """The split projector's graph modules (point_stats0..3, point_features, planes), sharing
    the projector's weights."""
    mlp = projector.point_mlp
    stats = {f"point_stats{i}": SplitPointMLP(mlp, i) for i in range(len(norm_widths(mlp)))}
    return {
        **stats,
        "point_features": SplitPointMLP(mlp, None),
        "planes": SplitPlanes(projector),
    }


__all__ = ["SplitPlanes", "SplitPointMLP", "chunk_moments", "norm_widths", "split_graphs"]
