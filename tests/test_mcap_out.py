"""pointocc_runtime.recording.mcap_out: the MCAP results file read back with readers that share no
code with the writer -- `mcap` + `mcap_ros2` (what Foxglove's ROS 2 decoding follows) and
`rosbags`' rosbag2 reader (what `ros2 bag` tooling accepts) -- plus atomic writing, refusals and
chunk compression.

Integers, copied floats and bit patterns compare exactly; the only computed floats are the
voxels' ColorRGBA (c / 255 stored as float32) and a normalised quaternion, each with its
tolerance named where it is checked.
"""

from __future__ import annotations

import gc
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("mcap")
pytest.importorskip("mcap_ros2")
pytest.importorskip("rosbags")

from mcap.reader import make_reader  # noqa: E402
from mcap_ros2.decoder import DecoderFactory  # noqa: E402

from pointocc_runtime.recording import mcap_out  # noqa: E402
from pointocc_runtime.recording.mcap_out import ResultsWriter  # noqa: E402
from pointocc_runtime.recording.tf import Transform  # noqa: E402

NAMES = ["road", "car", "tree"]
COLOURS = [(255, 0, 128), (1, 2, 3), (0, 255, 7)]
META = {"model": "nano.onnx", "input": "scene-0001.mcap"}
POINTS_TOPIC, VOXELS_TOPIC = "/pointocc/points", "/pointocc/occupancy"

# independent of the writer: the layout PointCloud2 declares (x y z intensity rgb float32, label
# uint8, 24-byte step), used to rebuild the points from the decoded bytes
READ_DTYPE = np.dtype(
    {
        "names": ["x", "y", "z", "intensity", "rgb", "label"],
        "formats": ["<f4", "<f4", "<f4", "<f4", "<u4", "u1"],
        "offsets": [0, 4, 8, 12, 16, 20],
        "itemsize": 24,
    }
)
FLOAT32, UINT8 = 7, 2  # sensor_msgs/PointField datatypes
EXPECTED_FIELDS = [
    ("x", 0, FLOAT32, 1),
    ("y", 4, FLOAT32, 1),
    ("z", 8, FLOAT32, 1),
    ("intensity", 12, FLOAT32, 1),
    ("rgb", 16, FLOAT32, 1),
    ("label", 20, UINT8, 1),
]
STAMP = 1_700_000_000_123_456_789  # sec 1700000000, nanosec 123456789
TF_LOG = STAMP - 50_000_000


def packed(colour) -> int:
    r, g, b = colour
    return (r << 16) | (g << 8) | b


def writer(path, **kwargs) -> ResultsWriter:
    args = dict(class_names=NAMES, class_colours=COLOURS, metadata=META)
    args.update(kwargs)
    return ResultsWriter(path, **args)


def decoded(path: Path) -> list[tuple]:
    """(schema, channel, message, decoded) in file order, through mcap_ros2's decoder."""
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        return list(reader.iter_decoded_messages(log_time_order=False))


def summary(path: Path):
    with open(path, "rb") as f:
        return make_reader(f).get_summary()


def rebuild(cloud) -> np.ndarray:
    """A decoded PointCloud2's data as structured rows (width of them)."""
    data = bytes(cloud.data)
    assert len(data) == cloud.row_step * cloud.height
    return np.frombuffer(data, READ_DTYPE, count=cloud.width)


def qos(text: str) -> list[dict]:
    from ruamel.yaml import YAML

    return YAML(typ="safe", pure=True).load(text)


@pytest.fixture
def scene(tmp_path):
    """A file with one static and one dynamic TF message, a cloud and the voxels at STAMP."""
    rng = np.random.default_rng(0)
    n, m = 1000, 40
    points = rng.normal(0, 20, (n, 4)).astype(np.float32)
    labels = rng.integers(0, len(NAMES), n).astype(np.uint8)
    centres = rng.normal(0, 10, (m, 3)).astype(np.float32)
    voxel_labels = rng.integers(0, len(NAMES), m)
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)  # squared norm within ~1e-16 of 1: written as given
    static = Transform("base_link", "lidar_top", STAMP - 10**9, (0.5, -0.25, 1.75), (1, 0, 0, 0))
    moving = Transform("map", "base_link", STAMP, (100.5, -3.0, 0.125), tuple(q.tolist()))
    path = tmp_path / "run.mcap"
    with writer(path) as w:
        w.transforms(STAMP - 10**9, [static], static=True)
        w.transforms(TF_LOG, [moving], static=False)
        w.cloud(STAMP, "lidar_top", points, labels)
        w.voxels(STAMP, "lidar_top", centres, voxel_labels, (0.2, 0.4, 0.8))
    return dict(
        path=path,
        points=points,
        labels=labels,
        centres=centres,
        voxel_labels=voxel_labels,
        static=static,
        moving=moving,
    )


