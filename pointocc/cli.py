"""The `pointocc` command line: one entry point, one subcommand per job.

Subcommands import what they need when they run, so the ones that only need the runtime never
import torch.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from pointocc_runtime.config import PRESETS, ConfigError, get_config
from pointocc_runtime.contract import DEFAULT_CHUNK, DEFAULT_GRID_CHUNK
from pointocc_runtime.preprocess import PointsError


def _cmd_info(args: argparse.Namespace) -> int:
    from .info import format_info, info

    doc = info(get_config(args.config), args.points)
    print(json.dumps(doc, indent=2) if args.json else format_info(doc))
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from .demo import run_demo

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
    )
    if args.json:
        print(json.dumps(doc, indent=2))
    return 0 if doc["parity"]["passed"] else 1


def _load_points(args: argparse.Namespace):
    from pointocc_runtime.io import read_points
    from pointocc_runtime.synthetic import toy_sweep

    if args.points is None:
        print("no --points given: using a generated 30,000-point sweep", file=sys.stderr)
        return toy_sweep(30_000, seed=0)
    return read_points(args.points, args.format)


def _pipeline(args: argparse.Namespace):
    """The model directory's pipeline on the providers and precision the options ask for."""
    from pointocc_runtime.pipeline import Pipeline

    return Pipeline.from_dir(
        args.model, threads=getattr(args, "threads", None), provider=args.provider,
        precision=args.precision,
    )  # fmt: skip


def _cmd_export(args: argparse.Namespace) -> int:
    from pointocc_export.exporter import export_model
    from pointocc_export.weights import build_model

    config = get_config(args.config)
    if not args.checkpoint:
        print(
            f"WARNING: no --checkpoint: exporting FRESH RANDOM WEIGHTS (seed {args.seed}). "
            "The graphs are real, their predictions are meaningless.",
            file=sys.stderr,
        )
    model, weights = build_model(config, args.checkpoint, args.seed)
    manifest = export_model(
        model,
        args.out,
        opset=args.opset,
        chunk=args.chunk,
        grid_chunk=args.grid_chunk,
        static_head=args.static_head,
        precision=args.precision,
        weights=weights,
    )
    print(f"wrote {args.out} (peak RSS {manifest['export_peak_rss_mb']:.0f} MB)")
    return 0


def _cmd_infer(args: argparse.Namespace) -> int:
    from pointocc_runtime.io import save_labels

    out = Path(args.out)
    if not out.parent.is_dir():
        raise FileNotFoundError(f"cannot write {out}: there is no folder {out.parent}")
    if out.suffix.lower() not in (".bin", ".npy", ".npz"):
        raise ValueError(f"--out {out.name}: use a .bin, .npy or .npz file name")
    if args.logits and out.suffix.lower() != ".npz":
        raise ValueError(f"--logits needs an .npz output, got {out.name}")
    pipeline = _pipeline(args)
    task = args.task or pipeline.config.task
    if task != pipeline.config.task:
        raise ValueError(
            f"{args.model} holds a {pipeline.config.task} model; run it with --task "
            f"{pipeline.config.task}, not --task {task}"
        )
    points = _load_points(args)
    extra = {}
    if task == "seg":
        labels, logits = pipeline.segment(points, return_logits=True)
        if args.logits:
            extra["logits"] = logits
    else:
        labels, coarse = pipeline.occupancy(points, return_coarse=True)
        if args.logits:
            extra["coarse_logits"] = coarse
    save_labels(args.out, labels, **extra)
    times = "  ".join(f"{k} {v:.0f} ms" for k, v in pipeline.timings.items())
    print(f"{len(points):,} points -> {args.out} {list(labels.shape)} uint8   {times}")
    return 0


def _cmd_parity(args: argparse.Namespace) -> int:
    from pointocc_export.parity import format_parity, parity
    from pointocc_export.weights import model_for_dir

    model = model_for_dir(args.model, args.checkpoint)
    points = _load_points(args)
    log = (lambda s: print(s, file=sys.stderr)) if args.json else print
    doc = parity(
        model, args.model, points, repeats=args.repeats, log=log,
        provider=args.provider, precision=args.precision,
    )  # fmt: skip
    print(json.dumps(doc, indent=2) if args.json else format_parity(doc))
    return 0 if doc["passed"] else 1


