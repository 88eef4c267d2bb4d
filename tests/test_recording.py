"""Recordings in (`pointocc_runtime.recording.bag`) and out (`stream --out-mcap`), on bags that
`rosbags`' own writers produce (`tests/recordings.py`) from the shared nuScenes sequence.

What must hold: a recording in any container and any driver layout of the table (NaN rows,
row padding, organised and big-endian clouds among them) decodes to exactly the points given,
its /tf gives exactly the poses given, and so the labels equal, bit for bit, those of the same
points given as files; the results MCAP read again gives the same labels. Points, poses and
labels are copies or integers and compare exactly; interpolated poses are checked against
closed forms within 1e-12 (float64 rounding of a few operations).
"""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

pytest.importorskip("rosbags")
pytest.importorskip("mcap")

from conftest import shared_file  # noqa: E402
from recordings import (  # noqa: E402
    DRIVERS,
    STORAGES,
    Frame,
    generated_frames,
    with_ring,
    write_recording,
)

from pointocc.cli import main  # noqa: E402
from pointocc_runtime import Pipeline  # noqa: E402
from pointocc_runtime.formats import occupied_voxels  # noqa: E402
from pointocc_runtime.recording.bag import RecordingError, open_recording  # noqa: E402
from pointocc_runtime.recording.fields import ColumnMap  # noqa: E402
from pointocc_runtime.recording.results import labels_at_points  # noqa: E402
from pointocc_runtime.recording.tf import PoseError, Transform, TransformTree, slerp  # noqa: E402
from pointocc_runtime.stream import SequenceError, open_sequence, write_sequence  # noqa: E402

#: Each driver's layout in the containers: what else its clouds carry.
VARIANTS = {
    "velodyne": dict(nan_rows=7),  # missing returns, packed 22-byte records
    "ouster": dict(bigendian=True, height=2, row_padding=16, nan_rows=1),
    "hesai": dict(height=4, row_padding=3),  # organised, rows padded
    "livox": dict(nan_rows=3, height=5),  # NaN rows filling the last row of an organised cloud
}
FRAMES = 3


@pytest.fixture(scope="module")
def source():
    """The shared sequence's first frames with a ring column, as Frames and as the reference
    sequence folder's sweeps."""
    shared_file("nuscenes_seq", "frame00_points.bin")
    sweeps = list(open_sequence(shared_file("nuscenes_seq", "frame00_points.bin").parent))
    sweeps = sweeps[:FRAMES]
    frames = [
        Frame(with_ring(s.points, i), s.timestamp * 1000, s.ego_pose, s.calib)
        for i, s in enumerate(sweeps)
    ]
    reference = [dataclasses.replace(s, points=f.points) for s, f in zip(sweeps, frames)]
    return frames, reference


@pytest.fixture(scope="module")
def bags(source, tmp_path_factory):
    """Every (storage, driver) recording of the source frames, written once."""
    frames, _ = source
    root = tmp_path_factory.mktemp("bags")
    return {
        (storage, driver): write_recording(
            root / f"{storage}-{driver}", frames, driver, storage=storage, **VARIANTS[driver]
        )
        for storage in STORAGES
        for driver in DRIVERS
    }


def _record(pose: dict) -> dict:
    return {k: [float(v) for v in pose[k]] for k in ("translation", "rotation")}


