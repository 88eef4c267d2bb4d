"""The model directory: projector.onnx, backbone.onnx, head.onnx, grid_head.onnx (occupancy
models) and manifest.json.

manifest.json holds the format version, the toolkit version, the full config, the opset, every
graph's contract (names, dtypes, shapes) and sha256, the class names and colours, the query chunk,
and the parity figures measured at export. The runtime refuses a directory whose files do not
match their hashes or whose format it does not know.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .config import ConfigError, PointOccConfig
from .contract import GraphContract, TensorSpec, graph_names

MANIFEST = "manifest.json"
FORMAT = "pointocc-model"
#: Bumped whenever a graph's contract, the manifest layout or the function the graphs compute
#: changes incompatibly. 3: every plane's pooling floored at 0, as the original's spconv pool.
FORMAT_VERSION = 3
#: Why each older version is refused, beyond its number.
OLDER = {
    2: "its projector pools the HW plane (and, for segmentation, every plane) without the "
    "original's floor at 0, so it computes another function than the original and than this "
    "version",
}


class ModelDirError(ValueError):
    """A model directory that cannot be used; the message names the file and the fix."""


def sha256_file(path: str | Path, block: int = 1 << 20) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        while chunk := fh.read(block):
            digest.update(chunk)
    return digest.hexdigest()


@dataclass(frozen=True)
class ModelDir:
    path: Path
    manifest: dict[str, Any]
    config: PointOccConfig
    contracts: dict[str, GraphContract]

    @property
    def query_chunk(self) -> int:
        return int(self.manifest["query_chunk"])

    @property
    def precision(self) -> str:
        """ "fp32" (exact) or a reduced precision (`pointocc export --precision`)."""
        return str(self.manifest.get("precision", "fp32"))

    @property
    def grid_chunk(self) -> int:
        return int(self.manifest["grid_chunk"])

    @property
    def static_head(self) -> bool:
        return isinstance(self.contracts["head"].inputs[-1].shape[0], int)

    def graph_path(self, name: str) -> Path:
        return self.path / self.contracts[name].file


def read_model_dir(path: str | Path, verify: bool = True) -> ModelDir:
    """Read and check a model directory.

    Args:
        path: the directory written by `pointocc export`.
        verify: check every graph file against its sha256 in the manifest.

    Raises:
        ModelDirError: missing files, unknown format or version, or a hash mismatch.
    """
    path = Path(path)
    manifest_path = path / MANIFEST
    if not path.is_dir():
        raise ModelDirError(f"{path} is not a directory; pass the folder `pointocc export` wrote")
    if not manifest_path.is_file():
        raise ModelDirError(f"{path} has no {MANIFEST}; it is not a pointocc model directory")
    try:
        manifest = json.loads(manifest_path.read_text())
    except json.JSONDecodeError as err:
        raise ModelDirError(f"{manifest_path} is not valid JSON ({err}); re-export") from None
    if manifest.get("format") != FORMAT:
        raise ModelDirError(f"{manifest_path} is not a {FORMAT} manifest")
    version = manifest.get("format_version")
    if version in OLDER:
        raise ModelDirError(
            f"{path} has model format version {version}: {OLDER[version]}. Re-export it with "
            "this version of pointocc (`pointocc export --checkpoint ...`); weights trained with "
            "that version's pooling need retraining to match the original"
        )
    if version != FORMAT_VERSION:
        raise ModelDirError(
            f"{path} has model format version {version}, this pointocc_runtime reads version "
            f"{FORMAT_VERSION} (exported by pointocc {manifest.get('toolkit_version', '?')}); "
            "re-export it with this version of pointocc or install the matching runtime"
        )
    try:
        config = PointOccConfig.from_dict(manifest["config"])
    except ConfigError as err:
        raise ModelDirError(f"{manifest_path}: {err}") from None
    contracts = {}
    for name in graph_names(config):
        entry = manifest["graphs"][name]
        contracts[name] = GraphContract(
            name,
            tuple(TensorSpec.from_dict(s) for s in entry["inputs"]),
            tuple(TensorSpec.from_dict(s) for s in entry["outputs"]),
        )
        file = path / entry["file"]
        if not file.is_file():
            raise ModelDirError(f"{file} is missing from the model directory; re-export")
        if verify and sha256_file(file) != entry["sha256"]:
            raise ModelDirError(
                f"{file.name} does not match its sha256 in {MANIFEST}: the file was changed or "
                "damaged after export; re-export or restore it"
            )
    return ModelDir(path, manifest, config, contracts)
