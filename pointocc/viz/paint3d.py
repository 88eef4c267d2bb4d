"""A perspective picture of an occupancy grid, painted with numpy.

Only voxels with a face towards the camera and no occupied neighbour on that face are drawn
(the top face, the -y face, the side face that looks at the camera's x), each as a square splat
of its projected size, shaded by the face it shows. A depth buffer keeps the nearest splat per
pixel: one integer key per splat, depth (millimetres) above the colour index, reduced with
`np.minimum.at`, so the result does not depend on the order of the writes. Pixels where the
depth jumps by more than two voxels are darkened, which outlines the objects.

A full 512 x 512 x 40 grid paints in well under a second (`benchmarks/render.py`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pointocc_runtime.config import PointOccConfig

from .paint import BACKGROUND, IGNORE, SHADES, class_palette

#: The largest splat edge in pixels (near voxels of a close camera).
MAX_SPLAT = 12
#: How much darker an outline pixel is drawn.
OUTLINE = 0.55
_NO_HIT = np.iinfo(np.int64).max
_COLOURS = 64  # colour index = class * 3 + shade < 64


@dataclass(frozen=True)
class Camera:
    """A pinhole camera: position and axes in the grid's frame, focal length and principal
    point in pixels, picture size (width, height)."""

    position: np.ndarray
    right: np.ndarray
    up: np.ndarray
    forward: np.ndarray
    focal: float
    centre: tuple[float, float]
    size: tuple[int, int]

    def project(self, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Float [N, 3] metric points -> (u, v, depth) float64 [N] each (u right, v down)."""
        rel = np.asarray(xyz, np.float64) - self.position
        depth = rel @ self.forward
        u = self.centre[0] + self.focal * (rel @ self.right) / depth
        v = self.centre[1] - self.focal * (rel @ self.up) / depth
        return u, v, depth


def grid_camera(
    config: PointOccConfig,
    size: tuple[int, int] = (960, 600),
    elevation_deg: float = 38.0,
    distance: float = 1.25,
    margin: int = 8,
    z_range: tuple[float, float] | None = None,
) -> Camera:
    """A camera behind (-y) and above the grid, looking at its centre, fitted to the picture.

    Args:
        config: gives the grid's box (occ_range).
        size: picture (width, height) in pixels.
        elevation_deg: the camera's height above the horizon as seen from the grid centre.
        distance: camera distance from the centre in grid diagonals.
        margin: pixels kept free around the projected box.
        z_range: (bottom, top) metres of the box to fit (default the grid's; see
            `occupied_z_range`).
    """
    lo, hi = np.array(config.occ_range[:3], float), np.array(config.occ_range[3:], float)
    if z_range is not None:
        lo[2], hi[2] = z_range
    target = (lo + hi) / 2
    el = math.radians(elevation_deg)
    back = np.array([0.0, -math.cos(el), math.sin(el)])
    position = target + distance * np.linalg.norm(hi - lo) * back
    forward = -back
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    unit = Camera(position, right, up, forward, 1.0, (0.0, 0.0), size)
    corners = lo + (hi - lo) * np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)])
    a, b, _ = unit.project(corners)
    b = -b  # v = -focal * up-component: undo the flip to get the upward extent
    w, h = size
    focal = min((w - 2 * margin) / np.ptp(a), (h - 2 * margin) / np.ptp(b))
    centre = (w / 2 - focal * (a.max() + a.min()) / 2, h / 2 + focal * (b.max() + b.min()) / 2)
    return Camera(position, right, up, forward, float(focal), centre, size)


def occupied_z_range(config: PointOccConfig, *grids: np.ndarray | None) -> tuple[float, float]:
    """(bottom, top) metres of the layers holding an occupied voxel in any grid (the whole grid's
    height when none does): fitting the camera to it leaves no empty band below the ground."""
    z0 = config.occ_range[2]
    step = (config.occ_range[5] - z0) / config.occ_size[2]
    layers = np.zeros(config.occ_size[2], bool)
    for grid in grids:
        if grid is not None:
            layers |= ((grid != 0) & (grid != IGNORE)).any(axis=(0, 1))
    if not layers.any():
        return float(z0), float(config.occ_range[5])
    used = np.flatnonzero(layers)
    return float(z0 + used[0] * step), float(z0 + (used[-1] + 1) * step)


