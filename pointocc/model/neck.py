"""The FPN neck (mmdet3d's GeneralizedLSSFPN as the original configures it).

level 1: cat(out1, up(out2)) -> 1x1 -> 3x3;  level 0: cat(out0, up(level 1)) -> 1x1 -> 3x3.
Only level 0 is returned: the TPV plane at half the partition (e.g. HW 240 x 180, 192 channels).
Every BatchNorm uses the statistics of the current plane (no running statistics, as the original).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from pointocc_runtime.config import PointOccConfig


class ConvModule(nn.Module):
    """Conv2d (no bias) -> BatchNorm2d (batch statistics) -> ReLU, named conv / bn."""

    def __init__(self, in_channels: int, out_channels: int, kernel: int):
        super().__init__()
        self.conv = nn.Conv2d(in_channels, out_channels, kernel, padding=kernel // 2, bias=False)
        self.bn = nn.BatchNorm2d(out_channels, track_running_stats=False)

    def forward(self, x: Tensor) -> Tensor:
        return F.relu(self.bn(self.conv(x)))


class FPN(nn.Module):
    """Backbone stages 1..3 (D, 2D, 4D channels, sizes s, s/2, s/4) -> one (B, F, s) map."""

    def __init__(self, config: PointOccConfig):
        super().__init__()
        d1, d2, d3 = config.stage_dims[1:]
        f = config.neck_channels
        self.lateral_convs = nn.ModuleList([ConvModule(d1 + f, f, 1), ConvModule(d2 + d3, f, 1)])
        self.fpn_convs = nn.ModuleList([ConvModule(f, f, 3), ConvModule(f, f, 3)])

    def forward(self, feats: list[Tensor]) -> Tensor:
        x = feats[-1]
        for level in (1, 0):  # coarse to fine
            up = F.interpolate(x, size=feats[level].shape[2:], mode="bilinear", align_corners=False)
            x = torch.cat([feats[level], up], dim=1)  # (B, D_l + F_prev, h_l, w_l)
            x = self.fpn_convs[level](self.lateral_convs[level](x))  # (B, F, h_l, w_l)
        return x
