"""Occupancy evaluation on the training grid and the perfect-coarse-fit reference
(`pointocc.evaluate`): exact label arithmetic, so every comparison is exact."""

import numpy as np
import pytest
import torch

from pointocc.data.types import Frame
from pointocc.evaluate import coarse_fit_labels, evaluate, predict, training_labels
from pointocc.losses import reduce_labels_2x2x2
from pointocc.model import PointOcc
from pointocc_runtime.config import get_config
from pointocc_runtime.synthetic import toy_sweep

#: nano-occ with the paper's 2 x 2 x 2 coarsening (nano-occ itself answers the full grid)
CONFIG = get_config("nano-occ").replace(occ_coarse_ratio=2)


def blocky_scene(seed: int = 0) -> np.ndarray:
    """uint8 (128, 128, 16) labels constant on every 2 x 2 x 2 block: a wall (15) across the
    grid standing on a two-voxel road (11), the rest empty, a few blocks unknown (255).

    No corner of a class meets empty space along two axes at once: trilinear upsampling of
    one-hot logits erodes such corners (a fine voxel there weighs its own block 0.75 per axis,
    0.42 over three), so only scenes like this one come back exactly."""
    coarse = np.zeros((64, 64, 8), np.uint8)
    coarse[:, :, 0] = 11
    coarse[20:23, :, 1:] = 15
    coarse[np.random.default_rng(seed).integers(30, 64, 5), 5, 3] = 255
    return coarse.repeat(2, 0).repeat(2, 1).repeat(2, 2)


def test_training_labels_are_the_losses_reduction():
    fine = blocky_scene()
    fine[3, 4, 5] = 7  # one odd voxel in an empty block: no value twice -> 255
    expect = reduce_labels_2x2x2(torch.from_numpy(fine.astype(np.int64))).numpy()
    got = training_labels(fine, 2)
    assert got.dtype == np.uint8 and got.shape == (64, 64, 8)
    np.testing.assert_array_equal(got, expect)
    assert got[1, 2, 2] == 255


def test_a_perfect_coarse_fit_of_a_blocky_scene_is_the_scene():
    fine = blocky_scene()
    fit = coarse_fit_labels(training_labels(fine, 2), CONFIG.num_classes, 2)
    known = fine != 255
    np.testing.assert_array_equal(fit[known], fine[known])
    assert (fit[~known] == 0).all()  # 255 is read as empty


def test_a_small_box_loses_its_corners_to_the_upsampling():
    fine = blocky_scene()
    fine[80:86, 40:44, 8:10] = 4  # a 3 x 2 x 1-block box in empty space
    fit = coarse_fit_labels(training_labels(fine, 2), CONFIG.num_classes, 2)
    assert fit[82, 41, 8] == 4  # inside: along x and y it has box on both sides
    assert fit[80, 40, 8] == 0  # its corner voxel weighs the box 0.75 x 0.75 x 0.75 < 1/2
    assert ((fit == 4) & (fine != 4)).sum() == 0  # the box never grows


def test_a_one_voxel_layer_is_thickened_by_the_coarse_grid():
    fine = np.zeros((128, 128, 16), np.uint8)
    fine[:, :, 0] = 11  # a road one voxel thick: its blocks hold 4 of 8 values -> 11
    fit = coarse_fit_labels(training_labels(fine, 2), CONFIG.num_classes, 2)
    assert (fit[:, :, 0] == 11).all() and (fit[:, :, 1] == 11).all()
    assert (fit[:, :, 2:] == 0).all()


def test_evaluate_scores_the_training_grid_and_the_coarse_fit(monkeypatch):
    """A model whose coarse logits are the one-hot training labels scores 100% on the training
    grid, and its full-grid score equals the coarse-fit reference."""
    fine = np.zeros((128, 128, 16), np.uint8)
    fine[:, :, 0] = 11
    fine[40:46, 60:63, 1:4] = 4  # odd sizes: the coarse grid cannot hold it exactly
    target = training_labels(fine, 2)
    one_hot = np.eye(CONFIG.num_classes, dtype=np.float32)[np.where(target == 255, 0, target)]
    one_hot = np.moveaxis(one_hot, -1, 0)  # (17, 64, 64, 8)

    def perfect(model, points, return_coarse=False):
        fit = coarse_fit_labels(target, CONFIG.num_classes, 2)
        return (fit, one_hot) if return_coarse else fit

    monkeypatch.setattr("pointocc.evaluate.predict", perfect)
    frame = Frame("blocks", np.zeros((8, 5), np.float32), occupancy=fine)
    result = evaluate(PointOcc(CONFIG), [frame], coarse_fit=True)
    grid = result["training_grid"]
    assert grid["miou"] == 1.0 and grid["geometry_iou"] == 1.0
    assert result["coarse_fit"] == {k: result[k] for k in ("miou", "geometry_iou", "iou")}
    assert result["miou"] < 1.0  # the thin road and the odd box lose on the full grid


