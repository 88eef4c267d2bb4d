"""Streaming: `pointocc stream` over a sequence folder, a nuScenes scene, generated sweeps or
a recording."""

from __future__ import annotations

import argparse
import contextlib
import json
from pathlib import Path

from .options import (
    add_large_sweeps,
    add_provider,
    open_pipeline,
    progress,
    threads_arg,
)
from .recording import add_column_options, add_recording_options


def _stream_sweeps(args: argparse.Namespace):
    """The sweeps of --bag (a recording), or of --sequence: a folder, one scene of
    nuscenes:DATAROOT[:VERSION], or generated:N (N generated sweeps at 20 Hz, each a key
    frame)."""
    if args.bag:
        from .recording import open_bag

        return open_bag(args)
    spec = args.sequence
    if args.scene and not spec.startswith("nuscenes:"):
        raise ValueError(f"--scene picks a scene of a nuscenes:DATAROOT sequence, not of {spec}")
    if spec.startswith("nuscenes:"):
        from ..data.nuscenes import NuScenesSource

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

    from .recording import check_out_mcap, mcap_results

    check_out_mcap(args.out_mcap, args.bag)
    out = Path(args.out) if args.out else None
    if out is not None:
        if not out.parent.is_dir():
            raise FileNotFoundError(f"cannot write into {out}: there is no folder {out.parent}")
    pipeline = open_pipeline(args)
    seg = pipeline.config.task == "seg"
    sweeps = _stream_sweeps(args)
    results = mcap_results(args.out_mcap, sweeps, pipeline.config, args.model) if (
        args.out_mcap
    ) else None  # fmt: skip
    if out is not None:
        out.mkdir(exist_ok=True)

    bar = progress(args, "stream")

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


def add_parsers(sub) -> None:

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
    add_large_sweeps(p)
    p.add_argument("--threads", type=threads_arg, default=None, help="onnxruntime intra-op threads")
    add_provider(p)
    p.add_argument("--json", action="store_true", help="print one JSON document")
    p.set_defaults(func=_cmd_stream)
