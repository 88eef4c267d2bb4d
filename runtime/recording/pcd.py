"""PCL's PCD files (format v0.7): ascii, binary and binary_compressed, read with numpy only.

A PCD file is a text header, one `KEYWORD values` line each, up to and including its DATA line;
`#` starts a comment line:

    VERSION 0.7                     optional (0.7 assumed)
    FIELDS x y z intensity ring     the names, in record order (COLUMNS: an old spelling)
    SIZE 4 4 4 4 2                  bytes of one element: F 4 or 8, I and U 1, 2, 4 or 8
    TYPE F F F F U                  F float, I signed, U unsigned integer
    COUNT 1 1 1 1 1                 elements per field (optional, 1 each)
    WIDTH 26216                     points per row
    HEIGHT 1                        rows: 1 an unorganised cloud, > 1 an organised (image) one
    VIEWPOINT 0 0 0 1 0 0 0         sensor pose tx ty tz qw qx qy qz (optional, identity)
    POINTS 26216                    WIDTH x HEIGHT (optional)
    DATA binary                     ascii | binary | binary_compressed; the data follows

The data holds WIDTH x HEIGHT points, row after row (an organised cloud's row-major order):
    ascii              one point a line, the fields' values separated by spaces (`nan` for a
                       missing return), a field of COUNT n spread over n values
    binary             little-endian records of point_step = sum(SIZE x COUNT) bytes, the fields
                       packed one after another without padding (PCL names padding bytes `_`)
    binary_compressed  uint32 compressed size, uint32 uncompressed size (little-endian), then
                       LZF data which uncompresses to the fields one after another, structure of
                       arrays: all points' x, then all y, ... (a field's block: POINTS x SIZE x
                       COUNT bytes, each point's COUNT elements together, as PCL writes it; `_`
                       padding fields have no block)

`pcd_records` gives a file's structured records (a read-only view of the bytes for binary data),
`read_pcd` the model's columns through `fields.cloud_columns` (NaN rows dropped and counted, a
cloud without intensity refused unless `ColumnMap.fill_intensity` stands in). LZF is decoded by
the `lzf` module (python-lzf / python-neo-lzf) when it is installed, else by the pure-Python
decoder of `lzf.py` (an order of magnitude slower; docs/performance.md, "Recordings").
"""

from __future__ import annotations

import io
import struct
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import numpy as np

from .fields import (
    DEFAULT_COLUMNS,
    CloudError,
    CloudPoints,
    ColumnMap,
    Field,
    cloud_columns,
    cloud_records,
    field_list,
    record_dtype,
)
from .lzf import lzf_decompress, lzf_decompress_python  # noqa: F401  (importable from here)

#: The DATA kinds read here.
DATA_KINDS = ("ascii", "binary", "binary_compressed")
#: The header's keywords, in the order PCL writes them.
KEYWORDS = (
    "VERSION",
    "FIELDS",
    "SIZE",
    "TYPE",
    "COUNT",
    "WIDTH",
    "HEIGHT",
    "VIEWPOINT",
    "POINTS",
    "DATA",
)
#: (TYPE, SIZE) -> numpy scalar type.
PCD_TYPES = {
    ("F", 4): np.float32,
    ("F", 8): np.float64,
    ("I", 1): np.int8,
    ("I", 2): np.int16,
    ("I", 4): np.int32,
    ("I", 8): np.int64,
    ("U", 1): np.uint8,
    ("U", 2): np.uint16,
    ("U", 4): np.uint32,
    ("U", 8): np.uint64,
}
TYPE_NAMES = {"F": "float", "I": "signed integer", "U": "unsigned integer"}
#: The sensor pose of a file without VIEWPOINT: tx ty tz qw qx qy qz.
IDENTITY_VIEWPOINT = (0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0)
#: PCL's name for padding bytes inside a binary record (left out of the records).
PADDING = "_"
#: A header line longer than this is not one (a binary file read as text).
MAX_HEADER_LINE = 65536


