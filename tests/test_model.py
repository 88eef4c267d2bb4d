"""The whole model: stage shapes (docs/model.md), head geometry, occupancy streaming,
invariances."""

import math
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from pointocc.model import (
    GridSampling,
    PointOcc,
    occupancy_labels,
    projector_inputs,
    trilinear_slabs,
    upsample_tpv,
)
from pointocc_runtime.config import PLANES, get_config
from pointocc_runtime.preprocess import occupancy_queries, prepare_points
from pointocc_runtime.synthetic import toy_sweep

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"

#: Stage sizes of each plane for the (480, 360, 32) partition, and the TPV planes after the neck
#: (docs/model.md, "Backbone" and "Neck"), written out independently of the config's maths.
PAPER_STAGES = {
    "hw": [(480, 360), (240, 180), (120, 90), (60, 45)],
    "wd": [(360, 32), (180, 16), (90, 8), (45, 4)],
    "dh": [(32, 480), (16, 240), (8, 120), (4, 60)],
}
PAPER_TPV = {"hw": (240, 180), "wd": (180, 16), "dh": (16, 240)}


def stage_shapes_by_hooks(model: PointOcc, planes) -> dict:
    """Run encode() on the given planes and record every stage output's shape per plane."""
    seen: list[tuple[str, tuple[int, ...]]] = []
    hooks = [
        model.lidar_backbone.patch_embed_lidar.register_forward_hook(
            lambda m, i, o: seen.append(("embed", (o[1], o[0].shape[-1])))
        )
    ]
    for s, stage in enumerate(model.lidar_backbone.stages):
        hooks.append(
            stage.register_forward_hook(
                lambda m, i, o, s=s: seen.append((f"stage{s}", (o[3], o[2].shape[-1])))
            )
        )
    hooks.append(
        model.lidar_neck.register_forward_hook(lambda m, i, o: seen.append(("neck", o.shape)))
    )
    tpv = model.encode(*planes)
    for h in hooks:
        h.remove()
    per_plane = [seen[i * 6 : (i + 1) * 6] for i in range(3)]
    return dict(zip(PLANES, per_plane)), tpv


@pytest.mark.parametrize("name", ["occ", "seg"])
def test_paper_stage_shapes_equal_the_written_out_table(name):
    """Full-size shapes on the meta device (no arithmetic, so this is fast)."""
    config = get_config(name)
    with torch.device("meta"):
        model = PointOcc(config).eval()
    c = config.point_channels
    planes = [torch.empty(1, c, *PAPER_STAGES[p][0], device="meta") for p in PLANES]
    shapes, tpv = stage_shapes_by_hooks(model, planes)
    for p in PLANES:
        got = shapes[p]
        assert got[0] == ("embed", (PAPER_STAGES[p][0], 96))
        for s in range(4):
            assert got[1 + s] == (f"stage{s}", (PAPER_STAGES[p][s], 96 * 2**s))
        assert got[5] == ("neck", torch.Size([1, 192, *PAPER_TPV[p]]))
    # the backbone graph ends with the x2 upsampling to the partition
    assert [tuple(x.shape) for x in tpv] == [
        (1, 192, 480, 360),
        (1, 192, 360, 32),
        (1, 192, 32, 480),
    ]
    q = torch.empty(1000, 3, device="meta")
    assert model.head(*tpv, q).shape == (1000, 17)


@pytest.mark.parametrize("name", ["occ", "seg"])
def test_paper_projector_output_shapes(name):
    config = get_config(name)
    with torch.device("meta"):
        model = PointOcc(config)
    n = 5000
    inputs = [torch.empty(n, 10, device="meta")]
    for _p in PLANES:
        inputs += [torch.empty(n, dtype=torch.long, device="meta")] * 2
    out = model.project(*inputs)
    c = config.point_channels
    assert [tuple(x.shape) for x in out] == [(1, c, 480, 360), (1, c, 360, 32), (1, c, 32, 480)]


