"""The model zoo: trained weights shipped in the repository's top-level `zoo/` folder.

Each model is two files beside zoo/README.md:

    NAME.pt    its weights only, {"state_dict", "config"} (no optimiser state): a checkpoint
               `pointocc.model.load_checkpoint` and every `--checkpoint` option read
    NAME.json  its record: the config, the command and seed that train it, the software and
               thread count it was trained on, the sha256 of NAME.pt, its held-out scores

The weights are trained on the generated scenes only (`--data synthetic:N`), and every use goes
through `ZooModel.weights`, which checks the file's sha256 against the record first. The folder
lives beside the `pointocc/` package of a source checkout (an editable install reads it there); a
wheel or a non-editable install does not carry it, and POINTOCC_ZOO names the folder instead.
`zoo_build.py` writes the files and rebuilds them.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pointocc_runtime.config import PointOccConfig, get_config
from pointocc_runtime.model_dir import sha256_file

#: The environment variable naming the zoo folder where it is not beside the package.
ZOO_ENV = "POINTOCC_ZOO"
#: The environment variable naming the folder `exported` keeps zoo models' exports in (default
#: $XDG_CACHE_HOME/pointocc, else ~/.cache/pointocc).
CACHE_ENV = "POINTOCC_CACHE"
#: Fields every record holds (`zoo_build.add` writes them).
RECORD_FIELDS = {
    "name": str, "config": str, "weights": str, "sha256": str, "bytes": int, "seed": int,
    "train_data": str, "train_argv": list, "command": str, "torch": str, "numpy": str,
    "threads": int, "held_out": list,
}  # fmt: skip


class ZooError(ValueError):
    """The zoo folder, a model's name, its record or its weights file is not what was expected."""


def zoo_dir() -> Path:
    """The zoo folder: $POINTOCC_ZOO, else `zoo/` beside the `pointocc/` package.

    Raises:
        ZooError: the folder is not there (a non-editable install) or holds no record.
    """
    named = os.environ.get(ZOO_ENV)
    folder = Path(named) if named else Path(__file__).resolve().parent.parent / "zoo"
    if not folder.is_dir():
        where = f"{ZOO_ENV}={named}" if named else f"{folder} (beside the pointocc package)"
        raise ZooError(
            f"no model zoo at {where}: the zoo is the top-level zoo/ folder of a pointocc source "
            f"checkout, which a wheel or a non-editable install does not carry; install the "
            f"checkout editable (pip install -e .) or set {ZOO_ENV} to its zoo/ folder"
        )
    return folder


def zoo_names(folder: Path | None = None) -> list[str]:
    """The names of the zoo's models (one NAME.json record each), sorted."""
    folder = folder or zoo_dir()
    return sorted(p.stem for p in folder.glob("*.json") if not p.name.startswith("."))


@dataclass(frozen=True)
class ZooModel:
    """One zoo model: its record and where its files are."""

    name: str
    folder: Path
    record: dict[str, Any]

    @property
    def config(self) -> PointOccConfig:
        return get_config(self.record["config"])

    @property
    def sha256(self) -> str:
        return self.record["sha256"]

    @property
    def weights_file(self) -> Path:
        """NAME.pt, unchecked; `weights` checks it."""
        return self.folder / self.record["weights"]

    @property
    def weights(self) -> Path:
        """The weights file, after checking its sha256 against the record.

        Raises:
            ZooError: the file is missing or its bytes are not the recorded ones.
        """
        path = self.weights_file
        if not path.is_file():
            raise ZooError(
                f"the zoo's {self.name} record names {path}, which is missing; "
                "restore it (git checkout zoo/) or rebuild it (zoo/README.md)"
            )
        found = sha256_file(path)
        if found != self.sha256:
            with open(path, "rb") as fh:
                pointer = fh.read(64).startswith(b"version https://git-lfs")
            why = "a Git LFS pointer, not the weights" if pointer else "changed or damaged"
            raise ZooError(
                f"{path} has sha256 {found[:16]}..., its record {self.name}.json expects "
                f"{self.sha256[:16]}...: the file is {why}; restore it (git checkout zoo/) or "
                "rebuild it (zoo/README.md)"
            )
        return path

    @property
    def held_out(self) -> dict[str, Any]:
        """The record's largest held-out evaluation: {"data", "frames", "miou", "iou", ...}."""
        return max(self.record["held_out"], key=lambda e: e["frames"])

    def summary(self) -> str:
        """One line: the model, what it was trained on and its held-out scores."""
        e = self.held_out
        geometry = f", geometry IoU {100 * e['geometry_iou']:.1f}%" if "geometry_iou" in e else ""
        return (
            f"zoo model {self.name} (trained on {self.record['train_data']}, seed "
            f"{self.record['seed']}): held-out mIoU {100 * e['miou']:.1f}%{geometry} on "
            f"{e['frames']} generated scenes never trained on (`{e['command']}`)"
        )

    def load(self):
        """The model, its weights checked, loaded strictly into its config (torch)."""
        from .model import load_checkpoint

        return load_checkpoint(str(self.weights), self.config).eval()


