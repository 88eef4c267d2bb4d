"""The nuScenes reader against the official nuscenes-devkit, on the fake dataroot.

Run where the devkit is installed (it pins numpy < 2, so `.ci/run` gives it its own
environment): python tests/devkit_crosscheck.py. Checks, exactly or to float32 rounding:
- `NuScenesSource(devkit=True)` (tables from the devkit's NuScenes object) gives the same frames
  as the json reader: points, merged sweeps, lidarseg labels, panoptic labels and instances;
- the merged sweeps equal the devkit's own LidarPointCloud.from_file_multisweep (same points in
  the key frame's LiDAR frame, same time lags; the devkit also drops the key frame's points
  within 1 m, which the reader keeps because the labels are per key-frame point);
- the 16-class labels equal the devkit's lidarseg index -> name mapping followed by the
  challenge name table; the panoptic semantics equal the devkit's panoptic_to_lidarseg;
- the runtime's `SweepBuffer`, fed a scene's sweeps one at a time, gives at each key frame the
  reader's merged cloud bit for bit and the devkit's to the same tolerances, on the fake
  dataroot and (where ../shared/data/nuscenes_seq exists) on 6 real consecutive key frames
  written as a devkit dataroot.
"""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path

import numpy as np
from fake_nuscenes import UNUSED_TABLES, make_dataroot
from nuscenes.nuscenes import NuScenes
from nuscenes.utils.data_classes import LidarPointCloud
from nuscenes.utils.data_io import panoptic_to_lidarseg

from pointocc.data.nuscenes import GENERAL_TO_16, NuScenesSource, remove_close
from pointocc_runtime.stream import open_sequence
from pointocc_runtime.sweeps import SweepBuffer

SWEEPS = 2
#: float32 points moved by float64 (devkit) and float32-product (reader) transforms, |x| <= 60 m.
ATOL = 1e-4


def check(root: Path) -> int:
    fake = make_dataroot(root, with_lidarseg=True, with_panoptic=True)
    nusc = NuScenes(version="v1.0-mini", dataroot=str(root), verbose=False)
    checked = 0
    for panoptic in (False, True):
        ours = NuScenesSource(root, "v1.0-mini", None, sweeps=SWEEPS, panoptic=panoptic)
        dev = NuScenesSource(root, "v1.0-mini", None, sweeps=SWEEPS, panoptic=panoptic, devkit=True)
        assert len(ours) == len(dev) == len(nusc.sample) == 2
        for a, b in zip(ours, dev):
            assert a.name == b.name
            assert np.array_equal(a.points, b.points), a.name
            assert np.array_equal(a.point_labels, b.point_labels), a.name
            if panoptic:
                assert np.array_equal(a.point_instances, b.point_instances), a.name
            checked += 1

    frames = NuScenesSource(root, "v1.0-mini", None, sweeps=SWEEPS, panoptic=True)
    for frame, sample in zip(frames, nusc.sample):
        token = sample["data"]["LIDAR_TOP"]
        assert frame.name == token
        n_key = len(fake["points"][token])
        pc, times = LidarPointCloud.from_file_multisweep(
            nusc, sample, "LIDAR_TOP", "LIDAR_TOP", nsweeps=SWEEPS + 1, min_distance=1.0
        )
        n_key_dev = len(remove_close(fake["points"][token]))
        sweeps_dev = pc.points.T[n_key_dev:]  # (M, 4) x, y, z, intensity
        lags_dev = times[0, n_key_dev:]
        sweeps_ours = frame.points[n_key:]
        assert sweeps_ours.shape == (len(sweeps_dev), 5), (sweeps_ours.shape, sweeps_dev.shape)
        np.testing.assert_allclose(sweeps_ours[:, :3], sweeps_dev[:, :3], atol=ATOL)
        np.testing.assert_array_equal(sweeps_ours[:, 3], sweeps_dev[:, 3])
        # the devkit subtracts seconds since 1970 (~1.5e9) in float64: ~2e-7 s of rounding; the
        # reader subtracts the integer microseconds first
        np.testing.assert_allclose(sweeps_ours[:, 4], lags_dev, atol=1e-6)
        kept = pc.points.T[:n_key_dev, :3]
        np.testing.assert_allclose(kept, remove_close(frame.points[:n_key])[:, :3], atol=ATOL)

        lidarseg = nusc.get("lidarseg", token)
        general = np.fromfile(root / lidarseg["filename"], np.uint8)
        names = [nusc.lidarseg_idx2name_mapping[int(g)] for g in general]
        expected = np.array([GENERAL_TO_16[n] for n in names], np.uint8)
        plain = NuScenesSource(root, "v1.0-mini", None, sweeps=0, devkit=True)
        assert np.array_equal(
            plain[list(frames.items).index((token, sample["scene_token"]))].point_labels, expected
        )
        panoptic_rec = next(r for r in nusc.panoptic if r["sample_data_token"] == token)
        data = np.load(root / panoptic_rec["filename"])["data"]
        semantic = panoptic_to_lidarseg(data)
        expected = np.array(
            [GENERAL_TO_16[nusc.lidarseg_idx2name_mapping[int(g)]] for g in semantic], np.uint8
        )
        assert np.array_equal(frame.point_labels[:n_key], expected)
        assert np.array_equal(frame.point_instances[:n_key], data % 1000)
        assert not frame.point_instances[n_key:].any() and not frame.point_labels[n_key:].any()
        checked += 1
    return checked


