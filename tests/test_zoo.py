"""The model zoo: the shipped weights are the recorded ones, score what their records say, are
rebuilt bit for bit by their command, and every command that names one refuses damaged files.

The held-out scores are compared under 5e-4 of mIoU (0.05 points): on the CPU the zoo was built
on they repeat exactly; another CPU's float rounding may move a handful of points' labels, which
at 8 scenes of about 30k points each shifts a class IoU by well under that.
"""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from conftest import run_cli

from pointocc.zoo import ZooError, exported_dir, zoo_dir, zoo_model, zoo_names
from pointocc.zoo_build import add, held_out_scores, pack, rebuild, verify
from pointocc_runtime.config import get_config

ZOO = Path(__file__).resolve().parents[1] / "zoo"
MODELS = ["nano-occ", "nano-seg"]


def test_the_zoo_holds_the_nano_models_within_its_size_budget():
    assert zoo_dir() == ZOO
    assert zoo_names() == MODELS
    total = sum(p.stat().st_size for p in ZOO.iterdir() if p.is_file())
    assert total <= 20 * 1024 * 1024, f"zoo/ holds {total:,} bytes, the budget is 20 MiB"


@pytest.mark.parametrize("name", MODELS)
def test_a_record_matches_its_weights_and_loads_strictly(name):
    import torch

    model = zoo_model(name)
    record = model.record
    assert record["config"] == name and model.config == get_config(name)
    assert model.weights.stat().st_size == record["bytes"]  # .weights checks the sha256
    payload = torch.load(model.weights, map_location="cpu", weights_only=True)
    assert set(payload) == {"state_dict", "config"}  # weights only: no optimiser state
    loaded = model.load()  # strict
    assert loaded.config == model.config
    assert sum(p.numel() for p in loaded.parameters()) == record["parameters"]  # not the buffers
    assert record["train_data"].startswith("synthetic:")  # generated scenes only
    assert f"--seed {record['seed']}" in record["command"]
    assert [e["data"] for e in record["held_out"]] == ["synthetic:8", "synthetic:32"]


@pytest.mark.parametrize("name", MODELS)
def test_the_recorded_held_out_scores_are_what_the_weights_score(name):
    model = zoo_model(name)
    entry = model.record["held_out"][0]  # the 8 validation scenes (32: `zoo_build verify --scores`)
    again = held_out_scores(model.weights, entry["data"])
    assert again["frames"] == entry["frames"] == 8
    assert again["miou"] == pytest.approx(entry["miou"], abs=5e-4)
    assert again["iou"].keys() == entry["iou"].keys()
    for name, iou in entry["iou"].items():
        assert again["iou"][name] == pytest.approx(iou, abs=5e-3), name
    # trained, not noise: a fresh model's labels score a few per cent
    assert entry["miou"] > 0.15


def test_pack_gives_one_sha256_whatever_the_file_is_called(tmp_path):
    model = zoo_model("nano-seg")
    first = pack(model.weights, tmp_path / "a.pt")
    (tmp_path / "deeper").mkdir()
    second = pack(model.weights, tmp_path / "deeper" / "other-name.pt")
    assert first == second == model.sha256


def test_a_tiny_record_is_added_and_rebuilt_bit_for_bit(tmp_path):
    """The zoo's recipe end to end on a 3-iteration run: add packs, scores and records it;
    rebuild trains it again from the record alone and gets the same sha256."""
    import torch

    argv = ["--config", "nano-seg", "--data", "synthetic:2", "--iters", "3", "--seed", "5"]
    folder = tmp_path / "zoo"
    folder.mkdir()
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        rc, _, err = run_cli(["train", *argv, "--val", "synthetic:1", "--out", tmp_path / "run"])
        assert rc == 0, err
        with pytest.raises(ZooError, match="--seed 5, not the given --config nano-seg --seed 6"):
            add("tiny", tmp_path / "run", argv[:-1] + ["6"], 1, folder=folder, log=lambda s: 0)
        record = add(
            "tiny", tmp_path / "run", argv, 1, folder=folder, held_out_data=("synthetic:1",),
            log=lambda s: 0,
        )  # fmt: skip
        assert json.loads((folder / "tiny.json").read_text()) == record
        tiny = zoo_model("tiny", folder)
        assert verify(tiny, scores=True, log=lambda s: 0)
        assert rebuild(tiny, tmp_path / "again", log=lambda s: 0)
    finally:
        torch.set_num_threads(threads)


def damaged_zoo(tmp_path, monkeypatch, how: str) -> Path:
    """A copy of the zoo with nano-seg's weights or record damaged `how`, named by POINTOCC_ZOO."""
    folder = tmp_path / "zoo"
    shutil.copytree(ZOO, folder)
    weights, record = folder / "nano-seg.pt", folder / "nano-seg.json"
    if how == "flipped":
        data = bytearray(weights.read_bytes())
        data[len(data) // 2] ^= 1
        weights.write_bytes(bytes(data))
    elif how == "lfs":
        weights.write_text("version https://git-lfs.github.com/spec/v1\noid sha256:00\nsize 1\n")
    elif how == "missing":
        weights.unlink()
    elif how == "record":
        record.write_text(record.read_text()[:40])
    monkeypatch.setenv("POINTOCC_ZOO", str(folder))
    return folder


@pytest.mark.parametrize(
    "how, message",
    [
        ("flipped", "the file is changed or damaged; restore it"),
        ("lfs", "the file is a Git LFS pointer, not the weights"),
        ("missing", "which is missing; restore it (git checkout zoo/)"),
        ("record", "nano-seg.json is not valid JSON"),
    ],
)
@pytest.mark.parametrize("command", ["export", "infer", "demo"])
def test_damaged_zoo_files_are_refused_in_one_line(tmp_path, monkeypatch, how, message, command):
    damaged_zoo(tmp_path, monkeypatch, how)
    argv = {
        "export": ["export", "--zoo", "nano-seg", "--out", tmp_path / "m"],
        "infer": ["infer", "--zoo", "nano-seg", "--out", tmp_path / "l.npy"],
        "demo": ["demo", "--config", "nano-seg", "--no-render"],
    }[command]
    rc, _, err = run_cli(argv)
    assert rc == 2
    assert message in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "m").exists() and not (tmp_path / "l.npy").exists()


