"""Shared fixtures: the nano presets exported once per test session, and the real scans."""

from pathlib import Path

import numpy as np
import pytest

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def shared_file(folder: str, pattern: str) -> Path:
    """A file of ../shared/data, or skip the test when the folder is absent."""
    files = sorted((DATA / folder).glob(pattern)) if (DATA / folder).is_dir() else []
    if not files:
        pytest.skip(f"../shared/data/{folder} is absent")
    return files[0]


@pytest.fixture(scope="session")
def seg_export(tmp_path_factory):
    """`pointocc export --config nano-seg --out DIR`, once: (DIR, exit code, stdout, stderr)."""
    import contextlib
    import io

    from pointocc.cli import main

    out = tmp_path_factory.mktemp("cli-export") / "nano-seg"
    stdout, stderr = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        rc = main(["export", "--config", "nano-seg", "--out", str(out)])
    return out, rc, stdout.getvalue(), stderr.getvalue()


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
                out = tmp_path_factory.mktemp("models") / name.replace("@", "-")
                export_model(model, out, weights=weights, log=lambda s: None)
            cache[name] = (out, model)
        return cache[name]

    return get


@pytest.fixture(scope="session")
def real_keyframe() -> np.ndarray:
    path = shared_file("nuscenes_keyframe", "*.pcd.bin")
    return np.fromfile(path, np.float32).reshape(-1, 5)


@pytest.fixture(scope="session")
def real_sweeps() -> np.ndarray:
    path = shared_file("nuscenes_10sweeps", "*.pcd.bin")
    return np.fromfile(path, np.float32).reshape(-1, 5)
