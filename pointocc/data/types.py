"""The types every data source shares: the frame it yields and the error it raises."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


class SourceError(ValueError):
    """A data source that cannot be opened; the message says what was expected and found."""


@dataclass(frozen=True)
class Frame:
    """One LiDAR sweep and its labels.

    Attributes:
        name: an identifier (file stem or scene seed).
        points: float32 [N, 4] or [N, 5].
        point_labels: uint8 [N], 16-class ids, 0 = ignore; or None.
        occupancy: uint8 [X, Y, Z] (config.occ_size), 0 = empty, 255 = ignore; or None.
        point_instances: uint16 [N] instance ids (0 = none), where the source has them; or None.
    """

    name: str
    points: np.ndarray
    point_labels: np.ndarray | None = None
    occupancy: np.ndarray | None = None
    point_instances: np.ndarray | None = None