@pytest.mark.parametrize("name", ["nano-occ", "nano-seg"])
def test_nano_forward_runs_every_module_with_the_expected_shapes(name):
    torch.manual_seed(0)
    config = get_config(name)
    model = PointOcc(config).eval()
    prepared = prepare_points(toy_sweep(4000, seed=1), config)
    with torch.no_grad():
        planes = model.project(*projector_inputs(prepared))
        shapes, tpv = stage_shapes_by_hooks(model, planes)
    for p, plane, t in zip(PLANES, planes, tpv):
        assert tuple(plane.shape) == (1, config.point_channels, *config.plane_shape(p))
        assert [s[1][0] for s in shapes[p][1:5]] == config.stage_shapes(p)
        assert shapes[p][5][1] == torch.Size([1, config.neck_channels, *config.tpv_shape(p)])
        assert tuple(t.shape) == (1, config.neck_channels, *config.plane_shape(p))
        assert torch.isfinite(t).all()
    with torch.no_grad():
        if config.task == "seg":
            out = model.point_logits(prepared)
            assert out.shape == (4000, 17)
        else:
            out = model.occupancy_logits(tpv)
            assert out.shape == (17, *config.occ_coarse_size)
            assert occupancy_labels(out, config.occ_coarse_ratio).shape == config.occ_size
    assert torch.isfinite(out).all()


def test_head_sampled_at_a_cell_centre_equals_the_plane_pixels():
    """A query at (i + .5, j + .5, k + .5) reads hw[i, j] + wd[j, k] + dh[k, i] exactly, up to
    float32 rounding of the sampling coordinate: grid_sample's pixel coordinate lies up to about
    one ulp of the plane's size off the centre, which mixes in that fraction of a neighbour's
    difference, on 2 axes of 3 planes."""
    config = get_config("nano-occ")
    head = PointOcc(config).tpv_aggregator
    gen = torch.Generator().manual_seed(0)
    f = config.neck_channels
    planes = [torch.randn(1, f, *config.plane_shape(p), generator=gen) for p in PLANES]
    rho, phi, z = config.grid_size
    cells = [(0, 0, 0), (rho - 1, phi - 1, z - 1), (5, 17, 3), (63, 2, 7), (31, 40, 0)]
    queries = torch.tensor([[i + 0.5, j + 0.5, k + 0.5] for i, j, k in cells])
    fused = head.sample(planes, queries)  # (Q, F)
    hw, wd, dh = (x[0] for x in planes)
    step = max(float(x.diff(dim=d).abs().max()) for x in planes for d in (2, 3))
    atol = 6 * float(np.spacing(np.float32(max(config.grid_size)))) * step  # 6.3e-4 here
    for row, (i, j, k) in enumerate(cells):
        expected = hw[:, i, j] + wd[:, j, k] + dh[:, k, i]
        torch.testing.assert_close(fused[row], expected, atol=atol, rtol=0)


def test_head_border_padding_clamps_outside_queries():
    """Queries beyond the partition read the border pixels (padding_mode='border')."""
    config = get_config("nano-occ")
    head = PointOcc(config).tpv_aggregator
    planes = [torch.randn(1, config.neck_channels, *config.plane_shape(p)) for p in PLANES]
    rho, phi, z = config.grid_size
    inside = torch.tensor([[rho - 0.5, phi - 0.5, 0.5]])
    outside = torch.tensor([[rho + 7.0, phi + 3.0, -4.0]])
    torch.testing.assert_close(head.sample(planes, outside), head.sample(planes, inside))


