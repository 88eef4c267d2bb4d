"""Training and evaluating: `pointocc train` and `pointocc eval`."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from pointocc_runtime.config import PRESETS

from .options import (
    SOURCES,
    add_provider,
    open_pipeline,
    progress,
)


def _cmd_train(args: argparse.Namespace) -> int:
    from ..train import main_train

    return main_train(args)


def _cmd_eval(args: argparse.Namespace) -> int:
    if args.predictions:
        return _eval_predictions(args)
    if args.compare:
        raise ValueError("--compare DIR2 compares two `pointocc predict` folders: give the first "
                         "as --predictions DIR")  # fmt: skip
    if not args.data:
        raise ValueError("--data SPEC names the frames to score (see --help)")
    from ..data.sources import open_source
    from ..evaluate import eval_document, evaluate
    from ..metrics import format_table, save_json
    from ..model import load_checkpoint

    if args.model:
        model = open_pipeline(args)
    elif args.provider != "cpu" or args.precision != "fp32":
        raise ValueError("--provider and --precision choose how an exported --model runs; a "
                         "--checkpoint is evaluated in PyTorch")  # fmt: skip
    else:
        model = load_checkpoint(args.checkpoint).eval()
    from ..progress import progress_log

    if args.split != "val" and args.data.startswith("folder:"):
        raise ValueError(f"--split {args.split}: a folder:PATH source has no splits; give the "
                         "frames to score as its GLOB instead")  # fmt: skip
    source = open_source(args.data, model.config, args.split)
    on_frame = _frame_renderer(args.render_dir, model.config) if args.render_dir else None
    with progress(args, "eval", len(source)) as bar:
        log = progress_log(bar, args.json, notes=False)
        result = evaluate(model, source, log=log, on_frame=on_frame, coarse_fit=args.coarse_fit,
                          views=args.tta)  # fmt: skip
    if args.save:
        save_json(result, args.save)
    doc = eval_document(result, model.config.task)
    doc["split"] = args.split
    doc["tta_views"] = args.tta
    if args.model:
        doc["runtime"] = model.describe()
    print(json.dumps(doc, indent=2) if args.json else format_table(result))
    return 0


def _eval_predictions(args: argparse.Namespace) -> int:
    """eval --predictions DIR [--compare DIR2]: scores from `pointocc predict`'s outputs."""
    from ..data.sources import open_source
    from ..evaluate import eval_document
    from ..metrics import format_table, save_json
    from ..predict import manifest
    from ..predict.score import compare_predictions, format_comparison, score_predictions
    from ..progress import progress_log

    if args.model or args.checkpoint:
        raise ValueError("--predictions scores a `pointocc predict` folder; leave out --model "
                         "and --checkpoint (the folder's manifest names its model)")  # fmt: skip
    if args.render_dir or args.tta != 1 or args.provider != "cpu" or args.precision != "fp32":
        raise ValueError("--render-dir, --tta, --provider and --precision apply to a model "
                         "that runs; --predictions reads labels already written")  # fmt: skip
    docs = {}
    if args.data:
        for folder in (args.predictions, args.compare):
            if folder is None:
                continue
            held = manifest.read(folder)
            source = open_source(args.data, held.config, args.split)
            with progress(args, "eval", len(source)) as bar:
                log = progress_log(bar, args.json, notes=False)
                result = score_predictions(folder, source, args.coarse_fit, log=log)
            doc = eval_document(result, held.task)
            doc.update(split=args.split, tta_views=1, predictions=str(folder),
                       runtime=held.header["model"])  # fmt: skip
            docs[folder] = (result, doc)
    elif not args.compare:
        raise ValueError("--data SPEC names the frames to score the predictions against")
    comparison = compare_predictions(args.predictions, args.compare) if args.compare else None
    if args.save and docs:
        save_json(docs[args.predictions][0], args.save)
    if args.json:
        if comparison is None:
            print(json.dumps(docs[args.predictions][1], indent=2))
        else:
            out = {"comparison": comparison}
            if docs:
                out["first"], out["second"] = docs[args.predictions][1], docs[args.compare][1]
            print(json.dumps(out, indent=2))
        return 0
    for folder, (result, _) in docs.items():
        print(f"{folder}:\n{format_table(result)}")
    if comparison is not None:
        print(format_comparison(comparison, args.predictions, args.compare))
    return 0


def _frame_renderer(folder: str, config):
    """on_frame for `eval --render-dir`: one picture per frame, prediction beside ground truth."""
    from ..viz.render import render, require_matplotlib

    require_matplotlib()  # fail before the first frame, not after it
    out = Path(folder)
    if not out.parent.is_dir():
        raise FileNotFoundError(f"cannot write into {out}: there is no folder {out.parent}")
    out.mkdir(exist_ok=True)

    def draw(frame, pred) -> None:
        gt = frame.occupancy if config.task == "occ" else frame.point_labels
        title = f"{config.name} - {frame.name}"
        render(out / f"{frame.name}.png", config, pred, gt, frame.points, title)

    return draw


