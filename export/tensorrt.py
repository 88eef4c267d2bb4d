"""Would TensorRT's ONNX parser take this graph? Checked against its documented operator support.

TensorRT 10's ONNX parser (onnx-tensorrt `docs/operators.md`, TensorRT 10.0: opsets 9-20) lists,
per operator, whether it is supported and under which restrictions. The operators and the
restrictions that the pointocc graphs can meet are written out below; a graph with any other
operator, or breaking a restriction, is reported. This is a static check: building an engine
on a GPU is the real test (`pointocc parity --provider tensorrt` on a machine that has one).
"""

from __future__ import annotations

import onnx

#: Operators TensorRT 10.0 supports that the graphs may use (a subset of its table).
SUPPORTED = frozenset(
    """Abs Add And BatchNormalization Cast Concat Constant ConstantOfShape Conv Div Equal Erf Exp
    Expand Flatten Gather GatherElements GatherND Gemm Greater Identity LayerNormalization Less
    Log MatMul Max Min Mod Mul Neg Not Or Pad Pow Range ReduceMax ReduceMean ReduceSum Relu Reshape
    Resize ScatterElements ScatterND Shape Sigmoid Slice Softmax Softplus Split Sqrt Squeeze Sub
    Tanh Tile Transpose Unsqueeze Where""".split()
)
#: Operators whose `axes` input must be an initializer (or a constant) for TensorRT.
AXES_INITIALIZER = {"Pad": 3, "ReduceMax": 1, "ReduceMean": 1, "ReduceSum": 1, "Slice": 3,
                    "Squeeze": 1, "Unsqueeze": 1}  # fmt: skip
RESIZE_MODES = {"nearest", "linear"}
RESIZE_TRANSFORMS = {
    "half_pixel", "pytorch_half_pixel", "tf_half_pixel_for_nn", "asymmetric", "align_corners"
}  # fmt: skip


def tensorrt_problems(model: onnx.ModelProto) -> list[str]:
    """Every node TensorRT 10's parser would reject, with the reason; [] if none."""
    constants = {i.name for i in model.graph.initializer}
    constants |= {o for n in model.graph.node if n.op_type == "Constant" for o in n.output}
    problems = []
    for node in model.graph.node:
        name = f"{node.name or node.op_type} ({node.op_type})"
        if node.op_type not in SUPPORTED:
            problems.append(f"{name}: not in TensorRT 10's supported operators")
            continue
        attrs = {a.name: onnx.helper.get_attribute_value(a) for a in node.attribute}
        index = AXES_INITIALIZER.get(node.op_type)
        if index is not None and len(node.input) > index and node.input[index]:
            if node.input[index] not in constants:
                problems.append(f"{name}: `axes` must be an initializer, got a computed tensor")
        if node.op_type == "ScatterND":
            reduction = attrs.get("reduction", b"none")
            if reduction not in (b"none", "none"):
                problems.append(f"{name}: reduction={reduction!r} is not supported")
        if node.op_type == "Resize":
            mode = attrs.get("mode", b"nearest").decode()
            transform = attrs.get("coordinate_transformation_mode", b"half_pixel").decode()
            if mode not in RESIZE_MODES or transform not in RESIZE_TRANSFORMS:
                problems.append(f"{name}: mode {mode!r} / {transform!r} is not supported")
            if attrs.get("antialias", 0):
                problems.append(f"{name}: antialiasing is not supported")
        if node.op_type == "LayerNormalization" and len([o for o in node.output if o]) > 1:
            problems.append(f"{name}: only the first output is supported")
    return problems


__all__ = ["SUPPORTED", "tensorrt_problems"]
