"""An occupancy training step with the head sampling the grid by grid_sample (the faithful
`TPVHead.sample`) against the sparse products training runs (`GridSampling`), alternating.

The frame's loss by each form (the same seed for drop path), then two timings, each over the
same frame, seeded weights, medians of --runs:
- the sampling alone, forward + backward of the three planes' samples at the whole grid;
- the whole step: projector, backbone, head and loss, forward + backward.

    python benchmarks/train_step.py                          # nano-occ, two threads
    python benchmarks/train_step.py --config occ-t --runs 5 --threads 1 --json
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from pointocc.data.sources import open_source
from pointocc.losses import occupancy_loss_terms
from pointocc.model import PointOcc
from pointocc.train import LossModel, frame_tensors
from pointocc_runtime.config import PLANES, get_config
from pointocc_runtime.preprocess import occupancy_queries


def timed(fn) -> float:
    """Seconds of fn() and the backward of the scalar it returns."""
    start = time.perf_counter()
    fn().backward()
    return time.perf_counter() - start


def alternate(candidates: dict, runs: int) -> dict[str, list[float]]:
    """{name: [seconds per run]}, the candidates taking turns (one untimed run each first)."""
    for fn in candidates.values():
        timed(fn)
    times: dict[str, list[float]] = {name: [] for name in candidates}
    for _ in range(runs):
        for name, fn in candidates.items():
            times[name].append(timed(fn))
    return times


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="nano-occ", help="an occupancy preset")
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--threads", type=int, default=2, help="torch threads")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    config = get_config(args.config)
    if config.task != "occ":
        parser.error(f"--config must be an occupancy preset, got {config.name} ({config.task})")
    torch.manual_seed(0)
    model = PointOcc(config).train()
    loss_model = LossModel(model)
    queries = torch.from_numpy(occupancy_queries(config))
    sampling = loss_model.occ_sampling  # what training runs

    gen = torch.Generator().manual_seed(0)
    planes = [
        torch.randn(1, config.neck_channels, *config.plane_shape(p), generator=gen).requires_grad_()
        for p in PLANES
    ]
    weight = torch.randn(queries.shape[0], config.neck_channels, generator=gen)
    head = model.tpv_aggregator
    sample_times = alternate(
        {
            "grid_sample": lambda: (head.sample(planes, queries) * weight).sum(),
            "sparse": lambda: (sampling(planes) * weight).sum(),
        },
        args.runs,
    )

    frame = open_source("synthetic:1", config, "train")[0]
    inputs, point_queries, targets = frame_tensors(
        frame, config, np.random.default_rng(0), False, "cpu"
    )

    def faithful_step():
        tpv = model.encode(*model.project(*inputs))
        logits = model.head(*tpv, queries).t()
        logits = logits.reshape(1, config.num_classes, *config.occ_coarse_size)
        return sum(occupancy_loss_terms(logits, targets["occupancy"][None]).values())

    steps = {
        "grid_sample": faithful_step,
        "sparse": lambda: loss_model(inputs, point_queries, targets)[0],
    }
    losses = {}
    for name, step in steps.items():  # the same drop-path draws for both
        torch.manual_seed(0)
        with torch.no_grad():
            losses[name] = float(step())
    step_times = alternate(steps, args.runs)
    report = {"config": config.name, "threads": args.threads, "runs": args.runs, "loss": losses}
    for stage, times in (("sampling", sample_times), ("step", step_times)):
        medians = {name: float(np.median(t)) for name, t in times.items()}
        report[stage] = {
            **{f"{name}_s": m for name, m in medians.items()},
            "speedup": medians["grid_sample"] / medians["sparse"],
            "runs_s": {name: [round(x, 4) for x in t] for name, t in times.items()},
        }
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        print(f"loss      grid_sample {losses['grid_sample']:.6f}, sparse {losses['sparse']:.6f}")
        for stage in ("sampling", "step"):
            r = report[stage]
            print(
                f"{stage:9s} grid_sample {r['grid_sample_s']:.3f} s, sparse "
                f"{r['sparse_s']:.3f} s: {r['speedup']:.2f}x"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
