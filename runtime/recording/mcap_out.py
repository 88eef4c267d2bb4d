"""A model's results as one MCAP file that Foxglove Studio and RViz 2 (through `ros2 bag play`)
open as they are: the labelled cloud, the occupied voxels and the transform tree, as ROS 2
messages.

What is written (ROS 2 Humble definitions, CDR little-endian, one channel per topic):
    /tf, /tf_static  tf2_msgs/msg/TFMessage: one TransformStamped per `Transform`; /tf_static's
                     channel offers transient-local QoS, so `ros2 bag play` latches it
    points_topic     sensor_msgs/msg/PointCloud2, one row of N points, `CLOUD_FIELDS`:
                     x, y, z, intensity float32, rgb float32 holding the bits 0x00RRGGBB of the
                     point's class colour (how PCL and RViz's RGB8 transformer read it), label
                     uint8; 24 bytes a point (3 bytes padding), so every float is 4-aligned;
                     points with a fifth column (the ring) carry it as float32 `ring` after
                     rgb (`RING_CLOUD_FIELDS`, 28 bytes), so the file read again is the
                     model's same input
    voxels_topic     visualization_msgs/msg/MarkerArray: a DELETEALL marker (so the previous
                     frame's cubes disappear), then one CUBE_LIST marker of the M voxel centres
                     coloured by class (left out when M is 0: RViz flags an empty CUBE_LIST)
    metadata         an MCAP Metadata record "pointocc": the caller's strings plus
                     `class_names` and `class_colours` as JSON

Why it is built so: the messages are serialised by `rosbags`' typestore and framed by the
`mcap` library (both pure Python, the `ros` extra), so no ROS installation is needed; each
schema is the type's ros2msg text with its dependencies (`ros2msg_definition`), which is what
rosbag2 records and what Foxglove and `mcap_ros2` decode from. The file's profile is "ros2" and
every channel carries `offered_qos_profiles`, as the MCAP ros2 profile asks. Cloud bytes are
built as one numpy structured array, never point by point. As with `io.write_atomic`, the file
is written beside its target under a temporary name and renamed only when it is complete.
"""

from __future__ import annotations

import json
import math
import operator
import os
import tempfile
import weakref
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import IO, Any

import numpy as np

from .tf import Transform

_INSTALL = "pip install 'pointocc[ros]'"
try:
    from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer
    from rosbags.typesys import Stores, get_typestore
except ModuleNotFoundError as err:  # pragma: no cover - the extra is installed in the tests
    raise ModuleNotFoundError(
        f"writing results as MCAP needs the `mcap` and `rosbags` packages ({err.name} is "
        f"missing); {_INSTALL}",
        name=err.name,
    ) from err

#: Bytes of one point: x, y, z, intensity, rgb (float32 each), label (uint8), 3 bytes padding.
POINT_STEP = 24
#: PointCloud2 fields as (name, byte offset, sensor_msgs/PointField datatype); FLOAT32 = 7,
#: UINT8 = 2, count 1 each.
CLOUD_FIELDS = (
    ("x", 0, 7),
    ("y", 4, 7),
    ("z", 8, 7),
    ("intensity", 12, 7),
    ("rgb", 16, 7),
    ("label", 20, 2),
)
#: The fields of points with a fifth column (the ring the reader took, so that the file read
#: again gives the model the same input): ring FLOAT32 at 20, label at 24; 28 bytes a point.
RING_POINT_STEP = 28
RING_CLOUD_FIELDS = (*CLOUD_FIELDS[:5], ("ring", 20, 7), ("label", 24, 2))


def _record(fields: tuple, step: int) -> np.dtype:
    # rgb is declared FLOAT32 but filled as uint32 bits: the same 4 bytes, no float rounding.
    kinds = {"rgb": "<u4", "label": "u1"}
    return np.dtype(
        {
            "names": [name for name, _, _ in fields],
            "formats": [kinds.get(name, "<f4") for name, _, _ in fields],
            "offsets": [offset for _, offset, _ in fields],
            "itemsize": step,
        }
    )


