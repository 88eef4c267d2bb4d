"""`pointocc export`: a PointOcc model -> a model directory of three checked ONNX graphs.

Everything is written into a temporary directory beside the target and renamed into place at the
end, so an interrupted export leaves nothing half-written. Each graph is exported from the very
module the PyTorch model runs, checked (checker, operator lint, contract), run once in
onnxruntime against PyTorch, hashed and described in manifest.json.
"""

from __future__ import annotations

import json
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
from pointocc.model import PointOcc, projector_inputs
from pointocc_runtime.contract import DEFAULT_CHUNK, GRAPHS, contracts
from pointocc_runtime.model_dir import FORMAT, FORMAT_VERSION, MANIFEST, sha256_file
from pointocc_runtime.pipeline import Pipeline
from pointocc_runtime.preprocess import prepare_points
from pointocc_runtime.synthetic import toy_sweep

from .checks import check_graph
from .graphs import export_graph
from .parity import graph_parity, torch_reference
from .weights import fingerprint

#: opset 18: the first with ScatterElements(reduction="max") (the projector's pooling), and
#: GridSample still named "bilinear" (opset 16-19), which avoids TensorRT's reported opset-20
#: GridSample defect (NVIDIA/TensorRT#4646). See the README.
DEFAULT_OPSET = 18
SUPPORTED_OPSETS = (18, 19, 20)
#: Points of the generated sweep used as example input and for the parity check at export.
EXAMPLE_POINTS = 20_000


class ExportError(RuntimeError):
    """The export could not finish; nothing was written at the target."""


def export_model(
    model: PointOcc,
    out_dir: str | Path,
    opset: int = DEFAULT_OPSET,
    chunk: int = DEFAULT_CHUNK,
    static_head: bool = False,
    points: np.ndarray | None = None,
    weights: dict[str, Any] | None = None,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Export the three graphs into `out_dir` (replaced if it is an earlier model directory).

    Args:
        model: the model; its config goes into the manifest and every graph's metadata.
        out_dir: target directory.
        opset: ai.onnx opset (18, 19 or 20).
        chunk: queries per head call; the static head takes exactly this many.
        static_head: export the head with a fixed query count instead of a dynamic one.
        points: example sweep for tracing and the parity check (default: a generated one).
        weights: where the weights came from (`weights.build_model`), for the manifest.

    Returns:
        The manifest.
    """
    if opset not in SUPPORTED_OPSETS:
        raise ExportError(f"opset {opset} is not supported; choose one of {SUPPORTED_OPSETS}")
    if chunk < 2:
        raise ExportError(f"--chunk must be at least 2 queries, got {chunk}")
    out = Path(out_dir).resolve()
    if out.exists() and not (out / MANIFEST).is_file() and any(out.iterdir()):
        raise ExportError(
            f"{out} exists and is not a pointocc model directory; refusing to replace it"
        )
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.partial-"))
    try:
        manifest = _export_into(model, tmp, opset, chunk, static_head, points, weights, log)
        _replace_dir(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return manifest


def _export_into(model, tmp, opset, chunk, static_head, points, weights, log):
    config = model.config
    model.eval()
    cons = contracts(config, chunk if static_head else None)
    points = toy_sweep(EXAMPLE_POINTS, seed=0) if points is None else points
    prepared = prepare_points(points, config)
    graphs = model.graphs()
    with torch.no_grad():
        proj_in = projector_inputs(prepared)
        planes = list(graphs["projector"](*proj_in))
        tpv = list(graphs["backbone"](*planes))
    q = torch.from_numpy(prepared.queries[: chunk if static_head else min(chunk, 4096)])
    if static_head and q.shape[0] < chunk:
        q = torch.cat([q, q[:1].expand(chunk - q.shape[0], 3)])
    examples = {"projector": proj_in, "backbone": planes, "head": tpv + [q]}
    metadata = {
        "pointocc.format": FORMAT,
        "pointocc.format_version": str(FORMAT_VERSION),
        "pointocc.version": pointocc.__version__,
        "pointocc.config": config.to_json(),
    }
    report: dict[str, dict[str, Any]] = {}
    for name in GRAPHS:
        contract = cons[name]
        log(f"exporting {contract.file} ...")
        t0 = time.perf_counter()
        onx = export_graph(
            graphs[name], contract, examples[name], opset, {**metadata, "pointocc.graph": name}
        )
        check_graph(onx, contract)
        path = tmp / contract.file
        onnx.save(onx, str(path))
        report[name] = {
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
        "query_chunk": chunk,
        "graphs": {
            name: {**cons[name].to_dict(), "sha256": sha256_file(tmp / cons[name].file)}
            for name in GRAPHS
        },
    }
    _write_json(tmp / MANIFEST, manifest)

    log(f"parity against PyTorch on a {len(points):,}-point sweep ...")
    pipeline = Pipeline.from_dir(tmp)
    doc = graph_parity(pipeline, torch_reference(model, points, chunk))
    manifest["parity"] = {"points": int(len(points)), **doc}
    manifest["export"] = {
        name: {**r, "max_abs": doc["graphs"][name]["max_abs"]} for name, r in report.items()
    }
    manifest["export_peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    _write_json(tmp / MANIFEST, manifest)
    for name in GRAPHS:
        r = manifest["export"][name]
        log(
            f"  {cons[name].file:<15} {r['bytes'] / 1e6:8.1f} MB {r['nodes']:6d} nodes  "
            f"max abs diff {r['max_abs']:.2e}  ({r['seconds']:.1f} s)"
        )
    return manifest


def _write_json(path: Path, doc: dict) -> None:
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(doc, indent=2, sort_keys=True))
    tmp.replace(path)


def _replace_dir(src: Path, dst: Path) -> None:
    """Move src to dst; an earlier dst is moved aside first and removed after."""
    old = None
    if dst.exists():
        old = Path(tempfile.mkdtemp(dir=dst.parent, prefix=f".{dst.name}.old-"))
        dst.rename(old / dst.name)
    src.rename(dst)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
