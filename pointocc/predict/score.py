"""Scores from a run's outputs: `pointocc eval --predictions DIR` and `--compare DIR2`.

`score_predictions` feeds each frame's stored labels to the same `Scorer` that `pointocc eval
--model` feeds the pipeline's labels, so predicting then scoring gives that command's numbers
bit for bit. Each frame's prediction must be of this very input: the source's points are hashed
and matched to the manifest's record, so stale or missing outputs are named, not scored.

`compare_predictions` scores one deployment against another over every frame both predicted
(of the same inputs): the agreement of their labels and the per-class IoU of the first taken
against the second as reference, with the frames they agree on least.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..metrics import ConfusionMatrix
from . import manifest as manifests
from .outputs import PredictionError, input_identity, read_prediction

#: Frames listed as the least in agreement.
WORST = 5


def score_predictions(
    folder: str | Path,
    source: Sequence,
    coarse_fit: bool = False,
    log: Callable[[str], None] = lambda s: None,
) -> dict[str, Any]:
    """The metrics of `pointocc eval` from the predictions in `folder`, frame by frame of
    `source` (opened with the run's config: `manifest.read(folder).config`)."""
    from ..evaluate import Scorer  # torch: the training-grid target of occupancy

    held = manifests.read(folder)
    records = held.by_name()
    scorer = Scorer(held.config, coarse_fit)
    for i in range(len(source)):
        frame = source[i]
        scorer.check(frame)
        record = _record_of(held, records, frame)
        prediction = read_prediction(held.folder, record["output"], held.task)
        if held.task == "seg":
            scorer.add(frame, prediction)
        else:
            scorer.add(frame, *prediction)
        log(f"  eval {i + 1}/{len(source)}")
    return scorer.result()


def _record_of(held: manifests.Manifest, records: dict, frame) -> dict:
    record = records.get(frame.name)
    rerun = f"run `pointocc predict` with --out {held.folder} again to complete it"
    if record is None:
        failed = [r for r in held.failed().values() if r.get("name") == frame.name]
        why = f"it failed: {failed[-1]['error']}" if failed else "it has no prediction"
        raise PredictionError(f"frame {frame.name}: {why}; {rerun}")
    if record["input_sha256"] != input_identity(frame.points):
        raise PredictionError(
            f"frame {frame.name}: its input changed since it was predicted; {rerun}"
        )
    return record


def compare_predictions(first: str | Path, second: str | Path) -> dict[str, Any]:
    """{"frames", "elements", "agreement" (fraction of equal labels), "changed", "iou" {class:
    IoU of `first` against `second`, None where `second` has none}, "miou", "worst" [{name,
    agreement}], "only_first", "only_second" (frame counts predicted by one run only)}."""
    a, b = manifests.read(first), manifests.read(second)
    if a.task != b.task or a.config.class_names != b.config.class_names:
        raise PredictionError(
            f"{a.folder} ({a.config.name}, {a.task}) and {b.folder} ({b.config.name}, {b.task}) "
            "predict different things: compare deployments of the same model"
        )
    if a.task == "occ" and a.config.occ_size != b.config.occ_size:
        raise PredictionError(
            f"{a.folder} and {b.folder} predict different grids "
            f"({a.config.occ_size} and {b.config.occ_size})"
        )
    ra, rb = a.by_name(), b.by_name()
    common = sorted(set(ra) & set(rb))
    if not common:
        raise PredictionError(f"{a.folder} and {b.folder} have no predicted frame in common")
    cm = ConfusionMatrix(a.config.num_classes)
    agreements = []
    for name in common:
        if ra[name]["input_sha256"] != rb[name]["input_sha256"]:
            raise PredictionError(
                f"frame {name} was predicted from different inputs in {a.folder} and {b.folder}"
            )
        la, lb = (np.asarray(_labels(run, rec[name], run.task)) for run, rec in ((a, ra), (b, rb)))
        cm.update(la, lb)
        agreements.append((float(np.mean(la == lb)) if la.size else 1.0, name))
    matrix = cm.matrix
    total = int(matrix.sum())
    iou = cm.iou()
    names = a.config.class_names
    present = ~np.isnan(iou)
    return {
        "frames": len(common),
        "elements": total,
        "agreement": float(np.trace(matrix) / total) if total else 1.0,
        "changed": total - int(np.trace(matrix)),
        "iou": {n: (None if np.isnan(v) else float(v)) for n, v in zip(names, iou)},
        "miou": float(iou[present].mean()) if present.any() else None,
        "worst": [{"name": n, "agreement": v} for v, n in sorted(agreements)[:WORST]],
        "only_first": len(set(ra) - set(rb)),
        "only_second": len(set(rb) - set(ra)),
    }


def _labels(run: manifests.Manifest, record: dict, task: str) -> np.ndarray:
    prediction = read_prediction(run.folder, record["output"], task)
    return prediction if task == "seg" else prediction[0]


def format_comparison(doc: dict[str, Any], first: str, second: str) -> str:
    lines = [
        f"{first} against {second}: {doc['frames']} frames, {doc['elements']:,} labels",
        f"  agreement {100 * doc['agreement']:.4f}% ({doc['changed']:,} labels differ)",
    ]
    if doc["only_first"] or doc["only_second"]:
        lines.append(
            f"  frames predicted by one run only: {doc['only_first']} (first), "
            f"{doc['only_second']} (second)"
        )
    lines.append("  per-class IoU of the first against the second:")
    for name, value in doc["iou"].items():
        lines.append(f"    {name:<22} {'-' if value is None else f'{100 * value:.2f}'}")
    lines.append(
        "  least agreement: "
        + ", ".join(f"{w['name']} {100 * w['agreement']:.2f}%" for w in doc["worst"])
    )
    return "\n".join(lines)
