"""Numerical parity of the ONNX pipeline against the PyTorch model, per graph and end to end.

Per graph, each ONNX graph is fed exactly the inputs its PyTorch module (`pointocc.model.deploy`)
received, so a difference is that graph's alone. `rewrite` compares the deployed modules' logits
in PyTorch with the faithful model's (the exact rewrites, up to rounding); `end_to_end` the ONNX
pipeline's logits from the raw points with the faithful model's.
For every output: max_abs = max |a - b|, max_rel = max |a - b| / max |b|
(b the PyTorch tensor), cosine of the flattened tensors; a graph reports its worst output.
End to end, the ONNX pipeline runs from the raw points on its own and its labels are compared
with PyTorch's. `deterministic`: repeated onnxruntime runs give bitwise identical logits.
`threads_equal`: 1 and 2 intra-op threads give identical labels and logits within 1e-6 max_rel;
where they do not, `threads` names the graphs that differ (each graph's outputs at 1 and 2
threads on PyTorch's inputs, max_rel).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pointocc.model import PointOcc, occupancy_labels, projector_inputs
from pointocc.model.deploy import run_grid_head
from pointocc_runtime.config import PLANES
from pointocc_runtime.contract import (
    DEFAULT_GRID_CHUNK,
    NORM_WIDTHS,
    SPLIT_GRAPHS,
    contracts,
    form_key,
)
from pointocc_runtime.labels import labels_from_logits
from pointocc_runtime.pipeline import Pipeline, projector_feed
from pointocc_runtime.preprocess import prepare_points
from pointocc_runtime.sampling import grid_chunks, grid_tables, point_tables
from pointocc_runtime.split import chunk_bounds, pooled_slots, split_planes, sweep_statistics

from .quantize import QUANTISED_GRAPHS

#: Acceptance thresholds (the export issue's): float32 graphs within 1e-4 of PyTorch relative to
#: the tensor's scale; labels agree on 99.99% of points or voxels.
MAX_REL = 1e-4
MIN_LABEL_AGREEMENT = 0.9999
#: A reduced-precision directory (`export --precision int8`) passes on labels alone, at the
#: speed issue's bar; its quantised graphs' differences are reported, not bounded.
REDUCED_MIN_LABEL_AGREEMENT = 0.99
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


def split_chunk(points: int) -> int:
    """Points per chunk of the split projector in the parity check: three chunks a sweep."""
    return max(2, -(-points // 3))


def split_reference(graphs: dict, prepared, config) -> dict[str, Any]:
    """The split projector's modules in PyTorch over chunks (`split_chunk`): each graph's feed
    and outputs on the first chunk with the sweep's statistics (planes: on the slots pooled from
    every chunk)."""

    def run(graph: str, feed: dict[str, np.ndarray]) -> list[np.ndarray]:
        out = graphs[graph](*[torch.from_numpy(np.ascontiguousarray(v)) for v in feed.values()])
        return [x.numpy() for x in (out if isinstance(out, tuple) else (out,))]

    bounds = chunk_bounds(prepared.num_points, split_chunk(prepared.num_points))
    with torch.no_grad():
        stats = sweep_statistics(run, prepared.features, bounds)
        a, b = bounds[0]
        first = {"features": prepared.features[a:b], **stats}
        graphs_in = contracts(config)
        feeds = {
            f"point_stats{i}": {k: first[k] for k in graphs_in[f"point_stats{i}"].input_names}
            for i in range(len(NORM_WIDTHS))
        }  # each with the statistics of the norms before its own
        feeds["point_features"] = first
        feeds["planes"] = pooled_slots(run, prepared, config, bounds, stats)
        return {"feeds": feeds, "outputs": {g: run(g, feed) for g, feed in feeds.items()}}


def torch_reference(model: PointOcc, points: np.ndarray, chunk: int) -> dict[str, Any]:
    """Every graph boundary of the deployed modules in PyTorch on one sweep, and the faithful
    model's logits at the points and (occupancy) on the grid, with its labels."""
    config = model.config
    prepared = prepare_points(points, config)
    graphs = model.graphs()
    feed = projector_feed(prepared)
    occ = config.task == "occ"
    queries = prepared.queries
    ref: dict[str, Any] = {"prepared": prepared, "feed": feed}
    with torch.no_grad():
        planes = graphs["projector"](*[torch.from_numpy(v) for v in feed.values()])
        rows = graphs["backbone"](*planes)  # tpv_hw, tpv_wd, tpv_dh[, grid_table]
        parts = []
        for a in range(0, len(queries), chunk):
            tables = point_tables(queries[a : a + chunk], config)
            parts.append(graphs["head"](*rows[:3], *[torch.from_numpy(v) for v in tables.values()]))
        ref["point_deployed"] = torch.cat(parts).numpy()  # (N, classes)
        tpv = model.encode(*model.project(*projector_inputs(prepared)))
        ref["point_logits"] = model.query_logits(tpv, torch.from_numpy(queries), chunk).numpy()
        if occ:
            chunks = grid_chunks(grid_tables(config), DEFAULT_GRID_CHUNK)
            grid = run_grid_head(graphs["grid_head"], rows[0], rows[3], chunks)  # (X*Y, Z, K)
            k = config.num_classes
            ref["grid_deployed"] = grid.permute(2, 0, 1).reshape(k, *config.occ_coarse_size).numpy()
            coarse = model.occupancy_logits(tpv, chunk)
            ref["logits"] = coarse.numpy()
            ref["labels"] = occupancy_labels(coarse, config.occ_coarse_ratio).numpy()
        else:
            ref["logits"] = ref["point_logits"]
            ref["labels"] = labels_from_logits(ref["logits"], "seg")
    ref["planes"] = [x.numpy() for x in planes]
    ref["split"] = split_reference(graphs, prepared, config)
    names = contracts(config)["backbone"].output_names
    ref["rows"] = {n: x.numpy() for n, x in zip(names, rows)}
    return ref


