"""PCD files (pointocc_runtime.recording.pcd): the three encodings against pypcd4 as an
independent reader, organised clouds, fields of count > 1 and of every type, the real files of
../shared/data/lidar_pcd, refused files, and the pure-Python LZF decoder against the `lzf`
module.

Files pypcd4 cannot write (organised, count > 1 in PCL's compressed layout, odd headers,
truncated data) are written byte by byte here by `pcd_bytes`."""

import os
import struct

import numpy as np
import pytest
from conftest import shared_file

from pointocc_runtime.recording import lzf as pcd_lzf
from pointocc_runtime.recording.fields import CloudError, ColumnMap
from pointocc_runtime.recording.pcd import (
    IDENTITY_VIEWPOINT,
    PcdHeader,
    lzf_decompress,
    lzf_decompress_python,
    pcd_records,
    read_pcd,
    read_pcd_header,
)

ENCODINGS = ("ascii", "binary", "binary_compressed")
KINDS = {"f": "F", "i": "I", "u": "U"}


# ---- writing PCD files by hand -------------------------------------------------------------


def lzf_literal(data: bytes) -> bytes:
    """Valid LZF that only copies: literal runs of up to 32 bytes (no `lzf` module needed)."""
    out = bytearray()
    for i in range(0, len(data), 32):
        chunk = data[i : i + 32]
        out.append(len(chunk) - 1)
        out += chunk
    return bytes(out)


