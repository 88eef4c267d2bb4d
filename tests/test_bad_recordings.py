"""The bad-input corpus for recordings: broken bags, MCAP files and PointCloud2 layouts through
`pointocc stream --bag REC --out-mcap OUT`, each a one-line error (exit code 2, no traceback, a
message naming what was expected and what was found) and nothing written."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from outcomes import Error, assert_outcome, run_cli


def write_bytes(tmp: Path, name: str, data: bytes) -> str:
    (tmp / name).write_bytes(data)
    return str(tmp / name)


def bag(tmp: Path, storage: str = "ros1", frames: int = 2, **options) -> str:
    """A recording of generated clouds (tests/recordings.py), broken as `options` say."""
    from recordings import generated_frames, write_recording

    path = write_recording(tmp / "rec", generated_frames(frames, num_points=600), "velodyne",
                           storage=storage, **options)  # fmt: skip
    return str(path)


def cut(path: str, storage: str) -> str:
    """The recording with its (first) data file cut to half its bytes."""
    p = Path(path)
    data_file = (
        p if p.is_file() else next(p.glob("*.db3" if storage == "ros2-sqlite3" else "*.mcap"))
    )
    data = data_file.read_bytes()
    data_file.write_bytes(data[: len(data) // 2])
    return path


def edit(**changes) -> Callable[[dict], dict]:
    """A layout mutation: replace keys of the cloud dict; a fields change is a function."""

    def mutate(cloud: dict) -> dict:
        out = dict(cloud)
        for key, value in changes.items():
            out[key] = value(cloud[key]) if callable(value) else value
        return out

    return mutate


def rename(old: str, new: str):
    return lambda fields: [(new if f[0] == old else f[0], *f[1:]) for f in fields]


def field_change(name: str, index: int, value):
    return lambda fields: [
        (*f[:index], value, *f[index + 1 :]) if f[0] == name else f for f in fields
    ]


# (name, maker(tmp) -> argv after `stream --model M`, expect); every case also gives --out-mcap
RECORDING_CASES = [
    ("missing recording", lambda t: ["--bag", str(t / "none.bag")], Error("no recording at")),
    ("empty .bag", lambda t: ["--bag", write_bytes(t, "a.bag", b"")], Error("seems to be empty")),
    ("empty .mcap", lambda t: ["--bag", write_bytes(t, "a.mcap", b"")],
     Error("seems to be empty")),
    ("text named .bag", lambda t: ["--bag", write_bytes(t, "a.bag", b"x y z\n" * 100)],
     Error("magic is invalid")),
    ("unknown extension", lambda t: ["--bag", write_bytes(t, "a.rec", b"\0" * 64)],
     Error("cannot tell what recording a.rec is")),
    ("folder that is no bag", lambda t: ["--bag", str(t)], Error("without metadata.yaml")),
    ("truncated ROS 1 bag", lambda t: ["--bag", cut(bag(t, "ros1"), "ros1")],
     Error("cannot read the recording .*damaged")),
    ("truncated ROS 2 sqlite3 bag",
     lambda t: ["--bag", cut(bag(t, "ros2-sqlite3"), "ros2-sqlite3")], Error("malformed")),
    ("truncated MCAP", lambda t: ["--bag", cut(bag(t, "mcap"), "mcap")],
     Error("end magic is invalid.*mcap recover")),
    ("no PointCloud2 topic", lambda t: ["--bag", bag(t, topic=[])],
     Error("no sensor_msgs/msg/PointCloud2 topic; its topics are /status")),
    ("unknown --topic", lambda t: ["--bag", bag(t), "--topic", "/nope"],
     Error("no topic /nope; its topics are /lidar/points \\(sensor_msgs/msg/PointCloud2, 2\\)")),
    ("--topic of another type", lambda t: ["--bag", bag(t), "--topic", "/status"],
     Error("/status in .* holds std_msgs/msg/String")),
    ("two cloud topics", lambda t: ["--bag", bag(t, topic=["/a", "/b"])],
     Error("2 point cloud topics \\(/a, /b\\); pick one with --topic")),
    ("no x field", lambda t: ["--bag", bag(t, mutate=edit(fields=rename("x", "u")))],
     Error("has no x field; its fields are u, y, z, intensity, ring, time")),
    ("point_step smaller than its fields",
     lambda t: ["--bag", bag(t, mutate=edit(point_step=16))],
     Error("field 'ring' .* ends at byte 18, past point_step = 16")),
    ("x of count 3", lambda t: ["--bag", bag(t, mutate=edit(fields=field_change("x", 3, 3)))],
     Error("field 'x' has count 3")),
    ("unknown datatype",
     lambda t: ["--bag", bag(t, mutate=edit(fields=field_change("ring", 2, 9)))],
     Error("field 'ring' has datatype 9")),
    ("row_step below width x point_step",
     lambda t: ["--bag", bag(t, mutate=edit(row_step=lambda r: r - 1))],
     Error("row_step = .* is less than width x point_step")),
    ("data shorter than the rows", lambda t: ["--bag", bag(t, mutate=edit(data=lambda d: d[:-5]))],
     Error("the data is truncated")),
    ("all-NaN cloud",
     lambda t: ["--bag", bag(t, mutate=edit(data=lambda d: np.full_like(d, 0xFF)))],
     Error("none is finite")),
    ("no intensity field",
     lambda t: ["--bag", bag(t, mutate=edit(fields=rename("intensity", "reflect")))],
     Error("no intensity field .* its fields are x, y, z, reflect, ring, time.*--fill-intensity")),
    ("--intensity-field that is absent", lambda t: ["--bag", bag(t), "--intensity-field", "r"],
     Error("no field 'r' to read as intensity")),
    ("--intensity-scale 0", lambda t: ["--bag", bag(t), "--intensity-scale", "0"],
     Error("intensity_scale must be a finite number > 0")),
    ("/tf without the cloud's frame", lambda t: ["--bag", bag(t, tf_child="velodyne")],
     Error("have no frame 'lidar_top' \\(the cloud's frame\\); they know base_link, velodyne")),
    ("a cloud after the last pose", lambda t: ["--bag", bag(t, tf_frames=1)],
     Error("cloud 1 on /lidar/points .*never extrapolated")),
    ("--fixed-frame off the chain", lambda t: ["--bag", bag(t), "--fixed-frame", "map"],
     Error("'map' is not above the cloud's frame")),
    ("merging a recording without poses",
     lambda t: ["--bag", bag(t, tf=False), "--sweeps", "2"],
     Error("holds no poses .*--odom.*--sweeps 0")),
    ("--out-mcap without --bag", lambda t: ["--sequence", "generated:2"],
     Error("--out-mcap writes the results of a recording: give it with --bag")),
]  # fmt: skip


@pytest.mark.parametrize("name,make,expect", RECORDING_CASES, ids=[c[0] for c in RECORDING_CASES])
def test_recordings(name, make, expect, exported, tmp_path, capsys):
    pytest.importorskip("rosbags")
    model, _ = exported("nano-seg")
    out = tmp_path / "out"
    out.mkdir()
    argv = ["stream", "--model", str(model), *make(tmp_path), "--out-mcap", str(out / "r.mcap")]
    code, err = run_cli(argv, capsys)
    assert_outcome(expect, code, err, tmp_path)
    assert list(out.iterdir()) == []  # no results file, no temporary one


def test_out_mcap_needs_an_mcap_name(exported, tmp_path, capsys):
    model, _ = exported("nano-seg")
    code, err = run_cli(["stream", "--model", str(model), "--bag", str(tmp_path / "a.bag"),
                         "--out-mcap", str(tmp_path / "r.txt")], capsys)  # fmt: skip
    assert_outcome(Error("--out-mcap r.txt: use a .mcap file name"), code, err, tmp_path)
