"""The projector (docs/model.md, "Projector") against a brute-force dense reference, on tiny
configs only.

The reference takes the point features f = model.point_mlp(features) (the point MLP itself is not
under test), fills a dense [U, V, K, C] buffer with an explicit loop over points using the points'
(rho, phi, z) cells (not the scatter slots), floors every pooled value at 0 as spconv's max-pool
does (an empty slot is 0 too), concatenates the groups group-major and runs the model's plane MLP
on every cell of the dense grid. `Projector.forward` must give the same planes.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from pointocc.model import Projector, group_max
from pointocc_runtime import get_config, prepare_points

#: float64 run: the only differences are matmul summation orders (M rows vs U * V rows).
ATOL_F64 = 1e-12
#: float32 run: plane outputs are below 1 (float32 ulp <= 6e-8); about 2e-8 is seen.
ATOL_F32 = 1e-6
#: Permuting the points reorders BatchNorm's sums over N points; float32 rounding only.
ATOL_PERMUTED_F32 = 1e-5

#: Plane -> (kept axis 0, kept axis 1, pooled axis), axes numbered (rho, phi, z) = (0, 1, 2).
PLANE_AXES = {"hw": (0, 1, 2), "wd": (1, 2, 0), "dh": (2, 0, 1)}

#: Small custom partition: z 6 / 4 groups -> z cells 4, 5 dropped from hw; phi 10 / 4 -> phi
#: cells 8, 9 dropped from dh; rho 12 / 4 divides.
CUSTOM = {"grid_size": (12, 10, 6), "groups": 4, "point_channels": 8}
#: One group (no grouping at all).
CUSTOM_K1 = {"grid_size": (20, 16, 10), "groups": 1, "point_channels": 6}


def make_config(name: str):
    if name == "custom":
        return get_config("nano-occ").replace(name="custom", **CUSTOM)
    if name == "custom-k1":
        return get_config("nano-occ").replace(name="custom-k1", **CUSTOM_K1)
    return get_config(name)


def make_points(config, n_random: int = 240, seed: int = 0) -> np.ndarray:
    """float32 [P, 5]: random points (some out of range), tight clusters inside single cells (many
    points per slot), exact duplicates, points on cell edges and at phi = +-pi."""
    rng = np.random.default_rng(seed)
    (_, p_lo, z_lo), (r_hi, _, z_hi) = config.range_min, config.range_max
    c_rho, c_phi, c_z = config.cell_size
    n_rho, n_phi, n_z = config.grid_size

    rho = rng.uniform(0, 1.3 * r_hi, n_random)
    phi = rng.uniform(-math.pi, math.pi, n_random)
    z = rng.uniform(z_lo - 2, z_hi + 2, n_random)
    polar = [np.stack([rho, phi, z], axis=1)]
    # Clusters: 12 cells, 6 points each, jittered within the middle 60% of the cell.
    cells = rng.integers(0, (n_rho, n_phi, n_z), (12, 3))
    jitter = rng.uniform(0.2, 0.8, (12, 6, 3))
    lo = np.array([0.0, p_lo, z_lo])
    polar.append(((cells[:, None, :] + jitter) * np.array([c_rho, c_phi, c_z]) + lo).reshape(-1, 3))
    polar = np.concatenate(polar)
    xyz = np.stack([polar[:, 0] * np.cos(polar[:, 1]), polar[:, 0] * np.sin(polar[:, 1])], axis=1)
    xyz = np.concatenate([xyz, polar[:, 2:]], axis=1)
    edges = [
        (2 * c_rho, 0.0, z_lo + 2 * c_z),
        (-2 * c_rho, 0.0, z_lo + c_z),  # phi = +pi
        (-2 * c_rho, -0.0, z_lo + c_z),  # phi = -pi
        (-r_hi, 0.0, z_hi),  # rho and z at the maximum, phi = +pi
        (-(n_rho // 2) * c_rho, -0.0, z_lo),
        (0.0, 0.0, 0.0),
        (80.0, -3.0, -9.0),
        (-1.0, 70.0, 9.0),
    ]
    xyz = np.concatenate([xyz, np.array(edges)])
    extra = np.stack([rng.uniform(0, 255, len(xyz)), rng.integers(0, 32, len(xyz))], axis=1)
    pts = np.concatenate([xyz, extra], axis=1).astype(np.float32)
    return np.concatenate([pts, pts[:5], pts[-3:]])  # exact duplicates: ties within a slot


def projector_inputs(prepared) -> list[torch.Tensor]:
    """[features, hw_slot, hw_cells, wd_slot, wd_cells, dh_slot, dh_cells], Projector's order."""
    out = [torch.from_numpy(prepared.features)]
    for plane in PLANE_AXES:
        slots = prepared.slots[plane]
        out += [torch.from_numpy(slots.point_slot), torch.from_numpy(slots.cells)]
    return out


