"""Reduced-precision variants of the deployed graphs (opt-in; fp32 is the default).

`int8`: the backbone's matrix multiplies with int8 weights (per output channel, symmetric) and
uint8 activations quantised per call from their own range (onnxruntime's dynamic quantisation:
DynamicQuantizeLinear + MatMulInteger, standard ONNX operators that onnxruntime runs on its
VNNI / AMX int8 kernels). The convolutions, normalisations, attention products, projector and
heads stay fp32. No calibration data is needed, so no scan can bias it; its accuracy cost is
what `pointocc parity` reports for the directory (labels against the fp32 PyTorch model).
"""

from __future__ import annotations

from pathlib import Path

PRECISIONS = ("fp32", "int8")
#: Graphs each precision changes.
QUANTISED_GRAPHS = {"fp32": (), "int8": ("backbone",)}
#: How each precision's backbone runs its Swin FFNs (`pointocc.model.deploy.POINTWISE`): fp32 as
#: 1x1 convolutions (faster in onnxruntime), int8 as the MatMuls the quantiser rewrites.
BACKBONE_POINTWISE = {"fp32": "conv", "int8": "matmul"}


def quantise_graph(path: Path, precision: str) -> None:
    """Rewrite the fp32 graph at `path` in `precision`, in place (via a temporary file)."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision {precision!r}: choose one of {PRECISIONS}")
    if precision == "fp32":
        return
    from onnxruntime.quantization import QuantType, quantize_dynamic

    tmp = path.with_suffix(".int8.onnx")
    quantize_dynamic(
        str(path),
        str(tmp),
        weight_type=QuantType.QInt8,
        per_channel=True,
        op_types_to_quantize=["MatMul"],
    )
    tmp.replace(path)
