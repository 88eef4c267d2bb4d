"""The deployed PointOcc: numpy preprocessing, the onnxruntime graphs, occupancy labels.

pipeline = Pipeline.from_dir("model/")
labels = pipeline.segment(points)            # uint8 [N], classes 1..16
grid = pipeline.occupancy(points)            # uint8 [512, 512, 40], 0 = empty
pipeline.timings                             # ms per stage of the last call
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from .config import PLANES, PointOccConfig
from .contract import SPLIT_GRAPHS, GraphContract
from .labels import check_finite, expand, labels_from_logits
from .model_dir import ModelDir, ModelDirError, read_model_dir
from .placement import is_tuned, load_tuned
from .pooling import FIXED_TREE_POINTS
from .preprocess import (
    DEFAULT_BOUNDS,
    PointBounds,
    PreparedPoints,
    drop_invalid,
    pool_trees,
    prepare_points,
)
from .providers import graph_forms, resolve_placement, versions
from .sampling import GridChunk, GridTables, grid_chunks, grid_tables, point_tables
from .session import GraphSession
from .split import POINT_CHUNK, SPLIT_ABOVE, split_planes
from .upsample import grid_labels

#: onnxruntime memory arena per graph (see `GraphSession`).
ARENA = {
    "projector": "shrink",
    "backbone": "shrink",
    "head": "keep",
    "grid_head": "keep",
    # the split projector: called once per chunk, its arena kept (twice as fast as released)
    **dict.fromkeys(SPLIT_GRAPHS, "keep"),
    "planes": "shrink",
}


def check_point_chunk(point_chunk, model: ModelDir) -> int | None:
    """None (split above SPLIT_ABOVE points), 0 (never) or a chunk of at least 2 points, which
    needs the model directory's split graphs; anything else is refused with what was found."""
    whole_number = isinstance(point_chunk, int) and not isinstance(point_chunk, bool)
    if point_chunk is not None and (not whole_number or point_chunk < 0 or point_chunk == 1):
        raise ValueError(
            "point_chunk must be None (split above SPLIT_ABOVE points), 0 (never split) or "
            f"at least 2 points, got {point_chunk!r}"
        )
    if point_chunk and not model.split:
        raise ModelDirError(
            f"{model.path} has no split projector (exported by an earlier version), so "
            "point_chunk cannot be used; re-export the model"
        )
    return point_chunk


def split_chunk(point_chunk: int | None, model: ModelDir, points: int) -> int | None:
    """Points per chunk of the split projector for a sweep of `points` under `point_chunk`
    (`check_point_chunk`), or None: whole."""
    if point_chunk is not None:
        return point_chunk or None
    if points > SPLIT_ABOVE and model.split:
        return POINT_CHUNK
    return None


def check_threads(threads) -> int | None:
    """None (one per core) or a positive int; anything else is refused with what was found."""
    if threads is None:
        return None
    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
        raise ValueError(f"threads must be a positive int or None, got {threads!r}")
    return threads


def projector_feed(
    prepared: PreparedPoints, contract: GraphContract | None = None, workers: int | None = None
) -> dict[str, np.ndarray]:
    """The projector graph's inputs, in contract order; `contract` (the model's) is checked for
    a fixed-width last pooling level that a slot of this sweep overflows. The planes' pooling
    trees are built on up to `workers` threads (`preprocess.pool_trees`)."""
    trees = pool_trees(prepared, workers)
    feed = {"features": prepared.features}
    fixed = {s.name: s.shape[1] for s in contract.inputs if isinstance(s.shape[-1], int)} if (
        contract is not None
    ) else {}  # fmt: skip
    for p in PLANES:
        slots, tree = prepared.slots[p], trees[p]
        for i, level in enumerate(tree.levels, start=1):
            name = f"{p}_level{i}"
            if name in fixed and level.shape[1] != fixed[name]:
                raise ValueError(
                    f"a {p} pooling slot of this sweep holds more than "
                    f"{FIXED_TREE_POINTS:,} points, the most this model directory's projector "
                    "takes (an earlier export); re-export it with this version of pointocc, "
                    "whose projector takes any number"
                )
            feed[name] = level
        feed[f"{p}_rows"] = tree.rows
        feed[f"{p}_cells"] = slots.cells
    return feed


def padded(tables: dict[str, np.ndarray], rows: int) -> dict[str, np.ndarray]:
    """Tables of fewer than `rows` rows padded with copies of their first row (static graphs)."""
    n = len(next(iter(tables.values())))
    if n == rows:
        return tables
    return {k: np.concatenate([v, np.repeat(v[:1], rows - n, axis=0)]) for k, v in tables.items()}


