"""Deploying: `pointocc export`, `infer`, `parity`, `bench` and `tune`."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from pointocc_runtime.config import PRESETS, get_config
from pointocc_runtime.contract import DEFAULT_CHUNK, DEFAULT_GRID_CHUNK

from .. import __version__
from .options import (
    add_large_sweeps,
    add_points,
    add_provider,
    load_points,
    open_pipeline,
    point_chunk_arg,
    progress,
    read_sweep,
    threads_arg,
)
from .recording import add_column_options, add_recording_options, column_map


def _cmd_export(args: argparse.Namespace) -> int:
    from pointocc_export.exporter import export_model
    from pointocc_export.weights import build_model

    if args.zoo:
        from ..zoo import zoo_model

        if args.checkpoint:
            raise ValueError("--zoo NAME names the weights; leave out --checkpoint")
        zoo = zoo_model(args.zoo)
        config, args.checkpoint = zoo.config, str(zoo.weights)
        print(zoo.summary())
    else:
        config = get_config(args.config)
    if not args.checkpoint:
        print(
            f"WARNING: no --checkpoint: exporting FRESH RANDOM WEIGHTS (seed {args.seed}). "
            "The graphs are real, their predictions are meaningless.",
            file=sys.stderr,
        )
    from ..progress import progress_log

    model, weights = build_model(config, args.checkpoint, args.seed)
    steps = (4 if config.task == "occ" else 3) + 1  # the graphs, then the parity check
    with progress(args, f"export {config.name}", steps) as bar:
        manifest = export_model(
            model,
            args.out,
            opset=args.opset,
            chunk=args.chunk,
            grid_chunk=args.grid_chunk,
            static_head=args.static_head,
            precision=args.precision,
            weights=weights,
            log=progress_log(bar, False, ("exporting", "parity")),
        )
    print(f"wrote {args.out} (peak RSS {manifest['export_peak_rss_mb']:.0f} MB)")
    return 0


def _cmd_infer(args: argparse.Namespace) -> int:
    from pointocc_runtime.io import save_labels

    out = Path(args.out)
    if out.is_dir():
        raise ValueError(f"--out {out} is a directory; pass a file name (.bin, .npy or .npz)")
    if not out.parent.is_dir():
        raise FileNotFoundError(f"cannot write {out}: there is no folder {out.parent}")
    if out.suffix.lower() not in (".bin", ".npy", ".npz"):
        raise ValueError(f"--out {out.name}: use a .bin, .npy or .npz file name")
    if args.logits and out.suffix.lower() != ".npz":
        raise ValueError(f"--logits needs an .npz output, got {out.name}")
    for option, suffix in (("render", ".png"), ("ply", ".ply")):
        path = getattr(args, option)
        if path and Path(path).suffix.lower() != suffix:
            raise ValueError(f"--{option} {Path(path).name}: use a {suffix} file name")
    if args.occ3d and not (args.sample_token and args.lidar_calib):
        raise ValueError("--occ3d DIR needs --sample-token and --lidar-calib (the sample's "
                         "LIDAR_TOP calibrated_sensor JSON)")  # fmt: skip
    if args.zoo:
        args.model = str(_zoo_export(args.zoo))
    pipeline = open_pipeline(args)
    task = args.task or pipeline.config.task
    if task != pipeline.config.task:
        raise ValueError(
            f"{args.model} holds a {pipeline.config.task} model; run it with --task "
            f"{pipeline.config.task}, not --task {task}"
        )
    points = load_points(args)
    extra = {}
    with progress(args, "infer") as bar:
        pipeline.on_stage = lambda stage: bar.update(1, stage)
        if task == "seg":
            labels, logits = pipeline.segment(points, return_logits=True)
            if args.logits:
                extra["logits"] = logits
        else:
            labels, coarse = pipeline.occupancy(points, return_coarse=True)
            if args.logits:
                extra["coarse_logits"] = coarse
        pipeline.on_stage = None
    save_labels(args.out, labels, **extra)
    timings = dict(pipeline.timings)
    doc = {
        "points": int(len(points)), "task": task, "out": str(out), "shape": list(labels.shape),
        "timings_ms": timings, "runtime": pipeline.describe(), "dropped": pipeline.dropped,
        "point_chunk": pipeline.split_chunk(len(points) - pipeline.dropped),
    }  # fmt: skip
    doc.update(_infer_extras(args, pipeline.config, points, labels))
    if args.json:
        print(json.dumps(doc, indent=2))
        return 0
    times = "  ".join(f"{k} {v:.0f} ms" for k, v in timings.items())
    dropped = f"  ({pipeline.dropped:,} invalid points dropped)" if pipeline.dropped else ""
    split = f"  (projector in chunks of {doc['point_chunk']:,})" if doc["point_chunk"] else ""
    print(
        f"{len(points):,} points -> {args.out} {list(labels.shape)} uint8   {times}{dropped}{split}"
    )
    for key in ("ply", "occ3d", "render"):
        if key in doc:
            print(f"wrote {doc[key]['path'] if key != 'render' else doc[key]['png']}")
    return 0


def _zoo_export(name: str) -> Path:
    """The model directory of zoo model `name`: exported once into the cache, then reused."""
    from ..zoo import exported, zoo_model

    model = zoo_model(name)
    try:  # the weights are checked against their record first
        target = exported(model, log=lambda s: print(s, file=sys.stderr))
    except ModuleNotFoundError as err:
        raise ValueError(
            f"--zoo {name} exports the zoo model once, which needs the export extra (torch, "
            f"onnx; {err.name} is not installed here): pip install 'pointocc[export]'; or export "
            f"it where torch is (pointocc export --zoo {name} --out DIR) and run infer --model DIR"
        ) from None
    print(model.summary(), file=sys.stderr)
    return target


def _infer_extras(args: argparse.Namespace, config, points, labels) -> dict:
    """The optional outputs of `infer`: a PLY, an Occ3D submission sample, a picture."""
    doc = {}
    if args.ply:
        from pointocc_runtime.formats import occupied_voxels, save_ply

        if config.task == "seg":
            xyz, ids = points, labels
        else:
            xyz, ids = occupied_voxels(labels, config.occ_range)
        comment = f"pointocc {__version__} {config.name} {Path(args.model).name}"
        count = save_ply(args.ply, xyz, ids, config.class_colours, comment)
        doc["ply"] = {"path": args.ply, "vertices": count}
    if args.occ3d:
        if config.task != "occ":
            raise ValueError("--occ3d writes occupancy; this is a segmentation model")
        from ..submission import read_lidar_calib, write_occ3d_submission

        calib = read_lidar_calib(args.lidar_calib)
        path = write_occ3d_submission(args.occ3d, args.sample_token, labels, config, calib)
        doc["occ3d"] = {"path": str(path)}
    if args.render:
        from ..viz.render import render

        source = Path(args.points).name if args.points else "a generated sweep"
        title = f"{config.name} ({Path(args.model).name}) on {source}"
        doc["render"] = render(args.render, config, labels, None, points, title)
    return doc


def _cmd_parity(args: argparse.Namespace) -> int:
    from pointocc_export.parity import format_parity, parity
    from pointocc_export.weights import model_for_dir

    from ..progress import progress_log

    model = model_for_dir(args.model, args.checkpoint)
    points = load_points(args)
    with progress(args, "parity", 4 + args.repeats) as bar:
        doc = parity(
            model, args.model, points, repeats=args.repeats, log=progress_log(bar, args.json),
            provider=args.provider, precision=args.precision,
        )  # fmt: skip
    print(json.dumps(doc, indent=2) if args.json else format_parity(doc))
    return 0 if doc["passed"] else 1


def _cmd_bench(args: argparse.Namespace) -> int:
    from pointocc_runtime.bench import bench, format_bench, resample_points, with_throughput
    from pointocc_runtime.flops import stage_macs
    from pointocc_runtime.preprocess import prepare_points

    pipeline = open_pipeline(args)
    points = load_points(args)
    model = None
    if args.torch:
        from pointocc_export.weights import model_for_dir

        model = model_for_dir(args.model, args.checkpoint)
    from ..progress import progress_log

    if args.plot and Path(args.plot).suffix.lower() != ".png":
        raise ValueError(f"--plot {Path(args.plot).name}: use a .png file name")
    sizes = [int(n) for n in args.scaling.split(",")] if args.scaling else [None]
    bar = progress(args, "bench", args.runs * len(sizes))
    log = progress_log(bar, args.json, ("run ",))
    docs = []
    for n in sizes:
        cloud = points if n is None else resample_points(points, n, seed=0)
        torch_frame = None
        if model is not None:
            from pointocc_export.timing import torch_frame_timer

            torch_frame = torch_frame_timer(model, cloud)
        doc = bench(pipeline, cloud, runs=args.runs, torch_frame=torch_frame, log=log)
        prepared = prepare_points(cloud, pipeline.config, pipeline.bounds)
        macs = stage_macs(pipeline.config, pipeline.model.manifest["backbone_macs"], prepared)
        if doc["point_chunk"]:  # the split graphs run part of the point MLP again: not counted
            del macs["projector"]
        docs.append(with_throughput(doc, macs))
    bar.clear()
    peak = None
    if args.peak:
        from pointocc_export.flops import matmul_peak

        log(f"matrix-multiply peak ({args.threads or 'default'} threads) ...")
        peak = matmul_peak(threads=args.threads, placements=pipeline.placement.values())
        for doc in docs:
            with_throughput(doc, peak=peak)
    if args.plot:
        from ..viz.plot import plot_bench

        plot_bench(docs[-1], args.plot)
        print(f"wrote {args.plot}", file=sys.stderr)
    if args.scaling:
        out = {"scaling": docs, "matmul_peak_gflop_per_s": peak}
        print(json.dumps(out, indent=2) if args.json else "\n\n".join(map(format_bench, docs)))
    else:
        print(json.dumps(docs[0], indent=2) if args.json else format_bench(docs[0]))
    return 0


def _cmd_tune(args: argparse.Namespace) -> int:
    from pointocc_runtime.placement import PLACEMENT_FILE
    from pointocc_runtime.tune import MAX_EXTRA_MB, format_tune, tune

    providers = tuple(p.strip() for p in args.providers.split(",")) if args.providers else None
    if args.runs < 1:
        raise ValueError(f"--runs must be at least 1, got {args.runs}")
    budget = MAX_EXTRA_MB if args.max_extra_mb is None else args.max_extra_mb
    files = args.points or [None]  # None: the generated sweep
    sweeps = [read_sweep(f, args.format, column_map(args)) for f in files]
    doc = tune(
        args.model, sweeps, providers=providers, runs=args.runs,
        threads=args.threads, max_extra_mb=None if budget < 0 else budget,
        memory=not args.no_memory, out=args.out, source=[f or "generated" for f in files],
        log=lambda line: print(line, file=sys.stderr), point_chunk=args.point_chunk,
    )  # fmt: skip
    print(json.dumps(doc, indent=2) if args.json else format_tune(doc))
    print(f"wrote {args.out or Path(args.model) / PLACEMENT_FILE}", file=sys.stderr)
    return 0


def add_parsers(sub) -> None:
    names = ", ".join(PRESETS)

    p = sub.add_parser("export", help="export the ONNX graphs into a model directory")
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument("--config", help=f"preset name ({names})")
    which.add_argument(
        "--zoo", metavar="NAME",
        help="a trained model of the repository's zoo/ (its config and weights, checked "
        "against their sha256; `pointocc info --zoo` lists them)",
    )  # fmt: skip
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
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument("--model", help="model directory")
    which.add_argument(
        "--zoo", metavar="NAME",
        help="a trained model of the repository's zoo/, exported once into $POINTOCC_CACHE (else "
        "~/.cache/pointocc) and reused (the first run needs the export extra)",
    )  # fmt: skip
    add_points(p)
    add_recording_options(p, poses=False)
    p.add_argument(
        "--index", type=int, default=0, help="which cloud of --bag (from 0; -1: the last)"
    )
    p.add_argument(
        "--task", default=None, choices=["seg", "occ"], help="must match the model (default: it)"
    )
    p.add_argument("--out", required=True, help=".bin (lidarseg submission), .npy or .npz")
    p.add_argument("--logits", action="store_true", help="also store logits (.npz only)")
    p.add_argument(
        "--drop-invalid", action="store_true",
        help="drop points beyond the physical bounds (|x|, |y|, |z| > 1 km, intensity outside "
        "0..255, NaN / Inf) instead of refusing the sweep; they get label 0",
    )  # fmt: skip
    add_large_sweeps(p)
    p.add_argument("--threads", type=threads_arg, default=None, help="onnxruntime intra-op threads")
    p.add_argument(
        "--render", default=None, metavar="PNG", help="also draw the prediction (needs matplotlib)"
    )
    p.add_argument(
        "--ply", default=None, metavar="FILE",
        help="also write a PLY coloured by class: the points (seg) or occupied voxel centres (occ)",
    )  # fmt: skip
    p.add_argument(
        "--occ3d", default=None, metavar="DIR",
        help="also write the Occ3D-nuScenes submission sample DIR/<sample token>.npz (occ)",
    )  # fmt: skip
    p.add_argument("--sample-token", default=None, help="the nuScenes sample token for --occ3d")
    p.add_argument(
        "--lidar-calib", default=None, metavar="JSON",
        help="the sample's LIDAR_TOP calibrated_sensor record (or a file holding it under "
        "lidar_calibrated_sensor) for --occ3d",
    )  # fmt: skip
    add_provider(p)
    p.add_argument("--json", action="store_true", help="print one JSON document")
    p.set_defaults(func=_cmd_infer)

    p = sub.add_parser("parity", help="PyTorch vs the ONNX pipeline, per graph and end to end")
    p.add_argument("--model", required=True, help="model directory")
    add_points(p)
    p.add_argument("--checkpoint", default=None, help="weights the directory was exported from")
    p.add_argument("--repeats", type=int, default=5, help="onnxruntime runs for determinism")
    add_provider(p)
    p.add_argument("--json", action="store_true", help="print one JSON document")
    p.set_defaults(func=_cmd_parity)

    p = sub.add_parser("bench", help="per-stage latency of the ONNX pipeline")
    p.add_argument("--model", required=True, help="model directory")
    add_points(p)
    p.add_argument("--runs", type=int, default=5, help="timed frames after one warm-up (default 5)")
    p.add_argument("--torch", action="store_true", help="time PyTorch eager alternately")
    p.add_argument("--checkpoint", default=None, help="weights for --torch")
    p.add_argument("--threads", type=threads_arg, default=None, help="onnxruntime intra-op threads")
    p.add_argument(
        "--peak", action="store_true",
        help="also measure a 4096^3 matrix multiply (onnxruntime / torch fp32, torch bf16)",
    )  # fmt: skip
    p.add_argument(
        "--scaling", default=None, metavar="N,N,...",
        help="repeat at these point counts (the cloud subsampled or jittered-duplicated)",
    )  # fmt: skip
    p.add_argument(
        "--plot", default=None, metavar="PNG",
        help="draw the per-stage medians beside PyTorch's frame (with --torch) into this PNG",
    )  # fmt: skip
    add_large_sweeps(p)
    add_provider(p)
    p.add_argument("--json", action="store_true", help="print one JSON document")
    p.set_defaults(func=_cmd_bench)

    p = sub.add_parser(
        "tune", help="measure each graph on each provider here; write the fastest placement"
    )
    p.add_argument("--model", required=True, help="model directory")
    p.add_argument(
        "--points", nargs="+", default=None, metavar="FILE",
        help="point files, a frame each, measured together: a mix of the sweeps the model will "
        "see (default: a generated sweep)",
    )  # fmt: skip
    p.add_argument(
        "--format", default=None, choices=["nuscenes", "kitti", "npy", "pcd"],
        help="the point files' format (default: by extension: .pcd.bin, .bin, .npy, .pcd)",
    )  # fmt: skip
    add_column_options(p)
    p.add_argument(
        "--providers", default=None, metavar="LIST",
        help="providers to measure against cpu, comma-separated (default: every one usable "
        "here; one named here that is not usable is an error)",
    )  # fmt: skip
    p.add_argument("--runs", type=int, default=5, help="timed runs of each graph (default 5)")
    p.add_argument("--threads", type=threads_arg, default=None, help="onnxruntime intra-op threads")
    p.add_argument(
        "--point-chunk", type=point_chunk_arg, default=None, metavar="N",
        help="measure the split projector's graphs over chunks of N points, as infer's option "
        "runs them (default: they are measured where the sweep has more than 524288 points)",
    )  # fmt: skip
    p.add_argument(
        "--max-extra-mb", type=float, default=None, metavar="MB",
        help="refuse a placement whose frame takes more than this above the cpu provider's "
        "peak memory (default 256; negative: no bound)",
    )  # fmt: skip
    p.add_argument(
        "--no-memory", action="store_true",
        help="skip the memory measurement (a child process per placement checked, each running "
        "the frame twice)",
    )  # fmt: skip
    p.add_argument(
        "--out", default=None, help="placement file to write (default MODEL/placement.json)"
    )
    p.add_argument("--json", action="store_true", help="print the file's document")
    p.set_defaults(func=_cmd_tune)
