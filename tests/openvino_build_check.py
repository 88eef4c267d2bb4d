"""The openvino provider through OpenVINO's own build of onnxruntime (onnxruntime-openvino).

That build has OpenVINO compiled in and runs on any x86-64 CPU, where the onnxruntime-ep-openvino
plugin offers Intel CPUs only. It replaces onnxruntime, so it cannot share the development
environment: CI runs this with the interpreter of an environment that holds only that build,
numpy and the runtime (`pip install --no-deps .`), on model directories exported beforehand:

    python tests/openvino_build_check.py NANO_SEG_DIR NANO_OCC_DIR

It exits non-zero at the first failed check.
"""

import importlib.util
import sys
import tempfile
from pathlib import Path

import numpy as np

#: OpenVINO's fp32 kernels sum in other orders than onnxruntime's: float32 rounding (about 3e-6
#: relative on these models); the parity threshold of exact graphs.
FP32_MAX_REL = 1e-4
#: bf16 keeps 8 mantissa bits: outputs that differ by less than this did not run at bf16.
BF16_MIN_REL = 1e-3


def rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a - b).max() / np.abs(b).max())


def main(seg_dir: str, occ_dir: str) -> int:
    assert importlib.util.find_spec("torch") is None, "torch is installed in this environment"
    import onnxruntime as ort

    from pointocc.cli import main as cli
    from pointocc_runtime import Pipeline, providers, toy_sweep
    from pointocc_runtime.providers import ProviderError

    assert "OpenVINOExecutionProvider" in ort.get_available_providers(), "not OpenVINO's build"
    assert providers.openvino_backend() == "built-in", providers.openvino_backend()

    # nano-seg: every graph on OpenVINO, CPU fallback disabled; fp32 equals the CPU provider's
    # logits to float32 rounding.
    points = toy_sweep(6000, seed=3)
    ref_labels, ref = Pipeline.from_dir(seg_dir, threads=2).segment(points, return_logits=True)
    fp32 = Pipeline.from_dir(seg_dir, threads=2, provider="*=openvino")
    for name, session in fp32.sessions.items():
        got = session.session.get_providers()[0]
        assert got == "OpenVINOExecutionProvider", (name, got)
    labels, logits = fp32.segment(points, return_logits=True)
    assert rel(logits, ref) <= FP32_MAX_REL, rel(logits, ref)
    assert (labels == ref_labels).mean() > 0.999, (labels == ref_labels).mean()
    doc = fp32.describe()
    assert doc["exact"] and doc["versions"]["onnxruntime-openvino"] == ort.__version__, doc

    # bf16 where the CPU has bf16 units; elsewhere it is refused, never run at fp32 in silence.
    if providers.cpu_bf16() is False:
        try:
            Pipeline.from_dir(seg_dir, provider="*=openvino", precision="bf16")
        except ProviderError as err:
            assert "AVX-512 BF16 or AMX" in str(err), err
        else:
            raise AssertionError("bf16 was accepted on a CPU without bf16 units")
        print("bf16: refused on this CPU (no AVX-512 BF16 or AMX), as it should be")
    else:
        bf16 = Pipeline.from_dir(seg_dir, threads=2, provider="*=openvino", precision="bf16")
        labels, logits = bf16.segment(points, return_logits=True)
        assert rel(logits, ref) > BF16_MIN_REL, rel(logits, ref)
        assert (labels == ref_labels).mean() > 0.9, (labels == ref_labels).mean()
        assert not bf16.describe()["exact"]

    # nano-occ: the provider alone places the backbone and both heads (native form), and the
    # grid's labels match the CPU provider's.
    points = toy_sweep(20000, seed=5)
    ref_grid = Pipeline.from_dir(occ_dir, threads=2).occupancy(points)
    occ = Pipeline.from_dir(occ_dir, threads=2, provider="openvino")
    assert occ.forms == {"head": "native", "grid_head": "native"}, occ.forms
    preferred = providers.PREFERRED[("openvino", "fp32")]
    for name, session in occ.sessions.items():
        want = "OpenVINOExecutionProvider" if name in preferred else "CPUExecutionProvider"
        got = session.session.get_providers()[0]
        assert got == want, (name, got, want)
    grid = occ.occupancy(points)
    assert grid.shape == ref_grid.shape and (grid == ref_grid).mean() > 0.9999

    # every graph on OpenVINO computes the same at 1 and 2 threads, bitwise, as the CPU
    # provider does: the projector whole and split (chunks of 4,096 points), the backbone and
    # the grid head (`pointocc parity` asks the same labels at both)
    for chunk in (None, 4096):
        one, two = (
            Pipeline.from_dir(occ_dir, threads=t, provider="*=openvino", point_chunk=chunk)
            for t in (1, 2)
        )
        prepared = two.prepare(points)
        assert (two.split_chunk(prepared.num_points) is None) == (chunk is None), chunk
        planes = two.project(prepared)
        for p, a, b in zip(("hw", "wd", "dh"), one.project(prepared), planes):
            assert np.array_equal(a, b), (chunk, p, rel(a, b))
    tpv = two.encode(planes)
    for k, a in one.encode(planes).items():
        assert np.array_equal(a, tpv[k]), (k, rel(a, tpv[k]))
    assert np.array_equal(one.grid_logits(tpv), two.grid_logits(tpv))
    del one, two

    # the measured placement: every graph measured on both providers, every fp32 choice exact
    # and the same at 1 thread as at the 2 it was tuned for, and the pipeline it places holds
    # the providers the file names
    from pointocc_runtime.tune import EXACT_MAX_REL, MAX_EXTRA_MB, tune

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "placement.json"
        doc = tune(occ_dir, points, providers=("openvino",), runs=1, threads=2, out=out)
        for graph, measured in doc["graphs"].items():
            assert {"cpu:fp32", "openvino:fp32"} <= set(measured), (graph, list(measured))
            assert measured["openvino:fp32"]["max_rel"] <= EXACT_MAX_REL, (graph, measured)
            assert all(m["threads_rel"] == 0 for m in measured.values()), (graph, measured)
        assert ("bf16" in doc["placements"]) == (providers.cpu_bf16() is not False), doc
        for precision, frame in doc["frames"].items():  # measured, and within the bound
            assert 0 < frame["peak_mb"] <= doc["cpu_peak_mb"] + MAX_EXTRA_MB, (precision, frame)
        for precision, chosen in doc["placements"].items():
            tuned = Pipeline.from_dir(occ_dir, threads=2, provider=str(out), precision=precision)
            for graph, placement in chosen.items():
                want = providers.ORT_NAMES[placement.partition(":")[0]]
                got = tuned.sessions[graph].session.get_providers()[0]
                assert got == want, (precision, graph, got, want)
            if precision == "fp32":
                tuned_grid = tuned.occupancy(points)
                assert (tuned_grid == ref_grid).mean() > 0.9999
        print("tune:", doc["placements"], doc["cpu_peak_mb"], doc["frames"])

    # the command line: infer on OpenVINO writes what the pipeline computes
    with tempfile.TemporaryDirectory() as tmp:
        sweep = Path(tmp) / "sweep.pcd.bin"
        points.tofile(sweep)
        out = Path(tmp) / "grid.npy"
        rc = cli(["infer", "--model", occ_dir, "--points", str(sweep), "--task", "occ",
                  "--provider", "openvino", "--out", str(out)])  # fmt: skip
        assert rc == 0, rc
        assert np.array_equal(np.load(out), grid)
    assert "torch" not in sys.modules
    print("openvino through onnxruntime-openvino", ort.__version__, "on", seg_dir, "and", occ_dir)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1], sys.argv[2]))
