"""The partition and the pooling against the original's own code path, spconv's SparseMaxPool3d.

Run where spconv is installed (`.ci/run` gives its CPU wheel an environment of its own, with
numpy < 2, torch and this package):

    python tests/spconv_crosscheck.py [MODEL_DIR ...]

The original (`CylinderEncoder_*` and `*_DatasetWrapper_Point_NuScenes` of the authors' code) is
rebuilt here step by step: cylindrical coordinates with numpy on the float32 cloud, cell indices
by clip and floor, a voxel max over the unique (rho, phi, z) cells, a `SparseConvTensor` of the
voxels, one `SparseMaxPool3d` per plane with kernel = stride = size // K along the pooled axis,
`.dense()`, the original's permutes and flatten (group-major channels), then the plane MLPs. On
generated clouds (negative features, empty slots, border cells, out-of-range points, dense
clusters, the segmentation DH remainder) and on the real scans of ../shared/data (skipped when
absent), for the paper's and the nano configs, it checks:

- cell indices, point features and point queries: exactly equal to `prepare_points`;
- the occupancy queries: exactly equal to `occupancy_queries`;
- the occupied (cell, group) slots of every plane: exactly spconv's output indices;
- pooled values: the faithful `group_max` equals spconv's dense output bitwise;
- the planes of the faithful `Projector`, of its deployed rewrite `DeployProjector` and, for
  each MODEL_DIR given, of the exported projector.onnx in onnxruntime: within PLANE_MAX_REL of
  the original's planes computed from the same weights.

Every plane of every cloud must hold negative true maxima (so a plane pooled without the floor
would fail the pooled-value check); their share is printed.
"""

from __future__ import annotations

import sys
import time
import warnings
from pathlib import Path

import numpy as np
import torch
from spconv.pytorch import SparseConvTensor, SparseMaxPool3d

from pointocc.model import PointOcc, Projector, group_max
from pointocc.model.deploy import DeployProjector
from pointocc.model.pointocc import projector_inputs
from pointocc_runtime import Pipeline, get_config, prepare_points, read_model_dir, read_points
from pointocc_runtime.config import PLANE_AXES, PLANES, PointOccConfig
from pointocc_runtime.pipeline import projector_feed
from pointocc_runtime.preprocess import occupancy_queries

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
#: The planes' largest difference relative to the largest reference value. The pooled values are
#: identical; what differs is float32 rounding: the plane MLP over M occupied rows instead of all
#: U * V cells (faithful), and the batch statistics summed in another order (deployed, ONNX),
#: about 1e-6 at most on a 271k-point sweep.
PLANE_MAX_REL = 1e-5


# -- the original, rebuilt --------------------------------------------------------------------


def original_partition(points: np.ndarray, config: PointOccConfig):
    """The segmentation wrapper's grid_ind (int32 [N, 3]), return_feat (float32 [N, 10], after
    the collate's cast) and grid_ind_vox_float (float32 [N, 3]), from float32 points [N, 5]."""
    xyz, feat = points[:, :3], points[:, 3:]
    rho = np.sqrt(xyz[:, 0] ** 2 + xyz[:, 1] ** 2)
    phi = np.arctan2(xyz[:, 1], xyz[:, 0])
    xyz_pol = np.stack((rho, phi, xyz[:, 2]), axis=1)
    max_bound, min_bound = np.asarray(config.range_max), np.asarray(config.range_min)
    intervals = (max_bound - min_bound) / np.asarray(config.grid_size).astype(np.int32)
    xyz_pol_grid = np.clip(xyz_pol, min_bound, max_bound - 1e-3)
    grid_ind = np.floor((xyz_pol_grid - min_bound) / intervals).astype(np.int32)
    queries = ((xyz_pol_grid - min_bound) / intervals).astype(np.float32)
    voxel_centers = (grid_ind.astype(np.float32) + 0.5) * intervals + min_bound
    return_feat = np.concatenate((xyz_pol - voxel_centers, xyz_pol, xyz[:, :2], feat), axis=1)
    return grid_ind, return_feat.astype(np.float32), queries


