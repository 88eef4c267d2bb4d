"""pointocc_runtime.recording.mcap_out, read back: the MCAP results file through readers that share
no code with the writer -- `mcap` + `mcap_ros2` (what Foxglove's ROS 2 decoding follows) and
`rosbags`' rosbag2 reader (what `ros2 bag` tooling accepts) -- and its chunk compression (writing
atomically and the refusals: test_mcap_out_refusals.py).

Integers, copied floats and bit patterns compare exactly; the only computed floats are the
voxels' ColorRGBA (c / 255 stored as float32), with its tolerance named where it is checked.
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np
import pytest

pytest.importorskip("mcap")
pytest.importorskip("mcap_ros2")
pytest.importorskip("rosbags")

from mcap.reader import make_reader  # noqa: E402
from mcap_files import (  # noqa: E402
    COLOURS,
    EXPECTED_FIELDS,
    FLOAT32,
    META,
    NAMES,
    POINTS_TOPIC,
    STAMP,
    TF_LOG,
    UINT8,
    VOXELS_TOPIC,
    decoded,
    packed,
    qos,
    rebuild,
    summary,
    writer,
)

from pointocc_runtime.recording import mcap_out  # noqa: E402
from pointocc_runtime.recording.tf import Transform  # noqa: E402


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
