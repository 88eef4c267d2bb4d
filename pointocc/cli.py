"""The `pointocc` command line: one entry point, one subcommand per job.

Subcommands import what they need when they run, so the ones that only need the runtime never
import torch.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
from pathlib import Path

from pointocc_runtime.config import PRESETS, ConfigError, get_config
from pointocc_runtime.contract import DEFAULT_CHUNK, DEFAULT_GRID_CHUNK
from pointocc_runtime.preprocess import PointsError

from . import __version__


def _progress(args: argparse.Namespace, label: str, total: int | None = None):
    """A progress line on a terminal's stderr; silent with --json or when not a terminal."""
    from .progress import Progress

    return Progress(label, total, enabled=False if getattr(args, "json", False) else None)


def _cmd_info(args: argparse.Namespace) -> int:
    if args.bag:
        from .recording_cmd import bag_info, format_bag_info

        doc = bag_info(args.bag)
        print(json.dumps(doc, indent=2) if args.json else format_bag_info(doc))
        return 0
    if args.model:
        from .card import format_card, model_card

        card = model_card(args.model)
        print(json.dumps(card, indent=2) if args.json else format_card(card))
        return 0
    from .info import format_info, info

    doc = info(get_config(args.config or "occ"), args.points)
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


def _load_points(args: argparse.Namespace):
    from .recording_cmd import bag_points, column_map

    if getattr(args, "bag", None):
        if args.points:
            raise ValueError("give the points with --points FILE or --bag REC, not both")
        return bag_points(args)
    return _read_sweep(args.points, args.format, column_map(args))


def _read_sweep(path: str | None, fmt: str | None, columns=None):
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


def _pipeline(args: argparse.Namespace):
    """The model directory's pipeline on the providers and precision the options ask for."""
    from pointocc_runtime.pipeline import Pipeline

    return Pipeline.from_dir(
        args.model, threads=getattr(args, "threads", None), provider=args.provider,
        precision=args.precision, drop_invalid=getattr(args, "drop_invalid", False),
        bounds=_bounds(args), point_chunk=getattr(args, "point_chunk", None),
    )  # fmt: skip


def _bounds(args: argparse.Namespace):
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


def _add_large_sweeps(p: argparse.ArgumentParser) -> None:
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
    from .progress import progress_log

    model, weights = build_model(config, args.checkpoint, args.seed)
    steps = (4 if config.task == "occ" else 3) + 1  # the graphs, then the parity check
    with _progress(args, f"export {config.name}", steps) as bar:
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
    pipeline = _pipeline(args)
    task = args.task or pipeline.config.task
    if task != pipeline.config.task:
        raise ValueError(
            f"{args.model} holds a {pipeline.config.task} model; run it with --task "
            f"{pipeline.config.task}, not --task {task}"
        )
    points = _load_points(args)
    extra = {}
    with _progress(args, "infer") as bar:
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
        from .submission import read_lidar_calib, write_occ3d_submission

        calib = read_lidar_calib(args.lidar_calib)
        path = write_occ3d_submission(args.occ3d, args.sample_token, labels, config, calib)
        doc["occ3d"] = {"path": str(path)}
    if args.render:
        from .render import render

        source = Path(args.points).name if args.points else "a generated sweep"
        title = f"{config.name} ({Path(args.model).name}) on {source}"
        doc["render"] = render(args.render, config, labels, None, points, title)
    return doc


def _cmd_parity(args: argparse.Namespace) -> int:
    from pointocc_export.parity import format_parity, parity
    from pointocc_export.weights import model_for_dir

    from .progress import progress_log

    model = model_for_dir(args.model, args.checkpoint)
    points = _load_points(args)
    with _progress(args, "parity", 4 + args.repeats) as bar:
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

    pipeline = _pipeline(args)
    points = _load_points(args)
    model = None
    if args.torch:
        from pointocc_export.weights import model_for_dir

        model = model_for_dir(args.model, args.checkpoint)
    from .progress import progress_log

    if args.plot and Path(args.plot).suffix.lower() != ".png":
        raise ValueError(f"--plot {Path(args.plot).name}: use a .png file name")
    sizes = [int(n) for n in args.scaling.split(",")] if args.scaling else [None]
    bar = _progress(args, "bench", args.runs * len(sizes))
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
        from .plot import plot_bench

        plot_bench(docs[-1], args.plot)
        print(f"wrote {args.plot}", file=sys.stderr)
    if args.scaling:
        out = {"scaling": docs, "matmul_peak_gflop_per_s": peak}
        print(json.dumps(out, indent=2) if args.json else "\n\n".join(map(format_bench, docs)))
    else:
        print(json.dumps(docs[0], indent=2) if args.json else format_bench(docs[0]))
    return 0


