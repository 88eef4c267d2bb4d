"""`pointocc demo`: the whole deployment on a generated scene.

Build (or load) a model, export its ONNX graphs, run the onnxruntime pipeline on a generated
sweep, print the parity table against PyTorch and the per-stage timings of both.
"""

from __future__ import annotations

import shutil
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from pointocc_runtime.config import PointOccConfig
from pointocc_runtime.synthetic import toy_sweep

from .data.synthetic import make_scene


def demo_points(seed: int, num_points: int | None) -> np.ndarray:
    """A procedural street seen by the simulated 32-beam LiDAR (about 31k points), or a toy
    sweep of exactly `num_points` points when a count is asked for."""
    if num_points:
        return toy_sweep(num_points, seed=seed)
    return make_scene(seed, occ_size=(8, 8, 8)).points  # the occupancy ground truth is not used


def run_demo(
    config: PointOccConfig,
    out: str | None = None,
    num_points: int | None = None,
    seed: int = 0,
    checkpoint: str | None = None,
    repeats: int = 3,
    runs: int = 3,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Export, run, compare and time; returns {"config", "model_dir", "parity", "bench"}."""
    from pointocc_export.exporter import export_model
    from pointocc_export.parity import format_parity, parity
    from pointocc_export.timing import torch_frame_timer
    from pointocc_export.weights import build_model
    from pointocc_runtime.bench import bench, format_bench
    from pointocc_runtime.pipeline import Pipeline

    if not checkpoint:
        print(
            f"WARNING: no --checkpoint: FRESH RANDOM WEIGHTS (seed {seed}); parity and timings "
            "are real, the labels are meaningless",
            file=sys.stderr,
        )
    model, weights = build_model(config, checkpoint, seed)
    tmp = None if out else tempfile.mkdtemp(prefix="pointocc-demo-")
    model_dir = Path(out) if out else Path(tmp) / config.name
    try:
        log(f"== export {config.name} -> {model_dir}")
        export_model(model, model_dir, weights=weights, log=log)
        points = demo_points(seed, num_points)
        log(f"\n== parity on a generated {len(points):,}-point street scene")
        parity_doc = parity(model, model_dir, points, repeats=repeats, log=log)
        log(format_parity(parity_doc))
        log(f"\n== timings ({runs} runs, onnxruntime and PyTorch eager alternating)")
        pipeline = Pipeline.from_dir(model_dir)
        bench_doc = bench(pipeline, points, runs, torch_frame_timer(model, points), log=log)
        log(format_bench(bench_doc))
    finally:
        if tmp:
            shutil.rmtree(tmp, ignore_errors=True)
    return {
        "config": config.name,
        "model_dir": str(model_dir) if out else None,
        "parity": parity_doc,
        "bench": bench_doc,
    }