# -- 1. mcap + mcap_ros2 -----------------------------------------------------------------------


def test_header_channels_schemas_follow_the_ros2_profile(scene):
    """Profile "ros2", cdr channels with ros2msg schemas named by type, and every channel's
    offered_qos_profiles: transient local (durability 1, depth 1) on /tf_static, volatile (2)
    on the others."""
    with open(scene["path"], "rb") as f:
        reader = make_reader(f)
        assert reader.get_header().profile == "ros2"
        info = reader.get_summary()
    types = {
        "/tf_static": "tf2_msgs/msg/TFMessage",
        "/tf": "tf2_msgs/msg/TFMessage",
        POINTS_TOPIC: "sensor_msgs/msg/PointCloud2",
        VOXELS_TOPIC: "visualization_msgs/msg/MarkerArray",
    }
    channels = {c.topic: c for c in info.channels.values()}
    assert sorted(channels) == sorted(types)
    for topic, channel in channels.items():
        assert channel.message_encoding == "cdr"
        schema = info.schemas[channel.schema_id]
        assert schema.encoding == "ros2msg"
        assert schema.name == types[topic]
        assert schema.data  # the definition text mcap_ros2 decodes from
        profiles = qos(channel.metadata["offered_qos_profiles"])
        assert len(profiles) == 1
        if topic == "/tf_static":
            assert profiles[0]["durability"] == 1  # transient local: latched on replay
            assert profiles[0]["depth"] == 1
        else:
            assert profiles[0]["durability"] == 2  # volatile
        assert profiles[0]["reliability"] == 1  # reliable
        assert profiles[0]["history"] == 1  # keep last


def test_cloud_decodes_to_the_points_written(scene):
    """PointCloud2 fields/offsets/datatypes, 1 x N, point_step 24, little-endian, dense; the
    bytes rebuilt with numpy give x y z intensity exactly (float32 in, float32 out), the label,
    rgb bits = the class colour packed 0x00RRGGBB, and zero padding; header stamp, frame_id and
    log_time = stamp."""
    clouds = [d for _, c, _, d in decoded(scene["path"]) if c.topic == POINTS_TOPIC]
    messages = [m for _, c, m, _ in decoded(scene["path"]) if c.topic == POINTS_TOPIC]
    assert len(clouds) == 1
    cloud, message = clouds[0], messages[0]
    n = len(scene["points"])
    assert [(f.name, f.offset, f.datatype, f.count) for f in cloud.fields] == EXPECTED_FIELDS
    assert (cloud.height, cloud.width) == (1, n)
    assert cloud.point_step == 24 and cloud.row_step == 24 * n
    assert cloud.is_bigendian is False and cloud.is_dense is True
    assert cloud.header.frame_id == "lidar_top"
    assert (cloud.header.stamp.sec, cloud.header.stamp.nanosec) == (1_700_000_000, 123_456_789)
    assert message.log_time == STAMP and message.publish_time == STAMP

    rows = rebuild(cloud)
    for axis, name in enumerate(("x", "y", "z", "intensity")):
        np.testing.assert_array_equal(rows[name], scene["points"][:, axis])
    np.testing.assert_array_equal(rows["label"], scene["labels"])
    lut = np.array([packed(c) for c in COLOURS], np.uint32)
    np.testing.assert_array_equal(rows["rgb"], lut[scene["labels"]])
    padding = np.frombuffer(bytes(cloud.data), np.uint8).reshape(n, 24)[:, 21:]
    np.testing.assert_array_equal(padding, 0)


def test_cloud_of_three_columns_float64_and_empty(tmp_path):
    """x y z only: intensity 0; float64 input: the float32 rounding of each value; no points:
    width 0 and no data."""
    xyz = np.array([[0.1, -2.5, 1e-3], [3.0, 4.0, 5.0]], np.float64)
    path = tmp_path / "a.mcap"
    with writer(path) as w:
        w.cloud(1, "lidar", xyz, np.array([2, 0]))
        w.cloud(2, "lidar", np.zeros((0, 4), np.float32), np.zeros(0, np.uint8))
    first, empty = [d for _, _, _, d in decoded(path)]
    rows = rebuild(first)
    for axis, name in enumerate("xyz"):
        np.testing.assert_array_equal(rows[name], xyz[:, axis].astype(np.float32))
    np.testing.assert_array_equal(rows["intensity"], np.zeros(2, np.float32))
    np.testing.assert_array_equal(rows["rgb"], [packed(COLOURS[2]), packed(COLOURS[0])])
    assert (empty.width, empty.row_step, len(bytes(empty.data))) == (0, 0, 0)
    assert empty.is_dense is True


