"""Peak memory (RSS) of the runtime against the number of points, each run in a fresh process.

    python benchmarks/memory.py --model m/seg --points 1000000 5000000
    python benchmarks/memory.py --model m/occ --points 5000000 --projector whole

The points are spread uniformly over the model's cylinder (x, y within its radius, z over its
height, intensity 0..255, a ring index), the worst case for the planes: every cell occupied. Each
(points, projector) pair runs `Pipeline.segment` or `Pipeline.occupancy` once in a child process
and reports its peak RSS (getrusage, the same figure as `/usr/bin/time -v`) and wall time.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time

import numpy as np

PROJECTORS = {"auto": None, "whole": 0, "split": "split"}


def uniform_points(n: int, config, seed: int = 0) -> np.ndarray:
    """float32 [n, 5] points uniform over the config's cylinder (area-uniform in x, y)."""
    rng = np.random.default_rng(seed)
    radius = config.range_max[0]
    r = radius * np.sqrt(rng.uniform(0, 1, n))
    a = rng.uniform(-np.pi, np.pi, n)
    z = rng.uniform(config.range_min[2], config.range_max[2], n)
    out = np.empty((n, 5), np.float32)
    out[:, 0], out[:, 1], out[:, 2] = r * np.cos(a), r * np.sin(a), z
    out[:, 3] = rng.uniform(0, 255, n)
    out[:, 4] = rng.integers(0, 32, n)
    return out


def child(model: str, n: int, projector: str, threads: int | None) -> dict:
    from pointocc_runtime.pipeline import Pipeline
    from pointocc_runtime.split import POINT_CHUNK

    chunk = POINT_CHUNK if projector == "split" else PROJECTORS[projector]
    pipeline = Pipeline.from_dir(model, threads=threads, point_chunk=chunk)
    points = uniform_points(n, pipeline.config)
    t0 = time.perf_counter()
    if pipeline.config.task == "seg":
        pipeline.segment(points)
    else:
        pipeline.occupancy(points)
    return {
        "points": n,
        "projector": projector,
        "split_chunk": pipeline.split_chunk(n),
        "seconds": round(time.perf_counter() - t0, 2),
        "stages_ms": {k: round(v) for k, v in pipeline.timings.items()},
        "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", required=True, help="model directory")
    parser.add_argument("--points", type=int, nargs="+", default=[1_000_000, 5_000_000])
    parser.add_argument("--projector", choices=PROJECTORS, nargs="+", default=["auto"])
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(json.dumps(child(args.model, args.points[0], args.projector[0], args.threads)))
        return
    for n in args.points:
        for projector in args.projector:
            cmd = [sys.executable, __file__, "--child", "--model", args.model, "--points", str(n)]
            cmd += ["--projector", projector]
            cmd += ["--threads", str(args.threads)] if args.threads else []
            done = subprocess.run(cmd, capture_output=True, text=True)
            if done.returncode != 0:
                tail = done.stderr.strip().splitlines()[-1:] or ["(no message)"]
                print(json.dumps({"points": n, "projector": projector, "failed": tail[0]}))
            else:
                print(done.stdout.strip().splitlines()[-1], flush=True)


if __name__ == "__main__":
    main()