def test_grid_sampling_equals_grid_sample_on_the_occupancy_grid():
    """Training's sparse-product sampling of the whole grid (`GridSampling`) is `sample` at the
    same queries, forward and backward: to float64 rounding in float64 (1e-12), and in float32
    within grid_sample's own coordinate rounding (as the test above). The grid reaches past the
    partition's outer ring, so the border clamp is exercised too."""
    config = get_config("nano-occ")
    head = PointOcc(config).tpv_aggregator
    queries = occupancy_queries(config)
    assert (queries[:, 0] > config.grid_size[0] - 0.5).any()  # clamped at the border
    sampling = GridSampling(config, queries)
    gen = torch.Generator().manual_seed(0)
    f = config.neck_channels
    planes = [
        torch.randn(1, f, *config.plane_shape(p), generator=gen, dtype=torch.float64)
        for p in PLANES
    ]
    for x in planes:
        x.requires_grad_()
    q64 = torch.from_numpy(queries).double()
    expected, got = head.sample(planes, q64), sampling(planes)  # (Q, F)
    assert got.shape == expected.shape == (queries.shape[0], f)
    torch.testing.assert_close(got, expected, atol=1e-12, rtol=0)
    weight = torch.randn(expected.shape, generator=gen, dtype=torch.float64)
    grads = torch.autograd.grad((expected * weight).sum(), planes)
    for g_expected, g_got in zip(grads, torch.autograd.grad((got * weight).sum(), planes)):
        torch.testing.assert_close(g_got, g_expected, atol=1e-10, rtol=0)

    planes32 = [x.detach().float() for x in planes]
    step = max(float(x.diff(dim=d).abs().max()) for x in planes32 for d in (2, 3))
    atol = 6 * float(np.spacing(np.float32(max(config.grid_size)))) * step
    torch.testing.assert_close(
        sampling(planes32), head.sample(planes32, torch.from_numpy(queries)), atol=atol, rtol=0
    )


def test_grid_sampling_refuses_queries_that_are_not_a_separable_grid():
    config = get_config("nano-occ")
    queries = occupancy_queries(config).copy()
    queries[5, 0] += 0.25  # one query's rho off its column's
    with pytest.raises(ValueError, match="separable grid"):
        GridSampling(config, queries)


def test_head_upsamples_x2_bilinearly_without_corner_alignment():
    config = get_config("nano-seg")
    tpv = [torch.randn(1, 4, *config.tpv_shape(p)) for p in PLANES]
    for p, x, up in zip(PLANES, tpv, upsample_tpv(config, *tpv)):
        ref = F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=False)
        assert up.shape[2:] == config.plane_shape(p)
        torch.testing.assert_close(up, ref, atol=0, rtol=0)


@pytest.mark.parametrize("slab", [1, 3, 16, 64])
def test_streamed_upsampling_equals_whole_volume_interpolation(slab):
    gen = torch.Generator().manual_seed(0)
    coarse = torch.randn(17, 20, 6, 5, generator=gen)
    full = F.interpolate(coarse[None], scale_factor=2, mode="trilinear", align_corners=False)[0]
    pieces = dict(trilinear_slabs(coarse, 2, slab))
    streamed = torch.cat([pieces[x0] for x0 in sorted(pieces)], dim=1)
    assert torch.equal(streamed, full)
    labels = occupancy_labels(coarse, 2, slab)
    assert labels.dtype == torch.uint8
    assert torch.equal(labels, full.argmax(0).to(torch.uint8))


def test_occupancy_logits_are_laid_out_x_y_z_in_c_order():
    """logits[:, x, y, z] answers the query at the centre of coarse voxel (x, y, z)."""
    torch.manual_seed(0)
    config = get_config("nano-occ")
    model = PointOcc(config).eval()
    with torch.no_grad():
        tpv = model.tpv(prepare_points(toy_sweep(3000), config))
        grid = model.occupancy_logits(tpv)
        lo, hi = np.array(config.occ_range[:3]), np.array(config.occ_range[3:])
        voxel = (hi - lo) / np.array(config.occ_coarse_size)
        for x, y, z in [(0, 0, 0), (63, 0, 7), (10, 42, 3)]:
            cx, cy, cz = (np.array([x, y, z]) + 0.5) * voxel + lo
            r, a = math.hypot(cx, cy), math.atan2(cy, cx)
            polar = np.clip([r, a, cz], config.range_min, np.array(config.range_max) - 1e-3)
            q = (polar - np.array(config.range_min)) / np.array(config.cell_size)
            one = model.query_logits(tpv, torch.from_numpy(np.asarray([q], np.float32)))[0]
            torch.testing.assert_close(grid[:, x, y, z], one, atol=1e-5, rtol=1e-5)


