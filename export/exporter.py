"""`pointocc export`: a PointOcc model -> a model directory of checked ONNX graphs.

Everything is written into a temporary directory beside the target and renamed into place at the
end, so an interrupted export leaves nothing half-written. Each graph is exported from its exact
rewrite of the faithful model (`pointocc.model.deploy`, built by `PointOcc.graphs`), checked
(checker, operator lint, contract), run once in onnxruntime against PyTorch, hashed and described
in manifest.json.
"""

from __future__ import annotations

import json
import os
import resource
import shutil
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import torch

import pointocc
from pointocc.model import PointOcc
from pointocc_runtime.config import PLANES, PointOccConfig
from pointocc_runtime.contract import (
    DEFAULT_CHUNK,
    DEFAULT_GRID_CHUNK,
    NORM_WIDTHS,
    SPLIT_GRAPHS,
    contracts,
    form_file,
    form_key,
    form_pairs,
    graph_names,
)
from pointocc_runtime.model_dir import (
    FORMAT,
    FORMAT_VERSION,
    MANIFEST,
    read_model_dir,
    sha256_file,
)
from pointocc_runtime.pipeline import Pipeline, padded, projector_feed
from pointocc_runtime.preprocess import PreparedPoints, prepare_points
from pointocc_runtime.sampling import grid_chunks, grid_tables, point_tables, row_bounds
from pointocc_runtime.synthetic import toy_sweep

from .checks import check_graph
from .flops import backbone_macs
from .graphs import export_graph
from .parity import graph_parity, torch_reference
from .quantize import BACKBONE_POINTWISE, PRECISIONS, QUANTISED_GRAPHS, quantise_graph
from .weights import fingerprint

#: opset 18: the graphs need 17 (LayerNormalization as one operator), and 18 is widely
#: supported by other runtimes (TensorRT 10 parses opsets 9-20). See docs/graphs.md.
DEFAULT_OPSET = 18
SUPPORTED_OPSETS = (18, 19, 20)
#: Name parts of an export's temporary folders beside the target (`.NAME.partial-XXXX` while
#: writing, `.NAME.old-XXXX` while replacing), each holding its process id in OWNER; the next
#: export of the same target removes those whose process is gone.
PARTIAL, OLD, OWNER = ".partial-", ".old-", ".owner"
#: Points of the generated sweep used as example input and for the parity check at export.
EXAMPLE_POINTS = 20_000


class ExportError(RuntimeError):
    """The export could not finish; nothing was written at the target."""


