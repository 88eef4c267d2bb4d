"""benchmarks/ablation_trend.py: each nano row is nano-seg with its paper row's one change, and
the report's mean and spread are the runs' (the training itself is the benchmark's, not a test)."""

import dataclasses
import math
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import ablation_trend as trend  # noqa: E402

from pointocc_runtime.config import get_config  # noqa: E402

BASE = get_config("nano-seg")


@pytest.mark.parametrize(
    "row, field, value",
    [("k1", "groups", 1), ("k4", "groups", 4), ("res-quarter", "grid_size", (32, 22, 8)),
     ("res-full", "grid_size", (128, 88, 32))],
)  # fmt: skip
def test_a_row_is_nano_seg_with_its_one_change(row, field, value):
    config = trend.row_config(row)
    assert getattr(config, field) == value and config.name == f"nano-seg-{row}"
    differ = {
        f.name for f in dataclasses.fields(BASE) if getattr(config, f.name) != getattr(BASE, f.name)
    }
    assert differ == {"name", field}
    assert trend.row_config("base") == BASE


def test_the_report_gives_each_row_its_seeds_mean_and_sample_spread(tmp_path):
    out = tmp_path / "trend.jsonl"
    run = {"data": "synthetic:64", "iters": 8, "iou": {}}
    for seed, miou in [(0, 0.30), (1, 0.34), (2, 0.32)]:
        k1 = {"row": "k1", "config": "nano-seg-k1", "params": 10, "seconds": seed}
        trend.append(out, {**run, **k1, "seed": seed, "miou": miou})
    base = {"row": "base", "config": "nano-seg", "params": 12, "seconds": 5.0}
    trend.append(out, {**run, **base, "seed": 0, "miou": 0.4})
    rows = trend.summary(trend.done_runs(out))
    assert [r["row"] for r in rows] == ["k1", "base"]  # the table's order, not the file's
    k1 = rows[0]
    assert k1["seeds"] == [0, 1, 2] and k1["miou"] == pytest.approx([30.0, 34.0, 32.0])
    assert k1["mean"] == pytest.approx(32.0) and k1["std"] == pytest.approx(2.0)  # n - 1
    assert k1["seconds"] == 1 and k1["paper"] == "K 1: 77.3"
    assert math.isnan(rows[1]["std"])  # one seed: no spread
    assert "| synthetic:64, 8 | k1 | `nano-seg-k1` | 10 | 30.0, 34.0, 32.0 | **32.0 +- 2.0**" in (
        trend.format_table(rows)
    )
    assert trend.main(["--out", str(out), "--report", "--json"]) == 0


def test_unknown_rows_are_refused_naming_the_known(capsys):
    with pytest.raises(SystemExit):
        trend.main(["--out", "x.jsonl", "--rows", "k2"])
    assert "unknown rows k2; choose from k1, k4, base" in capsys.readouterr().err
