"""Time the pictures of a full-size occupancy grid (512 x 512 x 40, 10.5 M voxels).

    python benchmarks/render.py [--runs 3]

Three grids: a generated street scene's ground truth, a grid with every voxel occupied, and
random classes in every voxel (the most exposed faces: the slowest to paint). Per grid: the
bird's-eye view, the perspective view, and the whole PNG (both views, legend, written to a
temporary folder) as `pointocc infer --render` draws it; the median of the runs.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from pointocc.data.synthetic import make_scene
from pointocc.viz.paint import paint_bev
from pointocc.viz.paint3d import paint_voxels
from pointocc.viz.render import render
from pointocc_runtime.config import get_config


def timed(fn, runs: int) -> float:
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=3, help="timed runs per grid (median)")
    args = parser.parse_args()
    config = get_config("occ")
    grids = {
        "street scene": make_scene(0).occupancy,
        "all occupied": np.full(config.occ_size, 15, np.uint8),
        "random classes": np.random.default_rng(0).integers(0, 17, config.occ_size, np.uint8),
    }
    render(Path(tempfile.mkdtemp()) / "warm.png", config, grids["street scene"])  # imports
    print(f"{'grid':<16} {'occupied':>11} {'BEV s':>7} {'3-D s':>7} {'PNG s':>7}")
    with tempfile.TemporaryDirectory() as tmp:
        for name, grid in grids.items():
            occupied = int(((grid != 0) & (grid != 255)).sum())
            bev = timed(lambda g=grid: paint_bev(g, config), args.runs)
            side = timed(lambda g=grid: paint_voxels(g, config), args.runs)
            png = timed(lambda g=grid: render(Path(tmp) / "occ.png", config, g), args.runs)
            print(f"{name:<16} {occupied:>11,} {bev:>7.2f} {side:>7.2f} {png:>7.2f}")


if __name__ == "__main__":
    main()