def test_cloud_of_five_columns_carries_the_ring(tmp_path):
    """Points with a fifth column (the ring): a float32 `ring` field at byte 20, the label at 24,
    a 28-byte step; every value as written."""
    rng = np.random.default_rng(3)
    points = np.concatenate(
        [rng.normal(0, 20, (50, 3)), rng.integers(0, 256, (50, 1)), rng.integers(0, 32, (50, 1))],
        1,
    ).astype(np.float32)
    labels = rng.integers(0, len(NAMES), 50)
    path = tmp_path / "ring.mcap"
    with writer(path) as w:
        w.cloud(5, "lidar", points, labels)
    ((_, _, _, cloud),) = decoded(path)
    fields = [(f.name, f.offset, f.datatype, f.count) for f in cloud.fields]
    assert fields == [*EXPECTED_FIELDS[:5], ("ring", 20, FLOAT32, 1), ("label", 24, UINT8, 1)]
    assert cloud.point_step == 28 and cloud.row_step == 28 * 50
    rows = np.frombuffer(
        bytes(cloud.data),
        np.dtype({"names": ["x", "y", "z", "intensity", "rgb", "ring", "label"],
                  "formats": ["<f4"] * 4 + ["<u4", "<f4", "u1"],
                  "offsets": [0, 4, 8, 12, 16, 20, 24], "itemsize": 28}),
    )  # fmt: skip
    for axis, name in enumerate(["x", "y", "z", "intensity", "ring"]):
        np.testing.assert_array_equal(rows[name], points[:, axis])
    np.testing.assert_array_equal(rows["label"], labels)


def test_voxels_decode_to_deleteall_then_cube_list(scene):
    """Marker 0 DELETEALL (3); marker 1 CUBE_LIST (6) ADD (0), ns "occupancy", identity pose,
    scale = size, points = centres (float64 of the float32 input: exact), colours c / 255 and
    a = 1; both markers carry the stamp and frame."""
    records = [(m, d) for _, c, m, d in decoded(scene["path"]) if c.topic == VOXELS_TOPIC]
    assert len(records) == 1
    message, array = records[0]
    assert message.log_time == STAMP
    assert len(array.markers) == 2
    clear, cubes = array.markers
    assert clear.action == 3
    assert (cubes.type, cubes.action, cubes.ns, cubes.id) == (6, 0, "occupancy", 0)
    for marker in (clear, cubes):
        assert marker.header.frame_id == "lidar_top"
        assert (marker.header.stamp.sec, marker.header.stamp.nanosec) == (
            1_700_000_000,
            123_456_789,
        )
    assert (cubes.scale.x, cubes.scale.y, cubes.scale.z) == (0.2, 0.4, 0.8)
    p, o = cubes.pose.position, cubes.pose.orientation
    assert (p.x, p.y, p.z, o.x, o.y, o.z, o.w) == (0, 0, 0, 0, 0, 0, 1)
    assert cubes.frame_locked is False
    assert (cubes.lifetime.sec, cubes.lifetime.nanosec) == (0, 0)

    xyz = np.array([(q.x, q.y, q.z) for q in cubes.points], np.float64)
    np.testing.assert_array_equal(xyz, scene["centres"].astype(np.float64))
    rgba = np.array([(c.r, c.g, c.b, c.a) for c in cubes.colors], np.float64)
    want = np.array([COLOURS[k] for k in scene["voxel_labels"]], np.float64) / 255
    # ColorRGBA is float32: c / 255 <= 1 is stored within half an ulp, 2**-25 ~ 3e-8 < 1e-7
    np.testing.assert_allclose(rgba[:, :3], want, rtol=0, atol=1e-7)
    np.testing.assert_array_equal(rgba[:, 3], 1.0)


