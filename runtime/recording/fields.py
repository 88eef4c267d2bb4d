"""A point cloud's byte layout -> the model's float32 columns, as a numpy view (numpy only).

LiDAR drivers lay their points out differently (a ROS `sensor_msgs/PointCloud2` message or a PCL
`.pcd` file names each field with an offset, a type and a count inside a fixed-size record, rows
may be padded, the bytes may be big-endian, and missing returns may be NaN rows). Both readers
describe the layout as a list of `Field`s; `cloud_records` views the bytes as one numpy
structured array (no copy when rows are not padded, never a loop over points) and
`cloud_columns` picks the model's columns by field name:

    x, y, z      float32 metres in the cloud's frame (required, count 1)
    intensity    the `intensity` (or `i`) field times an explicit scale (nuScenes' range is
                 0..255); `ColumnMap.intensity` names another field, `fill_intensity` stands in
                 for a cloud without one
    e (5th)      the laser ring: `ring` (Velodyne, Ouster), `channel` (Hesai), `line` (Livox),
                 the fifth column nuScenes' key frames carry; absent -> 4 columns (e = 0)

Rows whose chosen columns are not all finite (missing returns, `is_dense` false) are dropped and
counted, so a cloud's labels answer its finite points in their order.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..preprocess import PointsError

#: sensor_msgs/PointField datatype codes -> numpy types.
POINTFIELD_TYPES = {
    1: np.int8,
    2: np.uint8,
    3: np.int16,
    4: np.uint16,
    5: np.int32,
    6: np.uint32,
    7: np.float32,
    8: np.float64,
}
#: The intensity fields looked for, in order, when `ColumnMap.intensity` names none.
INTENSITY_NAMES = ("intensity", "i")
#: The ring fields looked for, in order, when `ColumnMap.ring` names none.
RING_NAMES = ("ring", "channel", "line")


class CloudError(PointsError):
    """A cloud whose layout or values cannot become the model's points: what was expected, what
    was found, and how to fix it."""


@dataclass(frozen=True)
class Field:
    """One named field of a point record.

    Attributes:
        name: the field's name (`x`, `intensity`, ...).
        offset: bytes from the record's start.
        dtype: its numpy scalar type (native byte order; the cloud says which order it has).
        count: elements of that type (1 for a scalar).
    """

    name: str
    offset: int
    dtype: np.dtype
    count: int = 1

    @property
    def nbytes(self) -> int:
        return np.dtype(self.dtype).itemsize * self.count


@dataclass(frozen=True)
class ColumnMap:
    """How a cloud's fields become the model's columns: the recorded, explicit choices.

    Attributes:
        intensity: the field read as intensity; None: the first of `INTENSITY_NAMES` present.
        intensity_scale: intensity = field value x scale (1: the field is already 0..255, as
            Velodyne's, Hesai's and Livox's drivers write it; e.g. 255 / 65535 for a 16-bit one).
        fill_intensity: the intensity of every point of a cloud without an intensity field
            (None: such a cloud is refused, naming the fields it has).
        ring: the field read as the fifth column; None: the first of `RING_NAMES` present;
            "" (or "none"): never (4 columns).
    """

    intensity: str | None = None
    intensity_scale: float = 1.0
    fill_intensity: float | None = None
    ring: str | None = None

    def __post_init__(self):
        if not (np.isfinite(self.intensity_scale) and self.intensity_scale > 0):
            raise CloudError(
                f"intensity_scale must be a finite number > 0, got {self.intensity_scale!r}"
            )
        if self.fill_intensity is not None and not np.isfinite(self.fill_intensity):
            raise CloudError(f"fill_intensity must be a finite number, got {self.fill_intensity!r}")

    def describe(self) -> dict:
        """The choices as a record for a report or a file's metadata."""
        return {
            "intensity_field": self.intensity,
            "intensity_scale": self.intensity_scale,
            "fill_intensity": self.fill_intensity,
            "ring_field": self.ring,
        }


DEFAULT_COLUMNS = ColumnMap()


def field_list(fields: Sequence[Field]) -> str:
    """`x:float32@0 y:float32@4 ...`: a layout in one line, for error messages."""
    return (
        " ".join(
            f"{f.name}:{np.dtype(f.dtype).name}{f'x{f.count}' if f.count != 1 else ''}@{f.offset}"
            for f in fields
        )
        or "(no fields)"
    )


def record_dtype(fields: Sequence[Field], point_step: int, bigendian: bool = False) -> np.dtype:
    """The numpy structured dtype of one record of `point_step` bytes.

    Fields with count 0 (allowed by PointCloud2) are left out; a field past the record's end, two
    fields of one name, or a point_step that is not positive is refused (CloudError).
    """
    if point_step <= 0:
        raise CloudError(f"point_step must be > 0 bytes, found {point_step}")
    names, formats, offsets = [], [], []
    order = ">" if bigendian else "<"
    for f in fields:
        if f.count == 0:
            continue
        if f.count < 0 or f.offset < 0:
            raise CloudError(
                f"field {f.name!r}: offset {f.offset} and count {f.count} must be >= 0"
            )
        if f.offset + f.nbytes > point_step:
            raise CloudError(
                f"field {f.name!r} ({np.dtype(f.dtype).name} x {f.count} at byte {f.offset}) ends "
                f"at byte {f.offset + f.nbytes}, past point_step = {point_step}; the fields are "
                f"{field_list(fields)}"
            )
        if f.name in names:
            raise CloudError(f"field {f.name!r} appears twice in {field_list(fields)}")
        base = np.dtype(f.dtype).newbyteorder(order)
        names.append(f.name)
        formats.append(base if f.count == 1 else (base, (f.count,)))
        offsets.append(f.offset)
    return np.dtype(
        {"names": names, "formats": formats, "offsets": offsets, "itemsize": point_step}
    )


def cloud_records(
    data,
    fields: Sequence[Field],
    *,
    point_step: int,
    width: int,
    height: int = 1,
    row_step: int | None = None,
    bigendian: bool = False,
) -> np.ndarray:
    """View a cloud's bytes as a structured array [height * width] of its records.

    Args:
        data: the bytes (bytes, memoryview or a uint8 array) of `height` rows of `row_step`
            bytes, each row holding `width` records of `point_step` bytes (the rest padding).
        fields, point_step, bigendian: the record layout (`record_dtype`).
        row_step: bytes per row (default width * point_step, unpadded).

    Returns:
        A read-only view of `data` where rows are unpadded, else a copy without the padding.

    Raises:
        CloudError: a negative size, a row shorter than its records, or fewer bytes than
            height * row_step (a truncated message or file).
    """
    dtype = record_dtype(fields, point_step, bigendian)
    if width < 0 or height < 0:
        raise CloudError(f"a cloud's width and height must be >= 0, found {width} x {height}")
    row_step = width * point_step if row_step is None else row_step
    if row_step < width * point_step:
        raise CloudError(
            f"row_step = {row_step} bytes is less than width x point_step = {width} x "
            f"{point_step} = {width * point_step}; the message's sizes disagree"
        )
    buffer = np.frombuffer(data, np.uint8) if not isinstance(data, np.ndarray) else data
    buffer = buffer.reshape(-1).view(np.uint8)
    need = height * row_step
    if len(buffer) < need:
        raise CloudError(
            f"the cloud holds {len(buffer):,} bytes, but {height} rows of row_step {row_step} "
            f"need {need:,}: the data is truncated"
        )
    if width == 0 or height == 0:
        return np.zeros(0, dtype)
    if row_step == width * point_step:
        return buffer[: height * row_step].view(dtype)
    rows = np.lib.stride_tricks.as_strided(
        buffer, shape=(height, width * point_step), strides=(row_step, 1), writeable=False
    )
    return np.ascontiguousarray(rows).reshape(-1).view(dtype)


def _scalar(records: np.ndarray, name: str, role: str) -> np.ndarray:
    shape = records.dtype.fields[name][0].shape
    if shape:
        raise CloudError(
            f"field {name!r} has count {int(np.prod(shape))}; the model's {role} column reads one "
            "value per point (count 1)"
        )
    return records[name]


def _pick(names: Sequence[str], choice: str | None, defaults: Sequence[str]) -> str | None:
    if choice is not None:
        return choice or None
    return next((n for n in defaults if n in names), None)


@dataclass
class CloudPoints:
    """A decoded cloud.

    Attributes:
        points: float32 [N, 4] (x, y, z, intensity) or [N, 5] (+ ring), finite rows only, in the
            cloud's order.
        dropped: rows left out because a chosen column was not finite.
        columns: the field each column came from ("fill" for a filled intensity).
    """

    points: np.ndarray
    dropped: int
    columns: tuple[str, ...]


def cloud_columns(
    records: np.ndarray, columns: ColumnMap = DEFAULT_COLUMNS, *, what: str = "the cloud"
) -> CloudPoints:
    """The model's columns of a cloud's records (see the module docstring).

    Raises:
        CloudError: no x, y or z field, or one of count > 1; no intensity field and no
            fill_intensity; a named field that is absent; no finite point at all.
    """
    names = list(records.dtype.names or ())
    have = ", ".join(names) or "none"
    missing = [n for n in "xyz" if n not in names]
    if missing:
        raise CloudError(
            f"{what} has no {'/'.join(missing)} field; its fields are {have}. A point cloud for "
            "the model needs float x, y, z (metres)"
        )
    intensity = _pick(names, columns.intensity, INTENSITY_NAMES)
    if columns.intensity and intensity not in names:
        raise CloudError(
            f"{what} has no field {intensity!r} to read as intensity; its fields are {have}"
        )
    if intensity is None and columns.fill_intensity is None:
        raise CloudError(
            f"{what} has no intensity field ({' or '.join(INTENSITY_NAMES)}); its fields are "
            f"{have}. Name one (--intensity-field NAME) or fill a constant (--fill-intensity V, "
            "e.g. 0; the model was trained with intensities, so expect worse labels)"
        )
    ring = _pick(names, columns.ring if columns.ring != "none" else "", RING_NAMES)
    if columns.ring and columns.ring != "none" and ring not in names:
        raise CloudError(f"{what} has no field {ring!r} to read as the ring; its fields are {have}")
    n = len(records)
    out = np.empty((n, 5 if ring else 4), np.float32)
    for j, name in enumerate("xyz"):
        out[:, j] = _scalar(records, name, name)
    if intensity is not None:
        values = _scalar(records, intensity, "intensity")
        if columns.intensity_scale == 1.0:
            out[:, 3] = values
        else:
            out[:, 3] = values.astype(np.float64) * columns.intensity_scale
    else:
        out[:, 3] = columns.fill_intensity
    if ring:
        out[:, 4] = _scalar(records, ring, "ring")
    finite = np.isfinite(out).all(axis=1)
    dropped = int(n - finite.sum())
    if dropped:
        out = out[finite]
    if n and not len(out):
        raise CloudError(
            f"{what} has {n:,} points and none is finite (every row has a NaN or inf in x, y, z, "
            "intensity or ring): nothing to run the model on"
        )
    used = ("x", "y", "z", intensity or "fill") + ((ring,) if ring else ())
    return CloudPoints(out, dropped, used)
