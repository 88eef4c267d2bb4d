"""Metrics against per-class TP / FP / FN loops, and the absent-class decision.

The references count with Python loops over the elements; the module counts with one bincount.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from pointocc.metrics import (
    OCC3D_CLASSES,
    SEMANTICKITTI_CLASSES,
    ConfusionMatrix,
    MetricsError,
    format_table,
    lidarseg_metrics,
    occ3d_metrics,
    openoccupancy_metrics,
    save_json,
    semantickitti_ssc_metrics,
)
from pointocc_runtime.config import NUSCENES16_CLASSES


def reference_counts(pred, target, classes, keep):
    """Per class: (TP, FP, FN) over the kept elements, by a loop."""
    counts = {c: [0, 0, 0] for c in classes}
    for p, t, k in zip(pred.reshape(-1), target.reshape(-1), keep.reshape(-1)):
        if not k:
            continue
        for c in classes:
            if p == c and t == c:
                counts[c][0] += 1
            elif p == c:
                counts[c][1] += 1
            elif t == c:
                counts[c][2] += 1
    return counts


def reference_iou(counts, c):
    """IoU, or None when the class has no ground truth (TP + FN = 0)."""
    tp, fp, fn = counts[c]
    return None if tp + fn == 0 else tp / (tp + fp + fn)


def reference_mean(values):
    present = [v for v in values if v is not None]
    return sum(present) / len(present) if present else None


def assert_close(got, want, tol=1e-12):
    if want is None:
        assert got is None
    else:
        assert got is not None and abs(got - want) < tol


# ---------------------------------------------------------------------------------------------
# ConfusionMatrix
# ---------------------------------------------------------------------------------------------


def test_update_matches_loop_counts():
    rng = np.random.default_rng(0)
    cm = ConfusionMatrix(5, ignore_index=255)
    want = np.zeros((5, 5), np.int64)
    for _ in range(3):  # several updates accumulate
        pred = rng.integers(0, 5, (4, 6, 3))
        target = rng.choice([0, 1, 2, 3, 4, 255], (4, 6, 3))
        mask = rng.random((4, 6, 3)) > 0.3
        cm.update(pred, target, mask)
        for p, t, k in zip(pred.reshape(-1), target.reshape(-1), mask.reshape(-1)):
            if k and t != 255:
                want[t, p] += 1
    assert np.array_equal(cm.matrix, want)
    assert cm.total == want.sum()
    other = ConfusionMatrix.from_array(want)
    assert np.array_equal(cm.merge(other).matrix, 2 * want)


def test_iou_matches_loops_and_absent_classes_are_nan():
    rng = np.random.default_rng(1)
    target = rng.choice([0, 1, 2], 200)  # classes 3 and 4 absent from the GT
    pred = rng.choice([0, 1, 2, 3], 200)  # class 3 predicted (false positives only)
    cm = ConfusionMatrix(5)
    cm.update(pred, target)
    counts = reference_counts(pred, target, range(5), np.ones(200, bool))
    iou = cm.iou()
    for c in range(5):
        want = reference_iou(counts, c)
        assert (math.isnan(iou[c]) and want is None) or abs(iou[c] - want) < 1e-12
    assert math.isnan(iou[3]) and counts[3][1] > 0  # predicted but absent: still absent


def test_update_rejects_bad_input():
    cm = ConfusionMatrix(3)
    with pytest.raises(MetricsError, match="ignore_index=255"):
        cm.update(np.array([0, 1]), np.array([0, 255]))
    with pytest.raises(MetricsError, match="pred labels"):
        cm.update(np.array([0, 3]), np.array([0, 1]))
    with pytest.raises(MetricsError, match="argmax"):
        cm.update(np.array([0.0, 1.0]), np.array([0, 1]))
    with pytest.raises(MetricsError, match="elements"):
        cm.update(np.array([0, 1, 2]), np.array([0, 1]))
    with pytest.raises(MetricsError, match="boolean"):
        cm.update(np.array([0, 1]), np.array([0, 1]), mask=np.array([1, 0]))


# ---------------------------------------------------------------------------------------------
# Benchmarks
# ---------------------------------------------------------------------------------------------


def test_openoccupancy_against_loops():
    rng = np.random.default_rng(2)
    gt_values = [0, 0, 0, 1, 4, 11, 15, 16, 255]  # most classes absent
    target = rng.choice(gt_values, (2, 10, 10, 4))
    pred = rng.choice([0, 0, 1, 2, 4, 11, 15, 16], target.shape)  # 2 predicted, absent from GT
    cm = ConfusionMatrix(17, ignore_index=255)
    for n in range(2):  # summed over the frames of the set
        cm.update(pred[n], target[n])
    result = openoccupancy_metrics(cm)
    keep = target != 255
    counts = reference_counts(pred, target, range(17), keep)
    want = {NUSCENES16_CLASSES[c]: reference_iou(counts, c) for c in range(1, 17)}
    for name, value in want.items():
        assert_close(result["iou"][name], value)
    assert_close(result["miou"], reference_mean(want.values()))
    assert result["num_classes_scored"] == 5
    assert "bicycle" in result["absent"] and result["absent_predicted"]["bicycle"] > 0
    assert result["num_elements"] == keep.sum()
    # Geometry: occupied (1..16) vs empty (0) over the same voxels.
    occ_t, occ_p = (target != 0)[keep], (pred != 0)[keep]
    tp, fp, fn = (occ_t & occ_p).sum(), (~occ_t & occ_p).sum(), (occ_t & ~occ_p).sum()
    assert_close(result["geometry_iou"], tp / (tp + fp + fn))
    assert_close(result["geometry_precision"], tp / (tp + fp))
    assert_close(result["geometry_recall"], tp / (tp + fn))


def test_perfect_prediction_scores_one_and_absent_are_excluded():
    target = np.array([0, 0, 1, 1, 4, 16, 255, 255])
    cm = ConfusionMatrix(17, ignore_index=255)
    cm.update(np.where(target == 255, 7, target), target)  # predictions on 255 do not count
    result = openoccupancy_metrics(cm)
    assert result["miou"] == 1.0 and result["geometry_iou"] == 1.0
    assert [k for k, v in result["iou"].items() if v is not None] == [
        "barrier",
        "car",
        "vegetation",
    ]
    assert len(result["absent"]) == 13 and result["absent_predicted"] == {}
    # Nothing scored at all: no mean rather than 0 or 1.
    empty = openoccupancy_metrics(ConfusionMatrix(17))
    assert empty["miou"] is None and empty["geometry_iou"] is None


def test_lidarseg_ignores_noise_rows_and_counts_noise_predictions_as_misses():
    rng = np.random.default_rng(3)
    target = rng.choice([0, 1, 4, 7, 11, 16], 300)
    pred = rng.choice([0, 1, 4, 7, 9, 11], 300)  # pred 0 on a scored point = a miss
    cm = ConfusionMatrix(17, ignore_index=0)
    cm.update(pred, target)
    result = lidarseg_metrics(cm)
    counts = reference_counts(pred, target, range(17), target != 0)
    want = {NUSCENES16_CLASSES[c]: reference_iou(counts, c) for c in range(1, 17)}
    for name, value in want.items():
        assert_close(result["iou"][name], value)
    assert_close(result["miou"], reference_mean(want.values()))
    assert result["iou"]["vegetation"] is not None and result["iou"]["trailer"] is None
    # A matrix built without ignore_index gives the same result: row 0 is dropped here.
    full = ConfusionMatrix(17)
    full.update(pred, target)
    assert lidarseg_metrics(full)["iou"] == result["iou"]


def test_occ3d_mask_and_class_range():
    rng = np.random.default_rng(4)
    target = rng.choice([0, 3, 4, 11, 17, 17, 17], (8, 8, 4))
    pred = rng.choice([0, 3, 4, 11, 15, 17], target.shape)
    mask = rng.random(target.shape) > 0.4
    cm = ConfusionMatrix(18)
    cm.update(pred, target, mask=mask)
    result = occ3d_metrics(cm)
    counts = reference_counts(pred, target, range(18), mask)
    want = {OCC3D_CLASSES[c]: reference_iou(counts, c) for c in range(17)}
    assert list(result["iou"]) == list(OCC3D_CLASSES[:17])  # free is not a scored class
    for name, value in want.items():
        assert_close(result["iou"][name], value)
    assert_close(result["miou"], reference_mean(want.values()))
    assert result["iou"]["others"] is not None
    assert_close(result["free_iou"], reference_iou(counts, 17))
    assert result["num_elements"] == mask.sum()


def test_semantickitti_ssc():
    rng = np.random.default_rng(5)
    target = rng.choice([0, 0, 1, 9, 13, 15, 19, 255], (6, 6, 4))
    pred = rng.choice([0, 1, 9, 13, 15, 18], target.shape)
    invalid = rng.random(target.shape) > 0.8
    cm = ConfusionMatrix(20, ignore_index=255)
    cm.update(pred, target, mask=~invalid)
    result = semantickitti_ssc_metrics(cm)
    keep = (target != 255) & ~invalid
    counts = reference_counts(pred, target, range(20), keep)
    want = {SEMANTICKITTI_CLASSES[c]: reference_iou(counts, c) for c in range(1, 20)}
    assert len(result["iou"]) == 19 and "unlabeled" not in result["iou"]
    for name, value in want.items():
        assert_close(result["iou"][name], value)
    assert_close(result["miou"], reference_mean(want.values()))
    occ_t, occ_p = (target != 0)[keep], (pred != 0)[keep]
    tp, fp, fn = (occ_t & occ_p).sum(), (~occ_t & occ_p).sum(), (occ_t & ~occ_p).sum()
    assert_close(result["completion_iou"], tp / (tp + fp + fn))
    assert result["absent_predicted"] == {"pole": int((pred[keep] == 18).sum())}


def test_wrong_matrix_size_is_refused():
    with pytest.raises(MetricsError, match="ConfusionMatrix\\(20"):
        semantickitti_ssc_metrics(ConfusionMatrix(17))


# ---------------------------------------------------------------------------------------------
# Reporting
# ---------------------------------------------------------------------------------------------


def small_result():
    target = np.array([0, 1, 1, 4, 4, 4])
    pred = np.array([0, 1, 4, 4, 4, 2])
    cm = ConfusionMatrix(17, ignore_index=255)
    cm.update(pred, target)
    return openoccupancy_metrics(cm)


def test_format_table():
    result = small_result()
    table = format_table(result)
    lines = table.splitlines()
    assert "mIoU over 2 of 16 classes (14 absent" in lines[0]
    assert any(line.split() == ["barrier", "50.00"] for line in lines)
    assert any(line.split() == ["car", "50.00"] for line in lines)
    assert any(line.split() == ["bus", "absent"] for line in lines)
    assert any(line.split() == ["mIoU", "50.00"] for line in lines)
    assert "bicycle is absent from the ground truth but predicted 1 times" in table


def test_save_json_atomic_round_trip(tmp_path):
    path = tmp_path / "out" / "metrics.json"
    path.parent.mkdir()
    path.write_text("old")
    result = small_result()
    result["extra"] = {"nan": float("nan"), "np": np.float32(0.5), "arr": np.arange(2)}
    assert save_json(result, path) == path
    loaded = json.loads(path.read_text())
    assert loaded["iou"]["bus"] is None and loaded["iou"]["car"] == 0.5
    assert loaded["extra"] == {"nan": None, "np": 0.5, "arr": [0, 1]}
    assert loaded["confusion_matrix"][4][4] == 2
    assert [p.name for p in path.parent.iterdir()] == ["metrics.json"]  # no temporary left
    # A result that cannot be written leaves the previous file untouched and no temporary.
    with pytest.raises(TypeError):
        save_json({"bad": object()}, path)
    assert json.loads(path.read_text()) == loaded
    assert [p.name for p in path.parent.iterdir()] == ["metrics.json"]


def test_metrics_does_not_import_torch():
    code = "import sys, pointocc.metrics; assert 'torch' not in sys.modules, 'torch imported'"
    subprocess.run([sys.executable, "-c", code], check=True)
