"""Frame sources for training and evaluation, named by one string on the command line.

    synthetic[:N]             N procedural street scenes (default 64); seeds 0..N-1 for training,
                              a disjoint seed range for evaluation (split="val")
    folder:PATH[:GLOB]        every `*_points.bin` (float32 x 4) or `*.pcd.bin` (float32 x 5) under
                              PATH matching GLOB (default "*"), with its `*_lidarseg16.bin` (uint8,
                              16-class ids, 0 = ignore) beside it; segmentation only
    nuscenes:DATAROOT[:VER]   not available yet (needs the devkit tables; see the README)
    semantickitti:PATH        not available yet

A frame is numpy only: points, optional per-point labels, optional dense occupancy labels.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pointocc_runtime.config import PointOccConfig

#: Seeds of the evaluation scenes of the synthetic source start here (disjoint from training).
SYNTHETIC_VAL_SEED = 1_000_000
DEFAULT_SYNTHETIC_SCENES = 64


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
    """

    name: str
    points: np.ndarray
    point_labels: np.ndarray | None = None
    occupancy: np.ndarray | None = None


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
    if kind in ("nuscenes", "semantickitti"):
        raise SourceError(
            f"the {kind} source is not available in this version; use synthetic[:N] or "
            "folder:PATH[:GLOB]"
        )
    raise SourceError(
        f"unknown data source {spec!r}; expected synthetic[:N], folder:PATH[:GLOB], "
        "nuscenes:DATAROOT[:VERSION] or semantickitti:PATH"
    )
