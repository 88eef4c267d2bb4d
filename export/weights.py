"""Which PyTorch weights a model directory holds, so parity and benchmarks can rebuild them.

An export records either the checkpoint it read (path and sha256) or the seed of its fresh weights,
plus a fingerprint of the state dict; `model_for_dir` rebuilds the model and checks the fingerprint.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pointocc.model import PointOcc, load_checkpoint
from pointocc_runtime.config import PointOccConfig
from pointocc_runtime.model_dir import read_model_dir, sha256_file


class WeightsMismatchError(ValueError):
    """The PyTorch weights at hand are not the ones the model directory was exported from."""


def fingerprint(model: PointOcc) -> str:
    """sha256 over every state-dict entry (name, dtype, shape, bytes), in key order."""
    digest = hashlib.sha256()
    for key, value in sorted(model.state_dict().items()):
        array = value.detach().cpu().contiguous().numpy()
        digest.update(f"{key}:{array.dtype}:{array.shape};".encode())
        digest.update(np.ascontiguousarray(array).tobytes())
    return digest.hexdigest()


def build_model(config: PointOccConfig, checkpoint: str | None, seed: int) -> tuple[PointOcc, dict]:
    """A model from a checkpoint, or fresh weights from a seed; plus its manifest record."""
    if checkpoint:
        model = load_checkpoint(checkpoint, config)
        record: dict[str, Any] = {
            "source": "checkpoint",
            "path": str(Path(checkpoint).resolve()),
            "sha256": sha256_file(checkpoint),
        }
    else:
        torch.manual_seed(seed)
        model = PointOcc(config)
        record = {"source": "fresh", "seed": seed}
    record["fingerprint"] = fingerprint(model)
    return model.eval(), record


def model_for_dir(model_dir: str | Path, checkpoint: str | None = None) -> PointOcc:
    """Rebuild the PyTorch model a model directory was exported from.

    Raises:
        WeightsMismatchError: the rebuilt weights differ from the exported ones.
    """
    md = read_model_dir(model_dir)
    record = md.manifest["weights"]
    if checkpoint:
        model, _ = build_model(md.config, checkpoint, 0)
    elif record["source"] == "fresh":
        model, _ = build_model(md.config, None, record["seed"])
    else:
        model, _ = build_model(md.config, record["path"], 0)
    if fingerprint(model) != record["fingerprint"]:
        raise WeightsMismatchError(
            f"the PyTorch weights do not match those exported to {model_dir} "
            f"({record['source']} weights); pass --checkpoint with the file it was exported from"
        )
    return model
