"""Bad and edge inputs through the command line and the Python API, each with its expected
outcome: a one-line error (exit code 2, no traceback, a message naming what was expected) or a
documented valid output. Nothing in this corpus may end in a silent wrong answer."""

from __future__ import annotations

import json
import os
import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest
from outcomes import Error, Valid, assert_outcome, run_cli

from pointocc_runtime import Pipeline, PointBounds, PointsError, check_points
from pointocc_runtime.labels import NonFiniteLogitsError, labels_from_logits
from pointocc_runtime.model_dir import MANIFEST, ModelDirError, read_model_dir, sha256_file
from pointocc_runtime.synthetic import toy_sweep

# -- the inputs -----------------------------------------------------------------------------------


def scan(seed: int = 0, n: int = 6000) -> np.ndarray:
    return toy_sweep(n, seed=seed)  # float32 [n, 5], intensity 0..255, ring


def save_npy(tmp: Path, name: str, array) -> str:
    path = tmp / name
    np.save(path, array, allow_pickle=True)
    return str(path)


def with_value(row: int, col: int, value: float, dtype=np.float32) -> np.ndarray:
    pts = scan().astype(dtype)
    pts[row, col] = value
    return pts


def write_bytes(tmp: Path, name: str, data: bytes) -> str:
    (tmp / name).write_bytes(data)
    return str(tmp / name)


PCD_XYZ = (
    b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 2\nHEIGHT 1\n"
    b"POINTS 2\nDATA ascii\n"
)

# Point files given to `infer --points` of the nano-seg model: (name, maker(tmp) -> path, expect)
POINT_CASES = [
    ("x 1e30", lambda t: save_npy(t, "a.npy", with_value(3, 0, 1e30)), Error("beyond 1000 m")),
    ("z -5 km", lambda t: save_npy(t, "a.npy", with_value(3, 2, -5000)), Error("beyond 1000 m")),
    ("intensity 1e30", lambda t: save_npy(t, "a.npy", with_value(3, 3, 1e30)), Error("intensity")),
    ("intensity -1", lambda t: save_npy(t, "a.npy", with_value(3, 3, -1)), Error("intensity")),
    ("ring 1e9", lambda t: save_npy(t, "a.npy", with_value(3, 4, 1e9)), Error("column 5")),
    (
        "float64 beyond float32",
        lambda t: save_npy(t, "a.npy", with_value(3, 1, 1e300, np.float64)),
        Error("beyond 1000 m"),
    ),
    ("NaN", lambda t: save_npy(t, "a.npy", with_value(0, 0, np.nan)), Error("NaN or Inf")),
    ("Inf", lambda t: save_npy(t, "a.npy", with_value(9, 3, np.inf)), Error("NaN or Inf")),
    (
        "every coordinate huge",
        lambda t: save_npy(t, "a.npy", scan() * np.float32([1e6, 1e6, 1e6, 1, 1])),
        Error("6000 of 6000 points are invalid"),
    ),
    (
        "text named .bin",
        lambda t: write_bytes(t, "a.bin", b"1.0 2.0 3.0 4.0\n" * 500),
        Error("text"),
    ),
    (
        "nuScenes scan named .bin",
        lambda t: write_bytes(t, "a.bin", scan(n=6000).tobytes()),
        Error("--format nuscenes"),
    ),
    (
        "4-float scan named .pcd.bin",
        lambda t: write_bytes(t, "a.pcd.bin", scan(n=5000)[:, :4].copy().tobytes()),
        Error("not a nuscenes point file"),
    ),
    ("text named .npy", lambda t: write_bytes(t, "a.npy", b"0 1 2 3\n" * 100), Error("not a .npy")),
    (
        "raw floats named .npy",
        lambda t: write_bytes(t, "a.npy", scan().tobytes()),
        Error("not a .npy file \\(binary"),
    ),
    (
        "object .npy",
        lambda t: save_npy(t, "a.npy", np.array([{"x": 1}, None], dtype=object)),
        Error("Python objects"),
    ),
    ("[N, 3] .npy", lambda t: save_npy(t, "a.npy", scan()[:, :3]), Error("\\[N, 4\\] or")),
    ("int .npy", lambda t: save_npy(t, "a.npy", scan().astype(np.int32)), Error("floating point")),
    ("one point", lambda t: save_npy(t, "a.npy", scan()[:1]), Error("1 row")),
    ("no points", lambda t: save_npy(t, "a.npy", scan()[:0]), Error("empty")),
    ("empty .bin", lambda t: write_bytes(t, "a.bin", b""), Error("empty \\(0 bytes\\)")),
    (
        "truncated .bin",
        lambda t: write_bytes(t, "a.bin", scan()[:, :4].tobytes()[:-3]),
        Error("not a whole number"),
    ),
    (
        "PCD without intensity",
        lambda t: write_bytes(t, "a.pcd", PCD_XYZ + b"1 2 3\n4 5 6\n"),
        Error("its fields are x, y, z.*--fill-intensity"),
    ),
    (
        "truncated binary PCD",
        lambda t: write_bytes(t, "a.pcd", PCD_XYZ.replace(b"ascii", b"binary") + b"\0" * 13),
        Error("truncated"),
    ),
    ("missing file", lambda t: str(t / "nothing.bin"), Error("no point file")),
    ("a directory", lambda t: str(t), Error("is a directory")),
    ("unknown extension", lambda t: write_bytes(t, "a.xyz", b"\0" * 80), Error("cannot tell")),
]


