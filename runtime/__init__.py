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
    PlaneSlots,
    PointsError,
    PreparedPoints,
    check_points,
    drop_non_finite,
    occupancy_queries,
    prepare_points,
)
from .synthetic import toy_sweep

__all__ = [
    "NUSCENES16_CLASSES",
    "PLANES",
    "PRESETS",
    "ConfigError",
    "ModelDirError",
    "Pipeline",
    "PlaneSlots",
    "PointOccConfig",
    "PointsError",
    "PreparedPoints",
    "check_points",
    "drop_non_finite",
    "get_config",
    "occupancy_queries",
    "prepare_points",
    "read_model_dir",
    "read_points",
    "save_labels",
    "toy_sweep",
]
