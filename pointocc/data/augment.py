"""The segmentation augmentation of the paper's recipe (numpy), applied to the points only:
rotation about z by U[-pi, pi), a random flip of x and/or y, an xy scale U(0.95, 1.05) and a
translation N(0, 0.1) m per axis. (The original occupancy config enables augmentation but its
loader never applies it; occupancy training here is not augmented either.)"""

from __future__ import annotations

import numpy as np

SCALE_RANGE = (0.95, 1.05)
TRANSLATION_STD = 0.1


def augment_points(points: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Return a transformed copy of points [N, C>=3] (columns 3.. unchanged)."""
    out = points.copy()
    angle = rng.uniform(-np.pi, np.pi)
    c, s = np.cos(angle), np.sin(angle)
    x, y = out[:, 0].copy(), out[:, 1].copy()
    out[:, 0], out[:, 1] = c * x - s * y, s * x + c * y
    flip = rng.integers(0, 4)  # 0 none, 1 x, 2 y, 3 both
    if flip & 1:
        out[:, 0] = -out[:, 0]
    if flip & 2:
        out[:, 1] = -out[:, 1]
    out[:, :2] *= rng.uniform(*SCALE_RANGE)
    out[:, :3] += rng.normal(0.0, TRANSLATION_STD, 3).astype(out.dtype)
    return out