def run_pipeline(pipeline: Pipeline, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(labels, logits) of the ONNX pipeline from raw points (coarse logits for occupancy)."""
    if pipeline.config.task == "seg":
        labels, logits = pipeline.segment(points, return_logits=True)
        return labels, logits
    labels, coarse = pipeline.occupancy(points, return_coarse=True)
    return labels, coarse


def graph_outputs(pipeline: Pipeline, ref: dict[str, Any]) -> Iterator[tuple[str, Any, Any]]:
    """(graph.output, the ONNX graph's output, PyTorch's) for every output of every graph the
    pipeline runs, each graph fed PyTorch's own inputs: the projector, the backbone, every form
    of the heads on the same provider, the split projector's graphs (their first chunk) and,
    as "split.hw" etc., the split projector's planes (PyTorch's whole-sweep planes the
    reference). One output is computed at a time."""
    s = pipeline.sessions
    for p, a, b in zip(PLANES, s["projector"].run(ref["feed"]), ref["planes"]):
        yield f"projector.{p}", a, b
    rows = s["backbone"].run(dict(zip(PLANES, ref["planes"])))
    for a, (name, b) in zip(rows, ref["rows"].items()):
        yield f"backbone.{name}", a, b
    del rows
    heads = {"head": lambda: pipeline.query(ref["rows"], ref["prepared"].queries)}
    if pipeline.config.task == "occ":
        heads["grid_head"] = lambda: pipeline.grid_logits(ref["rows"])
    want = {"head": "point_deployed", "grid_head": "grid_deployed"}
    for g, run in heads.items():  # every form the directory holds, on the same provider
        chosen = pipeline.forms.get(g)
        for form in (None, *pipeline.model.forms.get(g, ())):
            pipeline.use_form(g, form)
            yield f"{form_key(g, form)}.logits", run(), ref[want[g]]
        pipeline.use_form(g, chosen)
    if pipeline.model.split:
        for g, feed in ref["split"]["feeds"].items():
            got = pipeline.run_graph(g, feed)
            contract = pipeline.model.contracts[g]
            for spec, a, b in zip(contract.outputs, got, ref["split"]["outputs"][g]):
                yield f"{g}.{spec.name}", a, b
        prepared = ref["prepared"]
        chunk = split_chunk(prepared.num_points)
        got = split_planes(pipeline.run_graph, prepared, pipeline.config, chunk)
        for p, a, b in zip(PLANES, got, ref["planes"]):
            yield f"split.{p}", a, b


def _graph_of(output: str) -> str:
    """The graph (form) of an output's name: "grid_head.native.logits" -> "grid_head.native"."""
    return output.rsplit(".", 1)[0]


def graph_parity(pipeline: Pipeline, ref: dict[str, Any]) -> dict[str, Any]:
    """Per-graph differences, each graph fed PyTorch's own inputs (`graph_outputs`); and
    `rewrite`: the deployed modules' logits in PyTorch against the faithful model's."""
    outputs: dict[str, dict[str, float]] = {}
    split = []
    for name, a, b in graph_outputs(pipeline, ref):
        if name.startswith("split."):  # against the whole-sweep projector's, in PyTorch
            split.append(compare(a, b))
        else:
            outputs[name] = compare(a, b)
    rewrite = [compare(ref["point_deployed"], ref["point_logits"])]
    if pipeline.config.task == "occ":
        rewrite.append(compare(ref["grid_deployed"], ref["logits"]))
    names = dict.fromkeys(_graph_of(k) for k in outputs)  # in order, once each
    graphs = {g: worst([v for k, v in outputs.items() if _graph_of(k) == g]) for g in names}
    doc = {"graphs": graphs, "outputs": outputs, "rewrite": worst(rewrite)}
    if split:
        doc["split_projector"] = worst(split)
    return doc


def thread_differences(one: Pipeline, two: Pipeline, ref: dict[str, Any]) -> dict[str, float]:
    """{graph: max_rel of its outputs at one intra-op thread against two} on PyTorch's inputs
    (`graph_outputs`), "split" the split projector's planes: which graph makes a run differ
    between thread counts."""
    diffs: dict[str, float] = {}
    for (name, a, _), (_, b, _) in zip(graph_outputs(one, ref), graph_outputs(two, ref)):
        g = _graph_of(name)
        diffs[g] = max(diffs.get(g, 0.0), compare(a, b)["max_rel"])
    return diffs


