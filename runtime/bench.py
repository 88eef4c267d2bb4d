"""Per-stage latency of the ONNX pipeline (numpy + onnxruntime only).

Each run is a whole frame; stage times come from the pipeline's own timers. Medians and 90th
percentiles over the runs; the first (warm-up) run is not counted.
"""

from __future__ import annotations

import resource
import time
from collections.abc import Callable

import numpy as np

from .pipeline import Pipeline
from .providers import Placement


def percentiles(values: list[float]) -> dict[str, float]:
    return {"p50": float(np.percentile(values, 50)), "p90": float(np.percentile(values, 90))}


def run_frame(pipeline: Pipeline, points: np.ndarray) -> dict[str, float]:
    """One frame through the pipeline; returns {stage: ms} (and "total")."""
    t0 = time.perf_counter()
    if pipeline.config.task == "seg":
        pipeline.segment(points)
    else:
        pipeline.occupancy(points)
    total = (time.perf_counter() - t0) * 1e3
    return {**pipeline.timings, "total": total}


def bench(
    pipeline: Pipeline,
    points: np.ndarray,
    runs: int = 5,
    torch_frame: Callable[[], float] | None = None,
    log: Callable[[str], None] = lambda s: None,
) -> dict:
    """The `pointocc bench --json` document.

    With `torch_frame` (a callable timing one PyTorch eager frame in ms), the two are run
    alternately in the same process, so both see the same machine state.
    """
    if runs < 1:
        raise ValueError(f"--runs must be at least 1, got {runs}")
    run_frame(pipeline, points)  # warm-up: allocations, first-run optimisations
    if torch_frame:
        torch_frame()
    frames, torch_ms = [], []
    for i in range(runs):
        frames.append(run_frame(pipeline, points))
        msg = f"run {i + 1}/{runs}: onnx {frames[-1]['total']:.0f} ms"
        if torch_frame:
            torch_ms.append(torch_frame())
            msg += f", torch {torch_ms[-1]:.0f} ms"
        log(msg)
    stages = [k for k in frames[0] if k != "total"]
    doc = {
        "points": int(len(points)),
        "runs": runs,
        # points per call of the split projector, or None: the whole sweep in one call
        "point_chunk": pipeline.split_chunk(len(points)),
        "stages": {
            s: {
                "p50_ms": percentiles([f[s] for f in frames])["p50"],
                "p90_ms": percentiles([f[s] for f in frames])["p90"],
            }
            for s in stages
        },
        "total_ms": percentiles([f["total"] for f in frames]),
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "runtime": pipeline.describe(),
    }
    if torch_frame:
        doc["torch_total_ms"] = percentiles(torch_ms)
        doc["speedup_vs_torch"] = doc["torch_total_ms"]["p50"] / doc["total_ms"]["p50"]
    return doc


def resample_points(points: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    """The cloud at n points: a random subset, or all points plus copies jittered by up to 5 cm
    (so that no two points coincide), for scaling measurements."""
    if n < 2:
        raise ValueError(f"--scaling point counts must be at least 2, got {n}")
    rng = np.random.default_rng(seed)
    if n <= len(points):
        return points[np.sort(rng.choice(len(points), n, replace=False))]
    extra = points[rng.integers(0, len(points), n - len(points))].copy()
    extra[:, :3] += rng.uniform(-0.05, 0.05, (len(extra), 3)).astype(points.dtype)
    return np.concatenate([points, extra])


def with_throughput(doc: dict, macs: dict | None = None, peak: dict | None = None) -> dict:
    """Add per-stage MACs and achieved GFLOP/s (2 FLOP per MAC over the stage's median time),
    and their fraction of the measured onnxruntime fp32 matmul peak."""
    if macs is not None:
        doc["macs"] = macs
        doc["gflop_per_s"] = {
            s: 2 * m / (doc["stages"][s]["p50_ms"] / 1e3) / 1e9
            for s, m in macs.items()
            if s in doc["stages"]
        }
    if peak is not None:
        doc["matmul_peak_gflop_per_s"] = peak
        doc["fraction_of_peak"] = {
            s: v / peak[stage_peak(doc, s)] for s, v in doc.get("gflop_per_s", {}).items()
        }
    return doc


def stage_peak(doc: dict, stage: str) -> str:
    """The matmul-peak key a stage is compared with: that of its graph's provider and precision
    (the head stage: the grid head's in an occupancy frame, which has an upsample stage, else the
    point head's), e.g. "onnxruntime_fp32" or "openvino_bf16"."""
    graph = "grid_head" if stage == "head" and "upsample" in doc.get("stages", {}) else stage
    placed = doc.get("runtime", {}).get("graphs", {}).get(graph)  # also names the graph's form
    return Placement(placed["provider"], placed["precision"]).key if placed else Placement().key


def format_bench(doc: dict) -> str:
    chunk = doc.get("point_chunk")
    split = f", the projector in chunks of {chunk:,}" if chunk else ""
    lines = [
        f"{doc['points']:,} points, {doc['runs']} runs{split}",
        f"{'stage':<12} {'p50 ms':>10} {'p90 ms':>10}",
    ]
    rate = doc.get("gflop_per_s", {})
    for s, v in doc["stages"].items():
        line = f"{s:<12} {v['p50_ms']:>10.1f} {v['p90_ms']:>10.1f}"
        if s in rate:
            line += f"   {2 * doc['macs'][s] / 1e9:8.1f} GFLOP  {rate[s]:7.1f} GFLOP/s"
            if "fraction_of_peak" in doc:
                line += f"  ({doc['fraction_of_peak'][s] * 100:.0f}% of peak)"
        lines.append(line)
    lines.append(f"{'total':<12} {doc['total_ms']['p50']:>10.1f} {doc['total_ms']['p90']:>10.1f}")
    if "torch_total_ms" in doc:
        t = doc["torch_total_ms"]
        lines.append(f"{'torch eager':<12} {t['p50']:>10.1f} {t['p90']:>10.1f}")
        lines.append(f"speed-up vs torch (median): {doc['speedup_vs_torch']:.2f}x")
    if "matmul_peak_gflop_per_s" in doc:
        peak = doc["matmul_peak_gflop_per_s"]
        lines.append(
            "4096^3 matmul: "
            + ", ".join(f"{k.replace('_', ' ')} {v:.0f} GFLOP/s" for k, v in peak.items())
        )
    lines.append(f"peak RSS {doc['peak_rss_mb']:.0f} MB")
    return "\n".join(lines)
