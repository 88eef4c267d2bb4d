"""Frame sources for training and evaluation, named by one string on the command line.

    synthetic[:N]             N procedural street scenes (default 64); seeds 0..N-1 for training,
                              a disjoint seed range for evaluation (split="val")
    folder:PATH[:GLOB]        every `*_points.bin` (float32 x 4) or `*.pcd.bin` (float32 x 5) under
                              PATH matching GLOB (default "*"), with its `*_lidarseg16.bin` (uint8,
                              16-class ids, 0 = ignore) beside it; segmentation only
    nuscenes:DATAROOT[:VERSION[:OCCROOT]]
                              the LIDAR_TOP key frames of the nuScenes tables DATAROOT/VERSION
                              (default v1.0-trainval), split by scene (train / val; mini_train /
                              mini_val on v1.0-mini; DATAROOT/VERSION/splits.json when present).
                              Segmentation configs: key frame only, lidarseg labels mapped to the
                              16 classes. Occupancy configs: the key frame + 10 earlier sweeps,
                              with the OpenOccupancy ground truth under OCCROOT (required,
                              OCCROOT/scene_<scene token>/occupancy/<lidar token>.npy),
                              resampled onto the config's occ_size / occ_range when they differ
                              from OpenOccupancy's 512 x 512 x 40 grid. Labels from lidarseg,
                              or from panoptic where a release has only that
    nuscenes-devkit:DATAROOT[:VERSION[:OCCROOT]]
                              the same frames, the tables read through the nuscenes-devkit
    occ3d:DATAROOT:VERSION:OCC3DROOT
                              the frames of nuscenes: (VERSION empty = v1.0-trainval), for
                              occupancy configs only: key frame + 10 earlier sweeps, with the
                              Occ3D-nuScenes ground truth under OCC3DROOT (required; the `gts`
                              layout OCC3DROOT/<scene name>/<sample token>/labels.npz) moved from
                              the EGO frame onto the config's LiDAR-frame occ_size / occ_range:
                              free -> empty, the 16 classes kept; "others", voxels outside Occ3D
                              and voxels unobserved by the LiDAR (mask_lidar = 0) -> 255 (ignore)
    semantickitti:PATH[:SEQUENCES]
                              SemanticKITTI scans with 19-class labels; PATH holds sequences/ or
                              *.bin + *.label; SEQUENCES comma-separated (default 00-07,09,10 for
                              training, 08 for evaluation); segmentation only

A frame is numpy only: points, optional per-point labels, optional dense occupancy labels.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from pointocc_runtime.config import PointOccConfig

from .types import Frame, SourceError

#: Seeds of the evaluation scenes of the synthetic source start here (disjoint from training).
SYNTHETIC_VAL_SEED = 1_000_000
DEFAULT_SYNTHETIC_SCENES = 64


class SyntheticSource(Sequence):
    """Procedural street scenes, generated on access (deterministic per seed)."""

    def __init__(self, config: PointOccConfig, count: int, first_seed: int = 0):
        self.config, self.count, self.first_seed = config, count, first_seed

    def __len__(self) -> int:
        return self.count

    def __getitem__(self, i: int) -> Frame:
        from .synthetic import make_scene

        if not 0 <= i < self.count:
            raise IndexError(i)
        seed = self.first_seed + i
        scene = make_scene(seed, occ_size=self.config.occ_size, occ_range=self.config.occ_range)
        return Frame(f"synthetic-{seed}", scene.points, scene.labels, scene.occupancy)


class FolderSource(Sequence):
    """Point files with per-point 16-class labels beside them (the nuscenes_seq layout)."""

    def __init__(self, root: str | Path, pattern: str = "*"):
        root = Path(root)
        if not root.is_dir():
            raise SourceError(f"folder source: {root} is not a directory")
        self.items: list[tuple[Path, Path]] = []
        for path in sorted(root.glob(pattern)):
            name = path.name
            if name.endswith("_points.bin"):
                label = path.with_name(name[: -len("_points.bin")] + "_lidarseg16.bin")
            elif name.endswith(".pcd.bin"):
                label = path.with_name(name[: -len(".pcd.bin")] + "_lidarseg16.bin")
            else:
                continue
            if label.is_file():
                self.items.append((path, label))
        if not self.items:
            raise SourceError(
                f"folder source: no *_points.bin or *.pcd.bin file with a *_lidarseg16.bin "
                f"beside it matches {pattern!r} in {root}"
            )

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int) -> Frame:
        points_path, label_path = self.items[i]
        cols = 5 if points_path.name.endswith(".pcd.bin") else 4
        points = np.fromfile(points_path, np.float32)
        if points.size % cols:
            raise SourceError(f"{points_path.name}: not a whole number of {cols}-float records")
        points = points.reshape(-1, cols)
        labels = np.fromfile(label_path, np.uint8)
        if labels.shape[0] != points.shape[0]:
            raise SourceError(
                f"{label_path.name} has {labels.shape[0]} labels for {points.shape[0]} points"
            )
        if labels.max(initial=0) > 16:
            raise SourceError(f"{label_path.name}: labels must be 16-class ids 0..16")
        return Frame(points_path.name.split("_points")[0], points, labels, None)


def open_source(spec: str, config: PointOccConfig, split: str = "train") -> Sequence:
    """Parse a source string (see the module docstring) into a sequence of Frames."""
    kind, _, rest = spec.partition(":")
    if kind == "synthetic":
        if rest and not rest.strip().isdigit():
            raise SourceError(
                f"--data {spec}: expected synthetic or synthetic:N with N a whole number of "
                f"scenes, found {rest!r}"
            )
        count = int(rest) if rest else DEFAULT_SYNTHETIC_SCENES
        if count < 1:
            raise SourceError(f"synthetic:{rest}: need at least one scene")
        first = 0 if split == "train" else SYNTHETIC_VAL_SEED
        return SyntheticSource(config, count, first)
    if kind == "folder":
        if not rest:
            raise SourceError("folder source needs a path: folder:PATH[:GLOB]")
        path, _, pattern = rest.partition(":")
        if config.task != "seg":
            raise SourceError(
                "folder sources carry per-point labels only: use a segmentation config (seg, "
                f"nano-seg), not {config.name!r}"
            )
        return FolderSource(path, pattern or "*")
    if kind in ("nuscenes", "nuscenes-devkit"):
        from .nuscenes import NuScenesSource

        devkit = kind == "nuscenes-devkit"
        dataroot, _, rest = rest.partition(":")
        version, _, occ_root = rest.partition(":")
        if not dataroot:
            raise SourceError("nuscenes source needs a path: nuscenes:DATAROOT[:VERSION[:OCCROOT]]")
        version = version or "v1.0-trainval"
        if config.task == "seg":
            if occ_root:
                raise SourceError(f"{spec}: OCCROOT is for occupancy configs, not {config.name!r}")
            source = NuScenesSource(dataroot, version, split, sweeps=0, devkit=devkit)
            if not source.has_lidarseg:
                raise SourceError(
                    f"{dataroot}/{version} has no lidarseg.json or panoptic.json: segmentation "
                    "needs the nuScenes-lidarseg (or panoptic) labels"
                )
            return source
        if not occ_root:
            raise SourceError(
                f"occupancy config {config.name!r} needs the OpenOccupancy ground truth: "
                "nuscenes:DATAROOT:VERSION:OCCROOT"
            )
        return NuScenesSource(
            dataroot,
            version,
            split,
            sweeps=10,
            occupancy_root=occ_root,
            occ_size=config.occ_size,
            occ_range=config.occ_range,
            devkit=devkit,
        )
    if kind == "occ3d":
        return _open_occ3d(spec, rest, config, split)
    if kind == "semantickitti":
        from .semantickitti import TRAIN_SEQUENCES, VAL_SEQUENCES, SemanticKittiSource

        if not rest:
            raise SourceError("semantickitti source needs a path: semantickitti:PATH[:SEQUENCES]")
        if config.task != "seg":
            raise SourceError(
                "SemanticKITTI carries per-point labels only: use a segmentation config, not "
                f"{config.name!r}"
            )
        if config.num_classes != 20:
            raise SourceError(
                "SemanticKITTI labels are 19 classes + unlabeled: it needs a config with "
                f"num_classes = 20 and those class names; {config.name!r} has "
                f"{config.num_classes} (nuScenes-16); use nano-seg-kitti"
            )
        path, _, seqs = rest.partition(":")
        if seqs:
            sequences = [s for s in seqs.split(",") if s]
        elif (Path(path) / "sequences").is_dir():
            sequences = list(TRAIN_SEQUENCES if split == "train" else VAL_SEQUENCES)
        else:
            sequences = None
        return SemanticKittiSource(path, sequences)
    raise SourceError(
        f"unknown data source {spec!r}; expected synthetic[:N], folder:PATH[:GLOB], "
        "nuscenes:DATAROOT[:VERSION[:OCCROOT]], occ3d:DATAROOT:VERSION:OCC3DROOT or "
        "semantickitti:PATH"
    )


def _open_occ3d(spec: str, rest: str, config: PointOccConfig, split: str) -> Sequence:
    """The `occ3d:DATAROOT:VERSION:OCC3DROOT` source (`rest` is what follows `occ3d:`)."""
    from .occ3d import Occ3DSource

    usage = "occ3d:DATAROOT:VERSION:OCC3DROOT"
    if config.task != "occ":
        raise SourceError(
            f"{spec}: Occ3D ground truth is voxel occupancy: use an occupancy config (occ, "
            f"nano-occ), not {config.name!r}"
        )
    dataroot, _, rest = rest.partition(":")
    version, _, occ3d_root = rest.partition(":")
    if not dataroot:
        raise SourceError(f"occ3d source needs a path: {usage}")
    if not occ3d_root:
        raise SourceError(
            f"{spec}: the occ3d source needs the Occ3D-nuScenes ground truth folder (gts): {usage}"
        )
    return Occ3DSource(
        dataroot,
        version or "v1.0-trainval",
        split,
        sweeps=10,
        occ3d_root=occ3d_root,
        occ_size=config.occ_size,
        occ_range=config.occ_range,
    )
