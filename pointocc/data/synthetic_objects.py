"""The shapes of a synthetic scene's instance objects (classes 1..10): each class's builder
paints its parts as boxes and cylinders inside [-l/2, l/2] x [-w/2, w/2] x [0, h] of the
object's pose frame, through whatever layout it is given (`_Painter`; `synthetic_layout._Layout`
is the one that places them)."""

from __future__ import annotations

from typing import Protocol

import numpy as np

from .synthetic_classes import (
    BARRIER,
    BICYCLE,
    BUS,
    CAR,
    CONSTRUCTION_VEHICLE,
    MOTORCYCLE,
    PEDESTRIAN,
    TRAFFIC_CONE,
    TRAILER,
    TRUCK,
)

_Pose = tuple[float, float, float, float]  # (x, y, z_bottom, yaw) of an object's frame


class _Painter(Protocol):
    """What a builder paints through: the layout's random generator, intensities and solids."""

    rng: np.random.Generator

    def intensity(self, cls: int, spread: float = 0.4) -> float: ...

    def box(self, pose: _Pose, cls: int, inten: float, x: tuple, y: tuple, z: tuple) -> None: ...

    def cylinder(
        self, pose: _Pose, cls: int, inten: float, at: tuple, radius: float, z: tuple
    ) -> None: ...


# -- instance object shapes: parts inside [-l/2, l/2] x [-w/2, w/2] x [0, h] of the pose frame


def _car(lay: _Painter, pose: _Pose, ln: float, wd: float, ht: float, **_) -> None:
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


def _truck(lay: _Painter, pose: _Pose, ln: float, wd: float, ht: float, **_) -> None:
    paint = lay.intensity(TRUCK)
    y = (-0.5 * wd, 0.5 * wd)
    lay.box(pose, TRUCK, paint, (0.5 * ln - 2.3, 0.5 * ln), y, (0.5, min(ht, 3.1)))
    lay.box(pose, TRUCK, paint, (-0.5 * ln, 0.5 * ln - 2.5), y, (1.0, ht))
    lay.box(pose, TRUCK, paint, (0.5 * ln - 1.9, 0.5 * ln - 0.7), y, (0.0, 0.55))
    lay.box(pose, TRUCK, paint, (0.3 - 0.5 * ln, 2.5 - 0.5 * ln), y, (0.0, 1.0))


def _bus(lay: _Painter, pose: _Pose, ln: float, wd: float, ht: float, **_) -> None:
    paint = lay.intensity(BUS)
    y = (-0.5 * wd, 0.5 * wd)
    lay.box(pose, BUS, paint, (-0.5 * ln, 0.5 * ln), y, (0.35, ht))
    for x in (0.5 * ln - 2.6, 1.6 - 0.5 * ln):
        lay.box(pose, BUS, paint, (x - 0.5, x + 0.5), y, (0.0, 0.4))


def _trailer(lay: _Painter, pose: _Pose, ln: float, wd: float, ht: float, **_) -> None:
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


def _construction(lay: _Painter, pose: _Pose, ln: float, wd: float, ht: float, **_) -> None:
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
        lay: _Painter, pose: _Pose, ln: float, wd: float, ht: float, rider: bool = False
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


def _pedestrian(lay: _Painter, pose: _Pose, ln: float, wd: float, ht: float, **_) -> None:
    paint = lay.intensity(PEDESTRIAN, 0.5)
    r = 0.5 * ln
    lay.cylinder(pose, PEDESTRIAN, paint, (0.0, 0.0), 0.75 * r, (0.0, 0.48 * ht))
    lay.cylinder(pose, PEDESTRIAN, paint, (0.0, 0.0), r, (0.48 * ht, 0.84 * ht))
    lay.cylinder(pose, PEDESTRIAN, paint, (0.0, 0.0), 0.45 * r, (0.84 * ht, ht))


def _barrier(lay: _Painter, pose: _Pose, ln: float, wd: float, ht: float, **_) -> None:
    paint = lay.intensity(BARRIER)
    x = (-0.5 * ln, 0.5 * ln)
    lay.box(pose, BARRIER, paint, x, (-0.5 * wd, 0.5 * wd), (0.0, 0.3 * ht))
    lay.box(pose, BARRIER, paint, x, (-0.3 * wd, 0.3 * wd), (0.3 * ht, ht))


def _cone(lay: _Painter, pose: _Pose, ln: float, wd: float, ht: float, **_) -> None:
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
