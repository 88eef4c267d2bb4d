"""Each graph of a model directory on each execution provider and precision, side by side.

    python benchmarks/providers.py --model m/occ --points sweep.pcd.bin --runs 7 [--json]

The measurement `pointocc tune` decides on (`pointocc_runtime.tune.measure`), for any list of
placements and without choosing or writing anything: every graph gets the inputs of one real
frame (the CPU pipeline's own intermediate results); the placements (onnxruntime's CPU provider
fp32, OpenVINO fp32, OpenVINO bf16, or whatever `--placements` names), each in the form of the
graph it runs in a pipeline (`FORM`: the heads' one-Softplus form on OpenVINO), run it
alternately, so they see the same machine state, one session open at a time. The point head is
timed on one full chunk and scaled to the frame's number of calls, the grid head on all of a
frame's calls. Reports the median ms per frame, the median over rounds of the first
placement's time over its own in the same round, and the largest difference from the first
placement's output (of the first call) relative to its largest value; with `--json`, also that
of its own output at one thread (`threads_rel`). This is the measurement behind
`pointocc_runtime.providers.PREFERRED`.
"""

from __future__ import annotations

import argparse
import json

from pointocc_runtime import read_points
from pointocc_runtime.providers import Placement, ProviderError, check_available
from pointocc_runtime.tune import measure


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
    points = read_points(args.points)
    graphs, _ = measure(args.model, points, placements, runs=args.runs, threads=args.threads)
    doc = {"model": args.model, "points": args.points, "runs": args.runs, "graphs": graphs}
    if args.json:
        print(json.dumps(doc, indent=2))
        return 0
    keys = list(next(iter(graphs.values())))
    print(f"{'graph':<10} " + " ".join(f"{k:>26}" for k in keys))
    for graph, row in graphs.items():
        cells = [
            f"{row[k]['median_ms']:9.1f} ms {row[k]['speedup']:5.2f}x {row[k]['max_rel']:7.1e}"
            for k in keys
        ]
        print(f"{graph:<10} " + " ".join(f"{c:>26}" for c in cells))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
