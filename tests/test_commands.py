"""The `pointocc` subcommands end to end: export, infer, parity and bench, their JSON documents,
their output files, their errors and their exit codes, and no torch where only the runtime runs.

nano-seg is exported once through the command line itself and serves the segmentation tests;
nano-occ comes from the session fixture `exported`.
"""

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import (
    error_line,
    read_nuscenes,
    run_json,
    shared_file,
)
from conftest import run_cli as run_main

from pointocc.cli import main
from pointocc_runtime.model_dir import ModelDirError, read_model_dir
from pointocc_runtime.pipeline import Pipeline
from pointocc_runtime.synthetic import toy_sweep

CORE_GRAPHS = ("projector", "backbone", "head")
#: The split projector's graphs, in export order.
SPLIT = (*(f"point_stats{i}" for i in range(4)), "point_features", "planes")
#: The heads' other forms, exported last (`contract.FORMS`).
FORM_GRAPHS = ("head.native",)
GRAPH_FILES = tuple(f"{g}.onnx" for g in CORE_GRAPHS + SPLIT + FORM_GRAPHS)
MODEL_FILES = {*GRAPH_FILES, "manifest.json"}
PARITY_KEYS = {
    "graphs",
    "label_agreement",
    "deterministic",
    "threads_equal",
    # added by the implementation on top of the documented keys:
    "outputs",
    "points",
    "passed",
    "rewrite",
    "split_projector",
    "end_to_end",
    "precision",
    "runtime",
}
ROOT = Path(__file__).resolve().parents[1]


# -- helpers and fixtures ------------------------------------------------------------------------


def snapshot(folder: Path) -> dict[str, tuple[bytes, int]]:
    """Every entry under folder: relative path -> (content, mtime_ns); folders have no content."""
    return {
        str(p.relative_to(folder)): (p.read_bytes() if p.is_file() else b"", p.stat().st_mtime_ns)
        for p in sorted(folder.rglob("*"))
    }


@pytest.fixture(params=["keyframe", "generated"])
def seg_points_file(request, sweep_file) -> Path:
    """A real nuScenes keyframe (skipped when ../shared/data lacks it) or the generated sweep."""
    if request.param == "keyframe":
        return shared_file("nuscenes_keyframe", "*.pcd.bin")
    return sweep_file


# -- export --------------------------------------------------------------------------------------


def test_export_prints_one_line_per_graph_with_size_nodes_and_difference(seg_export):
    """Export exits 0 and prints, for each graph in order, its file name, size in MB, node count
    and max abs and relative diff against PyTorch; the figures agree with the files and the
    manifest."""
    out, rc, stdout, _ = seg_export
    assert rc == 0
    manifest = json.loads((out / "manifest.json").read_text())
    pattern = re.compile(
        r"^\s*([\w.]+\.onnx)\s+([\d.]+) MB\s+(\d+) nodes\s+max abs diff ([-+\d.e]+), "
        r"rel ([-+\d.e]+)",
        re.M,
    )
    rows = pattern.findall(stdout)
    assert [r[0] for r in rows] == list(GRAPH_FILES), stdout
    assert sum("max abs diff" in line for line in stdout.splitlines()) == len(GRAPH_FILES)
    for (file, mb, nodes, diff, rel), name in zip(rows, CORE_GRAPHS + SPLIT + FORM_GRAPHS):
        assert float(mb) == pytest.approx((out / file).stat().st_size / 1e6, abs=0.051)
        assert int(nodes) == manifest["export"][name]["nodes"] > 0
        assert float(diff) == pytest.approx(manifest["export"][name]["max_abs"], rel=0.01)
        assert float(rel) == pytest.approx(manifest["parity"]["graphs"][name]["max_rel"], rel=0.06)
        # point_stats's sums of squares are large numbers: bounded relatively in the manifest
        assert 0 <= float(diff) < 1e-3 or name.startswith("point_stats"), name
        assert manifest["parity"]["graphs"][name]["max_rel"] <= 1e-4, name
    assert f"wrote {out}" in stdout


def test_export_warns_on_stderr_about_fresh_weights(seg_export):
    """Without --checkpoint, stderr carries the fresh-random-weights WARNING, and the manifest
    records fresh weights of seed 0."""
    out, _, stdout, stderr = seg_export
    assert "WARNING" in stderr and "FRESH RANDOM WEIGHTS" in stderr
    assert "WARNING" not in stdout
    weights = json.loads((out / "manifest.json").read_text())["weights"]
    assert weights["source"] == "fresh" and weights["seed"] == 0