@dataclass(frozen=True)
class PcdHeader:
    """A PCD file's header.

    Attributes:
        version: the VERSION given ("0.7" when absent).
        fields, sizes, types, counts: per field its name, element bytes, kind ('F', 'I' or
            'U') and element count (tuples of one length).
        width, height: points per row and rows (height 1: unorganised).
        viewpoint: the sensor pose, tx ty tz qw qx qy qz.
        points: width x height.
        data: 'ascii', 'binary' or 'binary_compressed'.
        header_bytes: the offset of the data from the file's start.
    """

    version: str
    fields: tuple[str, ...]
    sizes: tuple[int, ...]
    types: tuple[str, ...]
    counts: tuple[int, ...]
    width: int
    height: int
    viewpoint: tuple[float, ...]
    points: int
    data: str
    header_bytes: int

    @property
    def point_step(self) -> int:
        """Bytes of one binary record: sum(size x count), padding fields included."""
        return sum(s * c for s, c in zip(self.sizes, self.counts))

    @property
    def record_fields(self) -> list[Field]:
        """The fields as `Field`s at PCL's packed offsets (padding `_` fields left out)."""
        out, offset = [], 0
        for name, size, kind, count in zip(self.fields, self.sizes, self.types, self.counts):
            if name != PADDING:
                out.append(Field(name, offset, np.dtype(PCD_TYPES[kind, size]), count))
            offset += size * count
        return out

    @property
    def dtype(self) -> np.dtype:
        """The structured dtype of one record (`fields.record_dtype`, little-endian)."""
        return record_dtype(self.record_fields, self.point_step)


def read_pcd(path: str | Path, columns: ColumnMap = DEFAULT_COLUMNS) -> CloudPoints:
    """The model's columns of a PCD file (see `fields.cloud_columns`).

    Returns:
        CloudPoints: points float32 [N, 4] or [N, 5] (finite rows, in the file's order),
        dropped (rows with a NaN or inf), columns (the field of each column).

    Raises:
        CloudError: a file that is not a readable PCD (see `pcd_records`), or fields that cannot
            become the model's columns (no x, y, z; no intensity and no fill_intensity; ...).
    """
    path = Path(path)
    _, records = pcd_records(path)
    return cloud_columns(records, columns, what=path.name)


def pcd_records(path: str | Path) -> tuple[PcdHeader, np.ndarray]:
    """A PCD file's header and records.

    Returns:
        (header, records): records a structured array [points] of `header.dtype`, organised
        clouds in row-major order; for binary data a read-only view of the file's bytes.

    Raises:
        FileNotFoundError: no file at path.
        CloudError: a header `read_pcd_header` refuses; data shorter than the header says;
            binary_compressed sizes that disagree or LZF data that does not decode; ascii lines
            that are not POINTS lines of the fields' values.
    """
    path = Path(path)
    if path.is_dir():
        raise CloudError(f"{path} is a directory; pass one .pcd file")
    if not path.is_file():
        raise FileNotFoundError(f"no PCD file at {path}")
    with open(path, "rb") as fh:
        header = read_pcd_header(fh, name=path.name)
        body = fh.read()
    return header, decode_pcd_data(header, body, name=path.name)


def decode_pcd_data(header: PcdHeader, body: bytes, *, name: str = "the PCD data") -> np.ndarray:
    """The records [header.points] of the data after a header (see `pcd_records`)."""
    if header.points == 0:
        return np.zeros(0, header.dtype)
    if header.data == "binary":
        return _binary(header, body, name)
    if header.data == "binary_compressed":
        return _binary_compressed(header, body, name)
    return _ascii(header, body, name)


def _binary(header: PcdHeader, body: bytes, name: str) -> np.ndarray:
    need = header.points * header.point_step
    if len(body) < need:
        raise CloudError(
            f"{name}: the binary data holds {len(body):,} bytes, but {header.points:,} points of "
            f"{header.point_step} bytes ({field_list(header.record_fields)}) need {need:,}: the "
            "file is truncated"
        )
    return cloud_records(
        body,
        header.record_fields,
        point_step=header.point_step,
        width=header.width,
        height=header.height,
    )