class Pipeline:
    """The graphs of a model directory, run on raw LiDAR points."""

    def __init__(
        self,
        model: ModelDir,
        threads: int | None = None,
        provider: str | dict[str, str] | None = None,
        precision: str | None = None,
        bounds: PointBounds | None = DEFAULT_BOUNDS,
        drop_invalid: bool = False,
        point_chunk: int | None = None,
    ):
        """Args:
        model: a read model directory.
        threads: intra-op threads per graph (None: one per core).
        provider: where the graphs run, a placement spec (`providers`): "cpu" (default),
            "openvino" (its measured graphs on OpenVINO, the rest on cpu), "backbone=openvino",
            "*=openvino", {graph: provider}, or "tuned" (the placement `pointocc tune` measured
            on this machine, the model directory's placement.json) or a placement file's path.
        precision: "fp32" (default, exact), or "bf16" / "fp16" on the graphs whose provider runs
            it. The model directory's own precision (`pointocc export --precision`) is separate.
        bounds: points beyond these (or not finite) are refused (`preprocess.PointBounds`;
            None: finiteness only).
        drop_invalid: drop such points instead of refusing the sweep: `segment` gives them
            label 0, and `dropped` counts them after each call.
        point_chunk: run the projector as the split graphs over chunks of this many points
            (`split`: memory bounded whatever the sweep's size; needs a model directory with
            the split graphs, as exports of this version have); 0: every sweep whole; None:
            sweeps of more than SPLIT_ABOVE points in chunks of POINT_CHUNK where the directory
            has the split graphs, smaller ones whole.
        """
        self.point_chunk = check_point_chunk(point_chunk, model)
        self.model = model
        self.threads = check_threads(threads)
        self.config: PointOccConfig = model.config
        #: the placement file (`tune`) the placement came from, or None
        self.tuned_from: Path | None = None
        if is_tuned(provider):
            # each graph's precision is the file's; graphs it does not place stay cpu fp32
            provider, self.tuned_from = load_tuned(model, provider, precision)
            precision = None
        self.placement = resolve_placement(provider, precision, tuple(model.contracts))
        #: {graph: the other form it runs in (`contract.FORMS`)}; absent: its default form
        self.forms = graph_forms(self.placement, model.forms)
        # the split projector's sessions open on first use (`run_graph`)
        self.sessions = {
            name: self._open(name) for name in model.contracts if name not in SPLIT_GRAPHS
        }
        self.bounds = bounds
        self.drop_invalid = bool(drop_invalid)
        self.dropped = 0
        self.timings: dict[str, float] = {}
        #: Called with each stage's name as it starts (a progress display), or None.
        self.on_stage: Callable[[str], None] | None = None
        self._grid: GridTables | None = None
        self._grid_chunks: dict[int, list[GridChunk]] = {}

    def _open(self, name: str) -> GraphSession:
        contract = self.model.contracts[name]
        path = self.model.graph_path(name, self.forms.get(name))
        return GraphSession(path, contract, self.threads, self.placement[name], ARENA[name])

    def use_form(self, graph: str, form: str | None) -> None:
        """Run `graph` in another form of it from now on (None: its default form), on the same
        provider; the parity check proves every form this way."""
        self.model.graph_path(graph, form)  # refuses a form the directory lacks
        if form is None:
            self.forms.pop(graph, None)
        else:
            self.forms[graph] = form
        if graph in self.sessions:
            del self.sessions[graph]  # the old session goes before the new one loads
            self.sessions[graph] = self._open(graph)

    def run_graph(self, name: str, feed: dict[str, np.ndarray]) -> list[np.ndarray]:
        """Run one graph (its session opened on first use) on {input name: array}."""
        if name not in self.sessions:
            self.sessions[name] = self._open(name)
        return self.sessions[name].run(feed)

    @classmethod
    def from_dir(
        cls,
        path: str | Path,
        threads: int | None = None,
        provider: str | dict[str, str] | None = None,
        precision: str | None = None,
        verify: bool = True,
        **options,
    ) -> Pipeline:
        """Open a model directory (hashes checked unless verify=False); `options` are the
        remaining arguments of `Pipeline` (bounds, drop_invalid, point_chunk)."""
        return cls(read_model_dir(path, verify=verify), threads, provider, precision, **options)

    def describe(self) -> dict:
        """Where each graph runs and with what, for reports: {graph: {provider, precision}},
        the model directory's own precision, and the versions of onnxruntime and its plugins."""
        return {
            "graphs": {
                g: {"provider": p.provider, "precision": p.precision, "form": self.forms.get(g)}
                for g, p in self.placement.items()
            },
            "model_precision": self.model.precision,
            "exact": self.model.precision == "fp32"
            and all(p.exact for p in self.placement.values()),
            "versions": versions(self.placement),
            "placement_file": None if self.tuned_from is None else str(self.tuned_from),
        }

    def _fixed(self, graph: str) -> int | None:
        """Queries (head) or columns (grid_head) per call of a static head; None if dynamic."""
        spec = next(s for s in self.model.contracts[graph].inputs if s.name == "hw_index")
        rows = spec.shape[0]
        return rows if isinstance(rows, int) else None

    # -- stages --------------------------------------------------------------------------------

    def _timed(self, stage: str, fn):
        if self.on_stage is not None:
            self.on_stage(stage)
        t0 = time.perf_counter()
        out = fn()
        self.timings[stage] = self.timings.get(stage, 0.0) + (time.perf_counter() - t0) * 1e3
        return out

    def valid(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """(the points to run, bool [N] mask of them or None if all): with drop_invalid the
        invalid rows are split off and counted in `dropped`; otherwise `prepare` refuses them."""
        self.dropped = 0
        if not self.drop_invalid or not isinstance(points, np.ndarray) or points.ndim != 2:
            return points, None
        kept, keep = drop_invalid(points, self.bounds)
        self.dropped = int(len(points) - len(kept))
        return (kept, keep) if self.dropped else (points, None)

    def prepare(self, points: np.ndarray) -> PreparedPoints:
        return self._timed(
            "preprocess", lambda: prepare_points(points, self.config, self.bounds, self.threads)
        )

    def split_chunk(self, points: int) -> int | None:
        """Points per chunk of the split projector for a sweep of `points`, or None: whole."""
        return split_chunk(self.point_chunk, self.model, points)

    def project(self, prepared: PreparedPoints) -> list[np.ndarray]:
        """The projector's planes [hw, wd, dh], whole or split (`split_chunk`)."""
        chunk = self.split_chunk(prepared.num_points)
        if chunk is not None:
            return self._timed(
                "projector", lambda: split_planes(self.run_graph, prepared, self.config, chunk)
            )
        contract = self.model.contracts["projector"]
        feed = self._timed("preprocess", lambda: projector_feed(prepared, contract, self.threads))
        return self._timed("projector", lambda: self.sessions["projector"].run(feed))

    def tpv(self, prepared: PreparedPoints) -> dict[str, np.ndarray]:
        """Projector + backbone: the backbone's outputs by name (the hidden-wide TPV rows
        tpv_{hw,wd,dh}, (R_p, H) each, and for occupancy models the grid tables)."""
        return self.encode(self.project(prepared))

    def encode(self, planes: list[np.ndarray]) -> dict[str, np.ndarray]:
        """The backbone on the projector's planes [hw, wd, dh]: its outputs by name."""
        backbone = self.sessions["backbone"]
        out = self._timed("backbone", lambda: backbone.run(dict(zip(PLANES, planes))))
        return dict(zip(backbone.contract.output_names, out))

    def _feed(self, graph: str, tpv: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """The backbone outputs a head graph takes."""
        return {n: tpv[n] for n in self.model.contracts[graph].input_names if n in tpv}

    def _chunked(self, graph: str, tpv, tables_of, total: int, out: np.ndarray, chunk):
        """Run a head graph over `total` rows, `tables_of(a, b)` giving the sampling tables of
        rows a..b, into `out`. A static head takes exactly its fixed count per call: the last
        chunk is padded (with copies of its first row) and the padding's outputs are dropped."""
        session = self.sessions[graph]
        fixed = self._fixed(graph)
        step = fixed or chunk
        feed = self._feed(graph, tpv)

        def run_all():
            for a in range(0, total, step):
                tables = tables_of(a, min(a + step, total))
                n = len(tables["hw_index"])
                feed.update(padded(tables, fixed) if fixed else tables)
                out[a : a + n] = session.run(feed)[0][:n]
            return out

        return self._timed("head", run_all)

    def query(self, tpv: dict[str, np.ndarray], queries: np.ndarray, chunk: int | None = None):
        """Logits (Q, classes) for queries (Q, 3) in cell units, chunk by chunk."""
        out = np.empty((queries.shape[0], self.config.num_classes), np.float32)

        def tables(a: int, b: int) -> dict[str, np.ndarray]:
            return point_tables(queries[a:b], self.config)

        step = chunk or self.model.query_chunk
        return self._chunked("head", tpv, tables, queries.shape[0], out, step)

    @property
    def grid(self) -> GridTables:
        """The occupancy grid's sampling tables (computed on first use)."""
        if self._grid is None:
            self._grid = grid_tables(self.config)
        return self._grid

    def grid_chunks(self, chunk: int | None = None) -> list[GridChunk]:
        """The grid head's calls of `chunk` columns (default: the model's grid chunk; a static
        grid head's fixed count and rows), computed on first use per size."""
        shape = {s.name: s.shape for s in self.model.contracts["grid_head"].inputs}
        fixed = (shape["hw_table"][0], shape["side_table"][0])
        rows = fixed if all(isinstance(r, int) for r in fixed) else None
        step = self._fixed("grid_head") or chunk or self.model.grid_chunk
        if step not in self._grid_chunks:
            self._grid_chunks[step] = grid_chunks(self.grid, step, rows)
        return self._grid_chunks[step]

    def grid_logits(self, tpv: dict[str, np.ndarray], chunk: int | None = None) -> np.ndarray:
        """Coarse occupancy logits (classes, X, Y, Z) from the grid head, chunk by chunk."""
        if "grid_head" not in self.sessions:
            raise ValueError(f"{self.model.path} has no grid_head graph (a segmentation model)")
        nz, k = self.config.occ_coarse_size[2], self.config.num_classes
        out = np.empty((self.grid.num_columns, nz, k), np.float32)
        session, chunks = self.sessions["grid_head"], self.grid_chunks(chunk)
        tables = tpv["tpv_hw"], tpv["grid_table"]
        # every call gathers its table rows into the same two arrays (a little faster than
        # fresh arrays per call on the CPU provider, no different on OpenVINO)
        scratch = (
            np.empty((max(len(c.hw_rows) for c in chunks), tables[0].shape[1]), np.float32),
            np.empty((max(len(c.side_rows) for c in chunks), tables[1].shape[1]), np.float32),
        )

        def run_all():
            for c in chunks:
                feed = c.inputs(*tables, out=scratch)
                out[c.columns] = session.run(feed)[0][: len(c.columns)]
            return out

        self._timed("head", run_all)
        # (classes, X, Y, Z) as a view: the memory stays channel-last, as the upsampling wants it
        return out.reshape(*self.config.occ_coarse_size, k).transpose(3, 0, 1, 2)

    # -- tasks ---------------------------------------------------------------------------------

    def segment(self, points: np.ndarray, return_logits: bool = False):
        """Per-point labels uint8 [N] (1..16), and the logits (N, classes) if asked."""
        self.timings = {}
        run, keep = self.valid(points)
        prepared = self.prepare(run)
        logits = self.query(self.tpv(prepared), prepared.queries)
        labels = labels_from_logits(logits, "seg")
        if keep is not None:  # dropped points: label 0, logits NaN
            labels = expand(labels, keep, 0)
            logits = expand(logits, keep, np.nan) if return_logits else logits
        return (labels, logits) if return_logits else labels

    def occupancy_logits(self, points: np.ndarray) -> np.ndarray:
        """Coarse occupancy logits (classes, X/r, Y/r, Z/r), e.g. (17, 256, 256, 20)."""
        self.timings = {}
        return self.grid_logits(self.tpv(self.prepare(self.valid(points)[0])))

    def occupancy(self, points: np.ndarray, return_coarse: bool = False):
        """Occupancy labels uint8 (X, Y, Z), e.g. [512, 512, 40] with 0 = empty, streamed; and
        the coarse logits if asked. The "upsample" stage is the x2 upsampling and argmax, or
        the argmax alone where the head answers the full grid (occ_coarse_ratio 1)."""
        coarse = self.occupancy_logits(points)
        check_finite(coarse, "coarse voxels", axis=0)
        ratio = self.config.occ_coarse_ratio
        labels = self._timed("upsample", lambda: grid_labels(coarse, ratio))
        return (labels, coarse) if return_coarse else labels

    # -- streams -------------------------------------------------------------------------------

    def stream(self, sweeps, **options):
        """Answer every key sweep of a stream of sweeps (`stream.run_stream`: options, the
        merge, the overlap of consecutive frames); returns its `StreamReport`."""
        from .stream import run_stream

        return run_stream(self, sweeps, **options)
