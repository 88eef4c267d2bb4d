"""The model configs. They live in `pointocc_runtime.config` (torch-free, needed by deployment);
this module re-exports them for the PyTorch side."""

from pointocc_runtime.config import (
    NUSCENES16_CLASSES,
    PLANE_AXES,
    PLANES,
    POOLING,
    PRESETS,
    ConfigError,
    PointOccConfig,
    PoolingMismatchError,
    get_config,
)

__all__ = [
    "NUSCENES16_CLASSES",
    "PLANE_AXES",
    "PLANES",
    "PRESETS",
    "ConfigError",
    "PointOccConfig",
    "get_config",
    "POOLING",
    "PoolingMismatchError",
]