@pytest.mark.parametrize("driver", list(DRIVERS))
@pytest.mark.parametrize("storage", STORAGES)
def test_a_recording_gives_exactly_the_points_stamps_and_poses(storage, driver, bags, source):
    frames, reference = source
    recording = open_recording(bags[storage, driver])
    assert recording.topic == "/lidar/points" and len(recording) == FRAMES
    assert recording.has_poses and recording.tree.frames == ["base_link", "lidar_top", "world"]
    sweeps = list(recording)
    assert len(sweeps) == FRAMES
    layout = VARIANTS[driver]
    for sweep, frame, ref in zip(sweeps, frames, reference):
        np.testing.assert_array_equal(sweep.points, frame.points)
        assert sweep.points.dtype == np.float32
        n = len(frame.points) + layout.get("nan_rows", 0)
        height = layout.get("height", 1)
        assert sweep.dropped == -(-n // height) * height - len(frame.points)
        assert sweep.stamp_ns == frame.stamp_ns and sweep.timestamp == ref.timestamp
        assert sweep.frame_id == "lidar_top" and sweep.key
        assert _record(sweep.ego_pose) == _record(ref.ego_pose)  # the stored numbers
        assert _record(sweep.calib) == _record(ref.calib)


@pytest.mark.parametrize(
    "storage, compression",
    [("ros1", "bz2"), ("ros1", "lz4"), ("ros2-sqlite3", "message"), ("ros2-sqlite3", "file"),
     ("ros2-mcap", "storage"), ("mcap", "storage")],
)  # fmt: skip
def test_compressed_recordings_give_the_same_points(storage, compression, source, tmp_path):
    frames, _ = source
    bag = write_recording(tmp_path / "c", frames[:2], "ouster", storage=storage,
                          compression=compression)  # fmt: skip
    sweeps = list(open_recording(bag))
    assert len(sweeps) == 2
    for sweep, frame in zip(sweeps, frames):
        np.testing.assert_array_equal(sweep.points, frame.points)


@pytest.mark.parametrize(
    "storage, driver", [("ros1", "velodyne"), ("ros2-sqlite3", "ouster"),
                        ("ros2-mcap", "hesai"), ("mcap", "livox")],
)  # fmt: skip
def test_segmentation_labels_equal_those_of_the_same_points_as_files(
    storage, driver, bags, source, exported, tmp_path
):
    _, reference = source
    pipeline = Pipeline.from_dir(exported("nano-seg")[0])
    folder = write_sequence(tmp_path / "ref", reference)  # .pcd.bin files, float32 x 5
    expected = []
    pipeline.stream(open_sequence(folder), on_frame=expected.append)
    got = []
    pipeline.stream(open_recording(bags[storage, driver]), on_frame=got.append)
    assert len(got) == len(expected) == FRAMES
    for g, e in zip(got, expected):
        assert g.labels.dtype == np.uint8
        np.testing.assert_array_equal(g.labels, e.labels)


@pytest.mark.parametrize("storage, driver", [("ros1", "hesai"), ("mcap", "ouster")])
def test_occupancy_merges_the_recorded_sweeps_as_the_files_with_their_poses(
    storage, driver, bags, source, exported, tmp_path
):
    _, reference = source
    pipeline = Pipeline.from_dir(exported("nano-occ")[0])
    expected, got = [], []
    # key frames 0.5 s apart: a 1 s gap rule lets the buffer merge them
    pipeline.stream(open_sequence(write_sequence(tmp_path / "ref", reference)), max_gap_s=1.0,
                    on_frame=expected.append)  # fmt: skip
    pipeline.stream(open_recording(bags[storage, driver]), max_gap_s=1.0, on_frame=got.append)
    assert [f.num_points for f in got] == [f.num_points for f in expected]
    assert got[-1].num_points > got[0].num_points  # earlier sweeps were merged
    for g, e in zip(got, expected):
        np.testing.assert_array_equal(g.labels, e.labels)


@pytest.mark.parametrize("model", ["nano-seg", "nano-occ"])
def test_the_results_mcap_read_again_gives_the_same_labels(model, bags, exported, tmp_path):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    model_dir = str(exported(model)[0])
    bag = bags["ros2-sqlite3", "velodyne"]
    out = tmp_path / "results.mcap"
    first = tmp_path / "first"
    code = main(["stream", "--model", model_dir, "--bag", str(bag), "--out-mcap", str(out),
                 "--out", str(first), "--json"])  # fmt: skip
    assert code == 0 and sorted(p.name for p in tmp_path.iterdir()) == ["first", "results.mcap"]
    with open(out, "rb") as f:  # an independent reader: the labels field of each cloud
        messages = list(make_reader(f, decoder_factories=[DecoderFactory()])
                        .iter_decoded_messages(topics=["/pointocc/points"]))  # fmt: skip
    assert len(messages) == FRAMES
    recording = open_recording(out, "/pointocc/points")  # the copied /tf gives the poses
    assert recording.tree.frames == ["base_link", "lidar_top", "world"]
    pipeline = Pipeline.from_dir(model_dir)
    again = []
    pipeline.stream(recording, on_frame=again.append)
    for (_, _, _, cloud), frame in zip(messages, again):
        written = np.frombuffer(bytes(cloud.data), np.uint8).reshape(-1, cloud.point_step)
        label = written[:, [f.offset for f in cloud.fields if f.name == "label"][0]]
        stem = first / str(frame.sweep.stamp_ns)
        if model == "nano-seg":
            before = np.fromfile(stem.with_suffix(".bin"), np.uint8)
            np.testing.assert_array_equal(label, before)
        else:  # each point carries the label of its voxel; the markers the occupied voxels
            before = np.load(stem.with_suffix(".npy"))
            at_points = labels_at_points(frame.sweep.points, before, pipeline.config.occ_range)
            np.testing.assert_array_equal(label, at_points)
        np.testing.assert_array_equal(frame.labels, before)
    if model == "nano-occ":
        with open(out, "rb") as f:
            markers = [d for *_, d in make_reader(f, decoder_factories=[DecoderFactory()])
                       .iter_decoded_messages(topics=["/pointocc/occupancy"])]  # fmt: skip
        for array, frame in zip(markers, again):
            delete, cubes = array.markers
            centres, ids = occupied_voxels(frame.labels, pipeline.config.occ_range)
            assert delete.action == 3 and cubes.type == 6 and len(cubes.points) == len(ids)
            xyz = np.array([[p.x, p.y, p.z] for p in cubes.points])
            np.testing.assert_array_equal(xyz, centres.astype(np.float64))


def test_stream_command_on_a_recording_reports_it(bags, exported, capsys):
    model = str(exported("nano-seg")[0])
    bag = str(bags["ros1", "livox"])
    assert main(["stream", "--model", model, "--bag", bag, "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["frames"] == FRAMES and doc["sequence"] == bag
    assert doc["recording"]["topic"] == "/lidar/points"
    assert doc["recording"]["ring_field"] is None and doc["recording"]["intensity_scale"] == 1.0
    assert doc["recording"]["skipped_missing_pose"] == 0


def test_infer_answers_one_cloud_of_a_recording(bags, source, exported, tmp_path, capsys):
    frames, _ = source
    model = exported("nano-seg")[0]
    out = tmp_path / "one.bin"
    code = main(["infer", "--model", str(model), "--bag", str(bags["mcap", "velodyne"]),
                 "--index", "1", "--out", str(out)])  # fmt: skip
    assert code == 0
    expected = Pipeline.from_dir(model).segment(frames[1].points)
    np.testing.assert_array_equal(np.fromfile(out, np.uint8), expected)


def test_info_lists_topics_layouts_and_frames(bags, capsys):
    assert main(["info", "--bag", str(bags["ros2-mcap", "ouster"])]) == 0
    text = capsys.readouterr().out
    assert "/lidar/points  sensor_msgs/msg/PointCloud2  3" in text
    assert "/status" in text and "/tf_static" in text
    assert "point_step 48, big-endian, not dense" in text
    assert "intensity:float32@16" in text and "ring:uint16@26" in text
    assert "transform frames: base_link, lidar_top, world" in text


# ------------------------------------------------------------------------------------------------
# Generated recordings: no poses, missing poses, odometry, choices of columns


def test_without_transforms_segmentation_runs_and_occupancy_asks_for_poses(exported, tmp_path):
    frames = generated_frames(3, num_points=2000)
    bag = write_recording(tmp_path / "plain", frames, "velodyne", storage="mcap", tf=False)
    recording = open_recording(bag)
    assert not recording.has_poses
    sweeps = list(recording)
    identity = {"translation": [0.0, 0.0, 0.0], "rotation": [1.0, 0.0, 0.0, 0.0]}
    assert all(s.ego_pose == s.calib == identity for s in sweeps)
    seg = Pipeline.from_dir(exported("nano-seg")[0])
    assert seg.stream(recording).frames == 3
    occ = Pipeline.from_dir(exported("nano-occ")[0])
    with pytest.raises(SequenceError, match=r"holds no poses .*--sweeps 0"):
        occ.stream(recording)
    assert occ.stream(recording, sweeps_per_frame=0).frames == 3


def test_a_cloud_outside_the_poses_stops_or_is_skipped_and_counted(tmp_path):
    frames = generated_frames(4, num_points=500)
    bag = write_recording(tmp_path / "short", frames, "ouster", storage="ros1", tf_frames=2)
    with pytest.raises(PoseError, match=r"cloud 2 on /lidar/points .* never extrapolated"):
        list(open_recording(bag))
    recording = open_recording(bag, on_missing_pose="skip")
    assert [s.index for s in recording] == [0, 1] and recording.skipped == 2


def test_poses_between_recorded_ones_are_interpolated(tmp_path):
    """/tf every other frame: the frames between get the lerp / slerp of their neighbours."""
    frames = generated_frames(5, num_points=500)
    sparse = [f if i % 2 == 0 else None for i, f in enumerate(frames)]
    bag = tmp_path / "sparse.mcap"
    write_recording(bag, frames, "livox", storage="mcap", midpoints=False, tf_frames=0)
    tree = TransformTree()
    for f in (f for f in sparse if f is not None):
        tree.add(Transform("world", "base_link", f.stamp_ns, tuple(f.ego_pose["translation"]),
                           tuple(f.ego_pose["rotation"])))  # fmt: skip
    ego, _ = tree.lookup("world", "base_link", frames[1].stamp_ns)
    a, b = frames[0].ego_pose, frames[2].ego_pose
    u = (frames[1].stamp_ns - frames[0].stamp_ns) / (frames[2].stamp_ns - frames[0].stamp_ns)
    expect_t = (1 - u) * np.asarray(a["translation"]) + u * np.asarray(b["translation"])
    np.testing.assert_allclose(ego["translation"], expect_t, rtol=0, atol=1e-12)
    expect_q = slerp(a["rotation"], b["rotation"], u)
    np.testing.assert_allclose(ego["rotation"], expect_q, rtol=0, atol=1e-12)


def test_an_odometry_topic_gives_the_ego_pose(tmp_path):
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    frames = generated_frames(2, num_points=400)
    bag = tmp_path / "odom"
    write_recording(bag, frames, "hesai", storage="ros2-mcap", tf=False)
    # a second bag: the clouds plus /odom (odom -> lidar_top), written beside the first's
    store = get_typestore(Stores.ROS2_HUMBLE)
    types = store.types
    odom_bag = tmp_path / "with-odom"
    from recordings import cloud_bytes, cloud_message

    with Writer(odom_bag, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        clouds = w.add_connection("/points", "sensor_msgs/msg/PointCloud2", typestore=store)
        odom = w.add_connection("/odom", "nav_msgs/msg/Odometry", typestore=store)
        for f in frames:
            sec, nsec = divmod(f.stamp_ns, 10**9)
            (tx, ty, tz), (qw, qx, qy, qz) = f.ego_pose["translation"], f.ego_pose["rotation"]
            pose = types["geometry_msgs/msg/PoseWithCovariance"](
                pose=types["geometry_msgs/msg/Pose"](
                    position=types["geometry_msgs/msg/Point"](tx, ty, tz),
                    orientation=types["geometry_msgs/msg/Quaternion"](qx, qy, qz, qw),
                ),
                covariance=np.zeros(36),
            )
            twist = types["geometry_msgs/msg/TwistWithCovariance"](
                twist=types["geometry_msgs/msg/Twist"](
                    linear=types["geometry_msgs/msg/Vector3"](0.0, 0.0, 0.0),
                    angular=types["geometry_msgs/msg/Vector3"](0.0, 0.0, 0.0),
                ),
                covariance=np.zeros(36),
            )
            message = types["nav_msgs/msg/Odometry"](
                header=types["std_msgs/msg/Header"](
                    stamp=types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec),
                    frame_id="odom",
                ),
                child_frame_id="lidar_top", pose=pose, twist=twist,
            )  # fmt: skip
            w.write(odom, f.stamp_ns, store.serialize_cdr(message, "nav_msgs/msg/Odometry"))
            cloud = cloud_message(types, cloud_bytes(f.points, "hesai"), f.stamp_ns,
                                  "lidar_top", False)  # fmt: skip
            w.write(clouds, f.stamp_ns,
                    store.serialize_cdr(cloud, "sensor_msgs/msg/PointCloud2"))  # fmt: skip
    assert not open_recording(odom_bag).has_poses  # odometry is read only when named
    with pytest.raises(RecordingError, match="--odom /points: expected a nav_msgs"):
        open_recording(odom_bag, odometry="/points")
    recording = open_recording(odom_bag, odometry="/odom")
    for sweep, f in zip(recording, frames):  # no base frame on odom -> lidar_top: all ego pose
        assert _record(sweep.ego_pose) == _record(f.ego_pose)
        assert sweep.calib == {"translation": [0.0, 0.0, 0.0], "rotation": [1.0, 0.0, 0.0, 0.0]}


def test_intensity_scale_and_ring_choices_are_applied_and_recorded(tmp_path):
    frames = generated_frames(1, num_points=300)
    bag = write_recording(tmp_path / "a", frames, "velodyne", storage="mcap")
    columns = ColumnMap(intensity_scale=0.5, ring="none")
    (sweep,) = open_recording(bag, columns=columns)
    assert sweep.points.shape == (300, 4)
    np.testing.assert_array_equal(sweep.points[:, 3], frames[0].points[:, 3] * np.float32(0.5))
    recording = open_recording(bag, columns=ColumnMap(intensity="time", ring="ring"))
    assert recording.describe()["intensity_field"] == "time"


# ------------------------------------------------------------------------------------------------
# The transform tree


def _edge(parent, child, stamp, t=(0.0, 0.0, 0.0), q=(1.0, 0.0, 0.0, 0.0)):
    return Transform(parent, child, stamp, tuple(map(float, t)), tuple(map(float, q)))


def test_slerp_halves_a_quarter_turn_and_takes_the_short_way():
    quarter = (math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4))  # 90 deg about z
    eighth = (math.cos(math.pi / 8), 0.0, 0.0, math.sin(math.pi / 8))
    np.testing.assert_allclose(slerp((1, 0, 0, 0), quarter, 0.5), eighth, rtol=0, atol=1e-12)
    # -quarter is the same rotation: the result is the same 45 degrees, not 135
    half = slerp((1, 0, 0, 0), tuple(-v for v in quarter), 0.5)
    assert abs(abs(float(np.dot(half, eighth))) - 1.0) < 1e-12


def test_the_tree_chains_and_splits_at_the_base_frame():
    tree = TransformTree(max_gap_s=0.5)
    tree.add(_edge("base_link", "lidar", 0, t=(1, 0, 2)), static=True)
    tree.add(_edge("odom", "base_link", 100, t=(10, 0, 0)))
    tree.add(_edge("odom", "base_link", 200, t=(20, 0, 0)))
    tree.add(_edge("map", "odom", 0, t=(0, 5, 0)), static=True)
    ego, calib = tree.lookup(None, "lidar", 150)
    assert calib == {"translation": [1.0, 0.0, 2.0], "rotation": [1.0, 0.0, 0.0, 0.0]}
    np.testing.assert_allclose(ego[:3, 3], [15, 5, 0], rtol=0, atol=1e-12)  # map <- odom <- base
    ego, _ = tree.lookup("odom", "lidar", 200)
    assert ego == {"translation": [20.0, 0.0, 0.0], "rotation": [1.0, 0.0, 0.0, 0.0]}
    with pytest.raises(PoseError, match="'elsewhere' is not above the cloud's frame 'lidar'"):
        tree.lookup("elsewhere", "lidar", 150)
    with pytest.raises(PoseError, match="have no frame 'velodyne'.*know base_link, lidar, map"):
        tree.lookup(None, "velodyne", 150)
    with pytest.raises(PoseError, match="around 250 ns.*never extrapolated"):
        tree.lookup(None, "lidar", 250)
    with pytest.raises(PoseError, match="two parents"):
        tree.add(_edge("map", "base_link", 300))


def test_a_gap_in_the_poses_is_refused():
    tree = TransformTree(max_gap_s=1.0)
    tree.add(_edge("world", "base_link", 0))
    tree.add(_edge("world", "base_link", 3_000_000_000, t=(30, 0, 0)))
    with pytest.raises(PoseError, match=r"a gap of 3.000 s .* more than the 1.000 s allowed"):
        tree.edge_at("base_link", 1_000_000_000)


def test_infer_reads_a_drivers_pcd_with_a_filled_intensity(exported, tmp_path, capsys):
    """The real VLP-32 sweep as its driver wrote it (x y z only): refused without a fill, and
    with --fill-intensity 0 labelled as the same points given as an array."""
    pcd = shared_file("lidar_pcd", "velodyne_vlp32.pcd")
    model = exported("nano-seg")[0]
    out = tmp_path / "vlp.npy"
    argv = ["infer", "--model", str(model), "--points", str(pcd), "--out", str(out)]
    assert main(argv) == 2 and not out.exists()
    assert "its fields are x, y, z" in capsys.readouterr().err
    assert main([*argv, "--fill-intensity", "0"]) == 0
    points = np.fromfile(pcd, np.uint8)  # the header ends at "DATA binary\n"
    body = points[bytes(points).index(b"DATA binary\n") + len(b"DATA binary\n") :]
    xyz = body.view(np.float32).reshape(-1, 3)
    expected = Pipeline.from_dir(model).segment(np.concatenate([xyz, np.zeros((len(xyz), 1),
                                                                np.float32)], 1))  # fmt: skip
    np.testing.assert_array_equal(np.load(out), expected)
