"""A stream of LiDAR sweeps in, one answer per key frame out: recorded sequences and the loop.

    report = pipeline.stream(open_sequence("seq/"), on_frame=lambda f: ...)

Each sweep goes into a `SweepBuffer`; at each key frame the buffer's merged cloud (the newest
sweep plus its earlier ones, as the training reader builds it) runs through the pipeline's
stages. With overlap=True the front of the next frame (merge, preprocessing, projector) runs in
a second thread while this frame's backbone and head run: onnxruntime releases the GIL, so the
two halves share the cores, and throughput can exceed 1 / latency. The labels are the same
either way; only the timing differs.

Recorded sequence layouts (`open_sequence`):

    DIR/poses.json      {"calibration": {"translation": [3], "rotation": [w, x, y, z]},
                         "sweeps": [{"file": "sweeps/000000.bin", "timestamp": <int us>,
                                     "ego_pose": {"translation": [3], "rotation": [4]},
                                     "key": true}, ...]}
    DIR/sweeps/...      one point file per sweep, read by `io.read_points` (`.bin` float32 x 4,
                        `.pcd.bin` float32 x 5, `.npy`), in the sweep's LiDAR frame

    "key" (default true) marks the sweeps to answer on; a sweep may carry its own "calibration"
    (LiDAR -> ego). Sweeps are listed in time order.

    DIR/frameNN_points.bin + DIR/frameNN_meta.json
                        one key frame per pair (float32 x 4 points; meta with "ego_pose", its
                        "timestamp" in us, and "lidar_calibrated_sensor"), every frame a key
"""

from __future__ import annotations

import json
import math
import queue
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .io import read_points, write_atomic
from .labels import check_finite, expand, labels_from_logits
from .preprocess import PreparedPoints
from .sweeps import DEFAULT_MAX_GAP_S, StampedSweep, SweepBuffer
from .synthetic import toy_sweep
from .upsample import grid_labels

#: Earlier sweeps the training sources merge per task (`pointocc.data.sources`): the
#: occupancy models take the key frame + 10 sweeps, the segmentation models the key frame only.
TRAINING_SWEEPS = {"occ": 10, "seg": 0}

#: The stages timed per frame, in order; "latency" is the key sweep's arrival to its labels.
STAGES = ("merge", "preprocess", "projector", "backbone", "head", "upsample", "output")

#: nuScenes' LIDAR_TOP calibration of the shared sequences (LiDAR -> ego), for generated ones.
GENERATED_CALIB = {
    "translation": [0.943713, 0.0, 1.84023],
    "rotation": [
        0.7077955119163518,
        -0.006492242056004365,
        0.010646214713995808,
        -0.7063073142877817,
    ],
}


class SequenceError(ValueError):
    """A recorded sequence that cannot be read: what was expected, what was found."""


# ------------------------------------------------------------------------------------------------
# Recorded and generated sequences


@dataclass
class RecordedSequence:
    """The sweeps of a sequence folder, read from disk one at a time while iterating."""

    path: Path
    entries: list[dict[str, Any]]  # file, timestamp, ego_pose, calib, key, name

    def __len__(self) -> int:
        return len(self.entries)

    @property
    def keys(self) -> int:
        return sum(bool(e["key"]) for e in self.entries)

    def __iter__(self) -> Iterator[StampedSweep]:
        for e in self.entries:
            points = read_points(self.path / e["file"])
            yield StampedSweep(
                points, e["timestamp"], e["ego_pose"], e["calib"], e["key"], e["name"]
            )


def _stem(file: str) -> str:
    name = Path(file).name
    for suffix in (".pcd.bin", ".bin", ".npy", ".pcd"):
        if name.endswith(suffix):
            return name[: -len(suffix)]
    return name


