"""`pointocc info --model DIR`: the card of a model directory, from its manifest (no torch).

What it was exported from (config, weights source and fingerprint), how (precision, opset,
toolkit, torch and onnx versions), where it was checked (the export's parity run, on
onnxruntime's CPU provider in fp32, against the PyTorch model) and with what result, and every
file with its size and sha256 (checked against the manifest); and, where `pointocc tune` wrote
one, the placement measured for the directory and whether it holds on this machine.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from pointocc_runtime.contract import form_key
from pointocc_runtime.model_dir import MANIFEST, ModelDir, read_model_dir, sha256_file
from pointocc_runtime.placement import PLACEMENT_FILE, TUNED, load_tuned
from pointocc_runtime.providers import ProviderError

#: Where the exporter's own parity check runs (`pointocc_export.exporter`: Pipeline.from_dir
#: with the default placement).
EXPORT_CHECK = {"provider": "cpu", "precision": "fp32"}


def model_card(path: str | Path) -> dict[str, Any]:
    """The card document of a model directory (`read_model_dir` checks it first)."""
    model = read_model_dir(path, verify=False)
    m = model.manifest
    files = {}
    for name, graph in m["graphs"].items():
        # the graph's file, then those of its other forms ("grid_head.native")
        entries = [(name, graph)]
        entries += [(form_key(name, f), graph["forms"][f]) for f in model.forms.get(name, ())]
        for key, entry in entries:
            file = model.path / entry["file"]
            digest = sha256_file(file)
            files[entry["file"]] = {
                "graph": key,
                "bytes": file.stat().st_size,
                "sha256": digest,
                "matches_manifest": digest == entry["sha256"],
            }
    manifest = model.path / MANIFEST
    files[MANIFEST] = {"bytes": manifest.stat().st_size, "sha256": sha256_file(manifest)}
    cfg = model.config
    parity = m.get("parity", {})
    return {
        "model_dir": str(model.path),
        "config": {
            "name": cfg.name,
            "task": cfg.task,
            "partition": list(cfg.grid_size),
            "point_channels": cfg.point_channels,
            "groups": cfg.groups,
            "classes": len(cfg.class_names),
            "occ_size": list(cfg.occ_size) if cfg.task == "occ" else None,
        },
        "weights": m.get("weights"),
        "precision": model.precision,
        "opset": m.get("opset"),
        "versions": {k: m.get(f"{k}_version") for k in ("toolkit", "torch", "onnx")},
        "checked_on": [{**EXPORT_CHECK, "points": parity.get("points")}] if parity else [],
        "parity_at_export": {
            "rewrite_max_rel": parity.get("rewrite", {}).get("max_rel"),
            "graphs_max_rel": {g: v["max_rel"] for g, v in parity.get("graphs", {}).items()},
        },
        "files": files,
        "tuned": _tuned(model),
    }


def _tuned(model: ModelDir) -> dict[str, Any] | None:
    """The directory's placement.json: {precision: placement, or why it does not hold here}."""
    if not (model.path / PLACEMENT_FILE).is_file():
        return None
    out: dict[str, Any] = {"file": str(model.path / PLACEMENT_FILE), "placements": {}}
    try:
        precisions = json.loads((model.path / PLACEMENT_FILE).read_text())["placements"]
    except (OSError, ValueError, KeyError, TypeError):
        precisions = {"fp32": None}
    for precision in precisions:
        try:
            out["placements"][precision] = load_tuned(model, TUNED, precision)[0]
        except ProviderError as err:
            out["placements"][precision] = f"not usable here: {err}"
    return out


def format_card(card: dict[str, Any]) -> str:
    """The card as text."""
    cfg, w = card["config"], card["weights"] or {}
    source = w.get("source", "unknown")
    if source == "fresh":
        source = f"fresh random weights (seed {w.get('seed')}): predictions are meaningless"
    elif w.get("path"):
        source = f"{source} {w['path']}" + (
            f" (sha256 {w['sha256'][:16]}...)" if w.get("sha256") else ""
        )
    grid = f", grid {' x '.join(map(str, cfg['occ_size']))}" if cfg["occ_size"] else ""
    partition = " x ".join(map(str, cfg["partition"]))
    lines = [
        f"model directory {card['model_dir']}",
        f"config      {cfg['name']} ({cfg['task']}): partition {partition}, "
        f"C = {cfg['point_channels']}, K = {cfg['groups']}, {cfg['classes']} classes{grid}",
        f"weights     {source}",
        f"fingerprint {w.get('fingerprint', 'n/a')}",
        f"precision   {card['precision']}, opset {card['opset']}",
        "versions    " + ", ".join(f"{k} {v}" for k, v in card["versions"].items() if v),
    ]
    for check in card["checked_on"]:
        lines.append(
            f"checked on  {check['provider']} ({check['precision']}), {check['points']:,} points, "
            "at export against PyTorch"
        )
    par = card["parity_at_export"]
    if par["graphs_max_rel"]:
        per = ", ".join(f"{g} {v:.1e}" for g, v in par["graphs_max_rel"].items())
        lines.append(f"parity      max_rel per graph: {per}; rewrite {par['rewrite_max_rel']:.1e}")
    tuned = card.get("tuned")
    for precision, placement in (tuned or {}).get("placements", {}).items():
        if isinstance(placement, dict):
            placement = ", ".join(f"{g} {p}" for g, p in placement.items())
        lines.append(f"tuned       --provider tuned --precision {precision}: {placement}")
    lines.append("files")
    for name, f in card["files"].items():
        ok = "" if f.get("matches_manifest", True) else "  MISMATCH: differs from the manifest"
        lines.append(f"  {name:<22} {f['bytes']:>12,} B  sha256 {f['sha256']}{ok}")
    return "\n".join(lines)
