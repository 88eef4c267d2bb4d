"""The command line's side of vehicle recordings: the column and recording options, `info --bag`,
`infer --bag --index`, `stream --bag` and its `--out-mcap` results file.

The readers live in the runtime (`pointocc_runtime.recording`); this module only turns options
into their arguments and frames into results records.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

from pointocc_runtime.recording.fields import ColumnMap

from .. import __version__


def add_column_options(p: argparse.ArgumentParser) -> None:
    """How a PCD's or a PointCloud2's fields become the model's x, y, z, intensity[, ring]."""
    p.add_argument(
        "--intensity-field", default=None, metavar="NAME",
        help="the field read as intensity (default: intensity, else i)",
    )  # fmt: skip
    p.add_argument(
        "--intensity-scale", type=float, default=1.0, metavar="S",
        help="intensity = field x S, to reach nuScenes' 0..255 (default 1: Velodyne, Hesai and "
        "Livox drivers write 0..255 already; e.g. 0.0039 for a 16-bit 0..65535 field)",
    )  # fmt: skip
    p.add_argument(
        "--fill-intensity", type=float, default=None, metavar="V",
        help="the intensity of every point of a cloud without an intensity field (default: "
        "such a cloud is refused)",
    )  # fmt: skip
    p.add_argument(
        "--ring-field", default=None, metavar="NAME",
        help="the field read as the fifth column (default: ring, channel or line where present; "
        "none: four columns)",
    )  # fmt: skip


def column_map(args: argparse.Namespace) -> ColumnMap:
    return ColumnMap(
        intensity=getattr(args, "intensity_field", None),
        intensity_scale=getattr(args, "intensity_scale", 1.0),
        fill_intensity=getattr(args, "fill_intensity", None),
        ring=getattr(args, "ring_field", None),
    )


def add_recording_options(p: argparse.ArgumentParser, *, poses: bool = True, group=None) -> None:
    """--bag (in `group` where given) and what picks the clouds (and, for streams, their poses)
    out of it."""
    (group or p).add_argument(
        "--bag", default=None, metavar="REC",
        help="a recording: ROS 1 .bag, ROS 2 bag folder (sqlite3 or MCAP) or .mcap file",
    )  # fmt: skip
    p.add_argument("--topic", default=None, help="its PointCloud2 topic (default: the only one)")
    if not poses:
        return
    p.add_argument(
        "--fixed-frame", default=None, metavar="FRAME",
        help="the frame sweeps are merged in (default: the root of the cloud's /tf chain)",
    )  # fmt: skip
    p.add_argument(
        "--base-frame", default=None, metavar="FRAME",
        help="the vehicle frame between it and the LiDAR (default: base_link, base_footprint, "
        "ego_vehicle or ego, whichever is on the chain)",
    )  # fmt: skip
    p.add_argument("--odom", default=None, metavar="TOPIC", help="a nav_msgs/Odometry topic")
    p.add_argument(
        "--max-pose-gap", type=float, default=1.0, metavar="S",
        help="interpolate a pose between two recorded ones at most S seconds apart (default 1)",
    )  # fmt: skip
    p.add_argument(
        "--skip-missing-poses", action="store_true",
        help="leave out (and count) clouds whose pose the transforms cannot give, instead of "
        "stopping at the first",
    )  # fmt: skip


def open_bag(args: argparse.Namespace):
    from pointocc_runtime.recording.bag import open_recording

    return open_recording(
        args.bag, args.topic, columns=column_map(args),
        fixed_frame=getattr(args, "fixed_frame", None),
        base_frame=getattr(args, "base_frame", None), odometry=getattr(args, "odom", None),
        max_pose_gap_s=getattr(args, "max_pose_gap", 1.0),
        on_missing_pose="skip" if getattr(args, "skip_missing_poses", False) else "error",
    )  # fmt: skip


def bag_points(args: argparse.Namespace) -> np.ndarray:
    """The points of cloud --index of --bag (infer)."""
    from pointocc_runtime.recording.bag import open_recording

    recording = open_recording(args.bag, args.topic, columns=column_map(args))
    sweep = recording.cloud(args.index)
    if sweep.dropped:
        print(f"cloud {sweep.index} of {recording.topic}: {sweep.dropped:,} points with a NaN "
              "left out", file=sys.stderr)  # fmt: skip
    return sweep.points


# ------------------------------------------------------------------------------------------------
# pointocc info --bag


def bag_info(path: str) -> dict[str, Any]:
    """Topics, types, counts and span of a recording; each cloud topic's first layout; frames."""
    from pointocc_runtime.recording.bag import (
        CLOUD_TYPE,
        first_cloud_layout,
        open_recording,
        recording_topics,
    )

    topics, summary = recording_topics(path)
    doc: dict[str, Any] = {**summary, "topics": [t.__dict__ for t in topics]}
    start, end = summary["start_ns"], summary["end_ns"]
    doc["duration_s"] = round((end - start) * 1e-9, 3) if start is not None else 0.0
    clouds = {}
    for t in topics:
        if t.msgtype == CLOUD_TYPE and t.count:
            clouds[t.name] = first_cloud_layout(path, t.name)
    doc["clouds"] = clouds
    if clouds:
        recording = open_recording(path, next(iter(clouds)))
        doc["frames"] = recording.tree.frames
    return doc


def format_bag_info(doc: dict[str, Any]) -> str:
    lines = [f"{doc['path']}: {doc['messages']:,} messages over {doc['duration_s']} s"]
    width = max((len(t["name"]) for t in doc["topics"]), default=0)
    for t in doc["topics"]:
        lines.append(f"  {t['name']:<{width}}  {t['msgtype']}  {t['count']:,}")
    for topic, layout in doc["clouds"].items():
        lines.append(
            f"{topic}: frame {layout['frame_id']}, {layout['width']} x {layout['height']}, "
            f"point_step {layout['point_step']}{', big-endian' if layout['is_bigendian'] else ''}"
            f"{'' if layout['is_dense'] else ', not dense'}: {layout['fields']}"
        )
    if "frames" in doc:
        lines.append(f"transform frames: {', '.join(doc['frames']) or 'none'}")
    return "\n".join(lines)


# ------------------------------------------------------------------------------------------------
# pointocc stream --out-mcap


def mcap_results(path: str, recording, config, model: str):
    from pointocc_runtime.recording.results import RecordingResults

    return RecordingResults(path, recording, config, model=model, version=__version__)


def check_out_mcap(path: str | None, bag: str | None) -> None:
    if path is None:
        return
    if bag is None:
        raise ValueError("--out-mcap writes the results of a recording: give it with --bag")
    out = Path(path)
    if out.suffix.lower() != ".mcap":
        raise ValueError(f"--out-mcap {out.name}: use a .mcap file name")
    if not out.parent.is_dir():
        raise FileNotFoundError(f"cannot write {out}: there is no folder {out.parent}")


__all__ = [
    "mcap_results",
    "add_column_options",
    "add_recording_options",
    "bag_info",
    "bag_points",
    "check_out_mcap",
    "column_map",
    "format_bag_info",
    "open_bag",
]
