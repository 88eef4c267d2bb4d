"""Static (calibrated) int8 quantisation of the backbone against the shipped options.

    python benchmarks/static_int8.py --model m/occ-t --points SCAN [SCAN ...] [--scenes 4]

Calibrates onnxruntime's static quantisation of the backbone's MatMuls (per-channel int8
weights, uint8 activations, MinMax ranges) on the projector outputs of `--scenes` synthetic
scenes plus the given real scans, in both QDQ and QOperator form, then times the fp32 backbone,
the dynamic int8 one (`export --precision int8`) and the two static ones on the first scan,
alternating, and prints medians and each one's largest relative output difference from fp32.
The model directory must be an fp32 export. Nothing is written outside a temporary folder.

With `--provider openvino` the same graphs run through OpenVINO instead (`--ops MatMul,Conv`
quantises the FFNs' blocked convolutions too): its fp32, its bf16 (where the CPU has bf16 units)
and the static QDQ graph, which OpenVINO runs in int8 where the Quantize/Dequantize pairs sit (VNNI
or AMX), beside the CPU provider's fp32 as the reference. There the operators fed by a Concat
stay fp32 (the attention's qkv MatMuls, whose input is the window-padded tokens): OpenVINO
2025.4's low-precision transformations move the Dequantize through that Concat of tokens and
zeros and then fail to compile the MatMul (a per-token zero point it cannot broadcast).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
from onnxruntime.quantization import (
    CalibrationDataReader,
    CalibrationMethod,
    QuantFormat,
    QuantType,
    quantize_dynamic,
    quantize_static,
)

from pointocc.data.synthetic import make_scene
from pointocc_runtime.config import PLANES
from pointocc_runtime.io import read_points
from pointocc_runtime.pipeline import Pipeline, projector_feed
from pointocc_runtime.providers import Placement, cpu_bf16, session_setup


def session(path: str, placement: Placement, threads: int | None) -> ort.InferenceSession:
    options = ort.SessionOptions()
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    if threads:
        options.intra_op_num_threads = threads
    providers = session_setup(placement, options, threads)
    return ort.InferenceSession(path, options, providers=providers)


def concat_fed(path: str, op_types: list[str]) -> list[str]:
    """Names of the nodes of those types whose first input is a Concat's output."""
    graph = onnx.load(path, load_external_data=False).graph
    concats = {o for n in graph.node if n.op_type == "Concat" for o in n.output}
    return [n.name for n in graph.node if n.op_type in op_types and n.input[0] in concats]


class Planes(CalibrationDataReader):
    def __init__(self, feeds: list[dict[str, np.ndarray]]):
        self.feeds = iter(feeds)

    def get_next(self):
        return next(self.feeds, None)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", required=True)
    ap.add_argument("--points", nargs="+", required=True)
    ap.add_argument("--scenes", type=int, default=4)
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--provider", choices=("cpu", "openvino"), default="cpu")
    ap.add_argument("--ops", default="MatMul", help="operator types to quantise, comma-separated")
    ap.add_argument("--threads", type=int, default=None)
    args = ap.parse_args()

    pipe = Pipeline.from_dir(args.model)
    if pipe.model.precision != "fp32":
        raise SystemExit(f"{args.model} is a {pipe.model.precision} export; give an fp32 one")
    clouds = [read_points(p) for p in args.points]
    clouds += [make_scene(seed).points for seed in range(args.scenes)]
    feeds = [
        dict(zip(PLANES, pipe.sessions["projector"].run(projector_feed(pipe.prepare(c)))))
        for c in clouds
    ]
    fp32 = str(pipe.model.graph_path("backbone"))
    with tempfile.TemporaryDirectory() as tmp:
        paths = {"fp32": fp32}
        common = dict(
            weight_type=QuantType.QInt8, per_channel=True,
            op_types_to_quantize=args.ops.split(","),
        )  # fmt: skip
        if args.provider == "openvino":
            common["nodes_to_exclude"] = concat_fed(fp32, common["op_types_to_quantize"])
            print(f"kept fp32 (fed by a Concat): {len(common['nodes_to_exclude'])} nodes")
        formats = [("static QDQ", QuantFormat.QDQ)]
        if args.provider == "cpu":
            paths["dynamic int8"] = f"{tmp}/dynamic.onnx"
            quantize_dynamic(fp32, paths["dynamic int8"], **common)
            formats.append(("static QOperator", QuantFormat.QOperator))
        for name, fmt in formats:
            paths[name] = f"{tmp}/{name.split()[1]}.onnx"
            t0 = time.perf_counter()
            quantize_static(
                fp32, paths[name], Planes(feeds), quant_format=fmt,
                activation_type=QuantType.QUInt8, calibrate_method=CalibrationMethod.MinMax,
                **common,
            )  # fmt: skip
            print(f"{name}: calibrated on {len(feeds)} clouds in {time.perf_counter() - t0:.0f} s")
        runs = {k: (p, Placement()) for k, p in paths.items()}
        if args.provider == "openvino":
            runs = {"fp32": (fp32, Placement()), "openvino fp32": (fp32, Placement("openvino"))}
            if cpu_bf16() is not False:
                runs["openvino bf16"] = (fp32, Placement("openvino", "bf16"))
            runs["openvino static QDQ"] = (paths["static QDQ"], Placement("openvino"))
        sessions = {k: session(p, placement, args.threads) for k, (p, placement) in runs.items()}
        outs = {k: s.run(None, feeds[0]) for k, s in sessions.items()}
        times: dict[str, list[float]] = {k: [] for k in sessions}
        for _ in range(args.runs):
            for k, s in sessions.items():
                t0 = time.perf_counter()
                s.run(None, feeds[0])
                times[k].append(time.perf_counter() - t0)
    base = np.median(times["fp32"])
    print(f"backbone on {Path(args.points[0]).name}, median of {args.runs} alternating runs:")
    for k, t in times.items():
        diff = max(
            float(np.abs(a - b).max() / np.abs(b).max()) for a, b in zip(outs[k], outs["fp32"])
        )
        med = np.median(t)
        print(f"  {k:18s} {med * 1e3:8.0f} ms  {base / med:5.2f}x  max rel diff {diff:.2e}")


if __name__ == "__main__":
    main()
