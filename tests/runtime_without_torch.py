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
        recordings(model_dir, pipeline, Path(tmp))
        predict(model_dir, pipeline, Path(tmp))
        zoo(Path(tmp))
    assert "torch" not in sys.modules
    print(
        "runtime without torch: segment, infer, bench, PCD, recordings and predict (serial and on"
        " Ray workers) work, and infer --zoo says what it needs, on",
        model_dir,
    )
    return 0


def recordings(model_dir: str, pipeline, tmp: Path) -> None:
    """A PCD file, a ROS 1 bag and an MCAP in; the results MCAP out and read back (the `ros`
    extra is installed beside the base runtime here; pypcd4 and torch are not)."""
    sys.path.insert(0, str(Path(__file__).parent))
    from recordings import generated_frames, write_recording

    from pointocc.cli import main as cli
    from pointocc_runtime.io import read_points
    from pointocc_runtime.recording.bag import open_recording

    frames = generated_frames(2, num_points=3000)
    points = frames[0].points
    pcd = tmp / "cloud.pcd"
    header = (
        "VERSION 0.7\nFIELDS x y z intensity ring\nSIZE 4 4 4 4 4\nTYPE F F F F F\n"
        f"COUNT 1 1 1 1 1\nWIDTH {len(points)}\nHEIGHT 1\nPOINTS {len(points)}\nDATA binary\n"
    )
    pcd.write_bytes(header.encode() + points.tobytes())
    assert np.array_equal(read_points(pcd), points)

    for storage in ("ros1", "mcap"):
        bag = write_recording(tmp / f"rec-{storage}", frames, "hesai", storage=storage, height=2)
        sweeps = list(open_recording(bag))
        assert len(sweeps) == 2 and all(
            np.array_equal(s.points, f.points) for s, f in zip(sweeps, frames)
        )
        out = tmp / f"results-{storage}.mcap"
        rc = cli(["stream", "--model", model_dir, "--bag", str(bag), "--out-mcap", str(out)])
        assert rc == 0, rc
        again = []
        pipeline.stream(open_recording(out, "/pointocc/points"), on_frame=again.append)
        for frame, f in zip(again, frames):
            assert np.array_equal(frame.labels, pipeline.segment(f.points))


def predict(model_dir: str, pipeline, tmp: Path) -> None:
    """`pointocc predict` over generated scenes, serially and on two Ray actors (the `cluster`
    extra is installed here): the same bytes either way, each the pipeline's own labels, and a
    rerun skips every frame."""
    from pointocc.cli import main as cli
    from pointocc.data.sources import open_source
    from pointocc.predict.outputs import output_name

    serial, ray = tmp / "predict-serial", tmp / "predict-ray"
    assert (
        cli(["predict", "--model", model_dir, "--data", "synthetic:3", "--out", str(serial)]) == 0
    )
    rc = cli(["predict", "--model", model_dir, "--data", "synthetic:3", "--out", str(ray),
              "--workers", "2", "--threads", "1"])  # fmt: skip
    assert rc == 0, rc
    frames = open_source("synthetic:3", pipeline.config, "val")
    for frame in frames:
        name = output_name(frame.name, "seg")
        assert (serial / name).read_bytes() == (ray / name).read_bytes(), name
        labels = np.fromfile(serial / name, np.uint8)
        assert np.array_equal(labels, pipeline.segment(frame.points)), name
    before = (serial / "manifest.jsonl").read_bytes()
    assert (
        cli(["predict", "--model", model_dir, "--data", "synthetic:3", "--out", str(serial)]) == 0
    )
    assert (serial / "manifest.jsonl").read_bytes() == before  # nothing redone, nothing appended


def zoo(tmp: Path) -> None:
    """The zoo's weights are checked without torch; `infer --zoo`, which exports them once,
    says which extra that needs in one line and writes nothing."""
    import contextlib
    import io
    import os

    from pointocc.cli import main as cli
    from pointocc.zoo import zoo_model

    os.environ["POINTOCC_ZOO"] = str(Path(__file__).resolve().parents[1] / "zoo")
    os.environ["POINTOCC_CACHE"] = str(tmp / "cache")
    assert zoo_model("nano-seg").weights.is_file()  # its sha256 checked (hashlib alone)
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        rc = cli(["infer", "--zoo", "nano-seg", "--out", str(tmp / "zoo.npy")])
    message = err.getvalue().strip()
    assert rc == 2, rc
    assert "which needs the export extra (torch, onnx;" in message, message
    assert "pip install 'pointocc[export]'" in message, message
    assert len(message.splitlines()) == 1 and not (tmp / "zoo.npy").exists(), message


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
