"""Can the training stack fit one frame? Train a preset on a single frame and evaluate on it.

    python benchmarks/overfit.py --config nano-seg \
        --data "folder:../shared/data/nuscenes_seq:frame00_points.bin"
    python benchmarks/overfit.py --config nano-occ --data synthetic:1

Prints the frame's mIoU every `--every` iterations and the wall time, and exits 0 when the last
mIoU reaches `--target` (a percentage). The frame is repeated `--every` times per epoch, so
the trainer's end-of-epoch evaluation runs every `--every` iterations.

Occupancy is fitted on the training grid, the grid the head answers and the loss compares
with the labels ("training_grid" in `pointocc.evaluate`), so the overfit is measured there.
For nano-occ (occ_coarse_ratio 1) that is the full grid. At the paper's ratio 2 it is the grid
coarsened by 2 against the 2 x 2 x 2-reduced labels; the benchmark's full-grid mIoU is printed
beside it, with what a perfect fit of the training grid scores on the full grid ("coarse_fit"):
on a 128 x 128 x 16 grid the coarsening alone keeps that near 50%.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from collections.abc import Sequence

from pointocc.data.sources import open_source
from pointocc.evaluate import coarse_fit_labels, training_labels
from pointocc.metrics import ConfusionMatrix, openoccupancy_metrics
from pointocc.train import Trainer, TrainSettings
from pointocc_runtime.config import get_config

#: mIoU (%) a preset must reach on the one frame it is trained on (occ: on the training grid).
TARGETS = {"seg": 90.0, "occ": 80.0}


class Repeated(Sequence):
    """Frame 0 of a source, `times` times."""

    def __init__(self, source: Sequence, times: int):
        self.frame, self.times = source[0], times

    def __len__(self) -> int:
        return self.times

    def __getitem__(self, i: int):
        if not 0 <= i < self.times:
            raise IndexError(i)
        return self.frame


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default="nano-seg")
    p.add_argument("--data", required=True, help="a data source; its frame 0 is fitted")
    p.add_argument("--iters", type=int, default=500)
    p.add_argument("--every", type=int, default=100, help="iterations between evaluations")
    # one frame: a larger step and a short warm-up than the paper's run (2e-4, 500 iterations)
    p.add_argument("--lr", type=float, default=2e-3)
    p.add_argument("--warmup", type=int, default=20)
    p.add_argument("--augment", action="store_true", help="keep the segmentation augmentation")
    p.add_argument(
        "--target", type=float, default=None, help="mIoU %% to reach (default: 90 seg, 80 occ)"
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)

    config = get_config(args.config)
    occ = config.task == "occ"
    if args.target is None:
        args.target = TARGETS[config.task]
    frame_source = open_source(args.data, config, "train")
    train = Repeated(frame_source, args.every)
    settings = TrainSettings(
        iters=args.iters, lr=args.lr, warmup_iters=args.warmup, seed=args.seed,
        augment=args.augment, log_every=args.every,
    )  # fmt: skip
    curve = []
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as out:
        val = Repeated(frame_source, 1)
        evaluated = []  # wall time of each evaluation, from the trainer's log line

        def log(line: str) -> None:
            if "val mIoU" in line:
                evaluated.append(time.perf_counter() - t0)

        trainer = Trainer(config, train, out, settings, val, log=log)
        trainer.fit()
        for doc, seconds in zip(trainer.history, evaluated):
            point = {"iter": doc["iter"], "miou": pct(doc["miou"]), "s": seconds}
            if occ:  # the fit is measured on the training grid; the full grid beside it
                point["miou"] = pct(doc["training_grid"]["miou"])
                point["full_grid_miou"] = pct(doc["miou"])
            curve.append(point)
            if not args.json:
                full = f"  full grid {point['full_grid_miou']:6.2f}%" if occ else ""
                print(f"iter {doc['iter']:5d}  mIoU {point['miou']:6.2f}%{full}  {seconds:5.0f} s")
    seconds = time.perf_counter() - t0
    final = curve[-1]["miou"] if curve else 0.0
    reached = next((c["s"] for c in curve if c["miou"] >= args.target), None)
    doc = {"config": config.name, "data": args.data, "iters": args.iters, "lr": args.lr,
           "warmup": args.warmup, "final_miou": final, "seconds": seconds,
           "target": args.target, "seconds_to_target": reached, "curve": curve}  # fmt: skip
    if occ:
        doc["measured_on"] = "training grid"
        doc["coarse_fit_miou"] = pct(coarse_fit_miou(val.frame.occupancy, config))
    if args.json:
        print(json.dumps(doc, indent=2))
    else:
        where = " on the training grid" if occ else ""
        print(f"{config.name}: mIoU {final:.2f}%{where}, {args.iters} iterations, {seconds:.0f} s")
        if occ:
            print(f"full grid: a perfect training-grid fit scores {doc['coarse_fit_miou']:.2f}%")
    return 0 if final >= args.target else 1


def coarse_fit_miou(occupancy, config) -> float | None:
    """The full-grid mIoU of a perfect fit of the training grid: no model involved."""
    target = training_labels(occupancy, config.occ_coarse_ratio)
    fit = coarse_fit_labels(target, config.num_classes, config.occ_coarse_ratio)
    cm = ConfusionMatrix(config.num_classes)
    cm.update(fit, occupancy, mask=occupancy != 255)
    return openoccupancy_metrics(cm)["miou"]


def pct(value: float | None) -> float:
    return 100 * (value or 0.0)


if __name__ == "__main__":
    sys.exit(main())
