"""`pointocc bench` end to end (its JSON document, every stage timed, MACs and throughput, the
split projector, point-count scaling, the comparison with PyTorch), an int8 export through the
command, and `eval --model` against `eval --checkpoint` (the other commands: test_commands.py)."""

import json
import resource

import numpy as np
import pytest
from conftest import OCC_STAGES, SEG_STAGES, error_line, read_nuscenes, run_json
from conftest import run_cli as run_main

from pointocc.cli import main
from pointocc_runtime.model_dir import read_model_dir
from pointocc_runtime.synthetic import toy_sweep

BENCH_KEYS = {
    "stages",
    "total_ms",
    "peak_rss_mb",
    # added by the implementation on top of the documented keys:
    "points",
    "runs",
    "point_chunk",
    "macs",
    "gflop_per_s",
    "runtime",
}


# -- bench ---------------------------------------------------------------------------------------


def peak_rss_mb() -> float:
    """This process's peak resident set so far, in MB (Linux reports ru_maxrss in KB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def check_bench(doc: dict, stages: set[str], points: int, runs: int, rss_before: float) -> None:
    """Keys, stage names and positive, ordered times of a bench document; its peak RSS is this
    process's (bench runs in it), so it lies between the peak before the command and after it."""
    assert doc["points"] == points and doc["runs"] == runs
    assert set(doc["stages"]) == stages
    for name, stage in doc["stages"].items():
        assert set(stage) == {"p50_ms", "p90_ms"}, name
        assert 0 < stage["p50_ms"] <= stage["p90_ms"], name
    assert set(doc["total_ms"]) == {"p50", "p90"}
    assert 0 < doc["total_ms"]["p50"] <= doc["total_ms"]["p90"]
    # with two runs the median is the mean, and each frame's total covers its stages
    assert sum(s["p50_ms"] for s in doc["stages"].values()) <= doc["total_ms"]["p50"] + 1e-6
    assert rss_before <= doc["peak_rss_mb"] <= peak_rss_mb()


def test_bench_occ_json_reports_every_stage(occ_dir, sweep_file, capsys):
    """`bench --json` on nano-occ: stages preprocess, projector, backbone, head and upsample,
    each with p50_ms and p90_ms, total_ms {p50, p90} (positive, ordered) and this process's
    peak_rss_mb."""
    argv = ["bench", "--model", occ_dir, "--points", sweep_file, "--runs", "2", "--json"]
    rss_before = peak_rss_mb()
    doc = run_json(capsys, argv)
    assert set(doc) == BENCH_KEYS
    check_bench(doc, OCC_STAGES, len(read_nuscenes(sweep_file)), 2, rss_before)


def test_bench_compares_each_stage_with_the_peak_of_its_provider_and_precision():
    """`bench --peak`: a stage's GFLOP/s over the matmul peak of where its graph ran, read from
    the report's runtime section (which also names each graph's form)."""
    from pointocc_runtime.bench import with_throughput

    doc = {
        "stages": {"backbone": {"p50_ms": 1000.0}, "head": {"p50_ms": 500.0}},
        "runtime": {"graphs": {
            "backbone": {"provider": "openvino", "precision": "bf16", "form": None},
            "head": {"provider": "openvino", "precision": "fp32", "form": "native"},
        }},
    }  # fmt: skip
    peak = {"onnxruntime_fp32": 100.0, "openvino_fp32": 200.0, "openvino_bf16": 800.0}
    out = with_throughput(doc, {"backbone": 200e9, "head": 25e9}, peak)
    assert out["gflop_per_s"] == {"backbone": 400.0, "head": 100.0}
    assert out["fraction_of_peak"] == {"backbone": 0.5, "head": 0.5}
    # an occupancy frame's head stage is the grid head (on cpu at fp32 in this report)
    doc["stages"]["upsample"] = {"p50_ms": 10.0}
    doc["runtime"]["graphs"]["grid_head"] = {"provider": "cpu", "precision": "fp32", "form": None}
    assert with_throughput(doc, {"head": 25e9}, peak)["fraction_of_peak"]["head"] == 0.5 * 2


def test_bench_with_torch_reports_the_speedup(seg_dir, sweep_file, capsys):
    """`bench --torch --json` on nano-seg adds torch_total_ms {p50, p90} and speedup_vs_torch =
    torch p50 / onnx p50."""
    argv = ["bench", "--model", seg_dir, "--points", sweep_file, "--runs", "2", "--json"]
    rss_before = peak_rss_mb()
    doc = run_json(capsys, [*argv, "--torch"])
    assert set(doc) == BENCH_KEYS | {"torch_total_ms", "speedup_vs_torch"}
    check_bench(doc, SEG_STAGES, len(read_nuscenes(sweep_file)), 2, rss_before)
    torch_ms = doc["torch_total_ms"]
    assert set(torch_ms) == {"p50", "p90"}
    assert 0 < torch_ms["p50"] <= torch_ms["p90"]
    expected = torch_ms["p50"] / doc["total_ms"]["p50"]
    assert doc["speedup_vs_torch"] == pytest.approx(expected, rel=1e-12)


