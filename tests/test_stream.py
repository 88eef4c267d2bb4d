"""The sweep buffer (the training merge, fed one sweep at a time) and the streamed pipeline."""

from __future__ import annotations

import json
import math
import threading

import numpy as np
import pytest
from conftest import DATA
from fake_nuscenes import make_dataroot

from pointocc.cli import main
from pointocc.data.nuscenes import NuScenesSource
from pointocc_runtime.pipeline import Pipeline
from pointocc_runtime.preprocess import PointsError
from pointocc_runtime.stream import (
    STAGES,
    SequenceError,
    generated_sequence,
    open_sequence,
    write_sequence,
)
from pointocc_runtime.sweeps import StampedSweep, SweepBuffer, SweepError

SEQ = DATA / "nuscenes_seq"
#: float32 points ~60 m out, moved by float64 transforms: rounding is ~4e-6 m.
POINT_ATOL = 1e-4
#: lags from integer microseconds: exact to float32 rounding of <= 2.5 s (~1.2e-7 s).
LAG_ATOL = 1e-6


def rotation(q) -> np.ndarray:
    """Rotation matrix of a unit quaternion [w, x, y, z], written independently of the code."""
    w, x, y, z = q
    return np.array(
        [
            [w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z],
        ]
    )


def to_global(record: dict, xyz: np.ndarray) -> np.ndarray:
    return xyz @ rotation(record["rotation"]).T + np.asarray(record["translation"])


def from_global(record: dict, xyz: np.ndarray) -> np.ndarray:
    return (xyz - np.asarray(record["translation"])) @ rotation(record["rotation"])


def real_frames() -> list[StampedSweep]:
    if not SEQ.is_dir():
        pytest.skip("../shared/data/nuscenes_seq is absent")
    return list(open_sequence(SEQ))


# ------------------------------------------------------------------------------------------------
# The buffer equals the training reader


@pytest.mark.parametrize("sweeps", [2, 10])
def test_buffer_equals_the_training_reader_on_the_fake_dataroot(tmp_path, sweeps):
    make_dataroot(tmp_path, with_lidarseg=True)
    source = NuScenesSource(tmp_path, "v1.0-mini", None, sweeps=sweeps)
    buffer = SweepBuffer(sweeps)
    merged = {}
    for s in source.scene_sweeps():
        buffer.push(s.points, s.timestamp, s.ego_pose, s.calib)
        if s.key:
            merged[s.name] = buffer.merged()
    assert list(merged) == [f.name for f in source] == ["k0", "k1"]
    for frame in source:
        np.testing.assert_array_equal(merged[frame.name], frame.points)
    # k1 follows prev across k0: with 10 sweeps allowed, the 5 earlier LiDAR sweeps exist
    assert len(buffer) == min(sweeps, 5) + 1


def test_buffer_on_the_real_sequence_matches_an_independent_transform():
    frames = real_frames()
    assert [f.name for f in frames] == [f"frame{i:02d}" for i in range(6)]
    buffer = SweepBuffer(5, max_gap_s=1.0)  # key frames only, 0.5 s apart
    for f in frames:
        buffer.push(f.points, f.timestamp, f.ego_pose, f.calib)
    merged = buffer.merged()
    key = frames[-1]
    np.testing.assert_array_equal(merged[: len(key.points), :4], key.points)
    assert not merged[: len(key.points), 4].any()
    row = len(key.points)
    for f in reversed(frames[:-1]):  # newest first, as nuScenes' prev chain
        pts = f.points[~((np.abs(f.points[:, 0]) < 1) & (np.abs(f.points[:, 1]) < 1))]
        xyz = pts[:, :3].astype(np.float64)
        world = to_global(f.ego_pose, to_global(f.calib, xyz))
        expected = from_global(key.calib, from_global(key.ego_pose, world))
        part = merged[row : row + len(pts)]
        np.testing.assert_allclose(part[:, :3], expected, atol=POINT_ATOL)
        np.testing.assert_array_equal(part[:, 3], pts[:, 3])
        np.testing.assert_allclose(part[:, 4], (key.timestamp - f.timestamp) / 1e6, atol=LAG_ATOL)
        row += len(pts)
    assert row == len(merged)
    # the ego drove ~22 m in 2.5 s: the oldest sweep's points moved by about as much
    assert 15 < np.linalg.norm(merged[-1, :2] - frames[0].points[-1, :2]) < 30


def test_buffer_keeps_only_the_last_sweeps():
    buffer = SweepBuffer(3)
    for s in generated_sequence(12, num_points=50, period=5):
        buffer.push(s.points, s.timestamp, s.ego_pose, s.calib)
    assert len(buffer) == 4
    lags = np.unique(buffer.merged()[:, 4])
    np.testing.assert_allclose(lags, np.float32([0, 0.05, 0.10, 0.15]), atol=LAG_ATOL)


def test_no_sweeps_gives_the_key_sweep_as_pushed():
    s = next(generated_sequence(1, num_points=40))
    buffer = SweepBuffer(0)
    buffer.push(s.points, s.timestamp, s.ego_pose, s.calib)
    np.testing.assert_array_equal(buffer.merged(), s.points)  # ring column kept


