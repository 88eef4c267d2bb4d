"""Procedural street scenes seen by a simulated 32-beam spinning LiDAR, with dense ground truth.

`make_scene(seed)` lays out a random street (road with lanes and markings, kerbs, sidewalks, tree
lawns, terrain and other-flat patches, an optional cross street and raised median), buildings,
walls, hedges, trees, lamp posts, traffic signs and lights, moving and parked cars, trucks, buses,
trailers, construction vehicles, motorcycles, bicycles, pedestrians, barriers and traffic cones.
It then casts the rays of a nuScenes-like LIDAR_TOP (32 beams from -30.67 to +10.67 degrees,
1084 azimuth steps) against that scene and voxelises the same solids into an OpenOccupancy-style
grid, so the points, their labels and the occupancy agree by construction.

Conventions (docs/model.md, "Cylindrical partition" and "Outputs"):
- LiDAR frame as nuScenes LIDAR_TOP: x right, y forward, z up, sensor at the origin
  `sensor_height` (1.84 m, the nuScenes calibration) above the road, so the road is at z = -1.84.
  The street runs roughly along +y; the ego vehicle drives in one of its forward lanes.
- Points float32 [N, 5] = (x, y, z, intensity 0..255 (integer valued), ring 0..31), ordered by
  firing (azimuth-major, ring fastest) like a `.pcd.bin`; ring 0 is the lowest beam.
- Classes are the nuScenes-16 challenge ids (`NUSCENES16_CLASSES`): points carry 1..16, never 0;
  the occupancy grid uses 0 for empty.
- Occupancy uint8 [X, Y, Z] indexed [x, y, z] over `occ_range`: a voxel holds the class of the
  solid that intersects it (exact box / cylinder / ellipsoid against voxel tests), objects painted
  over the ground. The ground is the voxel layer(s) its surface passes through.
- Boxes float32 [M, 7] = (x, y, z_bottom, length, width, height, yaw) of the instance classes
  1..10, length along the heading, yaw counter-clockwise from +x (the mmdet3d LiDAR convention).

Measured at the default sizes (512 x 512 x 40 grid, 32 x 1084 rays) on a shared 2-core CPU
(load average about 1.8), seeds 0..29: 0.10 s per scene on average (0.08-0.13 s), 27.7k-33.1k
points per scene (median 30.9k; a nuScenes key frame has about 34.7k, a quarter of them within
1 m of the sensor, which this scene has no ego car to return). A scene's points show 13 classes
(median; 9-16); the rarest, trailer and barrier, are in 42% and 58% of seeds 0..49, and seeds
0..9 together cover all 16.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

BARRIER, BICYCLE, BUS, CAR, CONSTRUCTION_VEHICLE, MOTORCYCLE, PEDESTRIAN = range(1, 8)
TRAFFIC_CONE, TRAILER, TRUCK = range(8, 11)
DRIVEABLE_SURFACE, OTHER_FLAT, SIDEWALK, TERRAIN, MANMADE, VEGETATION = range(11, 17)

#: Elevation of the lowest and highest beam of the HDL-32E that nuScenes uses (degrees).
BEAM_ELEVATION_RANGE_DEG = (-30.67, 10.67)
SENSOR_HEIGHT = 1.84
#: The OpenOccupancy grid: 0.2 m voxels, indexed [x, y, z] (docs/model.md, "Outputs").
OCC_SIZE = (512, 512, 40)
OCC_RANGE = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)

# Typical raw intensity per class, close to the medians of a labelled nuScenes key frame (cars
# are dark but vary a lot per paint; cones and signs are retro-reflective). Index = class id.
_INTENSITY = np.array(
    [0, 33, 25, 20, 12, 25, 20, 40, 60, 25, 22, 9, 14, 18, 30, 20, 12], dtype=np.float64
)
_MARKING_INTENSITY = 70.0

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


@dataclass(frozen=True, eq=False)
class Scene:
    """One synthetic LiDAR frame with its labels and occupancy ground truth (arrays read-only).

    Attributes:
        seed: the seed that made it; `make_scene(seed)` with the same options returns it again.
        points: float32 [N, 5] (x, y, z, intensity 0..255, ring 0..beams-1), LiDAR frame.
        labels: uint8 [N], class 1..16 per point.
        occupancy: uint8 [X, Y, Z], 0 = empty, else the class occupying the voxel.
        boxes: float32 [M, 7] (x, y, z_bottom, length, width, height, yaw) of instance objects.
        box_labels: uint8 [M], class 1..10 of each box.
    """

    seed: int
    points: np.ndarray
    labels: np.ndarray
    occupancy: np.ndarray
    boxes: np.ndarray = field(default_factory=lambda: np.zeros((0, 7), np.float32))
    box_labels: np.ndarray = field(default_factory=lambda: np.zeros(0, np.uint8))


def make_scene(
    seed: int,
    occ_size: tuple[int, int, int] = OCC_SIZE,
    occ_range: tuple[float, float, float, float, float, float] = OCC_RANGE,
    beams: int = 32,
    azimuth_steps: int = 1084,
    max_range: float = 70.0,
    *,
    sensor_height: float = SENSOR_HEIGHT,
    range_noise: float = 0.02,
    dropout: float = 0.03,
) -> Scene:
    """Generate one street scene and its simulated LiDAR sweep.

    The layout depends only on `seed` (and `sensor_height`); the sensor options change how it is
    seen, not what is there, so one seed gives the same street at every resolution.

    Args:
        seed: non-negative integer; equal seeds and options give identical arrays.
        occ_size: occupancy grid (X, Y, Z) in voxels.
        occ_range: (x_min, y_min, z_min, x_max, y_max, z_max) of the grid, metres.
        beams: number of beams, elevations spread evenly over `BEAM_ELEVATION_RANGE_DEG`.
        azimuth_steps: rays per beam and revolution.
        max_range: returns farther than this (metres, after noise) are dropped.
        sensor_height: height of the sensor above the road. Keep the road away from a voxel
            boundary of the grid (the default puts it 4 cm below the one at -1.8 m).
        range_noise: standard deviation of the range noise, metres.
        dropout: fraction of returns lost at random; far returns are lost a little more often.

    Returns:
        The scene: points [N, 5], labels [N], occupancy [X, Y, Z], boxes [M, 7], box_labels [M].
    """
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    if beams < 1 or azimuth_steps < 1 or max_range <= 0:
        raise ValueError("beams and azimuth_steps must be >= 1 and max_range > 0")
    if len(occ_size) != 3 or min(occ_size) < 1 or len(occ_range) != 6:
        raise ValueError(f"occ_size needs 3 positive ints and occ_range 6 floats: {occ_size}")
    # Separate streams: the layout must not change with the sensor options.
    layout_seq, sensor_seq = np.random.SeedSequence(int(seed)).spawn(2)
    layout_rng = np.random.default_rng(layout_seq)
    street = _make_street(layout_rng, sensor_height)
    solids = _Layout(layout_rng, street).build()
    points, labels = _scan(
        np.random.default_rng(sensor_seq),
        street,
        solids,
        beams,
        azimuth_steps,
        max_range,
        range_noise,
        dropout,
    )
    occupancy = _voxelise(street, solids, tuple(int(n) for n in occ_size), occ_range)
    arrays = (points, labels, occupancy, solids.objects, solids.object_cls)
    for array in arrays:
        array.setflags(write=False)
    return Scene(int(seed), *arrays)


def scenes(n: int, seed: int = 0, **options) -> Iterator[Scene]:
    """Yield `make_scene(seed + i, **options)` for i in 0..n-1."""
    for i in range(n):
        yield make_scene(seed + i, **options)


# ---------------------------------------------------------------------------------------------
# The street: a ground height field given analytically, so rays and voxels query the same one.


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


# ---------------------------------------------------------------------------------------------
# Solids: yaw-rotated boxes, vertical cylinders and axis-aligned ellipsoids.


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


_Pose = tuple[float, float, float, float]  # (x, y, z_bottom, yaw) of an object's frame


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


# -- instance object shapes: parts inside [-l/2, l/2] x [-w/2, w/2] x [0, h] of the pose frame


def _car(lay: _Layout, pose: _Pose, ln: float, wd: float, ht: float, **_) -> None:
    paint = lay.intensity(CAR, 0.6)
    axle = 0.5 * ln - 0.8
    for x in (-axle, axle):
        lay.box(pose, CAR, paint, (x - 0.35, x + 0.35), (-0.5 * wd, 0.5 * wd), (0.0, 0.35))
    lay.box(pose, CAR, paint, (-0.5 * ln, 0.5 * ln), (-0.5 * wd, 0.5 * wd), (0.3, 0.58 * ht))
    lay.box(
        pose,
        CAR,
        paint,
        (-0.38 * ln, 0.22 * ln),
        (0.12 - 0.5 * wd, 0.5 * wd - 0.12),
        (0.58 * ht, ht),
    )


def _truck(lay: _Layout, pose: _Pose, ln: float, wd: float, ht: float, **_) -> None:
    paint = lay.intensity(TRUCK)
    y = (-0.5 * wd, 0.5 * wd)
    lay.box(pose, TRUCK, paint, (0.5 * ln - 2.3, 0.5 * ln), y, (0.5, min(ht, 3.1)))
    lay.box(pose, TRUCK, paint, (-0.5 * ln, 0.5 * ln - 2.5), y, (1.0, ht))
    lay.box(pose, TRUCK, paint, (0.5 * ln - 1.9, 0.5 * ln - 0.7), y, (0.0, 0.55))
    lay.box(pose, TRUCK, paint, (0.3 - 0.5 * ln, 2.5 - 0.5 * ln), y, (0.0, 1.0))


def _bus(lay: _Layout, pose: _Pose, ln: float, wd: float, ht: float, **_) -> None:
    paint = lay.intensity(BUS)
    y = (-0.5 * wd, 0.5 * wd)
    lay.box(pose, BUS, paint, (-0.5 * ln, 0.5 * ln), y, (0.35, ht))
    for x in (0.5 * ln - 2.6, 1.6 - 0.5 * ln):
        lay.box(pose, BUS, paint, (x - 0.5, x + 0.5), y, (0.0, 0.4))


def _trailer(lay: _Layout, pose: _Pose, ln: float, wd: float, ht: float, **_) -> None:
    paint = lay.intensity(TRAILER)
    y = (-0.5 * wd, 0.5 * wd)
    lay.box(pose, TRAILER, paint, (-0.5 * ln, 0.5 * ln), y, (1.15, ht))
    lay.box(pose, TRAILER, paint, (0.4 - 0.5 * ln, 2.8 - 0.5 * ln), y, (0.0, 1.15))
    lay.box(
        pose,
        TRAILER,
        paint,
        (0.5 * ln - 2.8, 0.5 * ln - 2.5),
        (0.2 - 0.5 * wd, 0.5 * wd - 0.2),
        (0.0, 1.15),
    )


def _construction(lay: _Layout, pose: _Pose, ln: float, wd: float, ht: float, **_) -> None:
    paint = lay.intensity(CONSTRUCTION_VEHICLE)
    lay.box(
        pose, CONSTRUCTION_VEHICLE, paint, (-0.5 * ln, 0.5 * ln), (-0.5 * wd, 0.5 * wd), (0.0, 1.0)
    )
    lay.box(
        pose,
        CONSTRUCTION_VEHICLE,
        paint,
        (-0.5 * ln, 0.05 * ln),
        (-0.5 * wd, 0.1 * wd),
        (1.0, 0.85 * ht),
    )
    lay.box(pose, CONSTRUCTION_VEHICLE, paint, (0.05 * ln, 0.5 * ln), (-0.3, 0.3), (1.0, ht))


def _two_wheeler(cls: int):
    """Motorcycle or bicycle: a thin wheel plane, a body, handlebars and optionally a rider."""

    def build(
        lay: _Layout, pose: _Pose, ln: float, wd: float, ht: float, rider: bool = False
    ) -> None:
        paint = lay.intensity(cls)
        motor = cls == MOTORCYCLE
        wheel_h, body_w = (0.65, 0.25) if motor else (0.75, 0.06)
        lay.box(
            pose,
            cls,
            paint,
            (-0.5 * ln, 0.5 * ln),
            (-0.12, 0.12) if motor else (-0.06, 0.06),
            (0.0, wheel_h),
        )
        lay.box(pose, cls, paint, (-0.3 * ln, 0.3 * ln), (-body_w, body_w), (0.4, wheel_h + 0.25))
        top = min(ht, wheel_h + 0.4)
        lay.box(pose, cls, paint, (0.2 * ln, 0.3 * ln), (-0.5 * wd, 0.5 * wd), (wheel_h + 0.2, top))
        if rider and ht > wheel_h + 0.5:
            radius = min(0.25, 0.5 * wd - 0.02)
            lay.cylinder(pose, cls, paint, (-0.05 * ln, 0.0), radius, (wheel_h, ht))

    return build


def _pedestrian(lay: _Layout, pose: _Pose, ln: float, wd: float, ht: float, **_) -> None:
    paint = lay.intensity(PEDESTRIAN, 0.5)
    r = 0.5 * ln
    lay.cylinder(pose, PEDESTRIAN, paint, (0.0, 0.0), 0.75 * r, (0.0, 0.48 * ht))
    lay.cylinder(pose, PEDESTRIAN, paint, (0.0, 0.0), r, (0.48 * ht, 0.84 * ht))
    lay.cylinder(pose, PEDESTRIAN, paint, (0.0, 0.0), 0.45 * r, (0.84 * ht, ht))


def _barrier(lay: _Layout, pose: _Pose, ln: float, wd: float, ht: float, **_) -> None:
    paint = lay.intensity(BARRIER)
    x = (-0.5 * ln, 0.5 * ln)
    lay.box(pose, BARRIER, paint, x, (-0.5 * wd, 0.5 * wd), (0.0, 0.3 * ht))
    lay.box(pose, BARRIER, paint, x, (-0.3 * wd, 0.3 * wd), (0.3 * ht, ht))


def _cone(lay: _Layout, pose: _Pose, ln: float, wd: float, ht: float, **_) -> None:
    paint = float(lay.rng.uniform(40.0, 120.0))  # reflective collar
    lay.box(pose, TRAFFIC_CONE, paint, (-0.5 * ln, 0.5 * ln), (-0.5 * wd, 0.5 * wd), (0.0, 0.04))
    for r, z0, z1 in ((0.15, 0.04, 0.35), (0.1, 0.35, 0.7), (0.05, 0.7, 1.0)):
        lay.cylinder(pose, TRAFFIC_CONE, paint, (0.0, 0.0), r, (z0 * ht, z1 * ht))


_BUILDERS = {
    BARRIER: _barrier,
    BICYCLE: _two_wheeler(BICYCLE),
    BUS: _bus,
    CAR: _car,
    CONSTRUCTION_VEHICLE: _construction,
    MOTORCYCLE: _two_wheeler(MOTORCYCLE),
    PEDESTRIAN: _pedestrian,
    TRAFFIC_CONE: _cone,
    TRAILER: _trailer,
    TRUCK: _truck,
}


# ---------------------------------------------------------------------------------------------
# Ray casting.


def _scan(
    rng: np.random.Generator,
    street: _Street,
    solids: _Solids,
    beams: int,
    steps: int,
    max_range: float,
    range_noise: float,
    dropout: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Cast every ray, keep the nearest hit, add noise and dropout.

    Returns:
        points float32 [N, 5] in firing order, labels uint8 [N].
    """
    elev = np.radians(np.linspace(*BEAM_ELEVATION_RANGE_DEG, beams))
    step = 2.0 * np.pi / steps
    az0 = -np.pi + rng.uniform(0.0, step)  # the spin phase differs from frame to frame
    az = az0 + step * np.arange(steps)
    dirs = np.empty((beams, steps, 3))
    dirs[..., 0] = np.cos(elev)[:, None] * np.cos(az)[None, :]
    dirs[..., 1] = np.cos(elev)[:, None] * np.sin(az)[None, :]
    dirs[..., 2] = np.sin(elev)[:, None]
    dirs = dirs.reshape(-1, 3)  # ray r = beam * steps + azimuth index

    best_t = np.full(len(dirs), np.inf)
    best_cls = np.zeros(len(dirs), np.uint8)
    best_int = np.zeros(len(dirs))
    kinds = (
        (solids.boxes, solids.box_cls, solids.box_int, _box_bounds, _hit_boxes),
        (solids.cylinders, solids.cyl_cls, solids.cyl_int, _cyl_bounds, _hit_cylinders),
        (solids.ellipsoids, solids.ell_cls, solids.ell_int, _ell_bounds, _hit_ellipsoids),
    )
    hits = []
    for params, cls, inten, bounds, hit in kinds:
        if not len(params):
            continue
        prim, ray = _candidates(bounds(params), elev, az0, steps, max_range)
        t = hit(dirs[ray], params[prim])
        ok = np.isfinite(t)
        prim, ray, t = prim[ok], ray[ok], t[ok]
        np.minimum.at(best_t, ray, t)
        hits.append((ray, t, cls[prim], inten[prim]))
    for ray, t, cls, inten in hits:
        win = t == best_t[ray]
        best_cls[ray[win]] = cls[win]
        best_int[ray[win]] = inten[win]

    t_ground, cls_ground, int_ground = _hit_ground(street, dirs, best_t, max_range)
    nearer = t_ground < best_t
    best_t[nearer] = t_ground[nearer]
    best_cls[nearer] = cls_ground[nearer]
    best_int[nearer] = int_ground[nearer]

    rays = np.flatnonzero(np.isfinite(best_t))
    t = best_t[rays] + rng.normal(0.0, range_noise, len(rays))
    lost = rng.random(len(rays)) < dropout * (0.7 + 1.5 * (t / max_range) ** 2)
    keep = ~lost & (t > 0.5) & (t <= max_range)
    rays, t = rays[keep], t[keep]
    inten = best_int[rays] * rng.lognormal(0.0, 0.25, len(rays)) + rng.normal(0, 1.0, len(rays))

    beam, k = np.divmod(rays, steps)
    order = np.argsort(k * beams + beam, kind="stable")  # firing order, like a .pcd.bin
    points = np.empty((len(rays), 5), np.float32)
    points[:, :3] = dirs[rays] * t[:, None]
    points[:, 3] = np.clip(np.round(inten), 0, 255)
    points[:, 4] = beam
    return points[order], best_cls[rays][order]


