"""Shared fixtures: the nano presets exported once per test session, and the real scans.

An export of a nano preset takes a minute or more (torch.export of ten graphs), so every export
that more than one test reads is a session fixture here."""

import os
from pathlib import Path

import numpy as np
import pytest

if os.environ.get("PYTEST_XDIST_WORKER"):
    # one torch thread per pytest-xdist worker: the workers share the cores, and torch's
    # OpenMP threads spin-waiting on a core another worker holds run many times slower
    os.environ.setdefault("OMP_NUM_THREADS", "1")

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def shared_file(folder: str, pattern: str) -> Path:
    """A file of ../shared/data, or skip the test when the folder is absent."""
    files = sorted((DATA / folder).glob(pattern)) if (DATA / folder).is_dir() else []
    if not files:
        pytest.skip(f"../shared/data/{folder} is absent")
    return files[0]


def run_cli(argv: list) -> tuple[int, str, str]:
    """`pointocc ARGV` in this process: (exit code, stdout, stderr)."""
    import contextlib
    import io

    from pointocc.cli import main

    stdout, stderr = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        rc = main([str(a) for a in argv])
    return rc, stdout.getvalue(), stderr.getvalue()


def once(tmp_path_factory, name: str, make) -> tuple[Path, dict]:
    """make(folder) -> a JSON-able record, run once in a test run: under pytest-xdist the
    workers share the folder, the first to ask makes it and the others wait on a file lock
    (a make that raises leaves no record, so the next to ask tries again).

    Returns:
        (the folder, the record).
    """
    import json
    import shutil

    from filelock import FileLock

    base = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        base = base.parent  # the run's folder, above each worker's own
    folder, record = base / name, base / f"{name}.json"
    with FileLock(str(base / f"{name}.lock")):
        if not record.is_file():
            shutil.rmtree(folder, ignore_errors=True)  # what a make that raised left
            folder.mkdir()
            doc = make(folder)
            record.write_text(json.dumps(doc))
        return folder, json.loads(record.read_text())


@pytest.fixture(scope="session")
def seg_export(tmp_path_factory):
    """`pointocc export --config nano-seg --out DIR`, once: (DIR, exit code, stdout, stderr)."""

    def make(folder: Path) -> dict:
        rc, stdout, stderr = run_cli(
            ["export", "--config", "nano-seg", "--out", folder / "nano-seg"]
        )
        return {"rc": rc, "stdout": stdout, "stderr": stderr}

    folder, doc = once(tmp_path_factory, "seg-export", make)
    return folder / "nano-seg", doc["rc"], doc["stdout"], doc["stderr"]


@pytest.fixture(scope="session")
def exported(tmp_path_factory, request):
    """Export a nano preset once: exported(name) -> (model directory, PyTorch model).

    "nano-occ@r2" is nano-occ with the paper's x2 coarse grid and upsampling (nano-occ's head
    answers its full grid). "nano-seg" is `seg_export`'s directory: the command exports the
    seed-0 weights `build_model` gives here."""
    from pointocc_export.exporter import export_model
    from pointocc_export.weights import build_model
    from pointocc_runtime.config import get_config

    cache: dict[str, tuple[Path, object]] = {}

    def get(name: str):
        if name not in cache:
            preset, _, ratio = name.partition("@r")
            config = get_config(preset)
            if ratio:
                config = config.replace(occ_coarse_ratio=int(ratio))
            model, weights = build_model(config, None, seed=0)
            if name == "nano-seg":
                out, rc, _, stderr = request.getfixturevalue("seg_export")
                assert rc == 0, stderr
            else:
                leaf = name.replace("@", "-")

                def make(folder: Path) -> dict:
                    export_model(model, folder / leaf, weights=weights, log=lambda s: None)
                    return weights

                folder, _ = once(tmp_path_factory, f"models-{leaf}", make)
                out = folder / leaf
            cache[name] = (out, model)
        return cache[name]

    return get


