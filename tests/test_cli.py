"""The `pointocc` command line: info document, demo, errors, and no torch where not needed."""

import json
import subprocess
import sys

import numpy as np
import pytest

from pointocc.cli import main
from pointocc_runtime.config import get_config

NANO_OCC = get_config("nano-occ")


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
    """A faithful rebuild counts 1,220 GFLOP (2 x MAC) at N = 250k: projector 96, Swin 674, FPN 54,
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


@pytest.mark.parametrize(
    "argv, row, miou",
    [
        (["--config", "seg"], "the final model", 77.9),
        (["--config", "seg-t"], "TPV resolution (120, 90, 8)", 70.5),
        (["--config", "seg-k1"], "group size K 1", 77.3),
        (["--config", "seg", "--freeze", "ffn,attn"], "frozen ATTN and FFN", 70.8),
    ],
)
def test_info_prints_a_paper_ablation_row_beside_the_counts(capsys, argv, row, miou):
    doc = run_json(capsys, "info", *argv, "--points", "1000", "--json")
    assert doc["paper"]["row"].startswith(row) and doc["paper"]["miou"] == miou
    train = doc["paper"]["train"]
    assert train.startswith(f"pointocc train --config {doc['config']['name']} --data nuscenes:")
    assert ("--freeze attn,ffn" in train) == ("--freeze" in argv)
    assert main(["info", *argv, "--points", "1000"]) == 0
    text = capsys.readouterr().out
    assert f"mIoU {miou} on nuScenes lidarseg val" in text and f"train it: {train}" in text


def test_seg_names_the_backbone_initialisation_rows_with_their_options(capsys):
    doc = run_json(capsys, "info", "--config", "seg", "--points", "1000", "--json")
    init = {row["row"]: row for row in doc["paper"]["init"]}
    assert [(r, v["miou"]) for r, v in init.items()] == [
        ("backbone init random", 72.6),
        ("backbone init ImageNet-1K", 77.9),
        ("backbone init ImageNet-21K", 77.4),
    ]
    assert "--imagenet" not in init["backbone init random"]["train"]
    assert init["backbone init ImageNet-1K"]["train"] == doc["paper"]["train"]
    assert (
        "--imagenet swin_tiny_patch4_window7_224_22k.pth"
        in init["backbone init ImageNet-21K"]["train"]
    )
    frozen = run_json(
        capsys, "info", "--config", "seg", "--freeze", "attn", "--points", "1000", "--json"
    )
    assert "init" not in frozen["paper"]


def test_configs_outside_the_ablation_tables_have_no_paper_row(capsys):
    for argv in (["--config", "nano-seg"], ["--config", "seg-k1", "--freeze", "attn"]):
        assert "paper" not in run_json(capsys, "info", *argv, "--points", "1000", "--json")


def test_demo_exports_runs_and_reports_parity_and_timings(capsys, tmp_path):
    doc = run_json(
        capsys, "demo", "--config", "nano-seg", "--points", "3000", "--repeats", "2",
        "--runs", "1", "--out", str(tmp_path / "model"), "--render", str(tmp_path / "demo.png"),
        "--json", "--fresh",
    )  # fmt: skip
    assert doc["parity"]["passed"] is True
    assert doc["weights"] == {"source": "fresh", "name": "fresh random weights"}
    # a toy sweep of --points points has no ground truth: the prediction alone
    assert doc["render"]["panels"] == ["prediction, from above", "prediction, range image"]
    assert "is for nano-seg" in doc["speedup_note"] and "paper-size `seg`" in doc["speedup_note"]
    assert set(doc["bench"]["stages"]) == {"preprocess", "projector", "backbone", "head"}
    bench = doc["bench"]  # the speed-up is the ratio of the two medians in the same document
    expected = bench["torch_total_ms"]["p50"] / bench["total_ms"]["p50"]
    assert bench["speedup_vs_torch"] == pytest.approx(expected, rel=1e-12)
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


def test_version_prints_the_package_version(capsys):
    from pointocc import __version__

    with pytest.raises(SystemExit) as done:
        main(["--version"])
    assert done.value.code == 0
    assert capsys.readouterr().out.strip() == f"pointocc {__version__}"


def test_every_option_of_every_command_has_help_text():
    import argparse

    from pointocc.cli import build_parser

    commands = next(
        a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction)
    ).choices
    missing = [
        f"{name} {'/'.join(action.option_strings) or action.dest}"
        for name, sub in commands.items()
        for action in sub._actions
        if not isinstance(action, argparse._HelpAction) and not action.help
    ]
    assert missing == []


def test_infer_json_render_and_ply_of_an_occupancy_model(capsys, tmp_path, exported):
    from pointocc_runtime.formats import read_ply

    model_dir, _ = exported("nano-occ")
    doc = run_json(
        capsys, "infer", "--model", str(model_dir), "--out", str(tmp_path / "grid.npy"),
        "--render", str(tmp_path / "grid.png"), "--ply", str(tmp_path / "grid.ply"), "--json",
    )  # fmt: skip
    grid = np.load(tmp_path / "grid.npy")
    assert doc["shape"] == [128, 128, 16] and doc["points"] == 30_000 and doc["task"] == "occ"
    assert set(doc["timings_ms"]) == {"preprocess", "projector", "backbone", "head", "upsample"}
    present = [NANO_OCC.class_names[c] for c in np.unique(grid) if c != 0]
    assert doc["render"]["legend"] == [*present, "ego vehicle"]
    assert (tmp_path / "grid.png").stat().st_size > 10_000
    rows = read_ply(tmp_path / "grid.ply")
    assert doc["ply"]["vertices"] == len(rows) == int((grid != 0).sum())


def test_info_model_prints_the_card_with_file_hashes(capsys, exported):
    from pointocc_runtime.model_dir import sha256_file

    model_dir, _ = exported("nano-occ")
    card = run_json(capsys, "info", "--model", str(model_dir), "--json")
    assert card["config"]["name"] == "nano-occ" and card["precision"] == "fp32"
    assert card["weights"]["source"] == "fresh" and card["weights"]["seed"] == 0
    assert len(card["weights"]["fingerprint"]) == 64
    assert card["checked_on"][0]["provider"] == "cpu"
    split = {"point_features.onnx", "planes.onnx", *(f"point_stats{i}.onnx" for i in range(4))}
    assert set(card["files"]) == {
        "projector.onnx", "backbone.onnx", "head.onnx", "grid_head.onnx", "manifest.json", *split,
        "head.native.onnx", "grid_head.native.onnx",
    }  # fmt: skip
    assert card["files"]["grid_head.native.onnx"]["graph"] == "grid_head.native"
    for name, f in card["files"].items():
        assert f["sha256"] == sha256_file(model_dir / name)
        assert f.get("matches_manifest", True) is True
    assert main(["info", "--model", str(model_dir)]) == 0
    assert "fresh random weights (seed 0)" in capsys.readouterr().out


def test_eval_render_dir_draws_one_picture_per_frame(capsys, tmp_path, exported):
    model_dir, _ = exported("nano-occ")
    out = tmp_path / "pictures"
    doc = run_json(
        capsys, "eval", "--model", str(model_dir), "--data", "synthetic:2",
        "--render-dir", str(out), "--coarse-fit", "--json",
    )  # fmt: skip
    assert doc["task"] == "occ"
    # the ONNX pipeline's logits score the training grid, which for nano-occ is the full grid;
    # a perfect fit of it is the scene, whatever the model
    assert doc["training_grid"] == {k: doc[k] for k in ("miou", "geometry_iou", "iou")}
    assert doc["coarse_fit"]["miou"] == doc["coarse_fit"]["geometry_iou"] == 1.0
    assert sorted(p.name for p in out.iterdir()) == [
        "synthetic-1000000.png", "synthetic-1000001.png"
    ]  # fmt: skip
    assert "\r" not in capsys.readouterr().err  # no progress line when stderr is not a terminal


def test_render_draws_a_saved_prediction_against_a_data_frame(capsys, tmp_path):
    from pointocc.data.synthetic import make_scene

    scene = make_scene(1_000_000, occ_size=NANO_OCC.occ_size, occ_range=NANO_OCC.occ_range)
    np.save(tmp_path / "pred.npy", scene.occupancy)
    doc = run_json(
        capsys, "render", "--pred", str(tmp_path / "pred.npy"), "--data", "synthetic:1",
        "--config", "nano-occ", "--out", str(tmp_path / "r.png"), "--json",
    )  # fmt: skip
    assert doc["frame"] == "synthetic-1000000"
    assert doc["panels"][2] == "errors, from above"
    np.save(tmp_path / "odd.npy", np.zeros((7, 7, 7), np.uint8))
    assert (
        main(["render", "--pred", str(tmp_path / "odd.npy"), "--out", str(tmp_path / "o.png")]) == 2
    )
    err = capsys.readouterr().err
    assert "cannot tell the config of labels of shape [7, 7, 7]" in err and "--config" in err


def test_plot_draws_a_run_folder_and_refuses_a_folder_without_a_log(capsys, tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    train = [{"iter": i, "loss": 3 / i, "ce": 2 / i, "lovasz": 1 / i, "lr": 1e-4, "grad_norm": 1}
             for i in range(1, 21)]  # fmt: skip
    val = [{"iter": 10 * e, "epoch": e, "task": "seg", "miou": 0.1 * e,
            "iou": {"car": 0.2 * e, "vegetation": None}} for e in (1, 2)]  # fmt: skip
    (run / "train_log.jsonl").write_text("".join(json.dumps(r) + "\n" for r in train))
    (run / "eval_log.jsonl").write_text("".join(json.dumps(r) + "\n" for r in val))
    doc = run_json(capsys, "plot", str(run), "--json")
    assert doc == {"png": str(run / "curves.png"), "iterations": 20, "epochs": 2}
    assert (run / "curves.png").stat().st_size > 10_000
    assert main(["plot", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("pointocc plot: error:") and "train_log.jsonl" in err


def test_progress_line_is_a_bar_with_a_count():
    import io

    from pointocc.progress import Progress

    stream = io.StringIO()
    bar = Progress("eval", 4, enabled=True, stream=stream)
    bar.update(1, "frame a")
    assert bar.line().startswith("[######..................] 1/4 eval")
    assert "frame a" in stream.getvalue()
    assert Progress("eval", 4, stream=io.StringIO()).enabled is False  # not a terminal