def test_nano_occ_is_trained_and_scored_on_its_full_grid():
    """nano-occ's head answers the full grid (occ_coarse_ratio 1): its training labels are the
    ground truth, a perfect fit is the scene (unknown read as empty), and the training grid's
    figures are the benchmark's."""
    config = get_config("nano-occ")
    assert config.occ_coarse_ratio == 1 and config.occ_coarse_size == config.occ_size
    fine = blocky_scene()
    fine[3, 4, 5] = 7  # the odd voxel a 2 x 2 x 2 reduction makes 255 is kept
    np.testing.assert_array_equal(training_labels(fine, 1), fine)
    fit = coarse_fit_labels(training_labels(fine, 1), config.num_classes, 1)
    np.testing.assert_array_equal(fit, np.where(fine == 255, 0, fine))
    torch.manual_seed(0)
    result = evaluate(PointOcc(config), [Frame("blocks", toy_sweep(2000, 3), occupancy=fine)])
    assert result["training_grid"] == {k: result[k] for k in ("miou", "geometry_iou", "iou")}


def test_evaluate_leaves_the_coarse_fit_out_unless_asked():
    torch.manual_seed(0)
    frame = Frame("empty", np.zeros((8, 5), np.float32), occupancy=blocky_scene())
    result = evaluate(PointOcc(CONFIG), [frame])
    assert "training_grid" in result and "coarse_fit" not in result
    assert 0 <= result["training_grid"]["geometry_iou"] <= 1


@pytest.mark.parametrize("fill", [0, 255])
def test_an_all_empty_or_unknown_scene_has_no_training_grid_miou(fill):
    fine = np.full((128, 128, 16), fill, np.uint8)
    frame = Frame("void", np.zeros((8, 5), np.float32), occupancy=fine)
    torch.manual_seed(0)
    result = evaluate(PointOcc(CONFIG), [frame])
    assert result["training_grid"]["miou"] is None  # no class in the ground truth


def test_the_run_figure_draws_the_training_grid_of_an_occupancy_run():
    pytest.importorskip("matplotlib")
    from pointocc.viz.plot import run_figure

    train = [{"iter": i, "loss": 1 / i, "ce": 1 / i, "lr": 1e-4, "grad_norm": 1} for i in (1, 2)]
    val = [{"iter": 2 * e, "epoch": e, "task": "occ", "miou": 0.1 * e, "geometry_iou": 0.5,
            "training_grid": {"miou": 0.3 * e, "geometry_iou": 0.6, "iou": {}},
            "iou": {"car": 0.1 * e}} for e in (1, 2)]  # fmt: skip
    miou_ax = run_figure(train, val).axes[2]
    lines = {line.get_label(): list(line.get_ydata()) for line in miou_ax.get_lines()}
    assert lines["mIoU, training grid"] == pytest.approx([30.0, 60.0])
    assert lines["mIoU"] == pytest.approx([10.0, 20.0])


def test_predict_runs_a_training_mode_model_in_eval_mode_and_restores_its_mode():
    """A checkpoint loads in training mode, where drop path is random: `predict` must not be."""
    torch.manual_seed(0)
    model = PointOcc(get_config("nano-seg")).train()
    points = toy_sweep(3000, seed=0)
    first, second = predict(model, points), predict(model, points)
    assert model.training
    reference = predict(model.eval(), points)
    np.testing.assert_array_equal(first, reference)
    np.testing.assert_array_equal(second, reference)


def test_seen_voxels_splits_occupied_voxels_by_the_points_that_hit_them():
    """benchmarks/seen_voxels.py: the ground truth as prediction is right everywhere, an empty
    prediction is empty everywhere, and the seen voxels are those holding an in-range point."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from seen_voxels import seen_mask, summary, tally

    from pointocc.data.sources import open_source

    config = get_config("nano-occ")
    source = open_source("synthetic:1", config, "val")
    frame = source[0]
    mask = seen_mask(frame.points, config)
    lo, hi = np.array(config.occ_range[:3]), np.array(config.occ_range[3:])
    xyz = frame.points[:, :3].astype(np.float64)
    xyz = xyz[np.all((xyz >= lo) & (xyz < hi), axis=1)]
    voxel = np.floor((xyz - lo) / ((hi - lo) / np.array(config.occ_size))).astype(int)
    expected = np.zeros(config.occ_size, bool)
    expected[tuple(voxel.T)] = True
    np.testing.assert_array_equal(mask, expected)
    occupied = (frame.occupancy != 0) & (frame.occupancy != 255)
    assert 0 < (mask & occupied).sum() < occupied.sum()
    right = summary(tally(source, config, lambda f: f.occupancy), config.class_names)
    empty = summary(tally(source, config, lambda f: np.zeros_like(f.occupancy)), config.class_names)
    for part in ("seen", "unseen"):
        assert right[part]["voxels"] == empty[part]["voxels"] > 0
        assert right[part]["right_class"] == 1.0 and right[part]["predicted_empty"] == 0.0
        assert empty[part]["right_class"] == 0.0 and empty[part]["predicted_empty"] == 1.0
    assert right["seen"]["voxels"] == (mask & occupied).sum()
