"""PointOcc: projector -> shared Swin-T + FPN on each plane -> TPV head.

The faithful model is three stages (trained, and the reference of every parity check):
    projector  Projector   (features, slots)        -> hw (1, C, rho, phi), wd (1, C, phi, z),
                                                       dh (1, C, z, rho)
    backbone   TPVEncoder  (hw, wd, dh)             -> the TPV planes, upsampled x2 to the
                                                       partition: (1, F, rho, phi), ...
    head       TPVHead     (hw, wd, dh, queries)    -> logits (Q, num_classes)
None of them is exported: the ONNX graphs are exported from their exact rewrites in
`pointocc.model.deploy`, which `PointOcc.graphs` builds from one copy of these modules' weights
(docs/graphs.md). Top-level
attribute names are the original's (lidar_tokenizer, lidar_backbone, lidar_neck, tpv_aggregator), so
its checkpoints load with strict=True.
"""

from __future__ import annotations

import copy
import os
import tempfile
import warnings
from collections.abc import Iterator, Mapping

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from pointocc_runtime.config import PLANES, PointOccConfig
from pointocc_runtime.contract import DEFAULT_CHUNK, form_key, form_pairs
from pointocc_runtime.preprocess import PreparedPoints, occupancy_queries, prepare_points

from .deploy import DeployEncoder, DeployProjector, GridHead, PointHead, split_graphs
from .head import TPVHead, upsample_tpv
from .neck import FPN
from .projector import Projector
from .swin import Swin

#: Queries per head call (the same default as the runtime's).
DEFAULT_QUERY_CHUNK = DEFAULT_CHUNK


class CheckpointError(ValueError):
    """A checkpoint that does not fit the model; the message says which keys and how to fix it."""


