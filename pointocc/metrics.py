"""Benchmark metrics from one accumulated confusion matrix, in numpy only.

Every benchmark here is a confusion matrix summed over the whole evaluation set (never a mean of
per-frame scores), IoU_c = TP / (TP + FP + FN) per class, and a mean over a fixed class range:

=================  =========  ===============================  ===============================
benchmark          matrix     scored elements                  mIoU over
=================  =========  ===============================  ===============================
OpenOccupancy      17 x 17    voxels with GT != 255            1..16, + geometry IoU (!= 0)
nuScenes-lidarseg  17 x 17    points with GT != 0              1..16
Occ3D-nuScenes     18 x 18    voxels inside mask_camera        0..16 (17 = free excluded)
SemanticKITTI SSC  20 x 20    voxels with GT != 255, valid     1..19, + completion IoU (!= 0)
=================  =========  ===============================  ===============================

Absent classes (a decision). A class with no ground-truth element in the evaluated set
is *absent*: NaN in `ConfusionMatrix.iou`, None in the result dicts and their JSON, left out of
the mean, and listed under "absent". The original PointOcc code scored such a class IoU 1,
which inflates the mean on any subset. This holds whether or not the class was predicted: a
class that is only predicted (false positives, no ground truth) is absent too, and its
false-positive count is reported under "absent_predicted" so the false alarms stay visible.
(The nuScenes-lidarseg devkit and the Occ3D script would score such a class 0 and keep it in the
mean; on the full validation sets every class occurs in the ground truth, so the numbers agree
there.) With every class absent, "miou" is None.

This module must not import torch: `pointocc` and the deployment runtime are torch-free.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pointocc_runtime.config import NUSCENES16_CLASSES, SEMANTICKITTI_CLASSES

#: Occ3D-nuScenes labels: 0 = others, 1..16 = the nuScenes-lidarseg classes, 17 = free.
OCC3D_CLASSES = ("others", *NUSCENES16_CLASSES[1:], "free")

#: Label of unknown / noise voxels in OpenOccupancy and SemanticKITTI SSC ground truth.
IGNORE_255 = 255


class MetricsError(ValueError):
    """Inputs that do not fit a confusion matrix or a benchmark; the message says how to fix it."""


class ConfusionMatrix:
    """A (num_classes, num_classes) count matrix, rows = ground truth, columns = prediction.

    Accumulate over the whole evaluation set with `update`, merge shards with `merge` (or sum
    their `matrix` arrays), then read `iou` or pass it to a benchmark helper.

    Args:
        num_classes: number of labels, valid labels being 0..num_classes-1.
        ignore_index: ground-truth label left out of the matrix (e.g. 255), or None.
    """

    def __init__(self, num_classes: int, ignore_index: int | None = None):
        if num_classes < 1:
            raise MetricsError(f"num_classes must be >= 1, got {num_classes}")
        self.num_classes = int(num_classes)
        self.ignore_index = ignore_index
        self.matrix = np.zeros((num_classes, num_classes), dtype=np.int64)  # (gt, pred)

    @classmethod
    def from_array(cls, matrix: np.ndarray, ignore_index: int | None = None) -> ConfusionMatrix:
        """A ConfusionMatrix holding a copy of a saved (K, K) count matrix."""
        matrix = np.asarray(matrix)
        if matrix.ndim != 2 or matrix.shape[0] != matrix.shape[1]:
            raise MetricsError(f"a confusion matrix is square, got shape {matrix.shape}")
        cm = cls(matrix.shape[0], ignore_index)
        cm.matrix += matrix.astype(np.int64)
        return cm

    def update(self, pred: np.ndarray, target: np.ndarray, mask: np.ndarray | None = None) -> None:
        """Count one batch of elements (any shape, flattened).

        Args:
            pred: integer predicted labels, values in 0..num_classes-1.
            target: integer ground truth, same number of elements, values in 0..num_classes-1 or
                ``ignore_index``.
            mask: optional boolean array of the same number of elements; False elements are left
                out (e.g. Occ3D's mask_camera, or ~invalid for SemanticKITTI SSC).
        """
        pred, target = np.asarray(pred).reshape(-1), np.asarray(target).reshape(-1)
        if pred.shape != target.shape:
            raise MetricsError(
                f"pred has {pred.size} elements but target has {target.size}; pass the same grid"
            )
        for name, a in (("pred", pred), ("target", target)):
            if not np.issubdtype(a.dtype, np.integer):
                raise MetricsError(f"{name} must hold integer labels (argmax first), got {a.dtype}")
        keep = None
        if mask is not None:
            keep = np.asarray(mask).reshape(-1)
            if keep.shape != target.shape or keep.dtype != np.bool_:
                raise MetricsError(
                    f"mask must be boolean with {target.size} elements, got {keep.dtype} with "
                    f"{keep.size}"
                )
        if self.ignore_index is not None:
            valid = target != self.ignore_index
            keep = valid if keep is None else keep & valid
        if keep is not None:
            pred, target = pred[keep], target[keep]
        if pred.size == 0:
            return
        n = self.num_classes
        for name, a in (("pred", pred), ("target", target)):
            lo, hi = int(a.min()), int(a.max())
            if lo < 0 or hi >= n:
                raise MetricsError(
                    f"{name} labels must lie in 0..{n - 1}, found {lo}..{hi}"
                    + (
                        f"; set ignore_index={hi} if that label means unknown"
                        if name == "target"
                        else ""
                    )
                )
        # One bincount over the flat (gt, pred) index: O(N), no Python loop over classes.
        flat = target.astype(np.int64) * n + pred.astype(np.int64)
        self.matrix += np.bincount(flat, minlength=n * n).reshape(n, n)

    def merge(self, other: ConfusionMatrix) -> ConfusionMatrix:
        """Add another matrix of the same size (another shard of the set) in place."""
        if other.num_classes != self.num_classes:
            raise MetricsError(f"cannot merge {other.num_classes} into {self.num_classes} classes")
        self.matrix += other.matrix
        return self

    def reset(self) -> None:
        """Zero the counts."""
        self.matrix[:] = 0

    @property
    def total(self) -> int:
        """Number of elements counted."""
        return int(self.matrix.sum())

    def iou(self) -> np.ndarray:
        """float64 (num_classes,) IoU_c = TP / (TP + FP + FN); NaN for classes absent from the GT.

        A class absent from the ground truth is NaN even when it was predicted (see the module
        docstring); its false positives are in column c of `matrix`.
        """
        return _class_iou(self.matrix)


def _class_iou(matrix: np.ndarray) -> np.ndarray:
    """(K, K) counts -> (K,) IoU, NaN where the class has no ground-truth element."""
    matrix = matrix.astype(np.float64)
    tp = np.diag(matrix)
    gt = matrix.sum(1)  # TP + FN
    pred = matrix.sum(0)  # TP + FP
    iou = np.full(len(tp), np.nan)
    present = gt > 0
    # TP + FP + FN >= TP + FN > 0 for present classes: no division by zero.
    iou[present] = tp[present] / (gt + pred - tp)[present]
    return iou


def _binary(matrix: np.ndarray, empty: int) -> dict[str, float | None]:
    """(K, K) counts -> occupied (!= empty) vs empty: IoU, precision and recall of occupied."""
    occupied = np.arange(matrix.shape[0]) != empty
    tp = int(matrix[np.ix_(occupied, occupied)].sum())
    fp = int(matrix[empty, occupied].sum())
    fn = int(matrix[occupied, empty].sum())

    def ratio(num: int, den: int) -> float | None:
        return num / den if den > 0 else None

    # With no occupied ground truth the IoU is absent, as for a class (not 0 and not 1).
    return {
        "iou": ratio(tp, tp + fp + fn) if tp + fn > 0 else None,
        "precision": ratio(tp, tp + fp),
        "recall": ratio(tp, tp + fn),
    }


def _as_matrix(cm: ConfusionMatrix | np.ndarray, size: int, benchmark: str) -> np.ndarray:
    matrix = cm.matrix if isinstance(cm, ConfusionMatrix) else np.asarray(cm)
    if matrix.shape != (size, size):
        raise MetricsError(
            f"{benchmark} needs a {size} x {size} confusion matrix, got {matrix.shape}; build it "
            f"with ConfusionMatrix({size}, ...)"
        )
    return matrix.astype(np.int64)


def _summary(
    benchmark: str, matrix: np.ndarray, names: Sequence[str], scored: Sequence[int]
) -> dict[str, Any]:
    """The common part of every result: per-class IoU of the scored classes and their mean."""
    iou = _class_iou(matrix)
    predicted = matrix.sum(0)
    per_class = {names[c]: None if math.isnan(iou[c]) else float(iou[c]) for c in scored}
    present = [v for v in per_class.values() if v is not None]
    absent = [names[c] for c in scored if math.isnan(iou[c])]
    return {
        "benchmark": benchmark,
        "miou": float(np.mean(present)) if present else None,
        "iou": per_class,
        "num_classes_scored": len(present),
        "absent": absent,
        "absent_predicted": {
            names[c]: int(predicted[c]) for c in scored if math.isnan(iou[c]) and predicted[c] > 0
        },
        "num_elements": int(matrix.sum()),
        "class_names": list(names),
        "confusion_matrix": matrix.tolist(),
    }


def openoccupancy_metrics(cm: ConfusionMatrix | np.ndarray) -> dict[str, Any]:
    """OpenOccupancy-nuScenes: mIoU over classes 1..16 and geometry IoU.

    Build the matrix as ``ConfusionMatrix(17, ignore_index=255)`` and update it with the argmax
    of the 512 x 512 x 40 prediction against the ground truth of every frame: every voxel with
    GT != 255 is scored, empty voxels included, no visibility mask. The geometry IoU is the IoU
    of "occupied" (label != 0) collapsed from the same matrix.

    Returns:
        {"miou", "iou": {class: IoU or None}, "geometry_iou", "geometry_precision",
        "geometry_recall", "absent", "absent_predicted", "num_elements", ...}.
    """
    matrix = _as_matrix(cm, 17, "openoccupancy_metrics")
    result = _summary("openoccupancy", matrix, NUSCENES16_CLASSES, range(1, 17))
    geometry = _binary(matrix, empty=0)
    result.update({f"geometry_{k}": v for k, v in geometry.items()})
    return result


def lidarseg_metrics(cm: ConfusionMatrix | np.ndarray) -> dict[str, Any]:
    """nuScenes-lidarseg: mIoU over the classes 1..16 that occur in the ground truth.

    Build the matrix as ``ConfusionMatrix(17, ignore_index=0)`` over points. Points with GT 0
    (noise) are not scored (row 0 is zeroed here too, whatever the matrix held). A prediction of
    0 on a scored point counts as a miss (FN) of its class, as in the original evaluation; the
    devkit drops such predictions instead but requires submissions without them, so both agree
    on valid submissions.

    Returns:
        {"miou", "iou": {class: IoU or None}, "absent", "absent_predicted", ...}.
    """
    matrix = _as_matrix(cm, 17, "lidarseg_metrics").copy()
    matrix[0, :] = 0
    return _summary("nuscenes_lidarseg", matrix, NUSCENES16_CLASSES, range(1, 17))


def point_metrics(cm: ConfusionMatrix | np.ndarray, class_names: Sequence[str]) -> dict[str, Any]:
    """Per-point segmentation for any class set with 0 = ignored (e.g. SemanticKITTI's 19
    classes): the rules of `lidarseg_metrics`, over classes 1..C-1."""
    size = len(class_names)
    matrix = _as_matrix(cm, size, "point_metrics").copy()
    matrix[0, :] = 0
    return _summary("point_segmentation", matrix, tuple(class_names), range(1, size))


def occ3d_metrics(cm: ConfusionMatrix | np.ndarray) -> dict[str, Any]:
    """Occ3D-nuScenes: mIoU over labels 0..16 (0 = others), 17 = free not in the mean.

    Occ3D has 18 labels (0 others, 1..16 the lidarseg classes, 17 free). Build the matrix as
    ``ConfusionMatrix(18)`` and update it with ``mask=mask_camera`` (the standard protocol) or
    ``mask=mask_lidar`` (the LiDAR-only variant). Also reports the geometry IoU of occupied
    (0..16) vs free (17) and the IoU of free.

    Returns:
        {"miou", "iou": {class: IoU or None}, "free_iou", "geometry_iou", ...}.
    """
    matrix = _as_matrix(cm, 18, "occ3d_metrics")
    result = _summary("occ3d_nuscenes", matrix, OCC3D_CLASSES, range(0, 17))
    free = _class_iou(matrix)[17]
    result["free_iou"] = None if math.isnan(free) else float(free)
    result.update({f"geometry_{k}": v for k, v in _binary(matrix, empty=17).items()})
    return result


def semantickitti_ssc_metrics(cm: ConfusionMatrix | np.ndarray) -> dict[str, Any]:
    """SemanticKITTI semantic scene completion: mIoU over 1..19 and completion IoU.

    Build the matrix as ``ConfusionMatrix(20, ignore_index=255)`` and update it with
    ``mask=~invalid``: scored voxels have label != 255 and are not invalid. Completion IoU is
    the IoU of occupied (label != 0) collapsed from the same matrix, with its precision and
    recall.

    Returns:
        {"miou", "iou": {class: IoU or None}, "completion_iou", "completion_precision",
        "completion_recall", ...}.
    """
    matrix = _as_matrix(cm, 20, "semantickitti_ssc_metrics")
    result = _summary("semantickitti_ssc", matrix, SEMANTICKITTI_CLASSES, range(1, 20))
    result.update({f"completion_{k}": v for k, v in _binary(matrix, empty=0).items()})
    return result


def _percent(value: float | None) -> str:
    return "absent" if value is None else f"{100.0 * value:6.2f}"


#: Occupancy figures beside the benchmark's (`pointocc.evaluate`) and their names in tables.
GRID_LABELS = (("training_grid", "training grid"), ("coarse_fit", "perfect coarse fit"))


def format_table(result: dict[str, Any]) -> str:
    """A per-class table of a result dict, IoU in percent; print it.

    Absent classes show "absent" and the header says how many classes the mean is over.
    """
    extra = [f"geometry, {label}" for key, label in GRID_LABELS if key in result]
    width = max([len("class"), *(len(name) for name in [*result["iou"], *extra])]) + 2
    lines = [
        f"{result['benchmark']}: mIoU over {result['num_classes_scored']} of "
        f"{len(result['iou'])} classes ({len(result['absent'])} absent from the ground truth)",
        f"{'class':<{width}}IoU %",
        "-" * (width + 7),
    ]
    lines += [f"{name:<{width}}{_percent(v)}" for name, v in result["iou"].items()]
    lines.append("-" * (width + 7))
    lines.append(f"{'mIoU':<{width}}{_percent(result['miou'])}")
    for key in ("geometry_iou", "completion_iou", "free_iou"):
        if key in result:
            lines.append(f"{key.replace('_', ' '):<{width}}{_percent(result[key])}")
    for key, label in GRID_LABELS:
        if key in result:  # occupancy: the grid the head is trained on, and a reference
            grid = result[key]
            lines.append(f"{'mIoU, ' + label:<{width}}{_percent(grid['miou'])}")
            lines.append(f"{'geometry, ' + label:<{width}}{_percent(grid['geometry_iou'])}")
    for name, count in result.get("absent_predicted", {}).items():
        lines.append(f"note: {name} is absent from the ground truth but predicted {count} times")
    return "\n".join(lines)


def _jsonable(value: Any) -> Any:
    """numpy scalars and arrays -> Python; NaN -> None (JSON has no NaN)."""
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, np.ndarray)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return None if math.isnan(value) else float(value)
    return value


def save_json(result: dict[str, Any], path: str | os.PathLike) -> Path:
    """Write a result dict as JSON atomically: a temporary file beside ``path``, then os.replace.

    A reader never sees a half-written file, and an interrupted write leaves the old one intact.

    Returns:
        The path written.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps(_jsonable(result), indent=2, allow_nan=False) + "\n"
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            os.fchmod(f.fileno(), 0o644)  # mkstemp creates 0600; a results file is for sharing
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


__all__ = [
    "IGNORE_255",
    "OCC3D_CLASSES",
    "SEMANTICKITTI_CLASSES",
    "ConfusionMatrix",
    "MetricsError",
    "format_table",
    "lidarseg_metrics",
    "occ3d_metrics",
    "openoccupancy_metrics",
    "save_json",
    "semantickitti_ssc_metrics",
]
