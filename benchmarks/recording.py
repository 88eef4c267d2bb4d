"""Recordings: what reading costs next to the model, and that it stays flat however long.

    python benchmarks/recording.py decode --model m/nano-occ [--model m/occ] [--runs 20]
    python benchmarks/recording.py memory --model m/nano-seg [--clouds 1000] [--points 20000]
    python benchmarks/recording.py pcd [--runs 20]

decode: the shared 271,156-point 10-sweep cloud (`../shared/data/nuscenes_10sweeps`) as one
PointCloud2 message in each driver's layout (tests/recordings.py), serialised as rosbag2 stores
it. Per layout, the median over --runs of deserialising the message (rosbags) and decoding it
into the model's columns (`decode_cloud`), beside `np.fromfile` of the same points as a .pcd.bin
and the median frame (`Pipeline.occupancy` or `segment`) of each --model on those points, run in
the same process, alternately; the figure that matters is decode / frame.

pcd: the same cloud as binary and binary_compressed PCD files read by `read_pcd`, beside
`np.fromfile` of the floats.

memory: a generated recording of --clouds clouds (ROS 2 MCAP, Velodyne layout, /tf poses),
read three ways, each in a fresh process reporting its peak RSS (VmHWM) and the RSS after
each tenth of the recording: iterating `open_recording` (clouds decoded with poses); `stream
--bag` of --model over it (no output); and, as the baseline, the interpreter with the same
imports done. Flat memory: the RSS after the last tenth equals that after the first within the
allocator's noise, and the peak is far below the recording's size. The reader's rate (clouds/s)
beside the stream's fps says which one the stream waits for.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests"))
SHARED = HERE.parents[1] / "shared" / "data"


def _status(key: str) -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(key):
                return int(line.split()[1]) / 1024
    return float("nan")


def rss_mb() -> float:
    return _status("VmRSS:")


def peak_mb() -> float:
    """This process's peak RSS (VmHWM, reset by exec; getrusage's ru_maxrss is not: a child
    would report its parent's peak)."""
    return _status("VmHWM:")


# ------------------------------------------------------------------------------------------------
# decode


def decode(models: list[str], runs: int) -> dict:
    from recordings import DRIVERS, cloud_bytes, cloud_message
    from rosbags.typesys import Stores, get_typestore

    from pointocc_runtime import Pipeline
    from pointocc_runtime.recording.bag import decode_cloud

    (path,) = sorted((SHARED / "nuscenes_10sweeps").glob("*.pcd.bin"))
    points = np.fromfile(path, np.float32).reshape(-1, 5)
    # the 10-sweep file's fifth column is the time lag; as a "ring" it is carried, not rounded
    store = get_typestore(Stores.ROS2_HUMBLE)
    raw = {}
    for driver in DRIVERS:
        cloud = points.copy()
        if driver == "hesai":  # uint8 intensity, and a uint16 channel: integer values only
            cloud[:, 3] = np.round(cloud[:, 3])
        cloud[:, 4] = np.round(cloud[:, 4] * 10)  # integer "ring" for the u8 / u16 fields
        message = cloud_message(store.types, cloud_bytes(cloud, driver), 1, "lidar", False)
        raw[driver] = (store.serialize_cdr(message, "sensor_msgs/msg/PointCloud2"), cloud)

    pipelines = [Pipeline.from_dir(m) for m in models]

    def frame(p) -> None:
        (p.segment if p.config.task == "seg" else p.occupancy)(points)

    def read_bin() -> None:
        np.fromfile(path, np.float32).reshape(-1, 5)

    steps = {f"decode {d}": d for d in DRIVERS}
    times: dict[str, list[float]] = {name: [] for name in steps}
    times["np.fromfile .pcd.bin"] = []
    for m in models:
        times[f"frame {m}"] = []
    for p in pipelines:
        frame(p)  # warm-up
    for _ in range(runs):
        for name, driver in steps.items():
            data, cloud = raw[driver]
            t0 = time.perf_counter()
            message = store.deserialize_cdr(data, "sensor_msgs/msg/PointCloud2")
            decoded = decode_cloud(message)
            times[name].append((time.perf_counter() - t0) * 1e3)
            assert np.array_equal(decoded.points, cloud), driver
        t0 = time.perf_counter()
        read_bin()
        times["np.fromfile .pcd.bin"].append((time.perf_counter() - t0) * 1e3)
        for m, p in zip(models, pipelines):
            t0 = time.perf_counter()
            frame(p)
            times[f"frame {m}"].append((time.perf_counter() - t0) * 1e3)
    ms = {name: round(statistics.median(v), 2) for name, v in times.items()}
    ratios = {
        m: {d: round(ms[f"decode {d}"] / ms[f"frame {m}"] * 100, 2) for d in DRIVERS}
        for m in models
    }
    return {"points": len(points), "runs": runs, "median_ms": ms, "decode_percent_of_frame": ratios}


# ------------------------------------------------------------------------------------------------
# pcd


