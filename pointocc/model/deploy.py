"""The deployed form of the model: the faithful modules rewritten exactly for inference.

These modules are what the projector, backbone, head and grid_head graphs are exported from. They
hold weights derived from a trained `PointOcc` and give its logits up to float rounding:

- The head's first Linear (F -> hidden) moves onto the planes after the neck, before any
  upsampling: x2 bilinear upsampling and bilinear border sampling are linear maps whose weights
  sum to 1 per query, so Linear(sample(plane)) = sample(Linear(plane)), the bias added once.
  The backbone graph therefore outputs hidden-wide planes at the neck's resolution as rows
  (cells x hidden), 4x fewer pixels than the partition and no upsampling at all.
- Upsampling and sampling compose into at most 3 taps per axis (`pointocc_runtime.sampling`);
  the head reads the planes with Gather and a weighted sum.
- No activation separates the decoder's second Linear from the classifier: they fold into one
  hidden -> classes Linear.
- Softplus is written relu(x) - log(sigmoid(|x|)) (= max(x, 0) + log(1 + exp(-|x|))), which
  lowers to vectorised onnxruntime kernels; the faithful head's softplus has torch's threshold
  20, beyond which the two differ by under 2e-9.
- In the Swin backbone (a copy; the trained modules are untouched), GELU is written
  x * (1 + erf(x / sqrt 2)) * 0.5, the form onnxruntime fuses into one vectorised Gelu kernel
  (torch's own gelu exports as five elementwise operators that it does not fuse, 10x slower).
  The 1/sqrt(d) scale is folded into the q rows of the qkv Linear, and q, k and v enter their
  (shifted, padded) windows by one precomputed gather each from its output, the attention
  output returning by one more (`WindowOrderMSA`), instead of pad, roll, partition, split,
  per-head transposes, reverse, roll and crop. Patch merging concatenates each 2x2
  neighbourhood in (kh, kw, c) order, with the LayerNorm and reduction permuted to match
  (`BlockMerging`), so its transpose moves rows instead of single floats.
- The Swin FFNs run as 1x1 convolutions on the tokens' channels-last map (`ConvFFN`):
  onnxruntime's blocked convolution kernels beat its Gemm on these shapes, and the GELU between
  them stays in the blocked layout. The attention's Linears stay MatMuls (for them the
  reorders in and out of the blocked layout cost more than the kernels save), and the int8
  variant keeps the FFNs as MatMuls too, which its quantiser rewrites (`POINTWISE`).
- The projector pools by a tree of duplicate-free gathers and maxima instead of a scatter-max
  (`pointocc_runtime.pooling`): the same maxima, bitwise, on every onnxruntime thread count.
- Its point MLP (`DeployPointMLP`) takes the same two-level batch statistics without copying a
  slice of every activation: the points are padded to whole blocks with copies of the first one,
  kept out of the sums by a 0/1 mask in a batched product; a Linear followed by batch
  normalisation outputs centred rows directly (its bias becomes -mean(input) @ W^T), and the
  normalisation itself is one BatchNormalization with mean 0.
- For the fixed occupancy grid (`GridHead`) the query grid is separable: the HW sample is
  shared by all heights of a column, and WD / DH are resampled to the grid's heights and
  upsampled along phi / rho once per frame (in the backbone graph), leaving 2 taps per query on
  each.
"""

from __future__ import annotations

import copy
import math
from functools import lru_cache

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from pointocc_runtime.config import PLANES, PointOccConfig
from pointocc_runtime.sampling import grid_tables

from .head import TPVHead
from .neck import FPN
from .projector import STAT_BLOCK, BatchStatNorm, Projector
from .swin import FFN, PatchMerging, ShiftWindowMSA, Swin, shift_mask


def tap_sum(rows: Tensor, index: Tensor, weight: Tensor) -> Tensor:
    """Weighted sum of gathered rows: rows (R, ...), index / weight (Q, T) -> (Q, ...), as one
    batched (1 x T) @ (T x row) product per query (no elementwise pass over the gathered taps)."""
    gathered = rows[index].flatten(2)  # (Q, T, row)
    out = weight.unsqueeze(1) @ gathered  # (Q, 1, row)
    return out.reshape(index.shape[0], *rows.shape[1:])


