"""Occ3D-nuScenes ground truth: scoring LiDAR-frame predictions and training on it.

Occ3D-nuScenes stores one `labels.npz` per sample with `semantics`, `mask_lidar` and `mask_camera`,
uint8 [200, 200, 16] indexed [x, y, z]: 0.4 m voxels over [-40, -40, -1, 40, 40, 5.4] metres in the
EGO frame of the sample. Semantics: 0 = others, 1..16 = the nuScenes-16 classes, 17 = free. The
masks are 1 where the voxel is observed by the LiDAR / the cameras.

PointOcc predicts in the LiDAR frame (e.g. the OpenOccupancy grid), so the two grids differ by the
LIDAR_TOP calibration of the sample:
    - scoring: a prediction is resampled onto the Occ3D voxels, `lidar_grid_to_occ3d`;
    - training: the Occ3D labels are resampled onto a config's LiDAR-frame grid,
      `occ3d_to_lidar_grid`, and `Occ3DSource` serves them as the frames' occupancy.
"""

from __future__ import annotations

import itertools
import zipfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pointocc_runtime.sweeps import pose_matrix

from .grid import FACE_TOLERANCE, check_occ_grid, grid_axes, transform_grid
from .nuscenes import NuScenesSource
from .openoccupancy import OPENOCCUPANCY_RANGE, OPENOCCUPANCY_SIZE
from .types import SourceError

OCC3D_SIZE: tuple[int, int, int] = (200, 200, 16)
OCC3D_RANGE: tuple[float, ...] = (-40.0, -40.0, -1.0, 40.0, 40.0, 5.4)
OCC3D_VOXEL = 0.4
OCC3D_OTHERS = 0
OCC3D_FREE = 17
OCC3D_KEYS: tuple[str, ...] = ("semantics", "mask_lidar", "mask_camera")

#: Training label of voxels that the loss and the metrics skip.
IGNORE = 255

#: `mask` argument -> the Occ3D mask that marks the voxels kept as ground truth (None: all).
OCC3D_MASKS: dict[str | None, str | None] = {
    "lidar": "mask_lidar",
    "camera": "mask_camera",
    None: None,
}


def _training_table() -> np.ndarray:
    """Occ3D semantics -> training labels, uint8 [18].

    free (17) -> 0 (empty); 1..16 -> 1..16 (the same nuScenes-16 classes); others (0) -> 255
    (ignore): "others" is occupied by something outside the 16 classes, and the configs have no
    class for it (their 0 means empty), so it is neither empty nor any class and must not be
    learned as either.
    """
    table = np.arange(OCC3D_FREE + 1, dtype=np.uint8)
    table[OCC3D_OTHERS] = IGNORE
    table[OCC3D_FREE] = 0
    return table


#: Occ3D semantics (index) -> training label (value); see `_training_table`.
OCC3D_TO_TRAIN: np.ndarray = _training_table()


def check_occ3d(
    labels: Mapping[str, Any], keys: Sequence[str] = OCC3D_KEYS, where: str = "Occ3D labels"
) -> dict[str, np.ndarray]:
    """The `keys` of an Occ3D sample, checked and as uint8 [200, 200, 16].

    Args:
        labels: a mapping holding at least `keys` (a loaded `labels.npz`).
        keys: the arrays needed, among `OCC3D_KEYS`.
        where: what the labels are, for the messages (e.g. the file).

    Raises:
        ValueError: a missing key, a wrong shape or dtype, or values out of range.
    """
    missing = [k for k in keys if k not in labels]
    if missing:
        raise ValueError(
            f"{where}: missing {missing}; expected keys {tuple(keys)}, found {sorted(labels)}"
        )
    out = {}
    for key in keys:
        value = np.asarray(labels[key])
        if value.shape != OCC3D_SIZE:
            raise ValueError(f"{where}: {key} must be {OCC3D_SIZE}, found {value.shape}")
        if not (np.issubdtype(value.dtype, np.integer) or value.dtype == bool):
            raise ValueError(f"{where}: {key} must be integer, found {value.dtype}")
        top = 1 if key.startswith("mask") else OCC3D_FREE
        if value.min() < 0 or value.max() > top:
            raise ValueError(
                f"{where}: {key} must be 0..{top}, found {int(value.min())}..{int(value.max())}"
            )
        out[key] = value.astype(np.uint8, copy=False)
    return out