def _poses_json(path: Path) -> list[dict[str, Any]]:
    doc = json.loads((path / "poses.json").read_text())
    if not isinstance(doc, dict) or not isinstance(doc.get("sweeps"), list):
        raise SequenceError(
            f"{path / 'poses.json'}: expected an object with a 'sweeps' list (and a "
            "'calibration'), see pointocc_runtime.stream"
        )
    default_calib = doc.get("calibration")
    entries = []
    for i, s in enumerate(doc["sweeps"]):
        missing = [k for k in ("file", "timestamp", "ego_pose") if k not in s]
        calib = s.get("calibration", default_calib)
        if calib is None:
            missing.append("calibration")
        if missing:
            raise SequenceError(
                f"{path / 'poses.json'}: sweep {i} lacks {missing}; each sweep needs file, "
                "timestamp (int us) and ego_pose, and a calibration of its own or the file's"
            )
        entries.append(
            dict(
                file=s["file"],
                timestamp=s["timestamp"],
                ego_pose=s["ego_pose"],
                calib=calib,
                key=bool(s.get("key", True)),
                name=_stem(s["file"]),
            )
        )
    return entries


def _frame_metas(path: Path) -> list[dict[str, Any]]:
    entries = []
    for meta_file in sorted(path.glob("*_meta.json")):
        stem = meta_file.name[: -len("_meta.json")]
        points = f"{stem}_points.bin"
        meta = json.loads(meta_file.read_text())
        pose, calib = meta.get("ego_pose"), meta.get("lidar_calibrated_sensor")
        if pose is None or calib is None or not (path / points).is_file():
            raise SequenceError(
                f"{meta_file}: expected 'ego_pose' and 'lidar_calibrated_sensor' and a "
                f"{points} beside it"
            )
        stamp = meta.get("timestamp", pose.get("timestamp"))
        entries.append(
            dict(file=points, timestamp=stamp, ego_pose=pose, calib=calib, key=True, name=stem)
        )
    return entries


def open_sequence(path: str | Path) -> RecordedSequence:
    """A recorded sequence folder in either layout of this module's docstring."""
    path = Path(path)
    if not path.is_dir():
        raise FileNotFoundError(f"no sequence folder at {path}")
    if (path / "poses.json").is_file():
        entries = _poses_json(path)
    elif any(path.glob("*_meta.json")):
        entries = _frame_metas(path)
    else:
        raise SequenceError(
            f"{path}: found neither poses.json nor frameNN_meta.json files; a sequence folder "
            "holds poses.json + sweeps/ or frameNN_points.bin + frameNN_meta.json pairs"
        )
    if not entries:
        raise SequenceError(f"{path}: the sequence lists no sweeps")
    return RecordedSequence(path, entries)


def write_sequence(path: str | Path, sweeps: Iterable[StampedSweep]) -> Path:
    """Write sweeps as a `poses.json` sequence folder (points as float32 x 4 `.bin` files, or x 5
    `.pcd.bin` files for sweeps of 5 or more columns).

    Poses and calibrations must be records (`translation`, `rotation`). Returns the folder.
    """
    path = Path(path)
    (path / "sweeps").mkdir(parents=True, exist_ok=True)
    listed = []
    for i, s in enumerate(sweeps):
        columns = 5 if s.points.shape[1] >= 5 else 4
        file = f"sweeps/{i:06d}" + (".pcd.bin" if columns == 5 else ".bin")
        points = np.ascontiguousarray(s.points[:, :columns], np.float32)
        write_atomic(path / file, points.tofile)
        record = {"file": file, "timestamp": int(s.timestamp), "key": bool(s.key)}
        record["ego_pose"] = {
            k: list(map(float, s.ego_pose[k])) for k in ("translation", "rotation")
        }
        record["calibration"] = {
            k: list(map(float, s.calib[k])) for k in ("translation", "rotation")
        }
        listed.append(record)
    doc = json.dumps({"sweeps": listed}, indent=1)
    write_atomic(path / "poses.json", lambda tmp: Path(tmp).write_text(doc))
    return path


def circuit_pose(i: int, period: int, speed: float = 10.0, hz: float = 20.0) -> dict:
    """The ego pose of sweep `i` driving a closed circle at `speed` m/s, sampled at `hz`.

    Sweeps `period` apart have bit-identical poses, so a generated sequence repeats exactly.
    """
    step = (i % period) / period
    radius = speed * period / hz / (2 * math.pi)
    angle = 2 * math.pi * step
    yaw = angle + math.pi / 2  # heading along the circle
    return {
        "translation": [600.0 + radius * math.cos(angle), 1600.0 + radius * math.sin(angle), 0.0],
        "rotation": [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)],
    }


