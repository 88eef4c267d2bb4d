"""Recordings for the tests and the benchmark, written by `rosbags`' own writers: the point
layouts of four LiDAR drivers as PointCloud2 messages, with poses on /tf and /tf_static, in the
four containers (ROS 1 bag, ROS 2 sqlite3 bag, ROS 2 MCAP bag, plain MCAP file).

    frames = [Frame(points [N, 5], stamp_ns, ego_pose, calib), ...]
    write_recording(path, frames, "velodyne", storage="ros2-mcap", nan_rows=3, height=4)
"""

from __future__ import annotations

import shutil
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

#: Each driver's record (numpy offsets; names as the driver writes them) and which field holds
#: the ring. The intensity column is float32 except Hesai's (uint8).
DRIVERS = {
    "velodyne": (
        np.dtype({"names": ["x", "y", "z", "intensity", "ring", "time"],
                  "formats": ["f4", "f4", "f4", "f4", "u2", "f4"],
                  "offsets": [0, 4, 8, 12, 16, 18], "itemsize": 22}),
        "ring",
    ),
    "ouster": (
        np.dtype({"names": ["x", "y", "z", "intensity", "t", "reflectivity", "ring", "ambient",
                            "range"],
                  "formats": ["f4", "f4", "f4", "f4", "u4", "u2", "u2", "u2", "u4"],
                  "offsets": [0, 4, 8, 16, 20, 24, 26, 28, 32], "itemsize": 48}),
        "ring",
    ),
    "hesai": (
        np.dtype({"names": ["x", "y", "z", "intensity", "return_type", "channel", "azimuth",
                            "elevation", "distance", "time_stamp"],
                  "formats": ["f4", "f4", "f4", "u1", "u1", "u2", "f4", "f4", "f4", "u4"],
                  "offsets": [0, 4, 8, 12, 13, 14, 16, 20, 24, 28], "itemsize": 32}),
        "channel",
    ),
    "livox": (
        np.dtype({"names": ["x", "y", "z", "intensity", "tag", "line"],
                  "formats": ["f4", "f4", "f4", "f4", "u1", "u1"],
                  "offsets": [0, 4, 8, 12, 16, 17], "itemsize": 18}),
        "line",
    ),
}  # fmt: skip

#: numpy kind + size -> sensor_msgs/PointField datatype.
DATATYPES = {"i1": 1, "u1": 2, "i2": 3, "u2": 4, "i4": 5, "u4": 6, "f4": 7, "f8": 8}

STORAGES = ("ros1", "ros2-sqlite3", "ros2-mcap", "mcap")


@dataclass(frozen=True)
class Frame:
    """One cloud to record: points float32 [N, 5] (x, y, z, intensity 0..255 integers, ring),
    its stamp, and its poses as records (base_link -> world, lidar -> base_link)."""

    points: np.ndarray
    stamp_ns: int
    ego_pose: dict
    calib: dict


def cloud_bytes(
    points: np.ndarray,
    driver: str,
    *,
    nan_rows: int = 0,
    height: int = 1,
    row_padding: int = 0,
    bigendian: bool = False,
) -> dict:
    """A PointCloud2's layout fields and bytes for `points` in a driver's layout.

    nan_rows rows of NaN x, y, z (missing returns) are spread through the cloud; with height > 1
    the cloud is organised (the last row filled with NaN rows as needed) and each row padded by
    row_padding bytes. Returns the message fields (fields, point_step, width, height, row_step,
    is_bigendian, is_dense, data uint8).
    """
    dtype, ring = DRIVERS[driver]
    order = ">" if bigendian else "<"
    dtype = dtype.newbyteorder(order)
    n = len(points) + nan_rows
    width = -(-n // height)
    total = width * height
    records = np.zeros(total, dtype)
    where = np.ones(total, bool)
    if total > len(points):
        missing = np.linspace(0, total - 1, total - len(points)).round().astype(int)
        where[missing] = False
    real = records[where]
    real["x"], real["y"], real["z"] = points[:, 0], points[:, 1], points[:, 2]
    real["intensity"] = points[:, 3]
    real[ring] = points[:, 4]
    records[where] = real
    for axis in "xyz":
        records[axis][~where] = np.nan
    step = dtype.itemsize
    rows = records.view(np.uint8).reshape(height, width * step)
    data = np.zeros((height, width * step + row_padding), np.uint8)
    data[:, : width * step] = rows
    fields = [
        (name, dtype.fields[name][1], DATATYPES[dtype.fields[name][0].str[1:]])
        for name in dtype.names
    ]
    return {
        "fields": fields,
        "point_step": step,
        "width": width,
        "height": height,
        "row_step": width * step + row_padding,
        "is_bigendian": bigendian,
        "is_dense": total == len(points),
        "data": data.reshape(-1),
    }


def _typestore(ros1: bool):
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    if not ros1:
        return get_typestore(Stores.ROS2_HUMBLE)
    store = get_typestore(Stores.ROS1_NOETIC)  # which lacks tf2_msgs: its one-line definition
    store.register(
        get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage")
    )
    return store


def _header(types, stamp_ns: int, frame: str, ros1: bool):
    sec, nanosec = divmod(stamp_ns, 1_000_000_000)
    stamp = types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec)
    if ros1:
        return types["std_msgs/msg/Header"](seq=0, stamp=stamp, frame_id=frame)
    return types["std_msgs/msg/Header"](stamp=stamp, frame_id=frame)