def original_occupancy_queries(config: PointOccConfig) -> np.ndarray:
    """The occupancy wrapper's voxel_position_grid_coarse, float32 [Q, 3] after the collate."""
    pc_range = np.asarray(config.occ_range).astype(np.float32)
    coarse = (np.asarray(config.occ_size) / config.occ_coarse_ratio).astype(np.int32)
    voxel_size_coarse = (pc_range[3:] - pc_range[:3]) / coarse
    dim_array = np.ones(len(coarse) + 1, np.int32)
    dim_array[0] = -1
    position = (
        (
            (np.indices(coarse) + 0.5) * voxel_size_coarse.reshape(dim_array)
            + pc_range[:3].reshape(dim_array)
        )
        .reshape(3, -1)
        .transpose(1, 0)
    )
    rho = np.sqrt(position[:, 0] ** 2 + position[:, 1] ** 2)
    phi = np.arctan2(position[:, 1], position[:, 0])
    polar = np.stack((rho, phi, position[:, 2]), axis=1)
    max_bound, min_bound = np.asarray(config.range_max), np.asarray(config.range_min)
    intervals_vox = (max_bound - min_bound) / np.asarray(config.grid_size).astype(np.int32)
    queries = (np.clip(polar, min_bound, max_bound - 1e-3) - min_bound) / intervals_vox
    return queries.astype(np.float32)


class OriginalPooling(torch.nn.Module):
    """The original's voxel max and SparseMaxPool3d per plane, up to the flattened groups."""

    def __init__(self, config: PointOccConfig):
        super().__init__()
        self.grid_size = list(config.grid_size)
        split = [config.groups] * 3
        g = self.grid_size
        self.pool_xy = SparseMaxPool3d(
            kernel_size=[1, 1, int(g[2] / split[2])], stride=[1, 1, int(g[2] / split[2])], padding=0
        )
        self.pool_yz = SparseMaxPool3d(
            kernel_size=[int(g[0] / split[0]), 1, 1], stride=[int(g[0] / split[0]), 1, 1], padding=0
        )
        self.pool_zx = SparseMaxPool3d(
            kernel_size=[1, int(g[1] / split[1]), 1], stride=[1, int(g[1] / split[1]), 1], padding=0
        )

    def forward(self, f: torch.Tensor, grid_ind: torch.Tensor):
        """Point features (N, C), cells (N, 3) -> per plane (dense (1, U, V, K * C), the pooled
        sparse tensor's indices (M', 4) = [batch, i_rho, i_phi, i_z] in the pooled grid)."""
        coors = torch.nn.functional.pad(grid_ind, (1, 0), "constant", value=0)
        unq, unq_inv = torch.unique(coors, return_inverse=True, dim=0)
        index = unq_inv.unsqueeze(1).expand_as(f)
        # torch_scatter.scatter_max over unique voxels: every voxel has at least one point
        voxel = f.new_zeros(len(unq), f.shape[1]).scatter_reduce(
            0, index, f, reduce="amax", include_self=False
        )
        ret = SparseConvTensor(voxel, unq.int(), np.array(self.grid_size), 1)
        xy, yz, zx = self.pool_xy(ret), self.pool_yz(ret), self.pool_zx(ret)
        return {
            "hw": (xy.dense().permute(0, 2, 3, 4, 1).flatten(start_dim=3), xy.indices),
            "wd": (yz.dense().permute(0, 3, 4, 2, 1).flatten(start_dim=3), yz.indices),
            "dh": (zx.dense().permute(0, 4, 2, 3, 1).flatten(start_dim=3), zx.indices),
        }


def original_planes(projector: Projector, pooled) -> list[torch.Tensor]:
    """The original's plane MLPs on the dense pooled grids -> planes (1, C, U, V)."""
    mlps = {"hw": projector.mlp_xy, "wd": projector.mlp_yz, "dh": projector.mlp_zx}
    return [mlps[p](pooled[p][0]).permute(0, 3, 1, 2) for p in PLANES]


# -- clouds -----------------------------------------------------------------------------------


