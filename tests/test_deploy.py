"""The deployed modules are exact rewrites of the faithful model: sampling tables, tree pooling,
Swin rewrites, the folded head and the grid head, each against the faithful computation."""

import copy

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from pooling_reference import pool_reference, pool_with_tree

from pointocc.model import PointOcc, projector_inputs
from pointocc.model.deploy import (
    POINTWISE,
    BlockMerging,
    DeployPointMLP,
    ErfGELU,
    deploy_swin,
    hw_matrix,
    run_grid_head,
    softplus,
    tap_sum,
)
from pointocc.model.deploy.projector import pool_level
from pointocc.model.projector import STAT_BLOCK, BatchStatNorm, point_mlp
from pointocc.model.swin import PatchMerging
from pointocc_runtime.config import PLANES, get_config
from pointocc_runtime.pipeline import projector_feed
from pointocc_runtime.pooling import ARITY, POOL_DEPTH, pool_tree
from pointocc_runtime.preprocess import occupancy_queries, prepare_points
from pointocc_runtime.sampling import (
    ROW_ALIGN,
    axis_taps,
    grid_chunks,
    grid_tables,
    point_tables,
    row_bounds,
)
from pointocc_runtime.synthetic import toy_sweep

#: float32 rewrites reorder sums and products; logits agree to a few ulps of their scale.
REL = 1e-5


def rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).abs().max() / b.abs().max())


def faithful_1d(signal: np.ndarray, q: np.ndarray) -> np.ndarray:
    """x2 bilinear upsampling then border grid_sample of a 1-D signal [m] at queries q, in torch
    float64 (the faithful head's two steps)."""
    x = torch.from_numpy(signal).double().reshape(1, 1, 1, -1)
    n = 2 * len(signal)
    up = F.interpolate(x, size=(1, n), mode="bilinear", align_corners=False)
    g = torch.from_numpy(q / n * 2 - 1).double()
    grid = torch.stack([g, torch.zeros_like(g)], -1).reshape(1, 1, -1, 2)
    out = F.grid_sample(up, grid, mode="bilinear", padding_mode="border", align_corners=False)
    return out.reshape(-1).numpy()


@pytest.mark.parametrize("m", [1, 2, 3, 4, 7, 16])
def test_axis_taps_compose_upsampling_and_border_sampling(m):
    rng = np.random.default_rng(m)
    n = 2 * m
    q = np.concatenate([rng.uniform(-3, n + 3, 500), np.arange(0, n + 1, 0.25), [0.5, n - 0.5]])
    index, weight = axis_taps(q, n)
    assert index.shape == weight.shape == (len(q), min(3, m))
    assert index.min() >= 0 and index.max() < m
    assert np.all(np.diff(index, axis=1) == 1)  # consecutive taps
    np.testing.assert_allclose(weight.sum(1), 1.0, atol=1e-6)
    for _ in range(3):
        signal = rng.standard_normal(m)
        ours = (signal[index] * weight.astype(np.float64)).sum(1)
        np.testing.assert_allclose(ours, faithful_1d(signal, q), atol=1e-6)


