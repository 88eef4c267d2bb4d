"""`pointocc predict`: a model directory over a whole source, serially or on Ray workers."""

from __future__ import annotations

import argparse
import json
import sys

from .options import SOURCES, add_large_sweeps, add_provider, bounds, progress


def _cmd_predict(args: argparse.Namespace) -> int:
    from ..predict import PredictJob, run_predict

    if args.address and not args.workers:
        raise ValueError("--address names the Ray cluster the --workers run on: give --workers N")
    job = PredictJob(
        model=args.model,
        data=args.data,
        out=args.out,
        split=args.split,
        threads=args.threads,
        pipeline={
            "provider": args.provider,
            "precision": args.precision,
            "bounds": bounds(args),
            "point_chunk": args.point_chunk,
            "drop_invalid": args.drop_invalid,
        },
    )
    log = (lambda s: print(s, file=sys.stderr)) if args.json else print
    with progress(args, "predict") as bar:
        summary = run_predict(
            job,
            workers=args.workers,
            address=args.address,
            log=lambda s: bar.print(s) if bar.enabled else log(s),
            progress=bar,
        )
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(_format(summary))
    if summary["failed"]:
        print(
            f"pointocc predict: {len(summary['failed'])} frames failed (listed above and in "
            f"{args.out}/manifest.jsonl); rerun the same command to try them again",
            file=sys.stderr,
        )
        return 1
    return 0


def _format(s: dict) -> str:
    where = "in this process" if not s["workers"] else f"on {s['workers']} Ray workers"
    rate = "-" if s["frames_per_s"] is None else f"{s['frames_per_s']:.3f}"
    return (
        f"predicted {s['predicted']} of {s['frames']} frames {where} ({s['threads'] or 'default'} "
        f"threads each), {s['skipped']} already done, {len(s['failed'])} failed: {rate} "
        f"frames/s after {s['startup_seconds']:.1f} s of start-up; outputs and manifest.jsonl "
        f"in {s['out']}"
    )


def whole(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected 0 or more, got {value}")
    return value


def positive(text: str) -> int:
    value = whole(text)
    if value == 0:
        raise argparse.ArgumentTypeError("expected 1 or more, got 0")
    return value


def add_parsers(sub) -> None:
    p = sub.add_parser(
        "predict",
        help="a model directory over a whole source: one output file per frame and a manifest, "
        "resumable, serially or on Ray workers",
    )
    p.add_argument("--model", required=True, help="an exported model directory")
    p.add_argument("--data", required=True, help=f"the frames to predict: {SOURCES}")
    p.add_argument(
        "--split",
        choices=("val", "train"),
        default="val",
        help="the source's split (default val, as `pointocc eval`)",
    )
    p.add_argument(
        "--out",
        required=True,
        metavar="DIR",
        help="the output folder: <frame>_lidarseg.bin (seg) or <frame>_occupancy.npz (occ) per "
        "frame and manifest.jsonl; a rerun skips the frames already done and valid",
    )
    p.add_argument(
        "--workers",
        type=whole,
        default=0,
        metavar="N",
        help="Ray actors, each holding one pipeline (default 0: serially, in this process; "
        "needs pointocc[cluster])",
    )
    p.add_argument(
        "--threads",
        type=positive,
        default=None,
        metavar="T",
        help="onnxruntime threads per worker (default: the cores over the workers, so each "
        "core is used once; serially, onnxruntime's default)",
    )
    p.add_argument(
        "--address",
        default=None,
        metavar="HOST:PORT",
        help="the Ray cluster to run the workers on (`ray start --head`; default: a local Ray "
        "started for the run); every node needs pointocc and the model directory's path",
    )
    p.add_argument(
        "--drop-invalid",
        action="store_true",
        help="drop points out of bounds instead of refusing the frame",
    )
    add_large_sweeps(p)
    add_provider(p)
    p.add_argument("--json", action="store_true", help="print the run's summary as JSON")
    p.set_defaults(func=_cmd_predict)