def test_bench_reports_macs_and_throughput_per_stage(seg_dir, sweep_file, capsys):
    """Every counted stage gets its MACs and GFLOP/s = 2 * MACs / its median time."""
    argv = ["bench", "--model", seg_dir, "--points", sweep_file, "--runs", "1", "--json"]
    doc = run_json(capsys, argv)
    assert doc["point_chunk"] is None  # a small sweep runs whole
    assert set(doc["macs"]) == {"projector", "backbone", "head"}
    manifest = json.loads((seg_dir / "manifest.json").read_text())
    assert doc["macs"]["backbone"] == manifest["backbone_macs"] > 0
    for stage, rate in doc["gflop_per_s"].items():
        expected = 2 * doc["macs"][stage] / (doc["stages"][stage]["p50_ms"] / 1e3) / 1e9
        assert rate == pytest.approx(expected, rel=1e-12), stage


def test_bench_of_the_split_projector_says_so_and_counts_no_projector_macs(
    seg_dir, sweep_file, capsys
):
    """`bench --point-chunk N` times the split projector (as infer runs it) and reports its
    chunk; the projector's MACs, counted for the whole-sweep graph, are left out rather than
    given for graphs that run part of the point MLP again."""
    argv = ["bench", "--model", seg_dir, "--points", sweep_file, "--runs", "1", "--json"]
    doc = run_json(capsys, [*argv, "--point-chunk", "2048"])
    assert doc["point_chunk"] == 2048
    assert set(doc["stages"]) == SEG_STAGES and doc["stages"]["projector"]["p50_ms"] > 0
    assert set(doc["macs"]) == {"backbone", "head"} == set(doc["gflop_per_s"])


def test_bench_scaling_reports_each_point_count(seg_dir, sweep_file, capsys):
    """--scaling repeats the benchmark at each count (subsampled below the cloud's size,
    duplicated with jitter above it); the head of a segmentation model grows with N."""
    argv = ["bench", "--model", seg_dir, "--points", sweep_file, "--runs", "1", "--json"]
    doc = run_json(capsys, [*argv, "--scaling", "3000,24000"])
    runs = doc["scaling"]
    assert [r["points"] for r in runs] == [3000, 24000]
    assert runs[1]["macs"]["projector"] > runs[0]["macs"]["projector"]
    assert runs[1]["macs"]["backbone"] == runs[0]["macs"]["backbone"]


def test_resampled_clouds_have_the_asked_size_and_no_repeated_point():
    from pointocc_runtime.bench import resample_points

    cloud = toy_sweep(5000, seed=1)
    small, large = resample_points(cloud, 1200), resample_points(cloud, 12_000)
    assert small.shape == (1200, 5) and large.shape == (12_000, 5)
    assert len(np.unique(small, axis=0)) == 1200 and len(np.unique(large, axis=0)) == 12_000
    assert np.array_equal(large[:5000], cloud)


def test_int8_export_quantises_only_the_backbone_and_passes_its_own_bar(
    int8_reexport, sweep_file, capsys
):
    """--precision int8: the backbone's MatMuls become MatMulInteger (standard operators), the
    other graphs are untouched; parity reports the precision and passes on labels >= 99%."""
    import onnx

    out, rc, err = int8_reexport
    assert rc == 0, err
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["precision"] == "int8"
    ops = {g: {n.op_type for n in onnx.load(str(out / f"{g}.onnx")).graph.node}
           for g in ("projector", "backbone", "head")}  # fmt: skip
    assert "MatMulInteger" in ops["backbone"] and "DynamicQuantizeLinear" in ops["backbone"]
    assert not any("Integer" in op for g in ("projector", "head") for op in ops[g])
    argv = ["parity", "--model", out, "--points", sweep_file, "--json", "--repeats", "2"]
    assert main([str(a) for a in argv]) in (0, 1)
    doc = json.loads(capsys.readouterr().out)
    assert doc["precision"] == "int8"
    assert (
        doc["graphs"]["projector"]["max_rel"] <= 1e-4 and doc["graphs"]["head"]["max_rel"] <= 1e-4
    )
    assert doc["passed"] == (doc["label_agreement"] >= 0.99 and doc["deterministic"])


def test_eval_of_a_model_directory_equals_eval_of_its_checkpoint(seg_dir, tmp_path, capsys):
    """`eval --model DIR` scores the ONNX pipeline exactly like `eval --checkpoint` scores the
    PyTorch model it was exported from (same labels up to float rounding on 2 scenes). DIR is
    `export --config nano-seg`'s, of the seed-0 weights the checkpoint holds."""
    from pointocc.model import save_checkpoint
    from pointocc_export.weights import build_model
    from pointocc_runtime.config import get_config

    model, weights = build_model(get_config("nano-seg"), None, seed=0)
    assert read_model_dir(seg_dir).manifest["weights"]["fingerprint"] == weights["fingerprint"]
    ckpt = tmp_path / "model.pt"
    save_checkpoint(model, str(ckpt))
    a = run_json(capsys, ["eval", "--checkpoint", ckpt, "--data", "synthetic:2", "--json"])
    b = run_json(capsys, ["eval", "--model", seg_dir, "--data", "synthetic:2", "--json"])
    assert a["task"] == b["task"] == "seg"
    assert b["miou"] == pytest.approx(a["miou"], abs=1e-3)
    assert "runtime" not in a and b["runtime"]["exact"] is True  # where the ONNX graphs ran
    rc, _, err = run_main(["eval", "--checkpoint", ckpt, "--data", "synthetic:2", "--provider",
                           "openvino"])  # fmt: skip
    assert rc == 2 and "choose how an exported --model runs" in error_line(err, "eval")
    rc, _, err = run_main(["eval", "--checkpoint", ckpt, "--data", f"folder:{tmp_path}",
                           "--split", "train"])  # fmt: skip
    assert rc == 2 and "folder:PATH source has no splits" in error_line(err, "eval")