def reference_planes(
    model: Projector, prepared, dtype: torch.dtype, floor: bool = True
) -> list[np.ndarray]:
    """Brute-force planes [1, C, U, V] per plane (hw, wd, dh), as float64 numpy; `floor=False`
    pools the true maxima instead of spconv's max(0, .)."""
    config = model.config
    k, c = config.groups, config.point_channels
    features = torch.from_numpy(prepared.features).to(dtype)
    with torch.no_grad():
        f = model.point_mlp(features).double().numpy()  # (N, C)
    out = []
    for plane, (a, b, pooled) in PLANE_AXES.items():
        u_size, v_size = config.grid_size[a], config.grid_size[b]
        group_size = config.grid_size[pooled] // k
        buf = np.full((u_size, v_size, k, c), -np.inf)
        for n, cell in enumerate(prepared.cell):
            g = cell[pooled] // group_size
            if g >= k:
                continue  # the dropped remainder: in no group
            buf[cell[a], cell[b], g] = np.maximum(buf[cell[a], cell[b], g], f[n])
        empty = np.isneginf(buf)
        if floor:
            buf = np.maximum(buf, 0.0)
        buf[empty] = 0.0
        dense = torch.from_numpy(buf.reshape(u_size * v_size, k * c)).to(dtype)  # g * C + c
        with torch.no_grad():
            y = model.plane_mlp(plane)(dense).double().numpy()  # (U * V, C)
        ref = np.empty((1, c, u_size, v_size))
        for u in range(u_size):
            for v in range(v_size):
                ref[0, :, u, v] = y[u * v_size + v]
        out.append(ref)
    return out


def build(name: str, seed: int = 0):
    config = make_config(name)
    torch.manual_seed(seed)
    model = Projector(config)
    prepared = prepare_points(make_points(config, seed=seed), config)
    return config, model, prepared


def pooled_stats(model: Projector, prepared, plane: str) -> dict[str, int]:
    """How many (slot, channel) pairs of a plane are negative maxima, ties, dropped points, etc."""
    config = model.config
    a, b, pooled = PLANE_AXES[plane]
    k = config.groups
    with torch.no_grad():
        f = model.point_mlp(torch.from_numpy(prepared.features)).numpy()
    group = prepared.cell[:, pooled] // (config.grid_size[pooled] // k)
    keys = {}
    for n, cell in enumerate(prepared.cell):
        if group[n] < k:
            keys.setdefault((cell[a], cell[b], group[n]), []).append(n)
    maxima = np.array([f[idx].max(axis=0) for idx in keys.values()])
    return {
        "slots": len(keys),
        "multi": sum(len(idx) > 1 for idx in keys.values()),
        "negative_max": int((maxima < 0).sum()),
        "dropped": int((group >= k).sum()),
        "empty_slots": config.grid_size[a] * config.grid_size[b] * k - len(keys),
    }


# -------------------------------------------------------------------------------------------
# forward against the reference


@pytest.mark.parametrize("name", ["nano-occ", "nano-seg", "custom", "custom-k1"])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["f64", "f32"])
def test_projector_matches_brute_force(name, dtype):
    """Each plane equals the dense reference on every cell: max(0, max) per (cell, group),
    empty slots 0, group-major concat, plane MLP on all U * V cells; atol
    ATOL_F64 in float64 and ATOL_F32 in float32. Shapes are hw (1, C, rho, phi),
    wd (1, C, phi, z), dh (1, C, z, rho)."""
    config, model, prepared = build(name)
    model = model.to(dtype)
    inputs = projector_inputs(prepared)
    inputs[0] = inputs[0].to(dtype)
    with torch.no_grad():
        planes = model(*inputs)
    refs = reference_planes(model, prepared, dtype)
    n_rho, n_phi, n_z = config.grid_size
    c = config.point_channels
    shapes = [(1, c, n_rho, n_phi), (1, c, n_phi, n_z), (1, c, n_z, n_rho)]
    atol = ATOL_F64 if dtype == torch.float64 else ATOL_F32
    for plane, got, ref, shape in zip(PLANE_AXES, planes, refs, shapes):
        assert tuple(got.shape) == shape, plane
        assert got.dtype == dtype
        np.testing.assert_allclose(got.double().numpy(), ref, rtol=0, atol=atol, err_msg=plane)


