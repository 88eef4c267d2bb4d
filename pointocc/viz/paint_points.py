"""Pictures of labelled points: from above, and as a range image (numpy only).

Both painters colour one code per point through a palette (class colours, or the error colours
of `point_errors`) and keep one point per pixel through an integer key reduced with
`np.minimum.at`: from above the highest point wins, in the range image the nearest.
"""

from __future__ import annotations

import math

import numpy as np

from .paint import BACKGROUND, CORRECT, WRONG, TopView, paint_ego, paint_scale_bar

#: Range-image rows when the points carry no ring index.
RANGE_ROWS = 64
#: Range-image columns (azimuth bins over 360 degrees).
RANGE_COLUMNS = 1024


def point_errors(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """uint8 [N] error codes per point: 0 where the ground truth is 0 (unlabelled, not scored),
    `CORRECT` where the labels agree, `WRONG` elsewhere."""
    codes = np.where(pred == gt, CORRECT, WRONG).astype(np.uint8)
    codes[gt == 0] = 0
    return codes


def points_view(extent: float, size: int = 720) -> TopView:
    """A square bird's-eye frame of +-extent metres around the sensor, `size` pixels a side."""
    return TopView((-extent, -extent, extent, extent), 2 * extent / size, (size, size))


def _resolve(shape: tuple[int, int], rows, cols, order_key, codes, dot: int) -> np.ndarray:
    """Per pixel, the code of the point with the smallest key; dot x dot pixels a point.

    Returns:
        int64 [H, W] codes, -1 where no point falls.
    """
    h, w = shape
    key = order_key.astype(np.int64) * 256 + codes
    buffer = np.full(h * w, np.iinfo(np.int64).max, np.int64)
    for dy in range(dot):
        for dx in range(dot):
            r, c = rows + dy, cols + dx
            ok = (r >= 0) & (r < h) & (c >= 0) & (c < w)
            np.minimum.at(buffer, r[ok] * w + c[ok], key[ok])
    hit = buffer != np.iinfo(np.int64).max
    return np.where(hit, buffer % 256, -1).reshape(h, w)


def _colour(codes: np.ndarray, palette: np.ndarray) -> np.ndarray:
    image = np.empty((*codes.shape, 3), np.uint8)
    image[:] = BACKGROUND
    hit = codes >= 0
    image[hit] = palette[codes[hit]]
    return image


def paint_points_top(
    points: np.ndarray, codes: np.ndarray, palette: np.ndarray, view: TopView, dot: int = 2
):
    """Points from above: the highest point of each pixel, the ego vehicle and a scale bar.

    Args:
        points: float [N, >=3] (x, y, z metres).
        codes: uint8 [N] per-point codes (class ids or error codes).
        palette: uint8 [256, 3].
        view: the frame (`points_view`).
        dot: pixels per point along each axis.

    Returns:
        (uint8 [H, W, 3], the scale bar).
    """
    rows, cols = view.pixel(points[:, 0], points[:, 1])
    height = np.round((50.0 - np.clip(points[:, 2], -50.0, 50.0)) * 1e3)  # higher -> smaller key
    image = _colour(_resolve(view.shape, rows, cols, height, codes, dot), palette)
    paint_ego(image, view)
    return image, paint_scale_bar(image, view)


def ring_index(points: np.ndarray) -> np.ndarray | None:
    """The fifth column as int64 ring indices when it holds small non-negative integers (a key
    frame), else None (no fifth column, or time lags of merged sweeps)."""
    if points.shape[1] < 5 or len(points) == 0:
        return None
    ring = points[:, 4]
    if ring.min() < 0 or ring.max() > 255 or not np.all(ring == np.round(ring)):
        return None
    return ring.astype(np.int64)


def range_rows(points: np.ndarray) -> tuple[np.ndarray, int]:
    """The range-image row of every point and the row count.

    With ring indices, one row per ring, ordered by the rings' mean elevation (highest on top);
    otherwise `RANGE_ROWS` rows over the points' elevation range.
    """
    elevation = np.arctan2(points[:, 2], np.hypot(points[:, 0], points[:, 1]))
    ring = ring_index(points)
    if ring is not None:
        rings, inverse = np.unique(ring, return_inverse=True)
        mean = np.bincount(inverse, elevation) / np.bincount(inverse)
        row_of_ring = np.empty(len(rings), np.int64)
        row_of_ring[np.argsort(-mean, kind="stable")] = np.arange(len(rings))
        return row_of_ring[inverse], len(rings)
    lo, hi = float(elevation.min()), float(elevation.max())
    span = max(hi - lo, 1e-6)
    rows = np.round((hi - elevation) / span * (RANGE_ROWS - 1)).astype(np.int64)
    return rows, RANGE_ROWS


def range_columns(points: np.ndarray, columns: int = RANGE_COLUMNS) -> np.ndarray:
    """Azimuth bins: +y (forward in the nuScenes LiDAR frame) in the middle, +x to its right."""
    phi = np.arctan2(points[:, 1], points[:, 0])
    turn = ((math.pi / 2 - phi) / (2 * math.pi) + 0.5) % 1.0
    return np.minimum((turn * columns).astype(np.int64), columns - 1)


def paint_range(
    points: np.ndarray, codes: np.ndarray, palette: np.ndarray, columns: int = RANGE_COLUMNS
) -> np.ndarray:
    """The range image: rows by elevation (ring), columns by azimuth, the nearest point wins.

    Args:
        points: float [N, >=3] (x, y, z, ...); a fifth column of ring indices sets the rows.
        codes: uint8 [N].
        palette: uint8 [256, 3].
        columns: azimuth bins.

    Returns:
        uint8 [rows, columns, 3].
    """
    rows, count = range_rows(points)
    cols = range_columns(points, columns)
    distance = np.round(np.linalg.norm(points[:, :3], axis=1) * 1e3)
    return _colour(_resolve((count, columns), rows, cols, distance, codes, 1), palette)