def parity(
    model: PointOcc,
    model_dir: str | Path,
    points: np.ndarray,
    repeats: int = 5,
    log: Callable[[str], None] = lambda s: None,
    provider: str | dict[str, str] | None = None,
    precision: str | None = None,
) -> dict[str, Any]:
    """The `pointocc parity --json` document, for the graphs placed by `provider` / `precision`
    (`pointocc_runtime.providers`; default: all on cpu, fp32). Graphs at a reduced precision,
    of the model directory or of their provider, are held to the label agreement only.

    Returns:
        {"graphs": {graph: {"max_abs", "max_rel", "cosine"}}, "outputs": {graph.output: ...},
         "label_agreement", "deterministic", "threads_equal", "points", "passed"}, and
        "threads": {graph: max_rel at 1 against 2 threads} where threads_equal is False.
    """
    model.eval()
    two = Pipeline.from_dir(model_dir, threads=2, provider=provider, precision=precision)
    runtime = two.describe()
    two_model = two.model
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
    one = Pipeline.from_dir(model_dir, threads=1, provider=provider, precision=precision)
    one_labels, one_logits = run_pipeline(one, points)
    threads_equal = bool(
        np.array_equal(one_labels, labels)
        and compare(one_logits, logits)["max_rel"] <= THREADS_MAX_REL
    )
    if not threads_equal:
        log("which graphs differ between 1 and 2 threads ...")
        two = Pipeline.from_dir(model_dir, threads=2, provider=provider, precision=precision)
        doc["threads"] = thread_differences(one, two, ref)
        del two
    del one
    agreement = float((labels == ref["labels"]).mean())
    doc["end_to_end"] = compare(logits, ref["logits"])
    model_precision = two_model.precision
    reduced = set(QUANTISED_GRAPHS.get(model_precision, ()))
    reduced |= {g for g, p in runtime["graphs"].items() if p["precision"] != "fp32"}
    if not reduced:
        passed = (
            all(g["max_rel"] <= MAX_REL for g in doc["graphs"].values())
            and doc["end_to_end"]["max_rel"] <= MAX_REL
            and agreement >= MIN_LABEL_AGREEMENT
        )
    else:
        exact = [g for g in doc["graphs"] if g.split(".")[0] not in reduced]  # forms too
        passed = (
            all(doc["graphs"][g]["max_rel"] <= MAX_REL for g in exact)
            and agreement >= REDUCED_MIN_LABEL_AGREEMENT
        )
    # "fp32", or the reduced precisions in play: the model directory's and its providers'
    used = {p["precision"] for p in runtime["graphs"].values()} | {model_precision}
    precision = "+".join(sorted(used - {"fp32"})) or "fp32"
    passed = passed and doc["rewrite"]["max_rel"] <= MAX_REL and deterministic and threads_equal
    if not reduced & set(SPLIT_GRAPHS):  # a reduced split projector is judged by the labels
        passed = passed and doc.get("split_projector", {"max_rel": 0.0})["max_rel"] <= MAX_REL
    return {
        **doc,
        "precision": precision,
        "runtime": runtime,
        "label_agreement": agreement,
        "deterministic": bool(deterministic),
        "threads_equal": threads_equal,
        "points": int(len(points)),
        "passed": bool(passed),
    }


def _bar(precision: str) -> str:
    if precision == "fp32":
        return f"max_rel <= {MAX_REL:g}, labels >= {MIN_LABEL_AGREEMENT * 100:g}%"
    return f"{precision}: labels >= {REDUCED_MIN_LABEL_AGREEMENT * 100:g}%"


def format_parity(doc: dict[str, Any]) -> str:
    lines = [f"{'graph.output':<30} {'max_abs':>10} {'max_rel':>10} {'cosine':>12}"]
    for name, s in doc["outputs"].items():
        lines.append(f"{name:<30} {s['max_abs']:>10.2e} {s['max_rel']:>10.2e} {s['cosine']:>12.9f}")
    for name in ("rewrite", "split_projector", "end_to_end"):
        if name not in doc:
            continue
        s = doc[name]
        lines.append(f"{name:<30} {s['max_abs']:>10.2e} {s['max_rel']:>10.2e} {s['cosine']:>12.9f}")
    lines.append("")
    differ = {g: r for g, r in doc.get("threads", {}).items() if r > 0}
    if differ:
        lines.append(
            "not the same at 1 and 2 threads (max_rel): "
            + ", ".join(f"{g} {r:.1e}" for g, r in differ.items())
            + "; place these graphs on cpu, or let `pointocc tune` choose (it refuses them)"
        )
    lines.append(
        f"label agreement {doc['label_agreement'] * 100:.4f}%   deterministic "
        f"{doc['deterministic']}   threads_equal {doc['threads_equal']}   "
        f"{'PASSED' if doc['passed'] else 'FAILED'} ({_bar(doc.get('precision', 'fp32'))})"
    )
    return "\n".join(lines)