class TPVEncoder(nn.Module):
    """The faithful backbone stage: each plane through the same Swin-T and FPN, separately at its
    own size, then upsampled x2 to the partition (per-frame work the head must not repeat per
    chunk). The backbone graph is exported from its rewrite `deploy.encoder.DeployEncoder`."""

    def __init__(self, config: PointOccConfig, backbone: Swin, neck: FPN):
        super().__init__()
        self.config = config
        self.backbone = backbone
        self.neck = neck

    def half(self, hw: Tensor, wd: Tensor, dh: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Planes (1, C, U, V) -> TPV planes after the neck (1, F, ceil(U/2), ceil(V/2))."""
        return tuple(self.neck(self.backbone(x)) for x in (hw, wd, dh))

    def forward(self, hw: Tensor, wd: Tensor, dh: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Planes (1, C, U, V) -> TPV planes (1, F, U, V)."""
        return upsample_tpv(self.config, *self.half(hw, wd, dh))


class PointOcc(nn.Module):
    def __init__(self, config: PointOccConfig):
        super().__init__()
        self.config = config
        self.lidar_tokenizer = Projector(config)
        self.lidar_backbone = Swin(config)
        self.lidar_neck = FPN(config)
        self.tpv_aggregator = TPVHead(config)

    def graphs(self, pointwise: str = "conv") -> dict[str, nn.Module]:
        """The deployment graphs' modules (`deploy`; the heads' other forms keyed
        `contract.form_key`), all built from one copy of this model's
        current weights, so training the model afterwards changes none of them; `pointwise` is
        how the backbone runs its Swin FFNs (`deploy.POINTWISE`)."""
        snapshot = copy.deepcopy(self).eval()
        head = snapshot.tpv_aggregator
        backbone = DeployEncoder(
            self.config, snapshot.lidar_backbone, snapshot.lidar_neck, head, pointwise
        )
        out = {
            "projector": DeployProjector(snapshot.lidar_tokenizer),
            "backbone": backbone,
            "head": PointHead(head),
        }
        if self.config.task == "occ":
            out["grid_head"] = GridHead(self.config, head)
        # the heads' other forms (`pointocc_runtime.contract.FORMS`), keyed "graph.form"
        build = {
            "head": lambda f: PointHead(head, f),
            "grid_head": lambda f: GridHead(self.config, head, f),
        }
        for g, form in form_pairs(self.config):
            out[form_key(g, form)] = build[g](form)
        return {**out, **split_graphs(snapshot.lidar_tokenizer)}

    # -- the three stages ----------------------------------------------------------------------

    def project(self, features: Tensor, *slots: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """(N, 10) features + (hw_slot, hw_cells, wd_slot, wd_cells, dh_slot, dh_cells)."""
        return self.lidar_tokenizer(features, *slots)

    def encode(self, hw: Tensor, wd: Tensor, dh: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Planes -> TPV planes upsampled to the partition (the faithful backbone stage)."""
        return TPVEncoder(self.config, self.lidar_backbone, self.lidar_neck)(hw, wd, dh)

    def head(self, hw: Tensor, wd: Tensor, dh: Tensor, queries: Tensor) -> Tensor:
        """Upsampled TPV planes + queries (Q, 3) -> logits (Q, num_classes) (the faithful head)."""
        return self.tpv_aggregator(hw, wd, dh, queries)

    # -- whole-frame helpers -------------------------------------------------------------------

    def tpv(self, prepared: PreparedPoints) -> tuple[Tensor, Tensor, Tensor]:
        """Prepared points -> the three upsampled TPV planes."""
        return self.encode(*self.project(*projector_inputs(prepared, self.device)))

    def point_logits(self, prepared: PreparedPoints, chunk: int = DEFAULT_QUERY_CHUNK) -> Tensor:
        """Segmentation: (N, num_classes) logits at the points' own positions."""
        queries = torch.from_numpy(prepared.queries).to(self.device)
        return self.query_logits(self.tpv(prepared), queries, chunk)

    def query_logits(
        self, tpv: tuple[Tensor, Tensor, Tensor], queries: Tensor, chunk: int = DEFAULT_QUERY_CHUNK
    ) -> Tensor:
        """Logits (Q, num_classes) for any queries (Q, 3), answered chunk by chunk."""
        return torch.cat([self.head(*tpv, q) for q in queries.split(chunk)])

    def occupancy_logits(
        self, tpv: tuple[Tensor, Tensor, Tensor], chunk: int = DEFAULT_QUERY_CHUNK
    ) -> Tensor:
        """Coarse occupancy logits (num_classes, X/r, Y/r, Z/r), e.g. (17, 256, 256, 20)."""
        queries = torch.from_numpy(occupancy_queries(self.config)).to(self.device)
        logits = self.query_logits(tpv, queries, chunk)  # (Q, classes)
        return logits.t().reshape(self.config.num_classes, *self.config.occ_coarse_size)

    def forward(self, points: np.ndarray) -> Tensor:
        """Raw points [N, 4|5] -> (N, classes) point logits (seg) or coarse occupancy logits."""
        prepared = prepare_points(points, self.config)
        if self.config.task == "seg":
            return self.point_logits(prepared)
        return self.occupancy_logits(self.tpv(prepared))

    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    # -- checkpoints ---------------------------------------------------------------------------

    def load_original(self, source: str | Mapping[str, Tensor]) -> None:
        """Load a checkpoint of the authors' code (or this toolkit's) with strict=True.

        Accepts a path or a loaded object: a dict with `state_dict` (the original's files) or a
        bare state dict, with or without DDP's `module.` prefix.
        """
        state = _read_state(source)
        try:
            self.load_state_dict(state, strict=True)
        except RuntimeError as err:
            raise CheckpointError(
                f"checkpoint does not fit config {self.config.name!r}: {err}\n"
                "Check that the config matches the one the checkpoint was trained with "
                "(e.g. 'occ' has C = 128, K = 8; 'seg' has C = 256, K = 16)."
            ) from None


def read_payload(path: str | os.PathLike) -> dict:
    """torch.load a checkpoint with weights_only=True (a pickle cannot run code), or raise a
    CheckpointError saying what the file is not; never suggests unsafe loading."""
    path = os.fspath(path)
    if os.path.isdir(path):
        raise CheckpointError(f"{path} is a directory; pass a checkpoint file (.pth)")
    if not os.path.isfile(path):
        raise CheckpointError(f"no checkpoint file at {path}")
    if os.path.getsize(path) == 0:
        raise CheckpointError(f"{path} is empty (0 bytes): not a pointocc checkpoint")
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", "Detected pickle protocol", UserWarning)
            payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # UnpicklingError, EOFError, RuntimeError (zip), ValueError ...
        text = str(err)
        if "Unsupported global" in text or "GLOBAL" in text:
            why = "it holds Python objects beyond tensors and plain containers, never loaded"
        else:
            why = "its bytes are not a torch checkpoint (damaged, truncated or another file)"
        raise CheckpointError(
            f"{path} is not a pointocc checkpoint: {why}. Pass a .pth written by "
            "`pointocc train` or by the original PointOcc code"
        ) from None
    if not isinstance(payload, Mapping):
        raise CheckpointError(
            f"{path} is not a pointocc checkpoint: it holds a {type(payload).__name__}, "
            "expected a state dict or {'state_dict': ...}"
        )
    return dict(payload)


def _read_state(source: str | Mapping[str, Tensor]) -> dict[str, Tensor]:
    if isinstance(source, (str, os.PathLike)):
        source = read_payload(source)
    if "state_dict" in source and isinstance(source["state_dict"], Mapping):
        source = source["state_dict"]
    state = dict(source)
    if state and all(k.startswith("module.") for k in state):
        state = {k[len("module.") :]: v for k, v in state.items()}
    return state


def save_checkpoint(model: PointOcc, path: str, **extra) -> None:
    """Write {state_dict, config JSON, extra} atomically (temporary file, then rename)."""
    payload = {"state_dict": model.state_dict(), "config": model.config.to_json(), **extra}
    folder = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=".tmp-", suffix=".pt")
    os.close(fd)
    try:
        torch.save(payload, tmp)
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise


def load_checkpoint(path: str, config: PointOccConfig | None = None) -> PointOcc:
    """Build a model from a checkpoint of this toolkit (config inside) or of the original code
    (pass its config)."""
    payload = read_payload(path)
    if config is None:
        if "config" not in payload:
            raise CheckpointError(
                f"{path} holds no config (a checkpoint of the original code?); "
                "pass the config it was trained with, e.g. --config occ"
            )
        config = PointOccConfig.from_json(payload["config"])
    elif "config" in payload:
        saved = PointOccConfig.from_json(payload["config"])
        if saved != config:
            fields = sorted(k for k, v in saved.to_dict().items() if config.to_dict()[k] != v)
            raise CheckpointError(
                f"{path} holds a {saved.name!r} model, not {config.name!r} (they differ in "
                f"{', '.join(fields)}); load it with its own config (--config {saved.name}, or "
                "no --config where the command reads it from the checkpoint)"
            )
    model = PointOcc(config)
    model.load_original(payload)
    return model


def projector_inputs(prepared: PreparedPoints, device: torch.device | str = "cpu") -> list[Tensor]:
    """PreparedPoints -> [features, hw_slot, hw_cells, wd_slot, wd_cells, dh_slot, dh_cells]."""
    out = [torch.from_numpy(prepared.features)]
    for p in PLANES:
        out += [
            torch.from_numpy(prepared.slots[p].point_slot),
            torch.from_numpy(prepared.slots[p].cells),
        ]
    return [t.to(device) for t in out]


# -- occupancy output ------------------------------------------------------------------------


def trilinear_slabs(coarse: Tensor, ratio: int = 2, slab: int = 16) -> Iterator[tuple[int, Tensor]]:
    """Trilinear upsampling (align_corners=False) of (K, X, Y, Z) logits, slab by slab along x.

    Each slab of `slab` coarse x-planes is interpolated with one plane of halo on each side and
    cropped, which gives exactly the values of the whole-volume interpolation while never holding
    more than (K, ratio * (slab + 2), ratio * Y, ratio * Z) floats.

    Yields:
        (x0, logits (K, ratio * slab', ratio * Y, ratio * Z)) with x0 the first fine x index.
    """
    k, nx, ny, nz = coarse.shape
    for a in range(0, nx, slab):
        b = min(a + slab, nx)
        lo, hi = max(a - 1, 0), min(b + 1, nx)
        part = coarse[None, :, lo:hi]  # (1, K, hi-lo, Y, Z)
        fine = F.interpolate(
            part,
            size=(ratio * (hi - lo), ratio * ny, ratio * nz),
            mode="trilinear",
            align_corners=False,
        )[0]  # (K, r*(hi-lo), r*Y, r*Z)
        start = ratio * (a - lo)
        yield ratio * a, fine[:, start : start + ratio * (b - a)]


def occupancy_labels(coarse: Tensor, ratio: int, slab: int = 16) -> Tensor:
    """Coarse logits (K, X, Y, Z) -> uint8 labels (ratio X, ratio Y, ratio Z), streamed; at
    ratio 1 (a head that answers the full grid) the argmax itself."""
    if ratio == 1:
        return coarse.argmax(0).to(torch.uint8).cpu()
    k, nx, ny, nz = coarse.shape
    out = torch.empty(ratio * nx, ratio * ny, ratio * nz, dtype=torch.uint8)
    for x0, fine in trilinear_slabs(coarse, ratio, slab):
        out[x0 : x0 + fine.shape[1]] = fine.argmax(0).to(torch.uint8).cpu()
    return out