def read_occ3d(npz: str | Path) -> dict[str, np.ndarray]:
    """Read an Occ3D `labels.npz`.

    Returns:
        {"semantics", "mask_lidar", "mask_camera"}: uint8 [200, 200, 16] each ([x, y, z]);
        semantics 0..17 (17 = free), masks 0/1.

    Raises:
        ValueError: not an npz archive, a missing key, a wrong shape, or values out of range.
    """
    try:
        archive = np.load(npz)
    except (ValueError, zipfile.BadZipFile) as e:
        raise ValueError(
            f"{npz}: expected an npz archive of {OCC3D_KEYS}, cannot read it: {e}"
        ) from e
    if not isinstance(archive, np.lib.npyio.NpzFile):
        raise ValueError(f"{npz}: expected an npz archive of {OCC3D_KEYS}, found a single array")
    with archive as f:
        missing = [k for k in OCC3D_KEYS if k not in f.files]
        if missing:
            raise ValueError(
                f"{npz}: missing {missing}; expected keys {OCC3D_KEYS}, found {f.files}"
            )
        loaded = {k: np.asarray(f[k]) for k in OCC3D_KEYS}
    return check_occ3d(loaded, OCC3D_KEYS, str(npz))


def occ3d_voxel_centers() -> np.ndarray:
    """Centres of the Occ3D voxels in the EGO frame: float64 [200, 200, 16, 3] (x, y, z metres)."""
    axes = [OCC3D_RANGE[a] + (np.arange(OCC3D_SIZE[a]) + 0.5) * OCC3D_VOXEL for a in range(3)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1)