def generated_cloud(config: PointOccConfig, seed: int) -> np.ndarray:
    """float32 [N, 5]: uniform points beyond the range on every side, dense clusters inside
    single cells, points on cell edges, at phi = +-pi and in the dropped group remainder."""
    rng = np.random.default_rng(seed)
    (_, phi_lo, z_lo), (rho_hi, _, z_hi) = config.range_min, config.range_max
    cell = np.asarray(config.cell_size)
    n_rho, n_phi, n_z = config.grid_size
    polar = [
        np.stack(
            [
                rng.uniform(0, 1.2 * rho_hi, 3000),
                rng.uniform(-np.pi, np.pi, 3000),
                rng.uniform(z_lo - 1, z_hi + 1, 3000),
            ],
            axis=1,
        )
    ]
    centres = rng.integers(0, (n_rho, n_phi, n_z), (40, 3))
    jitter = rng.uniform(0.1, 0.9, (40, 30, 3))
    lo = np.array([0.0, phi_lo, z_lo])
    polar.append(((centres[:, None] + jitter) * cell + lo).reshape(-1, 3))
    edges = rng.integers(0, (n_rho, n_phi, n_z), (200, 3)) * cell + lo  # exactly on cell edges
    polar.append(edges)
    k = config.groups
    remainder = n_phi - k * (n_phi // k)
    if remainder:  # phi cells that fall into no DH group
        idx = rng.integers(0, (n_rho, remainder, n_z), (300, 3)) + [0, k * (n_phi // k), 0]
        polar.append((idx + rng.uniform(0.1, 0.9, (300, 3))) * cell + lo)
    polar = np.concatenate(polar)
    xyz = np.stack(
        [polar[:, 0] * np.cos(polar[:, 1]), polar[:, 0] * np.sin(polar[:, 1]), polar[:, 2]], 1
    )
    special = np.array(
        [[-2.0, 0.0, 0.0], [-2.0, -0.0, 0.0], [-rho_hi, 0.0, z_hi], [0.0, 0.0, z_lo], [80, -3, -9]]
    )
    xyz = np.concatenate([xyz, special])
    extra = np.stack([rng.uniform(0, 255, len(xyz)), rng.integers(0, 32, len(xyz))], axis=1)
    return np.concatenate([xyz, extra], axis=1).astype(np.float32)


def real_clouds() -> list[tuple[str, str, np.ndarray]]:
    """(name, task, float32 [N, 5]) of the shared scans; empty when the folder is absent."""
    if not DATA.is_dir():
        print(f"{DATA} is absent: real scans skipped")
        return []
    found = []
    for task, pattern in (
        ("seg", "nuscenes_keyframe/*.pcd.bin"),
        ("seg", "nuscenes_seq/frame00_points.bin"),
        ("seg", "semantickitti/000000.bin"),
        ("occ", "nuscenes_10sweeps/*.pcd.bin"),
    ):
        for path in sorted(DATA.glob(pattern)):
            points = read_points(path)  # .pcd.bin: 5 floats, .bin: 4
            if points.shape[1] == 4:
                points = np.concatenate([points, np.zeros((len(points), 1), np.float32)], 1)
            found.append((path.parent.name, task, points))
    return found


# -- the checks ---------------------------------------------------------------------------------


def max_rel(got: torch.Tensor | np.ndarray, ref: torch.Tensor) -> float:
    got = torch.as_tensor(got, dtype=torch.float64)
    ref = ref.detach().double()
    return float((got - ref).abs().max() / ref.abs().max().clamp(min=1e-30))


def check_cloud(
    model: PointOcc, points: np.ndarray, label: str, pipeline: Pipeline | None = None
) -> None:
    config = model.config
    projector = model.lidar_tokenizer
    prepared = prepare_points(points, config)

    grid_ind, feat, queries = original_partition(points, config)
    assert np.array_equal(prepared.cell, grid_ind), f"{label}: cell indices differ"
    assert np.array_equal(prepared.features, feat), f"{label}: point features differ"
    assert np.array_equal(prepared.queries, queries), f"{label}: point queries differ"

    inputs = projector_inputs(prepared)
    with torch.no_grad():
        f = projector.point_mlp(inputs[0])  # (N, C)
        pooled = OriginalPooling(config)(f, torch.from_numpy(grid_ind))
        reference = original_planes(projector, pooled)
        faithful = projector(*inputs)
        deployed = DeployProjector(projector)(*deploy_inputs(prepared))
    exported = None
    if pipeline is not None:
        exported = pipeline.sessions["projector"].run(projector_feed(prepared))

    k, c = config.groups, config.point_channels
    shares, worst = [], {}
    for i, plane in enumerate(PLANES):
        slots = prepared.slots[plane]
        u, v = config.plane_shape(plane)
        dense, indices = pooled[plane]
        # occupied slots: spconv's output sites, as (flat plane cell, group)
        a, b, pooled_axis = PLANE_AXES[plane]
        site = indices[:, 1:].long().numpy()  # (M', 3) rho, phi, z in the pooled grid
        grouped = slots.point_slot < len(slots.cells) * k
        ours = {
            (int(slots.cells[s // k]), int(s % k)) for s in np.unique(slots.point_slot[grouped])
        }
        theirs = {(int(r[a] * v + r[b]), int(r[pooled_axis])) for r in site}
        assert ours == theirs, f"{label} {plane}: occupied slots differ"
        # pooled values: bitwise
        got = group_max(f, torch.from_numpy(slots.point_slot), len(slots.cells), k)  # (M, K*C)
        full = f.new_zeros(u * v, k * c).index_put((torch.from_numpy(slots.cells),), got)
        assert torch.equal(full.reshape(1, u, v, k * c), dense), f"{label} {plane}: pooled values"
        # the check has power: negative true maxima exist on this plane
        true_max = f.new_full((len(slots.cells) * k + 1, c), -torch.inf).scatter_reduce(
            0, torch.from_numpy(slots.point_slot)[:, None].expand_as(f), f, "amax"
        )[:-1]
        occupied = torch.isfinite(true_max)
        share = float((true_max[occupied] < 0).float().mean())
        assert share > 0, f"{label} {plane}: no negative maxima, the floor is not exercised"
        shares.append(share)
        # planes
        outs = {"faithful": faithful[i], "deployed": deployed[i]}
        if exported is not None:
            outs["onnx"] = exported[i]
        for name, out in outs.items():
            err = max_rel(out, reference[i])
            assert err <= PLANE_MAX_REL, f"{label} {plane} {name}: max_rel {err:.2e}"
            worst[name] = max(worst.get(name, 0.0), err)
    print(
        f"  {label}: N = {len(points):,}; cells, features, queries, slots and pooled values "
        f"exact; negative true maxima (hw, wd, dh) {', '.join(f'{s:.0%}' for s in shares)}; "
        f"planes max_rel {', '.join(f'{k} {v:.1e}' for k, v in worst.items())}"
    )


def deploy_inputs(prepared) -> list[torch.Tensor]:
    feed = projector_feed(prepared)
    return [torch.from_numpy(v) for v in feed.values()]


def check_queries(config: PointOccConfig) -> None:
    assert np.array_equal(occupancy_queries(config), original_occupancy_queries(config)), (
        f"{config.name}: occupancy queries differ"
    )
    print(f"  {config.name}: occupancy queries exact ({np.prod(config.occ_coarse_size):,})")


def fresh(config: PointOccConfig, seed: int = 0) -> PointOcc:
    torch.manual_seed(seed)
    return PointOcc(config).eval()


def main(model_dirs: list[str]) -> int:
    torch.set_grad_enabled(False)
    # spconv 2.3.8 indexes tensors with a list, which torch deprecates: one warning per pool call
    warnings.filterwarnings("ignore", "Using a non-tuple sequence", UserWarning)
    t0 = time.perf_counter()
    checked = 0
    reals = real_clouds()
    for name in ("nano-seg", "nano-occ", "seg", "occ", "occ-t"):
        config = get_config(name)
        print(f"{name}:")
        model = fresh(config)
        for seed in (0, 1):
            check_cloud(model, generated_cloud(config, seed), f"generated {seed}")
            checked += 1
        for cloud, task, points in reals:
            if task == config.task:
                check_cloud(model, points, cloud)
                checked += 1
        if config.task == "occ":
            check_queries(config)
            checked += 1
    for path in model_dirs:
        md = read_model_dir(path)
        from pointocc_export.weights import model_for_dir

        model = model_for_dir(path)
        pipeline = Pipeline(md, threads=2)
        print(f"{path} ({md.config.name}, ONNX projector):")
        for seed in (0, 1):
            check_cloud(model, generated_cloud(md.config, seed), f"generated {seed}", pipeline)
            checked += 1
        for cloud, task, points in reals:
            if task == md.config.task:
                check_cloud(model, points, cloud, pipeline)
                checked += 1
    print(f"spconv cross-check: {checked} checks passed in {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
