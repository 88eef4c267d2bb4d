"""The placement file `pointocc tune` writes next to a model (placement.json) and its reading:
which provider and precision each graph runs on, valid only for the export and the machine it
was measured on.

This is the part of the tuner the pipeline needs (`Pipeline.from_dir(provider="tuned")`); the
measuring itself (`tune.py`) is built on the pipeline.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from .model_dir import MANIFEST, ModelDir, sha256_file
from .providers import PRECISIONS, PROVIDERS, Placement, ProviderError, cpu_name, versions

PLACEMENT_FILE = "placement.json"
FORMAT = "pointocc-placement"
#: 2: each candidate's threads_rel, and the rule that uses it. ("measured_on" is a record that
#: nothing reads back: its per-sweep lists did not change the version.)
FORMAT_VERSION = 2
#: {precision: the providers that run it}.
PRECISIONS_OF = {
    prec: tuple(p for p in PROVIDERS if prec in PRECISIONS[p])
    for prec in {q for qs in PRECISIONS.values() for q in qs}
}
#: The name `--provider` takes for this file.
TUNED = "tuned"


def placement_name(p: Placement) -> str:
    return f"{p.provider}:{p.precision}"


def machine_record(placements: list[Placement]) -> dict:
    """What a placement depends on besides the model."""
    return {
        "cpu": cpu_name(),
        "cores": os.cpu_count(),
        "versions": versions({placement_name(p): p for p in placements}),
    }


def is_tuned(spec: Any) -> bool:
    """Whether a placement spec names a measured placement: "tuned" or a .json file."""
    return isinstance(spec, str) and (spec == TUNED or spec.endswith(".json"))


def load_tuned(model: ModelDir, spec: str, precision: str | None) -> tuple[dict[str, str], Path]:
    """({graph: "provider:precision"}, the file) for runs of `model` at `precision` (None: fp32)
    from "tuned" (the model directory's placement.json) or a file's path; ProviderError, with
    the command that measures one, where the file is absent, unreadable, or was measured for
    another export or on another machine."""
    path = model.path / PLACEMENT_FILE if spec == TUNED else Path(spec)
    precision = precision or "fp32"
    remeasure = f"pointocc tune --model {model.path} --points SWEEP"
    if spec != TUNED:
        remeasure += f" --out {path}"
    if not path.is_file():
        raise ProviderError(f"--provider {spec}: there is no {path}; measure one here: {remeasure}")
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise ProviderError(f"{path} is not readable JSON ({err}); re-run {remeasure}") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise ProviderError(f"{path} is not a {FORMAT} file; write one with {remeasure}")
    if doc.get("format_version") != FORMAT_VERSION:
        raise ProviderError(
            f"{path} is format version {doc.get('format_version')!r}, this runtime reads "
            f"{FORMAT_VERSION}; re-run {remeasure}"
        )
    if doc.get("manifest_sha256") != sha256_file(model.path / MANIFEST):
        raise ProviderError(
            f"{path} was measured for another export than {model.path / MANIFEST}; re-run "
            f"{remeasure}"
        )
    placements = doc.get("placements", {})
    entry = placements.get(precision)
    if not isinstance(entry, dict):
        raise ProviderError(
            f"{path} holds placements for {', '.join(placements) or 'no precision'}, not "
            f"{precision}: none of the providers it measured runs {precision} here; install "
            f"one that does ({', '.join(PRECISIONS_OF.get(precision, ()))}) and re-run "
            f"{remeasure}"
        )
    machine = doc.get("machine", {})
    here = machine_record([Placement(*v.split(":")) for v in entry.values()])
    # the versions of onnxruntime and of the plugins this entry uses
    used = {k: machine.get("versions", {}).get(k) for k in here["versions"]}
    there = {**machine, "versions": used}
    for key in ("cpu", "cores", "versions"):
        if there.get(key) != here[key]:
            raise ProviderError(
                f"{path} was measured with {key} {there.get(key)!r}, this machine has "
                f"{here[key]!r}; re-run {remeasure} here"
            )
    return dict(entry), path
