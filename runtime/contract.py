"""The contract of each deployment graph, declared once: names, dtypes and shapes of every input
and output, and which axes are dynamic. The exporter builds its dummy inputs and dynamic axes
from it, checks what it wrote against it, records it in the manifest; the runtime checks the
sessions it opens against it, and the tests use it too.

Graphs:
    projector  features [N, 10] f32, {hw,wd,dh}_slot [N] i64, {hw,wd,dh}_cells [M_p] i64
               -> hw [1, C, rho, phi], wd [1, C, phi, z], dh [1, C, z, rho]      (N, M_p dynamic)
    backbone   hw, wd, dh -> tpv_hw [1, F, rho, phi], tpv_wd [1, F, phi, z], tpv_dh [1, F, z, rho]
               (static: the planes are upsampled to the partition inside)
    head       tpv_hw, tpv_wd, tpv_dh, queries [Q, 3] f32 -> logits [Q, classes]
               (Q dynamic, or fixed to the query chunk in the static variant)
"""

from __future__ import annotations

from dataclasses import dataclass

from .config import PLANES, PointOccConfig

GRAPHS = ("projector", "backbone", "head")
FILES = {g: f"{g}.onnx" for g in GRAPHS}

Shape = tuple[int | str, ...]

#: Queries per head call, in PyTorch and in the runtime: bounds the head's peak memory (about
#: 1.5 KB a query at the paper's widths) without making the per-call overhead visible.
DEFAULT_CHUNK = 65_536


@dataclass(frozen=True)
class TensorSpec:
    name: str
    dtype: str  # numpy dtype name: "float32" or "int64"
    shape: Shape  # ints are static, strings name a dynamic axis

    def to_dict(self) -> dict:
        return {"name": self.name, "dtype": self.dtype, "shape": list(self.shape)}

    @classmethod
    def from_dict(cls, d: dict) -> TensorSpec:
        return cls(d["name"], d["dtype"], tuple(d["shape"]))


@dataclass(frozen=True)
class GraphContract:
    name: str
    inputs: tuple[TensorSpec, ...]
    outputs: tuple[TensorSpec, ...]

    @property
    def file(self) -> str:
        return FILES[self.name]

    @property
    def dynamic_axes(self) -> tuple[str, ...]:
        """Names of the dynamic axes, in order of first appearance."""
        seen: list[str] = []
        for spec in self.inputs + self.outputs:
            for d in spec.shape:
                if isinstance(d, str) and d not in seen:
                    seen.append(d)
        return tuple(seen)

    @property
    def input_names(self) -> list[str]:
        return [s.name for s in self.inputs]

    @property
    def output_names(self) -> list[str]:
        return [s.name for s in self.outputs]

    def to_dict(self) -> dict:
        return {
            "file": self.file,
            "inputs": [s.to_dict() for s in self.inputs],
            "outputs": [s.to_dict() for s in self.outputs],
        }


def contracts(config: PointOccConfig, static_chunk: int | None = None) -> dict[str, GraphContract]:
    """The three graph contracts of a config.

    Args:
        config: the model config.
        static_chunk: if given, the head takes exactly this many queries per call (the static
            variant; the runtime pads the last chunk); else Q is dynamic.
    """
    c, f = config.point_channels, config.neck_channels
    plane = {p: config.plane_shape(p) for p in PLANES}
    proj_in = [TensorSpec("features", "float32", ("N", 10))]
    for p in PLANES:
        proj_in += [
            TensorSpec(f"{p}_slot", "int64", ("N",)),
            TensorSpec(f"{p}_cells", "int64", (f"M_{p}",)),
        ]
    planes = tuple(TensorSpec(p, "float32", (1, c, *plane[p])) for p in PLANES)
    tpv = tuple(TensorSpec(f"tpv_{p}", "float32", (1, f, *plane[p])) for p in PLANES)
    q: int | str = static_chunk if static_chunk else "Q"
    return {
        "projector": GraphContract("projector", tuple(proj_in), planes),
        "backbone": GraphContract("backbone", planes, tpv),
        "head": GraphContract(
            "head",
            tpv + (TensorSpec("queries", "float32", (q, 3)),),
            (TensorSpec("logits", "float32", (q, config.num_classes)),),
        ),
    }
