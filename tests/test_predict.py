"""`pointocc predict` run serially: its outputs, the manifest that makes a rerun go on where the
last stopped, the refusals, and `pointocc eval --predictions` scoring the outputs with the very
numbers of `pointocc eval --model`. The Ray engine is test_predict_ray.py's."""

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from conftest import error_line, run_json

from pointocc.cli import main
from pointocc.data.sources import open_source
from pointocc.predict import PredictionError, PredictJob, run_predict
from pointocc.predict import manifest as manifests
from pointocc.predict.outputs import output_name
from pointocc_runtime import Pipeline


def predict(capsys, model, out, data="synthetic:4", *extra) -> dict:
    return run_json(capsys, ["predict", "--model", model, "--data", data, "--out", out, "--json",
                             *extra])  # fmt: skip


def records(folder: Path) -> list[dict]:
    lines = (folder / manifests.FILE).read_text().splitlines()
    return [json.loads(line) for line in lines[1:]]


def test_outputs_are_the_pipeline_labels_and_a_rerun_redoes_nothing(seg_dir, tmp_path, capsys):
    out = tmp_path / "run"
    summary = predict(capsys, seg_dir, out)
    assert (summary["frames"], summary["predicted"], summary["skipped"]) == (4, 4, 0)
    assert summary["failed"] == [] and summary["workers"] == 0

    pipeline = Pipeline.from_dir(seg_dir)
    frames = open_source("synthetic:4", pipeline.config, "val")
    held = manifests.read(out)
    assert held.task == "seg" and held.header["data"] == "synthetic:4"
    assert held.header["model"]["id"] == summary["model"]
    assert sorted(held.done()) == [0, 1, 2, 3]
    for i, frame in enumerate(frames):
        path = out / output_name(frame.name, "seg")
        assert held.records[i]["output"]["file"] == path.name
        labels = np.fromfile(path, np.uint8)
        np.testing.assert_array_equal(labels, pipeline.segment(frame.points))

    before = (out / manifests.FILE).read_bytes()
    again = predict(capsys, seg_dir, out)
    assert (again["predicted"], again["skipped"]) == (0, 4)
    assert (out / manifests.FILE).read_bytes() == before  # nothing appended


def test_a_missing_or_changed_output_is_redone_and_only_it(seg_dir, tmp_path, capsys):
    out = tmp_path / "run"
    predict(capsys, seg_dir, out)
    files = sorted(out.glob("*_lidarseg.bin"))
    whole = {f.name: f.read_bytes() for f in files}
    files[0].unlink()
    files[1].write_bytes(b"\x00" * len(whole[files[1].name]))

    again = predict(capsys, seg_dir, out)
    assert (again["predicted"], again["skipped"]) == (2, 2)
    assert {f.name: f.read_bytes() for f in sorted(out.glob("*_lidarseg.bin"))} == whole
    assert len(records(out)) == 4 + 2  # the redone frames' records appended; the latest wins


def test_a_changed_input_is_redone(seg_dir, tmp_path):
    """A frame whose points differ from the ones its output was made from is predicted again."""
    out = tmp_path / "run"

    def shifted(config):
        frames = list(open_source("synthetic:3", config, "val"))
        points = frames[1].points.copy()
        points[:, :2] *= 0.5
        frames[1] = replace(frames[1], points=points)
        return frames

    job = PredictJob(model=str(seg_dir), data="synthetic:3", out=str(out))
    assert run_predict(job)["predicted"] == 3
    summary = run_predict(replace(job, source=shifted))
    assert (summary["predicted"], summary["skipped"]) == (1, 2)
    held = manifests.read(out)
    assert [r["index"] for r in records(out)][3:] == [1]
    pipeline = Pipeline.from_dir(seg_dir)
    frame = shifted(pipeline.config)[1]
    labels = np.fromfile(out / held.records[1]["output"]["file"], np.uint8)
    np.testing.assert_array_equal(labels, pipeline.segment(frame.points))


def test_a_torn_last_manifest_line_is_dropped_and_the_run_goes_on(seg_dir, tmp_path, capsys):
    out = tmp_path / "run"
    predict(capsys, seg_dir, out, "synthetic:3")
    path = out / manifests.FILE
    lines = path.read_bytes().splitlines(keepends=True)
    (out / json.loads(lines[-1])["output"]["file"]).unlink()  # its output, then half its record
    path.write_bytes(b"".join(lines[:-1]) + lines[-1][:25])

    assert sorted(manifests.read(out).done()) == [0, 1]  # the torn line is not a record
    again = predict(capsys, seg_dir, out, "synthetic:3")
    assert (again["predicted"], again["skipped"]) == (1, 2)
    text = path.read_text()
    assert text.endswith("\n") and all(json.loads(line) for line in text.splitlines())
    assert sorted(manifests.read(out).done()) == [0, 1, 2]


