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
    "PlaneSlots",
    "PointOccConfig",
    "PointsError",
    "PreparedPoints",
    "check_points",
    "drop_non_finite",
    "get_config",
    "occupancy_queries",
    "prepare_points",
    "toy_sweep",
]
