"""Timing of one PyTorch eager frame, for `pointocc bench --torch`."""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
import torch

from pointocc.model import PointOcc, occupancy_labels


def torch_frame_timer(model: PointOcc, points: np.ndarray) -> Callable[[], float]:
    """A callable that runs one whole frame in PyTorch eager (preprocessing included, like the
    ONNX pipeline) and returns its wall time in ms."""
    model.eval()

    def frame() -> float:
        t0 = time.perf_counter()
        with torch.no_grad():
            out = model(points)
            if model.config.task == "occ":
                occupancy_labels(out, model.config.occ_coarse_ratio)
        return (time.perf_counter() - t0) * 1e3

    return frame
