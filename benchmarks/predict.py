"""`pointocc predict` serially against Ray workers, on one machine, round after round.

    python benchmarks/predict.py --model DIR [--data synthetic:16] [--rounds 3] [--json]

Each round predicts the same frames into fresh folders twice: serially in this process with
onnxruntime's threads over every core, and on as many Ray actors as cores with one thread each.
Ray is started once beforehand, so the rounds time the steady state; its start-up (a local Ray,
the actors loading the model, the manifest) is the `startup_seconds` of the first Ray run, and
a self-started run (what the command does) is timed once at the end. Reports per engine the
median frames/s over rounds, the median over rounds of Ray's frames/s over serial's in the same
round (this machine drifts by tens of percent within minutes), and Ray's own cost per frame:
the median round trip beyond the worker's time (scheduling, transport), as a share of the
median frame.
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import tempfile
from pathlib import Path

from pointocc.predict import PredictJob, run_predict
from pointocc.predict.engine import local_cores


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", required=True, help="an exported model directory")
    ap.add_argument("--data", default="synthetic:16")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()

    import ray

    cores = local_cores()
    root = Path(tempfile.mkdtemp(prefix="predict-bench-"))
    rows: dict[str, list[dict]] = {"serial": [], "ray": []}
    try:
        ray.init(address="local", num_cpus=cores, include_dashboard=False,
                 log_to_driver=False, logging_level="warning")  # fmt: skip
        for r in range(args.rounds):
            for name, workers, threads in (("serial", 0, None), ("ray", cores, 1)):
                out = root / f"{name}-{r}"
                job = PredictJob(args.model, args.data, str(out), threads=threads)
                rows[name].append(run_predict(job, workers=workers))
                shutil.rmtree(out)
        ray.shutdown()
        own = run_predict(PredictJob(args.model, args.data, str(root / "own"), threads=1), cores)
    finally:
        if ray.is_initialized():
            ray.shutdown()
        shutil.rmtree(root, ignore_errors=True)

    def median(name, key):
        return statistics.median(row[key] for row in rows[name])

    ratios = [b["frames_per_s"] / a["frames_per_s"] for a, b in zip(rows["serial"], rows["ray"])]
    frame_ms = 1e3 * median("ray", "median_frame_seconds")
    engine_ms = median("ray", "median_engine_ms")
    doc = {
        "model": args.model,
        "data": args.data,
        "cores": cores,
        "rounds": args.rounds,
        "serial_frames_per_s": median("serial", "frames_per_s"),
        "ray_frames_per_s": median("ray", "frames_per_s"),
        "ray_over_serial": round(statistics.median(ratios), 3),
        "ray_frame_ms": round(frame_ms, 1),
        "ray_engine_ms": engine_ms,
        "ray_engine_share": round(engine_ms / frame_ms, 4),
        "ray_startup_seconds_warm": rows["ray"][0]["startup_seconds"],
        "ray_startup_seconds_own": own["startup_seconds"],
    }
    if args.json:
        print(json.dumps(doc, indent=2))
        return 0
    print(
        f"{args.data} on {cores} cores, {args.rounds} rounds (medians)\n"
        f"  serial, {cores} onnxruntime threads   {doc['serial_frames_per_s']:.3f} frames/s\n"
        f"  Ray, {cores} workers x 1 thread       {doc['ray_frames_per_s']:.3f} frames/s "
        f"({doc['ray_over_serial']:.2f}x serial in the same round)\n"
        f"  Ray's cost per frame                {engine_ms:.1f} ms of a {frame_ms:.0f} ms frame "
        f"({100 * doc['ray_engine_share']:.1f}%)\n"
        f"  start-up: {doc['ray_startup_seconds_own']:.1f} s with Ray started by the run, "
        f"{doc['ray_startup_seconds_warm']:.1f} s on a running Ray"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
