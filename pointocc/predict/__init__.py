"""`pointocc predict`: an exported model over a whole source, one output file per frame.

    run_predict(job, workers=0)      serial, in this process (no Ray needed)
    run_predict(job, workers=N)      N Ray actors on this machine, or on the cluster at `address`

A run writes into its output folder the frames' files (`outputs`) and `manifest.jsonl`
(`manifest`), which says for every frame which input it was made from and by which model. A
rerun of the same command skips the frames whose input, name and output file are unchanged and
redoes the rest (new, changed, failed, or missing frames), so an interrupted run goes on where it
stopped. A worker that dies loses its frame in flight, which is tried once more on another
worker and then reported as failed. The source is read by the workers themselves: the driver
only hands out frame indices.

torch-free: it needs the runtime, the data sources, and Ray for `workers` > 0.
"""

from __future__ import annotations

import statistics
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

from ..progress import Progress
from . import manifest as manifests
from .engine import RayEngine, SerialEngine
from .outputs import PredictionError, remove_partial
from .work import PredictJob

#: Tries of a frame whose worker died before it is reported as failed.
ATTEMPTS = 2


def run_predict(
    job: PredictJob,
    workers: int = 0,
    address: str | None = None,
    log: Callable[[str], None] = lambda s: None,
    progress: Progress | None = None,
) -> dict[str, Any]:
    """Predict every frame of `job`'s source into `job.out`; returns the run's summary (see
    `summary`). KeyboardInterrupt stops the workers and leaves only whole outputs."""
    folder = Path(job.out)
    folder.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    held = count = None
    with _Lock(folder):
        remove_partial(folder)
        if workers:
            count = _source_length(job)  # a bad model or source is refused before Ray starts
            engine = RayEngine(job, workers, address)
        else:
            engine = SerialEngine(job)
            count = len(engine.worker)
        threads = engine.threads
        try:
            held = _open_manifest(folder, job, engine)
            started = time.perf_counter() - t0
            run = _Run(held, count, progress, log)
            run.drive(engine)
        except KeyboardInterrupt:
            engine.close()
            engine = None
            remove_partial(folder)
            if held is not None:
                log(
                    f"stopped: {len(held.done())} of {count} frames done; run the same command "
                    "again to go on"
                )
            raise
        finally:
            if engine is not None:
                engine.close()
        remove_partial(folder)
    return run.summary(threads, workers, started, time.perf_counter() - t0)


def _source_length(job: PredictJob) -> int:
    """The source's frame count, read here (Ray workers open their own)."""
    from pointocc_runtime.model_dir import read_model_dir

    from ..data.sources import open_source

    config = read_model_dir(job.model, verify=False).config
    return len(job.source(config) if job.source else open_source(job.data, config, job.split))


def _open_manifest(folder: Path, job: PredictJob, engine) -> manifests.Manifest:
    """The folder's manifest, or a new one; refused when it holds another model's outputs."""
    fingerprint = engine.fingerprint()
    if (folder / manifests.FILE).is_file():
        held = manifests.read(folder)
        manifests.check_same_model(held, fingerprint)
        manifests.drop_torn_line(folder)  # what `read` ignored; records go on after it
        return held
    from pointocc_runtime.model_dir import read_model_dir

    config = read_model_dir(job.model, verify=False).config
    return manifests.create(
        folder,
        {
            "task": config.task,
            "config": config.to_dict(),
            "model": fingerprint,
            "data": job.data,
            "split": job.split,
        },
    )


