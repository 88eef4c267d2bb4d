"""pointocc_export: the PointOcc model as ONNX graphs (projector, backbone, head, and grid_head for
occupancy), exported from exact rewrites of the model, checked and measured against PyTorch."""

from .checks import GraphCheckError, check_graph, lint_operators
from .exporter import DEFAULT_OPSET, ExportError, export_model
from .graphs import export_graph
from .parity import MAX_REL, MIN_LABEL_AGREEMENT, compare, format_parity, parity

__all__ = [
    "DEFAULT_OPSET",
    "MAX_REL",
    "MIN_LABEL_AGREEMENT",
    "ExportError",
    "GraphCheckError",
    "check_graph",
    "compare",
    "export_graph",
    "export_model",
    "format_parity",
    "lint_operators",
    "parity",
]