@pytest.fixture(scope="session")
def static_export(tmp_path_factory) -> Path:
    """nano-occ (seed 0) exported with static heads: 1000 queries a head call, 3000 columns a
    grid-head call. 128 x 128 = 16384 columns are 5 full grid calls and a padded one."""
    from pointocc_export.exporter import export_model
    from pointocc_export.weights import build_model
    from pointocc_runtime.config import get_config

    def make(folder: Path) -> dict:
        model, weights = build_model(get_config("nano-occ"), None, 0)
        export_model(model, folder / "nano-occ", chunk=1000, grid_chunk=3000, static_head=True,
                     weights=weights, log=print)  # fmt: skip
        return weights

    return once(tmp_path_factory, "static", make)[0] / "nano-occ"


@pytest.fixture(scope="session")
def int8_reexport(seg_export, tmp_path_factory):
    """`pointocc export --config nano-seg --precision int8 --out DIR` where DIR holds a copy of
    `seg_export`'s fp32 directory: (DIR, exit code, stderr). DIR's folder holds nothing else."""
    import shutil

    src, rc, _, stderr = seg_export
    assert rc == 0, stderr

    def make(folder: Path) -> dict:
        shutil.copytree(src, folder / "model")
        argv = ["export", "--config", "nano-seg", "--precision", "int8", "--out", folder / "model"]
        rc, _, stderr = run_cli(argv)
        return {"rc": rc, "stderr": stderr}

    folder, doc = once(tmp_path_factory, "reexport", make)
    return folder / "model", doc["rc"], doc["stderr"]


@pytest.fixture(scope="session")
def real_keyframe() -> np.ndarray:
    path = shared_file("nuscenes_keyframe", "*.pcd.bin")
    return np.fromfile(path, np.float32).reshape(-1, 5)


@pytest.fixture(scope="session")
def real_sweeps() -> np.ndarray:
    path = shared_file("nuscenes_10sweeps", "*.pcd.bin")
    return np.fromfile(path, np.float32).reshape(-1, 5)


# -- the commands' model directories and sweep file (test_commands.py, test_bench_command.py)

SEG_STAGES = {"preprocess", "projector", "backbone", "head"}
OCC_STAGES = SEG_STAGES | {"upsample"}


def error_line(err: str, command: str) -> str:
    """The single `pointocc COMMAND: error: ...` line of stderr (and nothing after it)."""
    lines = err.strip().splitlines()
    errors = [i for i, line in enumerate(lines) if line.startswith(f"pointocc {command}: error:")]
    assert len(errors) == 1, err
    assert errors[0] == len(lines) - 1, f"the reason should be one line:\n{err}"
    return lines[errors[0]]


def read_nuscenes(path: Path) -> np.ndarray:
    return np.fromfile(path, np.float32).reshape(-1, 5)


def run_json(capsys, argv: list) -> dict:
    """Run a `--json` subcommand, expect exit 0 and return the one JSON document on stdout."""
    import json

    from pointocc.cli import main

    assert main([str(a) for a in argv]) == 0
    return json.loads(capsys.readouterr().out)


def write_points(path: Path, points: np.ndarray) -> Path:
    points.astype(np.float32).tofile(path)
    return path


@pytest.fixture(scope="module")
def seg_dir(seg_export) -> Path:
    out, rc, _, stderr = seg_export
    assert rc == 0, stderr
    return out


@pytest.fixture(scope="module")
def occ_dir(exported) -> Path:
    return exported("nano-occ")[0]


@pytest.fixture(scope="module")
def sweep_file(tmp_path_factory) -> Path:
    """A generated 12,000-point nuScenes-format sweep written to disk."""
    path = tmp_path_factory.mktemp("points") / "generated.pcd.bin"
    from pointocc_runtime.synthetic import toy_sweep

    return write_points(path, toy_sweep(12_000, seed=3))
