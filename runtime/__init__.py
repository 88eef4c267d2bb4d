"""pointocc_runtime: PointOcc inference with numpy and onnxruntime only (never torch).

The preprocessing here is the single source of truth for point features, cell indices and
scatter slots; the PyTorch model calls the same functions.
"""

from .config import (
    NUSCENES16_CLASSES,
    PLANES,
    PRESETS,
    ConfigError,
    PointOccConfig,
    get_config,
)
from .io import read_points, save_labels
from .model_dir import ModelDirError, read_model_dir
from .pipeline import Pipeline
from .preprocess import (
    DEFAULT_BOUNDS,
    PlaneSlots,
    PointBounds,
    PointsError,
    PreparedPoints,
    check_points,
    drop_invalid,
    drop_non_finite,
    occupancy_queries,
    prepare_points,
)
from .recording.bag import open_recording
from .recording.fields import ColumnMap
from .stream import StreamReport, generated_sequence, open_sequence
from .sweeps import StampedSweep, SweepBuffer, SweepError, merge_sweeps
from .synthetic import toy_sweep

__all__ = [
    "DEFAULT_BOUNDS",
    "PointBounds",
    "drop_invalid",
    "NUSCENES16_CLASSES",
    "PLANES",
    "PRESETS",
    "ColumnMap",
    "ConfigError",
    "ModelDirError",
    "Pipeline",
    "PlaneSlots",
    "PointOccConfig",
    "PointsError",
    "PreparedPoints",
    "StampedSweep",
    "StreamReport",
    "SweepBuffer",
    "SweepError",
    "check_points",
    "drop_non_finite",
    "generated_sequence",
    "get_config",
    "merge_sweeps",
    "occupancy_queries",
    "open_recording",
    "open_sequence",
    "prepare_points",
    "read_model_dir",
    "read_points",
    "save_labels",
    "toy_sweep",
]
