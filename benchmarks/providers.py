"""Each graph of a model directory on each execution provider and precision, side by side.

    python benchmarks/providers.py --model m/occ --points sweep.pcd.bin --runs 7 [--json]

Every graph gets the inputs of one real frame (the CPU pipeline's own intermediate results); the
placements (onnxruntime's CPU provider fp32, OpenVINO fp32, OpenVINO bf16, and whatever
`--placements` names), each in the form of the graph it runs in a pipeline (`FORM`: the heads'
one-Softplus form on OpenVINO), run it alternately in one process, so they see the same
machine state. The point head is timed on one full chunk and scaled to the frame's number of
calls, the grid head on all of a frame's calls (each reads its own side rows). Reports the
median ms per frame, the ratio to the CPU provider and the largest difference from the CPU
provider's output (of the first call) relative to its largest value. This is the measurement
behind `pointocc_runtime.providers.PREFERRED`.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np

from pointocc_runtime import Pipeline, read_points
from pointocc_runtime.config import PLANES
from pointocc_runtime.pipeline import ARENA, projector_feed
from pointocc_runtime.providers import Placement, ProviderError, check_available, graph_forms
from pointocc_runtime.sampling import point_tables
from pointocc_runtime.session import GraphSession


def frame_feeds(pipeline: Pipeline, points: np.ndarray) -> dict[str, tuple[list[dict], int]]:
    """{graph: (feeds of the calls timed, times they repeat per frame)} from one CPU run of the
    frame: the grid head's every call (their side rows differ), one call of the point head."""
    prepared = pipeline.prepare(points)
    feeds = {"projector": ([projector_feed(prepared)], 1)}
    planes = pipeline.sessions["projector"].run(feeds["projector"][0][0])
    feeds["backbone"] = ([dict(zip(PLANES, planes))], 1)
    backbone = pipeline.sessions["backbone"]
    tpv = dict(zip(backbone.contract.output_names, backbone.run(feeds["backbone"][0][0])))
    if pipeline.config.task == "occ":  # occupancy frames use the grid head only
        tables = tpv["tpv_hw"], tpv["grid_table"]
        feeds["grid_head"] = ([c.inputs(*tables) for c in pipeline.grid_chunks()], 1)
        return feeds
    chunk = pipeline.model.query_chunk
    tables = point_tables(prepared.queries[:chunk], pipeline.config)
    head = {**pipeline._feed("head", tpv), **tables}
    feeds["head"] = ([head], -(-len(prepared.queries) // chunk))
    return feeds


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", required=True)
    ap.add_argument("--points", required=True)
    ap.add_argument("--runs", type=int, default=7)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument(
        "--placements", default="cpu:fp32,openvino:fp32,openvino:bf16",
        help="provider:precision pairs to compare (the first is the reference)",
    )  # fmt: skip
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()

    placements = []
    for item in args.placements.split(","):
        provider, _, precision = item.partition(":")
        placement = Placement(provider, precision or "fp32")
        try:
            check_available(placement.provider)
        except ProviderError as err:
            print(f"skipping {item}: {err}")
            continue
        placements.append(placement)
    pipeline = Pipeline.from_dir(args.model, threads=args.threads)
    feeds = frame_feeds(pipeline, read_points(args.points))
    doc = {"model": args.model, "points": args.points, "runs": args.runs, "graphs": {}}
    for graph, (calls_fed, repeat) in feeds.items():
        contract = pipeline.model.contracts[graph]
        # each provider runs the form of the graph it would run in a pipeline (`FORM`)
        forms = {
            p.key: graph_forms({graph: p}, pipeline.model.forms).get(graph) for p in placements
        }
        sessions = {
            p.key: GraphSession(
                pipeline.model.graph_path(graph, forms[p.key]), contract, args.threads, p,
                ARENA[graph],
            )
            for p in placements
        }  # fmt: skip
        # warm-up, and the outputs of the first call
        outputs = {k: [s.run(f) for f in calls_fed][0] for k, s in sessions.items()}
        times: dict[str, list[float]] = {k: [] for k in sessions}
        for _ in range(args.runs):
            for k, s in sessions.items():
                t0 = time.perf_counter()
                for f in calls_fed:
                    s.run(f)
                times[k].append((time.perf_counter() - t0) * 1e3 * repeat)
        ref_key = placements[0].key
        ref = outputs[ref_key]
        row = {}
        for k in sessions:
            rel = max(
                float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-30))
                for a, b in zip(outputs[k], ref)
            )
            med = statistics.median(times[k])
            row[k] = {"median_ms": med, "max_rel_vs_cpu": rel, "form": forms[k]}
        for k in row:
            row[k]["speedup_vs_cpu"] = row[ref_key]["median_ms"] / row[k]["median_ms"]
        doc["graphs"][graph] = {"calls_per_frame": len(calls_fed) * repeat, **row}
    if args.json:
        print(json.dumps(doc, indent=2))
        return 0
    keys = [p.key for p in placements]
    print(f"{'graph':<10} {'calls':>6} " + " ".join(f"{k:>26}" for k in keys))
    for graph, row in doc["graphs"].items():
        cells = [
            f"{row[k]['median_ms']:9.1f} ms {row[k]['speedup_vs_cpu']:5.2f}x "
            f"{row[k]['max_rel_vs_cpu']:7.1e}"
            for k in keys
        ]
        print(f"{graph:<10} {row['calls_per_frame']:>6} " + " ".join(f"{c:>26}" for c in cells))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