def test_grid_tables_are_separable_and_match_the_query_grid():
    config = get_config("nano-occ")
    tables = grid_tables(config)
    nx, ny, nz = config.occ_coarse_size
    assert tables.num_columns == nx * ny and tables.z_matrix.shape == (nz, config.grid_size[2] // 2)
    q = occupancy_queries(config)
    per_point = point_tables(q, config)
    hw = per_point["hw_index"].reshape(nx * ny, nz, -1)
    assert np.array_equal(hw, np.broadcast_to(tables.columns["hw_index"][:, None], hw.shape))


@pytest.mark.parametrize("chunk, static", [(256, False), (100, False), (100, True)])
def test_grid_chunks_cover_every_column_once_and_keep_its_taps(chunk, static):
    """Each call's rows of the two tables and its taps over them give every column the weighted
    sums of its own 9 HW taps and 4 side taps (float64 here: the matrix form only reorders the
    sum), every column is answered once, and a static head's calls all have its fixed shapes."""
    config = get_config("nano-occ")
    tables = grid_tables(config)
    rows = row_bounds(config, chunk) if static else None
    chunks = grid_chunks(tables, chunk, rows)
    answered = np.concatenate([c.columns for c in chunks])
    assert np.array_equal(np.sort(answered), np.arange(tables.num_columns))
    assert sum(len(c.columns) < chunk for c in chunks) <= 1  # one short call at most
    rng = np.random.default_rng(chunk)
    n_rho, n_phi, _ = config.grid_size
    tpv_hw = rng.standard_normal((n_rho // 2 * n_phi // 2, 5))
    table = rng.standard_normal((n_phi + n_rho, 6))
    cols = tables.columns
    for c in chunks:
        feed, inputs = c.feed, c.inputs(tpv_hw, table)
        assert list(inputs) == ["hw_table", "side_table", "hw_index", "hw_weight", "side_matrix"]
        width = len(c.side_rows)
        assert width % ROW_ALIGN == 0 and len(c.hw_rows) % ROW_ALIGN == 0
        assert feed["side_matrix"].shape[1] == width
        if static:
            assert (len(c.hw_rows), width) == rows and len(feed["hw_index"]) == chunk
        n = len(c.columns)
        side = feed["side_matrix"].astype(np.float64) @ inputs["side_table"]
        taps = cols["side_weight"][c.columns, :, None].astype(np.float64)
        want = (table[cols["side_index"][c.columns]] * taps).sum(1)
        np.testing.assert_allclose(side[:n], want, rtol=0, atol=1e-12)
        hw = inputs["hw_table"][feed["hw_index"][:n]]  # (n, 9, 5), the columns' own HW rows
        np.testing.assert_array_equal(hw, tpv_hw[cols["hw_index"][c.columns]])
        assert np.array_equal(feed["hw_weight"][:n], cols["hw_weight"][c.columns])


def test_compact_grid_chunks_read_few_table_rows_on_the_paper_grid():
    """OpenOccupancy's 65,536 columns in calls of 256: the calls read under a quarter of the
    rows that calls of consecutive columns read (48 against 282 on average, measured)."""
    config = get_config("occ")
    tables = grid_tables(config)
    compact = [len(np.unique(c.side_rows)) for c in grid_chunks(tables, 256)]
    index = tables.columns["side_index"]
    consecutive = [len(np.unique(index[a : a + 256])) for a in range(0, len(index), 256)]
    assert np.mean(compact) < np.mean(consecutive) / 4


@pytest.mark.parametrize("seed", range(4))
def test_pool_tree_equals_scatter_max_bitwise(seed):
    rng = np.random.default_rng(seed)
    m, k = int(rng.integers(1, 30)), int(rng.integers(1, 5))
    n = int(rng.integers(2, 3000))
    # skewed slot sizes: a few slots with hundreds of points, many with one, some dropped
    slot = np.minimum(rng.geometric(0.02 if seed % 2 else 0.5, n) - 1, m * k)
    features = rng.standard_normal((n, 5)).astype(np.float32)
    tree = pool_tree(slot, m, k)
    assert len(tree.levels) == POOL_DEPTH and tree.rows.shape == (m, k)
    assert all(level.shape[1] == ARITY and len(level) >= 2 for level in tree.levels)
    assert np.array_equal(pool_with_tree(features, tree), pool_reference(features, slot, m * k))


def pool_in_graph(features: np.ndarray, tree) -> np.ndarray:
    """The projector graph's pooling (`pool_level` per level) of features [N, C] -> [M * K, C]."""
    rows, outs = torch.from_numpy(features), []
    for depth, level in enumerate(tree.levels, 1):
        rows = pool_level(rows, torch.from_numpy(level), depth == len(tree.levels))
        outs.append(rows)
    table = torch.cat(outs + [rows.new_zeros(1, features.shape[1])])
    return table[torch.from_numpy(tree.rows.ravel())].numpy()


@pytest.mark.parametrize("seed", range(4))
def test_graph_pooling_levels_equal_scatter_max_bitwise(seed):
    """The graph's levels (ARITY row gathers and a maximum; the last one a gather and an amax)
    pool to the bits of a scatter-max, on skewed slots and on a slot that widens the last level."""
    rng = np.random.default_rng(seed)
    m, k, n = 7, 3, 2500
    slot = np.minimum(rng.geometric(0.02 if seed % 2 else 0.5, n) - 1, m * k)
    features = rng.standard_normal((n, 5)).astype(np.float32)
    tree = pool_tree(slot, m, k)
    assert np.array_equal(pool_in_graph(features, tree), pool_reference(features, slot, m * k))
    wide = np.zeros(ARITY**POOL_DEPTH + 9, np.int64)  # one slot past the fixed tree
    features = rng.standard_normal((len(wide), 2)).astype(np.float32)
    tree = pool_tree(wide, 1, 1)
    assert tree.levels[-1].shape[1] > ARITY
    assert np.array_equal(pool_in_graph(features, tree), pool_reference(features, wide, 1))


def test_pool_tree_pools_a_slot_fuller_than_the_fixed_tree_in_a_wider_last_level():
    """ARITY ** POOL_DEPTH = 65,536 points fill a tree of fixed width; more widen the last level
    (a dynamic axis of the projector) instead of being refused."""
    rng = np.random.default_rng(0)
    n = 3 * ARITY**POOL_DEPTH + 5
    slot = np.zeros(n, np.int64)
    slot[: n // 3] = 1  # slot 1: 65,538 points, slot 0: 131,079 (two overflow a fixed tree)
    features = rng.standard_normal((n, 3)).astype(np.float32)
    tree = pool_tree(slot, 1, 2)
    assert all(level.shape[1] == ARITY for level in tree.levels[:-1])
    fullest = n - n // 3
    assert tree.levels[-1].shape[1] == -(-fullest // ARITY ** (POOL_DEPTH - 1))
    assert np.array_equal(pool_with_tree(features, tree), pool_reference(features, slot, 2))


def test_a_fixed_width_projector_refuses_a_sweep_that_overflows_it():
    from pointocc_runtime.contract import contracts

    config = get_config("nano-seg")
    pts = np.zeros((ARITY**POOL_DEPTH + 10, 5), np.float32)
    pts[:, 0], pts[:, 3] = 5.0, 10.0  # every point in one cell
    prepared = prepare_points(pts, config)
    old = contracts(config, wide_last=False)["projector"]
    with pytest.raises(ValueError, match="more than 65,536 points.*re-export"):
        projector_feed(prepared, old)
    feed = projector_feed(prepared, contracts(config)["projector"])
    assert feed["hw_level8"].shape[1] > ARITY


@pytest.mark.parametrize("name", ["nano-seg", "nano-occ"])
def test_deployed_projector_equals_the_faithful_one(name):
    """Same maxima (the tree is exact), same MLPs and batch statistics up to float32 rounding."""
    config = get_config(name)
    torch.manual_seed(0)
    model = PointOcc(config).eval()
    prepared = prepare_points(toy_sweep(6000, seed=3), config)
    deployed = model.graphs()["projector"]
    with torch.no_grad():
        ours = deployed(*[torch.from_numpy(v) for v in projector_feed(prepared).values()])
        ref = model.project(*projector_inputs(prepared))
    for a, b in zip(ours, ref):
        assert a.shape == b.shape and rel(a, b) < REL


@pytest.mark.parametrize("n", [2, 3, 511, 512, 513, 1024, 5000])
def test_deployed_point_mlp_keeps_the_batch_statistics(n):
    """Padding to whole blocks with copies of row 0 and taking them back out of the sums gives
    the faithful statistics: against the faithful MLP in float64, the deployed float32 one is
    within 2e-6 of the output scale (measured: a few 1e-7), or within 10x the faithful float32
    MLP's own error where that is larger (2 or 3 points: a batch variance of near-equal values
    amplifies any rounding, the faithful one's included), for point counts below, at and across
    the block size. Rows from N on are copies of row 0's output."""
    torch.manual_seed(n)
    mlp = point_mlp(10, 32)
    with torch.no_grad():
        for m in mlp.modules():  # non-trivial affine parameters
            if isinstance(m, BatchStatNorm):
                m.weight.normal_(1, 0.5)
                m.bias.normal_(0, 0.5)
    x = torch.randn(n, 10) * torch.tensor([1, 1, 1, 30, 3, 2, 50, 50, 2, 100.0]) + 20
    deployed = DeployPointMLP(mlp)
    with torch.no_grad():
        ours = deployed(x)
        faithful = mlp(x)
        ref64 = copy.deepcopy(mlp).double()(x.double())
    assert ours.shape == (n + (-n) % STAT_BLOCK, 32)
    assert rel(ours[:n].double(), ref64) < max(2e-6, 10 * rel(faithful.double(), ref64))
    assert torch.equal(ours[n:], ours[:1].expand(len(ours) - n, -1))


@pytest.mark.parametrize("pointwise", POINTWISE)
@pytest.mark.parametrize(
    "name,hw", [("nano-occ", (45, 30)), ("occ-t", (45, 30)), ("occ-t", (14, 21))]
)
def test_deployed_swin_equals_the_faithful_one(name, hw, pointwise):
    """The rewrites (GELU, folded scale, window gathers, block merging, FFNs as 1x1
    convolutions or MatMuls) against the faithful Swin, on a plane that needs padding at every
    stage and on one whose stage 0 is whole windows."""
    config = get_config(name)
    torch.manual_seed(1)
    model = PointOcc(config).eval()
    with torch.no_grad():
        for module in model.modules():  # a visible relative position bias
            if hasattr(module, "relative_position_bias_table"):
                module.relative_position_bias_table.normal_(0, 1)
    swin = deploy_swin(model.lidar_backbone, pointwise)
    assert not any(isinstance(m, (torch.nn.GELU, torch.nn.Linear)) for m in swin.modules())
    convs = sum(isinstance(m, torch.nn.Conv2d) for m in swin.modules())
    assert convs == 1 + (2 * sum(config.depths) if pointwise == "conv" else 0)  # embed + FFNs
    assert any(isinstance(m, torch.nn.GELU) for m in model.lidar_backbone.modules())  # untouched
    x = torch.randn(1, config.point_channels, *hw)
    with torch.no_grad():
        for a, b in zip(swin(x), model.lidar_backbone(x)):
            assert rel(a, b) < REL


def test_deploy_swin_rejects_an_unknown_pointwise_form():
    model = PointOcc(get_config("nano-seg"))
    with pytest.raises(ValueError, match="pointwise must be one of"):
        deploy_swin(model.lidar_backbone, "gemm")


@pytest.mark.parametrize("hw", [(6, 8), (7, 9), (1, 1)])
def test_block_merging_equals_patch_merging(hw):
    """Permuted LayerNorm and reduction give the Unfold-order merge's output, odd sizes padded."""
    torch.manual_seed(3)
    merging = PatchMerging(5)
    with torch.no_grad():
        for param in merging.parameters():
            param.normal_()
    x = torch.randn(1, hw[0] * hw[1], 5)
    with torch.no_grad():
        ours, ours_hw = BlockMerging(merging)(x, hw)
        ref, ref_hw = merging(x, hw)
    assert ours_hw == ref_hw
    assert rel(ours, ref) < REL


def test_erf_gelu_and_softplus_match_torch():
    x = torch.cat([torch.linspace(-100, 100, 20001), torch.randn(10000) * 3]).double()
    assert float((ErfGELU()(x) - F.gelu(x)).abs().max()) < 1e-12
    assert float((softplus(x) - F.softplus(x, threshold=1e9)).abs().max()) < 1e-12
    x32 = x.float()
    assert float((softplus(x32) - F.softplus(x32)).abs().max()) < 1e-5 * float(x32.abs().max())


@pytest.mark.parametrize("name", ["nano-seg", "nano-occ"])
def test_deployed_heads_equal_the_faithful_head(name):
    """Random planes and queries inside, on the border of and outside the partition."""
    config = get_config(name)
    torch.manual_seed(2)
    model = PointOcc(config).eval()
    planes = [torch.randn(1, config.point_channels, *config.plane_shape(p)) for p in PLANES]
    graphs = model.graphs()
    rng = np.random.default_rng(0)
    queries = rng.uniform(-2, np.array(config.grid_size) + 2, (3000, 3)).astype(np.float32)
    with torch.no_grad():
        tpv = model.encode(*planes)
        rows = graphs["backbone"](*planes)
        ref = model.tpv_aggregator(*tpv, torch.from_numpy(queries))
        tables = [torch.from_numpy(v) for v in point_tables(queries, config).values()]
        assert rel(graphs["head"](*rows[:3], *tables), ref) < REL
        if config.task == "occ":
            chunks = grid_chunks(grid_tables(config), 256)
            grid = run_grid_head(graphs["grid_head"], rows[0], rows[3], chunks)  # (X*Y, Z, K)
            coarse = model.occupancy_logits(tpv)  # (classes, X, Y, Z)
            ours = grid.permute(2, 0, 1).reshape(coarse.shape)
            assert rel(ours, coarse) < REL


def test_hw_matrix_places_every_tap_and_sums_repeated_ones():
    """The grid head's dense HW taps: each row holds its taps' weights at their indices, a
    repeated index (a tap clamped at a border) the sum of its weights, zeros elsewhere; its
    product with the rows equals the taps' weighted sum to float32 rounding."""
    rng = np.random.default_rng(0)
    g, t, rows, hidden = 40, 9, 23, 16
    index = rng.integers(0, rows, (g, t))
    index[:5, 1] = index[:5, 0]  # repeats
    weight = rng.uniform(0, 1, (g, t)).astype(np.float32)
    dense = hw_matrix(torch.from_numpy(index), torch.from_numpy(weight), rows).numpy()
    expected = np.zeros((g, rows))
    np.add.at(expected, (np.repeat(np.arange(g), t), index.ravel()), weight.ravel())
    assert dense.shape == (g, rows)
    assert np.abs(dense - expected).max() < 1e-6  # float32 sums of at most 9 weights <= 1
    assert np.all(dense[expected == 0] == 0)
    table = torch.randn(rows, hidden)
    taps = tap_sum(table, torch.from_numpy(index), torch.from_numpy(weight))
    assert rel(torch.from_numpy(dense) @ table, taps) < REL


@pytest.mark.parametrize("h,w,shift", [(7, 7, 0), (9, 16, 0), (9, 16, 3), (14, 21, 3)])
def test_window_order_tables_are_swins_partition(h, w, shift):
    """`window_order`'s gathers equal pad + roll + window_partition (with the zero token in the
    padding), and gathering back inverts them on every real token and head."""
    from pointocc.model.deploy import window_order
    from pointocc.model.swin import window_partition

    heads, window = 3, 7
    into, back, nw = window_order(h, w, window, shift, heads)
    x = torch.randn(1, h, w, heads * 2)
    padded = F.pad(x, (0, 0, 0, (-w) % window, 0, (-h) % window))
    rolled = torch.roll(padded, (-shift, -shift), (1, 2))
    ref = window_partition(rolled, window)  # (nW, N, C)
    ref = ref.reshape(nw, window * window, heads, 2).transpose(1, 2)  # (nW, heads, N, d)
    rows = torch.cat([x.reshape(h * w, -1), torch.zeros(1, heads * 2)]).reshape(-1, 2)
    assert torch.equal(rows[into].reshape(ref.shape), ref)
    assert torch.equal(ref.reshape(-1, 2)[back].reshape(1, h * w, -1), x.reshape(1, h * w, -1))


def test_graphs_are_a_snapshot_that_later_training_does_not_change():
    """Every graph module is built from one copy of the weights: changing the model afterwards
    (as a training step would: the plane MLPs, the neck and the head) changes no graph output."""
    config = get_config("nano-occ")
    torch.manual_seed(4)
    model = PointOcc(config).eval()
    graphs = model.graphs()
    prepared = prepare_points(toy_sweep(3000, seed=2), config)
    feed = [torch.from_numpy(v) for v in projector_feed(prepared).values()]
    tables = [torch.from_numpy(v) for v in point_tables(prepared.queries, config).values()]

    def outputs() -> list[torch.Tensor]:
        with torch.no_grad():
            planes = graphs["projector"](*feed)
            rows = graphs["backbone"](*planes)
            return [*planes, *rows, graphs["head"](*rows[:3], *tables)]

    before = outputs()
    with torch.no_grad():
        for p in model.parameters():
            p.add_(1.0)
    assert all(torch.equal(a, b) for a, b in zip(outputs(), before))
