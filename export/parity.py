"""Numerical parity of the ONNX pipeline against the PyTorch model, per graph and end to end.

Per graph, each ONNX graph is fed exactly the inputs its PyTorch module received, so a difference
is that graph's alone. For every output: max_abs = max |a - b|, max_rel = max |a - b| / max |b|
(b the PyTorch tensor), cosine of the flattened tensors; a graph reports its worst output.
End to end, the ONNX pipeline runs from the raw points on its own and its labels are compared
with PyTorch's. `deterministic`: repeated onnxruntime runs give bitwise identical logits.
`threads_equal`: 1 and 2 intra-op threads give identical labels and logits within 1e-6 max_rel.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pointocc.model import PointOcc, occupancy_labels, projector_inputs
from pointocc_runtime.config import PLANES
from pointocc_runtime.pipeline import Pipeline, labels_from_logits, projector_feed
from pointocc_runtime.preprocess import occupancy_queries, prepare_points

#: Acceptance thresholds (the export issue's): float32 graphs within 1e-4 of PyTorch relative to
#: the tensor's scale; labels agree on 99.99% of points or voxels.
MAX_REL = 1e-4
MIN_LABEL_AGREEMENT = 0.9999
THREADS_MAX_REL = 1e-6


def compare(a: np.ndarray, b: np.ndarray) -> dict[str, float]:
    """Differences of `a` (ONNX) from `b` (PyTorch reference)."""
    a64, b64 = a.astype(np.float64).ravel(), b.astype(np.float64).ravel()
    diff = np.abs(a64 - b64).max() if a64.size else 0.0
    scale = np.abs(b64).max() if b64.size else 0.0
    denom = np.linalg.norm(a64) * np.linalg.norm(b64)
    return {
        "max_abs": float(diff),
        "max_rel": float(diff / scale) if scale > 0 else float(diff),
        "cosine": min(float(a64 @ b64 / denom), 1.0) if denom > 0 else 1.0,  # rounding above 1
    }


def worst(stats: list[dict[str, float]]) -> dict[str, float]:
    return {
        "max_abs": max(s["max_abs"] for s in stats),
        "max_rel": max(s["max_rel"] for s in stats),
        "cosine": min(s["cosine"] for s in stats),
    }


def torch_reference(model: PointOcc, points: np.ndarray, chunk: int) -> dict[str, Any]:
    """Every graph boundary of the PyTorch model on one sweep."""
    config = model.config
    prepared = prepare_points(points, config)
    graphs = model.graphs()
    with torch.no_grad():
        planes = graphs["projector"](*projector_inputs(prepared))
        tpv = graphs["backbone"](*planes)
        if config.task == "seg":
            queries = prepared.queries
        else:
            queries = occupancy_queries(config)
        logits = model.query_logits(tpv, torch.from_numpy(queries), chunk)
        if config.task == "seg":
            labels = labels_from_logits(logits.numpy(), "seg")
        else:
            coarse = logits.t().reshape(config.num_classes, *config.occ_coarse_size)
            labels = occupancy_labels(coarse, config.occ_coarse_ratio).numpy()
    return {
        "prepared": prepared,
        "planes": [x.numpy() for x in planes],
        "tpv": [x.numpy() for x in tpv],
        "queries": queries,
        "logits": logits.numpy(),
        "labels": labels,
    }


def run_pipeline(pipeline: Pipeline, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(labels, logits) of the ONNX pipeline from raw points."""
    if pipeline.config.task == "seg":
        labels, logits = pipeline.segment(points, return_logits=True)
        return labels, logits
    labels, coarse = pipeline.occupancy(points, return_coarse=True)
    return labels, coarse


def graph_parity(pipeline: Pipeline, ref: dict[str, Any]) -> dict[str, Any]:
    """Per-graph differences, each graph fed PyTorch's own inputs."""
    s = pipeline.sessions
    outputs: dict[str, dict[str, float]] = {}
    proj = s["projector"].run(projector_feed(ref["prepared"]))
    for p, a, b in zip(PLANES, proj, ref["planes"]):
        outputs[f"projector.{p}"] = compare(a, b)
    tpv = s["backbone"].run(dict(zip(PLANES, ref["planes"])))
    for p, a, b in zip(PLANES, tpv, ref["tpv"]):
        outputs[f"backbone.tpv_{p}"] = compare(a, b)
    logits = pipeline.query(ref["tpv"], ref["queries"])
    outputs["head.logits"] = compare(logits, ref["logits"])
    graphs = {
        g: worst([v for k, v in outputs.items() if k.startswith(g + ".")])
        for g in ("projector", "backbone", "head")
    }
    return {"graphs": graphs, "outputs": outputs}


def parity(
    model: PointOcc,
    model_dir: str | Path,
    points: np.ndarray,
    repeats: int = 5,
    log: Callable[[str], None] = lambda s: None,
) -> dict[str, Any]:
    """The `pointocc parity --json` document.

    Returns:
        {"graphs": {graph: {"max_abs", "max_rel", "cosine"}}, "outputs": {graph.output: ...},
         "label_agreement", "deterministic", "threads_equal", "points", "passed"}.
    """
    model.eval()
    two = Pipeline.from_dir(model_dir, threads=2)
    chunk = two.model.query_chunk
    log(f"PyTorch reference on {len(points):,} points ...")
    ref = torch_reference(model, points, chunk)
    log("per-graph parity ...")
    doc = graph_parity(two, ref)
    log(f"end to end, {repeats} onnxruntime runs at 2 threads ...")
    labels, logits = run_pipeline(two, points)
    deterministic = True
    for i in range(1, max(repeats, 1)):
        again = run_pipeline(two, points)  # compared at once: only one extra run held
        deterministic &= np.array_equal(again[0], labels) and np.array_equal(again[1], logits)
        log(f"  run {i + 1}/{repeats}: {sum(two.timings.values()):.0f} ms")
        del again
    del two
    log("1 intra-op thread ...")
    one_labels, one_logits = run_pipeline(Pipeline.from_dir(model_dir, threads=1), points)
    threads_equal = bool(
        np.array_equal(one_labels, labels)
        and compare(one_logits, logits)["max_rel"] <= THREADS_MAX_REL
    )
    agreement = float((labels == ref["labels"]).mean())
    passed = (
        all(g["max_rel"] <= MAX_REL for g in doc["graphs"].values())
        and agreement >= MIN_LABEL_AGREEMENT
        and deterministic
        and threads_equal
    )
    return {
        **doc,
        "label_agreement": agreement,
        "deterministic": bool(deterministic),
        "threads_equal": threads_equal,
        "points": int(len(points)),
        "passed": bool(passed),
    }


def format_parity(doc: dict[str, Any]) -> str:
    lines = [f"{'graph.output':<22} {'max_abs':>10} {'max_rel':>10} {'cosine':>12}"]
    for name, s in doc["outputs"].items():
        lines.append(f"{name:<22} {s['max_abs']:>10.2e} {s['max_rel']:>10.2e} {s['cosine']:>12.9f}")
    lines.append("")
    lines.append(
        f"label agreement {doc['label_agreement'] * 100:.4f}%   deterministic "
        f"{doc['deterministic']}   threads_equal {doc['threads_equal']}   "
        f"{'PASSED' if doc['passed'] else 'FAILED'} (max_rel <= {MAX_REL:g}, labels >= "
        f"{MIN_LABEL_AGREEMENT * 100:g}%)"
    )
    return "\n".join(lines)