def softplus(x: Tensor) -> Tensor:
    """log(1 + exp(x)), stable for all x."""
    return torch.relu(x) - torch.log(torch.sigmoid(x.abs()))


class FoldedDecoder(nn.Module):
    """softplus(h) -> logits, the decoder's second Linear and the classifier folded into one."""

    def __init__(self, head: TPVHead):
        super().__init__()
        lin2, cls = head.decoder[2], head.classifier
        w2, b2 = lin2.weight.detach().double(), lin2.bias.detach().double()
        wc, bc = cls.weight.detach().double(), cls.bias.detach().double()
        self.register_buffer("weight", (wc @ w2).float())  # (classes, hidden)
        self.register_buffer("bias", (wc @ b2 + bc).float())  # (classes,)

    def forward(self, h: Tensor) -> Tensor:
        """(..., hidden) pre-activations -> (..., classes) logits."""
        return F.linear(softplus(h), self.weight, self.bias)


class ErfGELU(nn.Module):
    """Exact (erf) GELU in the operator order onnxruntime's Gelu fusion recognises."""

    def forward(self, x: Tensor) -> Tensor:
        return (x * (1.0 + torch.erf(x / math.sqrt(2.0)))) * 0.5


@lru_cache(maxsize=64)
def window_order(
    height: int, width: int, window: int, shift: int, heads: int
) -> tuple[Tensor, Tensor, int]:
    """Gather tables between token order and per-head window order for one window partition.

    Rows are (token, head) pairs of a (H*W + 1, C) map viewed as ((H*W + 1) * heads, C / heads),
    token H*W being a zero token (the partition's padding). The partition is Swin's: pad right
    and bottom to whole windows, roll by (-shift, -shift), windows row-major, tokens row-major.

    Returns:
        into: int64 [nW * heads * window^2], row of each (window, head, slot);
        back: int64 [H * W * heads], (window, head, slot) position of each (token, head) row;
        nW: the number of windows.
    """
    hp, wp = height + (-height) % window, width + (-width) % window
    token = np.full((hp, wp), height * width, np.int64)  # padding -> the zero token
    token[:height, :width] = np.arange(height * width).reshape(height, width)
    token = np.roll(token, (-shift, -shift), (0, 1))
    n = window * window
    slots = token.reshape(hp // window, window, wp // window, window).transpose(0, 2, 1, 3)
    slots = slots.reshape(-1, n)  # (nW, N) token of each slot
    nw = len(slots)
    head = np.arange(heads)
    into = slots[:, None, :] * heads + head[None, :, None]  # (nW, heads, N)
    real = slots < height * width
    win, slot = np.nonzero(real)
    back = np.empty((height * width, heads), np.int64)
    back[slots[win, slot]] = (win[:, None] * heads + head[None, :]) * n + slot[:, None]
    return torch.from_numpy(into.reshape(-1)), torch.from_numpy(back.reshape(-1)), nw


class WindowOrderMSA(nn.Module):
    """`swin.ShiftWindowMSA` by gathers, with the 1/sqrt(d) scale folded into the q rows of the
    qkv Linear and the relative position bias gathered once into a (1, heads, N, N) constant.

    q, k and v are computed on the tokens plus one zero token (every padded slot's input) by one
    Linear, gathered straight from its (T + 1, 3C) output into (windows, heads, slots, head_dim)
    each, and the attention output is gathered back into token order before the output
    projection (a per-token Linear, so padded slots are never projected).
    """

    def __init__(self, shifted: ShiftWindowMSA):
        super().__init__()
        self.window, self.shift = shifted.window, shifted.shift
        msa = shifted.w_msa
        dims = msa.proj.in_features
        self.qkv = nn.Linear(dims, 3 * dims)
        with torch.no_grad():
            scale = torch.ones(3 * dims)
            scale[:dims] = msa.scale
            self.qkv.weight.copy_(msa.qkv.weight * scale[:, None])
            self.qkv.bias.copy_(msa.qkv.bias * scale)
        self.proj = msa.proj
        self.heads = msa.heads
        n = msa.window**2
        table = msa.relative_position_bias_table.detach()
        bias = table[msa.relative_position_index.reshape(-1)].reshape(n, n, -1)
        self.register_buffer("bias", bias.permute(2, 0, 1).unsqueeze(0).contiguous())

    def forward(self, x: Tensor, hw: tuple[int, int]) -> Tensor:
        """x (1, H*W, C), already normalised -> (1, H*W, C)."""
        b, tokens, c = x.shape
        if b != 1:
            raise ValueError(f"the deployed backbone runs one plane at a time, got batch {b}")
        h, w = hw
        heads, ws = self.heads, self.window
        d, n = c // heads, ws * ws
        into, back, nw = window_order(h, w, ws, self.shift, heads)
        into, back = into.to(x.device), back.to(x.device)
        # row (token, head) of a (T + 1, C) map -> row (token, part, head) of the (T + 1, 3C) one
        into = (into // heads) * (3 * heads) + into % heads
        rows = torch.cat([x, x.new_zeros(1, 1, c)], dim=1)  # (1, T + 1, C), the zero token last
        qkv = self.qkv(rows).reshape(-1, d)  # ((T + 1) * 3 * heads, d)
        q, k, v = (qkv[into + part * heads].reshape(nw, heads, n, d) for part in range(3))
        attn = q @ k.transpose(-2, -1) + self.bias  # (nW, heads, N, N)
        if self.shift:
            hp, wp = h + (-h) % ws, w + (-w) % ws
            mask = shift_mask(hp, wp, ws, self.shift).to(x.device, x.dtype)  # (nW, N, N)
            attn = attn + mask.unsqueeze(1)
        out = attn.softmax(dim=-1) @ v  # (nW, heads, N, d)
        out = out.reshape(-1, d)[back].reshape(1, tokens, c)
        return self.proj(out)


def conv1x1(linear: nn.Linear) -> nn.Conv2d:
    """The same map as a 1x1 convolution over channels."""
    conv = nn.Conv2d(linear.in_features, linear.out_features, 1, bias=linear.bias is not None)
    with torch.no_grad():
        conv.weight.copy_(linear.weight[:, :, None, None])
        if linear.bias is not None:
            conv.bias.copy_(linear.bias)
    return conv


class ConvFFN(nn.Module):
    """`swin.FFN` as 1x1 convolution -> GELU -> 1x1 convolution on the tokens.

    The rows (1, T, C) are viewed as a (1, 1, T, C) channels-last map and transposed to
    (1, C, 1, T); onnxruntime turns that Transpose into the channels-last input reorder of its
    blocked (NCHWc) convolutions and the Transpose back into their output reorder, and runs the
    GELU between them on the blocked layout. Alone, it runs 1.1-1.3x faster than the Gemm form
    on the Swin-T stage shapes (`benchmarks/pointwise_ffn.py`).
    """

    def __init__(self, ffn: FFN):
        super().__init__()
        self.layers = nn.Sequential(conv1x1(ffn.layers[0][0]), ErfGELU(), conv1x1(ffn.layers[1]))

    def forward(self, x: Tensor) -> Tensor:
        """x (1, T, C) -> (1, T, C)."""
        b, t, c = x.shape
        y = self.layers(x.reshape(b, 1, t, c).permute(0, 3, 1, 2))  # (1, C, 1, T)
        return y.permute(0, 2, 3, 1).reshape(b, t, c)


class BlockMerging(nn.Module):
    """`swin.PatchMerging` with its 2x2 neighbourhoods concatenated in (kh, kw, c) order: the
    transpose moves whole rows of 2C floats, not single floats as the Unfold order (c, kh, kw)
    does; the LayerNorm's affine parameters and the reduction's input columns are permuted to
    match, so the output is the same up to the order of the normalisation's sums."""

    def __init__(self, merging: PatchMerging):
        super().__init__()
        c = merging.norm.normalized_shape[0] // 4
        kh, kw, ch = np.meshgrid(np.arange(2), np.arange(2), np.arange(c), indexing="ij")
        unfold = torch.from_numpy((ch * 4 + kh * 2 + kw).reshape(-1))  # ours -> Unfold channel
        self.norm = copy.deepcopy(merging.norm)
        self.reduction = nn.Linear(4 * c, 2 * c, bias=False)
        with torch.no_grad():
            self.norm.weight.copy_(merging.norm.weight[unfold])
            self.norm.bias.copy_(merging.norm.bias[unfold])
            self.reduction.weight.copy_(merging.reduction.weight[:, unfold])

    def forward(self, x: Tensor, hw: tuple[int, int]) -> tuple[Tensor, tuple[int, int]]:
        """x (1, H*W, C) -> (1, ceil(H/2) * ceil(W/2), 2C)."""
        b, _, c = x.shape
        h, w = hw
        x = F.pad(x.reshape(b, h, w, c), (0, 0, 0, w % 2, 0, h % 2))  # (1, Hp, Wp, C)
        h2, w2 = (h + 1) // 2, (w + 1) // 2
        x = x.reshape(b, h2, 2, w2, 2 * c).transpose(2, 3)  # (1, H/2, W/2, kh, (kw, C))
        return self.reduction(self.norm(x.reshape(b, h2 * w2, 4 * c))), (h2, w2)


class MatMulLinear(nn.Module):
    """nn.Linear with its weight stored transposed, (in, out): exported as MatMul on an
    initializer (a Linear on 3-D input exports as MatMul(x, Transpose(W)), which leaves the
    weight behind a Transpose node for every consumer that does not fold it, quantisers
    included)."""

    def __init__(self, linear: nn.Linear):
        super().__init__()
        self.register_buffer("weight_t", linear.weight.detach().t().contiguous())
        bias = linear.bias
        self.register_buffer("bias", None if bias is None else bias.detach().clone())

    def forward(self, x: Tensor) -> Tensor:
        y = x @ self.weight_t
        return y if self.bias is None else y + self.bias


#: How the deployed backbone runs its FFNs: "conv" (1x1 convolutions, `ConvFFN`, the fp32
#: default) or "matmul" (MatMul nodes, the form `pointocc_export.quantize` quantises).
POINTWISE = ("conv", "matmul")


def deploy_swin(backbone: Swin, pointwise: str = "conv") -> Swin:
    """A copy of the backbone with the deployment rewrites (same weights, same outputs)."""
    if pointwise not in POINTWISE:
        raise ValueError(f"pointwise must be one of {POINTWISE}, got {pointwise!r}")
    out = copy.deepcopy(backbone).eval()
    for module in list(out.modules()):
        for name, child in module.named_children():
            if isinstance(child, ShiftWindowMSA):
                setattr(module, name, WindowOrderMSA(child))
            elif isinstance(child, FFN) and pointwise == "conv":
                setattr(module, name, ConvFFN(child))
            elif isinstance(child, FFN):
                child.layers[0][1] = ErfGELU()
            elif isinstance(child, PatchMerging):
                setattr(module, name, BlockMerging(child))
    for module in list(out.modules()):
        for name, child in module.named_children():
            if isinstance(child, nn.Linear):
                setattr(module, name, MatMulLinear(child))
    return out


def padded_sum(x: Tensor, mask: Tensor) -> Tensor:
    """Column sums of the real rows of x (N + pad, C), N + pad a multiple of STAT_BLOCK, with
    mask (blocks, 1, STAT_BLOCK) 1 on real rows and 0 on the padding: the two-level sums of
    `projector.batch_mean` (block sums as one batched (1 x block) @ (block x C) product, then
    their sum), the padding multiplied by zero."""
    blocks = mask @ x.reshape(mask.shape[0], STAT_BLOCK, x.shape[1])  # (blocks, 1, C)
    return blocks.sum(0)[0]  # (C,)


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
        pad = (STAT_BLOCK - n % STAT_BLOCK) % STAT_BLOCK
        x = torch.cat([features, features[:1].expand(pad, features.shape[1])])  # (N + pad, F)
        mask = (torch.arange(n + pad) < n).to(x.dtype).reshape(-1, 1, STAT_BLOCK)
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
            for level in levels:
                x = x[level].amax(1)  # (T_l, C)
                pooled.append(x)
            table = torch.cat(pooled + [f.new_zeros(1, f.shape[1])])  # (sum T_l + 1, C)
            grouped = table[rows].flatten(1)  # (M, K * C), group-major, >= 0
            out.append(self.projector.dense_plane(p, grouped, cells))
        return tuple(out)


class DeployEncoder(nn.Module):
    """The backbone graph: Swin-T + FPN per plane, then the head's first Linear on the rows."""

    def __init__(
        self,
        config: PointOccConfig,
        backbone: Swin,
        neck: FPN,
        head: TPVHead,
        pointwise: str = "conv",
    ):
        super().__init__()
        self.config = config
        self.backbone = deploy_swin(backbone, pointwise)
        self.neck = neck
        lin1 = head.decoder[0]
        self.register_buffer("weight", lin1.weight.detach().clone())  # (hidden, F)
        self.register_buffer("bias", lin1.bias.detach().clone())  # (hidden,)

        if config.task == "occ":
            tables = grid_tables(config)
            self.register_buffer("z_matrix", torch.from_numpy(tables.z_matrix))  # (Z, z/2)
            self.register_buffer("up_phi", torch.from_numpy(tables.up_phi))  # (phi, phi/2)
            self.register_buffer("up_rho", torch.from_numpy(tables.up_rho))  # (rho, rho/2)

    def forward(self, hw: Tensor, wd: Tensor, dh: Tensor) -> tuple[Tensor, ...]:
        """Planes (1, C, U, V) -> hidden-wide TPV rows (U/2 * V/2, hidden) per plane, row-major
        cells; the first Linear's bias is added to the HW rows only (it is sampled once).

        Occupancy models add the grid head's per-frame table (phi + rho, Z * hidden): WD and DH
        at the grid's Z heights, upsampled along phi and rho respectively, stacked.
        """
        out = []
        for p, x in zip(PLANES, (hw, wd, dh)):
            tpv = self.neck(self.backbone(x))  # (1, F, U/2, V/2)
            rows = tpv[0].flatten(1).t()  # (U/2 * V/2, F)
            out.append(F.linear(rows, self.weight, self.bias if p == "hw" else None))
        if self.config.task != "occ":
            return tuple(out)
        rho, phi, z = (n // 2 for n in self.config.grid_size)
        hidden = self.weight.shape[0]
        wd_z = self.z_matrix @ out[1].reshape(phi, z, hidden)  # (phi/2, Z, hidden)
        dh_z = (self.z_matrix @ out[2].reshape(z, rho * hidden)).reshape(-1, rho, hidden)
        dh_z = dh_z.transpose(0, 1)  # (rho/2, Z, hidden)
        grid_wd = self.up_phi @ wd_z.reshape(phi, -1)  # (phi, Z * hidden)
        grid_dh = self.up_rho @ dh_z.reshape(rho, -1)  # (rho, Z * hidden)
        return (*out, torch.cat([grid_wd, grid_dh]))


class PointHead(nn.Module):
    """The head graph: logits at arbitrary queries from their sampling tables."""

    def __init__(self, head: TPVHead):
        super().__init__()
        self.decode = FoldedDecoder(head)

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

    The column tables are inputs (`pointocc_runtime.sampling.grid_tables`, computed once per
    model by the runtime); WD and DH come already at the grid's heights (`DeployEncoder`), so a
    column reads 2 + 2 rows of (Z * hidden) from the grid table, and HW once (9 taps).
    """

    def __init__(self, config: PointOccConfig, head: TPVHead):
        super().__init__()
        self.config = config
        self.decode = FoldedDecoder(head)

    def forward(
        self,
        tpv_hw: Tensor,
        grid_table: Tensor,
        hw_index: Tensor,
        hw_weight: Tensor,
        side_index: Tensor,
        side_weight: Tensor,
    ) -> Tensor:
        """HW rows + the per-frame grid table + taps of G columns -> logits (G, Z, classes)."""
        g, hidden = hw_index.shape[0], tpv_hw.shape[1]
        side = tap_sum(grid_table, side_index, side_weight)  # (G, Z * hidden)
        h = side.reshape(g, -1, hidden) + tap_sum(tpv_hw, hw_index, hw_weight).unsqueeze(1)
        return self.decode(h)  # (G, Z, classes)


__all__ = [
    "BlockMerging",
    "ConvFFN",
    "POINTWISE",
    "DeployEncoder",
    "DeployPointMLP",
    "DeployProjector",
    "FoldedDecoder",
    "GridHead",
    "PointHead",
    "softplus",
    "tap_sum",
    "window_order",
]