def test_export_writes_exactly_the_model_files(seg_export):
    """The model directory holds the three graphs, the split projector's six, the head's native
    form and manifest.json, nothing else, and no temporary directory is left beside it."""
    out, rc, _, _ = seg_export
    assert rc == 0
    assert {p.name for p in out.iterdir()} == MODEL_FILES
    assert all((out / f).stat().st_size > 0 for f in MODEL_FILES)
    assert [p.name for p in out.parent.iterdir()] == [out.name]


# -- infer ---------------------------------------------------------------------------------------


def test_infer_seg_writes_the_lidarseg_submission_format(
    seg_dir, seg_points_file, tmp_path, capsys
):
    """`infer --task seg --out X.bin` writes exactly N uint8 labels in 1..16, the very labels
    of Pipeline.segment, and reports the point count and the output."""
    out = tmp_path / "labels.bin"
    argv = ["infer", "--model", seg_dir, "--points", seg_points_file, "--task", "seg"]
    assert main([str(a) for a in [*argv, "--out", out]]) == 0
    stdout = capsys.readouterr().out
    points = read_nuscenes(seg_points_file)
    n = len(points)
    assert out.stat().st_size == n
    labels = np.fromfile(out, np.uint8)
    assert labels.min() >= 1 and labels.max() <= 16
    np.testing.assert_array_equal(labels, Pipeline.from_dir(seg_dir).segment(points))
    assert f"{n:,} points" in stdout and str(out) in stdout


def test_infer_seg_npz_with_logits_holds_labels_and_logits(seg_dir, sweep_file, tmp_path):
    """`infer --task seg --logits --out X.npz` stores `labels` and `logits` (N, classes), the
    labels being the arg-max over classes 1.. of the logits."""
    out = tmp_path / "seg.npz"
    argv = ["infer", "--model", seg_dir, "--points", sweep_file, "--task", "seg", "--logits"]
    rc, _, err = run_main([*argv, "--out", out])
    assert rc == 0, err
    n = len(read_nuscenes(sweep_file))
    with np.load(out) as doc:
        assert set(doc.files) == {"labels", "logits"}
        labels, logits = doc["labels"], doc["logits"]
    assert labels.dtype == np.uint8 and labels.shape == (n,)
    assert logits.dtype == np.float32 and logits.shape == (n, 17)
    np.testing.assert_array_equal(labels, logits[:, 1:].argmax(axis=1) + 1)


def test_infer_occ_npy_is_the_uint8_grid(occ_dir, sweep_file, tmp_path):
    """`infer --task occ --out X.npy` on nano-occ saves a uint8 (128, 128, 16) grid equal to
    Pipeline.occupancy."""
    out = tmp_path / "grid.npy"
    argv = ["infer", "--model", occ_dir, "--points", sweep_file, "--task", "occ", "--out", out]
    rc, _, err = run_main(argv)
    assert rc == 0, err
    grid = np.load(out)
    assert grid.dtype == np.uint8 and grid.shape == (128, 128, 16)
    expected = Pipeline.from_dir(occ_dir).occupancy(read_nuscenes(sweep_file))
    np.testing.assert_array_equal(grid, expected)


def test_infer_occ_npz_with_logits_holds_labels_and_coarse_logits(occ_dir, sweep_file, tmp_path):
    """`infer --task occ --logits --out X.npz` stores exactly `labels` (128, 128, 16) uint8 and
    `coarse_logits` float32, those of nano-occ's head grid: (classes, 128, 128, 16), its full
    grid."""
    out = tmp_path / "grid.npz"
    argv = ["infer", "--model", occ_dir, "--points", sweep_file, "--task", "occ", "--logits"]
    rc, _, err = run_main([*argv, "--out", out])
    assert rc == 0, err
    with np.load(out) as doc:
        assert set(doc.files) == {"labels", "coarse_logits"}
        labels, coarse = doc["labels"], doc["coarse_logits"]
    assert labels.dtype == np.uint8 and labels.shape == (128, 128, 16)
    assert coarse.dtype == np.float32 and coarse.shape == (17, 128, 128, 16)


# -- parity --------------------------------------------------------------------------------------


