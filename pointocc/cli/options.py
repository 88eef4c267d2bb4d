"""What several commands share: option types and groups, the points and the pipeline they ask
for."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

#: The `--data` sources, as the commands that read one name them.
SOURCES = (
    "synthetic[:N], folder:PATH[:GLOB], nuscenes:ROOT[:VER[:OCCROOT]], "
    "occ3d:ROOT:VER:OCC3DROOT, semantickitti:PATH"
)


def progress(args: argparse.Namespace, label: str, total: int | None = None):
    """A progress line on a terminal's stderr; silent with --json or when not a terminal."""
    from ..progress import Progress

    return Progress(label, total, enabled=False if getattr(args, "json", False) else None)


def load_points(args: argparse.Namespace):
    from .recording import bag_points, column_map

    if getattr(args, "bag", None):
        if args.points:
            raise ValueError("give the points with --points FILE or --bag REC, not both")
        return bag_points(args)
    return read_sweep(args.points, args.format, column_map(args))


def read_sweep(path: str | None, fmt: str | None, columns=None):
    """The points of file `path` (`fmt`: its format, None: by extension; `columns`: a PCD's
    ColumnMap), or with no path a generated sweep."""
    from pointocc_runtime.io import guess_format, read_points
    from pointocc_runtime.recording.fields import DEFAULT_COLUMNS
    from pointocc_runtime.synthetic import toy_sweep

    if path is None:
        print("no --points given: using a generated 30,000-point sweep", file=sys.stderr)
        return toy_sweep(30_000, seed=0)
    if columns not in (None, DEFAULT_COLUMNS) and (fmt or guess_format(path)) != "pcd":
        raise ValueError(
            f"--intensity-field, --intensity-scale, --fill-intensity and --ring-field choose a "
            f"PCD's or a recording's fields; {Path(path).name} is not a .pcd"
        )
    return read_points(path, fmt, columns)


def open_pipeline(args: argparse.Namespace):
    """The model directory's pipeline on the providers and precision the options ask for."""
    from pointocc_runtime.pipeline import Pipeline

    return Pipeline.from_dir(
        args.model, threads=getattr(args, "threads", None), provider=args.provider,
        precision=args.precision, drop_invalid=getattr(args, "drop_invalid", False),
        bounds=bounds(args), point_chunk=getattr(args, "point_chunk", None),
    )  # fmt: skip


def bounds(args: argparse.Namespace):
    """The PointBounds of --max-coordinate / --intensity (the defaults where not given)."""
    from pointocc_runtime.preprocess import DEFAULT_BOUNDS, PointBounds

    coordinate = getattr(args, "max_coordinate", None)
    intensity = getattr(args, "intensity", None)
    if coordinate is None and intensity is None:
        return DEFAULT_BOUNDS
    return PointBounds(
        max_coordinate=DEFAULT_BOUNDS.max_coordinate if coordinate is None else coordinate,
        intensity=DEFAULT_BOUNDS.intensity if intensity is None else intensity,
    )


def add_large_sweeps(p: argparse.ArgumentParser) -> None:
    """The options of commands that run a model directory on raw sweeps: bounds, chunks."""
    p.add_argument(
        "--max-coordinate", type=positive_float, default=None, metavar="M",
        help="refuse (or with --drop-invalid drop) points with |x|, |y| or |z| beyond M metres "
        "(default 1000)",
    )  # fmt: skip
    p.add_argument(
        "--intensity", type=intensity_range, default=None, metavar="LO,HI",
        help="the valid range of column 4 (default 0,255 as nuScenes; 0,1 for KITTI remission)",
    )  # fmt: skip
    p.add_argument(
        "--point-chunk", type=point_chunk_arg, default=None, metavar="N",
        help="run the projector over chunks of N points, in memory bounded whatever the sweep's "
        "size (default: chunks of 32768 above 524288 points; 0: always whole)",
    )  # fmt: skip


def add_points(p: argparse.ArgumentParser) -> None:
    from .recording import add_column_options

    p.add_argument("--points", default=None, help="point file (default: a generated sweep)")
    p.add_argument(
        "--format",
        default=None,
        choices=["nuscenes", "kitti", "npy", "pcd"],
        help="point file format (default: by extension: .pcd.bin, .bin, .npy, .pcd)",
    )
    add_column_options(p)


def add_provider(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--provider", default="cpu", metavar="SPEC",
        help="where the graphs run: cpu (default), openvino, cuda, tensorrt (that provider on "
        "the graphs it measured faster on, cpu elsewhere), or graph=provider pairs such as "
        "backbone=openvino,head=cpu (* = every graph), a pair's precision after a colon "
        "(head=openvino:fp32), or tuned (what pointocc tune measured fastest on this machine, "
        "MODEL/placement.json; or a placement file's path); never falls back silently",
    )  # fmt: skip
    p.add_argument(
        "--precision", default="fp32", choices=["fp32", "bf16", "fp16"],
        help="fp32: exact (default); bf16 on openvino, fp16 on tensorrt (faster, approximate; "
        "graphs on other providers stay fp32)",
    )  # fmt: skip


def positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (value > 0 and value < float("inf")):
        raise argparse.ArgumentTypeError(f"expected a positive finite number, got {text!r}")
    return value


def intensity_range(text: str) -> tuple[float, float]:
    """--intensity LO,HI: two finite numbers, LO < HI."""
    parts = text.split(",")
    try:
        lo, hi = (float(v) for v in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected LO,HI such as 0,255, got {text!r}") from None
    if not (-float("inf") < lo < hi < float("inf")):
        raise argparse.ArgumentTypeError(f"expected finite LO < HI, got {text!r}")
    return lo, hi


def point_chunk_arg(text: str) -> int:
    """--point-chunk: 0 (always whole) or at least 2 points."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected a whole number of points, got {text!r}"
        ) from None
    if value < 0 or value == 1:
        raise argparse.ArgumentTypeError(f"expected 0 (always whole) or at least 2, got {value}")
    return value


def threads_arg(text: str) -> int:
    """--threads: a whole number from 1 to the cores this process may use."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected a whole number of threads, got {text!r}"
        ) from None
    if not 1 <= value <= (cores or 1):
        raise argparse.ArgumentTypeError(
            f"expected 1 to {cores} (the cores this process may use), got {value}"
        )
    return value
