"""Procedural street scenes seen by a simulated 32-beam spinning LiDAR, with dense ground truth.

`make_scene(seed)` lays out a random street (road with lanes and markings, kerbs, sidewalks, tree
lawns, terrain and other-flat patches, an optional cross street and raised median), buildings,
walls, hedges, trees, lamp posts, traffic signs and lights, moving and parked cars, trucks, buses,
trailers, construction vehicles, motorcycles, bicycles, pedestrians, barriers and traffic cones.
It then casts the rays of a nuScenes-like LIDAR_TOP (32 beams from -30.67 to +10.67 degrees,
1084 azimuth steps) against that scene and voxelises the same solids into an OpenOccupancy-style
grid, so the points, their labels and the occupancy agree by construction.

This module composes the steps: the street (`synthetic_streets`), the solids laid out on it
(`synthetic_layout`), the simulated LiDAR (`synthetic_raycast`) and the voxelisation
(`synthetic_voxels`), over the class ids of `synthetic_classes`; their public names, and the ray
tests, stay importable from here.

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

Its cost and what a scene holds (points, classes per seed): docs/model.md, "Data sources".
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

from .synthetic_classes import (  # noqa: F401  (importable from here)
    BARRIER,
    BICYCLE,
    BUS,
    CAR,
    CONSTRUCTION_VEHICLE,
    DRIVEABLE_SURFACE,
    MANMADE,
    MOTORCYCLE,
    OTHER_FLAT,
    PEDESTRIAN,
    SIDEWALK,
    TERRAIN,
    TRAFFIC_CONE,
    TRAILER,
    TRUCK,
    VEGETATION,
)
from .synthetic_layout import _Layout
from .synthetic_raycast import (  # noqa: F401  (importable from here)
    BEAM_ELEVATION_RANGE_DEG,
    SENSOR_HEIGHT,
    _hit_boxes,
    _hit_cylinders,
    _hit_ellipsoids,
    _hit_ground,
    _scan,
)
from .synthetic_streets import _make_street
from .synthetic_voxels import OCC_RANGE, OCC_SIZE, _voxelise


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
