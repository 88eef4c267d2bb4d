"""pointocc_runtime.recording.mcap_out, writing: atomically (an exception or a refusal leaves no
file and no temporary one; an existing target keeps its bytes), and the refusal of every bad
record, each with a message naming what was expected (reading back: test_mcap_out.py).

A normalised quaternion is the only computed float, with its tolerance named where it is checked.
"""

from __future__ import annotations

import gc
import math
import os

import numpy as np
import pytest

pytest.importorskip("mcap")
pytest.importorskip("mcap_ros2")
pytest.importorskip("rosbags")


from mcap_files import (  # noqa: E402
    NAMES,
    POINTS_TOPIC,
    decoded,
    summary,
    writer,
)

from pointocc_runtime.recording.tf import Transform  # noqa: E402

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
