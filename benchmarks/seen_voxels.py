"""Where does an occupancy model go wrong: in the voxels a LiDAR point hits, or in the rest?

    python benchmarks/seen_voxels.py --checkpoint runs/occ64/last.pt --data synthetic:8
    python benchmarks/seen_voxels.py --config nano-occ --data synthetic:8 --perfect-fit

Splits the occupied ground-truth voxels (label 1..16) of every frame into those holding at least
one point of the frame's cloud ("seen") and the rest ("unseen"), and reports for each part the
share predicted with the right class, the share predicted empty, and the recall per class. A
seen voxel is the easy case: its class is in the points. With `--perfect-fit` the prediction is
the perfect fit of the training grid (`pointocc.evaluate.coarse_fit_labels`), the reference a
trained model is measured against. Points outside the occupancy range are left out.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from pointocc.data.sources import open_source
from pointocc.evaluate import coarse_fit_labels, predict, training_labels
from pointocc.model import load_checkpoint
from pointocc_runtime.config import get_config

PARTS = ("seen", "unseen")


def seen_mask(points: np.ndarray, config) -> np.ndarray:
    """bool (X, Y, Z): the occupancy voxels holding at least one of points [N, >=3]."""
    lo, hi = np.array(config.occ_range[:3]), np.array(config.occ_range[3:])
    size = (hi - lo) / np.array(config.occ_size)
    xyz = points[:, :3].astype(np.float64)
    inside = np.all((xyz >= lo) & (xyz < hi), axis=1)
    index = np.floor((xyz[inside] - lo) / size).astype(np.int64)
    index = np.minimum(index, np.array(config.occ_size) - 1)  # float rounding at the top wall
    mask = np.zeros(config.occ_size, bool)
    mask[tuple(index.T)] = True
    return mask


def tally(source, config, predict_frame) -> dict:
    """Per part: [class id] -> (voxels, right class, predicted empty), summed over the source."""
    k = config.num_classes
    counts = {part: np.zeros((k, 3), np.int64) for part in PARTS}
    for i in range(len(source)):
        frame = source[i]
        if frame.occupancy is None:
            raise ValueError(f"frame {frame.name} has no occupancy labels")
        pred, gt = predict_frame(frame), frame.occupancy
        occupied = (gt != 0) & (gt != 255)
        seen = seen_mask(frame.points, config)
        for part, mask in zip(PARTS, (occupied & seen, occupied & ~seen)):
            g, p = gt[mask].astype(np.int64), pred[mask]
            np.add.at(counts[part], (g, 0), 1)
            np.add.at(counts[part], (g, 1), (p == g).astype(np.int64))
            np.add.at(counts[part], (g, 2), (p == 0).astype(np.int64))
    return counts


def summary(counts: dict, names) -> dict:
    out = {}
    for part, c in counts.items():
        total = c.sum(0)
        out[part] = {
            "voxels": int(total[0]),
            "right_class": float(total[1] / max(total[0], 1)),
            "predicted_empty": float(total[2] / max(total[0], 1)),
            "recall": {names[i]: float(c[i, 1] / c[i, 0]) for i in range(len(c)) if c[i, 0]},
        }
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument("--checkpoint", help="an occupancy checkpoint (`pointocc train`)")
    which.add_argument("--config", help="a preset, with --perfect-fit")
    p.add_argument("--data", default="synthetic:8", help="a source with occupancy labels")
    p.add_argument(
        "--split", choices=("val", "train"), default="val",
        help="the source's split: val (held-out scenes) or train (the scenes a run fitted)",
    )  # fmt: skip
    p.add_argument(
        "--perfect-fit", action="store_true",
        help="score a perfect fit of the training grid instead of a model (with --checkpoint, "
        "only its config is read)",
    )  # fmt: skip
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    if args.config and not args.perfect_fit:
        p.error("--config needs --perfect-fit (a model needs --checkpoint)")

    model = load_checkpoint(args.checkpoint) if args.checkpoint else None
    config = model.config if model is not None else get_config(args.config)
    if config.task != "occ":
        p.error(f"{config.name} is a segmentation config; this measures occupancy")
    if args.perfect_fit:

        def predict_frame(frame):
            target = training_labels(frame.occupancy, config.occ_coarse_ratio)
            return coarse_fit_labels(target, config.num_classes, config.occ_coarse_ratio)

    else:

        def predict_frame(frame):
            return predict(model, frame.points)

    source = open_source(args.data, config, args.split)
    doc = summary(tally(source, config, predict_frame), config.class_names)
    if args.json:
        print(json.dumps(doc, indent=2))
    else:
        for part, d in doc.items():
            right, empty = 100 * d["right_class"], 100 * d["predicted_empty"]
            print(
                f"{part:7s} {d['voxels']:9d} occupied voxels: right class {right:5.1f}%, "
                f"predicted empty {empty:5.1f}%"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
