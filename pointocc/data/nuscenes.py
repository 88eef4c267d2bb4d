"""The nuScenes dataset: `NuScenesSource`, its key frames with labels, sweeps and occupancy.

The labels live in `nuscenes_labels`, the OpenOccupancy ground truth in `openoccupancy`, the
occupancy grids in `grid` and the sweep geometry in the runtime (`pointocc_runtime.sweeps`); their
names stay importable from here. `NuScenesSource` reads its tables either through the official
nuscenes-devkit (`devkit=True`: its `NuScenes` database object, the field's reference reader,
which loads every table and needs numpy < 2, OpenCV and matplotlib) or, by default, straight from
the json files of the v1.0-* folder (only the tables it needs, no extra dependency). Both give the
same frames (`tests/devkit_crosscheck.py` checks frames, merged sweeps and labels against the
devkit's own LidarPointCloud.from_file_multisweep and label tables). The devkit also resolves the
official trainval / test scene splits when it is importable.

Conventions (nuScenes):
    - point files `.pcd.bin`: float32 x 5 (x, y, z, intensity 0..255, ring 0..31) (LiDAR frame);
    - poses and calibrations: dicts with `translation` [3] (metres) and `rotation` quaternion
      [w, x, y, z]; `calibrated_sensor` maps sensor -> ego, `ego_pose` maps ego -> global;
    - timestamps in microseconds.
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

# The sweep geometry lives in the runtime, one implementation for training and deployment; its
# names stay importable from here.
from pointocc_runtime.sweeps import (  # noqa: F401
    StampedSweep,
    Sweep,
    merge_sweeps,
    pose_matrix,
    quaternion_matrix,
    remove_close,
    sweep_to_key_matrix,
    time_lag,
    transform_sweep,
)

from .grid import FACE_TOLERANCE, check_occ_grid  # noqa: F401
from .nuscenes_labels import (  # noqa: F401
    GENERAL_TO_16,
    NUSCENES_GENERAL_CLASSES,
    OFFICIAL_GENERAL_TO_16,
    _mapping_table,
    lidarseg_16_from_general,
    panoptic_instance,
    panoptic_semantic,
    read_lidarseg,
    read_panoptic,
)
from .openoccupancy import (  # noqa: F401
    OPENOCCUPANCY_RANGE,
    OPENOCCUPANCY_SIZE,
    openoccupancy_dense,
    openoccupancy_resampled,
)
from .types import Frame, SourceError

#: Scene names of the v1.0-mini splits.
MINI_SPLITS: dict[str, tuple[str, ...]] = {
    "mini_train": (
        "scene-0061",
        "scene-0553",
        "scene-0655",
        "scene-0757",
        "scene-0796",
        "scene-1077",
        "scene-1094",
        "scene-1100",
    ),
    "mini_val": ("scene-0103", "scene-0916"),
}

LIDAR_CHANNEL = "LIDAR_TOP"


def read_pcd_bin(path: str | Path) -> np.ndarray:
    """Read a nuScenes `.pcd.bin` point file: float32 [N, 5] (x, y, z, intensity, ring)."""
    points = np.fromfile(path, np.float32)
    if points.size % 5:
        raise SourceError(f"{path}: {points.size} floats is not a whole number of 5-float points")
    return points.reshape(-1, 5)


# ------------------------------------------------------------------------------------------------
# The dataset


def _load_table(folder: Path, name: str, required: bool = True) -> list[dict[str, Any]] | None:
    path = folder / f"{name}.json"
    if not path.is_file():
        if required:
            raise SourceError(f"nuScenes table {path} is missing")
        return None
    with open(path) as f:
        return json.load(f)


def _devkit_tables(dataroot: Path, version: str):
    """A table loader backed by the nuscenes-devkit's `NuScenes` object (same records, plus the
    devkit's reverse-index fields)."""
    try:
        from nuscenes.nuscenes import NuScenes
    except ImportError as e:
        raise SourceError(
            f"devkit=True needs the nuscenes-devkit, which could not be imported ({e}); install "
            "it (pip install nuscenes-devkit; it requires numpy < 2) or read the json tables "
            "directly (devkit=False, the `nuscenes:` source)"
        ) from e
    try:
        nusc = NuScenes(version=version, dataroot=str(dataroot), verbose=False)
    except (AssertionError, OSError, KeyError) as e:
        raise SourceError(f"nuscenes-devkit could not load {dataroot}/{version}: {e}") from e

    def load(_folder: Path, name: str, required: bool = True) -> list[dict[str, Any]] | None:
        records = getattr(nusc, name, None)
        if records is None and required:
            raise SourceError(f"nuscenes-devkit loaded no {name!r} table from {dataroot}")
        return records

    return load


