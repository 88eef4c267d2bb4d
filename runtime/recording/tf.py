"""A transform tree from a recording's /tf and /tf_static (or an odometry topic), looked up at
any stamp: each dynamic edge interpolated (linear translation, slerp rotation) and the edges
chained from the fixed frame down to the cloud's frame. numpy only.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Transform:
    """One edge of the tree at one stamp: maps points of `child` into `parent`.

    Attributes:
        parent, child: frame ids (no leading '/').
        stamp_ns: integer nanoseconds.
        translation: (x, y, z) metres.
        rotation: unit quaternion (w, x, y, z), the order the sweep buffer uses.
    """

    parent: str
    child: str
    stamp_ns: int
    translation: tuple[float, float, float]
    rotation: tuple[float, float, float, float]