def visible_voxels(grid: np.ndarray, split_x: int) -> tuple[np.ndarray, np.ndarray]:
    """The occupied voxels with an open face towards the camera, and the face each shows.

    Args:
        grid: uint8 [X, Y, Z] labels (0 empty, 255 ignored: neither is drawn).
        split_x: voxels with x index below it show their +x face, the others their -x face
            (the camera's x position in voxels).

    Returns:
        (int64 [V, 3] voxel indices, uint8 [V] shade: 0 top, 1 front (-y), 2 side).
    """
    occ = (grid != 0) & (grid != IGNORE)
    top = occ.copy()
    top[:, :, :-1] &= ~occ[:, :, 1:]
    front = occ.copy()
    front[:, 1:, :] &= ~occ[:, :-1, :]
    side = occ.copy()
    s = min(max(split_x, 0), grid.shape[0])
    side[: max(s - 1, 0)] &= ~occ[1:s]
    side[s + 1 :] &= ~occ[s:-1]
    index = np.argwhere(top | front | side)
    i, j, k = index.T
    shade = np.where(top[i, j, k], 0, np.where(front[i, j, k], 1, 2)).astype(np.uint8)
    return index, shade


def paint_voxels(
    grid: np.ndarray, config: PointOccConfig, camera: Camera | None = None
) -> np.ndarray:
    """The perspective picture of an occupancy grid.

    Args:
        grid: uint8 [X, Y, Z] labels over config.occ_range.
        config: the class colours and the grid's box.
        camera: default `grid_camera(config)`; pass the same camera to compare two grids.

    Returns:
        uint8 [H, W, 3].
    """
    camera = camera or grid_camera(config)
    w, h = camera.size
    lo = np.array(config.occ_range[:3], float)
    step = (np.array(config.occ_range[3:], float) - lo) / np.array(config.occ_size)
    split_x = math.ceil((camera.position[0] - lo[0]) / step[0] - 0.5)
    index, shade = visible_voxels(grid, split_x)
    cls = grid[tuple(index.T)].astype(np.int64)
    u, v, depth = camera.project(lo + (index + 0.5) * step)
    splat = np.clip(np.ceil(camera.focal * step.max() / depth), 1, MAX_SPLAT).astype(np.int64)
    key = np.round(depth * 1e3).astype(np.int64) * _COLOURS + cls * 3 + shade
    u0 = np.round(u - splat / 2).astype(np.int64)
    v0 = np.round(v - splat / 2).astype(np.int64)
    buffer = np.full(h * w, _NO_HIT, np.int64)
    for s in np.unique(splat):
        sel = splat == s
        us, vs, ks = u0[sel], v0[sel], key[sel]
        for dy in range(s):
            for dx in range(s):
                px, py = us + dx, vs + dy
                ok = (px >= 0) & (px < w) & (py >= 0) & (py < h)
                np.minimum.at(buffer, py[ok] * w + px[ok], ks[ok])
    return _shade(buffer.reshape(h, w), config, step.max())


def _shade(buffer: np.ndarray, config: PointOccConfig, voxel: float) -> np.ndarray:
    """Colours of a depth buffer of keys, outlines where the depth jumps."""
    palette = class_palette(config).astype(np.float64)
    colours = np.zeros((_COLOURS, 3))
    for c in range(min(config.num_classes, _COLOURS // 3)):
        for s, f in enumerate(SHADES):
            colours[c * 3 + s] = palette[c] * f
    hit = buffer != _NO_HIT
    image = np.empty((*buffer.shape, 3), np.float64)
    image[:] = BACKGROUND
    image[hit] = colours[buffer[hit] % _COLOURS]
    depth = np.where(hit, buffer // _COLOURS, np.int64(1) << 40).astype(np.float64)
    jump = 2e3 * voxel
    edge = np.zeros(buffer.shape, bool)
    edge[:, :-1] |= np.abs(depth[:, 1:] - depth[:, :-1]) > jump
    edge[:-1, :] |= np.abs(depth[1:, :] - depth[:-1, :]) > jump
    image[edge & hit] *= OUTLINE
    return np.round(image).astype(np.uint8)
