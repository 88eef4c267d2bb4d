"""Class ids of the synthetic scenes and the raw LiDAR intensity of each class's surface.

The ids are the nuScenes-16 challenge classes (`NUSCENES16_CLASSES`), 0 left for empty.
"""

from __future__ import annotations

import numpy as np

BARRIER, BICYCLE, BUS, CAR, CONSTRUCTION_VEHICLE, MOTORCYCLE, PEDESTRIAN = range(1, 8)
TRAFFIC_CONE, TRAILER, TRUCK = range(8, 11)
DRIVEABLE_SURFACE, OTHER_FLAT, SIDEWALK, TERRAIN, MANMADE, VEGETATION = range(11, 17)

# Typical raw intensity per class, close to the medians of a labelled nuScenes key frame (cars
# are dark but vary a lot per paint; cones and signs are retro-reflective). Index = class id.
_INTENSITY = np.array(
    [0, 33, 25, 20, 12, 25, 20, 40, 60, 25, 22, 9, 14, 18, 30, 20, 12], dtype=np.float64
)
_MARKING_INTENSITY = 70.0