def test_parity_json_has_the_documented_keys_and_passes(seg_dir, sweep_file, capsys):
    """`parity --json` exits 0 with one JSON document: per graph exactly max_abs, max_rel and
    cosine within the thresholds, label agreement >= 99.99%, deterministic and threads_equal."""
    argv = ["parity", "--model", seg_dir, "--points", sweep_file, "--json", "--repeats", "2"]
    doc = run_json(capsys, argv)
    assert set(doc) == PARITY_KEYS
    assert set(doc["graphs"]) == {*CORE_GRAPHS, *SPLIT, "head.native"}  # and the other form
    assert doc["precision"] == "fp32"
    for name in ("rewrite", "split_projector", "end_to_end"):
        assert doc[name]["max_rel"] <= 1e-4, name
    for name, graph in doc["graphs"].items():
        assert set(graph) == {"max_abs", "max_rel", "cosine"}, name
        assert 0 <= graph["max_rel"] <= 1e-4, name
        assert 0 <= graph["max_abs"] < 1e-3 or name.startswith("point_stats"), name
        assert graph["cosine"] > 0.9999, name
    assert doc["label_agreement"] >= 0.9999
    assert doc["deterministic"] is True
    assert doc["threads_equal"] is True
    assert doc["passed"] is True
    assert doc["points"] == len(read_nuscenes(sweep_file))
    # where the graphs ran: the CPU provider in fp32 unless asked otherwise
    assert doc["runtime"]["graphs"] == {
        g: {"provider": "cpu", "precision": "fp32", "form": None} for g in CORE_GRAPHS + SPLIT
    }
    assert doc["runtime"]["exact"] is True


