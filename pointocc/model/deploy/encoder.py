"""The backbone graph's module: an exact rewrite of `pointocc.model.pointocc.TPVEncoder` followed
by the first Linear of `pointocc.model.head.TPVHead`'s decoder.

The faithful encoder upsamples each TPV plane x2 to the partition and the head samples it at
every query before its first Linear (F -> hidden). Upsampling and border sampling are linear
maps whose weights sum to 1 per query, so that Linear commutes with both (its bias added once,
on the HW rows): `DeployEncoder` runs the deployed Swin (`deploy.swin.deploy_swin`), the
faithful FPN, then the Linear on the neck's rows, and never upsamples (docs/graphs.md,
"Backbone"). For occupancy models it adds the grid head's per-frame table: WD and DH resampled
to the grid's heights and upsampled along phi and rho.

Proved by tests/test_deploy.py `test_deployed_heads_equal_the_faithful_head`, which compares
this module followed by the deployed heads with the faithful encoder and head.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from pointocc_runtime.config import PLANES, PointOccConfig
from pointocc_runtime.sampling import grid_tables

from ..head import TPVHead
from ..neck import FPN
from ..swin import Swin
from .swin import deploy_swin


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


__all__ = ["DeployEncoder"]