def _cmd_bench(args: argparse.Namespace) -> int:
    from pointocc_runtime.bench import bench, format_bench, resample_points, with_throughput
    from pointocc_runtime.flops import stage_macs
    from pointocc_runtime.preprocess import prepare_points

    pipeline = _pipeline(args)
    points = _load_points(args)
    model = None
    if args.torch:
        from pointocc_export.weights import model_for_dir

        model = model_for_dir(args.model, args.checkpoint)
    log = (lambda s: print(s, file=sys.stderr)) if args.json else print
    sizes = [int(n) for n in args.scaling.split(",")] if args.scaling else [None]
    docs = []
    for n in sizes:
        cloud = points if n is None else resample_points(points, n, seed=0)
        torch_frame = None
        if model is not None:
            from pointocc_export.timing import torch_frame_timer

            torch_frame = torch_frame_timer(model, cloud)
        doc = bench(pipeline, cloud, runs=args.runs, torch_frame=torch_frame, log=log)
        prepared = prepare_points(cloud, pipeline.config)
        macs = stage_macs(pipeline.config, pipeline.model.manifest["backbone_macs"], prepared)
        docs.append(with_throughput(doc, macs))
    peak = None
    if args.peak:
        from pointocc_export.flops import matmul_peak

        log(f"matrix-multiply peak ({args.threads or 'default'} threads) ...")
        peak = matmul_peak(threads=args.threads, placements=pipeline.placement.values())
        for doc in docs:
            with_throughput(doc, peak=peak)
    if args.scaling:
        out = {"scaling": docs, "matmul_peak_gflop_per_s": peak}
        print(json.dumps(out, indent=2) if args.json else "\n\n".join(map(format_bench, docs)))
    else:
        print(json.dumps(docs[0], indent=2) if args.json else format_bench(docs[0]))
    return 0


def _cmd_train(args: argparse.Namespace) -> int:
    from .train import main_train

    return main_train(args)


def _cmd_eval(args: argparse.Namespace) -> int:
    from .data.sources import open_source
    from .evaluate import eval_document, evaluate
    from .metrics import format_table, save_json
    from .model import load_checkpoint

    if args.model:
        model = _pipeline(args)
    elif args.provider != "cpu" or args.precision != "fp32":
        raise ValueError("--provider and --precision choose how an exported --model runs; a "
                         "--checkpoint is evaluated in PyTorch")  # fmt: skip
    else:
        model = load_checkpoint(args.checkpoint).eval()
    source = open_source(args.data, model.config, "val")
    log = (lambda s: print(s, file=sys.stderr)) if args.json else print
    result = evaluate(model, source, log=log)
    if args.save:
        save_json(result, args.save)
    doc = eval_document(result, model.config.task)
    if args.model:
        doc["runtime"] = model.describe()
    print(json.dumps(doc, indent=2) if args.json else format_table(result))
    return 0


def _add_points(p: argparse.ArgumentParser) -> None:
    p.add_argument("--points", default=None, help="point file (default: a generated sweep)")
    p.add_argument(
        "--format",
        default=None,
        choices=["nuscenes", "kitti", "npy"],
        help="point file format (default: by extension: .pcd.bin, .bin, .npy)",
    )


