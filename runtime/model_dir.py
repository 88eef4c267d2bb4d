"""The model directory: projector.onnx, backbone.onnx, head.onnx, grid_head.onnx (occupancy
models), the split projector's point_stats0..3.onnx, point_features.onnx and planes.onnx
(optional: earlier exports lack them), the heads' other forms head.native.onnx and
grid_head.native.onnx (`contract.FORMS`; optional likewise) and manifest.json.

manifest.json holds the format version, the toolkit version, the full config, the opset, every
graph's contract (names, dtypes, shapes) and sha256, the class names and colours, the query chunk,
and the parity figures measured at export. The runtime refuses a directory whose files do not
match their hashes or whose format it does not know.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .config import ConfigError, PointOccConfig
from .contract import (
    FILES,
    FORMS,
    SPLIT_GRAPHS,
    GraphContract,
    TensorSpec,
    contracts,
    form_file,
    graph_names,
)

MANIFEST = "manifest.json"
FORMAT = "pointocc-model"
#: Bumped whenever a graph's contract, the manifest layout or the function the graphs compute
#: changes incompatibly. 3: every plane's pooling floored at 0, as the original's spconv pool.
#: 4: the grid head takes each call's side rows and a dense side matrix (`sampling.grid_chunks`).
#: 5: the grid head takes only the rows of the frame's tables that a call reads.
FORMAT_VERSION = 5
#: Why each older version is refused, beyond its number.
OLDER = {
    2: "its projector pools the HW plane (and, for segmentation, every plane) without the "
    "original's floor at 0, so it computes another function than the original and than this "
    "version",
    3: "its grid head takes per-column side taps (side_index / side_weight), this version's the "
    "rows of the frame's tables that each call reads and a dense side matrix (hw_table, "
    "side_table, side_matrix)",
    4: "its grid head takes the frame's whole tables (tpv_hw, grid_table) in every call, this "
    "version's only the rows that the call reads (hw_table, side_table)",
}
#: What else an older version's model needs, after its re-export.
RETRAIN = {2: "; weights trained with that version's pooling need retraining to match the original"}
#: Older versions whose graphs are this version's for some tasks: {version: those tasks}.
SAME_FOR = {3: ("seg",), 4: ("seg",)}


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
    #: {graph: the other forms the directory holds (`contract.FORMS`)}; only graphs with some.
    forms: dict[str, tuple[str, ...]] = field(default_factory=dict)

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

    @property
    def split(self) -> bool:
        """The directory holds the split projector (`SPLIT_GRAPHS`; exports before it do not)."""
        return all(g in self.contracts for g in SPLIT_GRAPHS)

    def graph_path(self, name: str, form: str | None = None) -> Path:
        """The file of a graph, or of one of its other forms."""
        if form is None:
            return self.path / self.contracts[name].file
        if form not in self.forms.get(name, ()):
            raise ModelDirError(
                f"{self.path} holds no {form!r} form of {name} (it has "
                f"{list(self.forms.get(name, ())) or 'none'}); re-export the model"
            )
        return self.path / form_file(name, form)


#: Top-level manifest fields the runtime reads, with their JSON types.
REQUIRED = {
    "format": str,
    "format_version": int,
    "config": dict,
    "graphs": dict,
    "query_chunk": int,
    "grid_chunk": int,
    "opset": int,
}
#: Fields of each graph's entry.
GRAPH_FIELDS = {"file": str, "sha256": str, "inputs": list, "outputs": list}
TENSOR_FIELDS = {"name": str, "dtype": str, "shape": list}


def _type_name(value: Any) -> str:
    return {dict: "an object", list: "a list", str: "a string", int: "an integer"}.get(
        type(value), f"a {type(value).__name__}"
    )


def _field_problems(where: str, entry: Any, fields: dict[str, type]) -> list[str]:
    if not isinstance(entry, dict):
        return [f"{where} is {_type_name(entry)}, expected an object"]
    problems = []
    for key, kind in fields.items():
        if key not in entry:
            problems.append(f"{where} has no {key!r}")
        elif not isinstance(entry[key], kind) or isinstance(entry[key], bool):
            problems.append(
                f"{where}[{key!r}] is {_type_name(entry[key])}, expected {_type_name(kind())}"
            )
    return problems


def manifest_problems(manifest: Any, graphs: tuple[str, ...] | None = None) -> list[str]:
    """Every way `manifest` departs from the layout this runtime reads (empty if none).

    Args:
        manifest: the parsed manifest.json.
        graphs: the graphs the config needs (checked when given).
    """
    problems = _field_problems("the manifest", manifest, REQUIRED)
    if problems and not isinstance(manifest, dict):
        return problems
    for key in ("query_chunk", "grid_chunk"):
        value = manifest.get(key)
        if isinstance(value, int) and value < 1:
            problems.append(f"the manifest's {key!r} is {value}, expected a positive integer")
    entries = manifest.get("graphs")
    if isinstance(entries, dict) and graphs is not None:
        for name in graphs:
            if name not in entries:
                problems.append(f"the manifest's 'graphs' has no {name!r} entry")
                continue
            where = f"graphs[{name!r}]"
            found = _field_problems(where, entries[name], GRAPH_FIELDS)
            problems += found
            if found:
                continue
            for side in ("inputs", "outputs"):
                for i, spec in enumerate(entries[name][side]):
                    problems += _field_problems(f"{where}[{side!r}][{i}]", spec, TENSOR_FIELDS)
    return problems


def check_manifest(manifest: Any, manifest_path: Path, graphs: tuple[str, ...] | None) -> None:
    problems = manifest_problems(manifest, graphs)
    if problems:
        listed = "\n".join(f"  - {p}" for p in problems)
        raise ModelDirError(
            f"{manifest_path} is not a valid pointocc manifest ({len(problems)} "
            f"problem{'s' if len(problems) > 1 else ''}); re-export the model:\n{listed}"
        )


def read_model_dir(path: str | Path, verify: bool = True, unfinished: bool = False) -> ModelDir:
    """Read and check a model directory.

    Args:
        path: the directory written by `pointocc export`.
        verify: check every graph file against its sha256 in the manifest.
        unfinished: accept an export's temporary folder (`.NAME.partial-*`; for the exporter's
            own check before it renames the folder into place).

    Raises:
        ModelDirError: missing files, unknown format or version, or a hash mismatch.
    """
    path = Path(path)
    manifest_path = path / MANIFEST
    if not path.is_dir():
        raise ModelDirError(f"{path} is not a directory; pass the folder `pointocc export` wrote")
    if not unfinished and path.name.startswith(".") and ".partial-" in path.name:
        raise ModelDirError(
            f"{path} is the temporary folder of an export that did not finish; export again "
            "(that removes it) and use the directory it names"
        )
    if not manifest_path.is_file():
        raise ModelDirError(f"{path} has no {MANIFEST}; it is not a pointocc model directory")
    try:
        manifest = json.loads(manifest_path.read_text())
    except json.JSONDecodeError as err:
        raise ModelDirError(f"{manifest_path} is not valid JSON ({err}); re-export") from None
    if not isinstance(manifest, dict):
        check_manifest(manifest, manifest_path, None)
    if manifest.get("format") != FORMAT:
        raise ModelDirError(f"{manifest_path} is not a {FORMAT} manifest")
    version = manifest.get("format_version")
    config = manifest.get("config")
    if isinstance(config, dict) and config.get("task") in SAME_FOR.get(version, ()):
        version = FORMAT_VERSION  # e.g. segmentation models of version 3: no grid head
    if version in OLDER:
        raise ModelDirError(
            f"{path} has model format version {version}: {OLDER[version]}. Re-export it with "
            "this version of pointocc (`pointocc export --checkpoint ...`)"
            + RETRAIN.get(version, "")
        )
    if version != FORMAT_VERSION:
        raise ModelDirError(
            f"{path} has model format version {version}, this pointocc_runtime reads version "
            f"{FORMAT_VERSION} (exported by pointocc {manifest.get('toolkit_version', '?')}); "
            "re-export it with this version of pointocc or install the matching runtime"
        )
    check_manifest(manifest, manifest_path, None)
    try:
        config = PointOccConfig.from_dict(manifest["config"])
    except ConfigError as err:
        raise ModelDirError(f"{manifest_path}: {err}") from None
    held = tuple(g for g in SPLIT_GRAPHS if g in manifest["graphs"])
    if held and len(held) != len(SPLIT_GRAPHS):
        missing = ", ".join(g for g in SPLIT_GRAPHS if g not in held)
        raise ModelDirError(
            f"{manifest_path}: the split projector's graphs are incomplete (no {missing}); "
            "re-export the model"
        )
    names = graph_names(config) + held
    check_manifest(manifest, manifest_path, names)
    contracts = {}
    for name in names:
        entry = manifest["graphs"][name]
        contracts[name] = GraphContract(
            name,
            tuple(TensorSpec.from_dict(s) for s in entry["inputs"]),
            tuple(TensorSpec.from_dict(s) for s in entry["outputs"]),
        )
        if entry["file"] != FILES[name]:
            raise ModelDirError(
                f"{manifest_path}: graphs[{name!r}] names the file {entry['file']!r}, expected "
                f"{FILES[name]!r}; re-export"
            )
        file = path / entry["file"]
        if not file.is_file():
            raise ModelDirError(f"{file} is missing from the model directory; re-export")
        if verify and sha256_file(file) != entry["sha256"]:
            raise ModelDirError(
                f"{file.name} does not match its sha256 in {MANIFEST}: the file was changed or "
                "damaged after export; re-export or restore it"
            )
    check_contracts(contracts, config, manifest, manifest_path)
    forms = {
        name: held_forms(path, manifest_path, name, manifest["graphs"][name], verify)
        for name in names
    }
    return ModelDir(path, manifest, config, contracts, {g: f for g, f in forms.items() if f})


def held_forms(
    path: Path, manifest_path: Path, name: str, entry: dict[str, Any], verify: bool
) -> tuple[str, ...]:
    """The other forms of one graph that the manifest lists (forms this runtime does not know
    are not used), each file present and, with `verify`, matching its sha256."""
    listed = entry.get("forms", {})
    if not isinstance(listed, dict):
        raise ModelDirError(
            f"{manifest_path}: graphs[{name!r}]['forms'] is {_type_name(listed)}, expected an "
            "object; re-export the model"
        )
    held = []
    for form in FORMS.get(name, ()):
        if form not in listed:
            continue
        where = f"graphs[{name!r}]['forms'][{form!r}]"
        problems = _field_problems(where, listed[form], {"file": str, "sha256": str})
        if not problems and listed[form]["file"] != form_file(name, form):
            problems = [f"{where} names the file {listed[form]['file']!r}, expected "
                        f"{form_file(name, form)!r}"]  # fmt: skip
        if problems:
            raise ModelDirError(f"{manifest_path}: {problems[0]}; re-export the model")
        file = path / listed[form]["file"]
        if not file.is_file():
            raise ModelDirError(f"{file} is missing from the model directory; re-export")
        if verify and sha256_file(file) != listed[form]["sha256"]:
            raise ModelDirError(
                f"{file.name} does not match its sha256 in {MANIFEST}: the file was changed or "
                "damaged after export; re-export or restore it"
            )
        held.append(form)
    return tuple(held)


def check_contracts(
    found: dict[str, GraphContract],
    config: PointOccConfig,
    manifest: dict[str, Any],
    manifest_path: Path,
) -> None:
    """The manifest's contracts must be the ones this runtime derives from its config (a graph
    of another model copied in, with its hash, is caught here or when its session opens)."""
    head_q = found["head"].inputs[-1].shape[0]
    static = isinstance(head_q, int)
    variants = [
        contracts(
            config,
            static_chunk=manifest["query_chunk"] if static else None,
            static_grid_chunk=manifest["grid_chunk"] if static else None,
            wide_last=wide,
        )
        for wide in (True, False)  # earlier exports: a fixed-width last pooling level
    ]
    for name, contract in found.items():
        expected = variants[0]
        if all(contract != v[name] for v in variants):
            want = ", ".join(f"{s.name} {list(s.shape)}" for s in expected[name].inputs)
            got = ", ".join(f"{s.name} {list(s.shape)}" for s in contract.inputs)
            raise ModelDirError(
                f"{manifest_path}: graphs[{name!r}] declares a contract that is not the "
                f"{config.name} config's (inputs {got}; expected {want}); re-export the model"
            )
