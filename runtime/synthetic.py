"""A small generated LiDAR sweep for smoke runs and tests (no dataset needed).

This is a toy: a ground disc, a few box-shaped objects and a wall, sampled the way a spinning
LiDAR spreads its points (dense near the sensor, ring index in the fifth column). It is not a
labelled scene; it only has realistic geometry and value ranges for the model's inputs.
"""

from __future__ import annotations

import numpy as np


def toy_sweep(num_points: int = 30_000, seed: int = 0, rings: int = 32) -> np.ndarray:
    """Generate float32 [num_points, 5] = (x, y, z, intensity 0..255, ring 0..rings-1)."""
    if num_points < 2:
        raise ValueError(f"num_points must be >= 2, got {num_points}")
    rng = np.random.default_rng(seed)
    n_ground = num_points // 2
    n_objects = num_points // 3
    n_far = num_points - n_ground - n_objects

    # Ground: ranges spread like beam footprints (denser close to the sensor), z about -1.8 m.
    r = 2.0 + rng.exponential(12.0, n_ground).clip(0, 60)
    a = rng.uniform(-np.pi, np.pi, n_ground)
    ground = np.stack(
        [r * np.cos(a), r * np.sin(a), -1.8 + 0.05 * rng.standard_normal(n_ground)], 1
    )

    # Boxes: a handful of car-sized and building-sized blocks, points on their surfaces.
    centres = rng.uniform(-35, 35, (8, 2))
    sizes = np.concatenate([rng.uniform(1.5, 4.5, (8, 2)), rng.uniform(1.4, 8.0, (8, 1))], 1)
    which = rng.integers(0, 8, n_objects)
    u = rng.uniform(-0.5, 0.5, (n_objects, 3))
    face = rng.integers(0, 2, n_objects)
    u[np.arange(n_objects), face] = np.sign(u[np.arange(n_objects), face]) * 0.5
    objects = np.concatenate([centres[which], np.full((n_objects, 1), -1.8)], 1)
    objects = objects + u * sizes[which] + np.array([0, 0, 0.5]) * sizes[which]

    # Far and out-of-range returns: beyond 50 m, below -5 m and above 3 m, as real sweeps have.
    far = np.stack(
        [rng.uniform(-70, 70, n_far), rng.uniform(-70, 70, n_far), rng.uniform(-7, 6, n_far)], 1
    )

    xyz = np.concatenate([ground, objects, far]).astype(np.float32)
    intensity = rng.uniform(0, 255, (num_points, 1)).astype(np.float32)
    elevation = np.arctan2(xyz[:, 2] + 1.8, np.hypot(xyz[:, 0], xyz[:, 1]) + 1e-3)
    ring = np.clip((elevation + 0.54) / 0.63 * (rings - 1), 0, rings - 1).round()
    out = np.concatenate([xyz, intensity, ring[:, None].astype(np.float32)], 1)
    return out[rng.permutation(num_points)]
