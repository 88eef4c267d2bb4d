"""Soak: many frames of a generated sweep stream through one pipeline; memory and latency drift.

    python benchmarks/soak.py --model MODEL_DIR [--frames 1000] [--points 30000] [--json]

The generated stream (`pointocc_runtime.stream.generated_sequence`) repeats exactly every
`--period` sweeps, so the key frame right after warm-up and the last key frame congruent to it
merge bit-identical clouds: their labels must be equal. Reports:
    - resident memory (VmRSS) after warm-up and at the end, and its growth (goal: < 50 MB);
    - latency drift: p50 of the last 100 frames against the first 100 after warm-up;
    - throughput (frames/s) against 1 / p50 latency;
    - whether the repeated frame's labels are identical.
Every sweep is a key frame (answered at the sweep rate), each merging its `--sweeps` earlier.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from pointocc_runtime.pipeline import Pipeline
from pointocc_runtime.stream import TRAINING_SWEEPS, generated_sequence


def rss_mb() -> float:
    """Resident set size of this process in MB (Linux /proc)."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    raise RuntimeError("no VmRSS line in /proc/self/status (the soak needs Linux)")


def soak(args: argparse.Namespace) -> dict:
    pipeline = Pipeline.from_dir(args.model, threads=args.threads)
    sweeps = TRAINING_SWEEPS[pipeline.config.task] if args.sweeps is None else args.sweeps
    # the first repeated frame: after warm-up and with a full buffer
    first = max(args.warmup, sweeps)
    last = first + (args.frames - 1 - first) // args.period * args.period
    if last == first:
        raise SystemExit(f"--frames {args.frames} leaves no repeat of frame {first} (period "
                         f"{args.period}); use more frames or a shorter period")  # fmt: skip
    latency = np.zeros(args.frames)
    trace: list[tuple[int, float]] = []
    kept: dict[int, np.ndarray] = {}
    state = {"rss_warm": None}

    def on_frame(frame) -> None:
        latency[frame.index] = frame.latency
        if frame.index in (first, last):
            kept[frame.index] = frame.labels.copy()
        if frame.index + 1 == args.warmup:
            state["rss_warm"] = rss_mb()
        if (frame.index + 1) % args.trace_every == 0:
            trace.append((frame.index + 1, round(rss_mb(), 1)))
            if args.verbose:
                print(f"frame {frame.index + 1}: RSS {rss_mb():.0f} MB, latency "
                      f"{frame.latency:.0f} ms", file=sys.stderr)  # fmt: skip

    t0 = time.perf_counter()
    report = pipeline.stream(
        generated_sequence(args.frames, num_points=args.points, period=args.period),
        sweeps_per_frame=sweeps, overlap=not args.sequential, warmup=args.warmup,
        on_frame=on_frame,
    )  # fmt: skip
    wall = time.perf_counter() - t0
    rss_end = rss_mb()
    after = latency[args.warmup :]
    head, tail = np.median(after[:100]), np.median(after[-100:])
    return {
        "model": str(args.model),
        "frames": report.frames,
        "points_per_sweep": args.points,
        "sweeps_per_frame": sweeps,
        "overlap": report.overlap,
        "wall_s": round(wall, 1),
        "rss_mb_after_warmup": round(state["rss_warm"], 1),
        "rss_mb_end": round(rss_end, 1),
        "rss_growth_mb": round(rss_end - state["rss_warm"], 1),
        "latency_p50_first_100_ms": round(float(head), 2),
        "latency_p50_last_100_ms": round(float(tail), 2),
        "latency_drift_pct": round(100 * (tail / head - 1), 1),
        "fps": round(report.fps, 3),
        "one_over_latency_p50": round(1e3 / report.percentiles["latency"]["p50"], 3),
        "repeated_frames": [first, last],
        "repeated_frame_identical": bool(np.array_equal(kept[first], kept[last])),
        "rss_trace_mb": trace,
        "ms": report.percentiles,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", required=True, help="model directory")
    p.add_argument("--frames", type=int, default=1000)
    p.add_argument("--points", type=int, default=30_000, help="points per generated sweep")
    p.add_argument("--sweeps", type=int, default=None, help="earlier sweeps per frame")
    p.add_argument("--period", type=int, default=50, help="sweeps before the stream repeats")
    p.add_argument("--warmup", type=int, default=20, help="frames before the first RSS reading")
    p.add_argument("--threads", type=int, default=None, help="onnxruntime intra-op threads")
    p.add_argument("--sequential", action="store_true", help="no overlap of consecutive frames")
    p.add_argument("--trace-every", type=int, default=100, help="RSS reading every N frames")
    p.add_argument("--verbose", action="store_true", help="progress on stderr")
    p.add_argument("--json", action="store_true", help="print one JSON document")
    args = p.parse_args(argv)
    if args.frames < args.warmup + 200:
        p.error(f"--frames must be at least --warmup + 200 ({args.warmup + 200}) for the drift")
    doc = soak(args)
    if args.json:
        print(json.dumps(doc, indent=2))
    else:
        print(
            f"{doc['frames']} frames, {doc['points_per_sweep']} points x "
            f"{doc['sweeps_per_frame'] + 1} sweeps, {doc['wall_s']} s\n"
            f"RSS {doc['rss_mb_after_warmup']} MB after warm-up -> {doc['rss_mb_end']} MB "
            f"(+{doc['rss_growth_mb']} MB)\n"
            f"latency p50 {doc['latency_p50_first_100_ms']} ms (first 100) -> "
            f"{doc['latency_p50_last_100_ms']} ms (last 100): {doc['latency_drift_pct']:+}%\n"
            f"{doc['fps']} frames/s; 1 / p50 latency {doc['one_over_latency_p50']} /s\n"
            f"frames {doc['repeated_frames']} identical: {doc['repeated_frame_identical']}"
        )
    ok = doc["repeated_frame_identical"] and doc["rss_growth_mb"] < 50
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