def add_parsers(sub) -> None:
    names = ", ".join(PRESETS)
    sources = SOURCES

    p = sub.add_parser("train", help="train a config on a data source (torchrun for DDP)")
    p.add_argument("--config", required=True, help=f"preset name ({names})")
    p.add_argument("--data", required=True, help=f"training source: {sources}")
    p.add_argument("--val", default=None, help="validation source (default for synthetic: 8 "
                   "held-out scenes)")  # fmt: skip
    p.add_argument("--out", required=True, help="folder for checkpoints and logs")
    length = p.add_mutually_exclusive_group(required=True)
    length.add_argument("--iters", type=int, help="optimizer steps")
    length.add_argument("--epochs", type=int, help="passes over the source")
    p.add_argument("--batch", type=int, default=1, help="frames per step per process")
    p.add_argument("--lr", type=float, default=2e-4, help="peak learning rate (default 2e-4)")
    p.add_argument(
        "--warmup", type=int, default=None,
        help="linear warm-up iterations (default: the paper's share of the run, 500 x iterations "
        "/ 84,408: 500 for the paper's 24 nuScenes epochs at batch 8, 12 for 2,000 iterations)",
    )  # fmt: skip
    p.add_argument("--seed", type=int, default=0, help="seed of weights, data order, augmentation")
    p.add_argument("--imagenet", default=None, help="local ImageNet Swin-T weights file")
    p.add_argument(
        "--freeze", default=None, metavar="PARTS",
        help="keep the Swin blocks' attn, ffn or attn,ffn weights frozen (the paper's ablation; "
        "default: everything learnt)",
    )  # fmt: skip
    p.add_argument("--resume", default=None, help="checkpoint to continue from (e.g. OUT/last.pt)")
    p.add_argument("--checkpoint-every", type=int, default=0, help="iterations (0: per epoch)")
    p.add_argument("--log-every", type=int, default=10, help="print a loss line every N iterations")
    p.add_argument("--no-augment", action="store_true", help="no segmentation augmentation")
    p.add_argument(
        "--occ-augment", action="store_true",
        help="occupancy: flip x / y and swap them, points and ground truth together (not in the "
        "original's recipe, which trains occupancy unaugmented)",
    )  # fmt: skip
    p.add_argument(
        "--occ-mix", type=float, default=0.0, metavar="P",
        help="occupancy: with chance P a frame takes a random azimuth sector (45-180 degrees) of "
        "another training scene, points and ground truth (PolarMix's scene swap; not in the "
        "original's recipe; default 0)",
    )  # fmt: skip
    p.add_argument(
        "--ema", type=float, default=0.0, metavar="D",
        help="keep a moving average of the weights with decay D (e.g. 0.998), updated every "
        "step; validation scores it and the checkpoint ships it (not in the original's recipe; "
        "default 0: none)",
    )  # fmt: skip
    p.add_argument(
        "--amp", choices=["auto", "on", "off"], default="auto",
        help="bf16 autocast: auto = on CUDA only; on = also on CPU (AVX-512/AMX)",
    )  # fmt: skip
    p.set_defaults(func=_cmd_train)

    p = sub.add_parser("eval", help="metrics of a checkpoint or model directory on a data source")
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument("--checkpoint", help="a PyTorch checkpoint (`pointocc train`)")
    which.add_argument("--model", help="an exported model directory (its ONNX pipeline)")
    which.add_argument(
        "--predictions", metavar="DIR",
        help="the outputs of `pointocc predict --out DIR`, scored without running a model "
        "(the same numbers as --model on the same frames)",
    )  # fmt: skip
    p.add_argument(
        "--compare", metavar="DIR2",
        help="with --predictions: the label agreement and per-class IoU of DIR against DIR2 "
        "(two deployments, e.g. fp32 and bf16) over every frame both predicted; with --data "
        "each is also scored",
    )  # fmt: skip
    p.add_argument("--data", default=None, help=f"evaluation source: {sources}")
    p.add_argument(
        "--split", choices=("val", "train"), default="val",
        help="the source's split: val (default: held-out scenes, synthetic seeds from "
        "1,000,000) or train (the scenes `pointocc train` fits; scoring both tells "
        "underfitting from overfitting)",
    )  # fmt: skip
    p.add_argument("--save", default=None, help="write the full result as JSON here")
    p.add_argument(
        "--render-dir", default=None, metavar="DIR",
        help="draw one picture per frame here: prediction, ground truth, errors",
    )  # fmt: skip
    p.add_argument(
        "--coarse-fit", action="store_true",
        help="occupancy: also score a perfect fit of the training grid on the full grid "
        "(the reference the coarsening leaves; `coarse_fit` in the JSON)",
    )  # fmt: skip
    p.add_argument(
        "--tta", type=int, choices=(1, 2, 4, 8), default=1, metavar="N",
        help="test-time augmentation: average the logits over N symmetries of the grid (1: "
        "none; 2: also x negated; 4: every flip of x and y; 8: each also with x and y swapped); "
        "N times the work (not the original's evaluation)",
    )  # fmt: skip
    add_provider(p)
    p.add_argument("--json", action="store_true", help="print one JSON document")
    p.set_defaults(func=_cmd_eval)
