"""The run manifest: `manifest.jsonl` in the output folder, one JSON document per line.

    line 1   the header: {"format": "pointocc-predictions", "format_version", "task", "config"
             (the model's whole config), "model" (the fingerprint, below), "data", "split"}
    then     one record per finished frame, appended as it finishes:
             {"index", "name", "input_sha256", "output": {"file", "sha256"}, "seconds", "worker"}
             or a failure: {"index", "name" (null when the frame could not be read), "error",
             "attempts"}

Appending makes the manifest as durable as the outputs: a record is written after its output
is renamed into place, in one write, so a run stopped at any moment leaves a manifest whose
records all name whole files. A last line cut short by that stop is ignored; the latest record
of a frame index wins.

The model's fingerprint is what makes two runs' outputs the same: the model directory's
manifest (every graph's sha256), each graph's provider, precision and form, the input bounds,
and the versions of onnxruntime and its plugins. A folder written under another fingerprint is
refused rather than mixed.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pointocc_runtime.model_dir import MANIFEST, sha256_file

from .outputs import PredictionError

FILE = "manifest.jsonl"
FORMAT = "pointocc-predictions"
FORMAT_VERSION = 1


def model_fingerprint(pipeline) -> dict[str, Any]:
    """What a pipeline's outputs depend on (see the module docstring), as JSON."""
    described = pipeline.describe()
    doc = {
        "manifest_sha256": sha256_file(pipeline.model.path / MANIFEST),
        "graphs": described["graphs"],
        "model_precision": described["model_precision"],
        "bounds": [pipeline.bounds.max_coordinate, pipeline.bounds.intensity],
        "drop_invalid": pipeline.drop_invalid,
        "versions": described["versions"],
    }
    doc["id"] = hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()[:16]
    return doc


@dataclass
class Manifest:
    """A run folder's manifest: its header and the latest record of each frame index."""

    folder: Path
    header: dict[str, Any]
    records: dict[int, dict[str, Any]] = field(default_factory=dict)

    @property
    def path(self) -> Path:
        return self.folder / FILE

    @property
    def task(self) -> str:
        return self.header["task"]

    @property
    def config(self):
        from pointocc_runtime.config import PointOccConfig

        return PointOccConfig.from_dict(self.header["config"])

    def done(self) -> dict[int, dict[str, Any]]:
        """{index: record} of the frames with an output."""
        return {i: r for i, r in self.records.items() if "output" in r}

    def failed(self) -> dict[int, dict[str, Any]]:
        return {i: r for i, r in self.records.items() if "error" in r}

    def by_name(self) -> dict[str, dict[str, Any]]:
        """{frame name: record} of the frames with an output."""
        return {r["name"]: r for r in self.done().values()}

    def append(self, record: dict[str, Any]) -> None:
        """Add a record, on disk first (one write, flushed), then in memory."""
        line = json.dumps(record, sort_keys=True) + "\n"
        with open(self.path, "a", encoding="utf-8") as fh:
            fh.write(line)
            fh.flush()
            os.fsync(fh.fileno())
        self.records[int(record["index"])] = record


def create(folder: Path, header: dict[str, Any]) -> Manifest:
    """A new manifest holding only its header (written atomically)."""
    from pointocc_runtime.io import write_atomic

    header = {"format": FORMAT, "format_version": FORMAT_VERSION, **header}
    text = json.dumps(header, sort_keys=True) + "\n"
    write_atomic(folder / FILE, lambda tmp: Path(tmp).write_text(text, encoding="utf-8"))
    return Manifest(folder, header)


def read(folder: str | Path) -> Manifest:
    """The manifest of a run folder."""
    folder = Path(folder)
    path = folder / FILE
    if not path.is_file():
        raise PredictionError(
            f"{folder} holds no {FILE}: expected the --out folder of a `pointocc predict` run"
        )
    lines = path.read_text(encoding="utf-8").split("\n")
    docs = []
    for number, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            docs.append(json.loads(line))
        except json.JSONDecodeError as e:
            if number == len(lines):  # no newline after it: a write cut short
                break
            raise PredictionError(
                f"{path} line {number} is not JSON ({e.msg}); the manifest "
                "was edited or damaged: use a new --out folder"
            ) from e
    if not docs or docs[0].get("format") != FORMAT:
        raise PredictionError(f"{path} does not start with a {FORMAT} header")
    if docs[0].get("format_version") != FORMAT_VERSION:
        raise PredictionError(
            f"{path} is format version {docs[0].get('format_version')}; this "
            f"pointocc reads version {FORMAT_VERSION}"
        )
    manifest = Manifest(folder, docs[0])
    for record in docs[1:]:
        manifest.records[int(record["index"])] = record
    return manifest


def drop_torn_line(folder: Path) -> bool:
    """Cut a last line that a stopped write left without its newline (`read` ignores it; a run
    that goes on appends after it, so it is removed first). True when one was cut."""
    path = Path(folder) / FILE
    data = path.read_bytes()
    if not data or data.endswith(b"\n"):
        return False
    with open(path, "r+b") as fh:
        fh.truncate(data.rfind(b"\n") + 1)
        fh.flush()
        os.fsync(fh.fileno())
    return True


def check_same_model(manifest: Manifest, fingerprint: dict[str, Any]) -> None:
    """Refuse to add outputs of another model (or placement) to a run folder."""
    held = manifest.header["model"]
    if held["id"] == fingerprint["id"]:
        return
    differs = sorted(k for k in fingerprint if k != "id" and held.get(k) != fingerprint[k])
    raise PredictionError(
        f"{manifest.folder} holds predictions of another model or placement (model {held['id']}"
        f", this one {fingerprint['id']}; they differ in {', '.join(differs)}): give a new "
        "--out folder, or the same model, providers and precision"
    )