def test_no_voxels_sends_only_the_deleteall(tmp_path):
    """M = 0: the array holds the DELETEALL marker alone (RViz flags an empty CUBE_LIST)."""
    path = tmp_path / "a.mcap"
    with writer(path) as w:
        w.voxels(7, "lidar", np.zeros((0, 3), np.float32), np.zeros(0, int), (0.1, 0.1, 0.1))
    (record,) = decoded(path)
    array = record[3]
    assert [m.action for m in array.markers] == [3]


def test_transforms_decode_in_ros_order(scene):
    """TransformStamped per edge: parent as header frame, child, stamp; translation and the
    rotation (w, x, y, z in) as ROS x, y, z, w, copied exactly; log time as given."""
    got = {}
    for _, channel, message, tf in decoded(scene["path"]):
        if channel.topic in ("/tf", "/tf_static"):
            got[channel.topic] = (message, tf)
    for topic, edge, log in (
        ("/tf_static", scene["static"], STAMP - 10**9),
        ("/tf", scene["moving"], TF_LOG),
    ):
        message, tf = got[topic]
        assert message.log_time == log
        assert len(tf.transforms) == 1
        t = tf.transforms[0]
        assert t.header.frame_id == edge.parent and t.child_frame_id == edge.child
        sec, nanosec = divmod(edge.stamp_ns, 10**9)
        assert (t.header.stamp.sec, t.header.stamp.nanosec) == (sec, nanosec)
        tr, rot = t.transform.translation, t.transform.rotation
        assert (tr.x, tr.y, tr.z) == tuple(edge.translation)
        w, x, y, z = edge.rotation
        assert (rot.x, rot.y, rot.z, rot.w) == (x, y, z, w)


def test_several_edges_in_one_message(tmp_path):
    """One TFMessage holds one TransformStamped per record, in the order given."""
    edges = [
        Transform("map", "odom", 5, (1.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0)),
        Transform("odom", "base_link", 6, (0.0, 2.0, 0.0), (0.5, 0.5, -0.5, 0.5)),
    ]
    path = tmp_path / "a.mcap"
    with writer(path) as w:
        w.transforms(6, edges, static=False)
        w.transforms(7, [], static=False)  # nothing to send: no message
    (record,) = decoded(path)
    got = [
        (t.header.frame_id, t.child_frame_id, t.header.stamp.nanosec) for t in record[3].transforms
    ]
    assert got == [("map", "odom", 5), ("odom", "base_link", 6)]
    r = record[3].transforms[1].transform.rotation
    assert (r.x, r.y, r.z, r.w) == (0.5, -0.5, 0.5, 0.5)


def test_metadata_record_holds_caller_strings_and_classes(scene):
    """One metadata record "pointocc": the caller's strings and class_names / class_colours as
    JSON."""
    with open(scene["path"], "rb") as f:
        records = list(make_reader(f).iter_metadata())
    assert [r.name for r in records] == ["pointocc"]
    data = records[0].metadata
    assert set(data) == {"model", "input", "class_names", "class_colours"}
    assert data["model"] == META["model"] and data["input"] == META["input"]
    assert json.loads(data["class_names"]) == NAMES
    assert json.loads(data["class_colours"]) == [list(c) for c in COLOURS]


def test_summary_counts_and_log_time_order(scene):
    """The summary counts one message per channel (4 in all) over the span written, and the
    file holds the messages in log-time order."""
    info = summary(scene["path"])
    topics = {c.id: c.topic for c in info.channels.values()}
    counts = {topics[k]: v for k, v in info.statistics.channel_message_counts.items()}
    assert counts == {"/tf_static": 1, "/tf": 1, POINTS_TOPIC: 1, VOXELS_TOPIC: 1}
    assert info.statistics.message_count == 4
    assert info.statistics.message_start_time == STAMP - 10**9
    assert info.statistics.message_end_time == STAMP
    times = [m.log_time for _, _, m, _ in decoded(scene["path"])]
    assert times == sorted(times) and len(times) == 4
    # per channel, sequence numbers count up from 0
    path = scene["path"].parent / "seq.mcap"
    with writer(path) as w:
        for k in range(3):
            w.cloud(k, "lidar", np.zeros((1, 3), np.float32), np.zeros(1, int))
    assert [m.sequence for _, _, m, _ in decoded(path)] == [0, 1, 2]


# -- 2. rosbags ---------------------------------------------------------------------------------


