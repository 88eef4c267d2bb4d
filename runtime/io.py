"""Readers for LiDAR files and writers for results (numpy only).

Formats, chosen by extension or named explicitly:
    nuscenes  `.pcd.bin`  float32 x 5 (x, y, z, intensity 0..255, ring or time lag)
    kitti     `.bin`      float32 x 4 (x, y, z, remission); the fifth channel is then 0
    npy       `.npy`      [N, 4] or [N, 5] float array
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

from .preprocess import PointsError

FORMATS = ("nuscenes", "kitti", "npy")
COLUMNS = {"nuscenes": 5, "kitti": 4}


def guess_format(path: str | Path) -> str:
    name = Path(path).name.lower()
    if name.endswith(".pcd.bin"):
        return "nuscenes"
    if name.endswith(".bin"):
        return "kitti"
    if name.endswith(".npy"):
        return "npy"
    raise PointsError(
        f"cannot tell the point format of {Path(path).name}; expected a .pcd.bin (nuScenes, 5 "
        "floats), .bin (KITTI, 4 floats) or .npy file, or pass --format nuscenes|kitti|npy"
    )


def read_points(path: str | Path, format: str | None = None) -> np.ndarray:
    """Read a point file as float32 [N, 4] or [N, 5].

    Raises:
        PointsError: unknown format, or a size that is not a whole number of records.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no point file at {path}")
    fmt = format or guess_format(path)
    if fmt not in FORMATS:
        raise PointsError(f"unknown point format {fmt!r}; choose one of {', '.join(FORMATS)}")
    if fmt == "npy":
        points = np.load(path, allow_pickle=False)
        if points.ndim != 2 or points.shape[1] not in (4, 5):
            raise PointsError(
                f"{path.name}: expected an [N, 4] or [N, 5] array, found shape {list(points.shape)}"
            )
        return points
    cols = COLUMNS[fmt]
    size = path.stat().st_size
    record = 4 * cols
    if size % record:
        raise PointsError(
            f"{path.name}: {size} bytes is not a whole number of {cols}-float32 records "
            f"({record} bytes each; {size % record} bytes left over). Is the format right? "
            f"(read as {fmt}; pass --format to choose another)"
        )
    return np.fromfile(path, dtype=np.float32).reshape(-1, cols)


def write_atomic(path: str | Path, write) -> None:
    """Call write(temporary path) and rename the result to path (nothing half-written)."""
    path = Path(path)
    if not path.parent.is_dir():
        raise FileNotFoundError(f"cannot write {path}: there is no folder {path.parent}")
    fd, tmp = tempfile.mkstemp(dir=path.parent or ".", prefix=f".{path.name}.", suffix=path.suffix)
    os.close(fd)
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def save_labels(path: str | Path, labels: np.ndarray, **extra: np.ndarray) -> None:
    """Write labels by extension: `.bin` raw uint8 (the nuScenes-lidarseg submission format),
    `.npy` the array, `.npz` the array under `labels` plus any extra arrays."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".bin":
        write_atomic(path, lambda tmp: labels.astype(np.uint8).tofile(tmp))
    elif suffix == ".npy":
        write_atomic(path, lambda tmp: np.save(tmp, labels))
    elif suffix == ".npz":
        write_atomic(path, lambda tmp: np.savez_compressed(tmp, labels=labels, **extra))
    else:
        raise ValueError(f"cannot write {path.name}: use a .bin, .npy or .npz file name")