def _add_provider(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--provider", default="cpu", metavar="SPEC",
        help="where the graphs run: cpu (default), openvino, cuda, tensorrt (that provider on "
        "the graphs it measured faster on, cpu elsewhere), or graph=provider pairs such as "
        "backbone=openvino,head=cpu (* = every graph); never falls back silently",
    )  # fmt: skip
    p.add_argument(
        "--precision", default="fp32", choices=["fp32", "bf16", "fp16"],
        help="fp32: exact (default); bf16 on openvino, fp16 on tensorrt (faster, approximate; "
        "graphs on other providers stay fp32)",
    )  # fmt: skip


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
        "demo", help="export, run onnxruntime on a generated sweep, print parity and timings"
    )
    p.add_argument("--config", default="nano-occ", help=f"preset name ({names})")
    p.add_argument("--out", default=None, help="keep the model directory here (default: temp)")
    p.add_argument("--points", type=int, default=None, help="points in the generated sweep")
    p.add_argument("--seed", type=int, default=0, help="seed of the sweep and of fresh weights")
    p.add_argument("--checkpoint", default=None, help="weights to load (default: fresh weights)")
    p.add_argument("--repeats", type=int, default=3, help="onnxruntime runs for determinism")
    p.add_argument("--runs", type=int, default=3, help="timed runs")
    p.add_argument("--threads", type=int, default=None, help="torch intra-op threads")
    p.add_argument("--json", action="store_true", help="print one JSON document")
    p.set_defaults(func=_cmd_demo)

    p = sub.add_parser("export", help="export the ONNX graphs into a model directory")
    p.add_argument("--config", required=True, help=f"preset name ({names})")
    p.add_argument("--checkpoint", default=None, help="weights (default: fresh, with a warning)")
    p.add_argument("--out", required=True, help="model directory to write (replaced atomically)")
    p.add_argument("--opset", type=int, default=18, help="ai.onnx opset, 18 (default) to 20")
    p.add_argument("--chunk", type=int, default=DEFAULT_CHUNK, help="queries per head call")
    p.add_argument(
        "--grid-chunk", type=int, default=DEFAULT_GRID_CHUNK,
        help="occupancy-grid columns per grid_head call",
    )  # fmt: skip
    p.add_argument(
        "--static-head", action="store_true", help="heads with a fixed query / column count"
    )
    p.add_argument(
        "--precision", default="fp32", choices=["fp32", "int8"],
        help="fp32: exact (default); int8: the backbone's matmuls in int8 (faster, approximate)",
    )  # fmt: skip
    p.add_argument("--seed", type=int, default=0, help="seed of fresh weights")
    p.set_defaults(func=_cmd_export)

    p = sub.add_parser("infer", help="run a model directory on a point file (no torch)")
    p.add_argument("--model", required=True, help="model directory")
    _add_points(p)
    p.add_argument(
        "--task", default=None, choices=["seg", "occ"], help="must match the model (default: it)"
    )
    p.add_argument("--out", required=True, help=".bin (lidarseg submission), .npy or .npz")
    p.add_argument("--logits", action="store_true", help="also store logits (.npz only)")
    p.add_argument("--threads", type=int, default=None, help="onnxruntime intra-op threads")
    _add_provider(p)
    p.set_defaults(func=_cmd_infer)

    p = sub.add_parser("parity", help="PyTorch vs the ONNX pipeline, per graph and end to end")
    p.add_argument("--model", required=True, help="model directory")
    _add_points(p)
    p.add_argument("--checkpoint", default=None, help="weights the directory was exported from")
    p.add_argument("--repeats", type=int, default=5, help="onnxruntime runs for determinism")
    _add_provider(p)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_parity)

    p = sub.add_parser("bench", help="per-stage latency of the ONNX pipeline")
    p.add_argument("--model", required=True, help="model directory")
    _add_points(p)
    p.add_argument("--runs", type=int, default=5)
    p.add_argument("--torch", action="store_true", help="time PyTorch eager alternately")
    p.add_argument("--checkpoint", default=None, help="weights for --torch")
    p.add_argument("--threads", type=int, default=None, help="onnxruntime intra-op threads")
    p.add_argument(
        "--peak", action="store_true",
        help="also measure a 4096^3 matrix multiply (onnxruntime / torch fp32, torch bf16)",
    )  # fmt: skip
    p.add_argument(
        "--scaling", default=None, metavar="N,N,...",
        help="repeat at these point counts (the cloud subsampled or jittered-duplicated)",
    )  # fmt: skip
    _add_provider(p)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_bench)

    sources = (
        "synthetic[:N], folder:PATH[:GLOB], nuscenes:ROOT[:VER[:OCCROOT]], "
        "occ3d:ROOT:VER:OCC3DROOT, semantickitti:PATH"
    )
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
    p.add_argument("--lr", type=float, default=2e-4)
    p.add_argument("--warmup", type=int, default=500, help="linear warm-up iterations")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--imagenet", default=None, help="local ImageNet Swin-T weights file")
    p.add_argument("--resume", default=None, help="checkpoint to continue from (e.g. OUT/last.pt)")
    p.add_argument("--checkpoint-every", type=int, default=0, help="iterations (0: per epoch)")
    p.add_argument("--log-every", type=int, default=10)
    p.add_argument("--no-augment", action="store_true", help="no segmentation augmentation")
    p.add_argument(
        "--amp", choices=["auto", "on", "off"], default="auto",
        help="bf16 autocast: auto = on CUDA only; on = also on CPU (AVX-512/AMX)",
    )  # fmt: skip
    p.set_defaults(func=_cmd_train)

    p = sub.add_parser("eval", help="metrics of a checkpoint or model directory on a data source")
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument("--checkpoint", help="a PyTorch checkpoint (`pointocc train`)")
    which.add_argument("--model", help="an exported model directory (its ONNX pipeline)")
    p.add_argument("--data", required=True, help=f"evaluation source: {sources}")
    p.add_argument("--save", default=None, help="write the full result as JSON here")
    _add_provider(p)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_eval)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ConfigError, PointsError, FileNotFoundError, ValueError, RuntimeError) as err:
        if os.environ.get("POINTOCC_DEBUG"):
            raise
        first, *rest = str(err).splitlines() or [type(err).__name__]
        print(f"pointocc {args.command}: error: {first}", file=sys.stderr)
        for line in rest:
            print(f"  {line.strip()}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"pointocc {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