def occ3d_voxel_index(ego: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """The Occ3D voxel holding each EGO-frame point (nearest-voxel lookup).

    Index floor((p - range_min) / 0.4) per axis; a point on a voxel face, up to `FACE_TOLERANCE`
    voxels below it, goes to the upper voxel (so points that lie on a face in exact arithmetic are
    not split by rounding).

    Args:
        ego: the (x, y, z) coordinates in metres, EGO frame: three float arrays of one shape S.

    Returns:
        (bool S: inside the Occ3D range, int64 S: flat index into [200, 200, 16], 0 outside).
    """
    inside, flat = True, 0
    for a, coord in enumerate(ego):
        cell = np.floor((coord - OCC3D_RANGE[a]) / OCC3D_VOXEL + FACE_TOLERANCE).astype(np.int64)
        inside = inside & (cell >= 0) & (cell < OCC3D_SIZE[a])
        flat = flat * OCC3D_SIZE[a] + cell
    return inside, np.where(inside, flat, 0)


def _ego_from_lidar(lidar_from_ego: np.ndarray) -> np.ndarray:
    """The inverse (EGO <- LiDAR, float64 [4, 4]) of a checked LiDAR <- EGO matrix."""
    m = np.asarray(lidar_from_ego, np.float64)
    if m.shape != (4, 4):
        raise ValueError(f"lidar_from_ego must be a [4, 4] matrix, found shape {m.shape}")
    if not np.isfinite(m).all():
        raise ValueError(f"lidar_from_ego must be finite, found {m.tolist()}")
    if not np.array_equal(m[3], [0.0, 0.0, 0.0, 1.0]):
        raise ValueError(
            f"lidar_from_ego must end with the row [0, 0, 0, 1], found {m[3].tolist()}"
        )
    try:
        return np.linalg.inv(m)
    except np.linalg.LinAlgError as e:
        raise ValueError(f"lidar_from_ego is singular, found rotation {m[:3, :3].tolist()}") from e


def _occ3d_training_labels(grid: Mapping[str, np.ndarray], mask_key: str | None) -> np.ndarray:
    """Training labels on the Occ3D voxels: uint8 [200, 200, 16], unobserved voxels 255."""
    labels = OCC3D_TO_TRAIN[grid["semantics"]]
    if mask_key is not None:
        labels = np.where(grid[mask_key] == 1, labels, np.uint8(IGNORE))
    return labels


def _mask_key(mask: str | None) -> str | None:
    if mask not in OCC3D_MASKS:
        raise ValueError(f'mask must be "lidar", "camera" or None, found {mask!r}')
    return OCC3D_MASKS[mask]


#: `occ3d_to_lidar_grid` resamples this many target voxels at a time (bounds its memory).
CHUNK_VOXELS = 1 << 20


def occ3d_to_lidar_grid(
    labels: Mapping[str, Any],
    lidar_from_ego: np.ndarray,
    occ_size: Sequence[int],
    occ_range: Sequence[float],
    *,
    mask: str | None = "lidar",
) -> np.ndarray:
    """Occ3D ground truth as training labels on a LiDAR-frame occupancy grid.

    Every target voxel centre c (LiDAR frame) is moved into the EGO frame with the inverse
    transform, p = inverse(lidar_from_ego) @ c, and takes the label of the Occ3D voxel holding p
    (`occ3d_voxel_index`: nearest voxel, no interpolation), mapped by `OCC3D_TO_TRAIN`:
        - free (17) -> 0 (empty);
        - 1..16 -> 1..16 (PointOcc's classes are Occ3D's nuScenes-16);
        - others (0) -> 255 (ignore: occupied, but by no class among the 16, and 0 means empty);
    and 255 (ignore) where p falls outside the Occ3D range or the chosen mask is 0 (unobserved).

    Args:
        labels: the Occ3D sample, {"semantics", "mask_lidar", "mask_camera"} uint8 [200, 200, 16]
            (`read_occ3d`); only the mask in use is needed.
        lidar_from_ego: float [4, 4], EGO -> LiDAR (the inverse of the LIDAR_TOP
            `calibrated_sensor` pose).
        occ_size: the target grid size [X, Y, Z] (a config's occ_size).
        occ_range: the target range (x_min, y_min, z_min, x_max, y_max, z_max), LiDAR frame.
        mask: "lidar" (mask_lidar, the default), "camera" (mask_camera) or None (no mask).

    Returns:
        uint8 [X, Y, Z]: 0 = empty, 1..16 classes, 255 = ignore.

    Raises:
        ValueError: bad labels, matrix, grid or mask, naming what was expected and found.
    """
    size, bounds = check_occ_grid(occ_size, occ_range)
    mask_key = _mask_key(mask)
    keys = ("semantics",) if mask_key is None else ("semantics", mask_key)
    source = _occ3d_training_labels(check_occ3d(labels, keys), mask_key).reshape(-1)
    ego_from_lidar = _ego_from_lidar(lidar_from_ego)
    axes = grid_axes(size, bounds)
    out = np.empty(size, np.uint8)
    step = max(1, CHUNK_VOXELS // (size[1] * size[2]))
    for x0 in range(0, size[0], step):
        rows = slice(x0, x0 + step)
        ego = transform_grid([axes[0][rows], axes[1], axes[2]], ego_from_lidar)
        inside, index = occ3d_voxel_index(ego)
        out[rows] = np.where(inside, source[index], np.uint8(IGNORE))
    return out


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


class Occ3DSource(NuScenesSource):
    """nuScenes LIDAR_TOP key frames with Occ3D-nuScenes ground truth as their occupancy.

    Points, sweeps and lidarseg labels are as in `NuScenesSource`. The occupancy of each frame is
    read from `<occ3d_root>/<scene name>/<sample token>/labels.npz` (the Occ3D-nuScenes `gts`
    layout) and resampled onto the LiDAR-frame grid `occ_size` over `occ_range` by
    `occ3d_to_lidar_grid`, with lidar_from_ego the inverse of the sample's LIDAR_TOP
    `calibrated_sensor` pose: uint8 `occ_size`, 0 = empty, 1..16 classes, 255 = ignore.

    Args:
        dataroot, version, split, sweeps: as for `NuScenesSource`.
        occ3d_root: the Occ3D-nuScenes `gts` folder.
        occ_size, occ_range: the LiDAR-frame grid of the frames (a config's occ_size / occ_range);
            it must overlap the Occ3D range once moved into the EGO frame.
        mask: which Occ3D mask marks the kept voxels, "lidar", "camera" or None (all).
    """

    def __init__(
        self,
        dataroot: str | Path,
        version: str = "v1.0-trainval",
        split: str | Sequence[str] | None = "train",
        sweeps: int = 0,
        *,
        occ3d_root: str | Path,
        occ_size: tuple[int, int, int] = OPENOCCUPANCY_SIZE,
        occ_range: tuple[float, float, float, float, float, float] = OPENOCCUPANCY_RANGE,
        mask: str | None = "lidar",
    ):
        self.occ3d_root = Path(occ3d_root)
        if not self.occ3d_root.is_dir():
            raise SourceError(f"Occ3D folder {self.occ3d_root} is not a directory")
        if mask not in OCC3D_MASKS:
            raise SourceError(f'Occ3D mask must be "lidar", "camera" or None, found {mask!r}')
        self.mask = mask
        super().__init__(dataroot, version, split, sweeps, None, occ_size, occ_range)
        self._check_overlap()

    def _checked_grid(
        self, occ_size: Sequence[int], occ_range: Sequence[float]
    ) -> tuple[tuple[int, int, int], tuple[float, ...]]:
        """A valid grid; its overlap with Occ3D is checked per calibration by `_check_overlap`."""
        try:
            return check_occ_grid(occ_size, occ_range)
        except ValueError as e:
            raise SourceError(str(e)) from e

    def _check_overlap(self) -> None:
        """Every LiDAR calibration in use must bring the grid's box over the Occ3D range."""
        lo, hi = np.asarray(self.occ_range[:3]), np.asarray(self.occ_range[3:])
        corners = lo + (hi - lo) * np.array(list(itertools.product((0, 1), repeat=3)))  # [8, 3]
        used = {self.sample_data[t]["calibrated_sensor_token"] for t, _ in self.items}
        for token in sorted(used):
            m = pose_matrix(self.calibs[token])  # LiDAR -> EGO
            ego = corners @ m[:3, :3].T + m[:3, 3]
            if any(
                ego[:, a].max() <= OCC3D_RANGE[a] or ego[:, a].min() >= OCC3D_RANGE[a + 3]
                for a in range(3)
            ):
                raise SourceError(
                    f"occ_range {self.occ_range} (LiDAR frame) does not overlap the Occ3D range "
                    f"{OCC3D_RANGE} (EGO frame) under calibration {token}: every occupancy label "
                    "would be ignored"
                )

    def occ3d_path(self, token: str, scene_token: str) -> Path:
        """`<occ3d_root>/<scene name>/<sample token>/labels.npz` of a LiDAR key frame."""
        sample = self.sample_data[token]["sample_token"]
        return self.occ3d_root / self.scene_names[scene_token] / sample / "labels.npz"

    def _read_occupancy(self, token: str, scene_token: str) -> np.ndarray:
        path = self.occ3d_path(token, scene_token)
        if not path.is_file():
            raise SourceError(f"Occ3D ground truth {path} is missing")
        try:
            labels = read_occ3d(path)
        except ValueError as e:
            raise SourceError(str(e)) from e
        _, calib, _ = self._record(token)
        lidar_from_ego = pose_matrix(calib, inverse=True)
        return occ3d_to_lidar_grid(
            labels, lidar_from_ego, self.occ_size, self.occ_range, mask=self.mask
        )
