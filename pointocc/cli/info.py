"""`pointocc info` (a config, a model directory or a recording) and `pointocc demo`."""

from __future__ import annotations

import argparse
import json
import sys

from pointocc_runtime.config import PRESETS, get_config

from .options import (
    threads_arg,
)


def _cmd_info(args: argparse.Namespace) -> int:
    if args.freeze and (args.bag or args.model):
        raise ValueError("--freeze counts a config's learnable parameters: give it with --config")
    if args.bag:
        from .recording import bag_info, format_bag_info

        doc = bag_info(args.bag)
        print(json.dumps(doc, indent=2) if args.json else format_bag_info(doc))
        return 0
    if args.model:
        from ..card import format_card, model_card

        card = model_card(args.model)
        print(json.dumps(card, indent=2) if args.json else format_card(card))
        return 0
    from ..freeze import parse_freeze
    from ..info import format_info, info

    doc = info(get_config(args.config or "occ"), args.points, parse_freeze(args.freeze))
    print(json.dumps(doc, indent=2) if args.json else format_info(doc))
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from ..demo import run_demo

    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    doc = run_demo(
        get_config(args.config),
        out=args.out,
        num_points=args.points,
        seed=args.seed,
        checkpoint=args.checkpoint,
        repeats=args.repeats,
        runs=args.runs,
        log=(lambda s: print(s, file=sys.stderr)) if args.json else print,
        render=_demo_render(args),
    )
    if args.json:
        print(json.dumps(doc, indent=2))
    return 0 if doc["parity"]["passed"] else 1


def _demo_render(args: argparse.Namespace) -> str | None:
    """The demo's picture: --render PATH, or pointocc-demo.png where matplotlib is installed."""
    if args.no_render:
        return None
    if args.render:
        return args.render
    import importlib.util

    if importlib.util.find_spec("matplotlib") is None:
        print("no picture of the prediction: pip install 'pointocc[plot]' to draw one",
              file=sys.stderr)  # fmt: skip
        return None
    return "pointocc-demo.png"


def add_parsers(sub) -> None:
    names = ", ".join(PRESETS)

    p = sub.add_parser(
        "info", help="parameters, MACs and boundary shapes of a config, or a model directory's card"
    )
    which = p.add_mutually_exclusive_group()
    which.add_argument("--config", default=None, help=f"preset name ({names}; default occ)")
    which.add_argument(
        "--model", default=None, metavar="DIR",
        help="print this model directory's card: config, weights, precision, checks, file hashes",
    )  # fmt: skip
    which.add_argument(
        "--bag", default=None, metavar="REC",
        help="list a recording's topics, types, counts, cloud layouts and transform frames",
    )  # fmt: skip
    p.add_argument(
        "--points",
        type=int,
        default=None,
        help="point count N for the MAC count (default: 250,000 for occ, 34,688 for seg)",
    )
    p.add_argument(
        "--freeze", default=None, metavar="PARTS",
        help="also count the parameters left to train with the Swin blocks' attn, ffn or "
        "attn,ffn weights frozen (train --freeze)",
    )  # fmt: skip
    p.add_argument("--json", action="store_true", help="print one JSON document")
    p.set_defaults(func=_cmd_info)

    p = sub.add_parser(
        "demo", help="export, run onnxruntime on a generated sweep, print parity and timings"
    )
    p.add_argument("--config", default="nano-occ", help=f"preset name ({names})")
    p.add_argument("--out", default=None, help="keep the model directory here (default: temp)")
    p.add_argument("--points", type=int, default=None, help="points in the generated sweep")
    p.add_argument("--seed", type=int, default=0, help="seed of the sweep and of fresh weights")
    p.add_argument("--checkpoint", default=None, help="weights to load (default: fresh weights)")
    p.add_argument("--repeats", type=int, default=3, help="onnxruntime runs for determinism")
    p.add_argument("--runs", type=int, default=3, help="timed runs")
    p.add_argument("--threads", type=threads_arg, default=None, help="torch intra-op threads")
    p.add_argument(
        "--render", default=None, metavar="PNG",
        help="draw the prediction beside the scene's ground truth here (default: "
        "pointocc-demo.png when matplotlib is installed)",
    )  # fmt: skip
    p.add_argument("--no-render", action="store_true", help="draw no picture")
    p.add_argument("--json", action="store_true", help="print one JSON document")
    p.set_defaults(func=_cmd_demo)
