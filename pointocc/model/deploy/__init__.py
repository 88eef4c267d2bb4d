"""The deployed form of the model: the faithful modules rewritten exactly for inference.

The projector, backbone, head and grid_head graphs are exported from these modules, not from
the faithful ones (`PointOcc.graphs` builds them from a model's weights). They give the
faithful model's logits up to float rounding; each rewrite, its reason and its proof are in
docs/graphs.md. The files mirror the faithful model:

    deploy/projector.py  DeployProjector, DeployPointMLP   rewrites model/projector.py
    deploy/swin.py       deploy_swin and its modules       rewrites model/swin.py
    deploy/encoder.py    DeployEncoder                     rewrites TPVEncoder + the head's
                                                           first Linear (the backbone graph)
    deploy/head.py       PointHead, GridHead               rewrites model/head.py
    deploy/split.py      SplitPointMLP, SplitPlanes        the projector over chunks of points
                                                           (point_stats0..3, point_features, planes)
"""

from .encoder import DeployEncoder
from .head import FoldedDecoder, GridHead, PointHead, hw_matrix, run_grid_head, softplus, tap_sum
from .projector import DeployPointMLP, DeployProjector, padded_sum
from .split import SplitPlanes, SplitPointMLP, split_graphs
from .swin import (
    POINTWISE,
    BlockMerging,
    ConvFFN,
    ErfGELU,
    MatMulLinear,
    WindowOrderMSA,
    conv1x1,
    deploy_swin,
    window_order,
)

__all__ = [
    "POINTWISE",
    "BlockMerging",
    "ConvFFN",
    "DeployEncoder",
    "DeployPointMLP",
    "DeployProjector",
    "ErfGELU",
    "FoldedDecoder",
    "GridHead",
    "MatMulLinear",
    "PointHead",
    "SplitPlanes",
    "SplitPointMLP",
    "WindowOrderMSA",
    "conv1x1",
    "deploy_swin",
    "hw_matrix",
    "padded_sum",
    "run_grid_head",
    "softplus",
    "split_graphs",
    "tap_sum",
    "window_order",
]
