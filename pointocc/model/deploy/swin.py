"""The backbone's Swin-T in its deployed form: exact rewrites of `pointocc.model.swin` modules.

`deploy_swin` returns a copy of a trained `Swin` (the trained modules are untouched) in which
(docs/graphs.md, "Backbone"):
- `swin.ShiftWindowMSA` -> `WindowOrderMSA`: q, k and v enter their (shifted, padded) windows by
  one precomputed gather each from the qkv output, and the attention output returns by one
  more, instead of pad, roll, partition, split, per-head transposes, reverse, roll and crop;
  the 1/sqrt(d) scale is folded into the q rows of the qkv Linear and the relative position
  bias is a constant.
- `swin.FFN` -> `ConvFFN` (1x1 convolutions on the tokens' channels-last map) or, for the int8
  variant, the same FFN with `ErfGELU` (`POINTWISE`). `ErfGELU` is exact GELU written
  x * (1 + erf(x / sqrt 2)) * 0.5, the operator order onnxruntime fuses into one Gelu kernel.
- `swin.PatchMerging` -> `BlockMerging`: 2x2 neighbourhoods concatenated in (kh, kw, c) order,
  the LayerNorm's parameters and the reduction's columns permuted to match.
- every remaining nn.Linear -> `MatMulLinear` (weight stored transposed, MatMul on an
  initializer).

Proved by tests/test_deploy.py: `test_deployed_swin_equals_the_faithful_one` (both pointwise
forms), `test_window_order_tables_are_swins_partition`, `test_block_merging_equals_patch_merging`
and `test_erf_gelu_and_softplus_match_torch`.
"""

from __future__ import annotations

import copy
import math
from functools import lru_cache

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..swin import FFN, PatchMerging, ShiftWindowMSA, Swin, shift_mask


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


__all__ = [
    "POINTWISE",
    "BlockMerging",
    "ConvFFN",
    "ErfGELU",
    "MatMulLinear",
    "WindowOrderMSA",
    "conv1x1",
    "deploy_swin",
    "window_order",
]
