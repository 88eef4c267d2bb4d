"""pointocc: PointOcc (cylindrical tri-perspective view) in PyTorch, and its toolkit.

Importing this package does not import torch; `pointocc.model` does. The configs have one home,
`pointocc_runtime.config` (torch-free, as deployment needs them); the three names below are
that module's.
"""

__version__ = "0.2.0"

from pointocc_runtime.config import PRESETS, PointOccConfig, get_config

__all__ = ["PRESETS", "PointOccConfig", "__version__", "get_config"]
