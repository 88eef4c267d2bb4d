"""The deployed PointOcc: numpy preprocessing, three onnxruntime graphs, streamed occupancy output.

pipeline = Pipeline.from_dir("model/")
labels = pipeline.segment(points)            # uint8 [N], classes 1..16
grid = pipeline.occupancy(points)            # uint8 [512, 512, 40], 0 = empty
pipeline.timings                             # ms per stage of the last call
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from .config import PLANES, PointOccConfig
from .contract import GraphContract
from .model_dir import ModelDir, read_model_dir
from .preprocess import PreparedPoints, occupancy_queries, prepare_points
from .session import GraphSession
from .upsample import occupancy_argmax


def labels_from_logits(logits: np.ndarray, task: str) -> np.ndarray:
    """(Q, classes) logits -> uint8 labels. Segmentation never predicts class 0 (noise), as the
    nuScenes-lidarseg benchmark requires labels 1..16; occupancy keeps 0 = empty."""
    if task == "seg":
        return (logits[:, 1:].argmax(axis=1) + 1).astype(np.uint8)
    return logits.argmax(axis=1).astype(np.uint8)


def projector_feed(prepared: PreparedPoints) -> dict[str, np.ndarray]:
    feed = {"features": prepared.features}
    for p in PLANES:
        feed[f"{p}_slot"] = prepared.slots[p].point_slot
        feed[f"{p}_cells"] = prepared.slots[p].cells
    return feed


class Pipeline:
    """The three graphs of a model directory, run on raw LiDAR points."""

    def __init__(
        self, model: ModelDir, threads: int | None = None, providers: list[str] | None = None
    ):
        self.model = model
        self.config: PointOccConfig = model.config
        self.sessions = {
            name: GraphSession(model.graph_path(name), contract, threads, providers)
            for name, contract in model.contracts.items()
        }
        self.timings: dict[str, float] = {}
        self._occ_queries: np.ndarray | None = None

    @classmethod
    def from_dir(
        cls,
        path: str | Path,
        threads: int | None = None,
        providers: list[str] | None = None,
        verify: bool = True,
    ) -> Pipeline:
        """Open a model directory (hashes checked unless verify=False)."""
        return cls(read_model_dir(path, verify=verify), threads, providers)

    @property
    def head_contract(self) -> GraphContract:
        return self.model.contracts["head"]

    # -- stages --------------------------------------------------------------------------------

    def _timed(self, stage: str, fn):
        t0 = time.perf_counter()
        out = fn()
        self.timings[stage] = self.timings.get(stage, 0.0) + (time.perf_counter() - t0) * 1e3
        return out

    def prepare(self, points: np.ndarray) -> PreparedPoints:
        return self._timed("preprocess", lambda: prepare_points(points, self.config))

    def tpv(self, prepared: PreparedPoints) -> list[np.ndarray]:
        """Projector + backbone: the three upsampled TPV planes, (1, F, U, V) each."""
        planes = self._timed(
            "projector", lambda: self.sessions["projector"].run(projector_feed(prepared))
        )
        feed = dict(zip(PLANES, planes))
        return self._timed("backbone", lambda: self.sessions["backbone"].run(feed))

    def query(self, tpv: list[np.ndarray], queries: np.ndarray, chunk: int | None = None):
        """Logits (Q, classes) for queries (Q, 3) in cell units, chunk by chunk.

        With a static head every call takes exactly its fixed Q: the last chunk is padded (with
        copies of its first query) and the padding's logits are dropped.
        """
        head = self.sessions["head"]
        fixed = self.head_contract.inputs[-1].shape[0]
        step = fixed if isinstance(fixed, int) else (chunk or self.model.query_chunk)
        feed = {f"tpv_{p}": x for p, x in zip(PLANES, tpv)}
        out = np.empty((queries.shape[0], self.config.num_classes), np.float32)

        def run_all():
            for a in range(0, queries.shape[0], step):
                q = queries[a : a + step]
                n = q.shape[0]
                if isinstance(fixed, int) and n < fixed:
                    q = np.concatenate([q, np.repeat(q[:1], fixed - n, axis=0)])
                feed["queries"] = np.ascontiguousarray(q, dtype=np.float32)
                out[a : a + n] = head.run(feed)[0][:n]
            return out

        return self._timed("head", run_all)

    # -- tasks ---------------------------------------------------------------------------------

    def segment(self, points: np.ndarray, return_logits: bool = False):
        """Per-point labels uint8 [N] (1..16), and the logits (N, classes) if asked."""
        self.timings = {}
        prepared = self.prepare(points)
        logits = self.query(self.tpv(prepared), prepared.queries)
        labels = labels_from_logits(logits, "seg")
        return (labels, logits) if return_logits else labels

    def occupancy_logits(self, points: np.ndarray) -> np.ndarray:
        """Coarse occupancy logits (classes, X/r, Y/r, Z/r), e.g. (17, 256, 256, 20)."""
        self.timings = {}
        if self._occ_queries is None:
            self._occ_queries = occupancy_queries(self.config)
        tpv = self.tpv(self.prepare(points))
        logits = self.query(tpv, self._occ_queries)  # (Q, classes)
        return logits.T.reshape(self.config.num_classes, *self.config.occ_coarse_size)

    def occupancy(self, points: np.ndarray, return_coarse: bool = False, slab: int = 8):
        """Occupancy labels uint8 (X, Y, Z), e.g. [512, 512, 40] with 0 = empty, streamed; and
        the coarse logits if asked."""
        if self.config.occ_coarse_ratio != 2:
            raise ValueError("the streamed upsampling supports occ_coarse_ratio = 2 only")
        coarse = self.occupancy_logits(points)
        labels = self._timed("upsample", lambda: occupancy_argmax(coarse, slab))
        return (labels, coarse) if return_coarse else labels