def _tf_message(types, edges: Iterable[tuple[str, str, int, dict]], ros1: bool):
    stamped = []
    for parent, child, stamp, pose in edges:
        (tx, ty, tz), (w, x, y, z) = pose["translation"], pose["rotation"]
        stamped.append(
            types["geometry_msgs/msg/TransformStamped"](
                header=_header(types, stamp, parent, ros1),
                child_frame_id=child,
                transform=types["geometry_msgs/msg/Transform"](
                    translation=types["geometry_msgs/msg/Vector3"](tx, ty, tz),
                    rotation=types["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w),
                ),
            )
        )
    return types["tf2_msgs/msg/TFMessage"](transforms=stamped)


def cloud_message(types, layout: dict, stamp_ns: int, frame: str, ros1: bool):
    field = types["sensor_msgs/msg/PointField"]
    return types["sensor_msgs/msg/PointCloud2"](
        header=_header(types, stamp_ns, frame, ros1),
        height=layout["height"],
        width=layout["width"],
        fields=[  # (name, offset, datatype[, count])
            field(name=f[0], offset=f[1], datatype=f[2], count=f[3] if len(f) > 3 else 1)
            for f in layout["fields"]
        ],
        is_bigendian=layout["is_bigendian"],
        point_step=layout["point_step"],
        row_step=layout["row_step"],
        data=layout["data"],
        is_dense=layout["is_dense"],
    )


class _Writer:
    """rosbags' ROS 1 or ROS 2 writer behind one add/write interface."""

    def __init__(self, path: Path, storage: str, compression: str | None = None):
        from rosbags.rosbag1 import Writer as Writer1
        from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin
        from rosbags.rosbag2 import Writer as Writer2

        self.ros1 = storage == "ros1"
        self.types = _typestore(self.ros1)
        if self.ros1:
            self.writer = Writer1(path)
            if compression:  # "bz2" or "lz4" chunks
                self.writer.set_compression(Writer1.CompressionFormat[compression.upper()])
        else:
            plugin = StoragePlugin.SQLITE3 if storage == "ros2-sqlite3" else StoragePlugin.MCAP
            self.writer = Writer2(path, version=9, storage_plugin=plugin)
            if compression:  # zstd per "file", per "message", or MCAP's chunks ("storage")
                mode = CompressionMode[compression.upper()]
                self.writer.set_compression(mode, CompressionFormat.ZSTD)
        self.connections: dict[str, object] = {}

    def __enter__(self):
        self.writer.open()
        return self

    def __exit__(self, *exc):
        self.writer.close()

    def write(self, topic: str, msgtype: str, stamp_ns: int, message) -> None:
        if topic not in self.connections:
            self.connections[topic] = self.writer.add_connection(
                topic, msgtype, typestore=self.types
            )
        ts = self.types
        data = (
            ts.serialize_ros1(message, msgtype) if self.ros1 else ts.serialize_cdr(message, msgtype)
        )
        self.writer.write(self.connections[topic], stamp_ns, data)


def write_recording(
    path: str | Path,
    frames: Sequence[Frame] | Iterable[Frame],
    driver: str,
    *,
    storage: str = "ros2-mcap",
    topic: str | Sequence[str] = "/lidar/points",
    cloud_frame: str = "lidar_top",
    fixed_frame: str = "world",
    base_frame: str = "base_link",
    tf: bool = True,
    tf_child: str | None = None,
    tf_frames: int | None = None,
    midpoints: bool = True,
    extra_topics: bool = True,
    mutate: Callable[[dict], dict] | None = None,
    compression: str | None = None,
    **layout,
) -> Path:
    """Write the frames as a recording; returns the path to open (the bag file, the ROS 2 bag
    folder, or for storage "mcap" the single .mcap file).

    /tf_static holds base_link -> lidar (the first frame's calib); /tf one world -> base_link
    per frame at its stamp, and (midpoints) one more halfway to the next frame, interpolated
    so that every frame's own pose stays exact. extra_topics adds a std_msgs/String topic.
    `layout` goes to `cloud_bytes` (nan_rows, height, row_padding, bigendian).

    For broken recordings: several topics get every cloud; tf_child names the LiDAR frame in
    /tf_static (default cloud_frame); only the first tf_frames frames get a /tf pose; mutate
    edits each cloud's layout dict (fields, point_step, data, ...) before it is written.
    compression: ROS 1 "bz2" or "lz4" chunks; ROS 2 zstd per "file", "message" or (MCAP)
    "storage" chunks.
    """
    topics = [topic] if isinstance(topic, str) else list(topic)
    path = Path(path)
    if storage == "mcap" and path.suffix != ".mcap":
        path = path.with_name(path.name + ".mcap")
    bag = path.with_name(path.name + ".bag") if storage == "ros1" else path
    target = path.with_name(path.name + "-bag") if storage == "mcap" else bag
    frames = list(frames)
    with _Writer(target, storage, compression) as w:
        types, ros1 = w.types.types, w.ros1
        if tf and frames:
            child = tf_child or cloud_frame
            static = [(base_frame, child, frames[0].stamp_ns, frames[0].calib)]
            w.write("/tf_static", "tf2_msgs/msg/TFMessage", frames[0].stamp_ns,
                    _tf_message(types, static, ros1))  # fmt: skip
        for i, f in enumerate(frames):
            posed = tf and (tf_frames is None or i < tf_frames)
            if posed:
                edge = [(fixed_frame, base_frame, f.stamp_ns, f.ego_pose)]
                w.write("/tf", "tf2_msgs/msg/TFMessage", f.stamp_ns, _tf_message(types, edge, ros1))
            cloud = cloud_bytes(f.points, driver, **layout)
            message = cloud_message(
                types, mutate(cloud) if mutate else cloud, f.stamp_ns, cloud_frame, ros1
            )
            for name in topics:
                w.write(name, "sensor_msgs/msg/PointCloud2", f.stamp_ns, message)
            if extra_topics:
                w.write("/status", "std_msgs/msg/String", f.stamp_ns,
                        types["std_msgs/msg/String"](data=f"frame {i}"))  # fmt: skip
            if posed and midpoints and i + 1 < len(frames):
                nxt = frames[i + 1]
                mid = (f.stamp_ns + nxt.stamp_ns) // 2
                u = (mid - f.stamp_ns) / (nxt.stamp_ns - f.stamp_ns)
                pose = _between(f.ego_pose, nxt.ego_pose, u)
                edge = [(fixed_frame, base_frame, mid, pose)]
                w.write("/tf", "tf2_msgs/msg/TFMessage", mid, _tf_message(types, edge, ros1))
    if storage != "mcap":
        return target
    (single,) = target.glob("*.mcap")
    shutil.move(single, path)
    shutil.rmtree(target)
    return path


def _between(a: dict, b: dict, u: float) -> dict:
    from pointocc_runtime.recording.tf import slerp

    t = (1 - u) * np.asarray(a["translation"]) + u * np.asarray(b["translation"])
    q = slerp(np.asarray(a["rotation"]), np.asarray(b["rotation"]), u)
    return {"translation": t.tolist(), "rotation": q.tolist()}


def with_ring(points: np.ndarray, seed: int = 0) -> np.ndarray:
    """float32 [N, 5]: points' x, y, z, intensity and a ring index 0..31 per point."""
    rng = np.random.default_rng(seed)
    ring = rng.integers(0, 32, len(points)).astype(np.float32)
    return np.concatenate([points[:, :4].astype(np.float32), ring[:, None]], 1)


def generated_frames(count: int, num_points: int = 3000, hz: float = 10.0) -> list[Frame]:
    """count generated sweeps (x, y, z, intensity 0..255 whole numbers so that a uint8 field
    holds them exactly, ring) at hz, driving a circle: poses from the stream's generated
    sequence, stamps in nanoseconds."""
    from pointocc_runtime.stream import generated_sequence

    frames = []
    for i, s in enumerate(generated_sequence(count, num_points=num_points, hz=hz)):
        points = with_ring(s.points, i)
        points[:, 3] = np.round(points[:, 3])
        frames.append(Frame(points, s.timestamp * 1000, s.ego_pose, s.calib))
    return frames
