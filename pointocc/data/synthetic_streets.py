"""The street of a synthetic scene: a ground height field given analytically.

Rays and voxels query the same one, so points and occupancy agree on the ground. `_make_street`
draws the road cross-section (lanes, median, parking lane, kerbs, tree lawns, sidewalks, the area
beyond and its patches, an optional cross street); `_Street.ground` gives the ground height and
class under any (x, y) of the LiDAR frame, `_Street.marking` the painted lines.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .synthetic_classes import DRIVEABLE_SURFACE, OTHER_FLAT, SIDEWALK, TERRAIN


@dataclass(frozen=True)
class _Street:
    """Road geometry. Lateral offset d is measured from the road centre line, positive to +x.

    The centre line is x_c(y) = x0 + slope * y + curvature * y^2 / 2 (a gentle parabola).
    Cross-section from the centre: raised median (other_flat) up to `median`, lanes, parking
    lane, kerb at `half`, then per side a tree lawn (terrain), a sidewalk and the area beyond
    (its own class, with rectangular patches). Side index 0 is d < 0, 1 is d >= 0.
    """

    road_z: float
    x0: float
    slope: float
    curvature: float
    lane_width: float
    lanes: int
    median: float
    parking: float
    kerb: float
    lawn: np.ndarray
    walk: np.ndarray
    beyond: np.ndarray
    cross_y: float | None
    cross_half: float
    cross_walk: float
    wave: tuple[float, float, float, float, float]
    patches: tuple[tuple[float, float, float, float, int], ...]

    @property
    def half(self) -> float:
        """Kerb-to-centre half width of the carriageway."""
        return self.median + self.lanes * self.lane_width + self.parking

    @property
    def top(self) -> float:
        """Highest ground height anywhere (z)."""
        return self.road_z + self.kerb + self.wave[0]

    def edge(self, side: int) -> float:
        """Lateral distance of the outer sidewalk edge on one side (0: d < 0, 1: d >= 0)."""
        return self.half + float(self.lawn[side] + self.walk[side])

    def slope_at(self, y: np.ndarray | float) -> np.ndarray | float:
        return self.slope + self.curvature * y

    def lateral(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Signed lateral offset d of points (x, y) from the centre line."""
        centre = self.x0 + self.slope * y + 0.5 * self.curvature * y * y
        return (x - centre) / np.sqrt(1.0 + self.slope_at(y) ** 2)

    def world(self, s: float, v: float) -> tuple[float, float]:
        """The point at station s (its y) and lateral offset v; inverse of `lateral`."""
        centre = self.x0 + self.slope * s + 0.5 * self.curvature * s * s
        return centre + v * math.sqrt(1.0 + self.slope_at(s) ** 2), s

    def heading(self, s: float) -> float:
        """Yaw of the road direction (+y way) at station s."""
        return math.atan2(1.0, self.slope_at(s))

    def in_cross(self, s: float, margin: float) -> bool:
        """Whether station s lies within the cross street corridor plus a margin."""
        return self.cross_y is not None and abs(s - self.cross_y) < self.cross_half + margin

    def ground(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Ground height and class under points.

        Args:
            x, y: float [...] coordinates.

        Returns:
            (height float64 [...], class uint8 [...]).
        """
        x, y = np.broadcast_arrays(x, y)
        d = self.lateral(x, y)
        a = np.abs(d)
        side = (d >= 0).astype(np.intp)
        cls = self.beyond[side].astype(np.uint8)
        for s0, s1, d0, d1, patch_cls in self.patches:
            cls[(y >= s0) & (y < s1) & (d >= d0) & (d < d1)] = patch_cls
        inner = self.half + self.lawn[side]
        cls[a < inner + self.walk[side]] = SIDEWALK
        cls[a < inner] = TERRAIN
        if self.cross_y is not None:
            b = np.abs(y - self.cross_y)
            cls[(b < self.cross_half + self.cross_walk) & (a >= self.half)] = SIDEWALK
            in_cross = b < self.cross_half
            cls[in_cross] = DRIVEABLE_SURFACE
        else:
            in_cross = np.zeros(d.shape, bool)
        cls[a < self.half] = DRIVEABLE_SURFACE
        cls[(a < self.median) & ~in_cross] = OTHER_FLAT

        # Everything but the carriageway is raised by the kerb; terrain undulates above that.
        height = np.where(cls == DRIVEABLE_SURFACE, self.road_z, self.road_z + self.kerb)
        amp, fx, fy, px, py = self.wave
        bumps = amp * 0.5 * (1.0 + np.sin(fx * x + px) * np.sin(fy * y + py))
        height = height + np.where(cls == TERRAIN, bumps, 0.0)
        return height, cls

    def marking(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Bool [...]: painted lines (lane dividers, edge lines, zebra) on the main road."""
        d = self.lateral(x, y)
        a = np.abs(d)
        lines = np.zeros(d.shape, bool)
        dashed = np.mod(y, 12.0) < 4.0
        if self.median == 0.0:
            lines |= a < 0.08
        for k in range(1, self.lanes):
            lines |= (np.abs(a - self.median - k * self.lane_width) < 0.07) & dashed
        lines |= np.abs(a - self.median - self.lanes * self.lane_width) < 0.08
        if self.cross_y is not None:
            for sign in (-1.0, 1.0):
                zebra_y = self.cross_y + sign * (self.cross_half + 2.0)
                lines |= (np.abs(y - zebra_y) < 1.5) & (np.mod(d, 1.2) < 0.6)
            lines &= np.abs(y - self.cross_y) >= self.cross_half
        return lines & (a < self.half) & (a >= self.median)


def _make_street(rng: np.random.Generator, sensor_height: float) -> _Street:
    """Draw the road cross-section, the ego lane and the ground patches."""
    lanes = int(rng.integers(1, 3))
    lane_width = rng.uniform(3.0, 3.6)
    median = rng.uniform(0.6, 1.5) if lanes == 2 and rng.random() < 0.4 else 0.0
    parking = rng.uniform(2.0, 2.5) if rng.random() < 0.75 else 0.0
    slope = rng.uniform(-0.06, 0.06)
    curvature = rng.uniform(-1.0, 1.0) / 400.0
    ego_v = median + (rng.integers(0, lanes) + 0.5) * lane_width
    lawn = np.where(rng.random(2) < 0.5, rng.uniform(1.0, 3.0, 2), 0.0)
    walk = rng.uniform(1.8, 4.0, 2)
    beyond = rng.choice([TERRAIN, OTHER_FLAT, SIDEWALK], size=2, p=[0.55, 0.2, 0.25])
    half = median + lanes * lane_width + parking
    cross = rng.random() < 0.5
    cross_y = float(rng.choice([-1.0, 1.0]) * rng.uniform(14.0, 45.0)) if cross else None
    wave = (
        rng.uniform(0.03, 0.12),
        rng.uniform(0.1, 0.5),
        rng.uniform(0.1, 0.5),
        rng.uniform(0, 2 * np.pi),
        rng.uniform(0, 2 * np.pi),
    )
    patches = []
    for _ in range(int(rng.integers(2, 6))):
        sign = rng.choice([-1.0, 1.0])
        side = int(sign > 0)
        start = half + lawn[side] + walk[side] + rng.uniform(0.0, 3.0)
        width = rng.uniform(5.0, 20.0)
        d0, d1 = (start, start + width) if sign > 0 else (-start - width, -start)
        s0 = rng.uniform(-60.0, 50.0)
        patch_cls = int(rng.choice([OTHER_FLAT, DRIVEABLE_SURFACE, TERRAIN], p=[0.5, 0.3, 0.2]))
        patches.append((s0, s0 + rng.uniform(8.0, 30.0), d0, d1, patch_cls))
    return _Street(
        road_z=-sensor_height,
        x0=-ego_v * math.sqrt(1.0 + slope**2),
        slope=slope,
        curvature=curvature,
        lane_width=lane_width,
        lanes=lanes,
        median=median,
        parking=parking,
        kerb=rng.uniform(0.10, 0.18),
        lawn=lawn,
        walk=walk,
        beyond=beyond,
        cross_y=cross_y,
        cross_half=rng.uniform(3.5, 6.5),
        cross_walk=rng.uniform(1.8, 3.0),
        wave=wave,
        patches=tuple(patches),
    )
