"""The contract of each deployment graph, declared once: names, dtypes and shapes of every input
and output, and which axes are dynamic. The exporter builds its dummy inputs and dynamic axes
from it, checks what it wrote against it, records it in the manifest; the runtime checks the
sessions it opens against it, and the tests use it too.

Graphs (R_p = rows of plane p after the neck, U/2 * V/2; H = the head's hidden width):
    projector  features [N, 10] f32; per plane {p}_level1..{p}_level7 [T_pl, 4] i64 and
               {p}_level8 [T_p8, A_p] i64 (the pooling tree; A_p = 4 unless a slot holds more
               than 4^8 points), {p}_rows [M_p, K] i64, {p}_cells [M_p] i64
               -> hw [1, C, rho, phi], wd [1, C, phi, z], dh [1, C, z, rho]      (N, T, M dynamic)
    backbone   hw, wd, dh -> tpv_hw [R_hw, H], tpv_wd [R_wd, H], tpv_dh [R_dh, H], and for
               occupancy models grid_table [phi + rho, Z * H]                     (static)
    head       tpv_*, {p}_index [Q, T_p] i64, {p}_weight [Q, T_p] f32 -> logits [Q, classes]
               (Q dynamic, or fixed to the query chunk in the static variant)
    grid_head  occupancy models only, per call of G columns of the coarse grid: the rows of the
               frame's tables they read, hw_table [R_hw, H] (of tpv_hw) and side_table
               [R, Z * H] (of grid_table); hw_index / hw_weight [G, 9] (positions in hw_table),
               side_matrix [G, R] f32 (their side taps over side_table)
               -> logits [G, Z, classes]   (G, R_hw, R dynamic, or fixed in the static variant)
    head.native, grid_head.native: the same contracts, softplus as one ONNX operator (`FORMS`)

The split projector (`SPLIT_GRAPHS`: the projector's function over chunks of n points, for sweeps
too large to hold at once; `pointocc_runtime.split`):
    point_stats{l}  features [n, 10], mean{i} / var{i} [C_i] for each batch norm i < l of the
                    point MLP (C_i = NORM_WIDTHS) -> chunk_mean, chunk_m2 [C_l]        (n dynamic)
    point_features  features [n, 10], mean{i} / var{i} of all 4 -> point_features [n, C]
    planes          {p}_grouped [M_p, K * C] f32, {p}_cells [M_p] i64 -> hw, wd, dh  (M dynamic)
"""

from __future__ import annotations

from dataclasses import dataclass

from .config import PLANE_AXES, PLANES, PointOccConfig
from .pooling import ARITY, POOL_DEPTH
from .sampling import row_bounds, tap_count

#: The graphs a model directory must hold; occupancy models have all four, segmentation models
#: no grid_head (`graph_names`).
GRAPHS = ("projector", "backbone", "head", "grid_head")
#: The split projector's graphs, written by every export and optional when reading (earlier
#: directories run every sweep through the whole-sweep projector).
#: Widths of the point MLP's batch norms: the input's 10 features, then after its Linear 64,
#: 128 and 256 (`pointocc.model.projector.point_mlp`).
NORM_WIDTHS = (10, 64, 128, 256)
SPLIT_GRAPHS = (
    *(f"point_stats{i}" for i in range(len(NORM_WIDTHS))),
    "point_features",
    "planes",
)
FILES = {g: f"{g}.onnx" for g in GRAPHS + SPLIT_GRAPHS}
#: Other forms of a graph, each the same contract and function in another file: the heads'
#: "native" form computes softplus as one ONNX Softplus instead of relu(x) - log(sigmoid(|x|))
#: (`pointocc.model.deploy.head.SOFTPLUS_FORMS`). Which form runs where is measured per provider
#: (`providers.FORM`); directories exported before forms existed hold the default form only.
FORMS: dict[str, tuple[str, ...]] = {"head": ("native",), "grid_head": ("native",)}


def form_pairs(config: PointOccConfig) -> list[tuple[str, str]]:
    """(graph, form) of every other form a model of this config exports, in export order."""
    return [(g, f) for g in graph_names(config) for f in FORMS.get(g, ())]


def form_key(graph: str, form: str | None) -> str:
    """The name of a graph's form ("grid_head.native"; the graph's own name for its default)."""
    return f"{graph}.{form}" if form else graph


def form_file(graph: str, form: str | None) -> str:
    """The file of a graph's form: "grid_head.native.onnx" (the default form: FILES)."""
    return f"{form_key(graph, form)}.onnx" if form else FILES[graph]


Shape = tuple[int | str, ...]

#: Queries per head call, in PyTorch and in the runtime: the deployed head gathers 27 rows of
#: `hidden` floats per query (40 KB at the paper's widths), so a call's temporaries stay in cache
#: while the per-call overhead stays invisible.
DEFAULT_CHUNK = 4096
#: Columns of the coarse occupancy grid per grid_head call (x Z queries; 5,120 for
#: OpenOccupancy): fastest of 32..2048 measured on the paper model (temporaries of about
#: 5 x G x Z x H floats, 40 MB, stay in the last-level cache).
DEFAULT_GRID_CHUNK = 256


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


