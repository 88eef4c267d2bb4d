"""Occ3D-nuScenes ground truth and the frame change needed to score LiDAR-frame predictions.

Occ3D-nuScenes stores one `labels.npz` per sample with `semantics`, `mask_lidar` and `mask_camera`,
uint8 [200, 200, 16] indexed [x, y, z]: 0.4 m voxels over [-40, -40, -1, 40, 40, 5.4] metres in the
EGO frame of the sample. Semantics: 0 = others, 1..16 = the nuScenes-16 classes, 17 = free. The
masks are 1 where the voxel is observed by the LiDAR / the cameras.

PointOcc predicts in the LiDAR frame (e.g. the OpenOccupancy grid), so a prediction must be
resampled onto the Occ3D voxels before scoring: `lidar_grid_to_occ3d`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .nuscenes import pose_matrix

OCC3D_SIZE: tuple[int, int, int] = (200, 200, 16)
OCC3D_RANGE: tuple[float, ...] = (-40.0, -40.0, -1.0, 40.0, 40.0, 5.4)
OCC3D_VOXEL = 0.4
OCC3D_FREE = 17
OCC3D_KEYS: tuple[str, ...] = ("semantics", "mask_lidar", "mask_camera")


def read_occ3d(npz: str | Path) -> dict[str, np.ndarray]:
    """Read an Occ3D `labels.npz`.

    Returns:
        {"semantics", "mask_lidar", "mask_camera"}: uint8 [200, 200, 16] each ([x, y, z]);
        semantics 0..17 (17 = free), masks 0/1.

    Raises:
        ValueError: a missing key, a wrong shape, or values out of range.
    """
    with np.load(npz) as f:
        missing = [k for k in OCC3D_KEYS if k not in f.files]
        if missing:
            raise ValueError(
                f"{npz}: missing {missing}; expected keys {OCC3D_KEYS}, found {f.files}"
            )
        out = {k: np.asarray(f[k]) for k in OCC3D_KEYS}
    for key, value in out.items():
        if value.shape != OCC3D_SIZE:
            raise ValueError(f"{npz}: {key} must be {OCC3D_SIZE}, found {value.shape}")
        out[key] = value.astype(np.uint8, copy=False)
    if out["semantics"].max() > OCC3D_FREE:
        raise ValueError(f"{npz}: semantics must be 0..17, found max {out['semantics'].max()}")
    for key in ("mask_lidar", "mask_camera"):
        if out[key].max() > 1:
            raise ValueError(f"{npz}: {key} must be 0/1, found max {out[key].max()}")
    return out


def occ3d_voxel_centers() -> np.ndarray:
    """Centres of the Occ3D voxels in the EGO frame: float64 [200, 200, 16, 3] (x, y, z metres)."""
    axes = [OCC3D_RANGE[a] + (np.arange(OCC3D_SIZE[a]) + 0.5) * OCC3D_VOXEL for a in range(3)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1)


def lidar_grid_to_occ3d(
    pred: np.ndarray,
    pred_range: Sequence[float],
    lidar_calib: Mapping[str, Any] | np.ndarray,
    *,
    empty: int = 0,
    free: int = OCC3D_FREE,
    outside: int = 255,
) -> np.ndarray:
    """Resample a LiDAR-frame occupancy prediction onto the Occ3D EGO-frame grid.

    For every Occ3D voxel, its centre c (EGO frame) is moved into the LiDAR frame,
    p = inverse(T_ego_from_lidar) @ c, and the prediction voxel containing p is read:
    index floor((p - pred_min) / pred_voxel) per axis, with pred_voxel = (max - min) / size
    (nearest neighbour, no interpolation). The value `empty` of the prediction becomes `free`
    (Occ3D's 17); other values are copied; Occ3D voxels whose centre falls outside the
    prediction grid get `outside` (255, to be ignored by the metric). The class ids are not
    otherwise translated: PointOcc's 1..16 are the nuScenes-16 classes that Occ3D uses too.

    Args:
        pred: integer [X, Y, Z] prediction over `pred_range` in the LiDAR frame, indexed [x, y, z].
        pred_range: [x_min, y_min, z_min, x_max, y_max, z_max] in metres (LiDAR frame).
        lidar_calib: the LiDAR `calibrated_sensor` record of the sample (translation, rotation
            w, x, y, z: LiDAR -> EGO), or the float [4, 4] LiDAR -> EGO matrix.
        empty: the prediction's empty value.
        free: the value written for empty predictions.
        outside: the value written where the prediction does not cover the Occ3D voxel.

    Returns:
        uint8 [200, 200, 16] in the Occ3D layout, comparable with `semantics` under its masks.
    """
    pred = np.asarray(pred)
    if pred.ndim != 3:
        raise ValueError(f"pred must be a [X, Y, Z] grid, found shape {pred.shape}")
    lo = np.asarray(pred_range[:3], np.float64)
    hi = np.asarray(pred_range[3:], np.float64)
    if lo.shape != (3,) or hi.shape != (3,) or np.any(hi <= lo):
        raise ValueError(
            f"pred_range must be [x0, y0, z0, x1, y1, z1] with x1 > x0, found {pred_range}"
        )
    if isinstance(lidar_calib, np.ndarray):
        if lidar_calib.shape != (4, 4):
            raise ValueError(f"a LiDAR -> EGO matrix must be [4, 4], found {lidar_calib.shape}")
        ego_from_lidar = lidar_calib.astype(np.float64)
    else:
        ego_from_lidar = pose_matrix(lidar_calib)
    lidar_from_ego = np.linalg.inv(ego_from_lidar)
    centers = occ3d_voxel_centers().reshape(-1, 3)
    p = centers @ lidar_from_ego[:3, :3].T + lidar_from_ego[:3, 3]
    size = np.asarray(pred.shape)
    idx = np.floor((p - lo) / ((hi - lo) / size)).astype(np.int64)
    inside = np.all((idx >= 0) & (idx < size), axis=1)
    out = np.full(len(centers), outside, np.uint8)
    values = pred[tuple(idx[inside].T)]
    out[inside] = np.where(values == empty, free, values).astype(np.uint8)
    return out.reshape(OCC3D_SIZE)
