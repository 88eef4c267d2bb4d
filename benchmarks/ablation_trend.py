"""The paper's K and resolution ablations at small scale: nano-seg analogues, one budget, seeds.

    python benchmarks/ablation_trend.py --out trend.jsonl                 # every row, seeds 0-2
    python benchmarks/ablation_trend.py --out trend.jsonl --rows k1,k4 --seeds 0,1,2,3
    python benchmarks/ablation_trend.py --out trend.jsonl --report        # the table only

Each row is `nano-seg` with the paper row's one change (the group size K, or the partition),
trained on the generated scenes under one budget (`--data`, `--iters`; lr 2e-3 with 20 warm-up
iterations, as the zoo's nano-seg) and scored on the 8 held-out validation scenes; `--real`
trains instead on frames 00-04 of the shared `nuscenes_seq` and scores frame 05. Runs go
`--jobs` at a time, each on one torch thread (two jobs use a 2-core machine's cores once).
Every finished run is one line of `--out`, appended whole: an interrupted benchmark goes on
where it stopped, and `--report` prints the table of what is there: per row the mean and the
sample standard deviation over its seeds, the parameters and the seconds, the paper's row beside.

The rows are analogues, not the paper's models. nano-seg's z axis has 16 cells, so its K row is
1 / 4 / 8, where the paper's is 1 / 4 / 16 over 32 z cells (K 8 here and K 16 there both pool
2 z cells a group). nano-seg's (64, 44, 16) stands for the paper's half partition (240, 180, 16):
(32, 22, 8) is the quarter and (128, 88, 32) the full, so the resolution row is the paper's
three ratios around nano-seg (a quarter of nano-seg would give an odd phi axis at the neck).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from pointocc_runtime.config import PointOccConfig, get_config

BASE = "nano-seg"
SHARED = Path(__file__).resolve().parents[2] / "shared" / "data" / "nuscenes_seq"

#: Row -> (the paper's rows it stands for, with their mIoU; nano-seg's change).
ROWS: dict[str, tuple[str, dict]] = {
    "k1": ("K 1: 77.3", {"groups": 1}),
    "k4": ("K 4: 77.5", {"groups": 4}),
    "base": ("K 16: 77.9; (240, 180, 16): 75.7", {}),
    "res-quarter": ("(120, 90, 8): 70.5", {"grid_size": (32, 22, 8)}),
    "res-full": ("(480, 360, 32): 77.9", {"grid_size": (128, 88, 32)}),
}


def row_config(row: str) -> PointOccConfig:
    """nano-seg with `row`'s change only, named after it (e.g. nano-seg-k1)."""
    changes = ROWS[row][1]
    name = BASE if not changes else f"{BASE}-{row}"
    return get_config(BASE).replace(name=name, **changes)


def sources(config: PointOccConfig, data: str, real: bool):
    """(train, val) sources: the generated scenes and their held-out 8, or the real frames."""
    from pointocc.data.sources import open_source

    if not real:
        return open_source(data, config, "train"), open_source("synthetic:8", config, "val")
    if not SHARED.is_dir():
        raise SystemExit(f"--real trains on {SHARED}, which is absent")
    train = open_source(f"folder:{SHARED}:frame0[0-4]_points.bin", config, "train")
    return train, open_source(f"folder:{SHARED}:frame05_points.bin", config, "val")


def train_one(row: str, seed: int, data: str, iters: int, real: bool) -> dict:
    """One (row, seed) run on one torch thread: its last held-out mIoU and per-class IoU."""
    import torch

    from pointocc.model import PointOcc
    from pointocc.train import Trainer, TrainSettings

    torch.set_num_threads(1)
    config = row_config(row)
    train, val = sources(config, data, real)
    settings = TrainSettings(iters=iters, lr=2e-3, warmup_iters=20, seed=seed, log_every=10**9)
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as out:
        history = Trainer(config, train, out, settings, val, log=lambda s: None).fit()
    with torch.device("meta"):
        params = sum(p.numel() for p in PointOcc(config).parameters())
    last = history[-1]
    return {
        "row": row, "seed": seed, "config": config.name, "data": "real" if real else data,
        "iters": iters, "miou": last["miou"], "iou": last["iou"], "params": params,
        "seconds": time.perf_counter() - start,
    }  # fmt: skip


