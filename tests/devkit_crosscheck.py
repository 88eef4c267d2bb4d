"""The nuScenes reader against the official nuscenes-devkit, on the fake dataroot.

Run where the devkit is installed (it pins numpy < 2, so `.ci/run` gives it its own
environment): python tests/devkit_crosscheck.py. Checks, exactly or to float32 rounding:
- `NuScenesSource(devkit=True)` (tables from the devkit's NuScenes object) gives the same frames
  as the json reader: points, merged sweeps, lidarseg labels, panoptic labels and instances;
- the merged sweeps equal the devkit's own LidarPointCloud.from_file_multisweep (same points in
  the key frame's LiDAR frame, same time lags; the devkit also drops the key frame's points
  within 1 m, which the reader keeps because the labels are per key-frame point);
- the 16-class labels equal the devkit's lidarseg index -> name mapping followed by the
  challenge name table; the panoptic semantics equal the devkit's panoptic_to_lidarseg.
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import numpy as np
from fake_nuscenes import make_dataroot
from nuscenes.nuscenes import NuScenes
from nuscenes.utils.data_classes import LidarPointCloud
from nuscenes.utils.data_io import panoptic_to_lidarseg

from pointocc.data.nuscenes import GENERAL_TO_16, NuScenesSource, remove_close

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


def main() -> int:
    with tempfile.TemporaryDirectory() as tmp:
        n = check(Path(tmp))
    print(f"nuscenes-devkit cross-check: {n} checks passed")
    return 0


if __name__ == "__main__":
    sys.exit(main())
