"""The head and grid_head graphs' modules: exact rewrites of `pointocc.model.head.TPVHead`.

What changes against the faithful head (docs/graphs.md, "Heads"):
- x2 upsampling then border sampling compose into at most 3 taps of the neck's rows per axis
  (`pointocc_runtime.sampling`, float64 tables): a query reads 3 x 3 rows of each plane with a
  Gather and a weighted sum (`tap_sum`). The first Linear already ran in the backbone graph
  (`deploy.encoder.DeployEncoder`).
- No activation separates the decoder's second Linear from the classifier: they fold into one
  hidden -> classes Linear (`FoldedDecoder`, folded in float64).
- Softplus has two forms (`SOFTPLUS_FORMS`), each the faster on some provider: "split",
  relu(x) - log(sigmoid(|x|)), lowers to five vectorised onnxruntime CPU kernels (the default
  graph); "native" is one ONNX Softplus, which OpenVINO runs as one fused vectorised kernel and
  onnxruntime's CPU provider 2x slower than "split" (docs/performance.md). Beyond torch's
  threshold 20 either differs from torch's softplus by under 2e-9.
- For the fixed occupancy grid (`GridHead`) the queries are separable: a column reads HW once
  (9 taps, as a dense row over the call's HW rows: `hw_matrix`) for all its heights and the
  per-frame grid table with 2 + 2 taps. A call's columns are
  compact in (phi, rho), so they read few rows of either table
  (`pointocc_runtime.sampling.grid_chunks`): the runtime hands each call only those rows, and
  the call applies every column's 4 side taps as one dense matrix product, instead of gathering
  4 rows of Z x hidden floats per column. A call's inputs are then small, so a provider that
  converts its inputs to a reduced precision on every call (OpenVINO in bf16) converts those
  rows only, not the whole frame's tables.

Proved by tests/test_deploy.py: `test_axis_taps_compose_upsampling_and_border_sampling`,
`test_grid_tables_are_separable_and_match_the_query_grid`,
`test_erf_gelu_and_softplus_match_torch` and `test_deployed_heads_equal_the_faithful_head`.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from pointocc_runtime.config import PointOccConfig

from ..head import TPVHead


def tap_sum(rows: Tensor, index: Tensor, weight: Tensor) -> Tensor:
    """Weighted sum of gathered rows: rows (R, ...), index / weight (Q, T) -> (Q, ...), as one
    batched (1 x T) @ (T x row) product per query (no elementwise pass over the gathered taps)."""
    gathered = rows[index].flatten(2)  # (Q, T, row)
    out = weight.unsqueeze(1) @ gathered  # (Q, 1, row)
    return out.reshape(index.shape[0], *rows.shape[1:])


def hw_matrix(index: Tensor, weight: Tensor, rows: int) -> Tensor:
    """Taps index / weight (G, T) into `rows` rows as a dense (G, rows) matrix, the weights of
    repeated indices summed: `tap_sum(table, index, weight)` = hw_matrix(...) @ table.

    Built in the graph from a one-hot comparison, so the contract keeps its taps. A grid head
    call reads few HW rows (228 on average for 256 `occ` columns, 41 for `occ-t`), and the
    dense product beats gathering (G, T, hidden) rows, which OpenVINO does with its reference
    (scalar) kernel (docs/performance.md, "The grid head's HW taps")."""
    onehot = (index.unsqueeze(-1) == torch.arange(rows, device=index.device)).to(weight.dtype)
    return (weight.unsqueeze(1) @ onehot).squeeze(1)  # (G, 1, T) @ (G, T, rows)


def softplus(x: Tensor) -> Tensor:
    """log(1 + exp(x)), stable for all x, as relu(x) - log(sigmoid(|x|)) (the "split" form)."""
    return torch.relu(x) - torch.log(torch.sigmoid(x.abs()))


def native_softplus(x: Tensor) -> Tensor:
    """log(1 + exp(x)) as torch's softplus, exported as one ONNX Softplus (the "native" form;
    `pointocc_export.graphs` drops torch's threshold, above which the two differ by < 2e-9)."""
    return F.softplus(x)


#: The head graphs' softplus forms: the default graph's first, then the others a model directory
#: also holds (`pointocc_runtime.contract.FORMS`).
SOFTPLUS_FORMS = {"split": softplus, "native": native_softplus}