def test_a_folder_of_another_model_is_refused(seg_dir, occ_dir, tmp_path, capsys):
    out = tmp_path / "run"
    predict(capsys, seg_dir, out, "synthetic:2")
    before = sorted(p.name for p in out.iterdir())
    rc = main(["predict", "--model", str(occ_dir), "--data", "synthetic:2", "--out", str(out)])
    line = error_line(capsys.readouterr().err, "predict")
    assert rc == 2 and "holds predictions of another model or placement" in line
    assert "manifest_sha256" in line and "give a new --out folder" in line
    assert sorted(p.name for p in out.iterdir()) == before


def test_a_damaged_manifest_is_refused(seg_dir, tmp_path, capsys):
    out = tmp_path / "run"
    predict(capsys, seg_dir, out, "synthetic:2")
    path = out / manifests.FILE
    lines = path.read_text().splitlines()
    path.write_text("\n".join([lines[0], "{not json", *lines[1:]]) + "\n")
    rc = main(["predict", "--model", str(seg_dir), "--data", "synthetic:2", "--out", str(out)])
    line = error_line(capsys.readouterr().err, "predict")
    assert rc == 2 and "line 2 is not JSON" in line and "use a new --out folder" in line


def test_one_run_per_folder(seg_dir, tmp_path):
    import fcntl

    out = tmp_path / "run"
    out.mkdir()
    with open(out / ".predict.lock", "a") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        job = PredictJob(model=str(seg_dir), data="synthetic:1", out=str(out))
        with pytest.raises(PredictionError, match="another `pointocc predict` is writing"):
            run_predict(job)
    assert not (out / manifests.FILE).exists()


def test_a_frame_that_fails_is_reported_and_the_rest_are_done(seg_dir, tmp_path):
    def with_bad_frame(config):
        frames = list(open_source("synthetic:3", config, "val"))
        frames[1] = replace(frames[1], points=frames[1].points[:, :3])  # 3 columns, not 5
        return frames

    out = tmp_path / "run"
    job = PredictJob(model=str(seg_dir), data="synthetic:3", out=str(out), source=with_bad_frame)
    summary = run_predict(job)
    assert summary["predicted"] == 2 and [f["index"] for f in summary["failed"]] == [1]
    assert summary["failed"][0]["error"].startswith("PointsError: points must have shape [N, 4]")
    assert sorted(manifests.read(out).failed()) == [1]
    assert len(list(out.glob("*_lidarseg.bin"))) == 2
    again = run_predict(replace(job, source=None))  # the input fixed: only the failed one is done
    assert (again["predicted"], again["skipped"], again["failed"]) == (1, 2, [])


def test_a_failed_frame_exits_1(seg_dir, tmp_path, capsys, monkeypatch):
    from pointocc.predict import work

    real, calls = work.FrameWorker._predict, []

    def failing(self, frame):
        calls.append(frame.name)
        if len(calls) == 2:
            raise RuntimeError("the disk is full")
        return real(self, frame)

    monkeypatch.setattr(work.FrameWorker, "_predict", failing)
    rc = main(["predict", "--model", str(seg_dir), "--data", "synthetic:2", "--out",
               str(tmp_path / "run")])  # fmt: skip
    out, err = capsys.readouterr()
    assert rc == 1 and "1 frames failed" in err and "RuntimeError: the disk is full" in out


INTERRUPTED_FRAMES = 12


def test_an_interrupted_run_leaves_whole_outputs_and_goes_on(seg_dir, tmp_path, capsys):
    """SIGINT (Ctrl-C) in the middle of a run: it stops with exit 130, every file in the folder
    is whole and listed, and the rerun's outputs equal an uninterrupted run's, byte for byte."""
    data = f"synthetic:{INTERRUPTED_FRAMES}"
    out = tmp_path / "stopped"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    command = str(Path(sys.executable).parent / "pointocc")
    argv = [command, "predict", "--model", str(seg_dir), "--data", data, "--out", str(out),
            "--threads", "1"]  # fmt: skip
    proc = subprocess.Popen(argv, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 120
    while len(list(out.glob("*_lidarseg.bin"))) < 2 and time.monotonic() < deadline:
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.02)
    proc.send_signal(signal.SIGINT)
    said, err = (text.decode() for text in proc.communicate(timeout=60))
    assert proc.returncode == 130, err
    assert "stopped:" in said and "run the same command again to go on" in said
    assert err.strip() == "pointocc predict: interrupted"  # no traceback

    done = manifests.read(out).done()
    assert 2 <= len(done) < INTERRUPTED_FRAMES, len(done)
    written = {p.name for p in out.iterdir()} - {manifests.FILE, ".predict.lock"}
    assert written == {r["output"]["file"] for r in done.values()}  # no partial or unlisted file
    again = predict(capsys, seg_dir, out, data)
    assert again["skipped"] == len(done) and again["predicted"] == INTERRUPTED_FRAMES - len(done)

    whole = tmp_path / "whole"
    predict(capsys, seg_dir, whole, data)
    outputs = sorted(p.name for p in whole.glob("*_lidarseg.bin"))
    assert outputs == sorted(p.name for p in out.glob("*_lidarseg.bin"))
    for name in outputs:
        assert (out / name).read_bytes() == (whole / name).read_bytes(), name