def _cmd_tune(args: argparse.Namespace) -> int:
    from pointocc_runtime.tune import MAX_EXTRA_MB, PLACEMENT_FILE, format_tune, tune

    from .recording_cmd import column_map

    providers = tuple(p.strip() for p in args.providers.split(",")) if args.providers else None
    if args.runs < 1:
        raise ValueError(f"--runs must be at least 1, got {args.runs}")
    budget = MAX_EXTRA_MB if args.max_extra_mb is None else args.max_extra_mb
    files = args.points or [None]  # None: the generated sweep
    sweeps = [_read_sweep(f, args.format, column_map(args)) for f in files]
    doc = tune(
        args.model, sweeps, providers=providers, runs=args.runs,
        threads=args.threads, max_extra_mb=None if budget < 0 else budget,
        memory=not args.no_memory, out=args.out, source=[f or "generated" for f in files],
        log=lambda line: print(line, file=sys.stderr), point_chunk=args.point_chunk,
    )  # fmt: skip
    print(json.dumps(doc, indent=2) if args.json else format_tune(doc))
    print(f"wrote {args.out or Path(args.model) / PLACEMENT_FILE}", file=sys.stderr)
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
    from .progress import progress_log

    if args.split != "val" and args.data.startswith("folder:"):
        raise ValueError(f"--split {args.split}: a folder:PATH source has no splits; give the "
                         "frames to score as its GLOB instead")  # fmt: skip
    source = open_source(args.data, model.config, args.split)
    on_frame = _frame_renderer(args.render_dir, model.config) if args.render_dir else None
    with _progress(args, "eval", len(source)) as bar:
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


def _stream_sweeps(args: argparse.Namespace):
    """The sweeps of --bag (a recording), or of --sequence: a folder, one scene of
    nuscenes:DATAROOT[:VERSION], or generated:N (N generated sweeps at 20 Hz, each a key
    frame)."""
    if args.bag:
        from .recording_cmd import open_bag

        return open_bag(args)
    spec = args.sequence
    if args.scene and not spec.startswith("nuscenes:"):
        raise ValueError(f"--scene picks a scene of a nuscenes:DATAROOT sequence, not of {spec}")
    if spec.startswith("nuscenes:"):
        from .data.nuscenes import NuScenesSource

        root, _, version = spec[len("nuscenes:") :].partition(":")
        source = NuScenesSource(root, version or "v1.0-trainval", split=None)
        return source.scene_sweeps(args.scene)
    if spec.startswith("generated:"):
        from pointocc_runtime.stream import generated_sequence

        count = spec[len("generated:") :]
        if not count.isdigit() or int(count) < 1:
            raise ValueError(f"--sequence {spec}: expected generated:N with N >= 1 sweeps")
        return generated_sequence(int(count))
    from pointocc_runtime.stream import open_sequence

    return open_sequence(spec)


def _cmd_stream(args: argparse.Namespace) -> int:
    from pointocc_runtime.io import save_labels
    from pointocc_runtime.stream import format_report

    from .recording_cmd import check_out_mcap, mcap_results

    check_out_mcap(args.out_mcap, args.bag)
    out = Path(args.out) if args.out else None
    if out is not None:
        if not out.parent.is_dir():
            raise FileNotFoundError(f"cannot write into {out}: there is no folder {out.parent}")
    pipeline = _pipeline(args)
    seg = pipeline.config.task == "seg"
    sweeps = _stream_sweeps(args)
    results = mcap_results(args.out_mcap, sweeps, pipeline.config, args.model) if (
        args.out_mcap
    ) else None  # fmt: skip
    if out is not None:
        out.mkdir(exist_ok=True)

    bar = _progress(args, "stream")

    def write(frame) -> None:
        bar.update(1, frame.name)
        if results is not None:
            results(frame)
        if out is None:
            return
        if seg:  # the key sweep's points, the lidarseg submission format
            save_labels(out / f"{frame.name}.bin", frame.labels[: frame.num_key_points])
        else:
            save_labels(out / f"{frame.name}.npy", frame.labels)

    with bar, results or contextlib.nullcontext():
        report = pipeline.stream(
            sweeps, sweeps_per_frame=args.sweeps, max_gap_s=args.max_gap,
            overlap=not args.sequential, warmup=args.warmup, on_frame=write,
        )  # fmt: skip
    doc = {"sequence": args.sequence or args.bag, **report.as_dict()}
    if args.bag:
        doc["recording"] = {**sweeps.describe(), "skipped_missing_pose": sweeps.skipped}
    if args.out_mcap:
        doc["out_mcap"] = args.out_mcap
    if args.json:
        print(json.dumps({**doc, "runtime": pipeline.describe()}, indent=2))
        return 0
    print(format_report(report))
    if args.bag:
        skipped = sweeps.skipped
        print(f"{sweeps.topic} of {sweeps.path}" + (
            f": {skipped} clouds without a pose left out" if skipped else ""
        ))  # fmt: skip
    if args.out_mcap:
        print(f"wrote {args.out_mcap}")
    return 0


