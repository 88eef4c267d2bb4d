"""Plots of numbers: a training run's curves and the per-stage times of `pointocc bench`.

    plot_run:    from a run folder of `pointocc train` (`train_log.jsonl`: one record per
                 iteration with the loss, its terms, lr and grad_norm; `eval_log.jsonl`: one per
                 epoch with the validation mIoU, per-class IoU and, for occupancy, geometry IoU):
                 loss terms and learning rate per iteration, mIoU and per-class IoU per epoch.
    plot_bench:  the ONNX pipeline's median time per stage as a stacked bar beside PyTorch
                 eager's median frame (`bench --torch`).

matplotlib is imported only when a plot is drawn (`pip install 'pointocc[plot]'`).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from pointocc_runtime.config import NUSCENES16_CLASSES, NUSCENES16_COLOURS

from .render import require_matplotlib, save_png

#: Keys of a training record that are not loss terms.
NOT_LOSS = ("iter", "loss", "lr", "grad_norm")


def read_jsonl(path: Path) -> list[dict[str, Any]]:
    """The records of a JSON-lines file; a torn last line (a run still writing) is skipped."""
    records = []
    lines = path.read_text().splitlines()
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError as e:
            if number == len(lines):
                break
            raise ValueError(f"{path}: line {number} is not JSON: {e}") from e
    return records


def read_run(run_dir: str | Path) -> tuple[list[dict], list[dict]]:
    """(training records, validation records) of a run folder."""
    run = Path(run_dir)
    train = run / "train_log.jsonl"
    if not train.is_file():
        raise FileNotFoundError(
            f"{run} holds no train_log.jsonl: expected the --out folder of `pointocc train`"
        )
    val = run / "eval_log.jsonl"
    return read_jsonl(train), read_jsonl(val) if val.is_file() else []


def _colour(name: str, k: int) -> Any:
    if name in NUSCENES16_CLASSES:
        return np.array(NUSCENES16_COLOURS[NUSCENES16_CLASSES.index(name)]) / 255
    return f"C{k % 10}"


def run_figure(train: list[dict], val: list[dict], title: str = ""):
    """The figure of a run: 2 x 2 axes (losses, learning rate, mIoU, per-class IoU)."""
    Figure = require_matplotlib()
    fig = Figure(figsize=(13, 8.5), dpi=100, layout="constrained")
    (loss_ax, lr_ax), (miou_ax, cls_ax) = fig.subplots(2, 2)
    iters = [r["iter"] for r in train]
    terms = [k for k in train[0] if k not in NOT_LOSS] if train else []
    loss_ax.plot(iters, [r["loss"] for r in train], color="k", lw=1.4, label="loss (sum)")
    for k, term in enumerate(terms):
        loss_ax.plot(iters, [r.get(term) for r in train], lw=0.9, color=f"C{k}", label=term)
    loss_ax.set(title="training loss", xlabel="iteration", yscale="log")
    loss_ax.legend(fontsize=8)
    lr_ax.plot(iters, [r["lr"] for r in train], color="C0")
    lr_ax.set(title="learning rate", xlabel="iteration", yscale="log")
    if val:
        epochs = [r["epoch"] for r in val]
        miou_ax.plot(epochs, [_pct(r.get("miou")) for r in val], "o-", color="k", label="mIoU")
        if any("geometry_iou" in r for r in val):
            geo = [_pct(r.get("geometry_iou")) for r in val]
            miou_ax.plot(epochs, geo, "s--", color="C1", label="geometry IoU")
        if any("training_grid" in r for r in val):  # occupancy: what the loss fits
            grid = [_pct(r.get("training_grid", {}).get("miou")) for r in val]
            miou_ax.plot(epochs, grid, "^:", color="C2", label="mIoU, training grid")
        miou_ax.legend(fontsize=8)
        names = list(val[-1].get("iou", {}))
        for k, name in enumerate(names):
            ys = [_pct(r.get("iou", {}).get(name)) for r in val]
            cls_ax.plot(epochs, ys, "o-", ms=3, lw=1, color=_colour(name, k), label=name)
        cls_ax.legend(fontsize=7, ncol=2)
    else:
        for ax in (miou_ax, cls_ax):
            ax.text(
                0.5, 0.5, "no validation log (eval_log.jsonl)", ha="center", transform=ax.transAxes
            )
    miou_ax.set(title="validation mIoU", xlabel="epoch", ylabel="%")
    cls_ax.set(title="validation IoU per class", xlabel="epoch", ylabel="%")
    if title:
        fig.suptitle(title)
    return fig


def _pct(v: float | None) -> float:
    return float("nan") if v is None else 100 * v


def plot_run(run_dir: str | Path, out: str | Path | None = None) -> dict[str, Any]:
    """Draw a run's curves into `out` (default RUN_DIR/curves.png)."""
    train, val = read_run(run_dir)
    if not train:
        raise ValueError(f"{run_dir}/train_log.jsonl has no records yet")
    path = Path(out) if out else Path(run_dir) / "curves.png"
    save_png(run_figure(train, val, str(run_dir)), path)
    return {"png": str(path), "iterations": len(train), "epochs": len(val)}


def bench_figure(doc: dict[str, Any]):
    """Median ms per stage of the ONNX pipeline, stacked, beside PyTorch eager's frame."""
    Figure = require_matplotlib()
    fig = Figure(figsize=(7.5, 5), dpi=100, layout="constrained")
    ax = fig.subplots()
    bottom = 0.0
    for k, (stage, t) in enumerate(doc["stages"].items()):
        ms = t["p50_ms"]
        ax.bar(0, ms, bottom=bottom, color=f"C{k}", label=f"{stage} {ms:,.0f} ms")
        bottom += ms
    labels = ["ONNX pipeline"]
    if "torch_total_ms" in doc:
        ax.bar(1, doc["torch_total_ms"]["p50"], color="0.45", label="PyTorch eager (frame)")
        labels.append("PyTorch eager")
        ax.set_title(f"median per frame: speed-up {doc['speedup_vs_torch']:.2f}x")
    else:
        ax.set_title("median per stage (run with --torch to compare PyTorch)")
    ax.set_xticks(range(len(labels)), labels)
    ax.set_ylabel("ms")
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    fig.suptitle(f"{doc['points']:,} points, {doc['runs']} runs")
    return fig


def plot_bench(doc: dict[str, Any], out: str | Path) -> str:
    save_png(bench_figure(doc), out)
    return str(out)