def pcd(runs: int) -> dict:
    """The 10-sweep cloud as PCD files (x y z intensity float32, ring uint16): `read_pcd` of the
    binary and (with the `lzf` module to compress) binary_compressed files, against
    `np.fromfile` of the same floats; medians of `runs`."""
    from pointocc_runtime.recording import pcd as reader

    (path,) = sorted((SHARED / "nuscenes_10sweeps").glob("*.pcd.bin"))
    points = np.fromfile(path, np.float32).reshape(-1, 5)
    n = len(points)
    dtype = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"),
                      ("ring", "<u2")])  # fmt: skip
    rows = np.zeros(n, dtype)
    for i, name in enumerate(dtype.names):
        rows[name] = points[:, i] if name != "ring" else np.round(points[:, 4] * 10)
    head = (f"VERSION 0.7\nFIELDS x y z intensity ring\nSIZE 4 4 4 4 2\nTYPE F F F F U\n"
            f"COUNT 1 1 1 1 1\nWIDTH {n}\nHEIGHT 1\nPOINTS {n}\nDATA ")  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        files = {"binary": Path(tmp) / "b.pcd", "binary_compressed": Path(tmp) / "c.pcd"}
        files["binary"].write_bytes((head + "binary\n").encode() + rows.tobytes())
        try:
            import lzf

            columns = b"".join(rows[name].tobytes() for name in dtype.names)
            packed = lzf.compress(columns)
            files["binary_compressed"].write_bytes(
                (head + "binary_compressed\n").encode()
                + np.array([len(packed), len(columns)], "<u4").tobytes()
                + packed
            )
        except ImportError:
            del files["binary_compressed"]
        bin_file = Path(tmp) / "p.bin"
        points.tofile(bin_file)
        times: dict[str, list[float]] = {f"read_pcd {k}": [] for k in files}
        times["np.fromfile"] = []
        for _ in range(runs):
            for kind, file in files.items():
                t0 = time.perf_counter()
                cloud = reader.read_pcd(file)
                times[f"read_pcd {kind}"].append((time.perf_counter() - t0) * 1e3)
                assert np.array_equal(cloud.points[:, :4], points[:, :4]), kind
            t0 = time.perf_counter()
            np.fromfile(bin_file, np.float32).reshape(-1, 5)
            times["np.fromfile"].append((time.perf_counter() - t0) * 1e3)
    ms = {name: round(statistics.median(v), 2) for name, v in times.items()}
    return {"points": n, "runs": runs, "median_ms": ms}


# ------------------------------------------------------------------------------------------------
# memory


def write_long(path: Path, clouds: int, points: int) -> Path:
    from recordings import generated_frames, write_recording

    frames = generated_frames(clouds, num_points=points)  # the writer's memory is not measured
    return write_recording(path, frames, "velodyne", storage="ros2-mcap", extra_topics=False)


def child(kind: str, bag: str, model: str | None, clouds: int) -> dict:
    from pointocc_runtime import Pipeline  # noqa: F401  (the same imports in every child)
    from pointocc_runtime.recording.bag import open_recording

    marks = {max(1, round(clouds * k / 10)) for k in range(1, 11)}
    rss: dict[int, float] = {}
    t0 = time.perf_counter()
    count = 0
    if kind == "baseline":
        rss[0] = round(rss_mb(), 1)
    elif kind == "read":
        for _ in open_recording(bag):
            count += 1
            if count in marks:
                rss[count] = round(rss_mb(), 1)
    elif kind == "stream":
        pipeline = Pipeline.from_dir(model)

        def on_frame(frame) -> None:
            nonlocal count
            count += 1
            if count in marks:
                rss[count] = round(rss_mb(), 1)

        report = pipeline.stream(open_recording(bag), on_frame=on_frame)
        return {"kind": kind, "clouds": count, "fps": round(report.fps, 1),
                "seconds": round(time.perf_counter() - t0, 1), "rss_mb": rss,
                "peak_rss_mb": round(peak_mb(), 1)}  # fmt: skip
    seconds = time.perf_counter() - t0
    return {
        "kind": kind,
        "clouds": count,
        "clouds_per_s": round(count / seconds, 1) if count else None,
        "seconds": round(seconds, 1),
        "rss_mb": rss,
        "peak_rss_mb": round(peak_mb(), 1),
    }


def memory(model: str, clouds: int, points: int) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        bag = write_long(Path(tmp) / "long", clouds, points)
        written = time.perf_counter() - t0
        size = sum(f.stat().st_size for f in Path(bag).glob("*")) / 2**20
        rows = []
        for kind in ("baseline", "read", "stream"):
            out = subprocess.run(
                [sys.executable, __file__, "child", kind, str(bag), model, str(clouds)],
                check=True, capture_output=True, text=True,
            )  # fmt: skip
            rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
    return {"clouds": clouds, "points_per_cloud": points, "recording_mb": round(size, 1),
            "write_s": round(written, 1), "runs": rows}  # fmt: skip


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="what", required=True)
    p = sub.add_parser("decode")
    p.add_argument("--model", action="append", required=True, help="model directories")
    p.add_argument("--runs", type=int, default=20)
    p = sub.add_parser("pcd")
    p.add_argument("--runs", type=int, default=20)
    p = sub.add_parser("memory")
    p.add_argument("--model", required=True)
    p.add_argument("--clouds", type=int, default=1000)
    p.add_argument("--points", type=int, default=20_000)
    p = sub.add_parser("child")
    p.add_argument("kind")
    p.add_argument("bag")
    p.add_argument("model")
    p.add_argument("clouds", type=int)
    args = parser.parse_args()
    if args.what == "decode":
        doc = decode(args.model, args.runs)
    elif args.what == "pcd":
        doc = pcd(args.runs)
    elif args.what == "memory":
        doc = memory(args.model, args.clouds, args.points)
    else:
        doc = child(args.kind, args.bag, args.model, args.clouds)
    print(json.dumps(doc))
    return 0


if __name__ == "__main__":
    sys.exit(main())
