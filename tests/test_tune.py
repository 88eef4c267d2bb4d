"""The measured placement: the choice rule, the file `pointocc tune` writes, and the refusals of
a file that was measured for another export or on another machine."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from pointocc.cli import main as cli
from pointocc_runtime.pipeline import Pipeline
from pointocc_runtime.providers import ProviderError
from pointocc_runtime.synthetic import toy_sweep
from pointocc_runtime.tune import (
    EXACT_MAX_REL,
    MAX_TRIES,
    MIN_GAIN,
    choose,
    load_tuned,
    settle,
    tune,
)


def row(ms: float, rel: float) -> dict:
    return {"median_ms": ms, "max_rel": rel}


#: A measurement shaped like OpenVINO's on `occ`: each graph shows one rule.
MEASURED = {
    # faster at fp32 and at bf16
    "projector": {"cpu:fp32": row(100, 0), "openvino:fp32": row(60, 3e-6),
                  "openvino:bf16": row(30, 2e-2)},
    "backbone": {"cpu:fp32": row(400, 0), "openvino:fp32": row(300, 3e-6),
                 "openvino:bf16": row(100, 2e-2)},
    # fp32 2% faster: noise, under MIN_GAIN
    "head": {"cpu:fp32": row(100, 0), "openvino:fp32": row(98, 3e-6),
             "openvino:bf16": row(80, 1e-2)},
    # fp32 faster but further from the CPU provider than the exact bound
    "grid_head": {"cpu:fp32": row(100, 0), "openvino:fp32": row(50, 5e-4),
                  "openvino:bf16": row(40, 1e-2)},
}  # fmt: skip
for graph_row in MEASURED.values():
    for m in graph_row.values():
        m["speedup"] = graph_row["cpu:fp32"]["median_ms"] / m["median_ms"]
CPU = dict.fromkeys(MEASURED, "cpu:fp32")
OV = "openvino:fp32"


def test_choose_takes_the_fastest_frame_of_exact_candidates_that_gain():
    fp32, why = choose(MEASURED, "fp32")
    assert fp32 == {**CPU, "projector": OV, "backbone": OV}
    assert why["head"][OV] == f"1.02x, under {MIN_GAIN:g}x"
    assert why["grid_head"][OV] == f"not exact: max_rel 5.0e-04 > {EXACT_MAX_REL:g}"
    assert why["backbone"][OV] == "1.33x"
    assert all("openvino:bf16" not in w for w in why.values())  # not a candidate of fp32 runs
    assert choose(MEASURED, "bf16")[0] == dict.fromkeys(MEASURED, "openvino:bf16")
    # refused combinations give way to the next fastest frame: 100 + 300 before 60 + 400
    assert choose(MEASURED, "fp32", refused=(fp32,))[0] == {**CPU, "backbone": OV}
    everything = ({**CPU, "projector": OV, "backbone": OV}, {**CPU, "backbone": OV},
                  {**CPU, "projector": OV}, CPU)  # fmt: skip
    assert choose(MEASURED, "fp32", refused=everything)[0] == CPU
    # a gain bound above every speed-up leaves the CPU provider everywhere
    assert choose(MEASURED, "bf16", min_gain=5)[0] == CPU


def test_settle_measures_the_fastest_frames_until_one_keeps_the_memory_bound():
    # OpenVINO's fp32 projector keeps its peak: 650 MB more for the frame
    peaks = {json.dumps(CPU): 2400, json.dumps({**CPU, "projector": OV}): 3050,
             json.dumps({**CPU, "backbone": OV}): 2300}  # fmt: skip
    asked = []

    def frame_mb(spec):
        asked.append(spec)
        return peaks.get(json.dumps(spec), 2400 + 650 * (spec["projector"] == OV))

    spec, mb, refused, _ = settle(MEASURED, "fp32", frame_mb, 2400)
    assert spec == {**CPU, "backbone": OV} and mb == 2300
    assert refused == [{"placement": {**CPU, "projector": OV, "backbone": OV}, "peak_mb": 3050}]
    assert asked == [refused[0]["placement"], spec]
    # without a bound the fastest frame stands; unmeasured memory cannot refuse it
    assert settle(MEASURED, "fp32", frame_mb, 2400, max_extra_mb=None)[0] == refused[0]["placement"]
    assert settle(MEASURED, "fp32", lambda spec: None, None)[0] == refused[0]["placement"]
    # every frame over the bound: the CPU provider everywhere, after MAX_TRIES measurements
    asked.clear()
    spec, mb, refused, _ = settle(MEASURED, "bf16", lambda s: asked.append(s) or 9999, 2400)
    assert spec == CPU and mb == 2400 and len(refused) == len(asked) == MAX_TRIES


@pytest.fixture(scope="module")
def tuned(exported, tmp_path_factory):
    """(model directory, the placement file tune wrote, its document) for nano-seg."""
    model_dir, _ = exported("nano-seg")
    out = tmp_path_factory.mktemp("tuned") / "placement.json"
    doc = tune(model_dir, toy_sweep(6000, seed=1), runs=1, threads=1, out=out, source="toy")
    return model_dir, out, doc


def test_tune_measures_every_graph_and_writes_a_placement_the_pipeline_runs(tuned):
    model_dir, out, doc = tuned
    assert sorted(p.name for p in out.parent.iterdir()) == ["placement.json"]  # no temp file left
    assert json.loads(out.read_text()) == doc
    assert set(doc["graphs"]) == {"projector", "backbone", "head"}
    for graph, measured in doc["graphs"].items():
        ref = measured["cpu:fp32"]
        assert ref["max_rel"] == 0 and ref["speedup"] == 1 and ref["median_ms"] > 0, graph
    # the frames ran through the whole pipeline in a child process: numpy, onnxruntime, the
    # sessions and their buffers
    assert doc["cpu_peak_mb"] > 50
    for precision, frame in doc["frames"].items():
        assert frame["peak_mb"] > 50 and frame["refused"] == [], (precision, frame)
    chosen = doc["placements"]["fp32"]
    assert set(chosen) == set(doc["graphs"])
    for graph, placement in chosen.items():
        assert placement in doc["graphs"][graph] and placement.endswith(":fp32")

    tuned_pipe = Pipeline.from_dir(model_dir, threads=1, provider=str(out))
    assert tuned_pipe.describe()["placement_file"] == str(out)
    for graph, placement in chosen.items():
        p = tuned_pipe.placement[graph]
        assert f"{p.provider}:{p.precision}" == placement
    if set(chosen.values()) == {"cpu:fp32"}:  # the same sessions as the default pipeline's
        points = toy_sweep(3000, seed=2)
        default = Pipeline.from_dir(model_dir, threads=1)
        assert np.array_equal(tuned_pipe.segment(points), default.segment(points))


def _mutated(tmp_path, doc: dict, change) -> str:
    bad = json.loads(json.dumps(doc))
    change(bad)
    path = tmp_path / "placement.json"
    path.write_text(json.dumps(bad))
    return str(path)


@pytest.mark.parametrize(
    "change, precision, expected",
    [
        (lambda d: d.update(manifest_sha256="0" * 64), None, "another export"),
        (lambda d: d["machine"].update(cpu="Other CPU 9000"), None, "measured with cpu 'Other"),
        (lambda d: d["machine"].update(cores=512), None, "measured with cores 512"),
        (lambda d: d["machine"]["versions"].update(onnxruntime="0.1"), None, "versions"),
        (lambda d: d.update(format="something-else"), None, "is not a pointocc-placement file"),
        (lambda d: d.update(format_version=99), None, "format version 99"),
        # a precision the file does not hold (an fp32-only file wherever bf16 runs)
        (lambda d: [d["placements"].pop(k) for k in list(d["placements"]) if k != "fp32"],
         "bf16", "holds placements for fp32, not bf16"),
    ],
)  # fmt: skip
def test_a_placement_measured_elsewhere_is_refused(tuned, tmp_path, change, precision, expected):
    model_dir, _, doc = tuned
    path = _mutated(tmp_path, doc, change)
    with pytest.raises(ProviderError, match="pointocc tune") as err:
        Pipeline.from_dir(model_dir, provider=path, precision=precision)
    assert expected in str(err.value)


def test_a_missing_or_broken_placement_file_says_how_to_measure_one(exported, tmp_path):
    model_dir, _ = exported("nano-seg")
    from pointocc_runtime.model_dir import read_model_dir

    model = read_model_dir(model_dir)
    with pytest.raises(ProviderError, match=f"no {model_dir}/placement.json.*pointocc tune"):
        load_tuned(model, "tuned", None)
    broken = tmp_path / "p.json"
    broken.write_text('{"format": ')
    with pytest.raises(ProviderError, match="not readable JSON.*pointocc tune.*--out"):
        load_tuned(model, str(broken), None)


def test_tune_on_the_command_line(exported, tmp_path, capsys):
    model_dir, _ = exported("nano-seg")
    sweep = tmp_path / "sweep.npy"
    np.save(sweep, toy_sweep(4000, seed=4))
    out = tmp_path / "placement.json"
    args = ["tune", "--model", str(model_dir), "--points", str(sweep), "--runs", "1",
            "--threads", "1", "--no-memory", "--out", str(out)]  # fmt: skip
    assert cli([*args, "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc == json.loads(out.read_text())
    assert doc["cpu_peak_mb"] is None and doc["frames"]["fp32"]["peak_mb"] is None
    assert doc["measured_on"] == {"points": str(sweep), "count": 4000, "runs": 1, "threads": 1}
    grid = tmp_path / "labels.npy"
    rc = cli(["infer", "--model", str(model_dir), "--points", str(sweep), "--out", str(grid),
              "--provider", str(out), "--json"])  # fmt: skip
    assert rc == 0
    assert json.loads(capsys.readouterr().out)["runtime"]["placement_file"] == str(out)

    assert cli([*args[:-2], "--out", str(tmp_path / "x.json"), "--providers", "nosuch"]) == 2
    assert "unknown provider 'nosuch'" in capsys.readouterr().err
    assert not (tmp_path / "x.json").exists()
    assert cli([*args[:-2], "--out", str(tmp_path / "no" / "p.json")]) == 2
    assert f"there is no folder {tmp_path / 'no'}" in capsys.readouterr().err
    assert cli([*args, "--runs", "0"]) == 2
    assert "--runs must be at least 1, got 0" in capsys.readouterr().err


def test_the_model_card_shows_the_directory_s_placement_and_whether_it_holds_here(tuned, tmp_path):
    from pointocc.card import format_card, model_card

    model_dir, out, doc = tuned
    copy = tmp_path / "model"
    shutil.copytree(model_dir, copy)
    assert model_card(copy)["tuned"] is None
    (copy / "placement.json").write_text(out.read_text())
    card = model_card(copy)
    assert card["tuned"]["placements"] == doc["placements"]
    assert "tuned       --provider tuned --precision fp32: projector " in format_card(card)
    moved = json.loads(out.read_text())
    moved["machine"]["cpu"] = "Other CPU 9000"
    (copy / "placement.json").write_text(json.dumps(moved))
    why = model_card(copy)["tuned"]["placements"]["fp32"]
    assert why.startswith("not usable here: ") and "Other CPU 9000" in why