@pytest.mark.parametrize("name", ["nano-occ", "nano-seg", "custom", "custom-k1"])
def test_test_points_exercise_every_path(name):
    """The points above really cover the cases: empty slots, slots with several points, negative
    maxima on every plane (so the floor at 0 matters), and dropped points exactly on the planes
    whose pooled size is not a multiple of K."""
    config, model, prepared = build(name)
    k = config.groups
    for plane in PLANE_AXES:
        stats = pooled_stats(model, prepared, plane)
        assert stats["empty_slots"] > 0 and stats["multi"] > 5, (plane, stats)
        assert stats["negative_max"] > 10, (plane, stats)
        pooled = PLANE_AXES[plane][2]
        assert (stats["dropped"] > 0) == bool(config.grid_size[pooled] % k), (plane, stats)
    # Out-of-range points and phi = +-pi are among them.
    polar_rho, polar_z = prepared.features[:, 3], prepared.features[:, 5]
    assert (polar_rho > 50).any() and (polar_z < -5).any() and (polar_z > 3).any()
    phi = prepared.features[:, 4]
    assert (phi == np.float32(math.pi)).any() and (phi == np.float32(-math.pi)).any()
    assert (prepared.cell[phi == np.float32(math.pi), 1] == config.grid_size[1] - 1).all()
    assert (prepared.cell[phi == np.float32(-math.pi), 1] == 0).all()


def test_the_floor_changes_every_plane():
    """Without spconv's floor every plane differs (negative maxima exist on each), and the
    reference without floor is far from the model: the floor is not a no-op anywhere."""
    config, model, prepared = build("nano-occ")
    with torch.no_grad():
        planes = model(*projector_inputs(prepared))
    unfloored = reference_planes(model, prepared, torch.float32, floor=False)
    for plane, got, ref in zip(PLANE_AXES, planes, unfloored):
        assert np.abs(got.double().numpy() - ref).max() > 1e-3, plane


def test_group_max_literal():
    """A literal scatter-max with spconv's floor: two points share slot 0, one sits in slot 3,
    one in the sink (4); slots 1 and 2 are empty (0). Negative maxima become 0."""
    f = torch.tensor([[-1.0, 2.0], [-3.0, 5.0], [4.0, -2.0], [9.0, 9.0]])
    slot = torch.tensor([0, 0, 3, 4])
    pooled = group_max(f, slot, num_cells=2, groups=2)
    torch.testing.assert_close(pooled, torch.tensor([[0.0, 5.0, 0.0, 0.0], [0.0, 0.0, 4.0, 0.0]]))


# -------------------------------------------------------------------------------------------
# permutation invariance


@pytest.mark.parametrize("name", ["nano-occ", "nano-seg"])
def test_permuting_points_changes_nothing(name):
    """Permuting the input rows permutes features, cells, queries and point_slot rows exactly
    (slots depend only on the set of occupied cells); cells are identical; the planes agree
    within ATOL_PERMUTED_F32 (float32, BatchNorm sums in another order) and 1e-10 in float64."""
    config, model, prepared = build(name)
    points = make_points(config)
    perm = np.random.default_rng(7).permutation(points.shape[0])
    permuted = prepare_points(points[perm], config)
    np.testing.assert_array_equal(permuted.features, prepared.features[perm])
    np.testing.assert_array_equal(permuted.cell, prepared.cell[perm])
    np.testing.assert_array_equal(permuted.queries, prepared.queries[perm])
    for plane in PLANE_AXES:
        a, b = prepared.slots[plane], permuted.slots[plane]
        np.testing.assert_array_equal(b.cells, a.cells, err_msg=plane)
        np.testing.assert_array_equal(b.point_slot, a.point_slot[perm], err_msg=plane)

    for dtype, atol in ((torch.float32, ATOL_PERMUTED_F32), (torch.float64, 1e-10)):
        model = model.to(dtype)
        outs = []
        for p in (prepared, permuted):
            inputs = projector_inputs(p)
            inputs[0] = inputs[0].to(dtype)
            with torch.no_grad():
                outs.append(model(*inputs))
        for plane, x, y in zip(PLANE_AXES, *outs):
            torch.testing.assert_close(x, y, rtol=0, atol=atol, msg=f"{plane} {dtype}")


# -------------------------------------------------------------------------------------------
# gradients


