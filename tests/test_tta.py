"""Test-time augmentation (`pointocc eval --tta N`): the grid symmetries, their inverses, and
the view average's invariance, on the PyTorch model and the exported pipeline."""

import json

import numpy as np
import pytest
import torch

from pointocc.cli import main
from pointocc.data.augment import grid_symmetry, grid_symmetry_points, undo_grid_symmetry
from pointocc.evaluate import evaluate, mean_view_logits, predict, predict_views
from pointocc.model import PointOcc
from pointocc_runtime.config import get_config
from pointocc_runtime.pipeline import Pipeline
from pointocc_runtime.synthetic import toy_sweep

#: Float32 sums of the same 8 views in another order: a few ulps of logits of size ~1-10.
SUM_ORDER_ATOL = 1e-5


def _model(preset: str, seed: int = 0) -> PointOcc:
    torch.manual_seed(seed)
    return PointOcc(get_config(preset)).eval()


def _voxel(points: np.ndarray, config) -> np.ndarray:
    """int [N, 3] occupancy voxel of each point."""
    low, high = np.asarray(config.occ_range[:3]), np.asarray(config.occ_range[3:])
    return np.floor((points - low) / ((high - low) / np.asarray(config.occ_size))).astype(int)


@pytest.mark.parametrize("k", range(8))
def test_each_symmetry_moves_points_with_their_voxels_and_is_undone(k):
    """A point's voxel index, mapped by the grid symmetry, is the voxel of the mapped point;
    and undo(do(grid)) is the grid."""
    config = get_config("nano-occ")
    rng = np.random.default_rng(k)
    size = np.asarray(config.occ_size)
    low, high = np.asarray(config.occ_range[:3]), np.asarray(config.occ_range[3:])
    cells = np.stack(np.unravel_index(rng.choice(size.prod(), 400, replace=False), size), 1)
    jitter = rng.uniform(0.1, 0.9, cells.shape)  # inside the voxel, off its faces
    points = (low + (cells + jitter) * (high - low) / size).astype(np.float32)
    assert np.array_equal(_voxel(points, config), cells)
    index = np.zeros(tuple(size), np.int64)  # voxel -> 1 + the point in it, 0: none
    index[tuple(cells.T)] = np.arange(1, 401)
    moved = grid_symmetry(index, k)
    assert np.array_equal(moved[tuple(_voxel(grid_symmetry_points(points, k), config).T)],
                          np.arange(1, 401))  # fmt: skip
    grid = rng.normal(size=(3, *size)).astype(np.float32)
    assert np.array_equal(undo_grid_symmetry(grid_symmetry(grid, k, first=1), k, first=1), grid)


@pytest.mark.parametrize("views, ks", [(8, (5, 6)), (4, (3,))])
def test_the_occupancy_view_mean_moves_with_the_sweep_under_its_own_symmetries(views, ks):
    """Averaged over a group of symmetries, the mean logits of a mapped sweep are the mapped
    mean logits: each view is mapped back by its own inverse (a wrong inverse or order of a
    flip and the swap breaks this), whatever the model (here untrained)."""
    model = _model("nano-occ")
    points = toy_sweep(3000, seed=2)
    base = mean_view_logits(model, points, views)
    assert base.shape == (model.config.num_classes, *model.config.occ_coarse_size)
    for k in ks:
        moved = mean_view_logits(model, grid_symmetry_points(points, k), views)
        np.testing.assert_allclose(moved, grid_symmetry(base, k, first=1), atol=SUM_ORDER_ATOL)
    one = mean_view_logits(model, points, 1)  # a single view is not invariant: the test can fail
    assert np.abs(mean_view_logits(model, grid_symmetry_points(points, 5), 1)
                  - grid_symmetry(one, 5, first=1)).max() > 100 * SUM_ORDER_ATOL  # fmt: skip


def test_one_view_is_the_plain_prediction_exactly():
    model = _model("nano-occ")
    points = toy_sweep(2000, seed=3)
    assert np.array_equal(predict_views(model, points, 1), predict(model, points))


def test_the_segmentation_view_mean_is_the_same_for_every_symmetric_sweep(exported):
    """Per-point logits need no mapping back: the 8-view mean of a mapped sweep is the sweep's,
    in PyTorch and in the exported pipeline, which agree within the export's parity."""
    path, model = exported("nano-seg")
    model.eval()
    points = toy_sweep(3000, seed=4)
    base = mean_view_logits(model, points, 8)
    np.testing.assert_allclose(
        mean_view_logits(model, grid_symmetry_points(points, 6), 8), base, atol=SUM_ORDER_ATOL
    )
    onnx = mean_view_logits(Pipeline.from_dir(path), points, 8)
    np.testing.assert_allclose(onnx, base, atol=1e-4)  # the export's parity tolerance
    labels = predict_views(model, points, 8)
    assert labels.min() >= 1 and np.array_equal(labels, base[:, 1:].argmax(1) + 1)


def test_eval_tta_scores_the_view_mean_and_refuses_what_does_not_apply(tmp_path, capsys):
    from pointocc.data.sources import open_source
    from pointocc.model import save_checkpoint

    model = _model("nano-occ")
    checkpoint = tmp_path / "m.pt"
    save_checkpoint(model, str(checkpoint))
    source = open_source("synthetic:1", model.config, "val")
    expect = evaluate(model, source, views=2)
    assert main(["eval", "--checkpoint", str(checkpoint), "--data", "synthetic:1",
                 "--tta", "2", "--json"]) == 0  # fmt: skip
    doc = json.loads(capsys.readouterr().out)
    assert doc["tta_views"] == 2 and doc["miou"] == pytest.approx(expect["miou"], abs=0)
    with pytest.raises(ValueError, match=r"--tta takes one of \(1, 2, 4, 8\) views, got 3"):
        evaluate(model, source, views=3)
    lopsided = PointOcc(model.config.replace(occ_range=(-40.0, -30.0, -5.0, 40.0, 30.0, 3.0)))
    with pytest.raises(ValueError, match="square grid centred on the sensor"):
        evaluate(lopsided, source, views=2)
