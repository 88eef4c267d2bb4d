"""Recordings through `rosbags` (the `ros` extra; no ROS installation): ROS 1 `.bag` files, ROS 2
bag folders (sqlite3 or MCAP storage) and single `.mcap` files.

    recording = open_recording("drive.bag")            # the only PointCloud2 topic
    for sweep in recording: ...                         # RecordedSweep, one message at a time
    pipeline.stream(recording, on_frame=...)

What a recording gives:
    clouds   the `sensor_msgs/PointCloud2` messages of one topic, decoded by `fields` (a numpy
             view of the message's bytes) into float32 [N, 4 | 5] columns in the cloud's frame;
             rows with a NaN dropped and counted (`RecordedSweep.dropped`)
    stamps   each cloud's header stamp (its log time when the header's is 0), nanoseconds;
             the sweep's `timestamp` is that in integer microseconds
    poses    /tf and /tf_static (any topic of type tf2_msgs/TFMessage or tf/tfMessage; a name
             ending in "tf_static" is static), and optionally a nav_msgs/Odometry topic, read in a
             first pass into a `TransformTree`; each cloud's (ego pose, calibration) is the chain
             fixed frame <- base frame <- cloud frame at the cloud's stamp (`TransformTree.lookup`)

A recording without any transform gives identity poses and `has_poses` False: fine for one
sweep per frame (segmentation), refused by the stream when earlier sweeps are to be merged. A
cloud whose pose cannot be found (a frame the transforms do not know, a stamp outside them, a gap
longer than `max_pose_gap_s`) stops the iteration with PoseError, or with on_missing_pose="skip"
is left out and counted (`skipped`): never given an invented pose.

Clouds are read one message at a time (the reader's iterator), so memory does not grow with the
recording's length; the transforms (small messages) are held whole.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..sweeps import StampedSweep
from .fields import (
    DEFAULT_COLUMNS,
    POINTFIELD_TYPES,
    CloudError,
    ColumnMap,
    Field,
    cloud_columns,
    cloud_records,
    field_list,
)
from .tf import DEFAULT_MAX_POSE_GAP_S, IDENTITY, PoseError, Transform, TransformTree

INSTALL = "pip install 'pointocc[ros]'"

CLOUD_TYPE = "sensor_msgs/msg/PointCloud2"
TF_TYPES = ("tf2_msgs/msg/TFMessage", "tf/msg/tfMessage")
ODOMETRY_TYPE = "nav_msgs/msg/Odometry"
ON_MISSING_POSE = ("error", "skip")


class RecordingError(ValueError):
    """A recording that cannot be read as asked: what was expected, what was found."""


@dataclass(frozen=True)
class TopicInfo:
    """One topic of a recording: its name, message type and message count."""

    name: str
    msgtype: str
    count: int


@dataclass(frozen=True)
class RecordedSweep(StampedSweep):
    """A StampedSweep with where it came from.

    Attributes (beyond StampedSweep's):
        stamp_ns: the cloud's stamp in nanoseconds (`timestamp` is stamp_ns // 1000).
        frame_id: the cloud's frame (no leading '/').
        dropped: rows of the message left out for a non-finite column.
        index: the message's position on its topic, from 0.
    """

    stamp_ns: int = 0
    frame_id: str = ""
    dropped: int = 0
    index: int = 0


def _rosbags():
    """rosbags' AnyReader and its error types, or ModuleNotFoundError saying what to install."""
    try:
        from rosbags.highlevel import AnyReader, AnyReaderError
    except ModuleNotFoundError as err:
        raise ModuleNotFoundError(
            f"reading recordings needs the `rosbags` package ({err.name} is missing); {INSTALL}",
            name=err.name,
        ) from err
    return AnyReader, AnyReaderError


def _frame(name: str) -> str:
    return name[1:] if name.startswith("/") else name


def _stamp_ns(stamp: Any) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _edge(header: Any, child: str, t: Any, q: Any) -> Transform:
    """header.frame_id <- child at header.stamp; ROS quaternions (x, y, z, w) to w, x, y, z."""
    return Transform(
        _frame(header.frame_id),
        _frame(child),
        _stamp_ns(header.stamp),
        (float(t.x), float(t.y), float(t.z)),
        (float(q.w), float(q.x), float(q.y), float(q.z)),
    )


def _transform(stamped: Any) -> Transform:
    """A geometry_msgs/TransformStamped as a Transform."""
    transform = stamped.transform
    return _edge(stamped.header, stamped.child_frame_id, transform.translation, transform.rotation)


def _odometry(message: Any) -> Transform:
    """A nav_msgs/Odometry's pose as the edge child_frame_id -> header.frame_id."""
    pose = message.pose.pose
    return _edge(message.header, message.child_frame_id, pose.position, pose.orientation)


def cloud_fields(message: Any, what: str) -> list[Field]:
    """The `Field`s of a PointCloud2 message (CloudError for an unknown datatype)."""
    fields = []
    for f in message.fields:
        dtype = POINTFIELD_TYPES.get(int(f.datatype))
        if dtype is None:
            raise CloudError(
                f"{what}: field {f.name!r} has datatype {f.datatype}, not one of "
                f"sensor_msgs/PointField's 1..8 (INT8 .. FLOAT64)"
            )
        fields.append(Field(f.name, int(f.offset), dtype, int(f.count)))
    return fields


def decode_cloud(message: Any, columns: ColumnMap = DEFAULT_COLUMNS, what: str = "the cloud"):
    """A PointCloud2 message -> `CloudPoints` (a view of its bytes, then the model's columns)."""
    fields = cloud_fields(message, what)
    try:
        records = cloud_records(
            message.data, fields, point_step=int(message.point_step), width=int(message.width),
            height=int(message.height), row_step=int(message.row_step),
            bigendian=bool(message.is_bigendian),
        )  # fmt: skip
    except CloudError as err:
        raise CloudError(f"{what}: {err}") from None
    return cloud_columns(records, columns, what=what)


@dataclass
class Recording:
    """One recording opened for its clouds on one topic. Iterate it for `RecordedSweep`s.

    Attributes:
        path: the `.bag` file, ROS 2 bag folder or `.mcap` file.
        topic: the PointCloud2 topic read.
        topics: every topic of the recording.
        tree: the transforms (empty when the recording has none).
        tf_messages: (log time ns, transforms, static) of every transform message, in order, so
            a results file can carry them.
        skipped: clouds left out for a missing pose (on_missing_pose="skip"), during the last
            iteration.
    """

    path: Path
    topic: str
    topics: list[TopicInfo]
    tree: TransformTree
    tf_messages: list[tuple[int, list[Transform], bool]]
    columns: ColumnMap = DEFAULT_COLUMNS
    fixed_frame: str | None = None
    base_frame: str | None = None
    odometry: str | None = None
    on_missing_pose: str = "error"
    skipped: int = 0
    _count: int = field(default=0, repr=False)

    @property
    def has_poses(self) -> bool:
        """Whether the recording holds transforms (else every pose is the identity)."""
        return len(self.tree) > 0

    def __len__(self) -> int:
        """Messages on the cloud topic (clouds skipped for a pose are counted here)."""
        return self._count

    def describe(self) -> dict[str, Any]:
        """The recording and the choices made reading it, for a report or a file's metadata."""
        return {
            "path": str(self.path),
            "topic": self.topic,
            "clouds": self._count,
            "poses": "tf" if self.has_poses else "none (identity)",
            "frames": self.tree.frames,
            "fixed_frame": self.fixed_frame,
            "base_frame": self.base_frame,
            "odometry": self.odometry,
            "on_missing_pose": self.on_missing_pose,
            **self.columns.describe(),
        }

    def _messages(self) -> Iterator[tuple[int, int, Any]]:
        """(index, log time ns, message) of each cloud, deserialised one at a time."""
        reader, AnyReaderError = _open(self.path)
        try:
            connections = [c for c in reader.connections if c.topic == self.topic]
            if not connections:  # (an empty filter would read every topic)
                return
            messages = reader.messages(connections=connections)
            index = 0
            while True:
                try:
                    item = next(messages, None)
                    if item is None:
                        return
                    connection, log_time, raw = item
                    message = reader.deserialize(raw, connection.msgtype)
                except (AnyReaderError, AssertionError, KeyError, ValueError, EOFError) as err:
                    raise RecordingError(
                        f"{self.path}: message {index} on {self.topic} cannot be read "
                        f"(truncated or corrupt recording?): {err}"
                    ) from None
                yield index, log_time, message
                index += 1
        finally:
            reader.close()

    def sweep(self, index: int, log_time: int, message: Any) -> RecordedSweep:
        """One cloud message as a RecordedSweep (PoseError when its pose cannot be found)."""
        stamp = _stamp_ns(message.header.stamp) or int(log_time)
        frame = _frame(message.header.frame_id)
        what = f"cloud {index} on {self.topic} ({stamp} ns)"
        cloud = decode_cloud(message, self.columns, what)
        if self.has_poses:
            try:
                ego, calib = self.tree.lookup(self.fixed_frame, frame, stamp, self.base_frame)
            except PoseError as err:
                raise PoseError(f"{what}: {err}") from None
        else:
            ego, calib = dict(IDENTITY), dict(IDENTITY)
        return RecordedSweep(
            cloud.points, stamp // 1000, ego, calib, True, str(stamp),
            stamp_ns=stamp, frame_id=frame, dropped=cloud.dropped, index=index,
        )  # fmt: skip

    def __iter__(self) -> Iterator[RecordedSweep]:
        self.skipped = 0
        for index, log_time, message in self._messages():
            try:
                yield self.sweep(index, log_time, message)
            except PoseError:
                if self.on_missing_pose != "skip":
                    raise
                self.skipped += 1

    def cloud(self, index: int) -> RecordedSweep:
        """The index-th cloud of the topic (from 0; negative counts from the end)."""
        count = self._count
        if not -count <= index < count:
            raise RecordingError(
                f"{self.path}: no cloud {index} on {self.topic}, which holds {count} "
                f"(indexes 0..{count - 1})"
            )
        index %= count
        for i, log_time, message in self._messages():
            if i == index:
                return self.sweep(i, log_time, message)
        raise RecordingError(f"{self.path}: the recording ended before cloud {index}")


def _open(path: Path):
    """rosbags' AnyReader opened on the recording, and its error type; RecordingError for a file
    that is not one (with a hint for an MCAP cut short)."""
    AnyReader, AnyReaderError = _rosbags()
    _check_container(path)
    try:
        reader = AnyReader([path])
        reader.open()
    except (AnyReaderError, OSError, KeyError, ValueError) as err:
        hint = ""
        if "end magic" in str(err):
            hint = (
                " (an MCAP cut short, e.g. by a recorder that crashed, can be mended with "
                "the mcap command line: mcap recover IN -o OUT)"
            )
        raise RecordingError(f"cannot read the recording {path}: {err}{hint}") from None
    return reader, AnyReaderError


def _check_container(path: Path) -> None:
    """A .bag file, a .mcap file or a ROS 2 bag folder, else RecordingError saying which."""
    if path.is_dir():
        if not (path / "metadata.yaml").is_file():
            raise RecordingError(
                f"{path} is a folder without metadata.yaml, so not a ROS 2 bag; a recording is "
                "a ROS 1 .bag file, a ROS 2 bag folder or a .mcap file"
            )
    elif path.suffix.lower() not in (".bag", ".mcap"):
        raise RecordingError(
            f"cannot tell what recording {path.name} is: expected a ROS 1 .bag file, a ROS 2 bag "
            "folder (metadata.yaml + .db3 or .mcap files) or a .mcap file"
        )


def recording_topics(path: str | Path) -> tuple[list[TopicInfo], dict[str, Any]]:
    """The topics of a recording and a summary (start, end, duration, message count)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no recording at {path}")
    reader, _ = _open(path)
    try:
        topics = _topics(reader)
        summary = {
            "path": str(path),
            "messages": int(reader.message_count),
            "start_ns": int(reader.start_time) if reader.message_count else None,
            "end_ns": int(reader.end_time) if reader.message_count else None,
        }
    finally:
        reader.close()
    return topics, summary


def _topics(reader) -> list[TopicInfo]:
    return [
        TopicInfo(name, info.msgtype or "(mixed types)", int(info.msgcount or 0))
        for name, info in sorted(reader.topics.items())
    ]


def _listing(topics: list[TopicInfo]) -> str:
    return ", ".join(f"{t.name} ({t.msgtype}, {t.count})" for t in topics) or "none"


def _pick_topic(path: Path, topics: list[TopicInfo], topic: str | None) -> TopicInfo:
    clouds = [t for t in topics if t.msgtype == CLOUD_TYPE]
    if topic is not None:
        match = [t for t in topics if t.name == topic]
        if not match:
            raise RecordingError(f"{path} has no topic {topic}; its topics are {_listing(topics)}")
        if match[0].msgtype != CLOUD_TYPE:
            raise RecordingError(
                f"{topic} in {path} holds {match[0].msgtype}, not {CLOUD_TYPE}; its point cloud "
                f"topics are {', '.join(t.name for t in clouds) or 'none'}"
            )
        return match[0]
    if not clouds:
        raise RecordingError(f"{path} has no {CLOUD_TYPE} topic; its topics are {_listing(topics)}")
    if len(clouds) > 1:
        raise RecordingError(
            f"{path} has {len(clouds)} point cloud topics ({', '.join(t.name for t in clouds)}); "
            "pick one with --topic (topic=...)"
        )
    return clouds[0]


def _read_transforms(reader, path: Path, odometry: str | None, tree: TransformTree):
    """Fill the tree from every transform (and odometry) message; return them in order."""
    conns = [c for c in reader.connections if c.msgtype in TF_TYPES]
    if odometry is not None:
        odom = [c for c in reader.connections if c.topic == odometry]
        if not odom or odom[0].msgtype != ODOMETRY_TYPE:
            found = odom[0].msgtype if odom else "no such topic"
            raise RecordingError(
                f"--odom {odometry}: expected a {ODOMETRY_TYPE} topic in {path}, found {found}"
            )
        conns += odom
    messages = []
    if not conns:
        return messages
    for connection, log_time, raw in reader.messages(connections=conns):
        message = reader.deserialize(raw, connection.msgtype)
        static = connection.topic.endswith("tf_static")
        if connection.msgtype == ODOMETRY_TYPE:
            edges = [_odometry(message)]
        else:
            edges = [_transform(t) for t in message.transforms]
        for edge in edges:
            tree.add(edge, static=static)
        messages.append((int(log_time), edges, static))
    return messages


def open_recording(
    path: str | Path,
    topic: str | None = None,
    *,
    columns: ColumnMap = DEFAULT_COLUMNS,
    fixed_frame: str | None = None,
    base_frame: str | None = None,
    odometry: str | None = None,
    max_pose_gap_s: float = DEFAULT_MAX_POSE_GAP_S,
    on_missing_pose: str = "error",
) -> Recording:
    """Open a recording for its point clouds (see the module docstring).

    Args:
        path: a ROS 1 `.bag` file, a ROS 2 bag folder (metadata.yaml + .db3 or .mcap), or a
            `.mcap` file.
        topic: the PointCloud2 topic (default: the only one; several -> RecordingError).
        columns: how fields become the model's columns (`ColumnMap`).
        fixed_frame: the frame sweeps are merged in (default: the root of the cloud's frame).
        base_frame: the vehicle frame splitting ego pose and calibration (default: the first
            of `tf.BASE_FRAMES` on the chain).
        odometry: a nav_msgs/Odometry topic whose poses join the transforms.
        max_pose_gap_s: the longest gap between two poses of an edge that is interpolated.
        on_missing_pose: "error" (stop) or "skip" (leave the cloud out, count it).

    Raises:
        FileNotFoundError: no such path.
        RecordingError: not a readable recording, no (or an unknown, or an ambiguous) topic.
        PoseError: transforms that contradict each other (a frame with two parents).
        ModuleNotFoundError: rosbags is not installed (the message says how to install it).
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no recording at {path}")
    if on_missing_pose not in ON_MISSING_POSE:
        raise RecordingError(
            f"on_missing_pose must be one of {ON_MISSING_POSE}, found {on_missing_pose!r}"
        )
    if not (max_pose_gap_s > 0 and np.isfinite(max_pose_gap_s)):
        raise RecordingError(f"max_pose_gap_s must be > 0 seconds, found {max_pose_gap_s!r}")
    tree = TransformTree(max_pose_gap_s)
    reader, AnyReaderError = _open(path)
    try:
        topics = _topics(reader)
        chosen = _pick_topic(path, topics, topic)
        try:
            tf_messages = _read_transforms(reader, path, odometry, tree)
        except (AnyReaderError, AssertionError, KeyError, EOFError) as err:
            raise RecordingError(
                f"the transforms of {path} cannot be read (truncated or corrupt recording?): {err}"
            ) from None
    finally:
        reader.close()
    if fixed_frame is not None:
        fixed_frame = _frame(fixed_frame)
    if (fixed_frame or base_frame) and not len(tree):
        raise RecordingError(
            f"{path} holds no transforms (/tf, /tf_static{', odometry' if odometry else ''}), so "
            "--fixed-frame / --base-frame cannot be used; name an odometry topic (--odom)"
        )
    return Recording(
        path, chosen.name, topics, tree, tf_messages, columns=columns, fixed_frame=fixed_frame,
        base_frame=_frame(base_frame) if base_frame else None, odometry=odometry,
        on_missing_pose=on_missing_pose, _count=chosen.count,
    )  # fmt: skip


def first_cloud_layout(path: str | Path, topic: str) -> dict[str, Any]:
    """The layout of a topic's first cloud: frame, width, height, point_step, fields (for
    `pointocc info --bag`)."""
    recording = Recording(Path(path), topic, [], TransformTree(), [])
    for _, _, message in recording._messages():
        return {
            "frame_id": _frame(message.header.frame_id),
            "width": int(message.width),
            "height": int(message.height),
            "point_step": int(message.point_step),
            "is_bigendian": bool(message.is_bigendian),
            "is_dense": bool(message.is_dense),
            "fields": field_list(cloud_fields(message, topic)),
        }
    return {}