def zoo_model(name: str, folder: Path | None = None) -> ZooModel:
    """The zoo's model `name`, its record read and checked.

    Raises:
        ZooError: no such model (the message lists the zoo's), or a malformed record.
    """
    folder = folder or zoo_dir()
    names = zoo_names(folder)
    if name not in names:
        held = ", ".join(names) or "no model"
        raise ZooError(f"no zoo model {name!r}; the zoo ({folder}) holds {held}")
    path = folder / f"{name}.json"
    try:
        record = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ZooError(
            f"{path} is not valid JSON ({err}); restore it (git checkout zoo/)"
        ) from None
    if not isinstance(record, dict):
        raise ZooError(f"{path} holds a {type(record).__name__}, expected a JSON object")
    problems = [
        f"{key} ({kind.__name__})"
        for key, kind in RECORD_FIELDS.items()
        if not isinstance(record.get(key), kind)
    ]
    if problems:
        raise ZooError(f"{path} lacks or mistypes {', '.join(problems)}; restore it "
                       "(git checkout zoo/)")  # fmt: skip
    if record["name"] != name:
        raise ZooError(f"{path} is the record of {record['name']!r}, expected {name!r}")
    if not record["held_out"]:
        raise ZooError(f"{path} records no held-out evaluation")
    return ZooModel(name, folder, record)


def zoo_model_for(config: PointOccConfig) -> ZooModel | None:
    """The zoo's model trained with `config`'s preset (the same name), None if the zoo has none.

    Raises:
        ZooError: there is no zoo folder.
    """
    return zoo_model(config.name) if config.name in zoo_names() else None


# -- exports kept for `pointocc infer --zoo` ---------------------------------------------------


def cache_dir() -> Path:
    """$POINTOCC_CACHE, else $XDG_CACHE_HOME/pointocc, else ~/.cache/pointocc."""
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV])
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "pointocc"


def exported_dir(model: ZooModel) -> Path:
    """Where `exported` keeps the model's default export: one folder per weights' sha256."""
    return cache_dir() / "zoo" / model.sha256[:16] / model.name


def exported(model: ZooModel, log=print) -> Path:
    """The model directory of the zoo model's default export (`pointocc export --zoo NAME`),
    exported once into `exported_dir` and reused while its manifest names these weights.

    Raises:
        ZooError: the weights do not match their record.
    """
    from pointocc_runtime.model_dir import ModelDirError, read_model_dir

    weights = model.weights  # checked before anything is reused or exported
    target = exported_dir(model)
    if target.is_dir():
        try:
            if read_model_dir(target).manifest["weights"].get("sha256") == model.sha256:
                return target
        except ModelDirError:
            pass  # an unreadable or older export: export it again, replacing it
    from pointocc_export.exporter import export_model
    from pointocc_export.weights import build_model

    log(f"exporting the zoo's {model.name} once into {target} (later runs reuse it)")
    torch_model, record = build_model(model.config, str(weights), 0)
    export_model(torch_model, target, weights=record, log=lambda s: None)
    return target


__all__ = [
    "CACHE_ENV",
    "ZOO_ENV",
    "ZooError",
    "ZooModel",
    "cache_dir",
    "exported",
    "exported_dir",
    "zoo_dir",
    "zoo_model",
    "zoo_model_for",
    "zoo_names",
]
