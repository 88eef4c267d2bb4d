"""Pictures: `pointocc render` and `pointocc plot`."""

from __future__ import annotations

import argparse
import json

from pointocc_runtime.config import PRESETS

from .options import (
    SOURCES,
    add_points,
    add_provider,
    threads_arg,
)


def _cmd_render(args: argparse.Namespace) -> int:
    from ..viz.command import run_render

    doc = run_render(args)
    text = f"wrote {doc['png']}: {', '.join(doc['panels'])}"
    print(json.dumps(doc, indent=2) if args.json else text)
    return 0


def _cmd_plot(args: argparse.Namespace) -> int:
    from ..viz.plot import plot_run

    doc = plot_run(args.run_dir, args.out)
    text = f"wrote {doc['png']} ({doc['iterations']} iterations, {doc['epochs']} epochs)"
    print(json.dumps(doc, indent=2) if args.json else text)
    return 0


def add_parsers(sub) -> None:
    names = ", ".join(PRESETS)
    sources = SOURCES

    p = sub.add_parser("render", help="draw a prediction (and its ground truth) into a PNG")
    p.add_argument("--out", required=True, metavar="PNG", help="the picture to write")
    p.add_argument("--pred", default=None, metavar="FILE",
                   help="a saved prediction (infer --out: .npy, .npz, .bin)")  # fmt: skip
    p.add_argument("--model", default=None, metavar="DIR", help="run this model directory instead")
    add_points(p)
    p.add_argument(
        "--data", default=None, metavar="SPEC",
        help=f"take the points and ground truth of a frame of this source: {sources}",
    )  # fmt: skip
    p.add_argument("--frame", type=int, default=0, help="which frame of --data (default 0)")
    p.add_argument(
        "--labels", default=None, metavar="FILE",
        help="ground truth: .bin point labels, .npy grid or OpenOccupancy [M, 4] rows, .npz",
    )  # fmt: skip
    p.add_argument(
        "--config", default=None,
        help=f"class set and grid ({names}; default: the model's, or by shape)",
    )  # fmt: skip
    p.add_argument("--title", default=None, help="the picture's title")
    p.add_argument("--threads", type=threads_arg, default=None, help="onnxruntime intra-op threads")
    add_provider(p)
    p.add_argument("--json", action="store_true", help="print one JSON document")
    p.set_defaults(func=_cmd_render)

    p = sub.add_parser("plot", help="draw a training run's curves (loss, lr, mIoU, per-class IoU)")
    p.add_argument("run_dir", metavar="RUN_DIR", help="the --out folder of `pointocc train`")
    p.add_argument("--out", default=None, metavar="PNG", help="default RUN_DIR/curves.png")
    p.add_argument("--json", action="store_true", help="print one JSON document")
    p.set_defaults(func=_cmd_plot)
