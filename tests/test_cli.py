"""The `pointocc` command line: info document, demo, errors, and no torch where not needed."""

import json
import subprocess
import sys

import pytest

from pointocc.cli import main


def run_json(capsys, *argv) -> dict:
    assert main(list(argv)) == 0
    return json.loads(capsys.readouterr().out)


def test_info_json_has_exactly_the_documented_keys(capsys):
    doc = run_json(capsys, "info", "--config", "occ", "--json")
    assert set(doc) == {"config", "params", "macs", "shapes"}
    parts = {"total", "projector", "backbone", "neck", "head"}
    assert set(doc["params"]) == parts and set(doc["macs"]) == parts
    assert doc["params"]["total"] == 29_342_815
    assert doc["params"]["total"] == sum(doc["params"][p] for p in parts - {"total"})
    assert doc["config"]["name"] == "occ"


def test_info_macs_of_the_paper_model_match_the_spec_figures(capsys):
    """SPEC 13 counts 1,220 GFLOP (2 x MAC) at N = 250k: projector 96, Swin 674, FPN 54,
    head 395 GFLOP; the paper plots about 590-610 G for the full model."""
    macs = run_json(capsys, "info", "--config", "occ", "--points", "250000", "--json")["macs"]
    expected = {"projector": 96e9, "backbone": 674e9, "neck": 54e9, "head": 395e9}
    for part, flops in expected.items():
        assert abs(2 * macs[part] - flops) / flops < 0.01, part
    seg = run_json(capsys, "info", "--config", "seg", "--points", "34000", "--json")["macs"]
    assert abs(2 * seg["total"] - 1280e9) / 1280e9 < 0.02


def test_info_shapes_cover_every_graph_boundary(capsys):
    shapes = run_json(capsys, "info", "--config", "seg", "--points", "1000", "--json")["shapes"]
    assert shapes["projector.features"] == [1000, 10]
    assert shapes["projector.hw"] == [1, 256, 480, 360]
    assert shapes["backbone.dh.neck"] == [1, 192, 16, 240]
    assert shapes["backbone.dh"] == [1, 192, 32, 480]
    assert shapes["backbone.wd.stage3"] == [1, 768, 45, 4]
    assert shapes["head.queries"] == [1000, 3]
    assert shapes["segmentation.labels"] == [1000]


def test_demo_exports_runs_and_reports_parity_and_timings(capsys, tmp_path):
    doc = run_json(
        capsys, "demo", "--config", "nano-seg", "--points", "3000", "--repeats", "2",
        "--runs", "1", "--out", str(tmp_path / "model"), "--json",
    )  # fmt: skip
    assert doc["parity"]["passed"] is True
    assert set(doc["bench"]["stages"]) == {"preprocess", "projector", "backbone", "head"}
    assert doc["bench"]["speedup_vs_torch"] > 0
    assert (tmp_path / "model" / "manifest.json").is_file()


def test_unknown_config_exits_non_zero_with_one_line(capsys):
    assert main(["info", "--config", "occ-xl"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("pointocc info: error: unknown config 'occ-xl'")
    assert len(err.splitlines()) == 1


@pytest.mark.parametrize("module", ["pointocc_runtime", "pointocc.cli", "pointocc"])
def test_runtime_side_imports_do_not_import_torch(module):
    code = f"import sys, {module}; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
