"""Export one module of the model as one ONNX graph, exactly as it is (torch.export + onnxscript).

The dynamic axes come from the graph's contract; one `torch.export.Dim` per axis name, so axes that
share a name (the point count N of the features and of every slot array) share a symbol.
"""

from __future__ import annotations

import contextlib
import io
import logging
import warnings

import onnx
import torch
from onnxscript import opset18 as op
from torch import Tensor, nn

from pointocc_runtime.contract import GraphContract

#: Smallest legal value per dynamic axis: batch-statistics BatchNorm needs 2 points (a sweep's N,
#: a chunk's n); torch.export would specialise an axis whose example size is 0 or 1.
MIN_SIZE = {"N": 2, "n": 2}


def dynamic_shapes(contract: GraphContract) -> tuple[tuple[dict[int, object], ...]]:
    """Per input, {axis: Dim}, packed for `Flat`'s single *inputs parameter."""
    dims = {
        name: torch.export.Dim(name, min=MIN_SIZE.get(name, 1)) for name in contract.dynamic_axes
    }
    return (
        tuple(
            {axis: dims[d] for axis, d in enumerate(spec.shape) if isinstance(d, str)}
            for spec in contract.inputs
        ),
    )


def bare_softplus(x, beta: float = 1.0, threshold: float = 20.0):
    """aten.softplus as one ONNX Softplus: torch's threshold (x itself above 20) is dropped, the
    two differ there by under 2e-9 relative; torch's own lowering adds a Greater and a Where,
    two more passes over every value (the heads' "native" form; OpenVINO 0.5 s slower on the
    occ grid head with them)."""
    if beta != 1.0:
        raise NotImplementedError(f"softplus with beta {beta} (the graphs use beta 1)")
    return op.Softplus(x)


#: The exporter's translations of aten operators that differ from torch.onnx's own.
TRANSLATIONS = {torch.ops.aten.softplus.default: bare_softplus}


class Flat(nn.Module):
    """module(*inputs) behind one variadic signature, so every graph declares its dynamic axes
    the same way (a graph like the projector takes a variable number of inputs)."""

    def __init__(self, module: nn.Module):
        super().__init__()
        self.module = module

    def forward(self, *inputs: Tensor):
        return self.module(*inputs)


def export_graph(
    module: nn.Module,
    contract: GraphContract,
    example: list[Tensor],
    opset: int,
    metadata: dict[str, str],
) -> onnx.ModelProto:
    """Export `module(*example)` under the contract's names and dynamic axes.

    Returns:
        The ONNX model, with `metadata` in its metadata_props (not yet checked or saved).
    """
    module.eval()
    quiet = io.StringIO()
    logging.getLogger("torch.onnx").setLevel(logging.ERROR)
    with (
        torch.no_grad(),
        contextlib.redirect_stdout(quiet),
        warnings.catch_warnings(),
    ):
        # Only the two warnings every export raises are silenced; anything else is shown.
        # Inputs that share a contract axis name share one Dim, which the exporter reports
        # once per extra input ("The axis name: N will not be used ...").
        warnings.filterwarnings(
            "ignore", message=r"# The axis name: .* will not be used", category=UserWarning
        )
        # torch.export's own use of a pytree API that torch 2.13 deprecates.
        warnings.filterwarnings(
            "ignore", message=r"`isinstance\(treespec, LeafSpec\)` is deprecated",
            category=FutureWarning,
        )  # fmt: skip
        program = torch.onnx.export(
            Flat(module).eval(),
            tuple(example),
            dynamo=True,
            opset_version=opset,
            input_names=contract.input_names,
            output_names=contract.output_names,
            dynamic_shapes=dynamic_shapes(contract) if contract.dynamic_axes else None,
            optimize=True,
            verbose=False,
            custom_translation_table=TRANSLATIONS,
        )
    model = program.model_proto
    del model.metadata_props[:]
    for key, value in metadata.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    return model
