"""SemanticKITTI point clouds and per-point labels (numpy only).

Layouts read by `SemanticKittiSource`:
    - the dataset tree: `ROOT/sequences/<SS>/velodyne/<NNNNNN>.bin` with
      `ROOT/sequences/<SS>/labels/<NNNNNN>.label`;
    - a flat folder: `ROOT/<NAME>.bin` with `ROOT/<NAME>.label` beside it.

Labels are mapped with the standard 19-class `LEARNING_MAP` (0 = ignored). Raw ids the map does not
list (none in the released data) are ignored too.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from pointocc_runtime.config import SEMANTICKITTI_CLASSES

from .types import Frame, SourceError

#: The 19 SemanticKITTI evaluation classes (ids 1..19; 0 = ignored).
SEMANTICKITTI19_CLASSES: tuple[str, ...] = SEMANTICKITTI_CLASSES[1:]

#: Raw semantic id -> training id (0..19); moving classes fold into their static class.
LEARNING_MAP: dict[int, int] = {
    0: 0,  # unlabeled
    1: 0,  # outlier
    10: 1,  # car
    11: 2,  # bicycle
    13: 5,  # bus -> other-vehicle
    15: 3,  # motorcycle
    16: 5,  # on-rails -> other-vehicle
    18: 4,  # truck
    20: 5,  # other-vehicle
    30: 6,  # person
    31: 7,  # bicyclist
    32: 8,  # motorcyclist
    40: 9,  # road
    44: 10,  # parking
    48: 11,  # sidewalk
    49: 12,  # other-ground
    50: 13,  # building
    51: 14,  # fence
    52: 0,  # other-structure
    60: 9,  # lane-marking -> road
    70: 15,  # vegetation
    71: 16,  # trunk
    72: 17,  # terrain
    80: 18,  # pole
    81: 19,  # traffic-sign
    99: 0,  # other-object
    252: 1,  # moving-car
    253: 7,  # moving-bicyclist
    254: 6,  # moving-person
    255: 8,  # moving-motorcyclist
    256: 5,  # moving-on-rails
    257: 5,  # moving-bus
    258: 4,  # moving-truck
    259: 5,  # moving-other-vehicle
}

#: The standard split by sequence.
TRAIN_SEQUENCES: tuple[str, ...] = ("00", "01", "02", "03", "04", "05", "06", "07", "09", "10")
VAL_SEQUENCES: tuple[str, ...] = ("08",)


def _lookup() -> np.ndarray:
    table = np.zeros(1 << 16, np.uint8)
    for raw, train in LEARNING_MAP.items():
        table[raw] = train
    return table


_LOOKUP = _lookup()


def read_scan(path: str | Path) -> np.ndarray:
    """Read a velodyne `.bin` scan.

    Returns:
        float32 [N, 4]: x, y, z, remission (0..1).
    """
    points = np.fromfile(path, np.float32)
    if points.size % 4:
        raise SourceError(f"{path}: {points.size} floats is not a whole number of 4-float points")
    return points.reshape(-1, 4)


def read_labels(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a `.label` file.

    Returns:
        (semantic uint16 [N] raw ids, the low 16 bits; instance uint16 [N], the high 16 bits).
    """
    raw = np.fromfile(path, np.uint32)
    return (raw & 0xFFFF).astype(np.uint16), (raw >> 16).astype(np.uint16)


def learning_map(semantic: np.ndarray) -> np.ndarray:
    """Map raw semantic ids (uint16 [N]) to training ids: uint8 [N], 1..19, 0 = ignored."""
    semantic = np.asarray(semantic)
    if semantic.size and (semantic.min() < 0 or semantic.max() >= len(_LOOKUP)):
        raise ValueError(f"raw SemanticKITTI ids must be 0..65535, found {semantic.min()}..")
    return _LOOKUP[semantic.astype(np.int64)]


class SemanticKittiSource(Sequence):
    """SemanticKITTI scans with 19-class per-point labels.

    Each Frame has points float32 [N, 4] (x, y, z, remission) and point_labels uint8 [N] (1..19,
    0 = ignore); no occupancy.

    Args:
        root: the dataset folder (holding `sequences/`) or a flat folder of `.bin` + `.label`.
        sequences: sequence names ("08" or 8) in the dataset tree; None = every sequence with
            labels. Ignored for a flat folder.
    """

    def __init__(self, root: str | Path, sequences: Sequence[str | int] | None = None):
        root = Path(root)
        if not root.is_dir():
            raise SourceError(f"semantickitti source: {root} is not a directory")
        self.items: list[tuple[str, Path, Path]] = []
        if (root / "sequences").is_dir():
            if sequences is None:
                names = sorted(p.name for p in (root / "sequences").iterdir() if p.is_dir())
            else:
                names = [f"{int(s):02d}" if str(s).isdigit() else str(s) for s in sequences]
            for seq in names:
                folder = root / "sequences" / seq
                if sequences is not None and not (folder / "velodyne").is_dir():
                    raise SourceError(f"semantickitti: {folder}/velodyne not found")
                for scan in sorted((folder / "velodyne").glob("*.bin")):
                    label = folder / "labels" / f"{scan.stem}.label"
                    if label.is_file():
                        self.items.append((f"{seq}/{scan.stem}", scan, label))
        else:
            for scan in sorted(root.glob("*.bin")):
                label = scan.with_suffix(".label")
                if label.is_file():
                    self.items.append((scan.stem, scan, label))
        if not self.items:
            raise SourceError(
                f"semantickitti source: no scan with labels in {root} (expected "
                "sequences/SS/velodyne/*.bin + sequences/SS/labels/*.label, or *.bin + *.label)"
            )

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int) -> Frame:
        name, scan, label = self.items[i]
        points = read_scan(scan)
        semantic, _ = read_labels(label)
        if len(semantic) != len(points):
            raise SourceError(f"{label} has {len(semantic)} labels for {len(points)} points")
        return Frame(name, points, learning_map(semantic), None)