_CLOUD_DTYPE = _record(CLOUD_FIELDS, POINT_STEP)
_RING_CLOUD_DTYPE = _record(RING_CLOUD_FIELDS, RING_POINT_STEP)

TF_TOPIC = "/tf"
TF_STATIC_TOPIC = "/tf_static"
METADATA_NAME = "pointocc"
MARKER_NS = "occupancy"
CUBE_LIST, ADD, DELETEALL = 6, 0, 3

_TFMESSAGE = "tf2_msgs/msg/TFMessage"
_CLOUD = "sensor_msgs/msg/PointCloud2"
_MARKERS = "visualization_msgs/msg/MarkerArray"

# rosbag2's offered_qos_profiles (Humble's YAML, enums as integers): reliable, keep last, and
# volatile for the data topics, transient local (latched) with depth 1 for /tf_static, as tf2's
# static broadcaster offers it. 9223372036 s 854775807 ns is rosbag2's "infinite" duration.
_INFINITE = "\n    sec: 9223372036\n    nsec: 854775807"
_QOS = (
    "- history: 1\n  depth: {depth}\n  reliability: 1\n  durability: {durability}\n"
    f"  deadline:{_INFINITE}\n  lifespan:{_INFINITE}\n  liveliness: 1\n"
    f"  liveliness_lease_duration:{_INFINITE}\n  avoid_ros_namespace_conventions: false"
)
QOS_VOLATILE = _QOS.format(depth=10, durability=2)
QOS_LATCHED = _QOS.format(depth=1, durability=1)

_TYPESTORE = get_typestore(Stores.ROS2_HUMBLE)
_MAX_SEC = 2**31 - 1  # builtin_interfaces/Time.sec is int32


def ros2msg_definition(typename: str) -> str:
    """The ros2msg schema text of a type (e.g. "sensor_msgs/msg/PointCloud2"): its .msg text,
    then for each type it uses a line of 80 '=', a line `MSG: pkg/Type` and that type's text --
    the format rosbag2 records and `mcap_ros2` decodes."""
    text, _md5 = _TYPESTORE.generate_msgdef(typename, ros_version=2)
    return text


def best_compression() -> CompressionType:
    """zstd chunks when `zstandard` is importable, else lz4 when `lz4` is, else none."""
    try:
        import zstandard  # noqa: F401

        return CompressionType.ZSTD
    except ImportError:
        pass
    try:
        import lz4.frame  # noqa: F401

        return CompressionType.LZ4
    except ImportError:
        return CompressionType.NONE


def _discard(stream: IO[bytes], tmp: str) -> None:
    """Close and remove an unfinished temporary file (also run when the writer is collected or
    the interpreter exits before close())."""
    try:
        stream.close()
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