def export_model(
    model: PointOcc,
    out_dir: str | Path,
    opset: int = DEFAULT_OPSET,
    chunk: int = DEFAULT_CHUNK,
    grid_chunk: int = DEFAULT_GRID_CHUNK,
    static_head: bool = False,
    precision: str = "fp32",
    points: np.ndarray | None = None,
    weights: dict[str, Any] | None = None,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Export the graphs into `out_dir` (replaced if it is an earlier model directory).

    Args:
        model: the model; its config goes into the manifest and every graph's metadata.
        out_dir: target directory.
        opset: ai.onnx opset (18, 19 or 20).
        chunk: queries per head call; the static head takes exactly this many.
        grid_chunk: occupancy-grid columns per grid_head call (likewise).
        static_head: export the heads with a fixed query / column count instead of dynamic.
        precision: "fp32" (exact, the default) or "int8" (`quantize`).
        points: example sweep for tracing and the parity check (default: a generated one).
        weights: where the weights came from (`weights.build_model`), for the manifest.

    Returns:
        The manifest.
    """
    if opset not in SUPPORTED_OPSETS:
        raise ExportError(f"opset {opset} is not supported; choose one of {SUPPORTED_OPSETS}")
    if chunk < 2:
        raise ExportError(f"--chunk must be at least 2 queries, got {chunk}")
    if precision not in PRECISIONS:
        raise ExportError(f"precision {precision!r} is not supported; choose one of {PRECISIONS}")
    if grid_chunk < 2:
        raise ExportError(f"--grid-chunk must be at least 2 columns, got {grid_chunk}")
    out = Path(out_dir).resolve()
    if out.exists() and not out.is_dir():
        raise ExportError(f"--out {out} is a file; pass a directory path (it is created)")
    if out.exists() and not (out / MANIFEST).is_file() and any(out.iterdir()):
        raise ExportError(
            f"{out} exists and is not a pointocc model directory; refusing to replace it"
        )
    out.parent.mkdir(parents=True, exist_ok=True)
    remove_stale(out)
    tmp = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}{PARTIAL}"))
    os.chmod(tmp, 0o777 & ~current_umask())  # mkdtemp's 0700, as any folder the user makes
    (tmp / OWNER).write_text(str(os.getpid()))
    try:
        manifest = _export_into(
            model, tmp, opset, chunk, grid_chunk, static_head, precision, points, weights, log
        )
        _replace_dir(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return manifest


def graph_examples(
    graphs: dict[str, torch.nn.Module],
    config: PointOccConfig,
    prepared: PreparedPoints,
    chunk: int,
    grid_chunk: int,
    static_head: bool,
) -> dict[str, list[torch.Tensor]]:
    """Example inputs of every graph, each the previous graph's PyTorch output on one sweep."""

    def tensors(feed: dict[str, np.ndarray]) -> list[torch.Tensor]:
        return [torch.from_numpy(np.ascontiguousarray(v)) for v in feed.values()]

    proj_in = tensors(projector_feed(prepared))
    with torch.no_grad():
        planes = list(graphs["projector"](*proj_in))
        tpv = list(graphs["backbone"](*planes))  # tpv_hw, tpv_wd, tpv_dh[, grid_table]
    n = chunk if static_head else min(chunk, DEFAULT_CHUNK)
    queries = prepared.queries[:n]
    tables = point_tables(queries, config)
    examples = {
        "projector": proj_in,
        "backbone": planes,
        "head": tpv[:3] + tensors(padded(tables, n) if static_head else tables),
    }
    if config.task == "occ":
        g = grid_chunk if static_head else min(grid_chunk, DEFAULT_GRID_CHUNK)
        rows = row_bounds(config, g) if static_head else None
        first = grid_chunks(grid_tables(config), g, rows)[0]  # a full call of g columns
        examples["grid_head"] = tensors(first.inputs(tpv[0].numpy(), tpv[3].numpy()))
    # the split projector: its traces do not depend on the values, only on the shapes
    stats = [torch.full((w,), v) for w in NORM_WIDTHS for v in (0.0, 1.0)]  # mean, var
    for i in range(len(NORM_WIDTHS)):
        examples[f"point_stats{i}"] = proj_in[:1] + stats[: 2 * i]
    examples["point_features"] = proj_in[:1] + stats
    c, k = config.point_channels, config.groups
    examples["planes"] = []
    for p in PLANES:
        cells = prepared.slots[p].cells
        examples["planes"] += [torch.zeros(len(cells), k * c), torch.from_numpy(cells)]
    return examples


def _export_into(
    model, tmp, opset, chunk, grid_chunk, static_head, precision, points, weights, log
):
    config = model.config
    model.eval()
    cons = contracts(config, chunk if static_head else None, grid_chunk if static_head else None)
    names = graph_names(config) + SPLIT_GRAPHS
    points = toy_sweep(EXAMPLE_POINTS, seed=0) if points is None else points
    prepared = prepare_points(points, config)
    graphs = model.graphs(pointwise=BACKBONE_POINTWISE[precision])
    examples = graph_examples(graphs, config, prepared, chunk, grid_chunk, static_head)
    metadata = {
        "pointocc.format": FORMAT,
        "pointocc.format_version": str(FORMAT_VERSION),
        "pointocc.version": pointocc.__version__,
        "pointocc.config": config.to_json(),
    }
    report: dict[str, dict[str, Any]] = {}
    # every graph, then the heads' other forms (the same contract and example, another file)
    forms = form_pairs(config)
    files = [(name, name, cons[name].file) for name in names]
    files += [(form_key(g, f), g, form_file(g, f)) for g, f in forms]
    for key, name, file in files:
        contract = cons[name]
        log(f"exporting {file} ...")
        t0 = time.perf_counter()
        onx = export_graph(
            graphs[key], contract, examples[name], opset, {**metadata, "pointocc.graph": key}
        )
        check_graph(onx, contract)
        path = tmp / file
        onnx.save(onx, str(path))
        if name in QUANTISED_GRAPHS[precision]:
            del onx
            quantise_graph(path, precision)
            onx = onnx.load(str(path))
            check_graph(onx, contract)
        report[key] = {
            "seconds": time.perf_counter() - t0,
            "bytes": path.stat().st_size,
            "nodes": len(onx.graph.node),
        }
        del onx

    manifest = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "toolkit_version": pointocc.__version__,
        "torch_version": torch.__version__,
        "onnx_version": onnx.__version__,
        "opset": opset,
        "weights": weights or {"source": "unknown", "fingerprint": fingerprint(model)},
        "config": config.to_dict(),
        "classes": {"names": list(config.class_names), "colours": list(config.class_colours)},
        "precision": precision,
        "backbone_macs": backbone_macs(config),
        "query_chunk": chunk,
        "grid_chunk": grid_chunk,
        "graphs": {
            name: {**cons[name].to_dict(), "sha256": sha256_file(tmp / cons[name].file)}
            for name in names
        },
    }
    for g, f in forms:
        file = form_file(g, f)
        manifest["graphs"][g].setdefault("forms", {})[f] = {
            "file": file,
            "sha256": sha256_file(tmp / file),
        }
    _write_json(tmp / MANIFEST, manifest)

    log(f"parity against PyTorch on a {len(points):,}-point sweep ...")
    pipeline = Pipeline(read_model_dir(tmp, unfinished=True))
    doc = graph_parity(pipeline, torch_reference(model, points, chunk))
    manifest["parity"] = {"points": int(len(points)), **doc}
    manifest["export"] = {
        key: {**r, "max_abs": doc["graphs"][key]["max_abs"]} for key, r in report.items()
    }
    manifest["export_peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    _write_json(tmp / MANIFEST, manifest)
    for key, _, file in files:
        r = manifest["export"][key]
        rel = doc["graphs"][key]["max_rel"]  # what the bound is on: point_stats's sums are large
        log(
            f"  {file:<24} {r['bytes'] / 1e6:8.1f} MB {r['nodes']:6d} nodes  "
            f"max abs diff {r['max_abs']:.2e}, rel {rel:.1e}  ({r['seconds']:.1f} s)"
        )
    return manifest


def current_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's live process
        return True
    return True


def remove_stale(out: Path) -> list[Path]:
    """Remove the temporary folders of earlier exports of `out` that were killed before they
    finished (their owner process is gone); returns what was removed."""
    removed = []
    for prefix in (PARTIAL, OLD):
        for folder in out.parent.glob(f".{out.name}{prefix}*"):
            owner = folder / OWNER
            try:
                pid = int(owner.read_text()) if owner.is_file() else None
            except (OSError, ValueError):
                pid = None
            if folder.is_dir() and (pid is None or not _alive(pid)):
                shutil.rmtree(folder, ignore_errors=True)
                removed.append(folder)
    return removed


def _write_json(path: Path, doc: dict) -> None:
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(doc, indent=2, sort_keys=True))
    tmp.replace(path)


def _replace_dir(src: Path, dst: Path) -> None:
    """Move src to dst; an earlier dst is moved aside first and removed after."""
    old = None
    if dst.exists():
        old = Path(tempfile.mkdtemp(dir=dst.parent, prefix=f".{dst.name}{OLD}"))
        (old / OWNER).write_text(str(os.getpid()))
        dst.rename(old / dst.name)
    (src / OWNER).unlink(missing_ok=True)
    src.rename(dst)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
