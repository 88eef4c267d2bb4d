"""Where a run's frames are predicted: in this process, or on Ray actors.

Both engines take frame indices and give back manifest records; `run_predict` (`__init__`) holds
the manifest, the retries and the progress line. A Ray actor holds one `FrameWorker` (one
`Pipeline`) for the whole run and gets one frame at a time, so a worker that dies loses only the
frame it was on.

Cores are used once: each actor asks Ray for as many CPUs as its pipeline has onnxruntime
threads, so Ray places no more actors on a machine than its cores allow (`workers x threads`
must fit the cluster's CPUs, or the run is refused before it starts).
"""

from __future__ import annotations

import os
import time
from typing import Any

from .outputs import PredictionError
from .work import FrameWorker, PredictJob


def local_cores() -> int:
    """The cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


class SerialEngine:
    """One worker, in this process: a frame is predicted when it is collected."""

    workers = 1

    def __init__(self, job: PredictJob):
        self.worker = FrameWorker(job)
        self.threads = job.threads
        self.queue: list[tuple[int, dict | None, float]] = []

    def fingerprint(self) -> dict[str, Any]:
        return self.worker.fingerprint

    def free(self) -> int:
        return 1 - len(self.queue)

    def submit(self, index: int, previous: dict | None) -> None:
        self.queue.append((index, previous, time.perf_counter()))

    def collect(self) -> list[tuple[int, dict | None, float]]:
        """[(index, record or None if the worker died, seconds from submit to record)]."""
        index, previous, t0 = self.queue.pop()
        record = self.worker.run(index, previous)
        return [(index, record, time.perf_counter() - t0)]

    def close(self) -> None:
        pass


class RayEngine:
    """`workers` Ray actors of `threads` onnxruntime threads each, on this machine (a local
    Ray started for the run and stopped after it) or on the cluster at `address`."""

    def __init__(self, job: PredictJob, workers: int, address: str | None = None):
        try:
            import ray
        except ModuleNotFoundError as e:
            raise ModuleNotFoundError(
                "--workers runs on Ray, which is not installed: pip install 'pointocc[cluster]'",
                name="ray",
            ) from e
        self.ray, self.workers = ray, workers
        self.started = not ray.is_initialized()
        if self.started:
            if address is None:
                ray.init(
                    address="local",
                    num_cpus=local_cores(),
                    include_dashboard=False,
                    log_to_driver=False,
                    logging_level="warning",
                )
            else:
                ray.init(address=address, log_to_driver=False, logging_level="warning")
        cores = int(ray.cluster_resources().get("CPU", 0))
        self.threads = job.threads or max(1, cores // workers)
        if workers * self.threads > cores:
            self.close()
            raise PredictionError(
                f"{workers} workers x {self.threads} threads need {workers * self.threads} "
                f"cores; the {'cluster' if address else 'machine'} has {cores} (give fewer "
                "--workers or --threads)"
            )
        self.job = PredictJob(**{**job.__dict__, "threads": self.threads})
        self.actor_class = ray.remote(_Actor).options(
            num_cpus=self.threads,
            max_restarts=0,
            max_task_retries=0,
            runtime_env={"env_vars": {"OMP_NUM_THREADS": str(self.threads)}},
        )
        self.actors = [self.actor_class.remote(self.job) for _ in range(workers)]
        self.idle = list(self.actors)
        self.pending: dict[Any, tuple[Any, int, float]] = {}
        self.restarts = 0

    def fingerprint(self) -> dict[str, Any]:
        """The workers' model fingerprint; refused when they differ (mixed software)."""
        prints = self._get([a.fingerprint.remote() for a in self.actors])
        ids = {p["id"] for p in prints}
        if len(ids) > 1:
            raise PredictionError(
                f"the workers run the model differently ({len(ids)} fingerprints: onnxruntime "
                "versions or providers differ between machines); install the same software on "
                "every node"
            )
        return prints[0]

    def free(self) -> int:
        return len(self.idle)

    def submit(self, index: int, previous: dict | None) -> None:
        actor = self.idle.pop()
        ref = actor.run.remote(index, previous)
        self.pending[ref] = (actor, index, time.perf_counter())

    def collect(self) -> list[tuple[int, dict | None, float]]:
        ready, _ = self.ray.wait(list(self.pending), num_returns=1)
        out = []
        for ref in ready:
            actor, index, t0 = self.pending.pop(ref)
            try:
                record = self.ray.get(ref)
                self.idle.append(actor)
            except self.ray.exceptions.RayActorError:
                record = None
                self._replace(actor)
            out.append((index, record, time.perf_counter() - t0))
        return out

    def _replace(self, dead) -> None:
        """A new actor in place of one that died (killed, out of memory)."""
        self.restarts += 1
        if self.restarts > 4 * self.workers + 4:
            raise PredictionError(
                f"workers died {self.restarts} times; the run stops (see the Ray logs under "
                "/tmp/ray/session_latest/logs for why: memory, a signal)"
            )
        self.actors.remove(dead)
        actor = self.actor_class.remote(self.job)
        self.actors.append(actor)
        self.idle.append(actor)

    def _get(self, refs):
        try:
            return self.ray.get(refs)
        except self.ray.exceptions.RayActorError as e:
            cause = getattr(e, "cause", None) or e
            raise PredictionError(f"a worker could not start: {str(cause).strip()}") from e

    def close(self) -> None:
        """Stop the actors (a frame in flight is abandoned) and a Ray this run started."""
        for actor in getattr(self, "actors", []):
            self.ray.kill(actor)
        if self.started:
            self.ray.shutdown()


class _Actor:
    """A Ray actor around one FrameWorker."""

    def __init__(self, job: PredictJob):
        self.worker = FrameWorker(job)

    def fingerprint(self) -> dict[str, Any]:
        return self.worker.fingerprint

    def run(self, index: int, previous: dict | None) -> dict[str, Any]:
        return self.worker.run(index, previous)