class ResultsWriter:
    """Context manager. Writes to a temporary file in the target's folder and renames it to `path`
    only when the `with` block ends without an exception; on an exception (or if close() is never
    reached) the temporary file is removed and `path` is left untouched (absent if it was absent).

    Args:
        path: the `.mcap` file to write.
        class_names: [K] class names.
        class_colours: [K] RGB 0..255 per class (a config's class_colours).
        metadata: strings recorded in the "pointocc" metadata record (e.g. model, input).
        points_topic, voxels_topic: topics of the labelled cloud and of the occupied voxels.

    Raises:
        ValueError: not a .mcap name, classes and colours that do not pair up, a colour outside
            0..255, a reserved metadata key, or clashing topics.
        FileNotFoundError: the target's folder does not exist.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        class_names: Sequence[str],
        class_colours: Sequence[tuple[int, int, int]],
        metadata: Mapping[str, str] | None = None,
        points_topic: str = "/pointocc/points",
        voxels_topic: str = "/pointocc/occupancy",
    ) -> None:
        self.path = Path(path)
        if self.path.suffix.lower() != ".mcap":
            raise ValueError(f"cannot write {self.path.name} as MCAP: use a .mcap file name")
        if not self.path.parent.is_dir():
            raise FileNotFoundError(
                f"cannot write {self.path}: there is no folder {self.path.parent}"
            )
        names = [str(name) for name in class_names]
        palette = np.asarray(class_colours)
        if palette.ndim != 2 or palette.shape[1] != 3 or len(palette) == 0:
            raise ValueError(
                f"class_colours must be [K, 3] RGB rows, found shape {list(palette.shape)}"
            )
        if not np.issubdtype(palette.dtype, np.integer) or palette.min() < 0 or palette.max() > 255:
            raise ValueError(
                f"class_colours must be integers 0..255, found {palette.dtype} "
                f"{palette.min()}..{palette.max()}"
            )
        if len(names) != len(palette):
            raise ValueError(
                f"class_names and class_colours must pair up, found {len(names)} names and "
                f"{len(palette)} colours"
            )
        extra = {str(key): str(value) for key, value in (metadata or {}).items()}
        reserved = sorted({"class_names", "class_colours"} & set(extra))
        if reserved:
            raise ValueError(f"metadata keys {reserved} are reserved: the writer records them")
        topics = [points_topic, voxels_topic]
        for topic in topics:
            if not isinstance(topic, str) or not topic.startswith("/") or len(topic) < 2:
                raise ValueError(f"topics are absolute ROS names like '/a/b', found {topic!r}")
            if topic in (TF_TOPIC, TF_STATIC_TOPIC):
                raise ValueError(f"{topic} is the transform topic; name the results otherwise")
        if points_topic == voxels_topic:
            raise ValueError(f"points_topic and voxels_topic must differ, both are {points_topic}")

        self.class_names = tuple(names)
        self.class_colours = tuple(tuple(int(c) for c in row) for row in palette)
        self.points_topic, self.voxels_topic = points_topic, voxels_topic
        # 0x00RRGGBB per class, and the voxels' ColorRGBA per class (float32 fields, so 1/255
        # steps are kept to ~1e-8)
        rgb = palette.astype(np.uint32)
        self._packed = (rgb[:, 0] << 16) | (rgb[:, 1] << 8) | rgb[:, 2]
        colour_type = _TYPESTORE.types["std_msgs/msg/ColorRGBA"]
        self._colours = [colour_type(r / 255, g / 255, b / 255, 1.0) for r, g, b in rgb.tolist()]

        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._sequence: dict[int, int] = {}
        self._closed = False

        fd, self._tmp = tempfile.mkstemp(
            dir=self.path.parent, prefix=f".{self.path.name}.", suffix=".mcap"
        )
        self._stream = os.fdopen(fd, "wb")
        self._discard = weakref.finalize(self, _discard, self._stream, self._tmp)
        try:
            self._writer = Writer(self._stream, compression=best_compression())
            self._writer.start(profile="ros2", library=f"pointocc; {LIBRARY_IDENTIFIER}")
            record = dict(extra)
            record["class_names"] = json.dumps(list(self.class_names))
            record["class_colours"] = json.dumps([list(c) for c in self.class_colours])
            self._writer.add_metadata(METADATA_NAME, record)
        except BaseException:
            self._discard()
            raise

    def __enter__(self) -> ResultsWriter:
        return self

    def __exit__(self, *exc: Any) -> None:
        if exc[0] is None:
            self.close()
        else:
            self.abort()

    def close(self) -> None:
        """Finish the file (indexes, summary) and rename it to `path`."""
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.finish()
            self._stream.close()
            mask = os.umask(0)
            os.umask(mask)
            os.chmod(self._tmp, 0o666 & ~mask)  # mkstemp's 0600, as any file the user writes
            os.replace(self._tmp, self.path)
        except BaseException:
            self._discard()
            raise
        self._discard.detach()

    def abort(self) -> None:
        """Drop the unfinished file; `path` is left as it was."""
        self._closed = True
        self._discard()

    # -- records -----------------------------------------------------------------------------

    def transforms(
        self, log_time_ns: int, transforms: Sequence[Transform], *, static: bool
    ) -> None:
        """One tf2_msgs/msg/TFMessage on /tf (or /tf_static, static=True), one TransformStamped
        per record.

        Args:
            log_time_ns: the message's MCAP log and publish time (each record keeps its own
                stamp_ns in its header).
            transforms: the edges; rotation (w, x, y, z) is written in ROS order (x, y, z, w).
                A rotation whose squared norm is off 1 by more than 1e-9 is normalised (tf2
                drops quaternions off by 1e-5); one off by more than 1e-2 is refused.
        """
        log_time = _stamp(log_time_ns, "log_time_ns")
        records = list(transforms)
        if not records:
            return
        types = _TYPESTORE.types
        stamped = []
        for i, edge in enumerate(records):
            where = f"transforms[{i}]"
            parent = _frame(edge.parent, f"{where}.parent")
            child = _frame(edge.child, f"{where}.child")
            translation = _finite(edge.translation, 3, f"{where}.translation (x, y, z)")
            w, x, y, z = _rotation(edge.rotation, f"{where}.rotation (w, x, y, z)")
            stamped.append(
                types["geometry_msgs/msg/TransformStamped"](
                    header=_header(_stamp(edge.stamp_ns, f"{where}.stamp_ns"), parent),
                    child_frame_id=child,
                    transform=types["geometry_msgs/msg/Transform"](
                        translation=types["geometry_msgs/msg/Vector3"](*translation),
                        rotation=types["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w),
                    ),
                )
            )
        topic, qos = (TF_STATIC_TOPIC, QOS_LATCHED) if static else (TF_TOPIC, QOS_VOLATILE)
        self._write(topic, _TFMESSAGE, qos, log_time, types[_TFMESSAGE](transforms=stamped))

    def cloud(self, stamp_ns: int, frame_id: str, points: np.ndarray, labels: np.ndarray) -> None:
        """sensor_msgs/msg/PointCloud2 on points_topic: points float [N, >=3] (x, y, z, and a 4th
        column intensity, a 5th the ring, if present), labels uint8 [N]. Fields `CLOUD_FIELDS`:
        x y z intensity (FLOAT32, intensity 0 when the points have 3 columns), rgb (FLOAT32
        holding the bits 0x00RRGGBB of the point's class colour), label (UINT8); height 1, width
        N, is_dense True, little-endian, point_step 24, row_step 24 N. Points of 5 or more
        columns: `RING_CLOUD_FIELDS` (ring FLOAT32 too), point_step 28."""
        stamp = _stamp(stamp_ns, "stamp_ns")
        frame = _frame(frame_id, "frame_id")
        points = np.asarray(points)
        if points.ndim != 2 or points.shape[1] < 3 or not np.issubdtype(points.dtype, np.floating):
            raise ValueError(
                f"points must be a float array [N, >=3] (x, y, z[, intensity]), found "
                f"{points.dtype} {list(points.shape)}"
            )
        with np.errstate(over="ignore"):  # a float64 beyond float32's range: inf, refused below
            columns = points[:, :5].astype(np.float32, copy=False)
        bad = int((~np.isfinite(columns)).any(axis=1).sum())
        if bad:
            raise ValueError(
                f"points must be finite (the cloud is written is_dense), found {bad:,} of "
                f"{len(points):,} points with a NaN or infinite x, y, z, intensity or ring (as "
                "float32)"
            )
        labels = self._labels(labels, len(points), "point")

        ring = columns.shape[1] == 5
        layout, step = (RING_CLOUD_FIELDS, RING_POINT_STEP) if ring else (CLOUD_FIELDS, POINT_STEP)
        rows = np.zeros(len(points), _RING_CLOUD_DTYPE if ring else _CLOUD_DTYPE)  # and padding
        for axis, name in enumerate(("x", "y", "z", "intensity", "ring")[: columns.shape[1]]):
            rows[name] = columns[:, axis]
        rows["rgb"] = self._packed[labels]
        rows["label"] = labels

        types = _TYPESTORE.types
        field = types["sensor_msgs/msg/PointField"]
        message = types[_CLOUD](
            header=_header(stamp, frame),
            height=1,
            width=len(rows),
            fields=[field(name=n, offset=o, datatype=d, count=1) for n, o, d in layout],
            is_bigendian=False,
            point_step=step,
            row_step=step * len(rows),
            data=rows.view(np.uint8).reshape(-1),
            is_dense=True,
        )
        self._write(self.points_topic, _CLOUD, QOS_VOLATILE, stamp, message)

    def voxels(
        self,
        stamp_ns: int,
        frame_id: str,
        centres: np.ndarray,
        labels: np.ndarray,
        size: tuple[float, float, float],
    ) -> None:
        """visualization_msgs/msg/MarkerArray on voxels_topic: first a DELETEALL marker (action
        3) so the previous frame's cubes disappear in RViz, then one Marker (ns "occupancy", id
        0, type CUBE_LIST = 6, action ADD, pose identity, scale = size, points = centres, colors
        = each voxel's class colour with a = 1, frame_locked False, lifetime 0 = forever).

        centres float [M, 3] metres in frame_id, labels integer [M]; when M is 0 only the
        DELETEALL is sent. size (x, y, z) metres, > 0.
        """
        stamp = _stamp(stamp_ns, "stamp_ns")
        frame = _frame(frame_id, "frame_id")
        centres = np.asarray(centres)
        if (
            centres.ndim != 2
            or centres.shape[1] != 3
            or not np.issubdtype(centres.dtype, np.floating)
        ):
            raise ValueError(
                f"voxel centres must be a float array [M, 3], found {centres.dtype} "
                f"{list(centres.shape)}"
            )
        bad = int((~np.isfinite(centres)).any(axis=1).sum())
        if bad:
            raise ValueError(
                f"voxel centres must be finite, found {bad:,} of {len(centres):,} with a NaN or "
                "infinite coordinate"
            )
        labels = self._labels(labels, len(centres), "voxel")
        scale = _finite(size, 3, "size (x, y, z)")
        if min(scale) <= 0:
            raise ValueError(f"voxel size must be > 0 metres on each axis, found {scale}")

        types = _TYPESTORE.types
        point = types["geometry_msgs/msg/Point"]
        header = _header(stamp, frame)

        def marker(action: int, points: list, colours: list) -> Any:
            return types["visualization_msgs/msg/Marker"](
                header=header,
                ns=MARKER_NS,
                id=0,
                type=CUBE_LIST,
                action=action,
                pose=types["geometry_msgs/msg/Pose"](
                    position=point(0.0, 0.0, 0.0),
                    orientation=types["geometry_msgs/msg/Quaternion"](0.0, 0.0, 0.0, 1.0),
                ),
                scale=types["geometry_msgs/msg/Vector3"](*scale),
                color=types["std_msgs/msg/ColorRGBA"](1.0, 1.0, 1.0, 1.0),
                lifetime=types["builtin_interfaces/msg/Duration"](sec=0, nanosec=0),
                frame_locked=False,
                points=points,
                colors=colours,
                texture_resource="",
                texture=types["sensor_msgs/msg/CompressedImage"](
                    header=header, format="", data=np.zeros(0, np.uint8)
                ),
                uv_coordinates=[],
                text="",
                mesh_resource="",
                mesh_file=types["visualization_msgs/msg/MeshFile"](
                    filename="", data=np.zeros(0, np.uint8)
                ),
                mesh_use_embedded_materials=False,
            )

        markers = [marker(DELETEALL, [], [])]
        if len(centres):
            # one Point per voxel is what the message holds: rosbags serialises objects
            xyz = centres.astype(np.float64).tolist()
            markers.append(
                marker(
                    ADD,
                    [point(x, y, z) for x, y, z in xyz],
                    [self._colours[label] for label in labels.tolist()],
                )
            )
        message = types[_MARKERS](markers=markers)
        self._write(self.voxels_topic, _MARKERS, QOS_VOLATILE, stamp, message)

    # -- helpers -----------------------------------------------------------------------------

    def _labels(self, labels: np.ndarray, count: int, what: str) -> np.ndarray:
        """Class ids as int64 [count], each with a colour."""
        labels = np.asarray(labels)
        if labels.shape != (count,) or not np.issubdtype(labels.dtype, np.integer):
            raise ValueError(
                f"labels must be integer [{count}] (one per {what}), found {labels.dtype} "
                f"{list(labels.shape)}"
            )
        if count and (labels.min() < 0 or labels.max() >= len(self.class_colours)):
            raise ValueError(
                f"labels must be 0..{len(self.class_colours) - 1} (one colour each in "
                f"class_colours), found {int(labels.min())}..{int(labels.max())}"
            )
        return labels.astype(np.int64)

    def _write(self, topic: str, typename: str, qos: str, log_time: int, message: Any) -> None:
        if self._closed:
            raise ValueError(f"the MCAP writer for {self.path.name} is closed")
        channel = self._channels.get(topic)
        if channel is None:
            schema = self._schemas.get(typename)
            if schema is None:
                schema = self._writer.register_schema(
                    name=typename,
                    encoding="ros2msg",
                    data=ros2msg_definition(typename).encode(),
                )
                self._schemas[typename] = schema
            channel = self._writer.register_channel(
                topic=topic,
                message_encoding="cdr",
                schema_id=schema,
                metadata={"offered_qos_profiles": qos},
            )
            self._channels[topic] = channel
        sequence = self._sequence.get(channel, 0)
        self._sequence[channel] = sequence + 1
        self._writer.add_message(
            channel_id=channel,
            log_time=log_time,
            data=_TYPESTORE.serialize_cdr(message, typename, little_endian=True),
            publish_time=log_time,
            sequence=sequence,
        )


def _stamp(value: Any, name: str) -> int:
    """Integer nanoseconds >= 0 whose seconds fit builtin_interfaces/Time (int32)."""
    try:
        stamp = operator.index(value)
    except TypeError:
        raise ValueError(
            f"{name} must be integer nanoseconds, found {type(value).__name__} {value!r}"
        ) from None
    if stamp < 0:
        raise ValueError(f"{name} must be nanoseconds >= 0, found {stamp}")
    if stamp // 1_000_000_000 > _MAX_SEC:
        raise ValueError(f"{name} must be below 2**31 s (ROS time is int32 seconds), found {stamp}")
    return stamp


def _header(stamp_ns: int, frame_id: str) -> Any:
    types = _TYPESTORE.types
    sec, nanosec = divmod(stamp_ns, 1_000_000_000)
    return types["std_msgs/msg/Header"](
        stamp=types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec), frame_id=frame_id
    )


def _frame(frame_id: Any, name: str) -> str:
    if not isinstance(frame_id, str) or not frame_id.strip():
        raise ValueError(f"{name} must name a frame (e.g. 'lidar_top'), found {frame_id!r}")
    if frame_id.startswith("/"):
        raise ValueError(f"{name} must not start with '/' (tf2 refuses it), found {frame_id!r}")
    return frame_id


def _finite(values: Any, count: int, name: str) -> tuple[float, ...]:
    array = np.asarray(values, dtype=np.float64)
    if array.shape != (count,) or not np.isfinite(array).all():
        raise ValueError(f"{name} must be {count} finite numbers, found {values!r}")
    return tuple(float(v) for v in array)


def _rotation(values: Any, name: str) -> tuple[float, float, float, float]:
    w, x, y, z = _finite(values, 4, name)
    norm2 = w * w + x * x + y * y + z * z
    if abs(norm2 - 1.0) > 1e-2:
        raise ValueError(f"{name} must be a unit quaternion, found norm {math.sqrt(norm2):.6g}")
    if abs(norm2 - 1.0) > 1e-9:
        n = math.sqrt(norm2)
        w, x, y, z = w / n, x / n, y / n, z / n
    return w, x, y, z