def done_runs(path: Path) -> list[dict]:
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def append(path: Path, record: dict) -> None:
    """One whole line, written with one call and flushed (a stop mid-run loses only that run)."""
    with open(path, "a") as f:
        f.write(json.dumps(record) + "\n")
        f.flush()
        os.fsync(f.fileno())


def summary(records: list[dict]) -> list[dict]:
    """Per (data, row): seeds, mean and sample std of mIoU (%), parameters, median seconds."""
    groups: dict[tuple, list[dict]] = {}
    for r in records:
        groups.setdefault((r["data"], r["iters"], r["row"]), []).append(r)
    rows = []
    for (data, iters, row), runs in sorted(
        groups.items(), key=lambda kv: (kv[0][0], kv[0][1], list(ROWS).index(kv[0][2]))
    ):
        mious = [100 * r["miou"] for r in sorted(runs, key=lambda r: r["seed"])]
        rows.append({
            "data": data, "iters": iters, "row": row, "config": runs[0]["config"],
            "seeds": sorted(r["seed"] for r in runs), "miou": mious,
            "mean": statistics.fmean(mious),
            "std": statistics.stdev(mious) if len(mious) > 1 else math.nan,
            "params": runs[0]["params"],
            "seconds": statistics.median(r["seconds"] for r in runs),
            "paper": ROWS[row][0],
        })  # fmt: skip
    return rows


def format_table(rows: list[dict]) -> str:
    lines = [
        "| data, iterations | row | config | parameters | held-out mIoU per seed | mean +- std "
        "| s a run | the paper's rows, mIoU |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        seeds = ", ".join(f"{m:.1f}" for m in r["miou"])
        lines.append(
            f"| {r['data']}, {r['iters']} | {r['row']} | `{r['config']}` | {r['params']:,} "
            f"| {seeds} | **{r['mean']:.1f} +- {r['std']:.1f}** | {r['seconds']:.0f} "
            f"| {r['paper']} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, help="the runs' JSON lines (appended; resumed)")
    p.add_argument("--rows", default=",".join(ROWS), help=f"of {', '.join(ROWS)}")
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--data", default="synthetic:64", help="generated training scenes")
    p.add_argument("--iters", type=int, default=256, help="the budget: iterations at batch 1")
    p.add_argument("--real", action="store_true", help="train on nuscenes_seq frames 00-04")
    p.add_argument("--jobs", type=int, default=2, help="runs at once, one torch thread each")
    p.add_argument("--report", action="store_true", help="print the table of --out only")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    out = Path(args.out)
    rows = args.rows.split(",")
    unknown = [r for r in rows if r not in ROWS]
    if unknown:
        p.error(f"unknown rows {', '.join(unknown)}; choose from {', '.join(ROWS)}")

    if not args.report:
        data = "real" if args.real else args.data
        have = {(r["row"], r["seed"]) for r in done_runs(out)
                if r["data"] == data and r["iters"] == args.iters}  # fmt: skip
        todo = [(row, int(s)) for s in args.seeds.split(",") for row in rows]
        todo = [t for t in todo if t not in have]
        print(f"{len(todo)} runs to do ({len(have)} done in {out})", file=sys.stderr)
        with ProcessPoolExecutor(args.jobs) as pool:
            futures = [pool.submit(train_one, row, seed, args.data, args.iters, args.real)
                       for row, seed in todo]  # fmt: skip
            for future in futures:
                record = future.result()
                append(out, record)
                print(f"{record['config']} seed {record['seed']}: {100 * record['miou']:.2f}% "
                      f"in {record['seconds']:.0f} s", file=sys.stderr)  # fmt: skip
    table = summary(done_runs(out))
    print(json.dumps(table, indent=2) if args.json else format_table(table))
    return 0


if __name__ == "__main__":
    sys.exit(main())