def graph_names(config: PointOccConfig) -> tuple[str, ...]:
    return GRAPHS if config.task == "occ" else GRAPHS[:3]


def contracts(
    config: PointOccConfig,
    static_chunk: int | None = None,
    static_grid_chunk: int | None = None,
    wide_last: bool = True,
) -> dict[str, GraphContract]:
    """The graph contracts of a config.

    Args:
        config: the model config.
        static_chunk: if given, the head takes exactly this many queries per call (the static
            variant; the runtime pads the last chunk); else Q is dynamic.
        static_grid_chunk: the same for the grid head's columns.
        wide_last: the projector's last pooling level has a dynamic width (today's exports);
            False gives the fixed width ARITY of earlier exports of format 3, which pool at
            most ARITY ** POOL_DEPTH points per slot.
    """
    c, hidden, k = config.point_channels, config.head_hidden, config.groups
    plane = {p: config.plane_shape(p) for p in PLANES}
    proj_in = [TensorSpec("features", "float32", ("N", 10))]
    for p in PLANES:
        proj_in += [
            TensorSpec(f"{p}_level{i}", "int64", (f"T_{p}{i}", ARITY)) for i in range(1, POOL_DEPTH)
        ]
        # the last level is as wide as its fullest slot needs (`pooling.pool_tree`)
        last = f"A_{p}" if wide_last else ARITY
        proj_in.append(TensorSpec(f"{p}_level{POOL_DEPTH}", "int64", (f"T_{p}{POOL_DEPTH}", last)))
        proj_in += [
            TensorSpec(f"{p}_rows", "int64", (f"M_{p}", k)),
            TensorSpec(f"{p}_cells", "int64", (f"M_{p}",)),
        ]
    planes = tuple(TensorSpec(p, "float32", (1, c, *plane[p])) for p in PLANES)
    tpv = tuple(
        TensorSpec(f"tpv_{p}", "float32", (config.tpv_shape(p)[0] * config.tpv_shape(p)[1], hidden))
        for p in PLANES
    )
    q: int | str = static_chunk if static_chunk else "Q"
    taps = []
    for p in PLANES:
        a, b, _ = PLANE_AXES[p]
        t = tap_count(config.grid_size[a]) * tap_count(config.grid_size[b])
        taps += [
            TensorSpec(f"{p}_index", "int64", (q, t)),
            TensorSpec(f"{p}_weight", "float32", (q, t)),
        ]
    n_rho, n_phi, _ = config.grid_size
    z = config.occ_coarse_size[2]
    grid = (TensorSpec("grid_table", "float32", (n_phi + n_rho, z * hidden)),)
    occ = config.task == "occ"
    out = {
        "projector": GraphContract("projector", tuple(proj_in), planes),
        "backbone": GraphContract("backbone", planes, tpv + (grid if occ else ())),
        "head": GraphContract(
            "head",
            tpv + tuple(taps),
            (TensorSpec("logits", "float32", (q, config.num_classes)),),
        ),
    }
    if occ:
        g: int | str = static_grid_chunk if static_grid_chunk else "G"
        r_hw, r = row_bounds(config, g) if isinstance(g, int) else ("R_hw", "R")
        t = tap_count(n_rho) * tap_count(n_phi)
        columns = [
            TensorSpec("hw_table", "float32", (r_hw, hidden)),
            TensorSpec("side_table", "float32", (r, z * hidden)),
            TensorSpec("hw_index", "int64", (g, t)),
            TensorSpec("hw_weight", "float32", (g, t)),
            TensorSpec("side_matrix", "float32", (g, r)),
        ]
        out["grid_head"] = GraphContract(
            "grid_head",
            tuple(columns),
            (TensorSpec("logits", "float32", (g, z, config.num_classes)),),
        )
    return {**out, **split_contracts(config, planes)}


def split_contracts(
    config: PointOccConfig, planes: tuple[TensorSpec, ...]
) -> dict[str, GraphContract]:
    """The split projector's contracts; `planes` the projector's outputs."""
    c, k = config.point_channels, config.groups
    features = TensorSpec("features", "float32", ("n", 10))
    stats = [
        (TensorSpec(f"mean{i}", "float32", (w,)), TensorSpec(f"var{i}", "float32", (w,)))
        for i, w in enumerate(NORM_WIDTHS)
    ]
    out = {}
    for i, w in enumerate(NORM_WIDTHS):
        before = tuple(spec for pair in stats[:i] for spec in pair)
        moments = tuple(TensorSpec(f"chunk_{kind}", "float32", (w,)) for kind in ("mean", "m2"))
        out[f"point_stats{i}"] = GraphContract(f"point_stats{i}", (features, *before), moments)
    every = tuple(spec for pair in stats for spec in pair)
    pooled = []
    for p in PLANES:
        pooled += [
            TensorSpec(f"{p}_grouped", "float32", (f"M_{p}", k * c)),
            TensorSpec(f"{p}_cells", "int64", (f"M_{p}",)),
        ]
    return {
        **out,
        "point_features": GraphContract(
            "point_features",
            (features, *every),
            (TensorSpec("point_features", "float32", ("n", c)),),
        ),
        "planes": GraphContract("planes", tuple(pooled), planes),
    }
