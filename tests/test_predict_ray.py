"""`pointocc predict --workers N` on a real local Ray: the same bytes as a serial run, a worker
that dies mid-run (its frame tried again, then reported failed), and the core budget.

One local Ray per module (as a user's own `ray.init()` would be; `run_predict` then leaves it
running), of this machine's cores; `runtime_without_torch.py` runs the command's own start-up
and shutdown of Ray in CI."""

import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import pytest
from conftest import DATA

from pointocc.data.sources import open_source
from pointocc.predict import ATTEMPTS, PredictionError, PredictJob, run_predict
from pointocc.predict import manifest as manifests
from pointocc.predict.engine import local_cores

ray = pytest.importorskip("ray", reason="the cluster extra (Ray) is not installed")


@pytest.fixture(scope="module", autouse=True)
def local_ray():
    import ray.cloudpickle

    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])  # DyingSource, to the actors
    ray.init(address="local", num_cpus=local_cores(), include_dashboard=False,
             log_to_driver=False, logging_level="warning")  # fmt: skip
    yield
    ray.shutdown()


def outputs(folder: Path) -> dict[str, bytes]:
    return {
        p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.suffix in (".bin", ".npz")
    }


@pytest.mark.parametrize("task", ["seg", "occ"])
def test_two_workers_write_the_serial_bytes(task, seg_dir, occ_dir, tmp_path):
    model = str(seg_dir if task == "seg" else occ_dir)
    serial = PredictJob(model=model, data="synthetic:4", out=str(tmp_path / "serial"), threads=1)
    run_predict(serial)
    summary = run_predict(replace(serial, out=str(tmp_path / "ray")), workers=2)
    assert (summary["predicted"], summary["failed"], summary["threads"]) == (4, [], 1)
    assert len(outputs(tmp_path / "ray")) == 4
    assert outputs(tmp_path / "ray") == outputs(tmp_path / "serial")
    workers = {r["worker"] for r in manifests.read(tmp_path / "ray").done().values()}
    assert len(workers) == 2  # both actors took frames
    assert ray.is_initialized()  # a Ray the caller started is left running


def test_real_frames_on_one_and_two_workers(seg_dir, tmp_path):
    if not (DATA / "nuscenes_seq").is_dir():
        pytest.skip("../shared/data/nuscenes_seq is absent")
    job = PredictJob(model=str(seg_dir), data=f"folder:{DATA / 'nuscenes_seq'}",
                     out=str(tmp_path / "serial"), threads=1)  # fmt: skip
    run_predict(job)
    expected = outputs(tmp_path / "serial")
    assert len(expected) == len(open_source(job.data, manifests.read(job.out).config, "val"))
    for workers in (1, 2):
        out = tmp_path / f"ray{workers}"
        assert run_predict(replace(job, out=str(out)), workers=workers)["failed"] == []
        assert outputs(out) == expected, workers


class _Dying(Sequence):
    def __init__(self, frames, index: int, marker: Path | None):
        self.frames, self.index, self.marker = frames, index, marker

    def __len__(self):
        return len(self.frames)

    def __getitem__(self, i):
        if i == self.index and (self.marker is None or not self.marker.exists()):
            if self.marker is not None:
                self.marker.touch()
            os._exit(1)  # the worker process dies, as one killed by the kernel would
        return self.frames[i]


@dataclass(frozen=True)
class DyingSource:
    """Generated scenes whose frame `index` kills the worker reading it: once (while `marker`
    does not exist), or every time (`marker` None)."""

    index: int
    marker: str | None

    def __call__(self, config):
        frames = open_source("synthetic:4", config, "val")
        return _Dying(frames, self.index, Path(self.marker) if self.marker else None)


def test_a_frame_whose_worker_died_is_tried_again(seg_dir, tmp_path):
    logged = []
    job = PredictJob(model=str(seg_dir), data="synthetic:4", out=str(tmp_path / "ray"),
                     threads=1, source=DyingSource(2, str(tmp_path / "died-once")))  # fmt: skip
    summary = run_predict(job, workers=2, log=logged.append)
    assert (tmp_path / "died-once").exists()  # a worker did die
    assert (summary["predicted"], summary["failed"]) == (4, [])
    assert any("frame 2: its worker died; trying it again" in line for line in logged)
    serial = replace(job, out=str(tmp_path / "serial"), source=None)
    run_predict(serial)
    assert outputs(tmp_path / "ray") == outputs(tmp_path / "serial")


def test_a_frame_that_kills_every_worker_is_reported_failed(seg_dir, tmp_path):
    out = tmp_path / "ray"
    job = PredictJob(model=str(seg_dir), data="synthetic:4", out=str(out), threads=1,
                     source=DyingSource(1, None))  # fmt: skip
    summary = run_predict(job, workers=2)
    assert summary["predicted"] == 3 and [f["index"] for f in summary["failed"]] == [1]
    assert f"its worker died on each of {ATTEMPTS} tries" in summary["failed"][0]["error"]
    held = manifests.read(out)
    assert sorted(held.done()) == [0, 2, 3] and held.failed()[1]["attempts"] == ATTEMPTS


def test_workers_beyond_the_cores_are_refused(seg_dir, tmp_path):
    cores = local_cores()
    job = PredictJob(model=str(seg_dir), data="synthetic:2", out=str(tmp_path / "o"), threads=1)
    with pytest.raises(PredictionError, match=f"{cores + 1} workers x 1 threads need"):
        run_predict(job, workers=cores + 1)
    assert not (tmp_path / "o" / manifests.FILE).exists()
    assert ray.is_initialized()
