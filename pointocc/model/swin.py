"""Swin-T as PointOcc uses it (the mmdet flavour), applied to each cylindrical plane.

Differences from image Swin, all from the original:
- the patch embedding is a 4x4 convolution with stride 1 after 3 zero pixels of padding on the
  right and bottom, so stage 0 runs at the plane's full resolution;
- no window-size shrinking for small inputs: every plane is zero-padded to a multiple of the window,
  odd blocks shift by -window // 2 with the 9-region mask built on the padded size, and padded
  tokens are not masked (mmdet's ShiftWindowMSA);
- patch merging gathers 2x2 neighbourhoods in nn.Unfold order (channel c * 4 + kh * 2 + kw);
- stages 1..3 are output before their downsampling, through norm1..norm3.

State-dict names mirror the original `lidar_backbone` (docs/model.md, "State-dict names").
ImageNet weights in the Microsoft/timm layout load through `load_imagenet_swin` at the bottom of
this file. The backbone graph runs a rewritten copy of this module (`deploy.swin.deploy_swin`).
"""

from __future__ import annotations

from collections.abc import Mapping
from functools import lru_cache

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from pointocc_runtime.config import PointOccConfig

MASK_VALUE = -100.0  # the original's value for attention between different shifted regions


# ----------------------------------------------------------------------------------------------
# helpers


def relative_position_index(window: int) -> Tensor:
    """(window^2, window^2) int64 index into the (2w-1)^2 relative position bias table."""
    coords = np.stack(np.meshgrid(np.arange(window), np.arange(window), indexing="ij"))  # (2, w, w)
    flat = coords.reshape(2, -1)  # (2, w^2)
    rel = flat[:, :, None] - flat[:, None, :] + (window - 1)  # (2, w^2, w^2) in [0, 2w-2]
    return torch.from_numpy((rel[0] * (2 * window - 1) + rel[1]).astype(np.int64))


