"""The `pointocc` command line: one entry point, one subcommand per job.

Subcommands import what they need when they run, so the ones that only need the runtime never
import torch.
"""

from __future__ import annotations

import argparse
import json
import sys

from pointocc_runtime.config import PRESETS, ConfigError, get_config
from pointocc_runtime.preprocess import PointsError


def _cmd_info(args: argparse.Namespace) -> int:
    from .info import format_info, info

    doc = info(get_config(args.config), args.points)
    print(json.dumps(doc, indent=2) if args.json else format_info(doc))
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from .demo import run_demo

    doc = run_demo(
        get_config(args.config),
        num_points=args.points,
        seed=args.seed,
        checkpoint=args.checkpoint,
        threads=args.threads,
        log=(lambda s: None) if args.json else print,
    )
    if args.json:
        print(json.dumps(doc, indent=2))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="pointocc", description="PointOcc: faithful PyTorch model, ONNX export and runtime."
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    names = ", ".join(PRESETS)

    p = sub.add_parser("info", help="parameters, MACs and boundary shapes of a config")
    p.add_argument("--config", default="occ", help=f"preset name ({names})")
    p.add_argument(
        "--points",
        type=int,
        default=None,
        help="point count N for the MAC count (default: 250,000 for occ, 34,688 for seg)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON document")
    p.set_defaults(func=_cmd_info)

    p = sub.add_parser(
        "demo", help="build a model, run it on a generated sweep, print shapes and timings"
    )
    p.add_argument("--config", default="occ", help=f"preset name ({names})")
    p.add_argument("--points", type=int, default=None, help="points in the generated sweep")
    p.add_argument("--seed", type=int, default=0, help="seed of the sweep and of fresh weights")
    p.add_argument("--checkpoint", default=None, help="weights to load (default: fresh weights)")
    p.add_argument("--threads", type=int, default=None, help="torch intra-op threads")
    p.add_argument("--json", action="store_true", help="print one JSON document")
    p.set_defaults(func=_cmd_demo)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ConfigError, PointsError, FileNotFoundError, ValueError) as err:
        print(f"pointocc {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"pointocc {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
