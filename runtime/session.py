"""One onnxruntime session per graph, checked against the graph's contract."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnxruntime as ort

from .contract import GraphContract
from .model_dir import ModelDirError
from .providers import Placement, ProviderError, check_session, session_setup

ARENA_MODES = ("off", "keep", "shrink")


#: onnxruntime's type strings of the contract's dtypes.
ORT_TYPES = {"float32": "tensor(float)", "int64": "tensor(int64)"}


class GraphError(ModelDirError):
    """A graph file that cannot serve its contract; the message names the file and the fix."""


def check_io(session: ort.InferenceSession, contract: GraphContract, file: str) -> None:
    """The session's inputs and outputs must be the contract's: names in order, dtypes, and
    every static axis (a dynamic axis of the contract may be anything in the file)."""
    for side, specs, args in (
        ("inputs", contract.inputs, session.get_inputs()),
        ("outputs", contract.outputs, session.get_outputs()),
    ):
        got = [a.name for a in args]
        if got != [s.name for s in specs]:
            raise GraphError(
                f"{file}: {side} {got} differ from the manifest's {[s.name for s in specs]}; "
                "re-export the model directory"
            )
        for spec, arg in zip(specs, args):
            shape = list(arg.shape)
            static_ok = len(shape) == len(spec.shape) and all(
                not isinstance(want, int) or have == want for want, have in zip(spec.shape, shape)
            )
            if arg.type != ORT_TYPES.get(spec.dtype) or not static_ok:
                raise GraphError(
                    f"{file}: {side[:-1]} {spec.name} is {arg.type} {shape} in the file, the "
                    f"manifest declares {spec.dtype} {list(spec.shape)}: the graph belongs to "
                    "another model; re-export the model directory"
                )


class GraphSession:
    """A session for one graph, fed and read by the contract's names.

    Args:
        path: the .onnx file.
        contract: its contract from the manifest.
        threads: intra-op threads (None: onnxruntime's default, one per core); also the
            OpenVINO provider's inference threads.
        placement: the execution provider and precision (`providers`; default: cpu, fp32).
        arena: onnxruntime's CPU memory arena: "off", "keep" or "shrink" (released after each
            run).
    """

    def __init__(
        self,
        path: str | Path,
        contract: GraphContract,
        threads: int | None = None,
        placement: Placement | None = None,
        arena: str = "off",
    ):
        options = ort.SessionOptions()
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        options.inter_op_num_threads = 1
        # onnxruntime's CPU arena reuses memory instead of mapping fresh pages for every large
        # temporary (without it the same grid head took 2 s or 12 s in two processes, depending
        # on malloc's history, and a Gelu over 66M values 2-3x longer: page faults), but keeps
        # its peak reserved: "keep" for the heads, called hundreds of times per frame with tens
        # of MB; "shrink" (arena released at the end of each run) for the projector and the
        # backbone, whose peak would otherwise stay reserved beside the next stage's (5.3 GB
        # instead of 3.0 GB for the paper occupancy model with the arena kept everywhere; with
        # "shrink" `pointocc infer` peaks at 2.0-2.4 GB, and the backbone runs 8-9% faster than with
        # no arena).
        if arena not in ARENA_MODES:
            raise ValueError(f"arena must be one of {ARENA_MODES}, got {arena!r}")
        options.enable_cpu_mem_arena = arena != "off"
        self.run_options = ort.RunOptions()
        if arena == "shrink":
            self.run_options.add_run_config_entry("memory.enable_memory_arena_shrinkage", "cpu:0")
        if threads:
            options.intra_op_num_threads = threads
        # The graphs run one after another: idle threads must not spin between them.
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        self.contract = contract
        self.placement = placement or Placement()
        providers = session_setup(self.placement, options, threads)
        try:
            self.session = ort.InferenceSession(str(path), options, providers=providers)
        except Exception as err:  # onnxruntime's own exception types, one per status code
            if isinstance(err, ProviderError):
                raise
            reason = str(err).splitlines()[0] if str(err) else type(err).__name__
            raise GraphError(
                f"{Path(path).name}: onnxruntime could not load it ({reason}); the file is "
                "damaged or not this model's graph: re-export the model directory"
            ) from None
        check_session(self.session, self.placement, contract.name)
        check_io(self.session, contract, Path(path).name)

    def run(self, feed: dict[str, np.ndarray]) -> list[np.ndarray]:
        """Run with {input name: array}; returns the outputs in contract order."""
        return self.session.run(self.contract.output_names, feed, self.run_options)