def _binary_compressed(header: PcdHeader, body: bytes, name: str) -> np.ndarray:
    if len(body) < 8:
        raise CloudError(
            f"{name}: binary_compressed data starts with two uint32 sizes (8 bytes), found "
            f"{len(body)} bytes: the file is truncated"
        )
    compressed, uncompressed = struct.unpack_from("<II", body)
    fields = header.record_fields
    need = header.points * sum(f.nbytes for f in fields)
    if uncompressed != need:
        raise CloudError(
            f"{name}: binary_compressed data says {uncompressed:,} bytes uncompressed, but "
            f"{header.points:,} points of {field_list(fields)} hold {need:,}: the sizes "
            "disagree (a damaged file, or a header that does not describe its data)"
        )
    if 8 + compressed > len(body):
        raise CloudError(
            f"{name}: binary_compressed data says {compressed:,} compressed bytes follow its "
            f"sizes, found {len(body) - 8:,}: the file is truncated"
        )
    raw = lzf_decompress(body[8 : 8 + compressed], uncompressed, name=name)
    records = np.zeros(header.points, header.dtype)
    offset = 0
    for f in fields:  # structure of arrays: one block per field, each point's elements together
        block = np.frombuffer(raw, f.dtype.newbyteorder("<"), header.points * f.count, offset)
        records[f.name] = block.reshape(header.points, f.count) if f.count > 1 else block
        offset += header.points * f.nbytes
    return records


def _ascii(header: PcdHeader, body: bytes, name: str) -> np.ndarray:
    try:
        text = body.decode("ascii")
    except UnicodeDecodeError as err:
        raise CloudError(
            f"{name}: DATA ascii, but byte {err.start:,} of the data (0x{body[err.start]:02x}) is "
            "not text; expected lines of numbers"
        ) from None
    fields = header.record_fields
    parse = _ascii_dtype(header)
    try:
        with warnings.catch_warnings():  # an empty data part: refused below, by its line count
            warnings.simplefilter("ignore", UserWarning)
            values = np.loadtxt(io.StringIO(text), dtype=parse, comments="#", ndmin=1)
    except ValueError as err:
        raise CloudError(_ascii_problem(header, text, name, err)) from None
    if len(values) != header.points:
        raise CloudError(
            f"{name}: the ascii data has {len(values):,} lines of values, but the header says "
            f"POINTS {header.points:,} (WIDTH {header.width} x HEIGHT {header.height}): the file "
            "is truncated or its header is wrong"
        )
    if parse == header.dtype:
        return values
    records = np.zeros(header.points, header.dtype)
    for f in fields:
        records[f.name] = values[f.name]
    return records


def _ascii_dtype(header: PcdHeader) -> np.dtype:
    """The dtype np.loadtxt parses one line into: the records' own, unless padding fields take
    values (then each becomes a throwaway float64 field)."""
    if PADDING not in header.fields:
        return header.dtype
    formats = []
    for i, (name, size, kind, count) in enumerate(
        zip(header.fields, header.sizes, header.types, header.counts)
    ):
        base = np.dtype(np.float64 if name == PADDING else PCD_TYPES[kind, size])
        formats.append(
            (f"_pad{i}" if name == PADDING else name, base, (count,) if count > 1 else ())
        )
    return np.dtype(formats)


def _ascii_problem(header: PcdHeader, text: str, name: str, err: ValueError) -> str:
    """Why ascii data did not parse: the first line with a wrong number of values, else numpy's
    reason (a value that is not a number of its field's type)."""
    expect = sum(header.counts)
    layout = " ".join(f"{n}x{c}" if c > 1 else n for n, c in zip(header.fields, header.counts))
    number = 0
    for line in text.splitlines():
        values = line.split("#", 1)[0].split()
        if not values:
            continue
        number += 1
        if len(values) != expect:
            return (
                f"{name}: ascii data line {number} has {len(values)} values, expected {expect} "
                f"(one per field element: {layout})"
            )
    return f"{name}: the ascii data is not {header.points:,} lines of {layout}: {err}"


