"""One worker's part of a run: open the model and the source once, then predict frames by index.

The same `FrameWorker` runs in the command's own process (serial runs) and inside each Ray actor,
so a frame's output does not depend on where it ran.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .manifest import model_fingerprint
from .outputs import input_identity, output_name, output_valid, write_prediction


@dataclass(frozen=True)
class PredictJob:
    """Everything a worker needs, picklable (it is sent to each Ray actor).

    Attributes:
        model: the exported model directory.
        data: the source string (`pointocc.data.sources`), read by every worker itself.
        split: the source's split ("val" by default, as `pointocc eval`).
        out: the output folder.
        threads: onnxruntime threads of each worker's pipeline (None: onnxruntime's default).
        pipeline: the other `Pipeline.from_dir` options (provider, precision, bounds, ...).
        source: builds the source instead of `data` (Python callers; must pickle for Ray).
    """

    model: str
    data: str
    out: str
    split: str = "val"
    threads: int | None = None
    pipeline: dict[str, Any] = field(default_factory=dict)
    source: Callable[[Any], Sequence] | None = None


class FrameWorker:
    """Holds one `Pipeline` and the source; `run(index, previous)` does one frame."""

    def __init__(self, job: PredictJob):
        from pointocc_runtime.pipeline import Pipeline

        from ..data.sources import open_source

        self.job, self.folder = job, Path(job.out)
        self.pipeline = Pipeline.from_dir(job.model, threads=job.threads, **job.pipeline)
        config = self.pipeline.config
        self.source = job.source(config) if job.source else open_source(job.data, config, job.split)
        self.fingerprint = model_fingerprint(self.pipeline)
        self.name = f"{os.uname().nodename}:{os.getpid()}"

    def __len__(self) -> int:
        return len(self.source)

    def run(self, index: int, previous: dict[str, Any] | None = None) -> dict[str, Any]:
        """Predict frame `index` unless `previous` (its manifest record) is still valid: the same
        frame name and input, and the output file unchanged. Returns the frame's record, with
        "skipped": True when nothing was redone; a frame that fails gives a record with "error"
        (the worker lives on)."""
        t0 = time.perf_counter()
        try:
            frame = self.source[index]
        except Exception as e:  # a frame that cannot be read fails alone
            return {"index": index, "name": None, "error": _message(e)}
        try:
            identity = input_identity(frame.points)
            if _still_valid(previous, frame.name, identity, self.folder):
                return {**previous, "skipped": True}
            output = self._predict(frame)
        except Exception as e:
            return {"index": index, "name": frame.name, "error": _message(e)}
        return {
            "index": index,
            "name": frame.name,
            "input_sha256": identity,
            "output": output,
            "seconds": round(time.perf_counter() - t0, 4),
            "worker": self.name,
        }

    def _predict(self, frame) -> dict[str, str]:
        task = self.pipeline.config.task
        if task == "seg":
            return write_prediction(
                self.folder, frame.name, task, self.pipeline.segment(frame.points)
            )
        labels, coarse = self.pipeline.occupancy(frame.points, return_coarse=True)
        argmax = None if self.pipeline.config.occ_coarse_ratio == 1 else coarse.argmax(0)
        return write_prediction(self.folder, frame.name, task, labels, argmax)


def _still_valid(previous, name: str, identity: str, folder: Path) -> bool:
    return (
        previous is not None
        and "output" in previous
        and previous["name"] == name
        and previous["input_sha256"] == identity
        and previous["output"]["file"] == output_name(name, _task_of(previous))
        and output_valid(folder, previous["output"])
    )


def _task_of(record: dict[str, Any]) -> str:
    return "seg" if record["output"]["file"].endswith("_lidarseg.bin") else "occ"


def _message(e: Exception) -> str:
    return f"{type(e).__name__}: {e}"