REAL_SEQUENCE = Path(__file__).resolve().parents[2] / "shared" / "data" / "nuscenes_seq"


def assert_devkit_sweeps(nusc, sample, merged: np.ndarray, n_key: int, nsweeps: int) -> None:
    """The rows after the key frame's equal the devkit's multi-sweep cloud after its key rows."""
    pc, times = LidarPointCloud.from_file_multisweep(
        nusc, sample, "LIDAR_TOP", "LIDAR_TOP", nsweeps=nsweeps, min_distance=1.0
    )
    n_key_dev = len(remove_close(merged[:n_key]))
    sweeps_dev = pc.points.T[n_key_dev:]
    assert merged[n_key:].shape == (len(sweeps_dev), 5), (merged.shape, sweeps_dev.shape)
    np.testing.assert_allclose(merged[n_key:, :3], sweeps_dev[:, :3], atol=ATOL)
    np.testing.assert_array_equal(merged[n_key:, 3], sweeps_dev[:, 3])
    np.testing.assert_allclose(merged[n_key:, 4], times[0, n_key_dev:], atol=1e-6)


def check_buffer(root: Path, nsweeps: int, max_gap_s: float = 0.5) -> int:
    """Stream the first scene of `root` through a SweepBuffer; compare every key frame."""
    nusc = NuScenes(version="v1.0-mini", dataroot=str(root), verbose=False)
    frames = NuScenesSource(root, "v1.0-mini", None, sweeps=nsweeps)
    by_name = {f.name: f for f in frames}
    buffer, checked = SweepBuffer(nsweeps, max_gap_s=max_gap_s), 0
    for s in frames.scene_sweeps():
        buffer.push(s.points, s.timestamp, s.ego_pose, s.calib)
        if not s.key:
            continue
        merged = buffer.merged()
        assert np.array_equal(merged, by_name[s.name].points), s.name
        sample = nusc.get("sample", nusc.get("sample_data", s.name)["sample_token"])
        assert_devkit_sweeps(nusc, sample, merged, len(s.points), nsweeps + 1)
        checked += 1
    assert checked == len(frames) and buffer.restarts == 0
    return checked


def sequence_dataroot(root: Path, sequence: Path) -> None:
    """A devkit dataroot of one scene whose samples are a sequence folder's key frames."""
    tables = root / "v1.0-mini"
    tables.mkdir(parents=True)
    frames = list(open_sequence(sequence))
    calib = dict(frames[0].calib, token="cs_lidar", sensor_token="sensor_lidar")
    write = {name: [] for name in UNUSED_TABLES}
    write.update(
        scene=[dict(token="scene0", log_token="log0", nbr_samples=len(frames), name="seq",
                    first_sample_token="s0", last_sample_token=f"s{len(frames) - 1}",
                    description="")],  # fmt: skip
        sample=[], sample_data=[], ego_pose=[], calibrated_sensor=[calib],
        sensor=[{"token": "sensor_lidar", "channel": "LIDAR_TOP", "modality": "lidar"}],
        category=[], log=[{"token": "log0", "logfile": "", "vehicle": "", "location": "x"}],
        map=[{"token": "map0", "log_tokens": ["log0"], "category": "", "filename": "m.png"}],
    )  # fmt: skip
    (root / "m.png").write_bytes(b"")
    n = len(frames)
    for i, f in enumerate(frames):
        assert f.calib["translation"] == calib["translation"], "one LiDAR calibration expected"
        filename = f"samples/LIDAR_TOP/{f.name}.pcd.bin"
        (root / filename).parent.mkdir(parents=True, exist_ok=True)
        np.c_[f.points[:, :4], np.zeros(len(f.points))].astype(np.float32).tofile(root / filename)
        link = dict(prev=f"sd{i - 1}" if i else "", next=f"sd{i + 1}" if i + 1 < n else "")
        write["sample_data"].append(
            dict(token=f"sd{i}", sample_token=f"s{i}", ego_pose_token=f"ep{i}",
                 calibrated_sensor_token="cs_lidar", timestamp=f.timestamp, fileformat="pcd",
                 is_key_frame=True, height=0, width=0, filename=filename, **link)
        )  # fmt: skip
        write["sample"].append(
            dict(token=f"s{i}", timestamp=f.timestamp, scene_token="scene0",
                 prev=f"s{i - 1}" if i else "", next=f"s{i + 1}" if i + 1 < n else "")
        )  # fmt: skip
        pose = {k: f.ego_pose[k] for k in ("translation", "rotation")}
        write["ego_pose"].append(dict(pose, token=f"ep{i}", timestamp=f.timestamp))
    for name, records in write.items():
        (tables / f"{name}.json").write_text(json.dumps(records))


def main() -> int:
    with tempfile.TemporaryDirectory() as tmp:
        n = check(Path(tmp))
    for nsweeps in (2, 10):
        with tempfile.TemporaryDirectory() as tmp:
            make_dataroot(Path(tmp))
            n += check_buffer(Path(tmp), nsweeps)
    if REAL_SEQUENCE.is_dir():
        with tempfile.TemporaryDirectory() as tmp:
            sequence_dataroot(Path(tmp), REAL_SEQUENCE)
            n += check_buffer(Path(tmp), 5, max_gap_s=1.0)  # key frames 0.5 s apart
    else:
        print(f"{REAL_SEQUENCE} is absent: the real-sequence check is skipped")
    print(f"nuscenes-devkit cross-check: {n} checks passed")
    return 0


if __name__ == "__main__":
    sys.exit(main())