def read_pcd_header(source: BinaryIO | bytes, *, name: str | None = None) -> PcdHeader:
    """Parse a PCD header up to and including its DATA line.

    Args:
        source: a binary stream at the file's start (left at the data's first byte) or the
            file's bytes.
        name: the file named in errors (default: the stream's file name).

    Returns:
        The header; `header_bytes` counts from the stream's position on entry.

    Raises:
        CloudError: what was expected and found: an empty file, a line that is not a header
            line, a header without a DATA line (not a PCD file, or a truncated one), no FIELDS,
            SIZE / TYPE / COUNT not one per field, an unknown TYPE or a SIZE it cannot have,
            POINTS other than WIDTH x HEIGHT, an unknown DATA kind, a number that is not one.
    """
    stream = io.BytesIO(source) if isinstance(source, bytes | bytearray | memoryview) else source
    name = name or Path(str(getattr(stream, "name", ""))).name or "the PCD data"
    values: dict[str, list[str]] = {}
    consumed = lines = 0
    while "DATA" not in values:
        raw = stream.readline(MAX_HEADER_LINE)
        if not raw:
            raise CloudError(_no_data_line(name, lines, values))
        lines += 1
        consumed += len(raw)
        if len(raw) == MAX_HEADER_LINE and not raw.endswith(b"\n"):
            raise CloudError(
                f"{name}: header line {lines} runs over {MAX_HEADER_LINE:,} bytes without a line "
                "break; expected a PCD header (short 'KEYWORD values' lines): not a PCD file"
            )
        key, words = _header_line(raw, lines, name)
        if key is None:
            continue
        if key in values:
            raise CloudError(f"{name}: header line {lines}: a second {key} line; expected one")
        values[key] = words
    return _header(values, name, consumed)


def _no_data_line(name: str, lines: int, values: dict) -> str:
    if not lines:
        return (
            f"{name} is empty (0 bytes); expected a PCD file: a header (FIELDS, SIZE, TYPE, "
            "WIDTH, HEIGHT, POINTS) ending with its DATA line, then the points"
        )
    found = ", ".join(values) or "no header keyword"
    return (
        f"{name}: the header ends after {lines} lines without a DATA line (found {found}); "
        "expected a PCD header ending with 'DATA ascii|binary|binary_compressed': not a PCD "
        "file, or a truncated one"
    )


def _header_line(raw: bytes, number: int, name: str) -> tuple[str | None, list[str]]:
    """(KEYWORD, its values) of one header line; (None, []) for a blank or comment line."""
    try:
        words = raw.decode("ascii").split()
    except UnicodeDecodeError:
        raise CloudError(
            f"{name}: header line {number} is not text; expected a PCD header line such as "
            "'FIELDS x y z': not a PCD file (or its header is damaged)"
        ) from None
    if not words or words[0].startswith("#"):
        return None, []
    key = "FIELDS" if words[0].upper() == "COLUMNS" else words[0].upper()
    if key not in KEYWORDS:
        shown = words[0] if len(words[0]) <= 40 else words[0][:40] + "..."
        raise CloudError(
            f"{name}: header line {number} starts with {shown!r}; expected a PCD header keyword "
            f"({', '.join(KEYWORDS)}): not a PCD file"
        )
    return key, words[1:]


def _header(values: dict[str, list[str]], name: str, header_bytes: int) -> PcdHeader:
    fields = tuple(values.get("FIELDS", ()))
    if not fields:
        raise CloudError(
            f"{name}: the header has no field names (found {', '.join(values)}); expected a "
            "line such as 'FIELDS x y z intensity'"
        )
    sizes = _numbers(values, "SIZE", fields, name)
    types = tuple(t.upper() for t in _per_field(values, "TYPE", fields, name))
    counts = _numbers(values, "COUNT", fields, name) if "COUNT" in values else (1,) * len(fields)
    _check_fields(fields, sizes, types, counts, name)
    width, height, points = _extent(values, name)
    data = " ".join(values["DATA"]).lower()
    if data not in DATA_KINDS:
        raise CloudError(
            f"{name}: DATA {' '.join(values['DATA'])!r}; expected one of {', '.join(DATA_KINDS)}"
        )
    return PcdHeader(
        version=" ".join(values.get("VERSION", ())) or "0.7",
        fields=fields,
        sizes=sizes,
        types=types,
        counts=counts,
        width=width,
        height=height,
        viewpoint=_viewpoint(values, name),
        points=points,
        data=data,
        header_bytes=header_bytes,
    )


