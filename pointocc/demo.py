"""`pointocc demo`: the PyTorch model end to end on a generated sweep, with shapes and timings."""

from __future__ import annotations

import resource
import sys
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from pointocc_runtime.config import PLANES, PointOccConfig
from pointocc_runtime.preprocess import prepare_points
from pointocc_runtime.synthetic import toy_sweep

from .info import DEFAULT_POINTS, parameter_counts
from .model import PointOcc, load_checkpoint, occupancy_labels, projector_inputs


def run_demo(
    config: PointOccConfig,
    num_points: int | None = None,
    seed: int = 0,
    checkpoint: str | None = None,
    threads: int | None = None,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Build (or load) a model, run one generated sweep through every stage, report.

    Returns:
        {"config", "points", "params", "shapes": {stage: shape}, "ms": {stage: ms},
         "peak_rss_mb", "label_counts"}.
    """
    if threads:
        torch.set_num_threads(threads)
    torch.manual_seed(seed)
    if checkpoint:
        model = load_checkpoint(checkpoint, config).eval()
        config = model.config
    else:
        print(
            "WARNING: FRESH RANDOM WEIGHTS (no --checkpoint): shapes and timings are real, "
            "the labels are meaningless",
            file=sys.stderr,
        )
        model = PointOcc(config).eval()
    n = num_points or DEFAULT_POINTS[config.task]
    points = toy_sweep(n, seed=seed)
    params = parameter_counts(model)
    log(f"config {config.name} ({config.task}), {params['total']:,} parameters, {n:,} points")

    ms: dict[str, float] = {}
    shapes: dict[str, list[int]] = {}

    def timed(name: str, fn):
        t0 = time.perf_counter()
        out = fn()
        ms[name] = (time.perf_counter() - t0) * 1e3
        return out

    with torch.no_grad():
        prepared = timed("preprocess", lambda: prepare_points(points, config))
        inputs = projector_inputs(prepared)
        planes = timed("projector", lambda: model.project(*inputs))
        tpv = timed("backbone", lambda: model.encode(*planes))
        for p, x, t in zip(PLANES, planes, tpv):
            shapes[f"projector.{p}"] = list(x.shape)
            shapes[f"backbone.{p}"] = list(t.shape)
        if config.task == "seg":
            logits = timed(
                "head", lambda: model.query_logits(tpv, torch.from_numpy(prepared.queries))
            )
            labels = logits.argmax(1).to(torch.uint8)
            shapes["head.logits"] = list(logits.shape)
        else:
            logits = timed("head", lambda: model.occupancy_logits(tpv))
            labels = timed("upsample", lambda: occupancy_labels(logits, config.occ_coarse_ratio))
            shapes["head.coarse_logits"] = list(logits.shape)
        shapes["labels"] = list(labels.shape)

    counts = np.bincount(labels.numpy().ravel(), minlength=config.num_classes)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    log("")
    log(f"{'stage':<12} {'ms':>10}   output")
    for stage, value in ms.items():
        out = {
            "preprocess": f"features {list(prepared.features.shape)}",
            "projector": " ".join(f"{p} {shapes[f'projector.{p}']}" for p in PLANES),
            "backbone": " ".join(f"{p} {shapes[f'backbone.{p}']}" for p in PLANES),
            "head": f"logits {shapes.get('head.logits') or shapes.get('head.coarse_logits')}",
            "upsample": f"labels {shapes['labels']} uint8",
        }[stage]
        log(f"{stage:<12} {value:>10.1f}   {out}")
    log(f"{'total':<12} {sum(ms.values()):>10.1f}")
    log(f"peak RSS {peak:.0f} MB")
    log("")
    log("params: " + ", ".join(f"{k} {v:,}" for k, v in params.items()))
    top = np.argsort(counts)[::-1][:5]
    log(
        "most frequent labels: "
        + ", ".join(f"{config.class_names[i]} {counts[i]:,}" for i in top if counts[i])
    )
    return {
        "config": config.name,
        "points": n,
        "params": params,
        "shapes": shapes,
        "ms": ms,
        "peak_rss_mb": peak,
        "label_counts": {config.class_names[i]: int(c) for i, c in enumerate(counts)},
    }
