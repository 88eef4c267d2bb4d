"""Readers for LiDAR files and writers for results (numpy only).

Formats, chosen by extension or named explicitly:
    nuscenes  `.pcd.bin`  float32 x 5 (x, y, z, intensity 0..255, ring or time lag)
    kitti     `.bin`      float32 x 4 (x, y, z, remission 0..1 or intensity 0..255); the fifth
                          channel is then 0
    npy       `.npy`      [N, 4] or [N, 5] float array
    pcd       `.pcd`      PCL's point cloud data (ascii, binary, binary_compressed; any fields),
                          read by field name into x, y, z, intensity[, ring] (`recording.pcd`;
                          `columns` says which fields and which intensity scale)
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

from .preprocess import PointsError

FORMATS = ("nuscenes", "kitti", "npy", "pcd")
COLUMNS = {"nuscenes": 5, "kitti": 4}


def guess_format(path: str | Path) -> str:
    name = Path(path).name.lower()
    if name.endswith(".pcd.bin"):
        return "nuscenes"
    if name.endswith(".bin"):
        return "kitti"
    if name.endswith(".npy"):
        return "npy"
    if name.endswith(".pcd"):
        return "pcd"
    raise PointsError(
        f"cannot tell the point format of {Path(path).name}; expected a .pcd.bin (nuScenes, 5 "
        "floats), .bin (KITTI, 4 floats), .npy or .pcd (PCL) file, or pass --format "
        "nuscenes|kitti|npy|pcd"
    )


#: The first bytes of every .npy file.
NPY_MAGIC = b"\x93NUMPY"
#: Bytes of a file's head inspected to tell text from binary records.
SNIFF_BYTES = 4096


def looks_like_text(head: bytes) -> bool:
    """True when nearly every byte is printable ASCII or whitespace: float32 records almost
    always hold bytes outside that set (0x00 in every small integer or zero)."""
    if not head:
        return False
    printable = sum(32 <= b < 127 or b in (9, 10, 13) for b in head)
    return printable >= 0.98 * len(head)


def format_problem(points: np.ndarray, fmt: str) -> str | None:
    """Why these records are not `fmt` (None if they may be), from the value ranges the formats
    guarantee: column 4 an intensity in [0, 255] (KITTI remissions 0..1, nuScenes and the 4-float
    nuScenes exports 0..255); for nuScenes, column 5 a ring index (integers 0..255) or a time
    lag in [0, 10] s. Records read with the wrong width shift columns and break these."""
    intensity = points[:, 3]
    if not (np.isfinite(intensity).all() and intensity.min() >= 0 and intensity.max() <= 255):
        return f"intensity (column 4) should lie in 0..255, found {_span(intensity)}"
    if fmt == "kitti":
        return None
    fifth = points[:, 4]
    if not np.isfinite(fifth).all() or fifth.min() < 0:
        return f"column 5 (ring index or time lag) should be >= 0, found {_span(fifth)}"
    ring = bool((fifth == np.round(fifth)).all()) and fifth.max() <= 255
    if not ring and fifth.max() > 10:
        return (
            f"column 5 should be a ring index (integers 0..255) or a time lag (0..10 s), "
            f"found {_span(fifth)}"
        )
    return None


def _span(values: np.ndarray) -> str:
    finite = values[np.isfinite(values)]
    extra = "" if len(finite) == len(values) else f", {len(values) - len(finite):,} non-finite"
    if not len(finite):
        return "no finite values"
    return f"{float(finite.min()):.4g} .. {float(finite.max()):.4g}{extra}"


def _records(path: Path, cols: int) -> np.ndarray | None:
    size = path.stat().st_size
    if size % (4 * cols):
        return None
    return np.fromfile(path, dtype=np.float32).reshape(-1, cols)


def read_points(path: str | Path, format: str | None = None, columns=None) -> np.ndarray:
    """Read a point file as float32 [N, 4] or [N, 5], checked against its format.

    columns: for PCD files, a `recording.fields.ColumnMap` (which field is the intensity, its
    scale, a fill for clouds without one; default: `intensity` or `i` as it is). Rows with a
    NaN are left out of a PCD's points.

    Raises:
        PointsError: unknown format; a file that is text, not a .npy, or not a whole number of
            records; records whose values the format rules out (the message names the format
            the file more likely is).
    """
    path = Path(path)
    if path.is_dir():
        raise PointsError(f"{path} is a directory; pass one point file")
    if not path.is_file():
        raise FileNotFoundError(f"no point file at {path}")
    fmt = format or guess_format(path)
    if fmt not in FORMATS:
        raise PointsError(f"unknown point format {fmt!r}; choose one of {', '.join(FORMATS)}")
    with open(path, "rb") as fh:
        head = fh.read(SNIFF_BYTES)
    if not head:
        raise PointsError(f"{path.name} is empty (0 bytes); expected {fmt} points")
    if fmt == "npy":
        return _read_npy(path, head)
    if fmt == "pcd":
        from .recording.fields import DEFAULT_COLUMNS
        from .recording.pcd import read_pcd

        return read_pcd(path, columns or DEFAULT_COLUMNS).points
    if looks_like_text(head):
        raise PointsError(
            f"{path.name} is a text file, not binary float32 {fmt} records; convert it (e.g. "
            "np.save of an [N, 4] or [N, 5] float32 array) and pass the .npy"
        )
    cols = COLUMNS[fmt]
    points = _records(path, cols)
    if points is None:
        size = path.stat().st_size
        record = 4 * cols
        raise PointsError(
            f"{path.name}: {size} bytes is not a whole number of {cols}-float32 records "
            f"({record} bytes each; {size % record} bytes left over). Is the format right? "
            f"(read as {fmt}; pass --format to choose another)"
        )
    problem = format_problem(points, fmt)
    if problem:
        other = "nuscenes" if fmt == "kitti" else "kitti"
        alt = _records(path, COLUMNS[other])
        hint = (
            f" It reads as valid {other} records: pass --format {other} (or name it "
            f"{'.pcd.bin' if other == 'nuscenes' else '.bin'})."
            if alt is not None and len(alt) and format_problem(alt, other) is None
            else " Pass --format to choose another, or convert it to .npy."
        )
        raise PointsError(f"{path.name} is not a {fmt} point file: {problem}.{hint}")
    return points


def _read_npy(path: Path, head: bytes) -> np.ndarray:
    if not head.startswith(NPY_MAGIC):
        kind = "a text file" if looks_like_text(head) else "binary data without numpy's header"
        raise PointsError(
            f"{path.name} is not a .npy file ({kind}); write it with np.save, or pass "
            "--format nuscenes|kitti for raw float32 records"
        )
    try:
        points = np.load(path, allow_pickle=False)
    except ValueError as err:  # object arrays need pickle, which is never allowed here
        raise PointsError(
            f"{path.name}: a .npy of Python objects cannot be read safely ({err}); save a "
            "float32 [N, 4] or [N, 5] array"
        ) from None
    except (OSError, EOFError) as err:
        raise PointsError(f"{path.name}: a damaged or truncated .npy ({err})") from None
    if points.ndim != 2 or points.shape[1] not in (4, 5):
        raise PointsError(
            f"{path.name}: expected an [N, 4] or [N, 5] array, found shape {list(points.shape)}"
        )
    return points


def write_atomic(path: str | Path, write) -> None:
    """Call write(temporary path) and rename the result to path (nothing half-written)."""
    path = Path(path)
    if not path.parent.is_dir():
        raise FileNotFoundError(f"cannot write {path}: there is no folder {path.parent}")
    fd, tmp = tempfile.mkstemp(dir=path.parent or ".", prefix=f".{path.name}.", suffix=path.suffix)
    os.close(fd)
    try:
        write(tmp)
        mask = os.umask(0)
        os.umask(mask)
        os.chmod(tmp, 0o666 & ~mask)  # mkstemp's 0600, as any file the user writes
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