def _box_bounds(p: np.ndarray) -> np.ndarray:
    """[M, 5] (cx, cy, xy radius, z0, z1) of boxes."""
    return np.stack(
        [p[:, 0], p[:, 1], np.hypot(p[:, 3], p[:, 4]), p[:, 2] - p[:, 5], p[:, 2] + p[:, 5]], 1
    )


def _cyl_bounds(p: np.ndarray) -> np.ndarray:
    return np.stack([p[:, 0], p[:, 1], p[:, 4], p[:, 2], p[:, 3]], 1)


def _ell_bounds(p: np.ndarray) -> np.ndarray:
    radius = np.maximum(p[:, 3], p[:, 4])
    return np.stack([p[:, 0], p[:, 1], radius, p[:, 2] - p[:, 5], p[:, 2] + p[:, 5]], 1)


def _candidates(
    bounds: np.ndarray, elev: np.ndarray, az0: float, steps: int, max_range: float
) -> tuple[np.ndarray, np.ndarray]:
    """(primitive, ray) pairs whose ray passes through the primitive's bounding cylinder's view.

    Each primitive is tested only against the beams and azimuths its bounding cylinder spans,
    which cuts the work from all rays x all primitives to a few hundred thousand pairs.
    """
    step = 2.0 * np.pi / steps
    cx, cy, r, z0, z1 = bounds.T
    rho = np.hypot(cx, cy)
    near = np.maximum(rho - r, 1e-3)
    far = rho + r
    inside = rho <= r
    emin = np.where(z0 < 0, np.arctan2(z0, near), np.arctan2(z0, far))
    emax = np.where(z1 > 0, np.arctan2(z1, near), np.arctan2(z1, far))
    b0 = np.searchsorted(elev, emin - 1e-6, "left")
    nb = np.searchsorted(elev, emax + 1e-6, "right") - b0
    half = np.arcsin(np.clip(r / np.maximum(rho, 1e-9), 0.0, 1.0)) + step
    centre = np.arctan2(cy, cx)
    k0 = np.floor((centre - half - az0) / step).astype(np.int64)
    na = np.ceil((centre + half - az0) / step).astype(np.int64) - k0 + 1
    full = inside | (na >= steps)
    k0 = np.where(full, 0, k0)
    na = np.where(full, steps, na)
    counts = np.where(near < max_range, nb * na, 0)
    prim = np.repeat(np.arange(len(bounds)), counts)
    local = np.arange(len(prim)) - np.repeat(np.cumsum(counts) - counts, counts)
    beam = b0[prim] + local // na[prim]
    k = (k0[prim] + local % na[prim]) % steps
    return prim, beam * steps + k


