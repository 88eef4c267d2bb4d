"""`pointocc render`: from files, a model directory or a data source frame to a PNG.

The prediction comes from a file (`--pred`, what `pointocc infer --out` wrote) or from running a
model directory (`--model`) on the points; the ground truth from a file (`--labels`) or from a
data source frame (`--data`, `--frame`). Without a prediction the ground truth is drawn alone.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np

from pointocc_runtime.config import PRESETS, PointOccConfig, get_config


def load_labels(path: str | Path, config: PointOccConfig | None = None) -> np.ndarray:
    """Labels from a file: `.bin` raw uint8 (a lidarseg file), `.npy` an array (a grid, point
    labels, or OpenOccupancy's sparse [M, 4] rows (z, y, x, class), made dense on `config`'s grid),
    `.npz` its `labels` array (`pointocc infer --out`).

    Raises:
        FileNotFoundError, ValueError: a missing file, another extension or npz layout.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no label file at {path}")
    suffix = path.suffix.lower()
    if suffix == ".bin":
        return np.fromfile(path, np.uint8)
    if suffix == ".npy":
        array = np.load(path, allow_pickle=False)
        if array.ndim == 2 and array.shape[1] == 4 and config is not None and config.task == "occ":
            from ..data.nuscenes import openoccupancy_dense

            return openoccupancy_dense(array, config.occ_size)
        return array
    if suffix == ".npz":
        with np.load(path, allow_pickle=False) as f:
            if "labels" not in f.files:
                raise ValueError(
                    f"{path.name}: expected an npz with a `labels` array (pointocc infer --out), "
                    f"found {f.files}"
                )
            return f["labels"]
    raise ValueError(f"{path.name}: labels are read from .bin, .npy or .npz files")


def config_for_shape(shape: tuple[int, ...]) -> PointOccConfig:
    """The preset a label array's shape implies: an occupancy preset whose grid is that shape, or
    `seg` (nuScenes-16) for per-point labels."""
    if len(shape) == 1:
        return get_config("seg")
    if len(shape) == 3:
        for config in PRESETS.values():
            if config.task == "occ" and tuple(config.occ_size) == tuple(shape):
                return config
    raise ValueError(
        f"cannot tell the config of labels of shape {list(shape)}: expected [N] point labels or "
        "the grid of an occupancy preset (e.g. [512, 512, 40]); pass --config or --model"
    )


def _config(args: argparse.Namespace, arrays: list[np.ndarray]) -> PointOccConfig:
    if args.model:
        from pointocc_runtime.model_dir import read_model_dir

        return read_model_dir(args.model, verify=False).config
    if args.config:
        return get_config(args.config)
    if arrays:
        return config_for_shape(arrays[0].shape)
    raise ValueError("--data needs --model or --config: the grid and class set of its frames")


def run_render(args: argparse.Namespace, log=print) -> dict[str, Any]:
    """The `render` subcommand: returns {"png", "panels", "legend", "frame"}."""
    from pointocc_runtime.io import read_points

    from .render import render

    if args.pred and args.model:
        raise ValueError("give --pred FILE (a saved prediction) or --model DIR (run it), not both")
    given = [load_labels(p) for p in (args.pred, args.labels) if p]
    config = _config(args, given)
    pred = load_labels(args.pred, config) if args.pred else None
    gt = load_labels(args.labels, config) if args.labels else None
    points, name = None, None
    if args.data:
        from ..data.sources import open_source

        source = open_source(args.data, config, "val")
        if not 0 <= args.frame < len(source):
            raise ValueError(f"--frame {args.frame}: {args.data} has frames 0..{len(source) - 1}")
        frame = source[args.frame]
        points, name = frame.points, frame.name
        if gt is None:
            gt = frame.occupancy if config.task == "occ" else frame.point_labels
    if args.points:
        from ..cli.recording import column_map

        points = read_points(args.points, args.format, column_map(args))
        name = Path(args.points).name
    if args.model:
        from pointocc_runtime.pipeline import Pipeline

        if points is None:
            raise ValueError("--model runs on points: give --points FILE or --data SPEC")
        pipeline = Pipeline.from_dir(
            args.model, threads=args.threads, provider=args.provider, precision=args.precision
        )
        pred = pipeline.segment(points) if config.task == "seg" else pipeline.occupancy(points)
    if pred is None and gt is None:
        raise ValueError("nothing to draw: give --pred, --model, --labels or --data")
    title = args.title or " - ".join(
        t for t in (config.name, name, "ground truth" if pred is None else None) if t
    )
    doc = render(args.out, config, pred, gt, points, title)
    doc["frame"] = name
    return doc
