"""Swin-T FFN as MatMul/Gemm against the same FFN as blocked 1x1 convolutions, in onnxruntime.

The reason `pointocc.model.deploy.ConvFFN` exists: for each Swin-T stage's token shape (or the
one given), it builds both forms of Linear(C, 4C) -> GELU -> Linear(4C, C) + residual as ONNX
graphs, checks they agree, and times them alternately (medians of --runs).

    python benchmarks/pointwise_ffn.py                 # the four stages of the occ HW plane
    python benchmarks/pointwise_ffn.py --shape 120x90x384 --runs 21
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import onnxruntime as ort
from onnx import TensorProto, helper, numpy_helper

#: (H, W, C) of the occ HW plane at Swin-T stages 0..3.
STAGES = ((480, 360, 96), (240, 180, 192), (120, 90, 384), (60, 45, 768))


def _gelu(x: str, out: str) -> list:
    """x * (1 + erf(x / sqrt 2)) * 0.5, the order onnxruntime fuses into Gelu."""
    return [
        helper.make_node("Div", [x, "sqrt2"], [out + "_d"]),
        helper.make_node("Erf", [out + "_d"], [out + "_e"]),
        helper.make_node("Add", [out + "_e", "one"], [out + "_p"]),
        helper.make_node("Mul", [x, out + "_p"], [out + "_m"]),
        helper.make_node("Mul", [out + "_m", "half"], [out]),
    ]


def ffn_graphs(tokens: int, c: int, seed: int = 0) -> dict[str, bytes]:
    """{"gemm": ..., "conv": ...}: serialised models of x (1, T, C) -> x + FFN(x)."""
    rng = np.random.default_rng(seed)
    e = 4 * c
    w1 = (rng.standard_normal((e, c)) * c**-0.5).astype(np.float32)
    w2 = (rng.standard_normal((c, e)) * e**-0.5).astype(np.float32)
    b1 = (rng.standard_normal(e) * 0.1).astype(np.float32)
    b2 = (rng.standard_normal(c) * 0.1).astype(np.float32)
    scalars = [
        numpy_helper.from_array(np.array(v, np.float32), n)
        for n, v in (("sqrt2", 2**0.5), ("one", 1.0), ("half", 0.5))
    ]
    io = dict(
        inputs=[helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, tokens, c])],
        outputs=[helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, tokens, c])],
    )
    gemm = helper.make_graph(
        [
            helper.make_node("MatMul", ["x", "w1"], ["a"]),
            helper.make_node("Add", ["a", "b1"], ["h"]),
            *_gelu("h", "g"),
            helper.make_node("MatMul", ["g", "w2"], ["o"]),
            helper.make_node("Add", ["o", "b2"], ["f"]),
            helper.make_node("Add", ["f", "x"], ["y"]),
        ],
        "gemm",
        initializer=[
            numpy_helper.from_array(w1.T.copy(), "w1"),
            numpy_helper.from_array(b1, "b1"),
            numpy_helper.from_array(w2.T.copy(), "w2"),
            numpy_helper.from_array(b2, "b2"),
            *scalars,
        ],
        **io,
    )
    conv = helper.make_graph(
        [
            helper.make_node("Reshape", ["x", "map"], ["m"]),  # (1, 1, T, C)
            helper.make_node("Transpose", ["m"], ["t"], perm=[0, 3, 1, 2]),  # (1, C, 1, T)
            helper.make_node("Conv", ["t", "w1", "b1"], ["h"]),
            *_gelu("h", "g"),
            helper.make_node("Conv", ["g", "w2", "b2"], ["f"]),
            helper.make_node("Transpose", ["f"], ["ft"], perm=[0, 2, 3, 1]),
            helper.make_node("Reshape", ["ft", "rows"], ["fr"]),
            helper.make_node("Add", ["fr", "x"], ["y"]),
        ],
        "conv",
        initializer=[
            numpy_helper.from_array(w1[:, :, None, None], "w1"),
            numpy_helper.from_array(b1, "b1"),
            numpy_helper.from_array(w2[:, :, None, None], "w2"),
            numpy_helper.from_array(b2, "b2"),
            numpy_helper.from_array(np.array([1, 1, tokens, c], np.int64), "map"),
            numpy_helper.from_array(np.array([1, tokens, c], np.int64), "rows"),
            *scalars,
        ],
        **io,
    )
    opset = [helper.make_opsetid("", 17)]
    models = {g.name: helper.make_model(g, opset_imports=opset) for g in (gemm, conv)}
    return {name: m.SerializeToString() for name, m in models.items()}


def session(model: bytes) -> ort.InferenceSession:
    options = ort.SessionOptions()
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return ort.InferenceSession(model, options, providers=["CPUExecutionProvider"])


def compare(h: int, w: int, c: int, runs: int) -> dict[str, float]:
    tokens = h * w
    sessions = {name: session(m) for name, m in ffn_graphs(tokens, c).items()}
    x = np.random.default_rng(1).standard_normal((1, tokens, c)).astype(np.float32)
    outs = {name: s.run(None, {"x": x})[0] for name, s in sessions.items()}  # warm-up
    diff = float(np.abs(outs["gemm"] - outs["conv"]).max() / np.abs(outs["gemm"]).max())
    times: dict[str, list[float]] = {name: [] for name in sessions}
    for _ in range(runs):
        for name, s in sessions.items():
            t0 = time.perf_counter()
            s.run(None, {"x": x})
            times[name].append(time.perf_counter() - t0)
    flop = 2 * 2 * tokens * c * 4 * c
    med = {name: float(np.median(t)) for name, t in times.items()}
    return {
        "gemm_ms": med["gemm"] * 1e3,
        "conv_ms": med["conv"] * 1e3,
        "speedup": med["gemm"] / med["conv"],
        "conv_gflop_s": flop / med["conv"] / 1e9,
        "max_rel_diff": diff,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shape", help="HxWxC, e.g. 480x360x96 (default: the four stages)")
    parser.add_argument("--runs", type=int, default=15)
    args = parser.parse_args()
    shapes = [tuple(int(v) for v in args.shape.split("x"))] if args.shape else STAGES
    print(f"onnxruntime {ort.__version__}, medians of {args.runs} alternating runs")
    for h, w, c in shapes:
        r = compare(h, w, c, args.runs)
        print(
            f"{h}x{w}x{c}: gemm {r['gemm_ms']:.1f} ms, conv {r['conv_ms']:.1f} ms "
            f"({r['speedup']:.2f}x, {r['conv_gflop_s']:.0f} GFLOP/s), "
            f"max rel diff {r['max_rel_diff']:.1e}"
        )


if __name__ == "__main__":
    main()
