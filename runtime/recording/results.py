"""A stream's answers on a recording as one results MCAP: `on_frame` for `Pipeline.stream`.

    recording = open_recording("drive.mcap")
    with RecordingResults("out.mcap", recording, pipeline.config, model="models/occ") as out:
        pipeline.stream(recording, on_frame=out)

Per key frame, at the cloud's stamp and in its frame: the key sweep's points with their labels
(segmentation: the labels themselves; occupancy: the label of the voxel each point falls in, 0
outside the grid) and, for occupancy, the occupied voxels as a CUBE_LIST; the recording's /tf
and /tf_static copied in time order (static ones first, latched). The file appears only when the
`with` block ends without an exception (`mcap_out.ResultsWriter`).
"""

from __future__ import annotations

import json

import numpy as np

from ..formats import occupied_voxels
from .mcap_out import ResultsWriter


def labels_at_points(points: np.ndarray, grid: np.ndarray, occ_range) -> np.ndarray:
    """The grid's label at each point (0 outside the grid): uint8 [N] of points [N, >= 3]."""
    lo = np.asarray(occ_range[:3], np.float64)
    step = (np.asarray(occ_range[3:], np.float64) - lo) / np.asarray(grid.shape)
    index = np.floor((points[:, :3].astype(np.float64) - lo) / step).astype(np.int64)
    inside = ((index >= 0) & (index < np.asarray(grid.shape))).all(axis=1)
    out = np.zeros(len(points), np.uint8)
    out[inside] = grid[tuple(index[inside].T)]
    return out


class RecordingResults:
    """on_frame for a stream over `recording` (see the module docstring); a context manager.

    Args:
        path: the .mcap to write.
        recording: the `Recording` streamed (its transforms are copied, its reading choices
            recorded in the metadata).
        config: the model's config (classes, colours, task, occupancy grid).
        model, version: recorded in the metadata.
    """

    def __init__(self, path, recording, config, model: str = "", version: str = ""):
        self.config, self.recording = config, recording
        self.tf = list(recording.tf_messages)
        self.next_tf = 0
        metadata = {
            "pointocc": version, "model": str(model), "config": config.name,
            "task": config.task, "recording": str(recording.path), "topic": recording.topic,
            "reading": json.dumps(recording.describe()),
        }  # fmt: skip
        self.writer = ResultsWriter(
            path, class_names=config.class_names, class_colours=config.class_colours,
            metadata=metadata,
        )  # fmt: skip
        size = (np.asarray(config.occ_range[3:]) - np.asarray(config.occ_range[:3])) / np.asarray(
            config.occ_size
        )
        self.voxel_size = tuple(float(v) for v in size)
        self.frames = 0

    def __enter__(self) -> RecordingResults:
        for log_time, edges, static in self.tf:  # latched: first in the file
            if static:
                self.writer.transforms(log_time, edges, static=True)
        return self

    def __exit__(self, *exc) -> None:
        if exc[0] is None:
            self._transforms_until(None)
        self.writer.__exit__(*exc)

    def _transforms_until(self, stamp_ns: int | None) -> None:
        while self.next_tf < len(self.tf):
            log_time, edges, static = self.tf[self.next_tf]
            if stamp_ns is not None and log_time > stamp_ns:
                return
            if not static:
                self.writer.transforms(log_time, edges, static=False)
            self.next_tf += 1

    def __call__(self, frame) -> None:
        sweep = frame.sweep
        self._transforms_until(sweep.stamp_ns)
        points = sweep.points
        if self.config.task == "seg":
            labels = frame.labels[: frame.num_key_points]
        else:
            labels = labels_at_points(points, frame.labels, self.config.occ_range)
        self.writer.cloud(sweep.stamp_ns, sweep.frame_id, points, labels)
        if self.config.task == "occ":
            centres, ids = occupied_voxels(frame.labels, self.config.occ_range)
            self.writer.voxels(sweep.stamp_ns, sweep.frame_id, centres, ids, self.voxel_size)
        self.frames += 1