# ------------------------------------------------------------------------------------------------
# Bad sweeps: refused, the buffer unchanged


def _two_sweeps():
    first, second = list(generated_sequence(2, num_points=40))
    buffer = SweepBuffer(4)
    buffer.push(first.points, first.timestamp, first.ego_pose, first.calib)
    buffer.push(second.points, second.timestamp, second.ego_pose, second.calib)
    return buffer, second


@pytest.mark.parametrize(
    "change, message",
    [
        (dict(timestamp=None), "timestamp is missing"),
        (dict(timestamp=1.5e15), "integer microseconds"),
        ("same-time", "not after the newest"),
        ("earlier", "not after the newest"),
        (dict(ego_pose={"translation": [0, 0, 0], "rotation": [2, 0, 0, 0]}), "unit quaternion"),
        (dict(ego_pose={"translation": [0, 0, math.nan], "rotation": [1, 0, 0, 0]}), "finite"),
        (dict(calib={"rotation": [1, 0, 0, 0]}), "translation"),
        (dict(ego_pose=np.diag([2.0, 2.0, 2.0, 1.0])), "not a rotation"),
        (dict(ego_pose=np.diag([1.0, 1.0, -1.0, 1.0])), "not a rotation"),
        (dict(calib=np.eye(4) + np.eye(4, k=-3)), "last row"),
        (dict(points=np.zeros((5, 3), np.float32)), "points must be float"),
    ],
)
def test_a_bad_sweep_is_refused_and_the_buffer_is_unchanged(change, message):
    buffer, last = _two_sweeps()
    before = buffer.merged()
    sweep = dict(
        points=last.points, timestamp=last.timestamp + 50_000, ego_pose=last.ego_pose,
        calib=last.calib,
    )  # fmt: skip
    if change == "same-time":
        sweep["timestamp"] = last.timestamp
    elif change == "earlier":
        sweep["timestamp"] = last.timestamp - 1
    else:
        sweep.update(change)
    with pytest.raises(SweepError, match=message):
        buffer.push(**sweep)
    assert len(buffer) == 2 and buffer.key_timestamp == last.timestamp
    np.testing.assert_array_equal(buffer.merged(), before)


def test_a_gap_longer_than_the_buffer_restarts_it_or_is_refused():
    buffer, last = _two_sweeps()
    late = last.timestamp + 500_001  # 0.500001 s > max_gap_s = 0.5
    buffer.push(last.points, late, last.ego_pose, last.calib)
    assert len(buffer) == 1 and buffer.restarts == 1
    merged = buffer.merged()
    assert len(merged) == len(last.points) and not merged[:, 4].any()  # nothing merged across it
    buffer.push(last.points, late + 500_000, last.ego_pose, last.calib)  # exactly 0.5 s: kept
    assert len(buffer) == 2 and buffer.restarts == 1

    strict = SweepBuffer(4, on_gap="error")
    strict.push(last.points, last.timestamp, last.ego_pose, last.calib)
    with pytest.raises(SweepError, match="max_gap_s"):
        strict.push(last.points, late, last.ego_pose, last.calib)
    assert len(strict) == 1 and strict.key_timestamp == last.timestamp


# ------------------------------------------------------------------------------------------------
# Sequence folders


def test_a_written_sequence_reads_back(tmp_path):
    sweeps = list(generated_sequence(4, every=2, num_points=30))
    seq = open_sequence(write_sequence(tmp_path / "seq", sweeps))
    assert len(seq) == 4 and seq.keys == 2
    for a, b in zip(seq, sweeps):
        np.testing.assert_array_equal(a.points, b.points)
        assert (a.timestamp, a.key, a.ego_pose, a.calib) == (
            b.timestamp,
            b.key,
            b.ego_pose,
            b.calib,
        )


def test_a_sequence_without_poses_is_refused(tmp_path):
    (tmp_path / "poses.json").write_text(json.dumps({"sweeps": [{"file": "a.bin"}]}))
    with pytest.raises(SequenceError, match="lacks"):
        open_sequence(tmp_path)
    (tmp_path / "poses.json").unlink()
    with pytest.raises(SequenceError, match="neither poses.json"):
        open_sequence(tmp_path)


# ------------------------------------------------------------------------------------------------
# The stream: the same labels as one call per frame, overlapped or not


def _expected(pipeline: Pipeline, sweeps: list[StampedSweep], n: int) -> list[np.ndarray]:
    buffer, out = SweepBuffer(n), []
    for s in sweeps:
        buffer.push(s.points, s.timestamp, s.ego_pose, s.calib)
        if s.key:
            cloud = buffer.merged()
            seg = pipeline.config.task == "seg"
            out.append(pipeline.segment(cloud) if seg else pipeline.occupancy(cloud))
    return out


