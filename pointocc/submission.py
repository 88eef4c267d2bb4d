"""An occupancy prediction as one sample of an Occ3D-nuScenes submission.

The prediction lives on the config's LiDAR-frame grid (OpenOccupancy: 512 x 512 x 40 over
[-51.2, -51.2, -5, 51.2, 51.2, 3] m); Occ3D's voxels are 200 x 200 x 16 of 0.4 m over
[-40, -40, -1, 40, 40, 5.4] m in the EGO frame. Each Occ3D voxel centre is moved into the LiDAR
frame with the sample's LIDAR_TOP calibration and takes the predicted voxel holding it
(`pointocc.data.occ3d.lidar_grid_to_occ3d`, nearest voxel); empty becomes free (17), and Occ3D
voxels that the prediction does not cover (above the LiDAR grid's top, 3 m over the sensor) are
written free too. PointOcc predicts no `others` (0), so the values are 1..17.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from pointocc_runtime.config import PointOccConfig
from pointocc_runtime.formats import OCC3D_FREE, save_occ3d_submission

from .data.occ3d import lidar_grid_to_occ3d


def read_lidar_calib(path: str | Path) -> dict[str, Any]:
    """The LIDAR_TOP `calibrated_sensor` record (translation, rotation w x y z) from a JSON file:
    the record itself, or a document holding it under `lidar_calibrated_sensor`."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no calibration file at {path}")
    doc = json.loads(path.read_text())
    record = doc.get("lidar_calibrated_sensor", doc) if isinstance(doc, dict) else None
    if not isinstance(record, dict) or not {"translation", "rotation"} <= set(record):
        raise ValueError(
            f"{path.name}: expected a calibrated_sensor record with translation and rotation "
            "(or one under lidar_calibrated_sensor)"
        )
    return record


def occ3d_submission(
    pred: np.ndarray, config: PointOccConfig, lidar_calib: dict[str, Any] | np.ndarray
) -> np.ndarray:
    """uint8 [200, 200, 16] Occ3D semantics of a LiDAR-frame prediction (see the module)."""
    if tuple(pred.shape) != tuple(config.occ_size):
        raise ValueError(
            f"prediction of shape {list(pred.shape)} does not match config {config.name!r}'s grid "
            f"{list(config.occ_size)}"
        )
    return lidar_grid_to_occ3d(pred, config.occ_range, lidar_calib, outside=OCC3D_FREE)


def write_occ3d_submission(
    folder: str | Path,
    sample_token: str,
    pred: np.ndarray,
    config: PointOccConfig,
    lidar_calib: dict[str, Any] | np.ndarray,
) -> Path:
    """Resample a prediction onto Occ3D's voxels and write `<folder>/<sample_token>.npz`."""
    return save_occ3d_submission(folder, sample_token, occ3d_submission(pred, config, lidar_calib))