def test_rosbags_reads_the_single_mcap_file(scene):
    """rosbags' AnyReader opens the .mcap file itself (a Path, not a str: AnyReader calls
    .exists() and .suffix on it; rosbag2's Reader picks its MCAP storage by the suffix), parses
    the QoS and types from the file, and deserialises the cloud to the points written."""
    from rosbags.highlevel import AnyReader
    from rosbags.rosbag2.metadata import QosDurability

    with AnyReader([scene["path"]]) as reader:
        conns = {c.topic: c for c in reader.connections}
        assert sorted(conns) == sorted(["/tf", "/tf_static", POINTS_TOPIC, VOXELS_TOPIC])
        assert conns[POINTS_TOPIC].msgtype == "sensor_msgs/msg/PointCloud2"
        assert conns["/tf_static"].ext.offered_qos_profiles[0].durability == (
            QosDurability.TRANSIENT_LOCAL
        )
        assert conns["/tf"].ext.offered_qos_profiles[0].durability == QosDurability.VOLATILE
        clouds, counts = [], {}
        for conn, timestamp, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            counts[conn.topic] = counts.get(conn.topic, 0) + 1
            if conn.topic == POINTS_TOPIC:
                assert timestamp == STAMP
                clouds.append(msg)
            if conn.topic == VOXELS_TOPIC:
                assert [m.action for m in msg.markers] == [3, 0]
                assert len(msg.markers[1].points) == len(scene["centres"])
    assert counts == {"/tf_static": 1, "/tf": 1, POINTS_TOPIC: 1, VOXELS_TOPIC: 1}
    (cloud,) = clouds
    assert [(f.name, f.offset, f.datatype, f.count) for f in cloud.fields] == EXPECTED_FIELDS
    assert (cloud.width, cloud.point_step, cloud.is_dense) == (len(scene["points"]), 24, True)
    assert cloud.header.frame_id == "lidar_top"
    assert (cloud.header.stamp.sec, cloud.header.stamp.nanosec) == (1_700_000_000, 123_456_789)
    rows = rebuild(cloud)
    for axis, name in enumerate(("x", "y", "z", "intensity")):
        np.testing.assert_array_equal(rows[name], scene["points"][:, axis])
    np.testing.assert_array_equal(rows["label"], scene["labels"])


# -- 3. atomic writing ------------------------------------------------------------------------


def test_exception_inside_with_leaves_nothing(tmp_path):
    """A failure mid-file: the exception propagates, no target and no temporary file remain."""
    path = tmp_path / "out.mcap"
    with pytest.raises(RuntimeError, match="boom"):
        with writer(path) as w:
            w.cloud(1, "lidar", np.zeros((5, 3), np.float32), np.zeros(5, int))
            assert len(os.listdir(tmp_path)) == 1  # the temporary file, while it is written
            raise RuntimeError("boom")
    assert os.listdir(tmp_path) == []


def test_refused_record_inside_with_leaves_nothing(tmp_path):
    """A writer's own refusal inside the block counts as a failure: nothing is left."""
    path = tmp_path / "out.mcap"
    with pytest.raises(ValueError, match="finite"):
        with writer(path) as w:
            w.cloud(1, "lidar", np.full((2, 3), np.nan, np.float32), np.zeros(2, int))
    assert os.listdir(tmp_path) == []


def test_failed_write_keeps_an_existing_target(tmp_path):
    """The target's old bytes survive a failed write, and no temporary file is left."""
    path = tmp_path / "out.mcap"
    path.write_bytes(b"previous results")
    with pytest.raises(KeyboardInterrupt):
        with writer(path) as w:
            w.cloud(1, "lidar", np.zeros((5, 3), np.float32), np.zeros(5, int))
            raise KeyboardInterrupt
    assert os.listdir(tmp_path) == ["out.mcap"]
    assert path.read_bytes() == b"previous results"


def test_success_leaves_exactly_the_target_with_umask_permissions(tmp_path):
    """After a successful write the folder holds the target alone (no .out.mcap.*.mcap), mode
    0o666 & ~umask (not mkstemp's 0o600); a second write replaces it."""
    path = tmp_path / "out.mcap"
    old = os.umask(0o027)
    try:
        with writer(path) as w:
            w.cloud(1, "lidar", np.zeros((1, 3), np.float32), np.zeros(1, int))
    finally:
        os.umask(old)
    assert os.listdir(tmp_path) == ["out.mcap"]
    assert path.stat().st_mode & 0o777 == 0o666 & ~0o027
    with writer(path):
        pass
    assert os.listdir(tmp_path) == ["out.mcap"]
    assert path.stat().st_mode & 0o777 == 0o666 & ~old
    assert summary(path).statistics.message_count == 0


