"""The layout of a synthetic scene: the solids placed on its street.

`_Layout(rng, street).build()` places buildings, walls, hedges, trees, street furniture, traffic,
parked vehicles and vulnerable road users as yaw-rotated boxes, vertical cylinders and
axis-aligned ellipsoids (`_Solids`), drawing from the layout generator in a fixed order, and
records the instance boxes of the objects of classes 1..10.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .synthetic_classes import (
    _INTENSITY,
    BARRIER,
    BICYCLE,
    BUS,
    CAR,
    CONSTRUCTION_VEHICLE,
    MANMADE,
    MOTORCYCLE,
    PEDESTRIAN,
    TRAFFIC_CONE,
    TRAILER,
    TRUCK,
    VEGETATION,
)
from .synthetic_objects import _BUILDERS, _Pose
from .synthetic_streets import _Street

# Sizes (length, width, height) in metres, each a (low, high) range, close to nuScenes boxes.
_VEHICLE_SIZES = {
    CAR: ((3.9, 5.1), (1.7, 2.0), (1.4, 1.9)),
    TRUCK: ((5.5, 10.0), (2.2, 2.6), (2.6, 3.8)),
    BUS: ((10.0, 13.0), (2.5, 2.7), (3.0, 3.5)),
    TRAILER: ((7.0, 13.0), (2.4, 2.6), (3.4, 4.0)),
    CONSTRUCTION_VEHICLE: ((4.0, 7.0), (2.2, 2.8), (2.8, 3.6)),
    MOTORCYCLE: ((1.8, 2.3), (0.7, 0.9), (1.1, 1.3)),
    BICYCLE: ((1.6, 1.9), (0.5, 0.7), (1.0, 1.2)),
}

# Painting order of the occupancy: later classes overwrite earlier ones where solids touch.
_PAINT_ORDER = {MANMADE: 0, VEGETATION: 1}


@dataclass(frozen=True)
class _Solids:
    """All primitives of a scene, one row each.

    boxes [B, 7] (cx, cy, cz, half length, half width, half height, yaw); cylinders [C, 5]
    (cx, cy, z0, z1, radius); ellipsoids [E, 6] (cx, cy, cz, rx, ry, rz); each with a class
    (uint8) and a base intensity (float64). objects [M, 7] / object_cls [M]: instance boxes.
    """

    boxes: np.ndarray
    box_cls: np.ndarray
    box_int: np.ndarray
    cylinders: np.ndarray
    cyl_cls: np.ndarray
    cyl_int: np.ndarray
    ellipsoids: np.ndarray
    ell_cls: np.ndarray
    ell_int: np.ndarray
    objects: np.ndarray
    object_cls: np.ndarray


class _Layout:
    """Places the scene's solids on a street, drawing from the layout generator in a fixed order."""

    def __init__(self, rng: np.random.Generator, street: _Street) -> None:
        self.rng = rng
        self.st = street
        self.boxes: list[tuple[float, ...]] = []
        self.cyls: list[tuple[float, ...]] = []
        self.ells: list[tuple[float, ...]] = []
        self.objects: list[tuple[float, ...]] = []
        # Footprint circles (x, y, r) of everything but buildings, to keep objects apart.
        self.circles = np.zeros((0, 3))
        # Building footprints in street coordinates (s0, s1, |v| inner, |v| outer, side sign).
        self.lots: list[tuple[float, float, float, float, float]] = []
        # Station intervals kept free of buildings, per side sign.
        self.no_build: dict[float, list[tuple[float, float]]] = {-1.0: [], 1.0: []}

    # -- primitives ---------------------------------------------------------------------------

    def intensity(self, cls: int, spread: float = 0.4) -> float:
        """A per-object base intensity: the class value times a log-normal factor."""
        return float(_INTENSITY[cls] * self.rng.lognormal(0.0, spread))

    def box(self, pose: _Pose, cls: int, inten: float, x: tuple, y: tuple, z: tuple) -> None:
        """A box spanning local x, y, z intervals of an object frame (z from its bottom)."""
        ox, oy, oz, yaw = pose
        c, s = math.cos(yaw), math.sin(yaw)
        lx, ly = 0.5 * (x[0] + x[1]), 0.5 * (y[0] + y[1])
        self.boxes.append(
            (
                ox + c * lx - s * ly,
                oy + s * lx + c * ly,
                oz + 0.5 * (z[0] + z[1]),
                0.5 * (x[1] - x[0]),
                0.5 * (y[1] - y[0]),
                0.5 * (z[1] - z[0]),
                yaw,
                cls,
                inten,
            )
        )

    def cylinder(
        self, pose: _Pose, cls: int, inten: float, at: tuple, radius: float, z: tuple
    ) -> None:
        """A vertical cylinder at local (x, y) of an object frame."""
        ox, oy, oz, yaw = pose
        c, s = math.cos(yaw), math.sin(yaw)
        cx, cy = ox + c * at[0] - s * at[1], oy + s * at[0] + c * at[1]
        self.cyls.append((cx, cy, oz + z[0], oz + z[1], radius, cls, inten))

    def ellipsoid(self, centre: tuple, radii: tuple, cls: int, inten: float) -> None:
        self.ells.append((*centre, *radii, cls, inten))

    # -- bookkeeping --------------------------------------------------------------------------

    def ground_z(self, x: float, y: float) -> float:
        return float(self.st.ground(np.array([x]), np.array([y]))[0][0])

    def pose(self, s: float, v: float, yaw_offset: float = 0.0) -> _Pose:
        """Frame at street coordinates (s, v), on the ground, facing the road direction."""
        x, y = self.st.world(s, v)
        return (x, y, self.ground_z(x, y), self.st.heading(s) + yaw_offset)

    def footprint(self, pose: _Pose, length: float, width: float) -> np.ndarray:
        """Circles [K, 3] covering a length x width rectangle of an object frame."""
        n = max(1, math.ceil(length / width))
        along = np.linspace(-0.5 * (length - width), 0.5 * (length - width), n)
        c, s = math.cos(pose[3]), math.sin(pose[3])
        radius = 0.5 * width * 1.15 if n > 1 else 0.5 * math.hypot(length, width)
        return np.stack([pose[0] + c * along, pose[1] + s * along, np.full(n, radius)], 1)

    def claim(self, circles: np.ndarray, gap: float = 0.2) -> bool:
        """Reserve footprint circles if they overlap nothing reserved (and spare the ego car)."""
        # The ego car: about 1.0 m either side of the sensor and 2.6 m ahead and behind.
        gx = np.maximum(np.abs(circles[:, 0]) - 1.0, 0.0)
        gy = np.maximum(np.abs(circles[:, 1]) - 2.6, 0.0)
        if np.any(np.hypot(gx, gy) < circles[:, 2] + 0.3):
            return False
        if len(self.circles):
            dist = np.hypot(
                circles[:, None, 0] - self.circles[None, :, 0],
                circles[:, None, 1] - self.circles[None, :, 1],
            )
            if np.any(dist < circles[:, None, 2] + self.circles[None, :, 2] + gap):
                return False
        self.circles = np.concatenate([self.circles, circles])
        return True

    def place(
        self, pose: _Pose, cls: int, length: float, width: float, height: float, **kw
    ) -> bool:
        """Claim room for an instance object and build its parts; False if there was no room."""
        if not self.claim(self.footprint(pose, length, width)):
            return False
        self.objects.append((pose[0], pose[1], pose[2], length, width, height, pose[3], cls))
        _BUILDERS[cls](self, pose, length, width, height, **kw)
        return True

    def vehicle_size(self, cls: int) -> tuple[float, float, float]:
        return tuple(float(self.rng.uniform(lo, hi)) for lo, hi in _VEHICLE_SIZES[cls])

    # -- the scene ----------------------------------------------------------------------------

    def build(self) -> _Solids:
        self.construction_site()
        self.divider()
        self.bus_stop()
        self.buildings()
        self.street_furniture()
        self.trees()
        self.traffic()
        self.parked()
        self.vulnerable_road_users()
        return self.solids()

    def construction_site(self) -> None:
        """An off-street site: a construction vehicle behind barriers, cones along the kerb."""
        rng, st = self.rng, self.st
        if rng.random() > 0.6:
            return
        sign = float(rng.choice([-1.0, 1.0]))
        centre = float(rng.choice([-1.0, 1.0]) * rng.uniform(10.0, 35.0))
        length = rng.uniform(14.0, 24.0)
        s0, s1 = centre - 0.5 * length, centre + 0.5 * length
        self.no_build[sign].append((s0 - 1.0, s1 + 1.0))
        edge = st.edge(int(sign > 0))
        for _ in range(int(rng.integers(1, 3))):
            size = self.vehicle_size(CONSTRUCTION_VEHICLE)
            s = rng.uniform(s0 + 4.0, s1 - 4.0)
            pose = self.pose(s, sign * (edge + 2.0 + rng.uniform(1.5, 5.0)), rng.uniform(-3, 3))
            self.place(pose, CONSTRUCTION_VEHICLE, *size)
        s = s0
        while s < s1:
            size = (rng.uniform(1.8, 2.6), rng.uniform(0.4, 0.6), rng.uniform(0.8, 1.1))
            self.place(self.pose(s + 0.5 * size[0], sign * (edge + 0.6)), BARRIER, *size)
            s += size[0] + rng.uniform(0.05, 0.4)
        for s in np.arange(s0, s1, rng.uniform(2.0, 4.0)):
            v = sign * (st.half - 0.4 - rng.uniform(0.0, 0.3))
            self.place(self.pose(s, v), TRAFFIC_CONE, 0.4, 0.4, rng.uniform(0.5, 0.9))

    def divider(self) -> None:
        """On some wide roads without a median, a row of jersey barriers between the directions."""
        rng, st = self.rng, self.st
        if st.lanes < 2 or st.median > 0.0 or rng.random() > 0.35:
            return
        s = rng.uniform(-60.0, 20.0)
        end = s + rng.uniform(15.0, 50.0)
        while s < end:
            if not st.in_cross(s, 1.0):
                size = (rng.uniform(1.8, 2.6), rng.uniform(0.5, 0.6), rng.uniform(0.8, 1.0))
                self.place(self.pose(s + 0.5 * size[0], 0.0), BARRIER, *size)
            s += 2.7

    def bus_stop(self) -> None:
        """A bus at the kerb (in the parking lane if any) and a shelter on the sidewalk."""
        rng, st = self.rng, self.st
        if rng.random() > 0.45:
            return
        s = float(rng.choice([-1.0, 1.0]) * rng.uniform(12.0, 45.0))
        if st.in_cross(s, 10.0):
            return
        size = self.vehicle_size(BUS)
        v = st.half - 0.5 * size[1] - 0.3
        self.place(self.pose(s, v), BUS, *size)
        shelter = self.pose(s, st.half + st.lawn[1] + st.walk[1] - 0.9)
        if self.claim(self.footprint(shelter, 4.0, 1.4)):
            glass = self.intensity(MANMADE)
            # Local +y points to the road here: the back wall stands on the far side.
            self.box(shelter, MANMADE, glass, (-2.0, 2.0), (-0.7, -0.55), (0.0, 2.4))
            self.box(shelter, MANMADE, glass, (-2.0, 2.0), (-0.7, 0.7), (2.3, 2.5))

    def buildings(self) -> None:
        """Blocks of buildings along both sides, with walls or fences in some of the gaps."""
        rng, st = self.rng, self.st
        for sign in (-1.0, 1.0):
            edge = st.edge(int(sign > 0))
            s = -85.0 + rng.uniform(-5.0, 5.0)
            while s < 85.0:
                length = rng.uniform(8.0, 35.0)
                gap = rng.uniform(1.0, 10.0) if rng.random() < 0.6 else 0.3
                if not self.buildable(sign, s, s + length) or rng.random() < 0.1:
                    s += length + gap
                    continue
                self.building(sign, s, length, edge)
                wall = gap > 2.0 and rng.random() < 0.5
                if wall and self.buildable(sign, s + length, s + length + gap):
                    self.wall(sign, s + length, gap, edge)
                s += length + gap

    def buildable(self, sign: float, s0: float, s1: float) -> bool:
        """Whether stations [s0, s1] on one side are clear of the cross street and the site."""
        half = 0.5 * (s1 - s0)
        if self.st.in_cross(s0 + half, half + self.st.cross_walk + 2.0):
            return False
        return not any(a < s1 and s0 < b for a, b in self.no_build[sign])

    def building(self, sign: float, s: float, length: float, edge: float) -> None:
        rng, st = self.rng, self.st
        # Push the facade back where the road bends so that the block's ends stay off the walk.
        bend = abs(st.curvature) * (0.5 * length) ** 2
        setback = rng.uniform(0.3, 6.0) + bend
        depth = rng.uniform(8.0, 20.0)
        height = rng.uniform(3.0, 6.0) if rng.random() < 0.2 else rng.uniform(6.0, 25.0)
        inner = edge + setback
        pose = self.pose(s + 0.5 * length, sign * (inner + 0.5 * depth))
        # Foundations reach below the ground so the block covers the ground voxel layer.
        pose = (pose[0], pose[1], st.road_z - 0.5, pose[3])
        half_l, half_d = 0.5 * length, 0.5 * depth
        top = st.kerb + 0.5 + height
        self.box(
            pose, MANMADE, self.intensity(MANMADE), (-half_l, half_l), (-half_d, half_d), (0, top)
        )
        self.lots.append((s, s + length, inner, inner + depth, sign))
        if setback > 2.0 and rng.random() < 0.35:
            hedge = self.pose(s + 0.5 * length, sign * (inner - 0.8))
            h = rng.uniform(0.6, 1.5)
            self.box(
                hedge,
                VEGETATION,
                self.intensity(VEGETATION),
                (-0.35 * length, 0.35 * length),
                (-0.4, 0.4),
                (-0.1, h),
            )

    def wall(self, sign: float, s: float, length: float, edge: float) -> None:
        pose = self.pose(s + 0.5 * length, sign * (edge + 0.8))
        height = self.rng.uniform(1.0, 2.5)
        half = 0.5 * length - 0.2
        self.box(pose, MANMADE, self.intensity(MANMADE), (-half, half), (-0.1, 0.1), (-0.1, height))

    def street_furniture(self) -> None:
        """Lamp posts along both kerbs, traffic signs, and traffic lights at a cross street."""
        rng, st = self.rng, self.st
        for sign in (-1.0, 1.0):
            s = -75.0 + rng.uniform(0.0, 20.0)
            while s < 75.0:
                if not st.in_cross(s, st.cross_walk + 1.0):
                    self.lamp(self.pose(s, sign * (st.half + 0.5), math.pi if sign < 0 else 0.0))
                s += rng.uniform(20.0, 35.0)
        for _ in range(int(rng.integers(3, 7))):
            sign = float(rng.choice([-1.0, 1.0]))
            s = rng.uniform(-50.0, 50.0)
            v = sign * (st.half + rng.uniform(0.3, st.lawn[int(sign > 0)] + 1.0))
            self.sign(self.pose(s, v, math.pi if sign < 0 else 0.0))
        if st.cross_y is not None:
            for sy in (-1.0, 1.0):
                for sign in (-1.0, 1.0):
                    s = st.cross_y + sy * (st.cross_half + st.cross_walk + 0.5)
                    self.traffic_light(self.pose(s, sign * (st.half + 0.6)))

    def lamp(self, pose: _Pose) -> None:
        rng = self.rng
        if not self.claim(np.array([[pose[0], pose[1], 0.3]])):
            return
        height = rng.uniform(6.0, 9.0)
        inten = self.intensity(MANMADE)
        self.cylinder(pose, MANMADE, inten, (0.0, 0.0), rng.uniform(0.08, 0.13), (-0.1, height))
        # Kerb-side poses face the traffic of their side, so local +y points over the road.
        reach = rng.uniform(1.0, 2.0)
        self.box(pose, MANMADE, inten, (-0.12, 0.12), (0.0, reach), (height - 0.25, height))

    def sign(self, pose: _Pose) -> None:
        if not self.claim(np.array([[pose[0], pose[1], 0.45]])):
            return
        height = self.rng.uniform(2.2, 3.0)
        plate = float(self.rng.uniform(120.0, 250.0))  # retro-reflective sheeting
        self.cylinder(pose, MANMADE, self.intensity(MANMADE), (0.0, 0.0), 0.04, (-0.1, height))
        self.box(pose, MANMADE, plate, (0.05, 0.1), (-0.35, 0.35), (height, height + 0.7))

    def traffic_light(self, pose: _Pose) -> None:
        if not self.claim(np.array([[pose[0], pose[1], 0.4]])):
            return
        height = self.rng.uniform(3.0, 4.5)
        inten = self.intensity(MANMADE)
        self.cylinder(pose, MANMADE, inten, (0.0, 0.0), 0.1, (-0.1, height))
        self.box(pose, MANMADE, inten, (-0.2, 0.2), (-0.2, 0.2), (height, height + 1.0))

    def trees(self) -> None:
        """Avenues on the lawn or by the kerb, plus trees and bushes scattered beyond the walk."""
        rng, st = self.rng, self.st
        for sign in (-1.0, 1.0):
            if rng.random() > 0.7:
                continue
            lawn = st.lawn[int(sign > 0)]
            v = sign * (st.half + (0.5 * lawn if lawn > 1.0 else 0.8))
            s = -75.0 + rng.uniform(0.0, 10.0)
            while s < 75.0:
                if not st.in_cross(s, st.cross_walk + 2.0):
                    self.tree(s + rng.uniform(-0.5, 0.5), v + rng.uniform(-0.2, 0.2))
                s += rng.uniform(7.0, 14.0)
        for _ in range(int(rng.integers(8, 25))):
            sign = float(rng.choice([-1.0, 1.0]))
            s = rng.uniform(-70.0, 70.0)
            v = st.edge(int(sign > 0)) + rng.uniform(1.5, 25.0)
            if st.in_cross(s, st.cross_walk + 1.0) or self.on_lot(s, v, sign, 3.0):
                continue
            if rng.random() < 0.6:
                self.tree(s, sign * v)
            else:
                self.bush(s, sign * v)

    def on_lot(self, s: float, v: float, sign: float, margin: float) -> bool:
        return any(
            sg == sign and a - margin < s < b + margin and v0 - margin < v < v1 + margin
            for a, b, v0, v1, sg in self.lots
        )

    def tree(self, s: float, v: float) -> None:
        rng = self.rng
        pose = self.pose(s, v)
        trunk_r = rng.uniform(0.12, 0.3)
        if not self.claim(np.array([[pose[0], pose[1], trunk_r + 0.4]])):
            return
        trunk = rng.uniform(1.6, 3.5)
        crown = rng.uniform(1.4, 3.2)
        crown_z = rng.uniform(1.2, 2.6)
        inten = self.intensity(VEGETATION)
        self.cylinder(pose, VEGETATION, inten, (0.0, 0.0), trunk_r, (-0.2, trunk + 0.3))
        centre = (pose[0], pose[1], pose[2] + trunk + 0.8 * crown_z)
        self.ellipsoid(centre, (crown, crown * rng.uniform(0.8, 1.2), crown_z), VEGETATION, inten)

    def bush(self, s: float, v: float) -> None:
        pose = self.pose(s, v)
        radius = self.rng.uniform(0.6, 1.6)
        if not self.claim(np.array([[pose[0], pose[1], radius]])):
            return
        rz = self.rng.uniform(0.4, 1.0)
        centre = (pose[0], pose[1], pose[2] + 0.6 * rz)
        self.ellipsoid(centre, (radius, radius, rz), VEGETATION, self.intensity(VEGETATION))

    def traffic(self) -> None:
        """Moving vehicles in every lane, spaced by gaps drawn from a per-scene traffic density."""
        rng, st = self.rng, self.st
        density = rng.uniform(0.3, 1.0)
        kinds = [CAR, TRUCK, BUS, TRAILER, CONSTRUCTION_VEHICLE, MOTORCYCLE]
        probs = np.array([0.72, 0.1, 0.05, 0.05, 0.02, 0.06])
        for sign in (-1.0, 1.0):
            for lane in range(st.lanes):
                v = sign * (st.median + (lane + 0.5) * st.lane_width)
                s = -75.0 + rng.uniform(0.0, 20.0)
                while s < 75.0:
                    cls = int(rng.choice(kinds, p=probs))
                    size = self.vehicle_size(cls)
                    if cls == MOTORCYCLE:  # with its rider
                        size = (size[0], size[1], rng.uniform(1.5, 1.7))
                    lane_v = v + rng.uniform(-0.25, 0.25)
                    yaw = (0.0 if sign > 0 else math.pi) + rng.uniform(-0.03, 0.03)
                    centre = s + 0.5 * size[0]
                    if cls == TRAILER:
                        self.truck_with_trailer(centre, lane_v, yaw, size)
                    else:
                        self.place(self.pose(centre, lane_v, yaw), cls, *size, rider=True)
                    s += size[0] * (2.0 if cls == TRAILER else 1.0)
                    s += rng.uniform(3.0, 12.0) + rng.exponential(20.0 / density)

    def truck_with_trailer(self, s: float, v: float, yaw_offset: float, size: tuple) -> None:
        """A tractor (truck) pulling a trailer (centred at station s) along the lane."""
        ahead = 1.0 if abs(yaw_offset) < 1.0 else -1.0  # the lane's driving direction along s
        tractor = (self.rng.uniform(5.0, 6.5), size[1], self.rng.uniform(3.0, 3.6))
        if self.place(
            self.pose(s + ahead * 0.5 * (size[0] + tractor[0]), v, yaw_offset), TRUCK, *tractor
        ):
            self.place(self.pose(s - ahead * 0.8, v, yaw_offset), TRAILER, *size)

    def parked(self) -> None:
        """Parked vehicles in the parking lanes, or a few on the lots beyond the sidewalk."""
        rng, st = self.rng, self.st
        kinds = [CAR, TRUCK, TRAILER, MOTORCYCLE, CONSTRUCTION_VEHICLE]
        probs = np.array([0.8, 0.07, 0.05, 0.06, 0.02])
        for sign in (-1.0, 1.0):
            if st.parking == 0.0:
                break
            v = sign * (st.half - 0.5 * st.parking)
            s = -75.0 + rng.uniform(0.0, 10.0)
            while s < 75.0:
                if rng.random() < 0.15:
                    s += rng.uniform(5.0, 20.0)
                    continue
                cls = int(rng.choice(kinds, p=probs))
                size = self.vehicle_size(cls)
                if cls == MOTORCYCLE:
                    yaw = math.pi / 2 + rng.uniform(-0.3, 0.3)  # parked across the lane
                    self.place(self.pose(s + 0.5, v, yaw), cls, *size, rider=False)
                    s += 1.2
                    continue
                yaw = (0.0 if sign > 0 else math.pi) + rng.uniform(-0.05, 0.05)
                self.place(self.pose(s + 0.5 * size[0], v, yaw), cls, *size, rider=False)
                s += size[0] + rng.uniform(0.6, 4.0)
        # Rarer kinds get a dedicated chance so that every class shows up across a few scenes.
        if rng.random() < 0.4:
            sign = float(rng.choice([-1.0, 1.0]))
            v = sign * (st.edge(int(sign > 0)) + rng.uniform(3.0, 8.0))
            s = rng.uniform(-40.0, 40.0)
            cls = TRAILER if rng.random() < 0.6 else TRUCK
            if not self.on_lot(s, abs(v), sign, 7.0):
                self.place(self.pose(s, v, rng.uniform(-0.2, 0.2)), cls, *self.vehicle_size(cls))

    def vulnerable_road_users(self) -> None:
        """Pedestrians, bike racks, cyclists and stray cones."""
        rng, st = self.rng, self.st
        for _ in range(int(rng.integers(5, 22))):
            sign = float(rng.choice([-1.0, 1.0]))
            side = int(sign > 0)
            inner = st.half + st.lawn[side]
            v = sign * rng.uniform(inner + 0.3, inner + st.walk[side] - 0.3)
            self.pedestrian(self.pose(rng.uniform(-45.0, 45.0), v, rng.uniform(-np.pi, np.pi)))
        if st.cross_y is not None and rng.random() < 0.6:
            zebra = st.cross_y + rng.choice([-1.0, 1.0]) * (st.cross_half + 2.0)
            for _ in range(int(rng.integers(1, 5))):
                v = rng.uniform(-st.half, st.half)
                self.pedestrian(self.pose(zebra + rng.uniform(-1.0, 1.0), v, math.pi / 2))
        if rng.random() < 0.7:
            sign = float(rng.choice([-1.0, 1.0]))
            side = int(sign > 0)
            v = sign * (st.half + st.lawn[side] + 1.0)
            s = rng.uniform(-35.0, 35.0)
            for k in range(int(rng.integers(2, 7))):
                size = self.vehicle_size(BICYCLE)
                self.place(self.pose(s + 0.75 * k, v, math.pi / 2), BICYCLE, *size, rider=False)
        for _ in range(int(rng.integers(0, 3))):
            size = self.vehicle_size(BICYCLE)
            size = (size[0], size[1], rng.uniform(1.6, 1.8))
            v = st.median + st.lanes * st.lane_width - 0.6
            self.place(self.pose(rng.uniform(-40.0, 40.0), v), BICYCLE, *size, rider=True)
        if rng.random() < 0.35:
            sign = float(rng.choice([-1.0, 1.0]))
            s = rng.uniform(-30.0, 30.0)
            for k in range(int(rng.integers(2, 6))):
                v = sign * (st.half - 0.3 - 0.8 * k * rng.random())
                self.place(self.pose(s + 1.5 * k, v), TRAFFIC_CONE, 0.4, 0.4, rng.uniform(0.5, 0.9))

    def pedestrian(self, pose: _Pose) -> None:
        radius = self.rng.uniform(0.22, 0.32)
        self.place(pose, PEDESTRIAN, 2 * radius, 2 * radius, self.rng.uniform(1.5, 1.95))

    def solids(self) -> _Solids:
        def split(rows: list, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
            table = np.array(rows, dtype=np.float64).reshape(-1, n + 2)
            order = np.argsort([_PAINT_ORDER.get(int(c), 2) for c in table[:, n]], kind="stable")
            table = table[order]
            return table[:, :n], table[:, n].astype(np.uint8), table[:, n + 1]

        objects = np.array(self.objects, dtype=np.float64).reshape(-1, 8)
        return _Solids(
            *split(self.boxes, 7),
            *split(self.cyls, 5),
            *split(self.ells, 6),
            objects=objects[:, :7].astype(np.float32),
            object_cls=objects[:, 7].astype(np.uint8),
        )
