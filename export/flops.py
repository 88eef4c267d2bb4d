"""The backbone graph's multiply-accumulates (recorded in the manifest at export) and this
machine's matrix-multiply peak (`pointocc bench --peak`)."""

from __future__ import annotations

import time

import numpy as np

from pointocc.info import mac_counts
from pointocc_runtime.config import PLANES, PointOccConfig

#: Side of the square matrices of the peak measurement (the issue's reference point).
PEAK_SIZE = 4096


def backbone_macs(config: PointOccConfig) -> int:
    """MACs of the deployed backbone graph: Swin + FPN on the three planes (as `pointocc info`
    counts them), the head's first Linear on the TPV rows and, for occupancy, the grid table."""
    faithful = mac_counts(config, 2)  # the backbone and neck do not depend on the points
    f, h = config.neck_channels, config.head_hidden
    rows = {p: config.tpv_shape(p)[0] * config.tpv_shape(p)[1] for p in PLANES}
    macs = faithful["backbone"] + faithful["neck"] + sum(rows.values()) * f * h
    if config.task == "occ":
        rho, phi, z = config.grid_size
        nz = config.occ_coarse_size[2]
        macs += nz * (z // 2) * (rows["wd"] + rows["dh"]) * h  # z resampling of WD / DH
        macs += (phi * phi // 2 + rho * rho // 2) * nz * h  # x2 along phi / rho
    return int(macs)


def _best_seconds(fn, repeats: int = 3) -> float:
    fn()
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def matmul_peak(
    size: int = PEAK_SIZE, threads: int | None = None, placements=()
) -> dict[str, float]:
    """GFLOP/s of one size^3 matrix multiply, best of 3: onnxruntime fp32 (MatMul), torch fp32,
    torch bf16 (AMX where the CPU has it), and the same MatMul graph on every further placement
    given (`pointocc_runtime.providers.Placement`, e.g. OpenVINO at bf16), keyed by its `key`."""
    import onnxruntime as ort
    import torch
    from onnx import TensorProto, helper

    from pointocc_runtime.providers import Placement, session_setup

    flop = 2 * size**3
    a = np.random.default_rng(0).standard_normal((size, size)).astype(np.float32)
    spec = [helper.make_tensor_value_info(x, TensorProto.FLOAT, [size, size]) for x in "abc"]
    graph = helper.make_graph([helper.make_node("MatMul", ["a", "b"], ["c"])], "mm", spec[:2],
                              spec[2:])  # fmt: skip
    model = helper.make_model(
        graph, opset_imports=[helper.make_opsetid("", 18)]
    ).SerializeToString()

    def rate(placement: Placement) -> float:
        options = ort.SessionOptions()
        if threads:
            options.intra_op_num_threads = threads
        providers = session_setup(placement, options, threads)
        session = ort.InferenceSession(model, options, providers=providers)
        return flop / _best_seconds(lambda: session.run(None, {"a": a, "b": a})) / 1e9

    out = {"onnxruntime_fp32": rate(Placement())}
    ta = torch.from_numpy(a)
    out["torch_fp32"] = flop / _best_seconds(lambda: ta @ ta) / 1e9
    tb = ta.bfloat16()
    out["torch_bf16"] = flop / _best_seconds(lambda: tb @ tb) / 1e9
    for placement in sorted(set(placements), key=lambda p: p.key):
        if placement.key not in out:
            out[placement.key] = rate(placement)
    return out
