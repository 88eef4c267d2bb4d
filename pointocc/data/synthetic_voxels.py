"""The occupancy ground truth of a synthetic scene: its ground and solids voxelised.

`_voxelise` paints the voxels the ground surface passes through, then every solid (exact box /
cylinder / ellipsoid against voxel tests), into a dense [X, Y, Z] class grid.
"""

from __future__ import annotations

import math

import numpy as np

from .synthetic_layout import _Solids
from .synthetic_streets import _Street

#: The OpenOccupancy grid: 0.2 m voxels, indexed [x, y, z] (docs/model.md, "Outputs").
OCC_SIZE = (512, 512, 40)
OCC_RANGE = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)


def _voxelise(street: _Street, solids: _Solids, size: tuple[int, int, int], bounds) -> np.ndarray:
    """Paint the ground layer, then every solid, into a dense [X, Y, Z] class grid."""
    lo = np.asarray(bounds[:3], np.float64)
    vox = (np.asarray(bounds[3:], np.float64) - lo) / np.asarray(size)
    occ = np.zeros(size, np.uint8)
    _paint_ground(occ, street, lo, vox)
    columns = occ.reshape(-1, size[2])  # a view: one row per (x, y) column
    for p, c in zip(solids.boxes, solids.box_cls):
        _paint_box(columns, size, lo, vox, p, c)
    for p, c in zip(solids.cylinders, solids.cyl_cls):
        _paint_cylinder(columns, size, lo, vox, p, c)
    for p, c in zip(solids.ellipsoids, solids.ell_cls):
        _paint_ellipsoid(occ, lo, vox, p, c)
    return occ


def _paint_ground(occ: np.ndarray, street: _Street, lo: np.ndarray, vox: np.ndarray) -> None:
    """The voxels the ground surface passes through: per column, from the lowest to the highest
    ground height over its corners and centre (two layers at kerbs and voxel-boundary slopes)."""
    nx, ny, nz = occ.shape
    xe = lo[0] + vox[0] * np.arange(nx + 1)
    ye = lo[1] + vox[1] * np.arange(ny + 1)
    corner, _ = street.ground(xe[:, None], ye[None, :])
    centre, cls = street.ground(
        0.5 * (xe[:-1, None] + xe[1:, None]), 0.5 * (ye[None, :-1] + ye[None, 1:])
    )
    quads = (corner[:-1, :-1], corner[1:, :-1], corner[:-1, 1:], corner[1:, 1:], centre)
    k0 = np.floor((np.minimum.reduce(quads) - lo[2]) / vox[2]).astype(np.int64)
    k1 = np.floor((np.maximum.reduce(quads) - lo[2]) / vox[2]).astype(np.int64)
    for offset in range(int((k1 - k0).max()) + 1):
        k = k0 + offset
        ix, iy = np.nonzero((k <= k1) & (k >= 0) & (k < nz))
        occ[ix, iy, k[ix, iy]] = cls[ix, iy]


def _index_range(lo: float, vox: float, n: int, a: float, b: float) -> tuple[int, int]:
    """Indices [i0, i1) of voxels along one axis that intersect [a, b], clipped to the grid."""
    i0 = max(int(np.floor((a - lo) / vox)), 0)
    i1 = min(int(np.floor((b - lo) / vox)) + 1, n)
    return i0, i1


def _paint_columns(columns, size, ix, iy, z_range, lo, vox, cls) -> None:
    k0, k1 = _index_range(lo[2], vox[2], size[2], *z_range)
    if k0 < k1 and len(ix):
        columns[ix * size[1] + iy, k0:k1] = cls


def _paint_box(columns, size, lo, vox, p, cls) -> None:
    """Columns whose square overlaps the rotated footprint (separating axes), then the z span."""
    cx, cy, cz, hl, hw, hh, yaw = p
    c, s = abs(math.cos(yaw)), abs(math.sin(yaw))
    ex, ey = hl * c + hw * s, hl * s + hw * c  # half size of the footprint's bounding box
    x0, x1 = _index_range(lo[0], vox[0], size[0], cx - ex, cx + ex)
    y0, y1 = _index_range(lo[1], vox[1], size[1], cy - ey, cy + ey)
    if x0 >= x1 or y0 >= y1:
        return
    ix, iy = np.meshgrid(np.arange(x0, x1), np.arange(y0, y1), indexing="ij")
    dx = lo[0] + (ix + 0.5) * vox[0] - cx
    dy = lo[1] + (iy + 0.5) * vox[1] - cy
    cs, sn = math.cos(yaw), math.sin(yaw)
    along, across = cs * dx + sn * dy, -sn * dx + cs * dy
    hx, hy = 0.5 * vox[0], 0.5 * vox[1]
    keep = (np.abs(along) <= hl + hx * c + hy * s) & (np.abs(across) <= hw + hx * s + hy * c)
    _paint_columns(columns, size, ix[keep], iy[keep], (cz - hh, cz + hh), lo, vox, cls)


def _paint_cylinder(columns, size, lo, vox, p, cls) -> None:
    """Columns whose square comes within the radius of the axis, then the z span."""
    cx, cy, z0, z1, r = p
    x0, x1 = _index_range(lo[0], vox[0], size[0], cx - r, cx + r)
    y0, y1 = _index_range(lo[1], vox[1], size[1], cy - r, cy + r)
    if x0 >= x1 or y0 >= y1:
        return
    ix, iy = np.meshgrid(np.arange(x0, x1), np.arange(y0, y1), indexing="ij")
    gx = np.maximum(np.abs(lo[0] + (ix + 0.5) * vox[0] - cx) - 0.5 * vox[0], 0.0)
    gy = np.maximum(np.abs(lo[1] + (iy + 0.5) * vox[1] - cy) - 0.5 * vox[1], 0.0)
    keep = gx * gx + gy * gy <= r * r
    _paint_columns(columns, size, ix[keep], iy[keep], (z0, z1), lo, vox, cls)


def _paint_ellipsoid(occ, lo, vox, p, cls) -> None:
    """Voxels whose nearest point to the centre lies inside (exact for axis-aligned ellipsoids:
    the scaled distance to a box is minimised axis by axis)."""
    centre, radii = p[:3], p[3:6]
    ranges = [
        _index_range(lo[a], vox[a], occ.shape[a], centre[a] - radii[a], centre[a] + radii[a])
        for a in range(3)
    ]
    if any(i0 >= i1 for i0, i1 in ranges):
        return
    gap = []
    for a, (i0, i1) in enumerate(ranges):
        offset = np.abs(lo[a] + (np.arange(i0, i1) + 0.5) * vox[a] - centre[a])
        gap.append((np.maximum(offset - 0.5 * vox[a], 0.0) / radii[a]) ** 2)
    inside = gap[0][:, None, None] + gap[1][None, :, None] + gap[2][None, None, :] <= 1.0
    block = occ[tuple(slice(i0, i1) for i0, i1 in ranges)]
    block[inside] = cls
