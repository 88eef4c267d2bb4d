"""Static checks of an exported graph, collected (not stopped at the first) and reported together.

- onnx.checker full check (with shape inference);
- only the default `ai.onnx` domain, at the declared opset;
- every node attribute exists in its operator's schema at that opset, and enumerated attribute
  values are ones that opset allows (scatter reductions, GridSample modes);
- graph inputs and outputs carry exactly the contract's names, dtypes and shapes: no symbolic
  dimension other than the declared ones.
"""

from __future__ import annotations

import onnx
from onnx import defs

from pointocc_runtime.contract import GraphContract

#: Attribute values each opset admits, where the set changed between opsets.
ALLOWED_VALUES = {
    ("ScatterElements", "reduction"): {
        (11, 15): {"none"},
        (16, 17): {"none", "add", "mul"},
        (18, 99): {"none", "add", "mul", "max", "min"},
    },
    ("ScatterND", "reduction"): {
        (11, 15): {"none"},
        (16, 17): {"none", "add", "mul"},
        (18, 99): {"none", "add", "mul", "max", "min"},
    },
    ("GridSample", "mode"): {
        (16, 19): {"bilinear", "nearest", "bicubic"},
        (20, 99): {"linear", "nearest", "cubic"},
    },
}

DTYPES = {"float32": onnx.TensorProto.FLOAT, "int64": onnx.TensorProto.INT64}


class GraphCheckError(ValueError):
    """An exported graph that breaks a rule; the message lists every problem found."""


def opset_of(model: onnx.ModelProto) -> int:
    for entry in model.opset_import:
        if entry.domain in ("", "ai.onnx"):
            return entry.version
    raise GraphCheckError("the model imports no ai.onnx opset")


def lint_operators(model: onnx.ModelProto) -> list[str]:
    """Domains, attribute names and attribute values against the model's opset."""
    problems = []
    opset = opset_of(model)
    for entry in model.opset_import:
        if entry.domain not in ("", "ai.onnx"):
            problems.append(f"imports custom domain {entry.domain!r}")
    nodes = list(model.graph.node)
    for fn in model.functions:
        nodes += list(fn.node)
    for node in nodes:
        if node.domain not in ("", "ai.onnx"):
            if not any(
                fn.name == node.op_type and fn.domain == node.domain for fn in model.functions
            ):
                problems.append(f"node {node.name} uses operator {node.domain}::{node.op_type}")
            continue
        try:
            schema = defs.get_schema(node.op_type, opset, "")
        except defs.SchemaError:
            problems.append(f"node {node.name}: {node.op_type} does not exist at opset {opset}")
            continue
        for attr in node.attribute:
            if attr.name not in schema.attributes:
                problems.append(
                    f"node {node.name}: {node.op_type} has no attribute {attr.name!r} at "
                    f"opset {opset} (schema version {schema.since_version})"
                )
            rules = ALLOWED_VALUES.get((node.op_type, attr.name))
            if rules:
                value = onnx.helper.get_attribute_value(attr)
                value = value.decode() if isinstance(value, bytes) else value
                allowed = next(v for (lo, hi), v in rules.items() if lo <= opset <= hi)
                if value not in allowed:
                    problems.append(
                        f"node {node.name}: {node.op_type} {attr.name}={value!r} is not allowed "
                        f"at opset {opset} (allowed: {sorted(allowed)})"
                    )
    return problems


def check_io(model: onnx.ModelProto, contract: GraphContract) -> list[str]:
    """Graph inputs/outputs against the contract: names, dtypes, static and dynamic dims."""
    problems = []
    for kind, values, specs in (
        ("input", model.graph.input, contract.inputs),
        ("output", model.graph.output, contract.outputs),
    ):
        names = [v.name for v in values]
        if names != [s.name for s in specs]:
            problems.append(f"{kind} names {names} != contract {[s.name for s in specs]}")
            continue
        for value, spec in zip(values, specs):
            t = value.type.tensor_type
            if t.elem_type != DTYPES[spec.dtype]:
                problems.append(f"{kind} {spec.name}: dtype {t.elem_type} != {spec.dtype}")
            dims = [d.dim_param if d.dim_param else d.dim_value for d in t.shape.dim]
            if dims != list(spec.shape):
                problems.append(f"{kind} {spec.name}: shape {dims} != contract {list(spec.shape)}")
    return problems


def check_graph(model: onnx.ModelProto, contract: GraphContract) -> None:
    """Run every check; raise GraphCheckError listing all problems."""
    problems = []
    try:
        onnx.checker.check_model(model, full_check=True)
    except onnx.checker.ValidationError as err:
        problems.append(f"onnx.checker: {str(err).splitlines()[0]}")
    problems += lint_operators(model)
    problems += check_io(model, contract)
    if problems:
        raise GraphCheckError(
            f"{contract.file} breaks {len(problems)} rule(s):\n  " + "\n  ".join(problems)
        )
