"""The measured placement: the choice rule, the file `pointocc tune` writes, and the refusals of
a file that was measured for another export or on another machine."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from pointocc.cli import main as cli
from pointocc_runtime.contract import SPLIT_GRAPHS
from pointocc_runtime.model_dir import read_model_dir
from pointocc_runtime.pipeline import Pipeline
from pointocc_runtime.placement import load_tuned
from pointocc_runtime.preprocess import PointsError
from pointocc_runtime.providers import Placement, ProviderError
from pointocc_runtime.synthetic import toy_sweep
from pointocc_runtime.tune import (
    EXACT_MAX_REL,
    MAX_TRIES,
    MIN_GAIN,
    _load_calls,
    _save_calls,
    choose,
    format_tune,
    round_speedup,
    settle,
    time_graph,
    tune,
)


def row(ms: float, rel: float, threads_rel: float | None = None) -> dict:
    return {"median_ms": ms, "max_rel": rel, "threads_rel": threads_rel}


def with_speedups(measured: dict) -> dict:
    for graph_row in measured.values():
        for m in graph_row.values():
            m["speedup"] = graph_row["cpu:fp32"]["median_ms"] / m["median_ms"]
    return measured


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
with_speedups(MEASURED)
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


def test_choose_refuses_a_candidate_that_is_not_the_same_at_one_thread():
    # OpenVINO's fp32 projector on an AVX2 CPU: 6e-7 between 1 and 2 threads, enough to move labels
    measured = with_speedups({
        "projector": {"cpu:fp32": row(100, 0, 0.0), "openvino:fp32": row(60, 3e-6, 6e-7),
                      "openvino:bf16": row(30, 2e-2, 1e-3)},
        "backbone": {"cpu:fp32": row(400, 0, 0.0), "openvino:fp32": row(300, 3e-6, 0.0),
                     "openvino:bf16": row(100, 2e-2, 0.0)},
    })  # fmt: skip
    fp32, why = choose(measured, "fp32")
    assert fp32 == {"projector": "cpu:fp32", "backbone": OV}
    assert why["projector"][OV] == "differs at 1 thread: max_rel 6.0e-07"
    # held at every precision: parity asks the same labels at 1 and 2 threads of bf16 too
    bf16, why = choose(measured, "bf16")
    assert bf16 == {"projector": "cpu:fp32", "backbone": "openvino:bf16"}
    assert why["projector"]["openvino:bf16"] == "differs at 1 thread: max_rel 1.0e-03"
    # tuned at one thread there is nothing to compare (None), and nothing is refused for it
    for m in measured["projector"].values():
        m["threads_rel"] = None
    assert choose(measured, "fp32")[0] == {"projector": OV, "backbone": OV}


def test_the_speed_up_is_taken_within_each_round():
    # the machine is three times slower from the second round on, but for the candidate's last
    # run: within its rounds the candidate is 1.11x faster twice; the medians' ratio, 300 / 100,
    # would credit it with 3x
    assert round_speedup([100, 300, 300], [90, 270, 100]) == pytest.approx(100 / 90)
    assert round_speedup([50, 60, 70], [100, 40, 70]) == 1.0  # the middle ratio of 0.5, 1.5, 1
    with pytest.raises(ValueError):
        round_speedup([1.0, 2.0], [1.0])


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


def test_time_graph_alternates_its_candidates_with_one_session_open_at_a_time(
    exported, monkeypatch, tmp_path
):
    """The order in which `time_graph` opens and closes sessions, and what it computes from
    their outputs; the sessions are stand-ins that scale their input by a factor per
    candidate, so every provider can be named on a machine that runs only the CPU one."""
    import pointocc_runtime.tune as tune_module

    model = read_model_dir(exported("nano-seg")[0])
    scale = {"cpu:fp32": 1.0, "openvino:fp32": 1 + 3e-6, "openvino:bf16": 1 + 1e-2}
    events, live = [], []

    class Stand:
        def __init__(self, path, contract, threads, placement, arena):
            self.name = f"{placement.provider}:{placement.precision}"
            self.threads = threads
            live.append(self.name)
            events.append(("open", self.name, len(live), threads))

        def run(self, feed):
            # OpenVINO's fp32 stand-in rounds differently at two threads
            wobble = 1 + 1e-7 * (self.threads == 2 and self.name == "openvino:fp32")
            return [feed["x"] * scale[self.name] * wobble]

        def __del__(self):
            live.remove(self.name)

    monkeypatch.setattr(tune_module, "GraphSession", Stand)
    placements = [Placement(*k.split(":")) for k in scale]
    calls = [{"x": np.array([1.0, -4.0, 2.0])}, {"x": np.array([3.0])}]
    row = time_graph(model, "backbone", calls, placements, runs=3, threads=1, repeat=2)
    assert events == [("open", k, 1, 1) for _ in range(3) for k in scale]  # one at a time, in turn
    assert live == []  # every session closed
    assert row["cpu:fp32"]["max_rel"] == 0 and row["cpu:fp32"]["speedup"] == 1
    assert row["openvino:fp32"]["max_rel"] == pytest.approx(3e-6, rel=1e-6)
    assert row["openvino:bf16"]["max_rel"] == pytest.approx(1e-2, rel=1e-6)
    assert all(m["median_ms"] > 0 and m["form"] is None for m in row.values())
    assert all(m["threads_rel"] is None for m in row.values())  # tuned at 1 thread: no check

    # tuned at 2 threads: the first round opens each candidate again at 1 thread, after closing
    # it, and compares the first call's outputs
    events.clear()
    row = time_graph(model, "backbone", calls, placements, runs=2, threads=2)
    first = [e for k in scale for e in (("open", k, 1, 2), ("open", k, 1, 1))]
    assert events == first + [("open", k, 1, 2) for k in scale] and live == []
    assert row["openvino:fp32"]["threads_rel"] == pytest.approx(1e-7, rel=1e-3)
    assert row["cpu:fp32"]["threads_rel"] == row["openvino:bf16"]["threads_rel"] == 0

    # the calls reach the child that times them as they were: dtypes, shapes, order
    saved = [
        {"a": np.arange(6, dtype=np.int64).reshape(2, 3), "b": np.float32([0.5])},
        {"a": np.zeros((0, 3), np.int64), "b": np.float32([-1.0, 2.0])},
    ]
    _save_calls(tmp_path / "calls.npz", saved)
    back = _load_calls(tmp_path / "calls.npz")
    assert [sorted(c) for c in back] == [["a", "b"], ["a", "b"]]
    for got, want in zip(back, saved):
        for k in want:
            assert got[k].dtype == want[k].dtype and np.array_equal(got[k], want[k])


def test_time_graph_weighs_each_call_by_what_it_stands_for(exported, monkeypatch):
    """A frame's time is each call's time times how many calls it stands for (the point head's
    one timed call for all its chunks, a call per sweep): stand-in sessions advance a stand-in
    clock by a known time per call, so the medians are exact."""
    import pointocc_runtime.tune as tune_module

    model = read_model_dir(exported("nano-seg")[0])
    clock = {"now": 0.0}
    cost = {"cpu:fp32": 1.0, "openvino:fp32": 0.5}  # seconds per unit of a call's "x"

    class Stand:
        def __init__(self, path, contract, threads, placement, arena):
            self.name = f"{placement.provider}:{placement.precision}"

        def run(self, feed):
            clock["now"] += cost[self.name] * float(feed["x"][0])
            return [feed["x"]]

    class Clock:
        @staticmethod
        def perf_counter():
            return clock["now"]

    monkeypatch.setattr(tune_module, "GraphSession", Stand)
    monkeypatch.setattr(tune_module, "time", Clock)
    placements = [Placement(*k.split(":")) for k in cost]
    calls = [{"x": np.array([1.0])}, {"x": np.array([10.0])}]  # 1 s and 10 s on cpu
    row = time_graph(model, "head", calls, placements, runs=2, threads=1, repeat=[3, 1])
    assert row["cpu:fp32"]["median_ms"] == pytest.approx(13e3)  # 3 x 1 s + 1 x 10 s
    assert row["openvino:fp32"]["median_ms"] == pytest.approx(6.5e3)
    assert row["openvino:fp32"]["speedup"] == pytest.approx(2.0)
    row = time_graph(model, "head", calls, placements, runs=1, threads=1, repeat=2)
    assert row["cpu:fp32"]["median_ms"] == pytest.approx(22e3)  # every call twice
    with pytest.raises(ValueError, match="3 repeat counts for 2 calls"):
        time_graph(model, "head", calls, placements, runs=1, threads=1, repeat=[1, 1, 1])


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
    # each graph was timed in a child process of its own, after one that ran the frame: numpy,
    # onnxruntime and a session in each
    assert set(doc["measure_peak_mb"]) == {"feeds", *doc["graphs"]}
    assert all(mb > 50 for mb in doc["measure_peak_mb"].values()), doc["measure_peak_mb"]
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


def test_tune_measures_and_places_the_split_projector_where_the_frame_runs_it(exported, tmp_path):
    """With the projector split (as sweeps above 524,288 points run it), the split graphs are
    what is timed and placed, every call of each: a file with the whole projector's placement
    only would leave them on the CPU provider unmeasured."""
    model_dir, _ = exported("nano-seg")
    points = toy_sweep(6000, seed=3)
    with pytest.raises(ValueError, match="point_chunk must be .* at least 2 points, got 1"):
        tune(model_dir, points, runs=1, threads=1, out=tmp_path / "x.json", point_chunk=1)
    bad = points.copy()
    bad[7, 2] = np.nan  # refused as the pipeline refuses it, before any child process runs
    with pytest.raises(PointsError, match="1 hold NaN or Inf"):
        tune(model_dir, bad, runs=1, threads=1, out=tmp_path / "x.json")
    assert not (tmp_path / "x.json").exists()

    out = tmp_path / "split.json"
    doc = tune(model_dir, points, runs=1, threads=1, out=out, memory=False, point_chunk=2048)
    assert set(doc["graphs"]) == {*SPLIT_GRAPHS, "backbone", "head"}
    assert doc["measured_on"]["point_chunk"] == [2048]
    assert set(doc["measure_peak_mb"]) == {"feeds", *doc["graphs"]}
    for graph, measured in doc["graphs"].items():
        ref = measured["cpu:fp32"]
        assert ref["max_rel"] == 0 and ref["median_ms"] > 0, graph
    chosen = doc["placements"]["fp32"]
    assert set(chosen) == set(doc["graphs"])

    split = Pipeline.from_dir(model_dir, threads=1, provider=str(out), point_chunk=2048)
    for graph, placement in chosen.items():
        p = split.placement[graph]
        assert f"{p.provider}:{p.precision}" == placement, graph
    if set(chosen.values()) == {"cpu:fp32"}:
        whole = Pipeline.from_dir(model_dir, threads=1)
        assert np.array_equal(split.segment(points), whole.segment(points))


def test_tune_measures_several_sweeps_together(exported, tmp_path, monkeypatch):
    """Every graph is timed on the calls of every sweep, the memory of a placement is that of
    its frames run in turn, and the file records each sweep; a bad sweep is named by its place
    and source before anything is measured."""
    import pointocc_runtime.tune as tune_module

    model_dir, _ = exported("nano-seg")
    children, child = [], tune_module._child

    def spy(probe, args, what):  # what each child process is given
        children.append((probe, args))
        return child(probe, args, what)

    monkeypatch.setattr(tune_module, "_child", spy)
    near, far = toy_sweep(5000, seed=6), toy_sweep(1500, seed=7)
    bad = far.copy()
    bad[3, 0] = np.inf
    with pytest.raises(PointsError, match=r"sweep 2 of 2 \(far\): .*1 hold NaN or Inf"):
        tune(model_dir, [near, bad], runs=1, threads=1, out=tmp_path / "x.json",
             source=["near", "far"])  # fmt: skip
    with pytest.raises(ValueError, match="2 sweeps and 1 sources"):
        tune(model_dir, [near, far], runs=1, threads=1, out=tmp_path / "x.json", source=["a"])
    assert not (tmp_path / "x.json").exists()

    out = tmp_path / "both.json"
    doc = tune(model_dir, [near, far], runs=1, threads=1, out=out, source=["near", "far"])
    assert doc["measured_on"]["points"] == ["near", "far"]
    assert doc["measured_on"]["count"] == [5000, 1500]
    assert set(doc["graphs"]) == {"projector", "backbone", "head"}
    assert set(doc["measure_peak_mb"]) == {"feeds", *doc["graphs"]}
    assert doc["cpu_peak_mb"] > 50 and doc["frames"]["fp32"]["peak_mb"] > 50
    # a child per sweep saved its calls; each graph was timed on both sweeps' calls, the point
    # head's one call per sweep standing for that sweep's chunks; each memory probe ran both
    assert [p for p, _ in children].count("_feeds_probe") == 2
    groups = {a[1]: json.loads(a[2]) for p, a in children if p == "_graph_probe"}
    assert set(groups) == set(doc["graphs"]) and all(len(g) == 2 for g in groups.values())
    cpu = Pipeline.from_dir(model_dir, threads=1)
    chunks = [-(-len(cpu.prepare(s).queries) // cpu.model.query_chunk) for s in (near, far)]
    assert [repeat for _, repeat in groups["head"]] == chunks
    assert [repeat for _, repeat in groups["backbone"]] == [1, 1]
    memory = [json.loads(a[2]) for p, a in children if p == "_pipeline_probe"]
    assert memory and all(len(clouds) == 2 for clouds in memory)
    chosen = doc["placements"]["fp32"]
    pipe = Pipeline.from_dir(model_dir, threads=1, provider=str(out))
    for graph, placement in chosen.items():
        p = pipe.placement[graph]
        assert f"{p.provider}:{p.precision}" == placement, graph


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
    model = read_model_dir(model_dir)
    with pytest.raises(ProviderError, match=f"no {model_dir}/placement.json.*pointocc tune"):
        load_tuned(model, "tuned", None)
    broken = tmp_path / "p.json"
    broken.write_text('{"format": ')
    with pytest.raises(ProviderError, match="not readable JSON.*pointocc tune.*--out"):
        load_tuned(model, str(broken), None)


def test_tune_on_the_command_line(exported, tmp_path, capsys):
    model_dir, _ = exported("nano-seg")
    sweep, far = tmp_path / "sweep.npy", tmp_path / "far.npy"
    np.save(sweep, toy_sweep(4000, seed=4))
    np.save(far, toy_sweep(2500, seed=5))
    out = tmp_path / "placement.json"
    args = ["tune", "--model", str(model_dir), "--points", str(sweep), str(far), "--runs", "1",
            "--threads", "1", "--no-memory", "--out", str(out)]  # fmt: skip
    assert cli([*args, "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc == json.loads(out.read_text())
    assert doc["cpu_peak_mb"] is None and doc["frames"]["fp32"]["peak_mb"] is None
    assert doc["measured_on"] == {
        "points": [str(sweep), str(far)], "count": [4000, 2500], "runs": 1, "threads": 1,
        "point_chunk": [None, None],
    }  # fmt: skip
    assert "frames of 4,000 + 2,500 points" in format_tune(doc).splitlines()[0]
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
    assert cli([*args[:4], str(tmp_path / "missing.npy"), *args[5:]]) == 2
    assert "missing.npy" in capsys.readouterr().err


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