# -- errors --------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tampered_dir(seg_dir, tmp_path_factory) -> Path:
    """A copy of the nano-seg model directory with one byte of head.onnx flipped."""
    copy = tmp_path_factory.mktemp("tampered") / "model"
    shutil.copytree(seg_dir, copy)
    head = copy / "head.onnx"
    data = bytearray(head.read_bytes())
    data[len(data) // 2] ^= 0xFF
    head.write_bytes(bytes(data))
    return copy


@pytest.mark.parametrize("command", ["infer", "parity", "bench"])
def test_tampered_graph_file_is_refused_naming_the_file(
    command, tampered_dir, sweep_file, tmp_path
):
    """A graph file changed after export: exit 2, one line that names head.onnx and its hash,
    and no output written."""
    out = tmp_path / "labels.bin"
    extra = {"infer": ["--task", "seg", "--out", out], "parity": [], "bench": ["--runs", "1"]}
    argv = [command, "--model", tampered_dir, "--points", sweep_file, *extra[command]]
    rc, stdout, err = run_main(argv)
    assert rc == 2
    line = error_line(err, command)
    assert "head.onnx" in line and "sha256" in line
    assert not out.exists()
    assert stdout == ""


def test_a_tampered_or_missing_form_file_is_refused_naming_it(seg_dir, tmp_path):
    """The heads' other forms are checked like every graph file, though the CPU provider runs
    the default form."""
    copy = tmp_path / "model"
    shutil.copytree(seg_dir, copy)
    native = copy / "head.native.onnx"
    data = bytearray(native.read_bytes())
    data[len(data) // 2] ^= 0xFF
    native.write_bytes(bytes(data))
    with pytest.raises(ModelDirError, match=r"head\.native\.onnx does not match its sha256"):
        read_model_dir(copy)
    native.unlink()
    with pytest.raises(ModelDirError, match=r"head\.native\.onnx is missing"):
        read_model_dir(copy)
    # a directory exported before the forms existed holds only the default files
    manifest = json.loads((copy / "manifest.json").read_text())
    del manifest["graphs"]["head"]["forms"]
    (copy / "manifest.json").write_text(json.dumps(manifest))
    assert read_model_dir(copy).forms == {}


@pytest.mark.parametrize("command", ["infer", "parity", "bench"])
def test_missing_points_file_is_named(command, seg_dir, tmp_path):
    """--points naming no file: exit 2 with one line naming the missing file."""
    missing = tmp_path / "absent.pcd.bin"
    extra = {"infer": ["--task", "seg", "--out", tmp_path / "x.bin"], "parity": [], "bench": []}
    rc, _, err = run_main([command, "--model", seg_dir, "--points", missing, *extra[command]])
    assert rc == 2
    line = error_line(err, command)
    assert "no point file" in line and str(missing) in line


@pytest.mark.parametrize("command", ["infer", "bench"])
def test_point_file_of_partial_records_is_refused(command, seg_dir, tmp_path):
    """A .pcd.bin whose size is not a whole number of 5-float records: exit 2 with one line
    naming the file, its size and the bytes left over."""
    broken = tmp_path / "broken.pcd.bin"
    broken.write_bytes(toy_sweep(100, seed=0).tobytes() + b"\0" * 7)
    extra = {"infer": ["--task", "seg", "--out", tmp_path / "x.bin"], "bench": ["--runs", "1"]}
    rc, _, err = run_main([command, "--model", seg_dir, "--points", broken, *extra[command]])
    assert rc == 2
    line = error_line(err, command)
    assert "broken.pcd.bin" in line and "2007 bytes" in line and "7 bytes left over" in line


def test_export_refuses_a_non_empty_foreign_directory(tmp_path):
    """export into an existing, non-empty directory that is no model directory: exit 2, one line
    naming it, and nothing in it or beside it changed."""
    target = tmp_path / "results"
    (target / "sub").mkdir(parents=True)
    (target / "notes.txt").write_text("keep me\n")
    (target / "sub" / "scores.csv").write_text("a,b\n1,2\n")
    before, beside = snapshot(target), sorted(p.name for p in tmp_path.iterdir())
    rc, _, err = run_main(["export", "--config", "nano-seg", "--out", target])
    assert rc == 2
    line = error_line(err, "export")
    assert str(target) in line and "not a pointocc model directory" in line
    assert snapshot(target) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == beside


def test_export_unknown_config_is_named_with_the_known_ones(tmp_path):
    """export --config with an unknown name: exit 2, one line naming it and the presets, and no
    output directory created."""
    out = tmp_path / "model"
    rc, stdout, err = run_main(["export", "--config", "occ-xl", "--out", out])
    assert rc == 2
    assert err.strip() == error_line(err, "export")
    assert "unknown config 'occ-xl'" in err and "nano-seg" in err
    assert stdout == "" and not out.exists()


@pytest.mark.parametrize("runs", ["0", "-1"])
def test_bench_without_runs_is_refused(runs, seg_dir, sweep_file):
    """bench --runs below 1 has nothing to measure: exit 2 with one line naming --runs, not a
    traceback."""
    rc, _, err = run_main(["bench", "--model", seg_dir, "--points", sweep_file, "--runs", runs])
    assert rc == 2
    assert "--runs" in error_line(err, "bench")


def test_infer_output_in_a_missing_folder_names_that_output(seg_dir, sweep_file, tmp_path):
    """--out inside a folder that does not exist: exit 2 with one line naming the output path
    as given (not a hidden temporary file)."""
    out = tmp_path / "no-such-folder" / "labels.bin"
    argv = ["infer", "--model", seg_dir, "--points", sweep_file, "--task", "seg", "--out", out]
    rc, _, err = run_main(argv)
    assert rc == 2
    line = error_line(err, "infer")
    assert str(out) in line, line


@pytest.mark.parametrize("model, task", [("seg", "occ"), ("occ", "seg")])
def test_infer_refuses_a_task_the_model_was_not_exported_for(
    model, task, seg_dir, occ_dir, sweep_file, tmp_path
):
    """--task must match the task in the model directory's config: a segmentation model gives
    no occupancy grid (its class 0 is noise, not empty) and vice versa; exit 2, one line naming
    both tasks, nothing written."""
    out = tmp_path / ("grid.npy" if task == "occ" else "labels.bin")
    folder = seg_dir if model == "seg" else occ_dir
    argv = ["infer", "--model", folder, "--points", sweep_file, "--task", task, "--out", out]
    rc, _, err = run_main(argv)
    assert rc == 2
    line = error_line(err, "infer")
    assert "seg" in line and "occ" in line, line
    assert not out.exists()


def test_module_entry_point_exits_2_on_error(seg_dir, tmp_path):
    """`python -m pointocc.cli` returns the exit code: 2 and one stderr line for a missing
    point file, nothing on stdout."""
    missing = tmp_path / "absent.pcd.bin"
    argv = ["infer", "--model", seg_dir, "--points", missing, "--task", "seg"]
    cmd = [sys.executable, "-m", "pointocc.cli", *map(str, argv), "--out", str(tmp_path / "x.bin")]
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert proc.stdout == ""
    assert proc.stderr.strip() == error_line(proc.stderr, "infer")
    assert str(missing) in proc.stderr


# -- no torch ------------------------------------------------------------------------------------

NO_TORCH = (
    "import sys; from pointocc.cli import main; rc = main(sys.argv[1:]); "
    "print('TORCH', 'torch' in sys.modules); sys.exit(rc)"
)


@pytest.mark.parametrize(
    "task, argv",
    [
        ("seg", ["infer", "--task", "seg", "--out", "{tmp}/labels.bin"]),
        ("occ", ["infer", "--task", "occ", "--logits", "--out", "{tmp}/grid.npz"]),
        ("seg", ["bench", "--runs", "1", "--json"]),
    ],
    ids=["infer-seg", "infer-occ", "bench"],
)
def test_runtime_commands_do_not_import_torch(task, argv, seg_dir, occ_dir, sweep_file, tmp_path):
    """infer and bench without --torch run in a fresh interpreter, exit 0 and never import
    torch."""
    model = seg_dir if task == "seg" else occ_dir
    args = [a.format(tmp=tmp_path) for a in argv]
    args += ["--model", str(model), "--points", str(sweep_file)]
    cmd = [sys.executable, "-c", NO_TORCH, *args]
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip().splitlines()[-1] == "TORCH False"