def _hit_boxes(d: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Entry distance of rays from the origin into yaw-rotated boxes (slab method), inf if none.

    Args:
        d: [P, 3] unit ray directions.
        p: [P, 7] boxes (cx, cy, cz, half length, half width, half height, yaw).
    """
    c, s = np.cos(p[:, 6]), np.sin(p[:, 6])
    # The ray origin (the sensor) and direction expressed in the box frame.
    o = np.stack([-(c * p[:, 0] + s * p[:, 1]), s * p[:, 0] - c * p[:, 1], -p[:, 2]], 1)
    dl = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], 1)
    dl = np.where(np.abs(dl) < 1e-12, 1e-12, dl)
    t1 = (-p[:, 3:6] - o) / dl
    t2 = (p[:, 3:6] - o) / dl
    t_in = np.minimum(t1, t2).max(1)
    t_out = np.maximum(t1, t2).min(1)
    return np.where((t_in <= t_out) & (t_in > 0), t_in, np.inf)


def _hit_cylinders(d: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Entry distance into vertical cylinders [P, 5] (cx, cy, z0, z1, r): side wall or caps."""
    a = d[:, 0] ** 2 + d[:, 1] ** 2
    b = -(p[:, 0] * d[:, 0] + p[:, 1] * d[:, 1])
    c = p[:, 0] ** 2 + p[:, 1] ** 2 - p[:, 4] ** 2
    disc = b * b - a * c
    with np.errstate(invalid="ignore", divide="ignore"):
        t_side = (-b - np.sqrt(np.maximum(disc, 0.0))) / a
    z = t_side * d[:, 2]
    ok = (disc >= 0) & (a > 1e-12) & (t_side > 0) & (z >= p[:, 2]) & (z <= p[:, 3])
    best = np.where(ok, t_side, np.inf)
    dz = np.where(np.abs(d[:, 2]) < 1e-12, 1e-12, d[:, 2])
    # A ray can only enter through the cap that faces it: the bottom going up, the top going down.
    for cap, facing in ((p[:, 2], dz > 0), (p[:, 3], dz < 0)):
        t = cap / dz
        inside = (t * d[:, 0] - p[:, 0]) ** 2 + (t * d[:, 1] - p[:, 1]) ** 2 <= p[:, 4] ** 2
        best = np.where(facing & inside & (t > 0) & (t < best), t, best)
    return best


def _hit_ellipsoids(d: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Entry distance into axis-aligned ellipsoids [P, 6] (cx, cy, cz, rx, ry, rz)."""
    o = -p[:, :3] / p[:, 3:6]
    dl = d / p[:, 3:6]
    a = (dl * dl).sum(1)
    b = (o * dl).sum(1)
    c = (o * o).sum(1) - 1.0
    disc = b * b - a * c
    t = (-b - np.sqrt(np.maximum(disc, 0.0))) / a
    return np.where((disc >= 0) & (t > 0), t, np.inf)


def _hit_ground(
    street: _Street, dirs: np.ndarray, blocked: np.ndarray, max_range: float, samples: int = 16
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """First crossing of downward rays with the ground height field.

    The ground lies between the road level and `street.top`, so each downward ray meets it
    between the distances where it crosses those two heights: march that interval in `samples`
    steps, then bisect the first step that ends below ground.

    Returns:
        (t [R] (inf where no hit before `blocked` or max_range), class uint8 [R], intensity [R]).
    """
    n = len(dirs)
    t_hit = np.full(n, np.inf)
    cls = np.zeros(n, np.uint8)
    inten = np.zeros(n)
    dz = dirs[:, 2]
    with np.errstate(divide="ignore"):
        t_top = np.where(dz < 0, (street.top + 1e-3) / dz, np.inf)
    rays = np.flatnonzero((t_top < blocked) & (t_top < max_range + 1.0))
    if not len(rays):
        return t_hit, cls, inten
    d = dirs[rays]
    lo = t_top[rays]
    hi = (street.road_z - 1e-3) / d[:, 2]  # below road level: surely under the ground
    frac = np.linspace(0.0, 1.0, samples)
    t = lo[:, None] + (hi - lo)[:, None] * frac[None, :]
    height, _ = street.ground(d[:, None, 0] * t, d[:, None, 1] * t)
    first = np.argmax(d[:, None, 2] * t <= height, axis=1)
    lo = np.take_along_axis(t, np.maximum(first - 1, 0)[:, None], 1)[:, 0]
    hi = np.take_along_axis(t, first[:, None], 1)[:, 0]
    for _ in range(10):
        mid = 0.5 * (lo + hi)
        below = d[:, 2] * mid <= street.ground(d[:, 0] * mid, d[:, 1] * mid)[0]
        hi = np.where(below, mid, hi)
        lo = np.where(below, lo, mid)
    x, y = d[:, 0] * hi, d[:, 1] * hi
    _, ground_cls = street.ground(x, y)
    base = _INTENSITY[ground_cls]
    base = np.where(
        street.marking(x, y) & (ground_cls == DRIVEABLE_SURFACE), _MARKING_INTENSITY, base
    )
    hit = hi < blocked[rays]
    t_hit[rays[hit]] = hi[hit]
    cls[rays[hit]] = ground_cls[hit]
    inten[rays[hit]] = base[hit]
    return t_hit, cls, inten


# ---------------------------------------------------------------------------------------------
# Occupancy.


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