@pytest.mark.parametrize("name,make,expect", POINT_CASES, ids=[c[0] for c in POINT_CASES])
def test_point_files(name, make, expect, exported, tmp_path, capsys):
    model, _ = exported("nano-seg")
    out = tmp_path / "labels.npy"
    code, err = run_cli(["infer", "--model", str(model), "--points", make(tmp_path),
                         "--out", str(out)], capsys)  # fmt: skip
    assert_outcome(expect, code, err, tmp_path)
    assert not out.exists()  # nothing written on a refusal
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".labels")]


def test_drop_invalid_labels_dropped_points_0_and_the_rest_as_without_them(
    exported, tmp_path, capsys
):
    model, _ = exported("nano-seg")
    pts = scan()
    bad = pts.copy()
    bad[[3, 100], 0] = 1e30
    bad[50, 3] = np.nan
    path = save_npy(tmp_path, "bad.npy", bad)
    out = tmp_path / "labels.npy"
    argv = ["infer", "--model", str(model), "--points", path, "--out", str(out), "--drop-invalid"]
    code, err = run_cli(argv, capsys)
    assert code == 0, err
    labels = np.load(out)
    keep = np.ones(len(pts), bool)
    keep[[3, 50, 100]] = False
    assert labels.shape == (len(pts),)
    assert (labels[~keep] == 0).all()
    expected = Pipeline.from_dir(model).segment(bad[keep])
    assert np.array_equal(labels[keep], expected)  # exactly the sweep without them
    assert (labels[keep] >= 1).all()


def test_all_points_far_but_within_bounds_are_clipped_into_the_border_cells(exported):
    """Points beyond the partition's range but within the physical bounds are valid: the
    original clips them into the border cells, and so does this model (documented)."""
    model, _ = exported("nano-occ")
    pts = scan()
    pts[:, :2] *= 900.0 / np.abs(pts[:, :2]).max()  # every point out to 900 m
    pipeline = Pipeline.from_dir(model)
    prepared = pipeline.prepare(pts)
    far = np.hypot(pts[:, 0], pts[:, 1]) > pipeline.config.range_max[0]
    assert far.any()
    assert (prepared.cell[far, 0] == pipeline.config.grid_size[0] - 1).all()
    grid = pipeline.occupancy(pts)
    assert grid.shape == tuple(pipeline.config.occ_size) and grid.dtype == np.uint8


def test_bounds_are_configurable():
    pts = scan()
    pts[0, 3] = 4000.0  # a 16-bit intensity
    with pytest.raises(PointsError, match="intensity outside \\[0, 255\\]"):
        check_points(pts)
    out = check_points(pts, PointBounds(intensity=(0.0, 65535.0)))
    assert out[0, 3] == 4000.0


def test_non_finite_logits_never_become_labels():
    logits = np.zeros((5, 17), np.float32)
    logits[2, 4] = np.nan
    for task in ("seg", "occ"):
        with pytest.raises(NonFiniteLogitsError, match="1 (points|voxels) got NaN or Inf"):
            labels_from_logits(logits, task)