def lzf_compress(data: bytes) -> bytes:
    try:
        import lzf
    except ImportError:
        return lzf_literal(data)
    return lzf.compress(data, len(data) + len(data) // 16 + 64)


def header_text(records: np.ndarray, data: str, width=None, height=1) -> str:
    """PCL's header for a packed structured array (fields in order, no padding)."""
    names = records.dtype.names
    sizes, types, counts = [], [], []
    for n in names:
        base, shape = records.dtype[n].base, records.dtype[n].shape
        sizes.append(str(base.itemsize))
        types.append(KINDS[base.kind])
        counts.append(str(int(np.prod(shape))) if shape else "1")
    width = len(records) // height if width is None else width
    return (
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n"
        f"FIELDS {' '.join(names)}\nSIZE {' '.join(sizes)}\nTYPE {' '.join(types)}\n"
        f"COUNT {' '.join(counts)}\nWIDTH {width}\nHEIGHT {height}\n"
        f"VIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(records)}\nDATA {data}\n"
    )


def ascii_value(value) -> str:
    if isinstance(value, np.floating):
        return repr(float(value))  # a float32's exact value: parses back to the same float32
    return str(int(value))


def data_bytes(records: np.ndarray, data: str) -> bytes:
    """The data part, as PCL writes it (compressed: one block per field, point-major)."""
    if data == "binary":
        return records.tobytes()
    if data == "binary_compressed":
        raw = b"".join(np.ascontiguousarray(records[n]).tobytes() for n in records.dtype.names)
        packed = lzf_compress(raw)
        return struct.pack("<II", len(packed), len(raw)) + packed
    lines = []
    for row in records:
        lines.append(
            " ".join(ascii_value(v) for n in records.dtype.names for v in np.ravel(row[n]))
        )
    return ("\n".join(lines) + "\n").encode()


def pcd_bytes(records: np.ndarray, data: str, height: int = 1) -> bytes:
    return header_text(records, data, height=height).encode() + data_bytes(records, data)


def write(tmp_path, name: str, content: bytes | str):
    path = tmp_path / name
    path.write_bytes(content.encode() if isinstance(content, str) else content)
    return path


# ---- a LiDAR cloud through pypcd4 ----------------------------------------------------------

N = 256
NAN_ROW = 5


def lidar_columns() -> dict:
    """x y z intensity (float32) ring (uint16) t (float64); every float a multiple of 2**-10, so
    pypcd4's ascii ('%.10f') holds it exactly; row NAN_ROW a missing return (NaN x, y, z)."""
    rng = np.random.default_rng(7)
    cols = {
        "x": (rng.integers(-80_000, 80_000, N) / 1024).astype(np.float32),
        "y": (rng.integers(-80_000, 80_000, N) / 1024).astype(np.float32),
        "z": (rng.integers(-3_000, 3_000, N) / 1024).astype(np.float32),
        "intensity": rng.integers(0, 256, N).astype(np.float32),
        "ring": rng.integers(0, 32, N).astype(np.uint16),
        "t": 1.7e9 + rng.integers(0, 100_000, N) / 1024,
    }
    cols["ring"][0] = 65535
    for axis in "xyz":
        cols[axis][NAN_ROW] = np.nan
    return cols


@pytest.fixture(scope="module")
def lidar_files(tmp_path_factory):
    pypcd4 = pytest.importorskip("pypcd4")
    cols = lidar_columns()
    cloud = pypcd4.PointCloud.from_points(
        [cols[n] for n in cols], tuple(cols), (np.float32,) * 4 + (np.uint16, np.float64)
    )
    folder = tmp_path_factory.mktemp("lidar_pcd")
    paths = {}
    for data in ENCODINGS:
        paths[data] = folder / f"lidar_{data}.pcd"
        cloud.save(paths[data], encoding=pypcd4.Encoding(data))
    return cols, paths


@pytest.mark.parametrize("data", ENCODINGS)
def test_each_encoding_equals_pypcd4(lidar_files, data):
    """Every field of every encoding equals the source and pypcd4's reading, type and value."""
    from pypcd4 import PointCloud

    cols, paths = lidar_files
    header, records = pcd_records(paths[data])
    assert header.data == data and header.points == N and header.fields == tuple(cols)
    assert header.point_step == 4 * 4 + 2 + 8
    reference = PointCloud.from_path(paths[data])
    for name, values in cols.items():
        assert records[name].dtype == values.dtype, name
        np.testing.assert_array_equal(records[name], values, err_msg=name)
        np.testing.assert_array_equal(records[name], reference.pc_data[name], err_msg=name)
    stacked = np.column_stack([records[n].astype(np.float64) for n in cols])
    np.testing.assert_array_equal(stacked, reference.numpy())


@pytest.mark.parametrize("data", ENCODINGS)
def test_model_columns_drop_the_nan_row(lidar_files, data):
    """read_pcd: float32 x y z intensity ring equal to the source, the NaN row left out."""
    cols, paths = lidar_files
    cloud = read_pcd(paths[data])
    keep = np.arange(N) != NAN_ROW
    expected = np.column_stack([cols[n][keep] for n in ("x", "y", "z", "intensity", "ring")])
    assert cloud.points.dtype == np.float32 and cloud.points.shape == (N - 1, 5)
    np.testing.assert_array_equal(cloud.points, expected.astype(np.float32))
    assert cloud.dropped == 1
    assert cloud.columns == ("x", "y", "z", "intensity", "ring")


def test_compressed_file_without_the_lzf_module(lidar_files, monkeypatch):
    """The pure-Python decoder reads pypcd4's binary_compressed file to the same records."""
    cols, paths = lidar_files
    monkeypatch.setattr(pcd_lzf, "_lzf", None)
    _, records = pcd_records(paths["binary_compressed"])
    for name, values in cols.items():
        np.testing.assert_array_equal(records[name], values, err_msg=name)


def test_binary_records_view_the_file_bytes(lidar_files):
    """Binary data is not copied field by field: one read-only record view."""
    _, records = pcd_records(lidar_files[1]["binary"])
    assert not records.flags.writeable and not records.flags.owndata


# ---- layouts pypcd4 does not write ---------------------------------------------------------


@pytest.mark.parametrize("data", ENCODINGS)
def test_organised_cloud_is_row_major(tmp_path, data):
    """HEIGHT 4 x WIDTH 8: 32 records, record r * 8 + c holding row r, column c."""
    rows, cols = np.divmod(np.arange(32), 8)
    records = np.zeros(32, [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4")])
    records["x"], records["y"], records["z"] = rows, cols, rows * 10 + cols
    path = write(tmp_path, "organised.pcd", pcd_bytes(records, data, height=4))
    header, got = pcd_records(path)
    assert (header.width, header.height, header.points) == (8, 4, 32)
    np.testing.assert_array_equal(got["x"].reshape(4, 8), np.repeat(np.arange(4), 8).reshape(4, 8))
    np.testing.assert_array_equal(got["y"].reshape(4, 8), np.tile(np.arange(8), (4, 1)))
    np.testing.assert_array_equal(read_pcd(path).points[:, 2], rows * 10 + cols)


def normal_records() -> np.ndarray:
    rng = np.random.default_rng(3)
    dtype = [
        ("x", "<f4"),
        ("y", "<f4"),
        ("z", "<f4"),
        ("normal", "<f4", (3,)),
        ("intensity", "<f4"),
    ]
    records = np.zeros(10, dtype)
    for name in ("x", "y", "z", "intensity"):
        records[name] = rng.integers(-1000, 1000, 10) / 8
    records["normal"] = rng.integers(-64, 64, (10, 3)) / 64
    return records


@pytest.mark.parametrize("data", ENCODINGS)
def test_count_3_field_is_kept_and_refused_only_as_a_model_column(tmp_path, data):
    """`normal` COUNT 3 reads as a (3,) subarray; the model ignores it unless it is chosen."""
    records = normal_records()
    path = write(tmp_path, "normals.pcd", pcd_bytes(records, data))
    header, got = pcd_records(path)
    assert header.counts == (1, 1, 1, 3, 1) and header.point_step == 28
    layout = [(f.name, f.offset, f.count) for f in header.record_fields]
    assert layout == [
        ("x", 0, 1),
        ("y", 4, 1),
        ("z", 8, 1),
        ("normal", 12, 3),
        ("intensity", 24, 1),
    ]
    assert got["normal"].shape == (10, 3)
    for name in records.dtype.names:
        np.testing.assert_array_equal(got[name], records[name], err_msg=name)
    cloud = read_pcd(path)
    assert cloud.points.shape == (10, 4)
    np.testing.assert_array_equal(cloud.points[:, 3], records["intensity"])
    with pytest.raises(CloudError, match="field 'normal' has count 3"):
        read_pcd(path, ColumnMap(intensity="normal"))


@pytest.mark.parametrize("data", ("ascii", "binary"))
def test_count_3_field_equals_pypcd4(tmp_path, data):
    """pypcd4 splits `normal` into normal__0000..2: the same values, element by element.
    (Not for binary_compressed: pypcd4 puts each element in a block of its own, PCL and this
    reader keep each point's three elements together in one block per field.)"""
    from_path = pytest.importorskip("pypcd4").PointCloud.from_path
    records = normal_records()
    path = write(tmp_path, "normals.pcd", pcd_bytes(records, data))
    got, reference = pcd_records(path)[1], from_path(path).pc_data
    for k in range(3):
        np.testing.assert_array_equal(got["normal"][:, k], reference[f"normal__{k:04d}"])


@pytest.mark.parametrize("data", ENCODINGS)
def test_every_type_and_size_reads_exactly(tmp_path, data):
    """F 4/8, I 1/2/4/8, U 1/2/4/8 with their extreme values, NaN and inf in the floats."""
    names = ("x", "y", "z", "f8", "i1", "i2", "i4", "i8", "u1", "u2", "u4", "u8")
    types = ("<f4",) * 3 + ("<f8", "i1", "<i2", "<i4", "<i8", "u1", "<u2", "<u4", "<u8")
    records = np.zeros(4, list(zip(names, types)))
    for name, t in zip(names[4:], types[4:]):
        info = np.iinfo(t)
        records[name] = [info.min, info.max, 0, info.max // 3]
    records["x"] = [np.float32(1e-30), np.finfo(np.float32).max, -0.0, np.float32(1 / 3)]
    records["y"] = [np.nan, np.inf, -np.inf, 1.0]
    records["f8"] = [np.finfo(np.float64).tiny, -np.finfo(np.float64).max, 1 / 3, np.nan]
    path = write(tmp_path, "types.pcd", pcd_bytes(records, data))
    header, got = pcd_records(path)
    assert header.types == ("F",) * 4 + ("I",) * 4 + ("U",) * 4
    assert header.sizes == (4, 4, 4, 8, 1, 2, 4, 8, 1, 2, 4, 8)
    for name in names:
        assert got[name].dtype == records[name].dtype, name
        np.testing.assert_array_equal(got[name], records[name], err_msg=name)


def test_tolerant_header_defaults(tmp_path):
    """No VERSION, VIEWPOINT, COUNT, HEIGHT or POINTS; comments, blank lines, CRLF, tabs."""
    text = (
        "# written by hand\r\n\r\nFIELDS x y z\tintensity\r\n# a comment\r\nSIZE 4 4 4 4\r\n"
        "TYPE F F F F\r\nWIDTH 2\r\nDATA ascii\r\n1 2 3 4\r\n5 6 7 8\r\n"
    )
    path = write(tmp_path, "odd.pcd", text)
    header, records = pcd_records(path)
    assert header == PcdHeader(
        version="0.7",
        fields=("x", "y", "z", "intensity"),
        sizes=(4, 4, 4, 4),
        types=("F", "F", "F", "F"),
        counts=(1, 1, 1, 1),
        width=2,
        height=1,
        viewpoint=IDENTITY_VIEWPOINT,
        points=2,
        data="ascii",
        header_bytes=text.index("1 2 3 4"),
    )
    np.testing.assert_array_equal(read_pcd(path).points, [[1, 2, 3, 4], [5, 6, 7, 8]])


def test_header_from_bytes_and_stream_stops_at_data(tmp_path):
    """read_pcd_header takes bytes or a stream and leaves the stream at the data's first byte;
    POINTS alone (no WIDTH, no HEIGHT) is an unorganised cloud, as in PCL."""
    head = b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nVIEWPOINT 1 2 3 1 0 0 0\nPOINTS 5\nDATA binary\n"
    header = read_pcd_header(head + b"\x00" * 60)
    assert (header.width, header.height, header.points) == (5, 1, 5)
    assert header.viewpoint == (1.0, 2.0, 3.0, 1.0, 0.0, 0.0, 0.0)
    assert header.header_bytes == len(head)
    path = write(tmp_path, "h.pcd", head + b"\x01" * 60)
    with open(path, "rb") as fh:
        assert read_pcd_header(fh) == header
        assert fh.tell() == len(head) and fh.read(1) == b"\x01"


def test_padding_fields_are_left_out(tmp_path):
    """PCL names padding bytes `_` (SIZE 1 TYPE U COUNT n): skipped, offsets still counted."""
    layout = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("pad", "u1", (4,)), ("intensity", "<f4")]
    records = np.zeros(3, layout)
    records["x"], records["intensity"] = [1, 2, 3], [7, 8, 9]
    records["pad"] = 255
    text = header_text(records, "binary").replace("pad", "_")
    path = write(tmp_path, "padded.pcd", text.encode() + records.tobytes())
    header, got = pcd_records(path)
    assert got.dtype.names == ("x", "y", "z", "intensity") and header.point_step == 20
    assert [f.offset for f in header.record_fields] == [0, 4, 8, 16]
    np.testing.assert_array_equal(read_pcd(path).points[:, [0, 3]], [[1, 7], [2, 8], [3, 9]])
    ascii_text = header_text(records, "ascii").replace("pad", "_")
    ascii_path = write(tmp_path, "padded_ascii.pcd", ascii_text + "1 0 0 9 9 9 9 7\n" * 3)
    np.testing.assert_array_equal(pcd_records(ascii_path)[1]["intensity"], [7, 7, 7])


def test_empty_cloud(tmp_path):
    """POINTS 0 (pypcd4 writes no data after the header): zero records of the fields' dtype."""
    records = np.zeros(0, [("x", "<f4"), ("y", "<f4"), ("z", "<f4")])
    for data in ENCODINGS:
        path = write(tmp_path, f"empty_{data}.pcd", header_text(records, data))
        header, got = pcd_records(path)
        assert header.points == 0 and got.shape == (0,) and got.dtype.names == ("x", "y", "z")


# ---- the real files of ../shared/data/lidar_pcd --------------------------------------------


def test_real_velodyne_vlp32():
    """26,216 x y z points, binary; no intensity: refused by default, filled with 0 on request."""
    path = shared_file("lidar_pcd", "velodyne_vlp32.pcd")
    header, records = pcd_records(path)
    assert header.fields == ("x", "y", "z") and header.data == "binary"
    assert header.points == len(records) == 26_216
    pypcd4 = pytest.importorskip("pypcd4")
    reference = pypcd4.PointCloud.from_path(path).numpy()
    np.testing.assert_array_equal(np.column_stack([records[n] for n in "xyz"]), reference)
    with pytest.raises(CloudError, match=r"its fields are x, y, z\..*--fill-intensity"):
        read_pcd(path)
    cloud = read_pcd(path, ColumnMap(fill_intensity=0.0))
    assert cloud.columns == ("x", "y", "z", "fill")
    assert len(cloud.points) + cloud.dropped == 26_216 and cloud.points.shape[1] == 4
    assert (cloud.points[:, 3] == 0).all()
    finite = np.isfinite(reference).all(axis=1)
    np.testing.assert_array_equal(cloud.points[:, :3], reference[finite])


@pytest.mark.parametrize(
    "name, expected",
    [
        ("ascii_xyz.pcd", [[1.5, -2.25, 3.0], [-4.5, 5.125, 6.75]]),
        # the binary file's own values (its bytes: 1.25 2.5 -3.75 / -10 20 30), not the ascii's
        ("binary_xyz.pcd", [[1.25, 2.5, -3.75], [-10.0, 20.0, 30.0]]),
    ],
)
def test_real_two_point_files(name, expected):
    """Two x y z points each, equal to pypcd4's reading."""
    path = shared_file("lidar_pcd", name)
    header, records = pcd_records(path)
    assert header.points == 2 and header.data == name.split("_")[0]
    got = np.column_stack([records[n] for n in "xyz"])
    np.testing.assert_array_equal(got, np.array(expected, np.float32))
    pypcd4 = pytest.importorskip("pypcd4")
    np.testing.assert_array_equal(got, pypcd4.PointCloud.from_path(path).numpy())


# ---- files refused -------------------------------------------------------------------------

XYZ = "FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"


def xyz_header(data="binary", width=2, height=1, points=2, fields=XYZ) -> str:
    return f"VERSION 0.7\n{fields}WIDTH {width}\nHEIGHT {height}\nPOINTS {points}\nDATA {data}\n"


TWO_POINTS = np.arange(6, dtype="<f4").tobytes()

BAD_FILES = {
    "empty": (b"", r"empty \(0 bytes\); expected a PCD file"),
    "text": (
        b"hello, this is a note\nnot a point cloud\n",
        r"header line 1 starts with 'hello,'; expected a PCD header keyword",
    ),
    "binary junk": (
        bytes(range(255, -1, -1)) * 4,
        r"header line 1 is not text; expected a PCD header",
    ),
    "no DATA line": (
        (XYZ + "WIDTH 2\n").encode(),
        r"ends after 5 lines without a DATA line \(found FIELDS, SIZE, TYPE, COUNT, WIDTH\)",
    ),
    "no FIELDS": (
        b"SIZE 4\nTYPE F\nWIDTH 1\nDATA ascii\n1\n",
        r"no field names \(found SIZE, TYPE, WIDTH, DATA\); expected a line such as 'FIELDS",
    ),
    "truncated binary": (
        xyz_header().encode() + TWO_POINTS[:-5],
        r"holds 19 bytes, but 2 points of 12 bytes .* need 24: the file is truncated",
    ),
    "SIZE count": (
        xyz_header(fields=XYZ.replace("SIZE 4 4 4", "SIZE 4 4")).encode() + TWO_POINTS,
        r"SIZE has 2 values \(4 4\), expected 3: one per field of FIELDS x y z",
    ),
    "TYPE count": (
        xyz_header(fields=XYZ.replace("TYPE F F F", "TYPE F F F F")).encode() + TWO_POINTS,
        r"TYPE has 4 values \(F F F F\), expected 3",
    ),
    "COUNT count": (
        xyz_header(fields=XYZ.replace("COUNT 1 1 1", "COUNT 1")).encode() + TWO_POINTS,
        r"COUNT has 1 values \(1\), expected 3",
    ),
    "unknown TYPE": (
        xyz_header(fields=XYZ.replace("TYPE F F F", "TYPE F F D")).encode() + TWO_POINTS,
        r"field 'z' has TYPE 'D'; expected F \(float\), I \(signed integer\) or U",
    ),
    "bad float SIZE": (
        xyz_header(fields=XYZ.replace("SIZE 4 4 4", "SIZE 4 4 2")).encode() + TWO_POINTS,
        r"field 'z' has TYPE F \(float\) and SIZE 2; expected a SIZE of 4 or 8 bytes",
    ),
    "bad integer SIZE": (
        xyz_header(
            fields=XYZ.replace("SIZE 4 4 4", "SIZE 4 4 3").replace("F F F", "F F U")
        ).encode(),
        r"field 'z' has TYPE U \(unsigned integer\) and SIZE 3; expected a SIZE of 1, 2, 4 or 8 "
        r"bytes",
    ),
    "POINTS != WIDTH x HEIGHT": (
        xyz_header(width=2, height=2, points=3).encode() + TWO_POINTS,
        r"POINTS 3, but WIDTH x HEIGHT = 2 x 2 = 4; expected them equal",
    ),
    "unknown DATA": (
        xyz_header(data="binary_lz4").encode() + TWO_POINTS,
        r"DATA 'binary_lz4'; expected one of ascii, binary, binary_compressed",
    ),
    "non-integer WIDTH": (
        xyz_header(width="2.5", points=2).encode(),
        r"WIDTH '2.5' is not a whole number",
    ),
    "bad VIEWPOINT": (
        xyz_header(fields=XYZ + "VIEWPOINT 0 0 0 1\n").encode() + TWO_POINTS,
        r"VIEWPOINT 0 0 0 1; expected 7 numbers",
    ),
    "duplicate field": (
        xyz_header(fields=XYZ.replace("x y z", "x y x")).encode() + TWO_POINTS,
        r"FIELDS names x more than once",
    ),
    "two WIDTH lines": (
        ("WIDTH 2\n" + xyz_header()).encode() + TWO_POINTS,
        r"a second WIDTH line; expected one",
    ),
    "compressed: wrong uncompressed size": (
        xyz_header("binary_compressed").encode()
        + struct.pack("<II", len(lzf_literal(TWO_POINTS)), 20)
        + lzf_literal(TWO_POINTS),
        r"says 20 bytes uncompressed, but 2 points of .* hold 24: the sizes disagree",
    ),
    "compressed: size past the end": (
        xyz_header("binary_compressed").encode()
        + struct.pack("<II", 100, 24)
        + lzf_literal(TWO_POINTS),
        r"says 100 compressed bytes follow its sizes, found 25: the file is truncated",
    ),
    "compressed: decodes short": (
        xyz_header("binary_compressed").encode()
        + struct.pack("<II", len(lzf_literal(TWO_POINTS[:16])), 24)
        + lzf_literal(TWO_POINTS[:16]),
        r"decodes to 16 bytes, but says 24",
    ),
    "compressed: no sizes": (
        xyz_header("binary_compressed").encode() + b"\x01\x02",
        r"starts with two uint32 sizes \(8 bytes\), found 2 bytes",
    ),
    "ascii: wrong number of values": (
        (xyz_header("ascii") + "1 2 3\n4 5\n").encode(),
        r"ascii data line 2 has 2 values, expected 3 \(one per field element: x y z\)",
    ),
    "ascii: too few lines": (
        (xyz_header("ascii") + "1 2 3\n").encode(),
        r"has 1 lines of values, but the header says POINTS 2",
    ),
    "ascii: not a number": (
        (xyz_header("ascii") + "1 2 3\n4 five 6\n").encode(),
        r"not 2 lines of x y z: could not convert string 'five'",
    ),
}


@pytest.mark.parametrize("case", sorted(BAD_FILES))
def test_bad_file_is_refused(tmp_path, case):
    """Each refused with a CloudError naming the file, what was expected and what was found."""
    content, message = BAD_FILES[case]
    path = write(tmp_path, "bad.pcd", content)
    with pytest.raises(CloudError, match=message) as err:
        read_pcd(path)
    assert str(err.value).startswith("bad.pcd"), str(err.value)


def test_missing_file_and_folder(tmp_path):
    with pytest.raises(FileNotFoundError, match="no PCD file at"):
        pcd_records(tmp_path / "absent.pcd")
    with pytest.raises(CloudError, match="is a directory"):
        pcd_records(tmp_path)


# ---- LZF -----------------------------------------------------------------------------------


def lzf_samples() -> dict:
    rng = np.random.default_rng(11)
    cloud = (rng.integers(-500, 500, 30_000) / 64).astype(np.float32).tobytes()
    return {
        "random": os.urandom(5_000),
        "repetitive": b"abc" * 2_000 + b"\x00" * 3_000 + b"abcd" * 700,
        "long runs": b"\x07" * 100_000,
        "float cloud": cloud,
        "one byte": b"z",
    }


@pytest.mark.parametrize("sample", sorted(lzf_samples()))
def test_python_lzf_equals_the_lzf_module(sample):
    """liblzf's compressor output decodes to the input, as the C decoder decodes it."""
    lzf = pytest.importorskip("lzf")
    data = lzf_samples()[sample]
    packed = lzf.compress(data, len(data) + len(data) // 16 + 64)
    assert lzf_decompress_python(packed, len(data)) == data == lzf.decompress(packed, len(data))
    assert lzf_decompress(packed, len(data)) == data


def test_python_lzf_literal_runs():
    """Without the lzf module: a literal-only stream decodes to its bytes."""
    data = bytes(range(256)) * 3
    assert lzf_decompress_python(lzf_literal(data), len(data)) == data


def test_python_lzf_overlapping_reference():
    """'ab' then a 6-byte reference 2 bytes back: the pair repeats (abababab)."""
    packed = bytes([1]) + b"ab" + bytes([(4 << 5) | 0, 1])
    assert lzf_decompress_python(packed, 8) == b"abababab"


@pytest.mark.parametrize(
    "packed, size, message",
    [
        (bytes([0x20, 0x05]), 10, r"back-reference 6 bytes back at output byte 0 points before"),
        (bytes([2]) + b"abc" + bytes([0x20, 9]), 6, r"10 bytes back at output byte 3 points "),
        (bytes([3]) + b"abcd" + bytes([0x40, 3]), 5, r"decodes to more than the 5 bytes it says"),
        (bytes([9]) + b"abc", 10, r"literal run of 10 bytes at byte 0 passes the data's end"),
        (bytes([1]) + b"ab" + bytes([0x20]), 5, r"back-reference at byte 3 is cut off"),
        (bytes([1]) + b"ab", 5, r"decodes to 2 bytes, but says 5"),
    ],
)
def test_python_lzf_refuses_corrupt_data(packed, size, message):
    with pytest.raises(CloudError, match=message):
        lzf_decompress_python(packed, size)


def test_lzf_module_errors_become_cloud_errors(monkeypatch):
    """The C decoder's failures (too long, undecodable, too short) are CloudErrors too."""
    monkeypatch.setattr(pcd_lzf, "_lzf", pytest.importorskip("lzf"))
    with pytest.raises(CloudError, match="more than the 5 bytes"):
        lzf_decompress(bytes([3]) + b"abcd" + bytes([0x40, 3]), 5)
    with pytest.raises(CloudError, match="does not decode"):
        lzf_decompress(bytes([0x20, 0x05]), 10)
    with pytest.raises(CloudError, match="decodes to 2 bytes, but says 5"):
        lzf_decompress(bytes([1]) + b"ab", 5)