def generated_sequence(
    sweeps: int,
    *,
    every: int = 1,
    num_points: int = 30_000,
    period: int = 100,
    hz: float = 20.0,
    seed: int = 0,
) -> Iterator[StampedSweep]:
    """A generated stream: `toy_sweep` clouds from an ego driving a circle, at `hz`.

    Sweep i has the points of toy_sweep(seed + i % period) and `circuit_pose(i, period)`; every
    `every`-th sweep is a key frame. The stream repeats exactly every `period` sweeps, so key
    frames `period` apart merge identical clouds. At most `period` clouds are held.
    """
    if period < 1 or every < 1:
        raise ValueError(f"period and every must be >= 1, got {period}, {every}")
    clouds: dict[int, np.ndarray] = {}
    dt = int(round(1e6 / hz))
    for i in range(sweeps):
        j = i % period
        if j not in clouds:
            clouds[j] = toy_sweep(num_points, seed=seed + j)
        stamp = 1_531_884_156_948_944 + i * dt
        key = (i + 1) % every == 0
        yield StampedSweep(
            clouds[j], stamp, circuit_pose(i, period, hz=hz), GENERATED_CALIB, key, f"{i:06d}"
        )


# ------------------------------------------------------------------------------------------------
# Per-frame results and statistics


@dataclass
class FrameResult:
    """One key frame's answer.

    Attributes:
        index: key frames counted from 0.
        name, timestamp: the key sweep's.
        num_key_points: points of the key sweep (the first rows of the merged cloud).
        num_points: points of the merged cloud.
        labels: uint8 [num_points] (seg, classes 1..16) or [X, Y, Z] (occ, 0 = empty).
        times: ms per stage (`STAGES`, without "output").
        latency: ms from the key sweep's arrival to its labels.
        sweep: the key sweep itself (its points, poses and, from a recording, its stamp and
            frame), for writers that put the labels beside the points.
    """

    index: int
    name: str
    timestamp: int
    num_key_points: int
    num_points: int
    labels: np.ndarray
    times: dict[str, float]
    latency: float
    sweep: StampedSweep | None = None


@dataclass
class StreamReport:
    """Throughput and per-stage latency percentiles of a stream (ms; after `warmup` frames)."""

    frames: int
    warmup: int
    overlap: bool
    wall_s: float
    fps: float
    restarts: int
    percentiles: dict[str, dict[str, float]] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        p50 = self.percentiles.get("latency", {}).get("p50")
        return {
            "frames": self.frames,
            "warmup_frames": self.warmup,
            "overlap": self.overlap,
            "wall_s": round(self.wall_s, 3),
            "fps": round(self.fps, 3),
            "one_over_latency_p50": round(1e3 / p50, 3) if p50 else None,
            "buffer_restarts": self.restarts,
            "ms": self.percentiles,
        }


class StageStats:
    """The last `window` values of each stage, for percentiles (bounded memory)."""

    def __init__(self, window: int = 10_000):
        self.values: dict[str, deque[float]] = {}
        self.window = window

    def add(self, times: dict[str, float]) -> None:
        for k, v in times.items():
            self.values.setdefault(k, deque(maxlen=self.window)).append(v)

    def percentiles(self) -> dict[str, dict[str, float]]:
        order = [s for s in (*STAGES, "latency") if s in self.values]
        out = {}
        for k in order:
            p50, p90, p99 = np.percentile(np.asarray(self.values[k]), [50, 90, 99])
            out[k] = {"p50": round(p50, 3), "p90": round(p90, 3), "p99": round(p99, 3)}
        return out


def format_report(report: StreamReport) -> str:
    """A few lines: throughput against 1 / latency, then p50 / p90 / p99 per stage."""
    d = report.as_dict()
    mode = "overlapped front and back" if report.overlap else "sequential"
    lines = [
        f"{report.frames} frames ({report.warmup} warm-up not counted), {mode}: "
        f"{d['fps']:.2f} frames/s; 1 / p50 latency = {d['one_over_latency_p50']} /s; "
        f"buffer restarts {report.restarts}",
        f"{'ms':<11}{'p50':>10}{'p90':>10}{'p99':>10}",
    ]
    for stage, p in report.percentiles.items():
        lines.append(f"{stage:<11}{p['p50']:>10.1f}{p['p90']:>10.1f}{p['p99']:>10.1f}")
    return "\n".join(lines)


