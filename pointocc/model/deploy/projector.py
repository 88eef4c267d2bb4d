"""The projector graph's module: an exact rewrite of `pointocc.model.projector.Projector`.

What changes against the faithful projector (docs/graphs.md, "Projector"):
- Pooling into (occupied cell, group) slots is a tree of duplicate-free gathers and maxima
  (`pointocc_runtime.pooling`) instead of a scatter-max: max is associative, so the maxima are
  bitwise the faithful ones, on every onnxruntime thread count.
- The point MLP (`DeployPointMLP`) takes the same two-level batch statistics as
  `projector.BatchStatNorm` without slicing: the points are padded to whole blocks of
  STAT_BLOCK rows with copies of the first one, kept out of every sum by a 0/1 mask in a batched
  product (`padded_sum`); a Linear followed by batch normalisation outputs centred rows
  directly (its bias becomes -mean(input) @ W^T), and the normalisation is one
  BatchNormalization with mean 0.
- The plane MLPs and the empty-cell constant are the faithful module's own (`dense_plane`).

Proved by tests/test_deploy.py: `test_pool_tree_equals_scatter_max_bitwise`,
`test_deployed_point_mlp_keeps_the_batch_statistics` and
`test_deployed_projector_equals_the_faithful_one`; against the original's spconv operator by
tests/spconv_crosscheck.py.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from pointocc_runtime.config import PLANES
from pointocc_runtime.pooling import ARITY

from ..projector import STAT_BLOCK, BatchStatNorm, Projector


def block_pad(n: int) -> int:
    """Rows that make n rows whole STAT_BLOCK blocks, (-n) mod STAT_BLOCK, written with a
    division only: the ONNX Mod a modulo exports to is not taken by OpenVINO's build of
    onnxruntime (onnxruntime-openvino 1.24), which would leave the projector graph unplaced."""
    return (n + STAT_BLOCK - 1) // STAT_BLOCK * STAT_BLOCK - n


def block_padded(x: Tensor) -> tuple[Tensor, Tensor]:
    """x (N, C) -> (x padded to whole STAT_BLOCK blocks with copies of row 0 (N + pad, C), its
    mask (blocks, MASK_ROWS, STAT_BLOCK) for `padded_sum`: 1 on the real rows, 0 on the padding,
    each block's row repeated)."""
    n = x.shape[0]
    pad = block_pad(n)
    x = torch.cat([x, x[:1].expand(pad, x.shape[1])])  # (N + pad, C)
    mask = (torch.arange(n + pad) < n).to(x.dtype).reshape(-1, 1, STAT_BLOCK)
    return x, mask.expand(-1, MASK_ROWS, -1)


#: Rows of the mask of `padded_sum`'s product, all the same. With one row, OpenVINO 2025.4 (the
#: build of onnxruntime-openvino 1.24) on an AVX2 CPU computes the (1 x block) @ (block x C)
#: products differently at 1 and 2 threads, 6.6e-7 apart, enough to move labels; with two it
#: is bitwise the same at both, and neither OpenVINO nor onnxruntime's CPU kernels take
#: measurably longer over the projector (docs/performance.md).
MASK_ROWS = 2


def padded_sum(x: Tensor, mask: Tensor) -> Tensor:
    """Column sums of the real rows of x (N + pad, C), N + pad a multiple of STAT_BLOCK, with
    `block_padded`'s mask (blocks, MASK_ROWS, STAT_BLOCK): the two-level sums of
    `projector.batch_mean` (block sums as one batched (rows x block) @ (block x C) product, then
    their sum), the padding multiplied by zero."""
    blocks = mask @ x.reshape(mask.shape[0], STAT_BLOCK, x.shape[1])  # (blocks, MASK_ROWS, C)
    return blocks[:, 0].sum(0)  # (C,)


def pool_level(x: Tensor, level: Tensor, last: bool) -> Tensor:
    """One level of the pooling tree: rows x (R, C), level (T, ARITY) (the last level may be
    wider) -> (T, C), each row the maximum of the rows its run names.

    A level of ARITY columns is ARITY row gathers and an elementwise maximum, the same bits as
    one gather of (T, ARITY, C) and a ReduceMax over its middle axis (max is exact): OpenVINO
    runs the `occ-t` projector in 0.84x the time this way, onnxruntime's CPU kernels in about
    the same (docs/performance.md). The last level, whose width is a dynamic axis, keeps the
    gather-and-reduce form."""
    if last:
        return x[level].amax(1)
    out = x.index_select(0, level[:, 0])
    for k in range(1, ARITY):
        out = torch.maximum(out, x.index_select(0, level[:, k]))
    return out


class DeployPointMLP(nn.Module):
    """The faithful point MLP (`projector.point_mlp`) with the same batch statistics, computed
    without slicing: every BatchStatNorm becomes a BatchNormalization with the sweep's
    statistics, and a Linear before one outputs centred rows.

    The input is padded to a multiple of STAT_BLOCK rows with copies of the first point (finite
    at every layer), which a 0/1 mask keeps out of every sum.
    """

    def __init__(self, mlp: nn.Sequential):
        super().__init__()
        self.layers = nn.ModuleList(mlp)
        # (layer, the BatchStatNorm right after it or None), a norm merged into its Linear
        layers, self.steps = list(mlp), []
        for i, layer in enumerate(layers):
            after = layers[i + 1] if i + 1 < len(layers) else None
            if isinstance(layer, BatchStatNorm) and self.steps and self.steps[-1][1] is layer:
                continue
            merged = isinstance(layer, nn.Linear) and isinstance(after, BatchStatNorm)
            self.steps.append((layer, after if merged else None))

    @staticmethod
    def _normalise(centred: Tensor, norm: BatchStatNorm, n: int, mask: Tensor) -> Tensor:
        var = padded_sum(centred * centred, mask) / n  # (C,) biased, as the faithful one
        zero = torch.zeros_like(var)
        return F.batch_norm(centred, zero, var, norm.weight, norm.bias, False, 0.0, norm.eps)

    def forward(self, features: Tensor) -> Tensor:
        """(N, F) -> (N + pad, C), N >= 2; rows from N on are the padding (row 0's copies),
        which the pooling never reads."""
        n = features.shape[0]
        x, mask = block_padded(features)  # (N + pad, F)
        for layer, norm in self.steps:
            if isinstance(layer, BatchStatNorm):
                mean = padded_sum(x, mask) / n
                x = self._normalise(x - mean, layer, n, mask)
            elif norm is not None:
                mean = padded_sum(x, mask) / n  # (C_in,) mean of the Linear's input
                centred = F.linear(x, layer.weight, -(mean @ layer.weight.t()))  # y - mean(y)
                x = self._normalise(centred, norm, n, mask)
            else:
                x = layer(x)
        return x


class DeployProjector(nn.Module):
    """The projector graph: the faithful projector's MLPs around tree pooling."""

    def __init__(self, projector: Projector):
        super().__init__()
        self.config = projector.config
        self.projector = projector
        self.point_mlp = DeployPointMLP(projector.point_mlp)

    def forward(self, features: Tensor, *planes: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Features (N, 10) + per plane: POOL_DEPTH tree levels (T_l, ARITY), rows (M, K),
        cells (M,) -> hw (1, C, rho, phi), wd (1, C, phi, z), dh (1, C, z, rho)."""
        # spconv's floor, max(0, max_i f_i) = max_i max(0, f_i), once on the points for all three
        # planes: onnxruntime fuses it into the point MLP's last MatMul.
        f = torch.relu(self.point_mlp(features))  # (N, C)
        per_plane = len(planes) // len(PLANES)
        out = []
        for i, p in enumerate(PLANES):
            *levels, rows, cells = planes[i * per_plane : (i + 1) * per_plane]
            x, pooled = f, []
            for depth, level in enumerate(levels, 1):
                x = pool_level(x, level, depth == len(levels))  # (T_l, C)
                pooled.append(x)
            table = torch.cat(pooled + [f.new_zeros(1, f.shape[1])])  # (sum T_l + 1, C)
            grouped = table[rows].flatten(1)  # (M, K * C), group-major, >= 0
            out.append(self.projector.dense_plane(p, grouped, cells))
        return tuple(out)


__all__ = ["DeployPointMLP", "DeployProjector", "block_padded", "padded_sum"]
