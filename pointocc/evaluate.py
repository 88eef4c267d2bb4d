"""Evaluation: confusion matrices summed over a source, then the benchmark's metrics.

Segmentation: nuScenes-lidarseg (17 x 17 over points, class 0 ignored, predictions in 1..16).
Occupancy: OpenOccupancy (argmax of the upsampled logits on the full grid, every voxel with
GT != 255 scored, geometry IoU of non-empty vs empty). Classes absent from the ground truth are
reported as absent (None), not as IoU 1.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch

from pointocc_runtime.config import NUSCENES16_CLASSES
from pointocc_runtime.pipeline import Pipeline, labels_from_logits
from pointocc_runtime.preprocess import prepare_points

from .metrics import ConfusionMatrix, lidarseg_metrics, openoccupancy_metrics, point_metrics
from .model import PointOcc, occupancy_labels


def predict(model: PointOcc, points: np.ndarray) -> np.ndarray:
    """uint8 labels: per point (seg, 1..16) or the dense occupancy grid (occ)."""
    config = model.config
    with torch.no_grad():
        prepared = prepare_points(points, config)
        if config.task == "seg":
            return labels_from_logits(model.point_logits(prepared).cpu().numpy(), "seg")
        coarse = model.occupancy_logits(model.tpv(prepared))
        return occupancy_labels(coarse.cpu(), config.occ_coarse_ratio).numpy()


def pipeline_predict(pipeline: Pipeline, points: np.ndarray) -> np.ndarray:
    """The same labels from an exported model directory's ONNX pipeline."""
    if pipeline.config.task == "seg":
        return pipeline.segment(points)
    return pipeline.occupancy(points)


def evaluate(
    model: PointOcc | Pipeline,
    source: Sequence,
    log: Callable[[str], None] = lambda s: None,
    on_frame: Callable[[Any, np.ndarray], None] | None = None,
) -> dict[str, Any]:
    """Metrics of the model (PyTorch, or an exported ONNX pipeline) on every frame of a source
    (see `pointocc.metrics`); `on_frame(frame, labels)` sees each frame and its prediction."""
    config = model.config
    onnx = isinstance(model, Pipeline)
    was_training = False if onnx else model.training
    if not onnx:
        model.eval()
    cm = ConfusionMatrix(config.num_classes)
    for i in range(len(source)):
        frame = source[i]
        pred = pipeline_predict(model, frame.points) if onnx else predict(model, frame.points)
        if config.task == "seg":
            if frame.point_labels is None:
                raise ValueError(f"frame {frame.name} has no point labels to evaluate against")
            cm.update(pred, frame.point_labels)
        else:
            if frame.occupancy is None:
                raise ValueError(f"frame {frame.name} has no occupancy labels to evaluate against")
            cm.update(pred, frame.occupancy, mask=frame.occupancy != 255)
        if on_frame is not None:
            on_frame(frame, pred)
        log(f"  eval {i + 1}/{len(source)}")
    if not onnx:
        model.train(was_training)
    if config.task == "occ":
        return openoccupancy_metrics(cm)
    if tuple(config.class_names) == NUSCENES16_CLASSES:
        return lidarseg_metrics(cm)
    return point_metrics(cm, config.class_names)


def eval_document(result: dict[str, Any], task: str) -> dict[str, Any]:
    """The `pointocc eval --json` document: {"task", "miou", "iou", "geometry_iou" (occ)}."""
    doc = {"task": task, "miou": result["miou"], "iou": result["iou"]}
    if task == "occ":
        doc["geometry_iou"] = result["geometry_iou"]
    return doc
