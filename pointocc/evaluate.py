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
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch

from pointocc_runtime.config import NUSCENES16_CLASSES
from pointocc_runtime.pipeline import Pipeline, labels_from_logits
from pointocc_runtime.preprocess import prepare_points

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
    config = model.config
    was_training = model.training
    model.eval()
    try:
        with torch.no_grad():
            prepared = prepare_points(points, config)
            if config.task == "seg":
                return labels_from_logits(model.point_logits(prepared).cpu().numpy(), "seg")
            coarse = model.occupancy_logits(model.tpv(prepared)).cpu()
            labels = occupancy_labels(coarse, config.occ_coarse_ratio).numpy()
            return (labels, coarse.numpy()) if return_coarse else labels
    finally:
        model.train(was_training)


def pipeline_predict(pipeline: Pipeline, points: np.ndarray, return_coarse: bool = False):
    """The same labels from an exported model directory's ONNX pipeline."""
    if pipeline.config.task == "seg":
        return pipeline.segment(points)
    return pipeline.occupancy(points, return_coarse=return_coarse)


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


def evaluate(
    model: PointOcc | Pipeline,
    source: Sequence,
    log: Callable[[str], None] = lambda s: None,
    on_frame: Callable[[Any, np.ndarray], None] | None = None,
    coarse_fit: bool = False,
) -> dict[str, Any]:
    """Metrics of the model (PyTorch, or an exported ONNX pipeline) on every frame of a source
    (see `pointocc.metrics`); `on_frame(frame, labels)` sees each frame and its prediction.

    Occupancy results also hold "training_grid" and, with `coarse_fit`, "coarse_fit" (see the
    module docstring)."""
    config = model.config
    onnx = isinstance(model, Pipeline)
    occ = config.task == "occ"
    run = pipeline_predict if onnx else predict
    cm = ConfusionMatrix(config.num_classes)
    if occ:
        cm_train, cm_fit = ConfusionMatrix(config.num_classes), ConfusionMatrix(config.num_classes)
    for i in range(len(source)):
        frame = source[i]
        if occ and frame.occupancy is None:
            raise ValueError(f"frame {frame.name} has no occupancy labels to evaluate against")
        if config.task == "seg" and frame.point_labels is None:
            raise ValueError(f"frame {frame.name} has no point labels to evaluate against")
        if occ:
            pred, coarse = run(model, frame.points, return_coarse=True)
            known = frame.occupancy != 255
            cm.update(pred, frame.occupancy, mask=known)
            target = training_labels(frame.occupancy, config.occ_coarse_ratio)
            cm_train.update(coarse.argmax(0).astype(np.uint8), target, mask=target != 255)
            if coarse_fit:
                fit = coarse_fit_labels(target, config.num_classes, config.occ_coarse_ratio)
                cm_fit.update(fit, frame.occupancy, mask=known)
        else:
            pred = run(model, frame.points)
            cm.update(pred, frame.point_labels)
        if on_frame is not None:
            on_frame(frame, pred)
        log(f"  eval {i + 1}/{len(source)}")
    if occ:
        result = openoccupancy_metrics(cm)
        result["training_grid"] = _grid_summary(openoccupancy_metrics(cm_train))
        if coarse_fit:
            result["coarse_fit"] = _grid_summary(openoccupancy_metrics(cm_fit))
        return result
    if tuple(config.class_names) == NUSCENES16_CLASSES:
        return lidarseg_metrics(cm)
    return point_metrics(cm, config.class_names)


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
