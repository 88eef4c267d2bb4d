"""Evaluation: confusion matrices summed over a source, then the benchmark's metrics.

Segmentation: nuScenes-lidarseg (17 x 17 over points, class 0 ignored, predictions in 1..16).
Occupancy: OpenOccupancy (argmax of the upsampled logits on the full grid, every voxel with
GT != 255 scored, geometry IoU of non-empty vs empty). Classes absent from the ground truth are
reported as absent (None), not as IoU 1.

Occupancy also reports two figures beside the benchmark's (under "training_grid" and, when
asked, "coarse_fit"):

- training_grid: the same metrics on the grid the head is trained on (coarsened by
  occ_coarse_ratio), the argmax of the coarse logits against `training_target` of the ground
  truth (its 2 x 2 x 2 reduction at ratio 2). This is what the loss fits, so it is the measure
  of an overfit. At ratio 1 (nano-occ) it is the benchmark's grid itself.
- coarse_fit: the benchmark's metrics of a model whose coarse logits are exactly the one-hot
  training labels (255 read as empty), upsampled like a prediction. The full-grid score a
  perfect fit of the training target gets; thin structures (a one-voxel road) lose to the
  2 x 2 x 2 coarsening, so on small grids it is far below 100%. It is a reference, not a strict
  bound: smooth logits can place a boundary inside a coarse voxel. At ratio 1 it is 100%.

Test-time augmentation (`views` > 1, `pointocc eval --tta N`; not the original's evaluation):
the sweep is also run under the first N of the 8 symmetries of the grid (1: as it is; 2: and x
negated; 4: every flip of x and y; 8: each also with x and y swapped), each view's logits are
mapped back (per point, or the coarse grid's axes undone) and their mean gives the labels.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from functools import partial
from typing import Any

import numpy as np
import torch

from pointocc_runtime.config import NUSCENES16_CLASSES
from pointocc_runtime.labels import check_finite, labels_from_logits
from pointocc_runtime.pipeline import Pipeline
from pointocc_runtime.preprocess import prepare_points

from .data.augment import (
    check_occupancy_symmetric,
    grid_symmetry_points,
    undo_grid_symmetry,
)
from .losses import training_target
from .metrics import (
    GRID_LABELS,
    ConfusionMatrix,
    lidarseg_metrics,
    openoccupancy_metrics,
    point_metrics,
)
from .model import PointOcc, occupancy_labels


def predict(model: PointOcc, points: np.ndarray, return_coarse: bool = False):
    """uint8 labels: per point (seg, 1..16) or the dense occupancy grid (occ); for occ with
    `return_coarse`, also the coarse logits (classes, X/r, Y/r, Z/r) as numpy. The model runs in
    eval mode (no drop path), whatever its mode, which is restored after."""
    was_training = model.training
    try:
        logits = _logits(model, points)
    finally:
        model.train(was_training)
    if model.config.task == "seg":
        return labels_from_logits(logits, "seg")
    labels = occupancy_labels(torch.from_numpy(logits), model.config.occ_coarse_ratio).numpy()
    return (labels, logits) if return_coarse else labels


def pipeline_predict(pipeline: Pipeline, points: np.ndarray, return_coarse: bool = False):
    """The same labels from an exported model directory's ONNX pipeline."""
    if pipeline.config.task == "seg":
        return pipeline.segment(points)
    return pipeline.occupancy(points, return_coarse=return_coarse)


#: `pointocc eval --tta` view counts: the first N grid symmetries (`grid_symmetry_points`).
TTA_VIEWS = (1, 2, 4, 8)


def check_views(views: int, config) -> None:
    """Raise unless `views` is a TTA view count that applies to the config."""
    if views not in TTA_VIEWS:
        raise ValueError(f"--tta takes one of {TTA_VIEWS} views, got {views}")
    if views > 1 and config.task == "occ":
        check_occupancy_symmetric(config.occ_size, config.occ_range)


