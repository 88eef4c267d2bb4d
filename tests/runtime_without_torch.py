"""Proof that the deployment runtime works where torch is not installed.

CI runs this with the interpreter of a virtual environment that holds only `pip install .` (numpy
and onnxruntime), on a model directory exported beforehand:

    python tests/runtime_without_torch.py MODEL_DIR

It exits non-zero at the first failed check.
"""

import importlib.util
import sys
import tempfile
from pathlib import Path

import numpy as np


def main(model_dir: str) -> int:
    assert importlib.util.find_spec("torch") is None, "torch is installed in this environment"

    import pointocc.data.nuscenes
    import pointocc.data.sources
    import pointocc.data.synthetic  # noqa: F401  (packaged, and torch-free)
    from pointocc.cli import main as cli
    from pointocc_runtime import Pipeline, toy_sweep

    pipeline = Pipeline.from_dir(model_dir)
    points = toy_sweep(5000, seed=1)
    labels = pipeline.segment(points)
    assert labels.shape == (5000,) and labels.dtype == np.uint8, (labels.shape, labels.dtype)
    assert 1 <= labels.min() and labels.max() <= 16, (labels.min(), labels.max())
    assert set(pipeline.timings) >= {"preprocess", "projector", "backbone", "head"}

    with tempfile.TemporaryDirectory() as tmp:
        sweep = Path(tmp) / "sweep.pcd.bin"
        points.tofile(sweep)
        out = Path(tmp) / "labels.bin"
        rc = cli(["infer", "--model", model_dir, "--points", str(sweep), "--task", "seg",
                  "--out", str(out)])  # fmt: skip
        assert rc == 0, rc
        assert np.array_equal(np.fromfile(out, np.uint8), labels)
        rc = cli(["bench", "--model", model_dir, "--points", str(sweep), "--runs", "2"])
        assert rc == 0, rc
    assert "torch" not in sys.modules
    print("runtime without torch: segment, infer and bench work on", model_dir)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