def _frame_renderer(folder: str, config):
    """on_frame for `eval --render-dir`: one picture per frame, prediction beside ground truth."""
    from .render import render, require_matplotlib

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


def _cmd_render(args: argparse.Namespace) -> int:
    from .render_cmd import run_render

    doc = run_render(args)
    text = f"wrote {doc['png']}: {', '.join(doc['panels'])}"
    print(json.dumps(doc, indent=2) if args.json else text)
    return 0


def _cmd_plot(args: argparse.Namespace) -> int:
    from .plot import plot_run

    doc = plot_run(args.run_dir, args.out)
    text = f"wrote {doc['png']} ({doc['iterations']} iterations, {doc['epochs']} epochs)"
    print(json.dumps(doc, indent=2) if args.json else text)
    return 0


def _add_points(p: argparse.ArgumentParser) -> None:
    from .recording_cmd import add_column_options

    p.add_argument("--points", default=None, help="point file (default: a generated sweep)")
    p.add_argument(
        "--format",
        default=None,
        choices=["nuscenes", "kitti", "npy", "pcd"],
        help="point file format (default: by extension: .pcd.bin, .bin, .npy, .pcd)",
    )
    add_column_options(p)


def _add_provider(p: argparse.ArgumentParser) -> None:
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


def build_parser() -> argparse.ArgumentParser:
    from .recording_cmd import add_column_options, add_recording_options

    parser = argparse.ArgumentParser(
        prog="pointocc", description="PointOcc: faithful PyTorch model, ONNX export and runtime."
    )
    parser.add_argument("--version", action="version", version=f"pointocc {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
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
    _add_large_sweeps(p)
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
    _add_provider(p)
    p.add_argument("--json", action="store_true", help="print one JSON document")
    p.set_defaults(func=_cmd_infer)

    p = sub.add_parser("parity", help="PyTorch vs the ONNX pipeline, per graph and end to end")
    p.add_argument("--model", required=True, help="model directory")
    _add_points(p)
    p.add_argument("--checkpoint", default=None, help="weights the directory was exported from")
    p.add_argument("--repeats", type=int, default=5, help="onnxruntime runs for determinism")
    _add_provider(p)
    p.add_argument("--json", action="store_true", help="print one JSON document")
    p.set_defaults(func=_cmd_parity)

    p = sub.add_parser("bench", help="per-stage latency of the ONNX pipeline")
    p.add_argument("--model", required=True, help="model directory")
    _add_points(p)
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
    _add_large_sweeps(p)
    _add_provider(p)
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
    p.add_argument("--lr", type=float, default=2e-4, help="peak learning rate (default 2e-4)")
    p.add_argument(
        "--warmup", type=int, default=None,
        help="linear warm-up iterations (default: the paper's share of the run, 500 x iterations "
        "/ 84,408: 500 for the paper's 24 nuScenes epochs at batch 8, 12 for 2,000 iterations)",
    )  # fmt: skip
    p.add_argument("--seed", type=int, default=0, help="seed of weights, data order, augmentation")
    p.add_argument("--imagenet", default=None, help="local ImageNet Swin-T weights file")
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
    p.add_argument("--data", required=True, help=f"evaluation source: {sources}")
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
    _add_provider(p)
    p.add_argument("--json", action="store_true", help="print one JSON document")
    p.set_defaults(func=_cmd_eval)

    p = sub.add_parser("render", help="draw a prediction (and its ground truth) into a PNG")
    p.add_argument("--out", required=True, metavar="PNG", help="the picture to write")
    p.add_argument("--pred", default=None, metavar="FILE",
                   help="a saved prediction (infer --out: .npy, .npz, .bin)")  # fmt: skip
    p.add_argument("--model", default=None, metavar="DIR", help="run this model directory instead")
    _add_points(p)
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
    _add_provider(p)
    p.add_argument("--json", action="store_true", help="print one JSON document")
    p.set_defaults(func=_cmd_render)

    p = sub.add_parser("plot", help="draw a training run's curves (loss, lr, mIoU, per-class IoU)")
    p.add_argument("run_dir", metavar="RUN_DIR", help="the --out folder of `pointocc train`")
    p.add_argument("--out", default=None, metavar="PNG", help="default RUN_DIR/curves.png")
    p.add_argument("--json", action="store_true", help="print one JSON document")
    p.set_defaults(func=_cmd_plot)

    p = sub.add_parser(
        "stream", help="run a model directory over a sequence of sweeps: throughput, latencies"
    )
    p.add_argument("--model", required=True, help="model directory")
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument(
        "--sequence", default=None, metavar="SPEC",
        help="a folder (poses.json + sweeps/, or frameNN_points.bin + frameNN_meta.json), "
        "nuscenes:DATAROOT[:VERSION] (one scene's LIDAR_TOP sweeps), or generated:N",
    )  # fmt: skip
    add_recording_options(p, group=which)
    add_column_options(p)
    p.add_argument("--scene", default=None, help="scene name of a nuscenes: sequence")
    p.add_argument(
        "--sweeps", type=int, default=None,
        help="earlier sweeps merged per key frame (default as in training: 10 occ, 0 seg)",
    )  # fmt: skip
    p.add_argument(
        "--max-gap", type=float, default=0.5, metavar="S",
        help="sweeps further apart restart the buffer (no merge across the gap; default 0.5 s)",
    )  # fmt: skip
    p.add_argument("--sequential", action="store_true", help="no overlap of consecutive frames")
    p.add_argument("--warmup", type=int, default=1, help="first frames left out of the figures")
    p.add_argument("--out", default=None, help="folder for per-frame labels (NAME.bin / .npy)")
    p.add_argument(
        "--out-mcap", default=None, metavar="OUT.mcap",
        help="with --bag: the labelled clouds (and occupied voxels) with the recording's /tf, "
        "an MCAP that Foxglove and RViz 2 open",
    )  # fmt: skip
    _add_large_sweeps(p)
    p.add_argument("--threads", type=threads_arg, default=None, help="onnxruntime intra-op threads")
    _add_provider(p)
    p.add_argument("--json", action="store_true", help="print one JSON document")
    p.set_defaults(func=_cmd_stream)
    return parser


#: The extra that provides each optional module a command may import.
EXTRAS = {
    "torch": "torch",
    "onnx": "export",
    "onnxscript": "export",
    "matplotlib": "plot",
    "onnxruntime_ep_openvino": "openvino",
    "rosbags": "ros",
    "mcap": "ros",
}


#: Commands whose torch is the exporter's (torch + onnx + onnxscript).
EXPORTING = ("export", "parity", "demo", "bench")


def missing_extra(err: ModuleNotFoundError, command: str) -> str | None:
    """The install line for a missing optional module, or None if it is not one of ours."""
    top = (err.name or "").split(".")[0]
    extra = EXTRAS.get(top)
    if extra is None:
        return None
    if extra == "torch" and command in EXPORTING:
        extra = "export"
    return (
        f"`pointocc {command}` needs {top}, which is not installed: "
        f"pip install 'pointocc[{extra}]' (the base install runs infer, bench, stream and "
        "info --model)"
    )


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


def _fail(command: str, err: BaseException) -> int:
    first, *rest = str(err).splitlines() or [type(err).__name__]
    print(f"pointocc {command}: error: {first}", file=sys.stderr)
    for line in rest:
        print(f"  {line.strip()}", file=sys.stderr)
    return 2


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ModuleNotFoundError as err:
        hint = missing_extra(err, args.command)
        if hint is None or os.environ.get("POINTOCC_DEBUG"):
            raise
        return _fail(args.command, RuntimeError(hint))
    except (ConfigError, PointsError, OSError, ValueError, RuntimeError) as err:
        if os.environ.get("POINTOCC_DEBUG"):
            raise
        return _fail(args.command, err)
    except Exception as err:  # onnxruntime's own exception types derive from Exception only
        if not type(err).__module__.startswith("onnxruntime") or os.environ.get("POINTOCC_DEBUG"):
            raise
        return _fail(args.command, RuntimeError(f"onnxruntime: {err}"))
    except KeyboardInterrupt:
        print(f"pointocc {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
