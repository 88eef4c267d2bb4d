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
    if args.freeze and (args.bag or args.model or args.zoo):
        raise ValueError("--freeze counts a config's learnable parameters: give it with --config")
    if args.zoo:
        return _zoo_info(args.json)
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


def _zoo_info(as_json: bool) -> int:
    """`info --zoo`: each zoo model's training, weights and held-out scores."""
    from ..zoo import zoo_dir, zoo_model, zoo_names

    models = [zoo_model(name) for name in zoo_names()]
    if as_json:
        print(json.dumps({"zoo": str(zoo_dir()), "models": [m.record for m in models]}, indent=2))
        return 0
    print(f"the model zoo in {zoo_dir()}:")
    print(f"{'name':<10} {'trained on':<14} {'seed':>4} {'held-out mIoU':>26}  sha256")
    for m in models:
        scores = ", ".join(f"{100 * e['miou']:.1f}% ({e['frames']})" for e in m.record["held_out"])
        print(f"{m.name:<10} {m.record['train_data']:<14} {m.record['seed']:>4} {scores:>26}  "
              f"{m.sha256[:16]}")  # fmt: skip
    print("rebuild one: python -m pointocc.zoo_build rebuild NAME --out RUN (zoo/README.md)")
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from ..demo import run_demo

    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    config = get_config(args.config)
    checkpoint, weights = _demo_weights(args, config)
    doc = run_demo(
        config,
        out=args.out,
        num_points=args.points,
        seed=args.seed,
        checkpoint=checkpoint,
        weights=weights,
        repeats=args.repeats,
        runs=args.runs,
        log=(lambda s: print(s, file=sys.stderr)) if args.json else print,
        render=_demo_render(args),
    )
    if args.json:
        print(json.dumps(doc, indent=2))
    return 0 if doc["parity"]["passed"] else 1


def _demo_weights(args: argparse.Namespace, config) -> tuple[str | None, dict]:
    """(the checkpoint to load, None for fresh weights; what they are, for the document):
    --checkpoint, else --fresh, else the zoo's model of the config where there is one."""
    from pathlib import Path

    from ..zoo import ZooError, zoo_dir, zoo_model_for

    if args.checkpoint:
        return args.checkpoint, {"source": "checkpoint", "name": Path(args.checkpoint).name}
    fresh = {"source": "fresh", "name": "fresh random weights"}
    if args.fresh:
        return None, fresh
    try:
        zoo_dir()
    except ZooError as err:  # no zoo folder here (an install without the checkout)
        print(f"no trained weights: {err}", file=sys.stderr)
        return None, fresh
    model = zoo_model_for(config)  # a damaged record or weights file is refused, not skipped
    if model is None:
        return None, fresh
    weights = str(model.weights)  # checked against the record before anything is said
    print(model.summary(), file=sys.stderr if args.json else sys.stdout)
    held = model.held_out
    return weights, {
        "source": "zoo", "name": f"zoo {model.name}, held-out mIoU {100 * held['miou']:.1f}%",
        "model": model.name, "sha256": model.sha256,
        "held_out": {k: held[k] for k in ("data", "frames", "miou", "geometry_iou") if k in held},
    }  # fmt: skip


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
        "--zoo", action="store_true",
        help="list the trained models of the repository's zoo/: training, seed, held-out scores",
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
    p.add_argument(
        "--seed", type=int, default=0,
        help="seed of the scene (a held-out one: no zoo model was trained on it) and of fresh "
        "weights",
    )  # fmt: skip
    weights = p.add_mutually_exclusive_group()
    weights.add_argument(
        "--checkpoint", default=None,
        help="weights to load (default: the zoo's trained model of --config where the zoo has "
        "one, else fresh weights)",
    )  # fmt: skip
    weights.add_argument(
        "--fresh", action="store_true",
        help="fresh random weights, even where the zoo has trained ones (the labels are noise)",
    )  # fmt: skip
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