def _per_field(values: dict, key: str, fields: tuple[str, ...], name: str) -> list[str]:
    if key not in values:
        raise CloudError(
            f"{name}: the header has no {key} line; expected one value per field "
            f"({' '.join(fields)})"
        )
    words = values[key]
    if len(words) != len(fields):
        raise CloudError(
            f"{name}: {key} has {len(words)} values ({' '.join(words) or 'none'}), expected "
            f"{len(fields)}: one per field of FIELDS {' '.join(fields)}"
        )
    return words


def _numbers(values: dict, key: str, fields: tuple[str, ...], name: str) -> tuple[int, ...]:
    return tuple(_whole(w, key, name) for w in _per_field(values, key, fields, name))


def _whole(word: str, key: str, name: str) -> int:
    try:
        number = int(word)
    except ValueError:
        raise CloudError(f"{name}: {key} {word!r} is not a whole number; expected one") from None
    if number < 0:
        raise CloudError(f"{name}: {key} {number} is negative; expected a number >= 0")
    return number


def _check_fields(fields, sizes, types, counts, name: str) -> None:
    for field, size, kind, count in zip(fields, sizes, types, counts):
        if kind not in TYPE_NAMES:
            raise CloudError(
                f"{name}: field {field!r} has TYPE {kind!r}; expected F (float), I (signed "
                "integer) or U (unsigned integer)"
            )
        allowed = sorted(s for t, s in PCD_TYPES if t == kind)
        if size not in allowed:
            raise CloudError(
                f"{name}: field {field!r} has TYPE {kind} ({TYPE_NAMES[kind]}) and SIZE {size}; "
                f"expected a SIZE of {_alternatives(allowed)} bytes for that type"
            )
        if count < 1:
            raise CloudError(f"{name}: field {field!r} has COUNT {count}; expected 1 or more")
    named = [f for f in fields if f != PADDING]
    twice = sorted({f for f in named if named.count(f) > 1})
    if twice:
        raise CloudError(
            f"{name}: FIELDS names {', '.join(twice)} more than once; expected distinct names "
            f"(found {' '.join(fields)})"
        )


def _alternatives(values) -> str:
    """'1, 2, 4 or 8'."""
    words = [str(v) for v in values]
    return words[0] if len(words) == 1 else f"{', '.join(words[:-1])} or {words[-1]}"


def _extent(values: dict, name: str) -> tuple[int, int, int]:
    """(width, height, points) with PCL's defaults: no HEIGHT 1; neither WIDTH nor HEIGHT an
    unorganised cloud of POINTS; no POINTS width x height."""

    def one(key: str) -> int | None:
        if key not in values:
            return None
        if len(values[key]) != 1:
            raise CloudError(
                f"{name}: {key} {' '.join(values[key]) or '(empty)'}; expected one whole number"
            )
        return _whole(values[key][0], key, name)

    width, height, points = one("WIDTH"), one("HEIGHT"), one("POINTS")
    if width is None:
        if height is not None or points is None:
            raise CloudError(
                f"{name}: the header has no WIDTH; expected 'WIDTH N' (points per row) with "
                "'HEIGHT R' (rows) or 'POINTS N'"
            )
        width = points
    height = 1 if height is None else height
    points = width * height if points is None else points
    if points != width * height:
        raise CloudError(
            f"{name}: POINTS {points:,}, but WIDTH x HEIGHT = {width:,} x {height:,} = "
            f"{width * height:,}; expected them equal"
        )
    return width, height, points


def _viewpoint(values: dict, name: str) -> tuple[float, ...]:
    if "VIEWPOINT" not in values:
        return IDENTITY_VIEWPOINT
    words = values["VIEWPOINT"]
    try:
        pose = tuple(float(w) for w in words)
    except ValueError:
        pose = ()
    if len(pose) != 7:
        raise CloudError(
            f"{name}: VIEWPOINT {' '.join(words) or '(empty)'}; expected 7 numbers "
            "(tx ty tz qw qx qy qz)"
        )
    return pose
