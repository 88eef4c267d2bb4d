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

from pointocc_runtime.config import PointOccConfig
from pointocc_runtime.synthetic import toy_sweep

from .data.sources import SYNTHETIC_VAL_SEED
from .data.synthetic import make_scene

#: The paper-size models' speed-ups over PyTorch eager on the reference machine of
#: docs/performance.md ("Speed"):
#: (exact cpu fp32, fast openvino bf16), on the real 10-sweep cloud (occ) / key frame (seg).
PAPER_SPEEDUPS = {"occ": (1.91, 5.29), "seg": (1.40, 5.20)}


def demo_scene(config: PointOccConfig, seed: int, num_points: int | None):
    """(points, ground truth or None): a procedural street seen by the simulated 32-beam LiDAR
    (about 31k points) with its labels on the config's grid or points, or a toy sweep of exactly
    `num_points` points (no labels) when a count is asked for. The street is held-out scene
    `seed` (`--data synthetic`'s validation seeds), which no training run and no zoo model saw."""
    if num_points:
        return toy_sweep(num_points, seed=seed), None
    scene = make_scene(
        SYNTHETIC_VAL_SEED + seed, occ_size=config.occ_size, occ_range=config.occ_range
    )
    return scene.points, scene.occupancy if config.task == "occ" else scene.labels


def speedup_note(config: PointOccConfig, doc: dict[str, Any]) -> str:
    """Which model the measured speed-up is for, beside the paper-size figures."""
    exact, fast = PAPER_SPEEDUPS[config.task]
    paper = "occ" if config.task == "occ" else "seg"
    return (
        f"speed-up vs torch {doc['speedup_vs_torch']:.2f}x is for {config.name} on "
        f"{doc['points']:,} points; the paper-size `{paper}` model reaches {exact:.2f}x exact "
        f"(cpu fp32) and {fast:.2f}x with --provider openvino --precision bf16 on the 2-core "
        'Intel CPU of docs/performance.md ("Speed")'
    )


def run_demo(
    config: PointOccConfig,
    out: str | None = None,
    num_points: int | None = None,
    seed: int = 0,
    checkpoint: str | None = None,
    weights: dict[str, Any] | None = None,
    repeats: int = 3,
    runs: int = 3,
    log: Callable[[str], None] = print,
    render: str | None = None,
) -> dict[str, Any]:
    """Export, run, compare and time, and draw the prediction beside the scene's ground truth
    into the PNG `render` (None: no picture); `weights` says what `checkpoint` is (its "name"
    titles the picture; default: the file's name). Returns {"config", "weights", "model_dir",
    "parity", "bench", "speedup_note", "render"}."""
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
    if weights is None:
        weights = (
            {"source": "checkpoint", "name": Path(checkpoint).name}
            if checkpoint
            else {"source": "fresh", "name": "fresh random weights"}
        )
    model, record = build_model(config, checkpoint, seed)
    tmp = None if out else tempfile.mkdtemp(prefix="pointocc-demo-")
    model_dir = Path(out) if out else Path(tmp) / config.name
    try:
        log(f"== export {config.name} -> {model_dir}")
        export_model(model, model_dir, weights=record, log=log)
        points, truth = demo_scene(config, seed, num_points)
        kind = "held-out street scene" if truth is not None else "toy sweep"
        log(f"\n== parity on a generated {len(points):,}-point {kind}")
        parity_doc = parity(model, model_dir, points, repeats=repeats, log=log)
        log(format_parity(parity_doc))
        log(f"\n== timings ({runs} runs, onnxruntime and PyTorch eager alternating)")
        pipeline = Pipeline.from_dir(model_dir)
        bench_doc = bench(pipeline, points, runs, torch_frame_timer(model, points), log=log)
        log(format_bench(bench_doc))
        note = speedup_note(config, bench_doc)
        log(note)
        picture = None
        if render:
            from .viz.render import render as draw

            labels = (
                pipeline.segment(points) if config.task == "seg" else pipeline.occupancy(points)
            )
            title = f"{config.name} ({weights['name']}) on a generated {kind}"
            picture = draw(render, config, labels, truth, points, title)
            log(f"\n== picture: {render}")
    finally:
        if tmp:
            shutil.rmtree(tmp, ignore_errors=True)
    return {
        "config": config.name,
        "weights": weights,
        "model_dir": str(model_dir) if out else None,
        "parity": parity_doc,
        "bench": bench_doc,
        "speedup_note": note,
        "render": picture,
    }
