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

Training answers the whole occupancy grid in one call, and there `GridSampling` takes
`sample`'s place: the same bilinear samples of that fixed, separable grid as two sparse products
(exact up to rounding, and several times faster than grid_sample forward and backward on a CPU:
docs/performance.md, "Training runs", `benchmarks/train_step.py`).

State-dict names follow the original `tpv_aggregator` (decoder.{0,2}, classifier).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from pointocc_runtime.config import PLANE_AXES, PLANES, PointOccConfig
from pointocc_runtime.sampling import dense, grid_columns, sample_taps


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


class GridSampling:
    """`TPVHead.sample` at a fixed query grid whose (rho, phi) depend on the column and z on the
    height only (the occupancy grid, `occupancy_queries`), as two sparse products per frame.

    A query (column c, height h) reads HW at (rho_c, phi_c), WD at (phi_c, z_h) and DH at
    (z_h, rho_c). WD and DH are resampled along z to the grid's heights once (a dense (Z, D)
    map), so a column needs 2 of their rows each, and HW 4 taps per column instead of per query:

        side = S_side @ [WD_z; DH_z]    (C, P + R) @ (P + R, Z * F)
        hw   = S_hw @ HW                (C, R * P) @ (R * P, F)
        fused[c * Z + h] = side[c, h] + hw[c]

    The taps are computed in float64 from the queries (grid_sample forms its pixel coordinate
    in float32, about one ulp of the plane's size off), so the two differ by rounding only.
    The products run on any device (float32 sparse products; CPU-measured, see
    docs/performance.md); their sparse matrices are built once per device and dtype and are not
    module state (DDP broadcasts none of it).
    """

    def __init__(self, config: PointOccConfig, queries: np.ndarray):
        """queries: float32 (C * Z, 3) (rho, phi, z) cell coordinates, C order (column slowest);
        refused unless separable (`grid_columns`)."""
        columns, heights = grid_columns(queries, config.occ_coarse_size[2])  # (C, 2), (Z,)
        rho_n, phi_n, z_n = config.grid_size
        self.columns, self.heights = len(columns), len(heights)
        rho, rho_w = sample_taps(columns[:, 0], rho_n, np.float64)  # (C, 2) each
        phi, phi_w = sample_taps(columns[:, 1], phi_n, np.float64)
        self.z_map = dense(*sample_taps(heights, z_n, np.float64), z_n, np.float64)  # (Z, D)
        # side rows: WD's phi rows, then DH's rho rows; HW rows: rho * P + phi
        side = np.concatenate([phi, phi_n + rho], 1), np.concatenate([phi_w, rho_w], 1)
        hw = rho[:, :, None] * phi_n + phi[:, None, :], rho_w[:, :, None] * phi_w[:, None, :]
        self._side = (*side, phi_n + rho_n)  # (C, 4) taps each
        self._hw = (hw[0].reshape(-1, 4), hw[1].reshape(-1, 4), rho_n * phi_n)
        self._cache: dict = {}

    def _matrices(self, device: torch.device, dtype: torch.dtype) -> tuple[Tensor, Tensor, Tensor]:
        """(S_side, S_hw, z_map) on the device, in the dtype (built once for each)."""
        key = (device, dtype)
        if key not in self._cache:
            self._cache[key] = tuple(
                t.to(device=device, dtype=dtype)
                for t in (_sparse(*self._side), _sparse(*self._hw), torch.from_numpy(self.z_map))
            )
        return self._cache[key]

    def __call__(self, planes: tuple[Tensor, Tensor, Tensor]) -> Tensor:
        """Planes hw (1, F, R, P), wd (1, F, P, D), dh (1, F, D, R) -> fused features (C * Z, F),
        the rows in the queries' order. In float32 (float64 for float64 planes) with autocast
        off, as autocast runs grid_sample."""
        dtype = torch.float64 if planes[0].dtype == torch.float64 else torch.float32
        hw, wd, dh = (x.to(dtype) for x in planes)
        f = hw.shape[1]
        s_side, s_hw, z_map = self._matrices(hw.device, dtype)
        with torch.autocast(hw.device.type, enabled=False):
            wd_z = torch.einsum("fpd,zd->pzf", wd[0], z_map).reshape(-1, self.heights * f)
            dh_z = torch.einsum("fdr,zd->rzf", dh[0], z_map).reshape(-1, self.heights * f)
            side = torch.sparse.mm(s_side, torch.cat([wd_z, dh_z]))  # (C, Z * F)
            per_column = torch.sparse.mm(s_hw, hw[0].permute(1, 2, 0).reshape(-1, f))  # (C, F)
            fused = side.view(self.columns, self.heights, f) + per_column[:, None]
        return fused.reshape(-1, f)


def _sparse(index: np.ndarray, weight: np.ndarray, width: int) -> Tensor:
    """Taps (C, T) as a coalesced COO matrix (C, width) (repeated entries, the taps clamped at
    a border, summed)."""
    rows = np.repeat(np.arange(len(index)), index.shape[1])
    at = torch.from_numpy(np.stack([rows, index.ravel()]))
    shape = (len(index), width)
    matrix = torch.sparse_coo_tensor(
        at, torch.from_numpy(weight.ravel()), shape, check_invariants=True
    )
    return matrix.coalesce()
