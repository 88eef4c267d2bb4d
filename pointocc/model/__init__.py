"""The PyTorch PointOcc model, one concept per file: projector, swin, neck, head, pointocc."""

from .head import GridSampling, TPVHead, upsample_tpv
from .neck import FPN
from .pointocc import (
    DEFAULT_QUERY_CHUNK,
    CheckpointError,
    PointOcc,
    TPVEncoder,
    load_checkpoint,
    occupancy_labels,
    projector_inputs,
    save_checkpoint,
    trilinear_slabs,
)
from .projector import Projector, group_max
from .swin import Swin, WeightsError, convert_imagenet_swin, load_imagenet_swin

__all__ = [
    "DEFAULT_QUERY_CHUNK",
    "FPN",
    "CheckpointError",
    "GridSampling",
    "PointOcc",
    "Projector",
    "Swin",
    "TPVEncoder",
    "TPVHead",
    "WeightsError",
    "convert_imagenet_swin",
    "group_max",
    "load_checkpoint",
    "load_imagenet_swin",
    "occupancy_labels",
    "projector_inputs",
    "save_checkpoint",
    "trilinear_slabs",
    "upsample_tpv",
]