# -- model directories ----------------------------------------------------------------------------


def copy_model(src: Path, tmp: Path) -> Path:
    dst = tmp / "model"
    shutil.copytree(src, dst)
    return dst


def edit_manifest(model: Path, edit) -> None:
    path = model / MANIFEST
    doc = json.loads(path.read_text())
    doc = edit(doc)
    path.write_text(json.dumps(doc))


def rehash(model: Path, graph: str) -> None:
    def edit(doc):
        doc["graphs"][graph]["sha256"] = sha256_file(model / f"{graph}.onnx")
        return doc

    edit_manifest(model, edit)


def drop(key):
    def edit(doc):
        del doc[key]
        return doc

    return edit


def setitem(key, value):
    def edit(doc):
        doc[key] = value
        return doc

    return edit


def truncate_graph(model: Path) -> None:
    path = model / "head.onnx"
    path.write_bytes(path.read_bytes()[:200])
    rehash(model, "head")


def foreign_head(model: Path, other: Path) -> None:
    shutil.copy(other / "head.onnx", model / "head.onnx")
    rehash(model, "head")


def flip_byte(model: Path) -> None:
    path = model / "head.onnx"
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))


def rename_file(model: Path) -> None:
    def edit(doc):
        doc["graphs"]["head"]["file"] = "other.onnx"
        return doc

    edit_manifest(model, edit)


# (name, damage(model dir, other model dir) -> path to pass, expect)
MODEL_CASES = [
    ("missing", lambda m, o: str(m.parent / "nothing"), Error("not a directory")),
    ("a file", lambda m, o: str(m / MANIFEST), Error("not a directory")),
    ("no manifest", lambda m, o: ((m / MANIFEST).unlink(), str(m))[1], Error("no manifest.json")),
    (
        "manifest not JSON",
        lambda m, o: ((m / MANIFEST).write_text("{oops"), str(m))[1],
        Error("not valid JSON"),
    ),
    (
        "manifest a list",
        lambda m, o: ((m / MANIFEST).write_text("[1, 2]"), str(m))[1],
        Error("is a list, expected an object"),
    ),
    ("no config", lambda m, o: (edit_manifest(m, drop("config")), str(m))[1], Error("no 'config'")),
    (
        "two problems listed",
        lambda m, o: (
            edit_manifest(m, lambda d: setitem("graphs", [])(drop("query_chunk")(d))),
            str(m),
        )[1],
        Error("(?s)2 problems.*\n  - .*'graphs'\\] is a list.*\n  - .*no 'query_chunk'"),
    ),
    (
        "format version 2",
        lambda m, o: (edit_manifest(m, setitem("format_version", 2)), str(m))[1],
        Error("without the original's floor"),
    ),
    (
        "format version 99",
        lambda m, o: (edit_manifest(m, setitem("format_version", 99)), str(m))[1],
        Error("version 99"),
    ),
    ("a changed byte", lambda m, o: (flip_byte(m), str(m))[1], Error("does not match its sha256")),
    (
        "truncated graph, hash updated",
        lambda m, o: (truncate_graph(m), str(m))[1],
        Error("onnxruntime could not load it"),
    ),
    (
        "another model's head, hash updated",
        lambda m, o: (foreign_head(m, o), str(m))[1],
        Error("belongs to another model"),
    ),
    (
        "graph file missing",
        lambda m, o: ((m / "head.onnx").unlink(), str(m))[1],
        Error("missing from the model directory"),
    ),
    ("graph file renamed", lambda m, o: (rename_file(m), str(m))[1], Error("names the file")),
    (
        "an unfinished export's folder",
        lambda m, o: str(shutil.copytree(m, m.parent / ".model.partial-x1y2")),
        Error("did not finish"),
    ),
]


@pytest.mark.parametrize("name,damage,expect", MODEL_CASES, ids=[c[0] for c in MODEL_CASES])
def test_model_directories(name, damage, expect, exported, tmp_path, capsys):
    seg, _ = exported("nano-seg")
    occ, _ = exported("nano-occ")
    path = damage(copy_model(seg, tmp_path), occ)
    points = save_npy(tmp_path, "p.npy", scan())
    argv = ["infer", "--model", path, "--points", points, "--out", str(tmp_path / "o.npy")]
    code, err = run_cli(argv, capsys)
    assert_outcome(expect, code, err, tmp_path)
    with pytest.raises(ModelDirError):  # GraphError, for a graph file, is one too
        Pipeline(read_model_dir(path))


