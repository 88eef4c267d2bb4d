"""The training stack fits one frame (slow: 10-21 minutes per case on a 2-core CPU). Runs
benchmarks/overfit.py with its defaults (500 iterations, lr 2e-3, 20 warm-up iterations, no
augmentation) and checks the mIoU on the fitted frame itself (occupancy: on the training
grid)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import shared_file

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "overfit.py"


def overfit(*args: str) -> dict:
    done = subprocess.run(
        [sys.executable, str(SCRIPT), *args, "--json"], capture_output=True, text=True
    )
    assert done.returncode in (0, 1), done.stderr[-2000:]
    return json.loads(done.stdout)


@pytest.mark.slow
def test_nano_seg_overfits_a_real_frame():
    frame = shared_file("nuscenes_seq", "frame00_points.bin")
    doc = overfit("--config", "nano-seg", "--data", f"folder:{frame.parent}:{frame.name}")
    assert doc["final_miou"] >= 90.0, doc["curve"]
    assert [c["iter"] for c in doc["curve"]] == [100, 200, 300, 400, 500]


@pytest.mark.slow
def test_nano_occ_overfits_a_synthetic_scene():
    """Measured on the training grid (what the loss fits), which for nano-occ's head is the
    full grid itself: the two scores are the same and a perfect fit scores 100%."""
    doc = overfit("--config", "nano-occ", "--data", "synthetic:1")
    assert doc["measured_on"] == "training grid"
    assert doc["final_miou"] >= 80.0, doc["curve"]
    assert all(c["full_grid_miou"] == c["miou"] for c in doc["curve"]), doc["curve"]
    assert doc["coarse_fit_miou"] == 100.0