def test_writer_never_closed_removes_its_temporary_file(tmp_path):
    """A writer dropped without close() (no `with`) leaves no file once collected."""
    w = writer(tmp_path / "out.mcap")
    assert len(os.listdir(tmp_path)) == 1
    del w
    gc.collect()
    assert os.listdir(tmp_path) == []


def test_close_twice_and_writing_after_close(tmp_path):
    """close() is idempotent; any record after close (or abort) is refused."""
    path = tmp_path / "out.mcap"
    w = writer(path)
    w.close()
    w.close()
    points = np.zeros((1, 3), np.float32)
    with pytest.raises(ValueError, match="is closed"):
        w.cloud(1, "lidar", points, np.zeros(1, int))
    with pytest.raises(ValueError, match="is closed"):
        w.voxels(1, "lidar", points, np.zeros(1, int), (1, 1, 1))
    with pytest.raises(ValueError, match="is closed"):
        w.transforms(1, [Transform("a", "b", 1, (0, 0, 0), (1, 0, 0, 0))], static=True)
    assert summary(path).statistics.message_count == 0
    aborted = writer(tmp_path / "aborted.mcap")
    aborted.abort()
    with pytest.raises(ValueError, match="is closed"):
        aborted.cloud(1, "lidar", points, np.zeros(1, int))
    assert os.listdir(tmp_path) == ["out.mcap"]


# -- 4. refusals --------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "name, kwargs, error, match",
    [
        ("out.bag", {}, ValueError, "use a .mcap file name"),
        ("missing/out.mcap", {}, FileNotFoundError, "there is no folder"),
        ("out.mcap", {"class_colours": [(1, 2)] * 3}, ValueError, r"\[K, 3\]"),
        ("out.mcap", {"class_colours": [1, 2, 3]}, ValueError, r"\[K, 3\]"),
        ("out.mcap", {"class_colours": np.zeros((0, 3), int)}, ValueError, r"\[K, 3\]"),
        ("out.mcap", {"class_colours": [(0, 0, 256)] * 3}, ValueError, "integers 0..255"),
        ("out.mcap", {"class_colours": [(0, -1, 0)] * 3}, ValueError, "integers 0..255"),
        ("out.mcap", {"class_colours": [(0.5, 0, 0)] * 3}, ValueError, "integers 0..255"),
        ("out.mcap", {"class_names": NAMES[:2]}, ValueError, "2 names and 3 colours"),
        ("out.mcap", {"metadata": {"class_names": "x"}}, ValueError, "reserved"),
        ("out.mcap", {"metadata": {"class_colours": "x"}}, ValueError, "reserved"),
        ("out.mcap", {"points_topic": "/tf"}, ValueError, "transform topic"),
        ("out.mcap", {"voxels_topic": "/tf_static"}, ValueError, "transform topic"),
        ("out.mcap", {"points_topic": "points"}, ValueError, "absolute ROS names"),
        ("out.mcap", {"voxels_topic": "/"}, ValueError, "absolute ROS names"),
        ("out.mcap", {"voxels_topic": POINTS_TOPIC}, ValueError, "must differ"),
    ],
)
def test_constructor_refusals_write_nothing(tmp_path, name, kwargs, error, match):
    """Each bad argument is refused with its reason before any file is opened."""
    with pytest.raises(error, match=match):
        writer(tmp_path / name, **kwargs)
    assert os.listdir(tmp_path) == []


def refused(tmp_path, call, match) -> None:
    """call(writer) raises ValueError matching `match` and writes no message and no channel;
    the writer stays usable and the file closes cleanly."""
    path = tmp_path / "refused.mcap"
    w = writer(path)
    with pytest.raises(ValueError, match=match):
        call(w)
    w.close()
    info = summary(path)
    assert info.statistics.message_count == 0
    assert info.channels == {}
    assert os.listdir(tmp_path) == ["refused.mcap"]


P3 = np.zeros((2, 3), np.float32)
L2 = np.zeros(2, int)


