"""The split projector (point_stats, point_features, planes over chunks of points) computes the
whole-sweep projector's function: its pieces exactly where they can be (pooling, chunk bounds),
its batch statistics and planes within float rounding, and the runtime's labels unchanged."""

import json
import shutil

import numpy as np
import pytest
import torch

from pointocc.model import PointOcc, projector_inputs
from pointocc.model.deploy.split import norm_widths
from pointocc.model.projector import group_max
from pointocc_export.parity import MIN_LABEL_AGREEMENT
from pointocc_runtime.config import PLANES, get_config
from pointocc_runtime.contract import NORM_WIDTHS, SPLIT_GRAPHS
from pointocc_runtime.model_dir import ModelDirError
from pointocc_runtime.pipeline import Pipeline
from pointocc_runtime.preprocess import prepare_points
from pointocc_runtime.split import (
    chunk_bounds,
    merge_moments,
    pool_max,
    run_max,
    split_planes,
)
from pointocc_runtime.synthetic import toy_sweep

#: float32 planes from statistics summed in another grouping (chunks, then float64 merging)
#: agree with the whole-sweep ones to a few ulps of their scale.
REL = 1e-5


def rel(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.abs(a - b).max() / np.abs(b).max())


def test_norm_widths_are_the_contracts():
    model = PointOcc(get_config("nano-seg"))
    assert norm_widths(model.lidar_tokenizer.point_mlp) == NORM_WIDTHS


@pytest.mark.parametrize(
    "n, chunk, expected",
    [
        (10, 4, [(0, 4), (4, 8), (8, 10)]),
        (9, 4, [(0, 4), (4, 9)]),  # a 1-row tail joins the chunk before it
        (3, 4, [(0, 3)]),
        (8, 4, [(0, 4), (4, 8)]),
    ],
)
def test_chunk_bounds_cover_every_row_with_at_least_two(n, chunk, expected):
    assert chunk_bounds(n, chunk) == expected


def test_chunk_bounds_refuse_a_chunk_below_two_points():
    with pytest.raises(ValueError, match="at least 2 points, got 1"):
        chunk_bounds(10, 1)


def test_merged_moments_are_the_whole_sets():
    rng = np.random.default_rng(0)
    x = (rng.standard_normal((10_001, 7)) * [1, 10, 100, 1e3, 0.1, 5, 50] + 40).astype(np.float32)
    bounds = chunk_bounds(len(x), 3_000)
    counts = np.array([b - a for a, b in bounds])
    parts = [x[a:b].astype(np.float64) for a, b in bounds]
    means = [p.mean(0) for p in parts]
    m2s = [((p - p.mean(0)) ** 2).sum(0) for p in parts]
    mean, var = merge_moments(counts, means, m2s)
    np.testing.assert_allclose(mean, x.astype(np.float64).mean(0), rtol=1e-7)
    np.testing.assert_allclose(var, x.astype(np.float64).var(0), rtol=1e-6)


def test_pool_max_is_the_scatter_max_bitwise():
    """Chunk by chunk into one table = the faithful scatter-max (floored at 0) of all points."""
    rng = np.random.default_rng(1)
    n, slots, c = 5_000, 300, 6
    f = rng.standard_normal((n, c)).astype(np.float32)
    slot = rng.integers(0, slots + 1, n)  # slot `slots` is the sink
    table = np.zeros((slots + 1, c), np.float32)
    for a, b in chunk_bounds(n, 1_234):
        pool_max(table, np.maximum(f[a:b], 0), slot[a:b])
    faithful = group_max(torch.from_numpy(f), torch.from_numpy(slot), slots, 1).numpy()
    np.testing.assert_array_equal(table[:-1], np.maximum(faithful, 0))


@pytest.mark.parametrize("longest", [1, 8, 9, 40])
@pytest.mark.parametrize("last", [True, False])
def test_run_max_is_reduceat(longest, last):
    """Runs of every length up to `longest` (the shifted maxima alone, and with the reduceat
    tail), the longest run last (reaching the end of the rows) or first."""
    rng = np.random.default_rng(longest)
    counts = rng.integers(1, longest + 1, 300)
    counts[-1 if last else 0] = longest
    starts = np.r_[0, np.cumsum(counts)[:-1]]
    rows = rng.standard_normal((counts.sum(), 5)).astype(np.float32)
    np.testing.assert_array_equal(run_max(rows, starts), np.maximum.reduceat(rows, starts))


def torch_run(graphs):
    def run(graph, feed):
        out = graphs[graph](*[torch.from_numpy(np.ascontiguousarray(v)) for v in feed.values()])
        return [x.numpy() for x in (out if isinstance(out, tuple) else (out,))]

    return run