def test_query_chunk_size_changes_no_label():
    torch.manual_seed(0)
    config = get_config("nano-occ")
    model = PointOcc(config).eval()
    queries = torch.from_numpy(occupancy_queries(config))
    with torch.no_grad():
        tpv = model.tpv(prepare_points(toy_sweep(3000), config))
        base = model.query_logits(tpv, queries, chunk=len(queries))
        for chunk in (1000, 4096, 7777):
            other = model.query_logits(tpv, queries, chunk=chunk)
            assert torch.equal(other.argmax(1), base.argmax(1))
            torch.testing.assert_close(other, base, atol=1e-5, rtol=1e-5)


def test_permuting_points_changes_no_label_and_no_output_beyond_rounding():
    """Float32 rounding differs with the order of the batch-statistics sums; 1e-4 absolute on
    logits of order 1 is far above that (measured: about 1e-6) and far below a label change."""
    torch.manual_seed(0)
    config = get_config("nano-seg")
    model = PointOcc(config).eval()
    points = toy_sweep(5000, seed=3)
    perm = np.random.default_rng(0).permutation(len(points))
    with torch.no_grad():
        a = model.point_logits(prepare_points(points, config))
        b = model.point_logits(prepare_points(points[perm], config))
    torch.testing.assert_close(b, a[perm], atol=1e-4, rtol=0)
    top2 = a.topk(2, dim=1).values
    clear = (top2[:, 0] - top2[:, 1]) > 1e-3  # labels of near-ties may legitimately flip
    assert clear.float().mean() > 0.99
    assert torch.equal(b.argmax(1)[clear[perm]], a.argmax(1)[perm][clear[perm]])


def read_pcd_bin(path: Path) -> np.ndarray:
    return np.fromfile(path, dtype=np.float32).reshape(-1, 5)


@pytest.mark.slow
@pytest.mark.skipif(not (DATA / "nuscenes_10sweeps").is_dir(), reason="shared/data absent")
def test_full_occupancy_model_on_a_real_10_sweep_cloud():
    torch.manual_seed(0)
    config = get_config("occ")
    model = PointOcc(config).eval()
    points = read_pcd_bin(next((DATA / "nuscenes_10sweeps").glob("*.pcd.bin")))
    with torch.no_grad():
        prepared = prepare_points(points, config)
        planes = model.project(*projector_inputs(prepared))
        shapes, tpv = stage_shapes_by_hooks(model, planes)
        logits = model.occupancy_logits(tpv)
        labels = occupancy_labels(logits, config.occ_coarse_ratio)
    for p in PLANES:
        assert [s[1][0] for s in shapes[p][1:5]] == PAPER_STAGES[p]
    assert logits.shape == (17, 256, 256, 20)
    assert labels.shape == (512, 512, 40) and labels.dtype == torch.uint8
    assert torch.isfinite(logits).all()


@pytest.mark.slow
@pytest.mark.skipif(not (DATA / "nuscenes_keyframe").is_dir(), reason="shared/data absent")
@pytest.mark.parametrize("name", ["seg", "seg-s", "seg-t", "seg-k1", "seg-k4"])
def test_full_segmentation_model_on_a_real_key_frame(name):
    torch.manual_seed(0)
    config = get_config(name)
    model = PointOcc(config).eval()
    points = read_pcd_bin(next((DATA / "nuscenes_keyframe").glob("*.pcd.bin")))
    with torch.no_grad():
        logits = model.point_logits(prepare_points(points, config))
    assert logits.shape == (len(points), 17)
    assert torch.isfinite(logits).all()
