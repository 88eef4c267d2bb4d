"""The TPV head: sample the three planes at each query, sum, and decode to class logits.

Per frame, each TPV plane is upsampled x2 (bilinear, align_corners=False) to the partition
(`upsample_tpv`). Per query chunk, a query at continuous cell coordinates (q_rho, q_phi, q_z)
samples HW at (rho, phi), WD at (phi, z) and DH at (z, rho) with bilinear grid_sample, border
padding, align_corners=False; the three features are summed and decoded (`sample` + `decode`).
Plane pixel [i, j] is sampled exactly at the query (i + 0.5, j + 0.5) of its two axes.

This is the faithful module (trained, and the reference of parity checks). The head and
grid_head graphs are exported from its exact rewrites in `pointocc.model.deploy.head` (taps
instead of upsampling and grid_sample, the last two Linears folded), and its first Linear runs
in the backbone graph (`pointocc.model.deploy.encoder`); see docs/graphs.md, "Heads".

State-dict names follow the original `tpv_aggregator` (decoder.{0,2}, classifier).
"""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor, nn

from pointocc_runtime.config import PLANE_AXES, PLANES, PointOccConfig


def upsample_tpv(
    config: PointOccConfig, hw: Tensor, wd: Tensor, dh: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    """TPV planes after the neck (1, F, ceil(U/2), ceil(V/2)) -> (1, F, U, V), the partition size.

    Bilinear, align_corners=False: once per frame, before any query.
    """
    return tuple(
        F.interpolate(x, size=config.plane_shape(p), mode="bilinear", align_corners=False)
        for p, x in zip(PLANES, (hw, wd, dh))
    )


class TPVHead(nn.Module):
    """Queries -> logits on TPV planes already upsampled to the partition (faithful; deployed
    as `deploy.head.PointHead` and `deploy.head.GridHead`)."""

    def __init__(self, config: PointOccConfig):
        super().__init__()
        self.config = config
        f, hidden = config.neck_channels, config.head_hidden
        self.decoder = nn.Sequential(nn.Linear(f, hidden), nn.Softplus(), nn.Linear(hidden, f))
        self.classifier = nn.Linear(f, config.num_classes)

    def sample(self, planes: tuple[Tensor, Tensor, Tensor], queries: Tensor) -> Tensor:
        """Sum of the three planes' bilinear samples at the queries.

        Args:
            planes: hw, wd, dh at the partition size, each (1, F, U, V).
            queries: (Q, 3) continuous (rho, phi, z) cell coordinates.

        Returns:
            (Q, F) fused features.
        """
        size = queries.new_tensor(self.config.grid_size)  # (3,)
        norm = queries / size * 2 - 1  # (Q, 3) in [-1, 1]
        fused = None
        for p, plane in zip(PLANES, planes):
            a, b, _ = PLANE_AXES[p]
            # grid_sample's grid is (x, y) = (last axis, first axis) of the plane
            grid = norm[:, [b, a]].reshape(1, 1, -1, 2)  # (1, 1, Q, 2)
            s = F.grid_sample(
                plane, grid, mode="bilinear", padding_mode="border", align_corners=False
            )  # (1, F, 1, Q)
            fused = s if fused is None else fused + s
        return fused[0, :, 0].t()  # (Q, F)

    def decode(self, fused: Tensor) -> Tensor:
        """(Q, F) -> (Q, num_classes) logits."""
        return self.classifier(self.decoder(fused))

    def forward(self, hw: Tensor, wd: Tensor, dh: Tensor, queries: Tensor) -> Tensor:
        """Upsampled TPV planes (1, F, U, V) x 3 + queries (Q, 3) -> logits (Q, num_classes)."""
        return self.decode(self.sample((hw, wd, dh), queries))