# ------------------------------------------------------------------------------------------------
# The loop


@dataclass
class _Front:
    """A key frame after the front half: its projector outputs, waiting for the backbone."""

    sweep: StampedSweep
    arrival: float  # perf_counter seconds
    num_points: int
    prepared: PreparedPoints
    planes: list[np.ndarray]
    times: dict[str, float]
    keep: np.ndarray | None  # bool [N] of the points run, None if all (`Pipeline.valid`)


class _Stages:
    """The pipeline's stages split into a front (merge .. projector) and a back (backbone ..
    labels), the same calls as `Pipeline.tpv` / `query` / `grid_logits` / `occupancy`."""

    def __init__(self, pipeline, buffer: SweepBuffer):
        self.pipeline, self.buffer = pipeline, buffer
        self.task = pipeline.config.task
        if self.task == "occ":
            _ = pipeline.grid  # the grid tables, built once here rather than inside a frame

    def front(self, sweep: StampedSweep, arrival: float, push_ms: float) -> _Front:
        t0 = time.perf_counter()
        merged = self.buffer.merged()
        t1 = time.perf_counter()
        run, keep = self.pipeline.valid(merged)
        prepared = self.pipeline.prepare(run)
        t2 = time.perf_counter()
        planes = self.pipeline.project(prepared)  # with the pooling trees, whole or split
        t3 = time.perf_counter()
        times = {
            "merge": push_ms + (t1 - t0) * 1e3,
            "preprocess": (t2 - t1) * 1e3,
            "projector": (t3 - t2) * 1e3,
        }
        return _Front(sweep, arrival, len(merged), prepared, planes, times, keep)

    def back(self, f: _Front) -> tuple[np.ndarray, dict[str, float]]:
        pipeline, times = self.pipeline, dict(f.times)
        pipeline.timings = {}  # per call, and written by both threads here: not reported
        t0 = time.perf_counter()
        tpv = pipeline.encode(f.planes)
        t1 = time.perf_counter()
        if self.task == "seg":
            labels = labels_from_logits(pipeline.query(tpv, f.prepared.queries), "seg")
            if f.keep is not None:  # the dropped points: label 0, as `Pipeline.segment`
                labels = expand(labels, f.keep, 0)
            t2 = t3 = time.perf_counter()
        else:
            coarse = pipeline.grid_logits(tpv)
            check_finite(coarse, "coarse voxels", axis=0)
            t2 = time.perf_counter()
            labels = grid_labels(coarse, pipeline.config.occ_coarse_ratio)
            t3 = time.perf_counter()
            times["upsample"] = (t3 - t2) * 1e3
        times["backbone"], times["head"] = (t1 - t0) * 1e3, (t2 - t1) * 1e3
        return labels, times


_DONE = object()


def _fronts(
    stages: _Stages, sweeps: Iterable[StampedSweep], gate: Callable[[], bool] | None = None
) -> Iterator[_Front]:
    """Push every sweep into the buffer; yield the front half of each key frame, each started
    only once `gate()` allows it (False: stop)."""
    for sweep in sweeps:
        arrival = time.perf_counter()
        stages.buffer.push(sweep.points, sweep.timestamp, sweep.ego_pose, sweep.calib)
        if sweep.key:
            if gate is not None and not gate():
                return
            yield stages.front(sweep, arrival, (time.perf_counter() - arrival) * 1e3)


