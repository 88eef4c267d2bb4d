"""pointocc: PointOcc (cylindrical tri-perspective view) in PyTorch, and its toolkit.

Importing this package does not import torch; `pointocc.model` does.
"""

__version__ = "0.2.0"

from .config import PRESETS, PointOccConfig, get_config

__all__ = ["PRESETS", "PointOccConfig", "__version__", "get_config"]