def eval_json(capsys, *argv) -> dict:
    doc = run_json(capsys, ["eval", *argv, "--json"])
    for key in ("runtime", "predictions"):  # what ran, not what it scored
        doc.pop(key, None)
    return doc


@pytest.mark.parametrize("task", ["seg", "occ"])
def test_eval_of_predictions_equals_eval_of_the_model(task, seg_dir, occ_dir, tmp_path, capsys):
    model = seg_dir if task == "seg" else occ_dir
    out = tmp_path / "run"
    predict(capsys, model, out, "synthetic:3")
    from_files = eval_json(capsys, "--predictions", out, "--data", "synthetic:3")
    from_model = eval_json(capsys, "--model", model, "--data", "synthetic:3")
    assert from_files == from_model  # every metric, bit for bit
    assert isinstance(from_files["miou"], float) and from_files["split"] == "val"


def test_eval_of_predictions_names_a_stale_frame(seg_dir, tmp_path, capsys):
    out = tmp_path / "run"
    predict(capsys, seg_dir, out, "synthetic:2")
    rc = main(["eval", "--predictions", str(out), "--data", "synthetic:3"])
    line = error_line(capsys.readouterr().err, "eval")
    assert rc == 2 and "synthetic-" in line and "it has no prediction" in line
    assert f"--out {out} again" in line


def test_compare_of_two_runs(seg_dir, tmp_path, capsys):
    first, second = tmp_path / "a", tmp_path / "b"
    predict(capsys, seg_dir, first, "synthetic:3")
    predict(capsys, seg_dir, second, "synthetic:2")
    doc = run_json(capsys, ["eval", "--predictions", first, "--compare", second, "--json"])
    c = doc["comparison"]
    assert (c["frames"], c["only_first"], c["only_second"]) == (2, 1, 0)
    assert c["agreement"] == 1.0 and c["changed"] == 0
    assert all(v in (None, 1.0) for v in c["iou"].values()) and c["miou"] == 1.0

    # the second run's labels edited as another deployment might change them
    held = manifests.read(second)
    record = held.records[0]
    path = second / record["output"]["file"]
    labels = np.fromfile(path, np.uint8)
    changed = labels.copy()
    changed[:100] = np.where(changed[:100] == 1, 2, 1)
    from pointocc.predict.outputs import write_prediction

    held.append({**record, "output": write_prediction(second, record["name"], "seg", changed)})
    c = run_json(capsys, ["eval", "--predictions", first, "--compare", second, "--json"])
    c = c["comparison"]
    assert c["changed"] == 100
    assert c["agreement"] == pytest.approx(1 - 100 / c["elements"], abs=0)
    assert c["worst"][0]["name"] == record["name"] and c["miou"] < 1.0


@pytest.mark.parametrize(
    "argv, command, message",
    [
        (["predict", "--model", "{seg}", "--data", "synthetic:2", "--out", "{tmp}/o", "--address",
          "127.0.0.1:6379"], "predict", "--address names the Ray cluster"),
        (["predict", "--model", "{tmp}/none", "--data", "synthetic:2", "--out", "{tmp}/o"],
         "predict", "none"),
        (["predict", "--model", "{seg}", "--data", "nosuch:1", "--out", "{tmp}/o"], "predict",
         "nosuch"),
        (["eval", "--predictions", "{tmp}", "--data", "synthetic:2"], "eval",
         "holds no manifest.jsonl"),
        (["eval", "--model", "{seg}", "--compare", "{tmp}"], "eval", "give the first as "
         "--predictions DIR"),
        (["eval", "--predictions", "{tmp}", "--model", "{seg}"], "eval", "not allowed with"),
    ],
)  # fmt: skip
def test_bad_requests_get_one_line(argv, command, message, seg_dir, tmp_path, capsys):
    argv = [a.format(seg=seg_dir, tmp=tmp_path) for a in argv]
    try:
        rc = main(argv)
    except SystemExit as exc:  # argparse
        rc = exc.code
    line = error_line(capsys.readouterr().err, command)
    assert rc == 2 and message in line, line
    assert not (tmp_path / "o" / manifests.FILE).exists()