def _threaded(stages: _Stages, sweeps: Iterable[StampedSweep]) -> Iterator[_Front]:
    """`_fronts` in a second thread, at most one frame ahead: the front of frame t + 1 starts
    when the back of frame t takes frame t. Its errors are raised here."""
    stop = threading.Event()
    slot = threading.Semaphore(1)
    handoff: queue.Queue = queue.Queue(maxsize=1)

    def gate() -> bool:
        while not stop.is_set():
            if slot.acquire(timeout=0.1):
                return True
        return False

    def put(item) -> None:
        while not stop.is_set():
            try:
                handoff.put(item, timeout=0.1)
                return
            except queue.Full:
                continue

    def work():
        try:
            for front in _fronts(stages, sweeps, gate):
                put(front)
            put(_DONE)
        except BaseException as e:  # handed to the consumer, which raises it
            put(e)

    thread = threading.Thread(target=work, name="pointocc-stream-front", daemon=True)
    thread.start()
    try:
        while True:
            item = handoff.get()
            if item is _DONE:
                return
            if isinstance(item, BaseException):
                raise item
            slot.release()  # the next front may start while this frame's back runs
            yield item
    finally:
        stop.set()
        thread.join()


def run_stream(
    pipeline,
    sweeps: Iterable[StampedSweep],
    *,
    sweeps_per_frame: int | None = None,
    max_gap_s: float = DEFAULT_MAX_GAP_S,
    on_gap: str = "restart",
    overlap: bool = True,
    warmup: int = 1,
    on_frame: Callable[[FrameResult], None] | None = None,
    window: int = 10_000,
) -> StreamReport:
    """Run a pipeline over a stream of sweeps, answering at every key sweep.

    Args:
        pipeline: a `Pipeline`.
        sweeps: StampedSweep in time order (`open_sequence`, `generated_sequence`, a live feed).
        sweeps_per_frame: earlier sweeps merged per key frame (default: `TRAINING_SWEEPS` of
            the model's task).
        max_gap_s, on_gap: the buffer's gap rule (`SweepBuffer`).
        overlap: run the next frame's front half in a second thread during this frame's back
            half (same labels as overlap=False).
        warmup: first frames left out of the throughput and the percentiles.
        on_frame: called with each FrameResult, in order, in the calling thread; its time is
            the "output" stage.
        window: the percentiles cover at most the last `window` frames.

    Returns:
        StreamReport. Pipeline.timings is not meaningful during or after a stream.

    Raises:
        SweepError: a sweep the buffer refuses (the message names the sweep's timestamp).
    """
    if sweeps_per_frame is None:
        sweeps_per_frame = TRAINING_SWEEPS[pipeline.config.task]
    if sweeps_per_frame and getattr(sweeps, "has_poses", True) is False:
        raise SequenceError(
            f"{getattr(sweeps, 'path', 'the recording')} holds no poses (no /tf, /tf_static or "
            f"odometry), so its clouds cannot be merged: the {pipeline.config.task} model takes "
            f"{sweeps_per_frame} earlier sweeps per frame. Name an odometry topic (--odom), or "
            "merge none (--sweeps 0; the model then sees sparser clouds than in training)"
        )
    buffer = SweepBuffer(sweeps_per_frame, max_gap_s=max_gap_s, on_gap=on_gap)
    stages = _Stages(pipeline, buffer)
    stats = StageStats(window)
    fronts = _threaded(stages, sweeps) if overlap else _fronts(stages, sweeps)
    count, start = 0, time.perf_counter()
    try:
        for front in fronts:
            labels, times = stages.back(front)
            done = time.perf_counter()
            frame = FrameResult(
                count,
                front.sweep.name,
                front.sweep.timestamp,
                len(front.sweep.points),
                front.num_points,
                labels,
                times,
                (done - front.arrival) * 1e3,
                front.sweep,
            )
            if on_frame is not None:
                on_frame(frame)
            times["output"] = (time.perf_counter() - done) * 1e3
            count += 1
            if count == warmup:
                start = time.perf_counter()
            elif count > warmup:
                stats.add({**times, "latency": frame.latency})
    finally:
        fronts.close()  # ends the front thread
    wall = time.perf_counter() - start
    measured = max(count - warmup, 0)
    return StreamReport(
        frames=count,
        warmup=min(warmup, count),
        overlap=overlap,
        wall_s=wall,
        fps=measured / wall if measured and wall > 0 else float("nan"),
        restarts=buffer.restarts,
        percentiles=stats.percentiles(),
    )