@pytest.mark.parametrize(
    "call, match",
    [
        (
            lambda w: w.cloud(1, "l", np.array([[0, 0, 0], [np.nan, 0, 0]], np.float32), L2),
            "1 of 2",
        ),
        (lambda w: w.cloud(1, "l", np.array([[0, 0, 0, np.inf]] * 2), L2), "finite"),
        (lambda w: w.cloud(1, "l", np.zeros((2, 3), int), L2), "float array"),
        (lambda w: w.cloud(1, "l", np.zeros((2, 2), np.float32), L2), "float array"),
        (lambda w: w.cloud(1, "l", P3, np.zeros(3, int)), r"integer \[2\]"),
        (lambda w: w.cloud(1, "l", P3, np.zeros(2, np.float32)), r"integer \[2\]"),
        (lambda w: w.cloud(1, "l", P3, np.array([0, 3])), r"0\.\.2"),
        (lambda w: w.cloud(1, "l", P3, np.array([-1, 0])), r"0\.\.2"),
        (lambda w: w.cloud(1, "", P3, L2), "must name a frame"),
        (lambda w: w.cloud(1, "   ", P3, L2), "must name a frame"),
        (lambda w: w.cloud(1, "/lidar", P3, L2), "must not start with '/'"),
        (lambda w: w.cloud(1, None, P3, L2), "must name a frame"),
        (lambda w: w.cloud(-1, "l", P3, L2), "nanoseconds >= 0"),
        (lambda w: w.cloud(1.0, "l", P3, L2), "integer nanoseconds"),
        (lambda w: w.cloud(np.float64(5), "l", P3, L2), "integer nanoseconds"),
        (lambda w: w.cloud(2**31 * 10**9, "l", P3, L2), "below 2\\*\\*31 s"),
        (lambda w: w.voxels(1, "l", P3, L2, (0.2, 0.0, 0.2)), "> 0 metres"),
        (lambda w: w.voxels(1, "l", P3, L2, (0.2, -1, 0.2)), "> 0 metres"),
        (lambda w: w.voxels(1, "l", P3, L2, (0.2, 0.2)), "3 finite numbers"),
        (lambda w: w.voxels(1, "l", P3, L2, (0.2, np.nan, 0.2)), "3 finite numbers"),
        (lambda w: w.voxels(1, "l", np.array([[0, 0, np.nan]] * 2), L2, (1, 1, 1)), "finite"),
        (lambda w: w.voxels(1, "l", np.zeros((2, 4)), L2, (1, 1, 1)), r"\[M, 3\]"),
        (lambda w: w.voxels(1, "l", P3, np.array([0, 3]), (1, 1, 1)), r"0\.\.2"),
        (lambda w: w.voxels(1, "l", P3, L2[:1], (1, 1, 1)), r"integer \[2\]"),
        (lambda w: w.voxels(-5, "l", P3, L2, (1, 1, 1)), "nanoseconds >= 0"),
        (lambda w: w.voxels(1, "/l", P3, L2, (1, 1, 1)), "must not start with '/'"),
    ],
)
def test_record_refusals_write_nothing(tmp_path, call, match):
    """Bad clouds and voxels are refused with their reason; nothing reaches the file."""
    refused(tmp_path, call, match)


def edge(**kw) -> Transform:
    args = dict(parent="map", child="base_link", stamp_ns=5, translation=(1, 2, 3))
    args["rotation"] = (1.0, 0.0, 0.0, 0.0)
    args.update(kw)
    return Transform(**args)


@pytest.mark.parametrize(
    "bad, match",
    [
        (edge(rotation=(1.1, 0, 0, 0)), "unit quaternion, found norm 1.1"),
        (edge(rotation=(0, 0, 0.9, 0)), "unit quaternion, found norm 0.9"),
        (edge(rotation=(0, 0, 0, 0)), "unit quaternion"),
        (edge(rotation=(1, 0, 0)), "4 finite numbers"),
        (edge(rotation=(np.nan, 0, 0, 1)), "4 finite numbers"),
        (edge(translation=(0, np.inf, 0)), "3 finite numbers"),
        (edge(parent="/map"), r"transforms\[1\]\.parent must not start with '/'"),
        (edge(child=""), r"transforms\[1\]\.child must name a frame"),
        (edge(stamp_ns=-1), r"transforms\[1\]\.stamp_ns must be nanoseconds >= 0"),
        (edge(stamp_ns=1.5), r"transforms\[1\]\.stamp_ns must be integer"),
    ],
)
def test_transform_refusals_write_nothing(tmp_path, bad, match):
    """One bad edge among good ones refuses the whole message (nothing is written)."""
    refused(tmp_path, lambda w: w.transforms(5, [edge(), bad], static=False), match)


def test_transform_log_time_refused(tmp_path):
    refused(tmp_path, lambda w: w.transforms(-1, [edge()], static=True), "log_time_ns")
    refused(tmp_path, lambda w: w.transforms(0.5, [edge()], static=True), "log_time_ns")