def test_an_unknown_zoo_model_is_refused_naming_the_zoo_s(tmp_path):
    rc, _, err = run_cli(["export", "--zoo", "nano", "--out", tmp_path / "m"])
    assert rc == 2
    assert "no zoo model 'nano'; the zoo" in err and "holds nano-occ, nano-seg" in err


def test_zoo_and_conflicting_weights_are_refused(tmp_path):
    rc, _, err = run_cli(["export", "--zoo", "nano-seg", "--checkpoint", "x.pt", "--out", "m"])
    assert rc == 2 and "--zoo NAME names the weights; leave out --checkpoint" in err
    with pytest.raises(SystemExit):  # argparse: one of --config / --zoo, not both
        run_cli(["export", "--zoo", "nano-seg", "--config", "nano-seg", "--out", "m"])
    with pytest.raises(SystemExit):
        run_cli(["demo", "--fresh", "--checkpoint", "x.pt"])


def demo_weights(*argv):
    """What `pointocc demo ARGV` would load: (checkpoint or None, its description)."""
    from pointocc.cli import build_parser
    from pointocc.cli.info import _demo_weights

    args = build_parser().parse_args(["demo", *argv])
    return _demo_weights(args, get_config(args.config))


def test_fresh_weights_on_request_or_where_there_is_no_zoo(tmp_path, monkeypatch, capsys):
    fresh = (None, {"source": "fresh", "name": "fresh random weights"})
    assert demo_weights("--config", "nano-seg", "--fresh") == fresh
    assert demo_weights("--config", "nano-seg", "--checkpoint", "x.pt")[0] == "x.pt"
    assert demo_weights("--config", "seg") == fresh  # the zoo has no paper-size model
    monkeypatch.setenv("POINTOCC_ZOO", str(tmp_path / "absent"))
    assert demo_weights("--config", "nano-seg") == fresh
    assert "no trained weights: no model zoo at POINTOCC_ZOO=" in capsys.readouterr().err


def test_the_demo_runs_the_zoo_model_and_reports_its_held_out_score(tmp_path):
    model = zoo_model("nano-seg")
    rc, out, err = run_cli(
        ["demo", "--config", "nano-seg", "--points", "3000", "--repeats", "1", "--runs", "1",
         "--no-render", "--json"]
    )  # fmt: skip
    assert rc == 0, err
    doc = json.loads(out)
    weights = doc["weights"]
    assert weights["source"] == "zoo" and weights["sha256"] == model.sha256
    assert weights["held_out"]["miou"] == model.held_out["miou"]
    assert weights["held_out"]["frames"] == 32
    assert f"held-out mIoU {100 * model.held_out['miou']:.1f}%" in err
    assert doc["parity"]["passed"] is True  # the trained weights through the graphs


def test_infer_zoo_exports_once_into_the_cache_and_then_reuses_it(tmp_path, monkeypatch):
    from pointocc_runtime.model_dir import read_model_dir
    from pointocc_runtime.pipeline import Pipeline
    from pointocc_runtime.synthetic import toy_sweep

    monkeypatch.setenv("POINTOCC_CACHE", str(tmp_path / "cache"))
    model = zoo_model("nano-seg")
    points = tmp_path / "sweep.npy"
    np.save(points, toy_sweep(3000, seed=2))
    argv = ["infer", "--zoo", "nano-seg", "--points", points, "--out"]
    rc, _, err = run_cli([*argv, tmp_path / "first.npy"])
    assert rc == 0, err
    assert "exporting the zoo's nano-seg once into" in err
    target = exported_dir(model)
    assert read_model_dir(target).manifest["weights"]["sha256"] == model.sha256
    stamp = (target / "manifest.json").stat().st_mtime_ns
    rc, _, err = run_cli([*argv, tmp_path / "second.npy"])
    assert rc == 0 and "exporting" not in err
    assert (target / "manifest.json").stat().st_mtime_ns == stamp
    first, second = np.load(tmp_path / "first.npy"), np.load(tmp_path / "second.npy")
    assert np.array_equal(first, second)
    expected = Pipeline.from_dir(target).segment(np.load(points))
    assert np.array_equal(first, expected)


def test_info_zoo_lists_each_model_with_its_record(capsys):
    rc, out, _ = run_cli(["info", "--zoo"])
    assert rc == 0
    for name in MODELS:
        model = zoo_model(name)
        line = next(row for row in out.splitlines() if row.startswith(name + " "))
        assert model.sha256[:16] in line and model.record["train_data"] in line
        assert f"{100 * model.held_out['miou']:.1f}% (32)" in line
    rc, out, _ = run_cli(["info", "--zoo", "--json"])
    doc = json.loads(out)
    assert [m["name"] for m in doc["models"]] == MODELS
    assert doc["models"][0] == json.loads((ZOO / "nano-occ.json").read_text())