# -- outputs, options, checkpoints, sources -------------------------------------------------------


def umask_mode(tmp: Path) -> None:
    mode = (tmp / "o.npy").stat().st_mode & 0o777
    mask = os.umask(0)
    os.umask(mask)
    assert mode == 0o666 & ~mask


def write_evil(tmp: Path) -> str:
    class Evil:
        def __reduce__(self):
            return (os.system, (f"touch {tmp / 'pwned'}",))

    path = tmp / "evil.pth"
    path.write_bytes(pickle.dumps({"state_dict": {"x": Evil()}}))
    return str(path)


def torch_evil(tmp: Path) -> str:
    import torch

    class Evil:
        def __reduce__(self):
            return (os.system, (f"touch {tmp / 'pwned'}",))

    path = tmp / "evil2.pth"
    torch.save({"state_dict": {}, "config": "{}", "x": Evil()}, path)
    return str(path)


# (name, argv maker(tmp, seg model, points) -> argv, expect)
OPTION_CASES = [
    ("--out a directory", lambda t, m, p: ["infer", "--model", m, "--points", p, "--out", str(t)],
     Error("is a directory")),
    ("--out .txt",
     lambda t, m, p: ["infer", "--model", m, "--points", p, "--out", str(t / "o.txt")],
     Error("use a .bin, .npy or .npz")),
    ("--out in no folder",
     lambda t, m, p: ["infer", "--model", m, "--points", p, "--out", str(t / "no" / "o.npy")],
     Error("there is no folder")),
    ("--logits without .npz",
     lambda t, m, p: ["infer", "--model", m, "--points", p, "--out", str(t / "o.npy"), "--logits"],
     Error("--logits needs an .npz")),
    ("--threads 0", lambda t, m, p: ["infer", "--model", m, "--points", p, "--out",
                                     str(t / "o.npy"), "--threads", "0"], Error("expected 1 to")),
    ("--threads -1", lambda t, m, p: ["infer", "--model", m, "--points", p, "--out",
                                      str(t / "o.npy"), "--threads", "-1"], Error("expected 1 to")),
    ("--threads 1000", lambda t, m, p: ["bench", "--model", m, "--points", p, "--threads",
                                        "1000"], Error("expected 1 to")),
    ("--threads two", lambda t, m, p: ["infer", "--model", m, "--points", p, "--out",
                                       str(t / "o.npy"), "--threads", "two"],
     Error("whole number")),
    ("--point-chunk 1", lambda t, m, p: ["infer", "--model", m, "--points", p, "--out",
                                         str(t / "o.npy"), "--point-chunk", "1"],
     Error("0 \\(always whole\\) or at least 2, got 1")),
    ("--intensity 5,1", lambda t, m, p: ["infer", "--model", m, "--points", p, "--out",
                                         str(t / "o.npy"), "--intensity", "5,1"],
     Error("finite LO < HI")),
    ("--max-coordinate -3", lambda t, m, p: ["stream", "--model", m, "--sequence",
                                             "generated:2", "--max-coordinate", "-3"],
     Error("positive finite number")),
    ("--intensity 0,1 on 0..255 intensities",
     lambda t, m, p: ["infer", "--model", m, "--points", p, "--out", str(t / "o.npy"),
                      "--intensity", "0,1"],
     Error("intensity outside \\[0, 1\\]")),
    ("--max-coordinate 10 on a 50 m scan",
     lambda t, m, p: ["infer", "--model", m, "--points", p, "--out", str(t / "o.npy"),
                      "--max-coordinate", "10"],
     Error("beyond 10 m")),
    ("--provider nope", lambda t, m, p: ["infer", "--model", m, "--points", p, "--out",
                                         str(t / "o.npy"), "--provider", "nope"],
     Error("nope")),
    ("outputs take the umask",
     lambda t, m, p: ["infer", "--model", m, "--points", p, "--out", str(t / "o.npy")],
     Valid(umask_mode)),
    ("garbage checkpoint",
     lambda t, m, p: ["export", "--config", "nano-seg", "--checkpoint",
                      write_bytes(t, "g.pth", os.urandom(512)), "--out", str(t / "x")],
     Error("not a pointocc checkpoint")),
    ("empty checkpoint",
     lambda t, m, p: ["export", "--config", "nano-seg", "--checkpoint",
                      write_bytes(t, "e.pth", b""), "--out", str(t / "x")],
     Error("empty \\(0 bytes\\)")),
    ("malicious pickle", lambda t, m, p: ["export", "--config", "nano-seg", "--checkpoint",
                                          write_evil(t), "--out", str(t / "x")],
     Error("not a pointocc checkpoint")),
    ("malicious torch checkpoint",
     lambda t, m, p: ["export", "--config", "nano-seg", "--checkpoint", torch_evil(t),
                      "--out", str(t / "x")],
     Error("Python objects beyond tensors")),
    ("export --out a file",
     lambda t, m, p: ["export", "--config", "nano-seg", "--out", write_bytes(t, "f", b"x")],
     Error("is a file")),
    ("--data synthetic:abc",
     lambda t, m, p: ["eval", "--model", m, "--data", "synthetic:abc"],
     Error("whole number of scenes")),
    ("--data synthetic:0",
     lambda t, m, p: ["eval", "--model", m, "--data", "synthetic:0"],
     Error("at least one scene")),
    ("unknown config", lambda t, m, p: ["info", "--config", "huge"], Error("unknown config")),
    ("--intensity-scale on a .npy",
     lambda t, m, p: ["infer", "--model", m, "--points", p, "--out", str(t / "o.npy"),
                      "--intensity-scale", "2"],
     Error("choose a PCD's or a recording's fields; p.npy is not a .pcd")),
    ("--bag and --points", lambda t, m, p: ["infer", "--model", m, "--points", p, "--bag", p,
                                             "--out", str(t / "o.npy")],
     Error("--points FILE or --bag REC, not both")),
]  # fmt: skip