@lru_cache(maxsize=64)
def shift_mask(height: int, width: int, window: int, shift: int) -> Tensor:
    """Attention mask of the shifted windows on a padded (height, width) map.

    Returns:
        (num_windows, window^2, window^2) float32: 0 within a region, -100 across regions.
    """
    region = np.zeros((height, width), np.float32)
    cuts = (slice(0, -window), slice(-window, -shift), slice(-shift, None))
    label = 0
    for rows in cuts:
        for cols in cuts:
            region[rows, cols] = label
            label += 1
    windows = region.reshape(height // window, window, width // window, window)
    windows = windows.transpose(0, 2, 1, 3).reshape(-1, window * window)  # (nW, w^2)
    different = windows[:, None, :] != windows[:, :, None]  # (nW, w^2, w^2)
    return torch.from_numpy(np.where(different, MASK_VALUE, 0.0).astype(np.float32))


def window_partition(x: Tensor, window: int) -> Tensor:
    """(B, H, W, C) with H, W multiples of window -> (B * nW, window^2, C)."""
    b, h, w, c = x.shape
    x = x.reshape(b, h // window, window, w // window, window, c)
    return x.permute(0, 1, 3, 2, 4, 5).reshape(-1, window * window, c)


def window_reverse(windows: Tensor, b: int, h: int, w: int, window: int) -> Tensor:
    """(B * nW, window^2, C) -> (B, H, W, C)."""
    c = windows.shape[-1]
    x = windows.reshape(b, h // window, w // window, window, window, c)
    return x.permute(0, 1, 3, 2, 4, 5).reshape(b, h, w, c)


def drop_path(x: Tensor, rate: float, training: bool) -> Tensor:
    """Stochastic depth per sample (training only)."""
    if rate == 0.0 or not training:
        return x
    keep = 1.0 - rate
    mask = x.new_empty((x.shape[0],) + (1,) * (x.ndim - 1)).bernoulli_(keep)
    return x * mask / keep


# ----------------------------------------------------------------------------------------------
# blocks


class WindowMSA(nn.Module):
    """Multi-head self-attention inside windows, with the learned relative position bias."""

    def __init__(self, dims: int, heads: int, window: int):
        super().__init__()
        self.heads = heads
        self.window = window
        self.scale = (dims // heads) ** -0.5
        self.relative_position_bias_table = nn.Parameter(torch.zeros((2 * window - 1) ** 2, heads))
        self.register_buffer("relative_position_index", relative_position_index(window))
        self.qkv = nn.Linear(dims, dims * 3)
        self.proj = nn.Linear(dims, dims)
        nn.init.trunc_normal_(self.relative_position_bias_table, std=0.02)

    def forward(self, x: Tensor, mask: Tensor | None) -> Tensor:
        """x (B * nW, N = window^2, C), mask (nW, N, N) or None -> (B * nW, N, C)."""
        bw, n, c = x.shape
        qkv = self.qkv(x).reshape(bw, n, 3, self.heads, c // self.heads).permute(2, 0, 3, 1, 4)
        q, k, v = qkv[0], qkv[1], qkv[2]  # (B*nW, heads, N, head_dim)
        attn = (q * self.scale) @ k.transpose(-2, -1)  # (B*nW, heads, N, N)
        bias = self.relative_position_bias_table[self.relative_position_index.reshape(-1)]
        attn = attn + bias.reshape(n, n, self.heads).permute(2, 0, 1).unsqueeze(0)
        if mask is not None:
            nw = mask.shape[0]
            attn = attn.reshape(bw // nw, nw, self.heads, n, n) + mask.unsqueeze(1).unsqueeze(0)
            attn = attn.reshape(bw, self.heads, n, n)
        attn = attn.softmax(dim=-1)
        out = (attn @ v).transpose(1, 2).reshape(bw, n, c)  # (B*nW, N, C)
        return self.proj(out)


class ShiftWindowMSA(nn.Module):
    """Pad to whole windows, cyclic shift (odd blocks), window attention, un-shift, crop."""

    def __init__(self, dims: int, heads: int, window: int, shift: bool, drop_path_rate: float):
        super().__init__()
        self.window = window
        self.shift = window // 2 if shift else 0
        self.drop_path_rate = drop_path_rate
        self.w_msa = WindowMSA(dims, heads, window)

    def forward(self, x: Tensor, hw: tuple[int, int]) -> Tensor:
        """x (B, H*W, C) -> (B, H*W, C)."""
        b, _, c = x.shape
        h, w = hw
        ws, s = self.window, self.shift
        x = x.reshape(b, h, w, c)
        pad_b, pad_r = (-h) % ws, (-w) % ws
        x = F.pad(x, (0, 0, 0, pad_r, 0, pad_b))  # (B, Hp, Wp, C), zeros right and bottom
        hp, wp = h + pad_b, w + pad_r
        mask = None
        if s:
            x = torch.roll(x, shifts=(-s, -s), dims=(1, 2))
            mask = shift_mask(hp, wp, ws, s).to(x.device, x.dtype)
        out = self.w_msa(window_partition(x, ws), mask)  # (B*nW, ws*ws, C)
        x = window_reverse(out, b, hp, wp, ws)  # (B, Hp, Wp, C)
        if s:
            x = torch.roll(x, shifts=(s, s), dims=(1, 2))
        x = x[:, :h, :w, :].reshape(b, h * w, c)
        return drop_path(x, self.drop_path_rate, self.training)


class FFN(nn.Module):
    """Linear(C, 4C) -> exact GELU -> Linear(4C, C), named like mmcv's FFN (layers.0.0, .1)."""

    def __init__(self, dims: int, hidden: int, drop_path_rate: float):
        super().__init__()
        self.layers = nn.Sequential(
            nn.Sequential(nn.Linear(dims, hidden), nn.GELU(), nn.Dropout(0.0)),
            nn.Linear(hidden, dims),
            nn.Dropout(0.0),
        )
        self.drop_path_rate = drop_path_rate

    def forward(self, x: Tensor) -> Tensor:
        return drop_path(self.layers(x), self.drop_path_rate, self.training)


class SwinBlock(nn.Module):
    """x = x + attn(LN1(x)); x = x + FFN(LN2(x))."""

    def __init__(self, dims: int, heads: int, hidden: int, window: int, shift: bool, dpr: float):
        super().__init__()
        self.norm1 = nn.LayerNorm(dims)
        self.attn = ShiftWindowMSA(dims, heads, window, shift, dpr)
        self.norm2 = nn.LayerNorm(dims)
        self.ffn = FFN(dims, hidden, dpr)

    def forward(self, x: Tensor, hw: tuple[int, int]) -> Tensor:
        x = x + self.attn(self.norm1(x), hw)
        return x + self.ffn(self.norm2(x))


class PatchMerging(nn.Module):
    """Pad to even size, gather 2x2 in Unfold order, LayerNorm(4C), Linear(4C, 2C, no bias)."""

    def __init__(self, dims: int):
        super().__init__()
        self.norm = nn.LayerNorm(4 * dims)
        self.reduction = nn.Linear(4 * dims, 2 * dims, bias=False)

    def forward(self, x: Tensor, hw: tuple[int, int]) -> tuple[Tensor, tuple[int, int]]:
        """x (B, H*W, C) -> (B, ceil(H/2) * ceil(W/2), 2C)."""
        b, _, c = x.shape
        h, w = hw
        x = F.pad(x.reshape(b, h, w, c), (0, 0, 0, w % 2, 0, h % 2))  # (B, Hp, Wp, C)
        h2, w2 = (h + 1) // 2, (w + 1) // 2
        x = x.reshape(b, h2, 2, w2, 2, c).permute(0, 1, 3, 5, 2, 4)  # (B, H/2, W/2, C, kh, kw)
        x = x.reshape(b, h2 * w2, 4 * c)  # channel = c * 4 + kh * 2 + kw
        return self.reduction(self.norm(x)), (h2, w2)


class Stage(nn.Module):
    def __init__(self, dims, depth, heads, window, mlp_ratio, dprs, downsample: bool):
        super().__init__()
        self.blocks = nn.ModuleList(
            SwinBlock(dims, heads, mlp_ratio * dims, window, i % 2 == 1, dprs[i])
            for i in range(depth)
        )
        self.downsample = PatchMerging(dims) if downsample else None

    def forward(self, x: Tensor, hw: tuple[int, int]):
        """Returns (x for the next stage, its hw, this stage's output, its hw)."""
        for block in self.blocks:
            x = block(x, hw)
        if self.downsample is None:
            return x, hw, x, hw
        down, down_hw = self.downsample(x, hw)
        return down, down_hw, x, hw


class PatchEmbed(nn.Module):
    """Pad 3 right/bottom, Conv2d(C_in, D, 4, stride 1), LayerNorm: (B, C, H, W) -> (B, HW, D)."""

    def __init__(self, in_channels: int, dims: int, patch: int):
        super().__init__()
        self.pad = patch - 1
        self.projection = nn.Conv2d(in_channels, dims, kernel_size=patch, stride=1)
        self.norm = nn.LayerNorm(dims)

    def forward(self, x: Tensor) -> tuple[Tensor, tuple[int, int]]:
        x = self.projection(F.pad(x, (0, self.pad, 0, self.pad)))  # (B, D, H, W)
        hw = (x.shape[2], x.shape[3])
        return self.norm(x.flatten(2).transpose(1, 2)), hw


# ----------------------------------------------------------------------------------------------
# the backbone


class Swin(nn.Module):
    """Swin-T backbone for one plane: (B, C, H, W) -> stages 1..3, each (B, D_s, H_s, W_s)."""

    out_indices = (1, 2, 3)

    def __init__(self, config: PointOccConfig):
        super().__init__()
        d = config.embed_dims
        self.patch_embed_lidar = PatchEmbed(config.point_channels, d, config.patch_size)
        total = sum(config.depths)
        dpr = np.linspace(0.0, config.drop_path_rate, total).tolist()
        self.stages = nn.ModuleList()
        for i, depth in enumerate(config.depths):
            start = sum(config.depths[:i])
            self.stages.append(
                Stage(
                    d * 2**i,
                    depth,
                    config.num_heads[i],
                    config.window_size,
                    config.mlp_ratio,
                    dpr[start : start + depth],
                    downsample=i < len(config.depths) - 1,
                )
            )
        for i in self.out_indices:
            self.add_module(f"norm{i}", nn.LayerNorm(d * 2**i))
        self.apply(_init_weights)

    def forward(self, plane: Tensor) -> list[Tensor]:
        x, hw = self.patch_embed_lidar(plane)  # (B, H*W, D)
        outs = []
        for i, stage in enumerate(self.stages):
            x, hw, out, out_hw = stage(x, hw)
            if i in self.out_indices:
                out = getattr(self, f"norm{i}")(out)  # (B, h*w, D_i)
                outs.append(out.reshape(-1, *out_hw, out.shape[-1]).permute(0, 3, 1, 2))
        return outs


def _init_weights(m: nn.Module) -> None:
    if isinstance(m, nn.Linear):
        nn.init.trunc_normal_(m.weight, std=0.02)
        if m.bias is not None:
            nn.init.zeros_(m.bias)
    elif isinstance(m, nn.LayerNorm):
        nn.init.ones_(m.weight)
        nn.init.zeros_(m.bias)


# ----------------------------------------------------------------------------------------------
# ImageNet weights (Microsoft / timm layout)


class WeightsError(ValueError):
    """Weights that do not fit the model; the message names the keys."""


def unfold_order(weight: Tensor, dim: int) -> Tensor:
    """Reorder a 4C axis from concat order [(0,0), (1,0), (0,1), (1,1)] (j * C + c) to Unfold
    order (c * 4 + kh * 2 + kw)."""
    w = weight.movedim(dim, 0)
    four_c = w.shape[0]
    w = w.reshape(4, four_c // 4, *w.shape[1:])[[0, 2, 1, 3]]  # (kh*2+kw, C, ...)
    w = w.transpose(0, 1).reshape(four_c, *w.shape[2:])
    return w.movedim(0, dim)


def convert_imagenet_swin(state: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """Microsoft or timm Swin-T keys -> this backbone's keys (patch embedding and norms dropped).

    Microsoft layout: `layers.{i}.downsample` ends stage i (i = 0..2). timm >= 0.9 layout:
    `layers.{i}.downsample` starts stage i (i = 1..3). Both gather merges in concat order.
    """
    timm_layout = any(k.startswith("layers.3.downsample") for k in state)
    out: dict[str, Tensor] = {}
    for key, value in state.items():
        if not key.startswith("layers.") or key.endswith("attn_mask"):
            continue  # patch_embed (3 input channels), final norm, head: not used
        parts = key.split(".")
        stage = int(parts[1])
        rest = ".".join(parts[2:])
        if rest.startswith("downsample."):
            stage = stage - 1 if timm_layout else stage
            if rest.endswith("reduction.weight"):
                value = unfold_order(value, 1)
            elif rest.startswith("downsample.norm."):
                value = unfold_order(value, 0)
        rest = (
            rest.replace("attn.", "attn.w_msa.")
            .replace("mlp.fc1.", "ffn.layers.0.0.")
            .replace("mlp.fc2.", "ffn.layers.1.")
        )
        out[f"stages.{stage}.{rest}"] = value
    return out


def load_imagenet_swin(backbone: Swin, source: str | Mapping[str, Tensor]) -> list[str]:
    """Initialise a backbone from ImageNet Swin-T weights (a local file or a state dict).

    The patch embedding (it sees C plane channels, not 3 colours) and the output norms norm1..3
    keep their initialisation, as in the original.

    Returns:
        The backbone keys that kept their initialisation.

    Raises:
        WeightsError: a key of the converted weights has no counterpart, a shape differs, or a
            stage key of the backbone is missing from the file.
    """
    if isinstance(source, str):
        source = torch.load(source, map_location="cpu", weights_only=True)
    for wrapper in ("model", "state_dict"):
        if wrapper in source and isinstance(source[wrapper], Mapping):
            source = source[wrapper]
    converted = convert_imagenet_swin(source)
    own = backbone.state_dict()
    unexpected = sorted(k for k in converted if k not in own)
    mismatched = sorted(
        f"{k}: file {tuple(v.shape)} vs model {tuple(own[k].shape)}"
        for k, v in converted.items()
        if k in own and v.shape != own[k].shape
    )
    missing = sorted(
        k
        for k in own
        if k.startswith("stages.")
        and k not in converted
        and not k.endswith("relative_position_index")
    )
    if unexpected or mismatched or missing:
        raise WeightsError(
            "these ImageNet weights do not fit this Swin backbone (expected Swin-T, window 7):"
            + "".join(f"\n  unexpected {k}" for k in unexpected[:10])
            + "".join(f"\n  shape {m}" for m in mismatched[:10])
            + "".join(f"\n  missing {k}" for k in missing[:10])
        )
    converted = {k: v for k, v in converted.items() if not k.endswith("relative_position_index")}
    backbone.load_state_dict(converted, strict=False)
    return sorted(k for k in own if k not in converted)