@pytest.mark.parametrize("name", ["nano-seg", "nano-occ"])
@pytest.mark.parametrize("chunk", [4_097, 2_560])
def test_split_projector_equals_the_faithful_one(name, chunk):
    """The split modules in PyTorch, chunk by chunk, against the faithful projector on the whole
    sweep (chunks not a multiple of the statistics' 512-row blocks, and a multiple)."""
    torch.manual_seed(0)
    model = PointOcc(get_config(name)).eval()
    prepared = prepare_points(toy_sweep(12_000, seed=3), model.config)
    with torch.no_grad():
        faithful = model.project(*projector_inputs(prepared))
        split = split_planes(torch_run(model.graphs()), prepared, model.config, chunk)
    for p, a, b in zip(PLANES, split, faithful):
        assert rel(a, b.numpy()) < REL, p


@pytest.mark.parametrize("name", ["nano-seg", "nano-occ"])
def test_runtime_split_path_keeps_the_labels(exported, name):
    """The runtime over chunks of 3,000 points against the whole-sweep graph: planes within
    rounding, the same labels."""
    model_dir, _ = exported(name)
    points = toy_sweep(20_000, seed=5)
    whole = Pipeline.from_dir(model_dir, point_chunk=0)
    split = Pipeline.from_dir(model_dir, point_chunk=3_000)
    assert whole.split_chunk(len(points)) is None and split.split_chunk(len(points)) == 3_000
    prepared = whole.prepare(points)
    for p, a, b in zip(PLANES, split.project(prepared), whole.project(prepared)):
        assert rel(a, b) < REL, p
    if name == "nano-seg":
        (la, ga), (lb, gb) = split.segment(points, True), whole.segment(points, True)
        np.testing.assert_array_equal(la, lb)
    else:
        (la, ga), (lb, gb) = split.occupancy(points, True), whole.occupancy(points, True)
        # Logits within REL of the largest can swap a voxel's label only where its top two
        # logits are within 2 REL of each other. Seeded weights leave such near-ties (about
        # 100 of 262k voxels with nano-occ's wide decoder; one swapped label), so labels must
        # agree everywhere else, and overall at the export's parity bar.
        top2 = np.sort(gb, axis=0)[-2:]
        tie = top2[1] - top2[0] <= 2 * REL * np.abs(gb).max()
        np.testing.assert_array_equal(la[~tie], lb[~tie])
        assert (la == lb).mean() >= MIN_LABEL_AGREEMENT
    assert rel(ga, gb) < REL
    assert "projector" in split.timings


def test_split_is_chosen_by_the_sweeps_size(exported, monkeypatch):
    import pointocc_runtime.pipeline as pipeline_module

    model_dir, _ = exported("nano-seg")
    monkeypatch.setattr(pipeline_module, "SPLIT_ABOVE", 1_000)
    auto = Pipeline.from_dir(model_dir)
    assert auto.split_chunk(1_000) is None
    assert auto.split_chunk(1_001) == pipeline_module.POINT_CHUNK


@pytest.mark.parametrize("bad", [1, -5, 2.5, "4096", True])
def test_point_chunk_is_validated(exported, bad):
    model_dir, _ = exported("nano-seg")
    with pytest.raises(ValueError, match="point_chunk must be None"):
        Pipeline.from_dir(model_dir, point_chunk=bad)


def test_a_directory_without_the_split_graphs_runs_whole(exported, tmp_path):
    """An earlier export (no split graphs) still opens and runs every sweep whole; asking it
    for chunks is refused with the fix."""
    model_dir, _ = exported("nano-seg")
    old = tmp_path / "old"
    shutil.copytree(model_dir, old)
    manifest = json.loads((old / "manifest.json").read_text())
    for g in SPLIT_GRAPHS:
        del manifest["graphs"][g]
        (old / f"{g}.onnx").unlink()
    (old / "manifest.json").write_text(json.dumps(manifest))
    pipeline = Pipeline.from_dir(old)
    assert not pipeline.model.split and pipeline.split_chunk(10**7) is None
    with pytest.raises(ModelDirError, match="no split projector"):
        Pipeline.from_dir(old, point_chunk=4096)
    # one split graph of three is a damaged directory
    manifest["graphs"]["planes"] = json.loads((model_dir / "manifest.json").read_text())["graphs"][
        "planes"
    ]
    (old / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ModelDirError, match="incomplete"):
        Pipeline.from_dir(old)


def test_split_path_keeps_the_labels_of_a_real_10_sweep_cloud(exported, real_sweeps):
    """nuScenes' 10-sweep cloud (about 270k points) in chunks of 65,536: the whole-sweep
    graph's planes within rounding and its coarse occupancy labels."""
    model_dir, _ = exported("nano-occ")
    whole = Pipeline.from_dir(model_dir, point_chunk=0)
    split = Pipeline.from_dir(model_dir, point_chunk=65_536)
    prepared = whole.prepare(real_sweeps)
    planes = split.project(prepared)
    for p, a, b in zip(PLANES, planes, whole.project(prepared)):
        assert rel(a, b) < REL, p
    ours = split.grid_logits(split.encode(planes))
    theirs = whole.grid_logits(whole.tpv(prepared))
    assert rel(ours, theirs) < REL
    np.testing.assert_array_equal(ours.argmax(0), theirs.argmax(0))