@pytest.mark.parametrize("name, n", [("nano-occ", 10), ("nano-seg", 0)])
def test_stream_labels_equal_one_call_per_frame(exported, name, n):
    pipeline = Pipeline.from_dir(exported(name)[0])
    sweeps = list(generated_sequence(8, every=2, num_points=3000, period=3))
    expected = _expected(pipeline, sweeps, n)
    assert len(expected) == 4
    for overlap in (True, False):
        frames = []
        report = pipeline.stream(sweeps, overlap=overlap, on_frame=frames.append)
        assert [f.name for f in frames] == ["000001", "000003", "000005", "000007"]
        for f, labels in zip(frames, expected):
            assert f.labels.dtype == np.uint8
            np.testing.assert_array_equal(f.labels, labels)
        assert report.frames == 4 and report.warmup == 1 and report.fps > 0
        stages = [s for s in STAGES if name == "nano-occ" or s != "upsample"]
        assert list(report.percentiles) == [*stages, "latency"]
        for p in report.percentiles.values():
            assert 0 <= p["p50"] <= p["p90"] <= p["p99"]
    # with earlier sweeps, the buffer fills: 1 earlier sweep at the first key frame, 3 at the next
    sizes = [f.num_points for f in frames]
    assert sizes[0] < sizes[1] < sizes[2] if n else sizes == [3000] * 4


def test_a_bad_sweep_in_an_overlapped_stream_stops_it(exported):
    pipeline = Pipeline.from_dir(exported("nano-seg")[0])
    sweeps = list(generated_sequence(3, num_points=500))
    sweeps.append(sweeps[1])  # back in time
    threads = threading.active_count()
    frames = []
    with pytest.raises(SweepError, match="not after the newest"):
        pipeline.stream(sweeps, on_frame=frames.append)
    assert threading.active_count() == threads
    assert len(frames) == 3


# ------------------------------------------------------------------------------------------------
# The command


def test_stream_command_writes_per_frame_labels(exported, tmp_path, capsys):
    model = exported("nano-occ")[0]
    sweeps = list(generated_sequence(6, every=3, num_points=2000, period=4))
    seq = write_sequence(tmp_path / "seq", sweeps)
    out = tmp_path / "out"
    code = main(["stream", "--model", str(model), "--sequence", str(seq), "--out", str(out),
                 "--json", "--threads", "1"])  # fmt: skip
    assert code == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["frames"] == 2 and doc["overlap"] is True and doc["buffer_restarts"] == 0
    assert set(doc["ms"]["latency"]) == {"p50", "p90", "p99"}
    expected = _expected(Pipeline.from_dir(model, threads=1), sweeps, 10)
    for name, labels in zip(["000002", "000005"], expected):
        np.testing.assert_array_equal(np.load(out / f"{name}.npy"), labels)

    code = main(["stream", "--model", str(model), "--sequence", str(seq), "--sequential"])
    text = capsys.readouterr().out
    assert code == 0 and "sequential" in text and "p99" in text
    assert any(line.startswith("backbone") for line in text.splitlines())


def test_stream_command_on_the_shared_sequence(exported, tmp_path, capsys):
    frames = real_frames()
    model = exported("nano-seg")[0]
    code = main(["stream", "--model", str(model), "--sequence", str(SEQ), "--out", str(tmp_path)])
    assert code == 0 and "6 frames" in capsys.readouterr().out
    pipeline = Pipeline.from_dir(model)
    for f in frames[:2]:
        written = np.fromfile(tmp_path / f"{f.name}.bin", np.uint8)
        np.testing.assert_array_equal(written, pipeline.segment(f.points))


def test_stream_command_refuses_a_bad_sequence(exported, tmp_path, capsys):
    model = exported("nano-seg")[0]
    code = main(["stream", "--model", str(model), "--sequence", str(tmp_path)])
    assert code == 2 and "neither poses.json" in capsys.readouterr().err


def test_stream_drops_invalid_points_as_one_pipeline_call_does(exported):
    """With drop_invalid the stream gives the dropped points label 0 and every other label as
    `segment` on the same cloud; without it, the sweep holding them stops the stream."""
    import dataclasses

    model = exported("nano-seg")[0]
    sweeps = list(generated_sequence(4, every=2, num_points=3000, period=3))
    bad = sweeps[1].points.copy()
    bad[7, 0] = 1e30  # a point 10^30 m away in a key sweep
    sweeps[1] = dataclasses.replace(sweeps[1], points=bad)
    pipeline = Pipeline.from_dir(model, drop_invalid=True)
    expected = _expected(pipeline, sweeps, 0)
    assert expected[0][7] == 0 and (np.delete(expected[0], 7) >= 1).all()
    for overlap in (True, False):
        frames = []
        pipeline.stream(sweeps, sweeps_per_frame=0, overlap=overlap, on_frame=frames.append)
        for f, labels in zip(frames, expected, strict=True):
            np.testing.assert_array_equal(f.labels, labels)
    with pytest.raises(PointsError, match="beyond 1000 m"):
        Pipeline.from_dir(model).stream(sweeps, sweeps_per_frame=0, overlap=False)