def _logits(model: PointOcc | Pipeline, points: np.ndarray) -> np.ndarray:
    """Per-point logits (N, classes) (seg; NaN rows for points the pipeline drops) or coarse
    occupancy logits (classes, X/r, Y/r, Z/r) (occ), as float32 numpy."""
    if isinstance(model, Pipeline):
        if model.config.task == "seg":
            return model.segment(points, return_logits=True)[1]
        return model.occupancy_logits(points)
    model.eval()
    with torch.no_grad():
        prepared = prepare_points(points, model.config)
        if model.config.task == "seg":
            return model.point_logits(prepared).cpu().numpy()
        return model.occupancy_logits(model.tpv(prepared)).cpu().numpy()


def mean_view_logits(model: PointOcc | Pipeline, points: np.ndarray, views: int) -> np.ndarray:
    """The mean logits over the first `views` grid symmetries of the sweep, each mapped back to
    the sweep's own frame: per point (N, classes) (seg; NaN rows for points the pipeline drops)
    or coarse (classes, X/r, Y/r, Z/r) (occ)."""
    was_training = not isinstance(model, Pipeline) and model.training
    try:
        mean = None
        for k in range(views):
            logits = _logits(model, grid_symmetry_points(points, k))
            if model.config.task == "occ":
                logits = undo_grid_symmetry(logits, k, first=1)
            mean = logits / views if mean is None else mean + logits / views
    finally:
        if was_training:
            model.train()
    return np.ascontiguousarray(mean, dtype=np.float32)


def predict_views(
    model: PointOcc | Pipeline, points: np.ndarray, views: int, return_coarse: bool = False
):
    """The labels of `mean_view_logits`: per point uint8 [N] (seg; 0 for points the pipeline
    drops) or the occupancy grid uint8 (X, Y, Z), with `return_coarse` also the mean coarse
    logits (occ)."""
    mean = mean_view_logits(model, points, views)
    if model.config.task == "seg":
        labels = np.zeros(len(mean), np.uint8)
        kept = np.isfinite(mean).all(axis=1)
        labels[kept] = labels_from_logits(mean[kept], "seg")
        return labels
    check_finite(mean, "coarse voxels", axis=0)
    labels = occupancy_labels(torch.from_numpy(mean), model.config.occ_coarse_ratio).numpy()
    return (labels, mean) if return_coarse else labels


def training_labels(occupancy: np.ndarray, ratio: int) -> np.ndarray:
    """Full-grid occupancy labels uint8 (X, Y, Z) -> the head's training labels uint8
    (X/r, Y/r, Z/r) for a config's occ_coarse_ratio r: `training_target`, 255 = ignored."""
    fine = torch.from_numpy(occupancy.astype(np.int64))
    return training_target(fine, ratio).numpy().astype(np.uint8)


def coarse_fit_labels(coarse_labels: np.ndarray, num_classes: int, ratio: int) -> np.ndarray:
    """The full-grid labels of one-hot coarse logits of `coarse_labels` (255 read as empty),
    upsampled as a prediction is: what a perfect fit of the training target scores."""
    target = torch.from_numpy(np.where(coarse_labels == 255, 0, coarse_labels).astype(np.int64))
    one_hot = torch.zeros(num_classes, *target.shape)
    one_hot.scatter_(0, target[None], 1.0)
    return occupancy_labels(one_hot, ratio).numpy()