class FoldedDecoder(nn.Module):
    """softplus(h) -> logits, the decoder's second Linear and the classifier folded into one."""

    def __init__(self, head: TPVHead, form: str = "split"):
        super().__init__()
        if form not in SOFTPLUS_FORMS:
            raise ValueError(f"softplus form must be one of {tuple(SOFTPLUS_FORMS)}, got {form!r}")
        self.activation = SOFTPLUS_FORMS[form]
        lin2, cls = head.decoder[2], head.classifier
        w2, b2 = lin2.weight.detach().double(), lin2.bias.detach().double()
        wc, bc = cls.weight.detach().double(), cls.bias.detach().double()
        self.register_buffer("weight", (wc @ w2).float())  # (classes, hidden)
        self.register_buffer("bias", (wc @ b2 + bc).float())  # (classes,)

    def forward(self, h: Tensor) -> Tensor:
        """(..., hidden) pre-activations -> (..., classes) logits."""
        return F.linear(self.activation(h), self.weight, self.bias)


class PointHead(nn.Module):
    """The head graph: logits at arbitrary queries from their sampling tables."""

    def __init__(self, head: TPVHead, form: str = "split"):
        super().__init__()
        self.decode = FoldedDecoder(head, form)

    def forward(
        self,
        tpv_hw: Tensor,
        tpv_wd: Tensor,
        tpv_dh: Tensor,
        hw_index: Tensor,
        hw_weight: Tensor,
        wd_index: Tensor,
        wd_weight: Tensor,
        dh_index: Tensor,
        dh_weight: Tensor,
    ) -> Tensor:
        """TPV rows (R_p, hidden) + per-query taps (Q, T_p) -> logits (Q, classes)."""
        h = tap_sum(tpv_hw, hw_index, hw_weight)
        h = h + tap_sum(tpv_wd, wd_index, wd_weight)
        h = h + tap_sum(tpv_dh, dh_index, dh_weight)  # (Q, hidden)
        return self.decode(h)


class GridHead(nn.Module):
    """The grid_head graph: logits of whole columns of the coarse occupancy grid.

    A call takes the rows of the frame's tables that its columns read
    (`pointocc_runtime.sampling.GridChunk.inputs`): hw_table of tpv_hw and side_table of the
    grid table (WD and DH already at the grid's heights, `DeployEncoder`). A column is a
    weighted sum of 2 + 2 rows of (Z * hidden) of side_table, taken over the call's R rows as a
    (G, R) @ (R, Z * hidden) product, plus HW once: its 9 taps placed over the call's R_hw
    rows of hw_table in the graph (`hw_matrix`), a (G, R_hw) @ (R_hw, hidden) product.
    """

    def __init__(self, config: PointOccConfig, head: TPVHead, form: str = "split"):
        super().__init__()
        self.config = config
        self.decode = FoldedDecoder(head, form)

    def forward(
        self,
        hw_table: Tensor,
        side_table: Tensor,
        hw_index: Tensor,
        hw_weight: Tensor,
        side_matrix: Tensor,
    ) -> Tensor:
        """A call's table rows + the taps of its G columns -> logits (G, Z, classes)."""
        g, hidden = hw_index.shape[0], hw_table.shape[1]
        side = side_matrix @ side_table  # (G, R) @ (R, Z * hidden)
        hw = hw_matrix(hw_index, hw_weight, hw_table.shape[0]) @ hw_table  # (G, hidden)
        h = side.reshape(g, -1, hidden) + hw.unsqueeze(1)
        return self.decode(h)  # (G, Z, classes)


def run_grid_head(head: nn.Module, tpv_hw: Tensor, grid_table: Tensor, chunks) -> Tensor:
    """A grid head module over all its calls (`pointocc_runtime.sampling.grid_chunks`): logits
    (X*Y, Z, classes) of every column, in C order of (x, y)."""
    parts = []
    for c in chunks:
        tables = (tpv_hw[torch.from_numpy(c.hw_rows)], grid_table[torch.from_numpy(c.side_rows)])
        parts.append((c.columns, head(*tables, *map(torch.from_numpy, c.feed.values()))))
    out = parts[0][1].new_empty(sum(len(c) for c, _ in parts), *parts[0][1].shape[1:])
    for columns, logits in parts:
        out[torch.from_numpy(columns)] = logits[: len(columns)]
    return out


__all__ = [
    "SOFTPLUS_FORMS",
    "FoldedDecoder",
    "GridHead",
    "PointHead",
    "hw_matrix",
    "native_softplus",
    "run_grid_head",
    "softplus",
    "tap_sum",
]
