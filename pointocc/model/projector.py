"""The LiDAR projector: points -> three cylindrical planes by spatial group pooling.

State-dict names follow the original `lidar_tokenizer` (mlp_xy / mlp_yz / mlp_zx are the HW / WD /
DH plane MLPs), so the original checkpoints load unchanged.

Pooling is a scatter-max from points straight into (occupied plane cell, group) slots whose indices
come from `pointocc_runtime.preprocess` (see its docstring for the layout); no 3-D voxel grid and
no dense (cell x group x C) buffer exist. Because max is associative this equals the original's
voxel max followed by its sparse max-pool, including that pool's floor: spconv's
`SparseMaxPool3d` starts every output from 0, so a slot holds max(0, max_i f_i) on every plane
(`config.POOLING`). The plane MLP runs on occupied cells only; every empty cell's input is all
zeros, so its output is the one vector mlp(0), broadcast.

This is the faithful module (trained, and the reference of parity checks). The projector graph
is exported from its exact rewrite `deploy.projector.DeployProjector` (pooling by a tree of
gathers, the same batch statistics without slicing; docs/graphs.md, "Projector"), built from a
copy of these weights.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from pointocc_runtime.config import PLANES, PointOccConfig

#: Plane name -> the original's attribute name of its MLP.
PLANE_MLP_NAMES = {"hw": "mlp_xy", "wd": "mlp_yz", "dh": "mlp_zx"}


#: Rows per block of the two-level sums behind the batch statistics (see BatchStatNorm).
STAT_BLOCK = 512


def batch_mean(x: Tensor, block: int = STAT_BLOCK) -> Tensor:
    """Mean over the rows of x (N, C) by two-level summation: sums of `block` rows, then the sum
    of those (plus the remainder rows). Float32 error grows with about sqrt(block) + sqrt(N /
    block) instead of sqrt(N) for one running sum, in PyTorch and in onnxruntime alike."""
    n = x.shape[0]
    full = (n // block) * block
    blocks = x[:full].reshape(-1, block, x.shape[1]).sum(1).sum(0)  # (C,)
    return (blocks + x[full:].sum(0)) / n


class BatchStatNorm(nn.Module):
    """BatchNorm over the points of one sweep with the sweep's own statistics (biased variance),
    at inference too: the original's BatchNorm1d(track_running_stats=False), same `weight` and
    `bias` parameters.

    Written out because the statistics must be accurate over 300k points in float32:
    torch's CPU batch-norm kernel and onnxruntime's single ReduceMean both accumulate one running
    sum, which on real 10-sweep clouds (intensities up to 255) is off by ~1e-4 relative; the
    two-level sums of `batch_mean` are within ~3e-7 of a float64 computation on both sides.
    """

    def __init__(self, num_features: int, eps: float = 1e-5):
        super().__init__()
        self.num_features = num_features
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(num_features))
        self.bias = nn.Parameter(torch.zeros(num_features))

    def forward(self, x: Tensor) -> Tensor:
        """x (N, C), N >= 2 -> (N, C)."""
        mean = batch_mean(x)  # (C,)
        centred = x - mean
        var = batch_mean(centred * centred)  # (C,)
        return centred * torch.rsqrt(var + self.eps) * self.weight + self.bias


def point_mlp(in_channels: int, out_channels: int) -> nn.Sequential:
    """BN, Linear 64, BN, ReLU, Linear 128, BN, ReLU, Linear 256, BN, ReLU, Linear C.

    Every BatchNorm normalises with the statistics of the current sweep, at inference too (the
    original keeps no running statistics). No activation at the end: features may be negative.
    """
    bn = BatchStatNorm
    return nn.Sequential(
        bn(in_channels),                                    # 0
        nn.Linear(in_channels, 64), bn(64), nn.ReLU(),      # 1, 2, 3
        nn.Linear(64, 128), bn(128), nn.ReLU(),             # 4, 5, 6
        nn.Linear(128, 256), bn(256), nn.ReLU(),            # 7, 8, 9
        nn.Linear(256, out_channels),                       # 10
    )  # fmt: skip


def group_max(features: Tensor, point_slot: Tensor, num_cells: int, groups: int) -> Tensor:
    """Scatter-max point features into (occupied cell, group) slots, floored at 0 as spconv's
    max-pool is: a slot holds max(0, max_i f_i), a slot without points 0.

    Args:
        features: (N, C) point features.
        point_slot: (N,) int64 slot per point in [0, num_cells * groups]; the last value is the
            sink for points that fall into no group.
        num_cells: M, the number of occupied plane cells.
        groups: K.

    Returns:
        (M, K * C), group-major channels (index g * C + c).
    """
    n, c = features.shape
    floor = features.new_zeros(num_cells * groups + 1, c)  # (M*K + 1, C), last row = sink
    index = point_slot.unsqueeze(1).expand(n, c)  # (N, C)
    pooled = floor.scatter_reduce(0, index, features, reduce="amax", include_self=True)
    return pooled[: num_cells * groups].reshape(num_cells, groups * c)  # (M, K*C)


class Projector(nn.Module):
    """Point MLP + spatial group pooling + per-plane MLPs (faithful; deployed as
    `deploy.projector.DeployProjector`)."""

    def __init__(self, config: PointOccConfig):
        super().__init__()
        self.config = config
        c, k = config.point_channels, config.groups
        self.point_mlp = point_mlp(10, c)
        for plane in PLANES:
            mlp = nn.Sequential(nn.Linear(k * c, c), nn.ReLU(), nn.Linear(c, c))
            self.add_module(PLANE_MLP_NAMES[plane], mlp)

    def plane_mlp(self, plane: str) -> nn.Sequential:
        return getattr(self, PLANE_MLP_NAMES[plane])

    def forward(
        self,
        features: Tensor,
        hw_slot: Tensor,
        hw_cells: Tensor,
        wd_slot: Tensor,
        wd_cells: Tensor,
        dh_slot: Tensor,
        dh_cells: Tensor,
    ) -> tuple[Tensor, Tensor, Tensor]:
        """One sweep's points -> the three planes.

        Args:
            features: (N, 10) float32 point features (`prepare_points`), N >= 2, the real count.
            {hw,wd,dh}_slot: (N,) int64 pooling slots of each plane.
            {hw,wd,dh}_cells: (M_p,) int64 occupied flat cells of each plane, ascending.

        Returns:
            hw (1, C, rho, phi), wd (1, C, phi, z), dh (1, C, z, rho).
        """
        f = self.point_mlp(features)  # (N, C)
        slots = {"hw": (hw_slot, hw_cells), "wd": (wd_slot, wd_cells), "dh": (dh_slot, dh_cells)}
        return tuple(self._plane(f, plane, *slots[plane]) for plane in PLANES)

    def _plane(self, f: Tensor, plane: str, point_slot: Tensor, cells: Tensor) -> Tensor:
        grouped = group_max(f, point_slot, cells.shape[0], self.config.groups)  # (M, K*C)
        return self.dense_plane(plane, grouped, cells)

    def dense_plane(self, plane: str, grouped: Tensor, cells: Tensor) -> Tensor:
        """Pooled slots (M, K*C) of the occupied cells (M,) -> the plane (1, C, U, V)."""
        u, v = self.config.plane_shape(plane)
        mlp = self.plane_mlp(plane)
        occupied = mlp(grouped)  # (M, C)
        empty = mlp(grouped.new_zeros(1, grouped.shape[1]))  # (1, C): every empty cell's output
        c = occupied.shape[1]
        plane_cells = empty.expand(u * v, c).index_put((cells,), occupied)  # (U*V, C)
        return plane_cells.t().reshape(1, c, u, v)  # (1, C, U, V)


__all__ = [
    "PLANE_MLP_NAMES",
    "BatchStatNorm",
    "Projector",
    "batch_mean",
    "group_max",
    "point_mlp",
]