@pytest.mark.parametrize("name,make,expect", OPTION_CASES, ids=[c[0] for c in OPTION_CASES])
def test_options(name, make, expect, exported, tmp_path, capsys):
    model, _ = exported("nano-seg")
    points = save_npy(tmp_path, "p.npy", scan())
    code, err = run_cli(make(tmp_path, str(model), points), capsys)
    assert_outcome(expect, code, err, tmp_path)
    assert not (tmp_path / "pwned").exists()  # no pickle ever ran
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize("threads", ["2", 0, -1, 2.0, True])
def test_pipeline_threads_are_validated(threads, exported):
    model, _ = exported("nano-seg")
    with pytest.raises(ValueError, match="threads must be a positive int or None"):
        Pipeline.from_dir(model, threads=threads)


def test_missing_extra_names_the_install_line(monkeypatch, capsys):
    import pointocc.cli as cli

    def needs_torch(args):
        raise ModuleNotFoundError("No module named 'torch'", name="torch")

    parser = cli.build_parser
    monkeypatch.setattr(
        cli, "build_parser", lambda: _with_func(parser(), needs_torch)
    )  # any command whose import fails
    code, err = run_cli(["info", "--config", "nano-seg"], capsys)
    assert code == 2 and "pip install 'pointocc[torch]'" in err and "Traceback" not in err


def _with_func(parser, func):
    original = parser.parse_args

    def parse(argv=None):
        args = original(argv)
        args.func = func
        return args

    parser.parse_args = parse
    return parser


def test_stale_partial_exports_are_removed_by_the_next_export(tmp_path):
    from pointocc_export.exporter import OWNER, remove_stale

    target = tmp_path / "m"
    dead = tmp_path / ".m.partial-dead"
    dead.mkdir()
    (dead / OWNER).write_text("999999999")  # no such process
    unowned = tmp_path / ".m.old-x"
    unowned.mkdir()
    live = tmp_path / ".m.partial-live"
    live.mkdir()
    (live / OWNER).write_text(str(os.getpid()))
    other = tmp_path / ".n.partial-dead"
    other.mkdir()
    removed = remove_stale(target)
    assert sorted(p.name for p in removed) == [".m.old-x", ".m.partial-dead"]
    assert live.is_dir() and other.is_dir()  # a running export and another target stay