class Scorer:
    """The benchmark's confusion matrices, summed one frame's prediction at a time: what
    `evaluate` and the scoring of `pointocc predict`'s outputs (`pointocc.predict.score`) share,
    so the two give the same numbers for the same labels."""

    def __init__(self, config, coarse_fit: bool = False):
        self.config, self.coarse_fit = config, coarse_fit
        self.occ = config.task == "occ"
        self.cm = ConfusionMatrix(config.num_classes)
        self.cm_train = ConfusionMatrix(config.num_classes)
        self.cm_fit = ConfusionMatrix(config.num_classes)

    def add(self, frame, pred: np.ndarray, coarse_argmax: np.ndarray | None = None) -> None:
        """One frame: seg labels uint8 [N], or occ's full-grid labels uint8 (X, Y, Z) and the
        argmax of the coarse logits uint8 (X/r, Y/r, Z/r) (None at ratio 1: the labels)."""
        config = self.config
        self.check(frame)
        if not self.occ:
            self.cm.update(pred, frame.point_labels)
            return
        known = frame.occupancy != 255
        self.cm.update(pred, frame.occupancy, mask=known)
        target = training_labels(frame.occupancy, config.occ_coarse_ratio)
        coarse = pred if coarse_argmax is None else coarse_argmax
        self.cm_train.update(coarse, target, mask=target != 255)
        if self.coarse_fit:
            fit = coarse_fit_labels(target, config.num_classes, config.occ_coarse_ratio)
            self.cm_fit.update(fit, frame.occupancy, mask=known)

    def check(self, frame) -> None:
        """Raise unless the frame has the ground truth this task scores against."""
        if self.occ and frame.occupancy is None:
            raise ValueError(f"frame {frame.name} has no occupancy labels to evaluate against")
        if not self.occ and frame.point_labels is None:
            raise ValueError(f"frame {frame.name} has no point labels to evaluate against")

    def result(self) -> dict[str, Any]:
        if self.occ:
            result = openoccupancy_metrics(self.cm)
            result["training_grid"] = _grid_summary(openoccupancy_metrics(self.cm_train))
            if self.coarse_fit:
                result["coarse_fit"] = _grid_summary(openoccupancy_metrics(self.cm_fit))
            return result
        if tuple(self.config.class_names) == NUSCENES16_CLASSES:
            return lidarseg_metrics(self.cm)
        return point_metrics(self.cm, self.config.class_names)


def evaluate(
    model: PointOcc | Pipeline,
    source: Sequence,
    log: Callable[[str], None] = lambda s: None,
    on_frame: Callable[[Any, np.ndarray], None] | None = None,
    coarse_fit: bool = False,
    views: int = 1,
) -> dict[str, Any]:
    """Metrics of the model (PyTorch, or an exported ONNX pipeline) on every frame of a source
    (see `pointocc.metrics`); `on_frame(frame, labels)` sees each frame and its prediction;
    `views` > 1 averages the logits over that many grid symmetries of each sweep.

    Occupancy results also hold "training_grid" and, with `coarse_fit`, "coarse_fit" (see the
    module docstring)."""
    config = model.config
    check_views(views, config)
    run = pipeline_predict if isinstance(model, Pipeline) else predict
    if views > 1:
        run = partial(predict_views, views=views)
    scorer = Scorer(config, coarse_fit)
    for i in range(len(source)):
        frame = source[i]
        scorer.check(frame)  # before the work of a prediction
        if config.task == "occ":
            pred, coarse = run(model, frame.points, return_coarse=True)
            scorer.add(frame, pred, coarse.argmax(0).astype(np.uint8))
        else:
            pred = run(model, frame.points)
            scorer.add(frame, pred)
        if on_frame is not None:
            on_frame(frame, pred)
        log(f"  eval {i + 1}/{len(source)}")
    return scorer.result()


def _grid_summary(result: dict[str, Any]) -> dict[str, Any]:
    return {k: result[k] for k in ("miou", "geometry_iou", "iou")}


def eval_document(result: dict[str, Any], task: str) -> dict[str, Any]:
    """The `pointocc eval --json` document: {"task", "miou", "iou"}, for occ also
    "geometry_iou" and "training_grid" ({"miou", "geometry_iou", "iou"}; "coarse_fit" too when
    evaluated)."""
    doc = {"task": task, "miou": result["miou"], "iou": result["iou"]}
    if task == "occ":
        doc["geometry_iou"] = result["geometry_iou"]
        for key, _ in GRID_LABELS:
            if key in result:
                doc[key] = result[key]
    return doc