def _by_token(records: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    return {r["token"]: r for r in records}


def split_scene_names(
    split: str | Sequence[str] | None, version: str, table_dir: Path
) -> list[str]:
    """Scene names of a split.

    Args:
        split: None or "all" (every scene); an explicit list of scene names; a name listed in
            `<dataroot>/<version>/splits.json` (a custom split file, as the devkit reads it);
            "train"/"val" on v1.0-mini (the mini_train / mini_val scenes), "mini_train",
            "mini_val"; otherwise an official split name, resolved by the nuscenes-devkit.
        version: the table version, e.g. "v1.0-trainval".
        table_dir: `<dataroot>/<version>`.
    """
    if split is None or split == "all":
        return []
    if not isinstance(split, str):
        return list(split)
    custom = table_dir / "splits.json"
    if custom.is_file():
        with open(custom) as f:
            names = json.load(f)
        if split in names:
            return list(names[split])
    if "mini" in version and split in ("train", "val"):
        split = f"mini_{split}"
    if split in MINI_SPLITS:
        return list(MINI_SPLITS[split])
    if version.endswith("test") and split == "test":
        return []
    try:
        from nuscenes.utils.splits import create_splits_scenes
    except ImportError as e:
        raise SourceError(
            f"nuScenes split {split!r} of {version}: the official scene lists come from the "
            f"nuscenes-devkit, which could not be imported ({e}); install it "
            "(pip install 'pointocc[nuscenes]') or write "
            f'{custom} as {{"{split}": [scene names]}}'
        ) from e
    splits = create_splits_scenes()
    if split not in splits:
        raise SourceError(f"unknown nuScenes split {split!r}; expected one of {sorted(splits)}")
    return list(splits[split])


def _occupancy_grid(
    occ_size: Sequence[int], occ_range: Sequence[float]
) -> tuple[tuple[int, int, int], tuple[float, ...]]:
    """A checked occupancy grid for `NuScenesSource`; it must overlap the OpenOccupancy range."""
    try:
        size, bounds = check_occ_grid(occ_size, occ_range)
    except ValueError as e:
        raise SourceError(str(e)) from e
    native = OPENOCCUPANCY_RANGE
    if any(bounds[a + 3] <= native[a] or bounds[a] >= native[a + 3] for a in range(3)):
        raise SourceError(
            f"occ_range {bounds} does not overlap the OpenOccupancy range {native}: every "
            "occupancy label would be empty; use a range inside the OpenOccupancy one"
        )
    return size, bounds


class NuScenesSource(Sequence):
    """The LIDAR_TOP key frames of a nuScenes release, optionally with earlier sweeps merged.

    Reads the json tables of `<dataroot>/<version>` (scene, sample, sample_data, ego_pose,
    calibrated_sensor, sensor; lidarseg and category when present). Frames follow the scene order
    of scene.json and the sample chain of each scene.

    Each Frame has:
        - points: float32 [N, 5]. With sweeps=0, the key frame's `.pcd.bin` as stored (x, y, z,
          intensity, ring). With sweeps > 0, the key frame followed by up to `sweeps` earlier
          LIDAR_TOP sweeps (following `prev`, across key frames, as the devkit and mmdet3d do),
          merged into the key LiDAR frame by `merge_sweeps`: the fifth column is the time lag in
          seconds, 0 for key-frame points.
        - point_labels: uint8 [N] 16-class ids from lidarseg, or from panoptic where the release
          has panoptic labels only or `panoptic=True` (sweep points 0 = ignore); None when the
          release has neither.
        - point_instances: with `panoptic=True`, uint16 [N] nuScenes-panoptic instance ids (0
          for stuff classes and sweep points); otherwise None.
        - occupancy: uint8 `occ_size` from OpenOccupancy (`<occupancy_root>/scene_<scene token>/
          occupancy/<lidar token>.npy`), or None without `occupancy_root`. On the native grid
          (`OPENOCCUPANCY_SIZE` over `OPENOCCUPANCY_RANGE`) by `openoccupancy_dense`, on any
          other grid by `openoccupancy_resampled`. (`occ3d.Occ3DSource` serves Occ3D-nuScenes
          ground truth instead.)

    Args:
        dataroot: the nuScenes folder (holding samples/, sweeps/, lidarseg/ and the version folder).
        version: table folder, e.g. "v1.0-trainval" or "v1.0-mini".
        split: see `split_scene_names`.
        sweeps: how many earlier sweeps to merge (0 = key frame only; 10 for occupancy).
        occupancy_root: the OpenOccupancy ground-truth folder, or None.
        occ_size: the occupancy grid size [X, Y, Z] of the frames (a config's occ_size).
        occ_range: the occupancy grid range (x_min, y_min, z_min, x_max, y_max, z_max) of the
            frames (a config's occ_range); it must overlap `OPENOCCUPANCY_RANGE`.
        panoptic: read the nuScenes-panoptic labels (panoptic.json, `_panoptic.npz` files of
            class * 1000 + instance) for the semantics and the instances.
        devkit: read the tables through the nuscenes-devkit instead of the json files.
    """

    def __init__(
        self,
        dataroot: str | Path,
        version: str = "v1.0-trainval",
        split: str | Sequence[str] | None = "train",
        sweeps: int = 0,
        occupancy_root: str | Path | None = None,
        occ_size: tuple[int, int, int] = OPENOCCUPANCY_SIZE,
        occ_range: tuple[float, float, float, float, float, float] = OPENOCCUPANCY_RANGE,
        panoptic: bool = False,
        devkit: bool = False,
    ):
        self.dataroot = Path(dataroot)
        self.version = version
        self.sweeps = int(sweeps)
        if self.sweeps < 0:
            raise SourceError(f"sweeps must be >= 0, found {sweeps}")
        self.occupancy_root = Path(occupancy_root) if occupancy_root is not None else None
        if self.occupancy_root is not None and not self.occupancy_root.is_dir():
            raise SourceError(f"OpenOccupancy folder {self.occupancy_root} is not a directory")
        self.occ_size, self.occ_range = self._checked_grid(occ_size, occ_range)
        table_dir = self.dataroot / version
        if not table_dir.is_dir():
            raise SourceError(f"nuScenes tables {table_dir} not found (dataroot/version)")
        load = _devkit_tables(self.dataroot, version) if devkit else _load_table

        scenes = load(table_dir, "scene")
        self.scene_names = {s["token"]: s["name"] for s in scenes}
        samples = _by_token(load(table_dir, "sample"))
        sensors = _by_token(load(table_dir, "sensor"))
        calibs = _by_token(load(table_dir, "calibrated_sensor"))
        lidar_calibs = {
            t: c
            for t, c in calibs.items()
            if sensors[c["sensor_token"]]["channel"] == LIDAR_CHANNEL
        }
        self.calibs = lidar_calibs
        self.sample_data = {
            r["token"]: r
            for r in load(table_dir, "sample_data")
            if r["calibrated_sensor_token"] in lidar_calibs
        }
        needed = {r["ego_pose_token"] for r in self.sample_data.values()}
        self.poses = {r["token"]: r for r in load(table_dir, "ego_pose") if r["token"] in needed}
        key_of_sample = {
            r["sample_token"]: t for t, r in self.sample_data.items() if r["is_key_frame"]
        }

        self.lidarseg: dict[str, str] | None = None  # key frame token -> label file
        self.label_kind = "lidarseg"
        self.label_table: np.ndarray | None = None
        records = None if panoptic else load(table_dir, "lidarseg", required=False)
        if records is None:
            records = load(table_dir, "panoptic", required=False)
            self.label_kind = "panoptic"
            if panoptic and records is None:
                raise SourceError(f"panoptic=True but {table_dir} has no panoptic.json")
        if records is not None:
            self.lidarseg = {r["sample_data_token"]: r["filename"] for r in records}
            self.label_table = _mapping_table(load(table_dir, "category"))
        self.with_instances = panoptic

        wanted = split_scene_names(split, version, table_dir)
        by_name = {s["name"]: s for s in scenes}
        missing = [n for n in wanted if n not in by_name]
        if missing:
            raise SourceError(
                f"split {split!r}: {len(missing)} scenes not in {table_dir}/scene.json, e.g. "
                f"{missing[:3]} (wrong version?)"
            )
        chosen = [by_name[n] for n in wanted] if wanted else scenes
        self.items: list[tuple[str, str]] = []  # (lidar sample_data token, scene token)
        for scene in chosen:
            token = scene["first_sample_token"]
            while token:
                if token not in key_of_sample:
                    raise SourceError(f"sample {token} has no {LIDAR_CHANNEL} key frame")
                self.items.append((key_of_sample[token], scene["token"]))
                token = samples[token]["next"]
        if not self.items:
            raise SourceError(f"nuScenes {version} split {split!r} has no samples")

    @property
    def has_lidarseg(self) -> bool:
        """Whether the frames carry per-point labels (lidarseg.json, or panoptic.json)."""
        return self.lidarseg is not None

    def __len__(self) -> int:
        return len(self.items)

    def _record(self, token: str) -> tuple[dict, dict, dict]:
        sd = self.sample_data[token]
        return sd, self.calibs[sd["calibrated_sensor_token"]], self.poses[sd["ego_pose_token"]]

    def __getitem__(self, i: int) -> Frame:
        if not -len(self) <= i < len(self):
            raise IndexError(i)
        token, scene_token = self.items[i]
        sd, calib, pose = self._record(token)
        points = read_pcd_bin(self.dataroot / sd["filename"])
        n_key = len(points)
        if self.sweeps:
            sweeps, prev = [], sd["prev"]
            while prev and len(sweeps) < self.sweeps:
                psd, pcalib, ppose = self._record(prev)
                lag = time_lag(sd["timestamp"], psd["timestamp"])
                sweeps.append(
                    Sweep(read_pcd_bin(self.dataroot / psd["filename"]), lag, pcalib, ppose)
                )
                prev = psd["prev"]
            points = merge_sweeps(points, sweeps, key_calib=calib, key_pose=pose)

        labels = instances = None
        if self.lidarseg is not None:
            if token not in self.lidarseg:
                raise SourceError(f"key frame {token} has no {self.label_kind}.json entry")
            path = self.dataroot / self.lidarseg[token]
            if self.label_kind == "panoptic":
                try:
                    data = read_panoptic(path)
                except (OSError, ValueError) as e:
                    raise SourceError(f"{path}: not a readable panoptic npz ({e})") from e
                general = panoptic_semantic(data)
            else:
                general = read_lidarseg(path)
            if len(general) != n_key:
                raise SourceError(f"{path} has {len(general)} labels for {n_key} points")
            labels = np.zeros(len(points), np.uint8)
            labels[:n_key] = self._map(general)
            if self.with_instances:
                instances = np.zeros(len(points), np.uint16)
                instances[:n_key] = panoptic_instance(data)

        occupancy = self._read_occupancy(token, scene_token)
        return Frame(token, points, labels, occupancy, point_instances=instances)

    def scene_sweeps(self, scene: str | None = None) -> Iterator[StampedSweep]:
        """Every LIDAR_TOP sweep of a scene in time order, as a vehicle would deliver them.

        Starts at the oldest sweep before the scene's first key frame (its `prev` chain) and
        ends at its last key frame. Key frames have key=True and their sample_data token as
        name, so a `SweepBuffer` of `sweeps` earlier sweeps gives at each key frame the same
        points as this source's frame.

        Args:
            scene: a scene name of the source's split (default: its first scene).

        Yields:
            StampedSweep with float32 [N, 5] points (x, y, z, intensity, ring).
        """
        wanted = self.items[0][1]
        if scene is not None:
            names = {self.scene_names[s]: s for _, s in self.items}
            if scene not in names:
                raise SourceError(
                    f"scene {scene!r} is not in this source's split; expected one of "
                    f"{sorted(names)[:5]}"
                )
            wanted = names[scene]
        keys = [t for t, s in self.items if s == wanted]
        token = keys[0]
        while self.sample_data[token]["prev"]:
            token = self.sample_data[token]["prev"]
        while token:
            sd, calib, pose = self._record(token)
            points = read_pcd_bin(self.dataroot / sd["filename"])
            key = bool(sd["is_key_frame"])
            yield StampedSweep(points, sd["timestamp"], pose, calib, key, token)
            if token == keys[-1]:
                return
            token = sd["next"]

    def _checked_grid(
        self, occ_size: Sequence[int], occ_range: Sequence[float]
    ) -> tuple[tuple[int, int, int], tuple[float, ...]]:
        """The checked occupancy grid of the frames (subclasses with other labels override it)."""
        return _occupancy_grid(occ_size, occ_range)

    def _read_occupancy(self, token: str, scene_token: str) -> np.ndarray | None:
        """uint8 `occ_size` OpenOccupancy labels of a key frame, or None without a root."""
        if self.occupancy_root is None:
            return None
        path = self.occupancy_root / f"scene_{scene_token}" / "occupancy" / f"{token}.npy"
        if not path.is_file():
            raise SourceError(f"OpenOccupancy ground truth {path} is missing")
        return self._occupancy(path)

    def _occupancy(self, path: Path) -> np.ndarray:
        """uint8 `occ_size` labels of one OpenOccupancy file, resampled off the native grid."""
        try:
            if (self.occ_size, self.occ_range) == (OPENOCCUPANCY_SIZE, OPENOCCUPANCY_RANGE):
                return openoccupancy_dense(np.load(path))
            return openoccupancy_resampled(np.load(path), self.occ_size, self.occ_range)
        except ValueError as e:
            raise SourceError(f"{path}: {e}") from e

    def _map(self, general: np.ndarray) -> np.ndarray:
        table = self.label_table
        if general.size and general.max() >= len(table):
            raise SourceError(
                f"lidarseg label {int(general.max())} has no category (0..{len(table) - 1})"
            )
        return table[general]
