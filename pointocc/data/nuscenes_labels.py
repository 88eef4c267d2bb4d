"""nuScenes point labels: general classes, their 16-class map, lidarseg and panoptic files.

The 32 lidarseg general classes map onto the 16 challenge classes by name; `_lidarseg.bin` files
hold one general index per point, `_panoptic.npz` files class * 1000 + instance. Numpy only.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

#: The 32 nuScenes-lidarseg general classes, in the order of their lidarseg index (0..31).
NUSCENES_GENERAL_CLASSES: tuple[str, ...] = (
    "noise",
    "animal",
    "human.pedestrian.adult",
    "human.pedestrian.child",
    "human.pedestrian.construction_worker",
    "human.pedestrian.personal_mobility",
    "human.pedestrian.police_officer",
    "human.pedestrian.stroller",
    "human.pedestrian.wheelchair",
    "movable_object.barrier",
    "movable_object.debris",
    "movable_object.pushable_pullable",
    "movable_object.trafficcone",
    "static_object.bicycle_rack",
    "vehicle.bicycle",
    "vehicle.bus.bendy",
    "vehicle.bus.rigid",
    "vehicle.car",
    "vehicle.construction",
    "vehicle.emergency.ambulance",
    "vehicle.emergency.police",
    "vehicle.motorcycle",
    "vehicle.trailer",
    "vehicle.truck",
    "flat.driveable_surface",
    "flat.other",
    "flat.sidewalk",
    "flat.terrain",
    "static.manmade",
    "static.other",
    "static.vegetation",
    "vehicle.ego",
)

#: General class name -> challenge class id (0 = ignored). Every general class is listed.
GENERAL_TO_16: dict[str, int] = {
    "noise": 0,
    "animal": 0,
    "human.pedestrian.adult": 7,
    "human.pedestrian.child": 7,
    "human.pedestrian.construction_worker": 7,
    "human.pedestrian.personal_mobility": 0,
    "human.pedestrian.police_officer": 7,
    "human.pedestrian.stroller": 0,
    "human.pedestrian.wheelchair": 0,
    "movable_object.barrier": 1,
    "movable_object.debris": 0,
    "movable_object.pushable_pullable": 0,
    "movable_object.trafficcone": 8,
    "static_object.bicycle_rack": 0,
    "vehicle.bicycle": 2,
    "vehicle.bus.bendy": 3,
    "vehicle.bus.rigid": 3,
    "vehicle.car": 4,
    "vehicle.construction": 5,
    "vehicle.emergency.ambulance": 0,
    "vehicle.emergency.police": 0,
    "vehicle.motorcycle": 6,
    "vehicle.trailer": 9,
    "vehicle.truck": 10,
    "flat.driveable_surface": 11,
    "flat.other": 12,
    "flat.sidewalk": 13,
    "flat.terrain": 14,
    "static.manmade": 15,
    "static.other": 0,
    "static.vegetation": 16,
    "vehicle.ego": 0,
}

#: The official general-index -> challenge-class table, used when no category.json is given.
OFFICIAL_GENERAL_TO_16: tuple[int, ...] = (
    0, 0, 7, 7, 7, 0, 7, 0, 0, 1, 0, 0, 8, 0, 2, 3, 3, 4, 5, 0, 0, 6, 9, 10, 11, 12, 13, 14, 15, 0,
    16, 0,
)  # fmt: skip


def _mapping_table(category: str | Path | Sequence[Any] | None) -> np.ndarray:
    """The general-index -> 16-class lookup table (uint8 [K]) built from `category`."""
    if category is None:
        return np.asarray(OFFICIAL_GENERAL_TO_16, np.uint8)
    if isinstance(category, (str, Path)):
        with open(category) as f:
            category = json.load(f)
    records = list(category)
    if not records:
        raise ValueError("category table is empty; expected category.json records or class names")
    if all(isinstance(r, str) for r in records):
        pairs = list(enumerate(records))
    elif all(isinstance(r, Mapping) for r in records):
        missing = [r.get("name", "?") for r in records if "index" not in r]
        if missing:
            raise ValueError(
                f"category.json records need a lidarseg 'index'; missing for {missing[:3]} "
                "(a nuScenes release before lidarseg?)"
            )
        pairs = [(int(r["index"]), str(r["name"])) for r in records]
    else:
        raise ValueError(
            "expected a path to category.json, its list of records, or a list of class names; "
            f"found elements of type {sorted({type(r).__name__ for r in records})}"
        )
    unknown = sorted(name for _, name in pairs if name not in GENERAL_TO_16)
    if unknown:
        raise ValueError(
            f"unknown nuScenes general classes {unknown}; expected names like "
            f"{NUSCENES_GENERAL_CLASSES[:2]}"
        )
    indices = [i for i, _ in pairs]
    if min(indices) < 0 or len(set(indices)) != len(indices):
        raise ValueError(f"category indices must be distinct and >= 0, found {sorted(indices)}")
    table = np.zeros(max(indices) + 1, np.uint8)
    for i, name in pairs:
        table[i] = GENERAL_TO_16[name]
    return table


def lidarseg_16_from_general(
    labels: np.ndarray, category_json_or_names: str | Path | Sequence[Any] | None = None
) -> np.ndarray:
    """Map nuScenes-lidarseg general-class labels to the 16 challenge classes, by class name.

    Args:
        labels: integer [N], general class indices (the `_lidarseg.bin` content, uint8).
        category_json_or_names: the path of category.json, its list of records (each with `name`
            and lidarseg `index`), or the class names in index order. None uses the official
            index table `OFFICIAL_GENERAL_TO_16`.

    Returns:
        uint8 [N], challenge class ids 1..16, 0 = ignore.

    Raises:
        ValueError: an unknown class name, or a label without a category.
    """
    table = _mapping_table(category_json_or_names)
    labels = np.asarray(labels)
    if labels.size and (labels.min() < 0 or labels.max() >= len(table)):
        raise ValueError(
            f"labels must be general class indices 0..{len(table) - 1}, found "
            f"{int(labels.min())}..{int(labels.max())}"
        )
    return table[labels.astype(np.int64)]


def read_lidarseg(path: str | Path) -> np.ndarray:
    """Read a `_lidarseg.bin` file: uint8 [N] general class indices."""
    return np.fromfile(path, np.uint8)


def panoptic_semantic(npz: str | Path | Mapping[str, np.ndarray] | np.ndarray) -> np.ndarray:
    """The general semantic class of every point of a nuScenes-panoptic label.

    Args:
        npz: a `_panoptic.npz` path, its loaded mapping (key `data`), or the uint16 [N] array of
            class * 1000 + instance.

    Returns:
        uint8 [N], general class indices (feed to `lidarseg_16_from_general`).
    """
    if isinstance(npz, (str, Path)):
        data = read_panoptic(npz)
    elif isinstance(npz, np.ndarray):
        data = npz
    else:
        if "data" not in npz:
            raise ValueError(f"expected key 'data' in a panoptic npz, found {list(npz)}")
        data = npz["data"]
    data = np.asarray(data)
    if data.ndim != 1 or not np.issubdtype(data.dtype, np.integer):
        raise ValueError(f"panoptic data must be integer [N], found {data.dtype} {data.shape}")
    semantic = data.astype(np.int64) // 1000
    if semantic.size and semantic.max() > 255:
        raise ValueError(f"panoptic class {int(semantic.max())} does not fit a general class id")
    return semantic.astype(np.uint8)


def read_panoptic(path: str | Path) -> np.ndarray:
    """The uint16 [N] `data` array (class * 1000 + instance) of a `_panoptic.npz` file."""
    with np.load(path) as f:
        if "data" not in f:
            raise ValueError(f"{path}: expected key 'data' in a panoptic npz, found {f.files}")
        return f["data"]


def panoptic_instance(npz_data: np.ndarray) -> np.ndarray:
    """The instance id (0..999) of every point of a panoptic `data` array (uint16 [N])."""
    return (np.asarray(npz_data).astype(np.int64) % 1000).astype(np.uint16)