def test_slightly_off_quaternion_is_normalised(tmp_path):
    """A rotation of norm 1 + 1e-6 (tf2 would drop it) is written normalised: the decoded
    quaternion has unit norm within 1e-12 (a few float64 ulps of the division and the sum of
    squares, ~1e-16 each, so 1e-12 is slack yet 1e6 times tighter than the 1e-6 it corrects)
    and the direction of the input."""
    q = np.array([0.5, 0.5, -0.5, 0.5]) * (1 + 1e-6)  # w, x, y, z
    path = tmp_path / "a.mcap"
    with writer(path) as w:
        w.transforms(5, [edge(rotation=tuple(q.tolist()))], static=True)
    (record,) = decoded(path)
    r = record[3].transforms[0].transform.rotation
    got = np.array([r.w, r.x, r.y, r.z])
    assert abs(math.sqrt(float(got @ got)) - 1.0) < 1e-12
    np.testing.assert_allclose(got, q / np.linalg.norm(q), rtol=0, atol=1e-15)
    assert abs(float(got @ got) - float(q @ q)) > 1e-7  # it was changed, not copied


def test_float64_points_beyond_float32_are_refused(tmp_path):
    """A finite float64 coordinate that float32 cannot hold (1e39) would be written as inf in a
    cloud declared is_dense: it is refused as non-finite like a NaN."""
    points = np.array([[1e39, 0, 0], [0, 0, 0]], np.float64)
    refused(tmp_path, lambda w: w.cloud(1, "l", points, L2), "1 of 2")


# -- 5. compression -----------------------------------------------------------------------------


def test_chunks_are_zstd_when_zstandard_is_installed(scene):
    """The summary's chunk indexes name zstd for every chunk."""
    from mcap.writer import CompressionType

    pytest.importorskip("zstandard")
    assert mcap_out.best_compression() == CompressionType.ZSTD
    indexes = summary(scene["path"]).chunk_indexes
    assert indexes and {c.compression for c in indexes} == {"zstd"}


def test_best_compression_falls_back(tmp_path, monkeypatch):
    """zstandard blocked: lz4 (when installed); both blocked: NONE, and a file written so has
    uncompressed chunks that still decode."""
    from mcap.writer import CompressionType

    monkeypatch.setitem(sys.modules, "zstandard", None)
    try:
        import lz4.frame  # noqa: F401

        assert mcap_out.best_compression() == CompressionType.LZ4
    except ImportError:
        pass
    monkeypatch.setitem(sys.modules, "lz4", None)
    monkeypatch.setitem(sys.modules, "lz4.frame", None)
    assert mcap_out.best_compression() == CompressionType.NONE
    path = tmp_path / "plain.mcap"
    points = np.arange(12, dtype=np.float32).reshape(3, 4)
    with writer(path) as w:
        w.cloud(3, "lidar", points, np.array([0, 1, 2]))
    monkeypatch.undo()
    assert {c.compression for c in summary(path).chunk_indexes} == {""}
    (record,) = decoded(path)
    np.testing.assert_array_equal(rebuild(record[3])["intensity"], points[:, 3])


# -- 6. a full-size cloud ---------------------------------------------------------------------


def test_large_cloud_round_trips(tmp_path):
    """271,000 points (a nuScenes-size 10-sweep cloud) come back exactly; the write time is
    printed (`pytest -s`), not asserted."""
    rng = np.random.default_rng(1)
    n = 271_000
    points = rng.normal(0, 30, (n, 4)).astype(np.float32)
    labels = rng.integers(0, len(NAMES), n).astype(np.uint8)
    path = tmp_path / "big.mcap"
    start = time.perf_counter()
    with writer(path) as w:
        w.cloud(STAMP, "lidar_top", points, labels)
    seconds = time.perf_counter() - start
    print(
        f"\nwrote {n:,} points in {seconds:.3f} s "
        f"({path.stat().st_size / 1e6:.1f} MB, {n * 24 / 1e6:.1f} MB raw)"
    )
    (record,) = decoded(path)
    rows = rebuild(record[3])
    for axis, name in enumerate(("x", "y", "z", "intensity")):
        np.testing.assert_array_equal(rows[name], points[:, axis])
    np.testing.assert_array_equal(rows["label"], labels)
    lut = np.array([packed(c) for c in COLOURS], np.uint32)
    np.testing.assert_array_equal(rows["rgb"], lut[labels])