def reference_planes_torch(model: Projector, prepared) -> list[torch.Tensor]:
    """Differentiable brute force: a per-slot torch.amax over a Python list of point rows."""
    config = model.config
    k, c = config.groups, config.point_channels
    f = model.point_mlp(torch.from_numpy(prepared.features).to(torch.float64))  # (N, C)
    out = []
    for plane, (a, b, pooled) in PLANE_AXES.items():
        u_size, v_size = config.grid_size[a], config.grid_size[b]
        group_size = config.grid_size[pooled] // k
        members: dict[int, list[int]] = {}
        for n, cell in enumerate(prepared.cell):
            g = int(cell[pooled]) // group_size
            if g < k:
                slot = (int(cell[a]) * v_size + int(cell[b])) * k + g
                members.setdefault(slot, []).append(n)
        rows = [f[idx].amax(dim=0).clamp(min=0) for idx in members.values()]
        index = torch.tensor(list(members), dtype=torch.int64)
        dense = f.new_zeros(u_size * v_size * k, c).index_put((index,), torch.stack(rows))
        y = model.plane_mlp(plane)(dense.reshape(u_size * v_size, k * c))  # (U * V, C)
        out.append(y.reshape(u_size, v_size, c).permute(2, 0, 1)[None])
    return out


#: Biases whose output feeds a BatchNorm (through at most a Linear): batch normalisation removes
#: any constant shift, so their gradient is exactly 0 in exact arithmetic.
SHIFT_ONLY_BIASES = {"point_mlp.0.bias", "point_mlp.1.bias", "point_mlp.4.bias", "point_mlp.7.bias"}


@pytest.mark.parametrize("name", ["nano-occ", "nano-seg"])
def test_gradients_reach_every_parameter_and_match_reference(name):
    """loss = sum of planes times fixed random weights. Every parameter of the point MLP and of
    the three plane MLPs gets a finite gradient equal (float64, rtol 1e-7, atol 1e-9) to the
    gradient of the differentiable brute-force reference; it is non-zero except for the biases in
    SHIFT_ONLY_BIASES, which BatchNorm makes exactly 0 (below 1e-10 here)."""
    config, model, prepared = build(name)
    model = model.double()
    gen = torch.Generator().manual_seed(3)
    weights = None

    def loss_of(planes):
        nonlocal weights
        if weights is None:
            weights = [torch.randn(p.shape, generator=gen, dtype=p.dtype) for p in planes]
        return sum((p * w).sum() for p, w in zip(planes, weights))

    inputs = projector_inputs(prepared)
    inputs[0] = inputs[0].double()
    model.zero_grad()
    loss_of(model(*inputs)).backward()
    grads = {pname: p.grad.clone() for pname, p in model.named_parameters()}
    model.zero_grad()
    loss_of(reference_planes_torch(model, prepared)).backward()

    assert {n.split(".")[0] for n in grads} == {"point_mlp", "mlp_xy", "mlp_yz", "mlp_zx"}
    assert len(grads) == 8 * 2 + 3 * 4  # point MLP: 4 BN + 4 Linear; 2 Linear per plane MLP
    for pname, p in model.named_parameters():
        g = grads[pname]
        assert torch.isfinite(g).all(), pname
        if pname in SHIFT_ONLY_BIASES:
            assert g.abs().max() < 1e-10, pname
        else:
            assert g.abs().max() > 1e-3, pname
        torch.testing.assert_close(g, p.grad, rtol=1e-7, atol=1e-9, msg=pname)


def test_batch_stat_norm_equals_batch_norm_with_batch_statistics():
    """Same semantics as BatchNorm1d(track_running_stats=False): biased variance, eps 1e-5."""
    from pointocc.model.projector import BatchStatNorm

    gen = torch.Generator().manual_seed(0)
    for n in (2, 3, 511, 512, 513, 2000):
        x = torch.randn(n, 7, generator=gen, dtype=torch.float64) * 3 + 1
        norm = BatchStatNorm(7).double()
        with torch.no_grad():
            norm.weight.uniform_(0.5, 1.5, generator=gen)
            norm.bias.normal_(generator=gen)
            ref = F.batch_norm(x, None, None, norm.weight, norm.bias, training=True, eps=1e-5)
            torch.testing.assert_close(norm(x), ref, atol=1e-10, rtol=0)


def test_batch_stat_norm_is_accurate_on_a_large_sweep_in_float32():
    """On 300k rows with values up to 255 (raw intensities), the two-level sums stay within
    1e-6 of float64, where one running float32 sum drifts by about 1e-4."""
    from pointocc.model.projector import BatchStatNorm

    rng = np.random.default_rng(0)
    x = np.stack(
        [rng.uniform(0, 255, 300_000), rng.normal(20, 15, 300_000), rng.normal(0, 0.04, 300_000)],
        axis=1,
    ).astype(np.float32)
    x64 = x.astype(np.float64)
    truth = (x64 - x64.mean(0)) / np.sqrt(x64.var(0) + 1e-5)
    with torch.no_grad():
        got = BatchStatNorm(3)(torch.from_numpy(x)).numpy()
    assert np.abs(got - truth).max() / np.abs(truth).max() < 1e-6
