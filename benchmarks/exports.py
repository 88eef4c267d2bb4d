"""Two exports of one model side by side: their projector and grid head, alternately, on one frame.

    python benchmarks/exports.py --models old/occ-t new/occ-t --points sweep.pcd.bin \
        --provider '*=openvino' --grid-chunks 128,256 --runs 10 [--json]

For a change to how a graph is written (the same weights, another form of the same function),
against the directory exported before it. Each model directory gets the same sweep through its
own pipeline (`--provider`, as `pointocc infer` takes it); then every round runs, for each
directory in turn, the whole-sweep projector once and the grid head over all of a frame's calls
at each `--grid-chunks` size, so every variant sees the same machine state. Reports each
variant's median ms, and the median over rounds of its time divided by the first variant's in
the same round (this machine's speed drifts by tens of percent within minutes; a ratio taken
within one round does not). Also reports how far each variant's planes and coarse logits are
from the first's (max_rel; 0 is bitwise) and whether the coarse argmax agrees.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

from pointocc_runtime import Pipeline, read_model_dir, read_points
from pointocc_runtime.pipeline import projector_feed
from pointocc_runtime.tune import max_rel


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--models", nargs="+", required=True, help="model directories, first = reference"
    )
    ap.add_argument("--points", required=True)
    ap.add_argument("--provider", default="cpu")
    ap.add_argument("--precision", default=None)
    ap.add_argument(
        "--grid-chunks",
        default=None,
        help="columns per grid_head call, e.g. 128,256 (default: each directory's own)",
    )
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()

    points = read_points(args.points)
    chunks = [int(c) for c in args.grid_chunks.split(",")] if args.grid_chunks else [None]
    state, variants, ref = {}, [], None
    for path in args.models:
        pipe = Pipeline(
            read_model_dir(path), args.threads, args.provider, args.precision, point_chunk=0
        )
        feed = projector_feed(pipe.prepare(points))
        planes = pipe.sessions["projector"].run(feed)
        tpv = pipe.encode(planes) if pipe.config.task == "occ" else None
        state[path] = (pipe, feed, tpv)
        for chunk in chunks if tpv is not None else [None]:
            logits = pipe.grid_logits(tpv, chunk).copy() if tpv is not None else None
            key = f"{path} @ {chunk or pipe.model.grid_chunk}" if tpv is not None else path
            ref = ref or (planes, logits)
            check = {"planes_max_rel": max(max_rel(a, b) for a, b in zip(planes, ref[0]))}
            if logits is not None:
                check["logits_max_rel"] = max_rel(logits, ref[1])
                check["argmax_agree"] = float((logits.argmax(0) == ref[1].argmax(0)).mean())
            variants.append((key, path, chunk, check))
    times = {key: {"projector": [], "grid_head": []} for key, *_ in variants}
    for _ in range(args.runs):
        for key, path, chunk, _ in variants:
            pipe, feed, tpv = state[path]
            t0 = time.perf_counter()
            pipe.sessions["projector"].run(feed)
            times[key]["projector"].append((time.perf_counter() - t0) * 1e3)
            if tpv is not None:
                t0 = time.perf_counter()
                pipe.grid_logits(tpv, chunk)
                times[key]["grid_head"].append((time.perf_counter() - t0) * 1e3)
    first = variants[0][0]
    doc = {"points": len(points), "provider": args.provider, "runs": args.runs, "variants": {}}
    for key, _, _, check in variants:
        row = {}
        for stage, t in times[key].items():
            if not t:  # a segmentation model has no grid head
                continue
            ratio = [a / b for a, b in zip(t, times[first][stage])]
            row[stage] = {"median_ms": statistics.median(t), "ratio": statistics.median(ratio)}
        doc["variants"][key] = {**row, **check}
    if args.json:
        print(json.dumps(doc, indent=2))
        return 0
    print(f"{len(points):,} points, {args.provider}, {args.runs} rounds; ratio: per-round median")
    for key, row in doc["variants"].items():
        cells = [
            f"{s} {r['median_ms']:7.0f} ms {r['ratio']:.3f}x"
            for s, r in row.items()
            if isinstance(r, dict)
        ]
        checks = ", ".join(f"{k} {v:.3g}" for k, v in row.items() if not isinstance(v, dict))
        print(f"{key}: {'; '.join(cells)} ({checks})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