class _Run:
    """The driver's loop: hand out indices, record what comes back, retry the dead."""

    def __init__(self, held: manifests.Manifest, count: int, progress, log):
        self.manifest, self.count, self.progress, self.log = held, count, progress, log
        if progress is not None:
            progress.total = count
        self.todo = deque(range(count))
        self.attempts: dict[int, int] = {}
        self.predicted = self.skipped = 0
        self.failed: list[dict[str, Any]] = []
        self.frame_seconds: list[float] = []
        self.overheads: list[float] = []
        self.t_first = self.t_last = time.perf_counter()

    def drive(self, engine) -> None:
        self.t_first = time.perf_counter()
        in_flight = 0
        while self.todo or in_flight:
            while self.todo and engine.free() > 0:
                index = self.todo.popleft()
                engine.submit(index, self.manifest.records.get(index))
                in_flight += 1
            for index, record, seconds in engine.collect():
                in_flight -= 1
                self._record(index, record, seconds)
        self.t_last = time.perf_counter()

    def _record(self, index: int, record: dict | None, seconds: float) -> None:
        if record is None:  # the worker died on this frame
            self.attempts[index] = self.attempts.get(index, 1) + 1
            if self.attempts[index] <= ATTEMPTS:
                self.log(f"  frame {index}: its worker died; trying it again")
                self.todo.appendleft(index)
                return
            record = {
                "index": index,
                "name": None,
                "attempts": ATTEMPTS,
                "error": f"its worker died on each of {ATTEMPTS} tries (killed, or out of memory)",
            }
        if record.pop("skipped", False):
            self.skipped += 1
        else:
            self.manifest.append(record)
            if "error" in record:
                self.failed.append(record)
                self.log(f"  frame {index} ({record['name']}) failed: {record['error']}")
            else:
                self.predicted += 1
                self.frame_seconds.append(record["seconds"])
                self.overheads.append(seconds - record["seconds"])
        self._advance()

    def _advance(self) -> None:
        done = self.predicted + self.skipped + len(self.failed)
        elapsed = time.perf_counter() - self.t_first
        rate = self.predicted / elapsed if self.predicted else 0.0
        left = (self.count - done) / rate if rate else None
        if rate:
            note = f"{rate:.2f} frames/s, {_duration(left)} left"
        else:
            note = "frames already done are skipped"
        if self.progress is not None and self.progress.enabled:
            self.progress.update(1, note)
        elif done == self.count or done % max(1, self.count // 20) == 0:
            self.log(f"  predict {done}/{self.count}: {note}")

    def summary(self, threads, workers: int, startup: float, total: float) -> dict[str, Any]:
        """{frames, predicted, skipped, failed [{index, name, error}], workers, threads,
        seconds (the whole command), startup_seconds (engine, models and manifest),
        frames_per_s (predicted frames over the time after start-up), median_frame_seconds
        (a worker's own time per frame), median_engine_ms (the rest of a frame's round trip:
        scheduling and transport), out, model (fingerprint id)}."""
        loop = self.t_last - self.t_first
        return {
            "frames": self.count,
            "predicted": self.predicted,
            "skipped": self.skipped,
            "failed": [{k: r.get(k) for k in ("index", "name", "error")} for r in self.failed],
            "workers": workers,
            "threads": threads,
            "seconds": round(total, 3),
            "startup_seconds": round(startup, 3),
            "frames_per_s": round(self.predicted / loop, 4) if self.predicted and loop else None,
            "median_frame_seconds": _median(self.frame_seconds),
            "median_engine_ms": _median([1e3 * s for s in self.overheads]),
            "out": str(self.manifest.folder),
            "model": self.manifest.header["model"]["id"],
        }


def _median(values: list[float]) -> float | None:
    return round(statistics.median(values), 4) if values else None


def _duration(seconds: float) -> str:
    seconds = int(seconds)
    if seconds >= 3600:
        return f"{seconds // 3600}h{seconds % 3600 // 60:02d}m"
    if seconds >= 60:
        return f"{seconds // 60}m{seconds % 60:02d}s"
    return f"{seconds}s"


class _Lock:
    """One run per output folder at a time (an advisory lock on `.predict.lock`)."""

    def __init__(self, folder: Path):
        self.path, self.fh = folder / ".predict.lock", None

    def __enter__(self):
        try:
            import fcntl
        except ModuleNotFoundError:  # not POSIX: no lock
            return self
        self.fh = open(self.path, "a")
        try:
            fcntl.flock(self.fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self.fh.close()
            raise PredictionError(
                f"another `pointocc predict` is writing to {self.path.parent}; "
                "wait for it, or give another --out folder"
            ) from None
        return self

    def __exit__(self, *exc):
        if self.fh is not None:
            self.fh.close()


__all__ = ["ATTEMPTS", "PredictJob", "PredictionError", "run_predict"]
