"""Dataset readers: nuScenes (helpers + a fake table dataroot) and SemanticKITTI (Occ3D:
test_occ3d.py; OpenOccupancy on other grids: test_openoccupancy.py)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from conftest import shared_file as shared
from fake_nuscenes import LIDAR_CALIB, make_dataroot, quat
from reference_geometry import apply, matrix_from_record

from pointocc.data.nuscenes import (
    NUSCENES_GENERAL_CLASSES,
    OFFICIAL_GENERAL_TO_16,
    OPENOCCUPANCY_SIZE,
    NuScenesSource,
    Sweep,
    lidarseg_16_from_general,
    merge_sweeps,
    openoccupancy_dense,
    panoptic_semantic,
    transform_sweep,
)
from pointocc.data.semantickitti import (
    LEARNING_MAP,
    SEMANTICKITTI19_CLASSES,
    SemanticKittiSource,
    read_labels,
    read_scan,
)
from pointocc.data.sources import SourceError, open_source
from pointocc_runtime.config import get_config

# ------------------------------------------------------------------------------------------------
# nuScenes helpers


def test_lidarseg_mapping_by_name_matches_official_table():
    general = np.arange(32, dtype=np.uint8)
    by_name = lidarseg_16_from_general(general, list(NUSCENES_GENERAL_CLASSES))
    assert by_name.dtype == np.uint8
    assert by_name.tolist() == list(OFFICIAL_GENERAL_TO_16)
    assert lidarseg_16_from_general(general).tolist() == list(OFFICIAL_GENERAL_TO_16)


def test_lidarseg_mapping_follows_category_json_indices(tmp_path):
    # Indices permuted: the mapping must follow the names, not the positions.
    perm = np.random.default_rng(0).permutation(32)
    records = [
        {"token": f"c{i}", "name": n, "description": "", "index": int(perm[i])}
        for i, n in enumerate(NUSCENES_GENERAL_CLASSES)
    ]
    path = tmp_path / "category.json"
    path.write_text(json.dumps(records))
    index = {r["name"]: r["index"] for r in records}
    names = ["vehicle.car", "static.vegetation", "noise", "flat.driveable_surface"]
    labels = np.array([index[n] for n in names], np.uint8)
    assert lidarseg_16_from_general(labels, path).tolist() == [4, 16, 0, 11]
    assert lidarseg_16_from_general(labels, records).tolist() == [4, 16, 0, 11]
    with pytest.raises(ValueError, match="unknown nuScenes general classes"):
        lidarseg_16_from_general(labels, ["vehicle.car", "vehicle.spaceship"])
    with pytest.raises(ValueError, match="general class indices 0..1"):
        lidarseg_16_from_general(np.array([5]), ["vehicle.car", "noise"])


def test_lidarseg_tiny_real_labels():
    label_file = shared("nuscenes_lidarseg_tiny", "*_lidarseg.bin")
    points_file = shared("nuscenes_lidarseg_tiny", "*.pcd.bin")
    general = np.fromfile(label_file, np.uint8)
    points = np.fromfile(points_file, np.float32).reshape(-1, 5)
    assert general.shape == (len(points),) == (40,)
    mapped = lidarseg_16_from_general(general, list(NUSCENES_GENERAL_CLASSES))
    # Hand-written expectations for the general classes present in this slice.
    expected = {24: 11, 28: 15, 31: 0, 17: 4, 27: 14, 30: 16}
    assert set(np.unique(general).tolist()) <= set(expected)
    assert mapped.tolist() == [expected[g] for g in general.tolist()]
    assert np.array_equal(mapped, lidarseg_16_from_general(general))


def test_panoptic_semantic(tmp_path):
    data = np.array([17 * 1000 + 3, 24 * 1000, 0, 30 * 1000 + 999], np.uint16)
    np.savez(tmp_path / "p_panoptic.npz", data=data)
    sem = panoptic_semantic(tmp_path / "p_panoptic.npz")
    assert sem.dtype == np.uint8 and sem.tolist() == [17, 24, 0, 30]
    assert panoptic_semantic({"data": data}).tolist() == [17, 24, 0, 30]
    assert lidarseg_16_from_general(sem).tolist() == [4, 11, 0, 16]
    np.savez(tmp_path / "bad.npz", other=data)
    with pytest.raises(ValueError, match="key 'data'"):
        panoptic_semantic(tmp_path / "bad.npz")


def test_openoccupancy_dense_majority_noise_and_axes():
    rows = np.array(
        [
            [3, 2, 1, 4],  # z, y, x, cls: voxel x=1, y=2, z=3
            [3, 2, 1, 4],
            [3, 2, 1, 9],  # 4 wins 2:1
            [0, 0, 5, 7],
            [0, 0, 5, 2],  # tie 1:1 -> smallest class 2
            [1, 6, 0, 0],  # noise -> 255
            [2, 0, 0, 11],
            [2, 0, 0, 0],  # tie between noise and 11 -> class 0 (smallest) -> 255
        ]
    )
    occ = openoccupancy_dense(rows, size=(8, 7, 4))
    assert occ.shape == (8, 7, 4) and occ.dtype == np.uint8
    assert occ[1, 2, 3] == 4
    assert occ[5, 0, 0] == 2
    assert occ[0, 6, 1] == 255
    assert occ[0, 0, 2] == 255
    assert np.count_nonzero(occ) == 4
    assert openoccupancy_dense(np.zeros((0, 4), int), (2, 2, 2)).sum() == 0
    with pytest.raises(ValueError, match="x indices must be in 0..7"):
        openoccupancy_dense(np.array([[0, 0, 8, 1]]), size=(8, 7, 4))
    with pytest.raises(ValueError, match=r"\[N, 4\]"):
        openoccupancy_dense(np.zeros((3, 3), int))


def test_openoccupancy_default_size():
    occ = openoccupancy_dense(np.array([[39, 511, 0, 16]]))
    assert occ.shape == (512, 512, 40) and occ[0, 511, 39] == 16


def test_transform_sweep_matches_matrix_product_on_real_poses():
    key_meta = json.loads(shared("nuscenes_seq", "frame00_meta.json").read_text())
    sweep_meta = json.loads(shared("nuscenes_seq", "frame01_meta.json").read_text())
    points_file = shared("nuscenes_seq", "frame01_points.bin")
    points = np.fromfile(points_file, np.float32).reshape(-1, 4)[::50]
    kc, kp = key_meta["lidar_calibrated_sensor"], key_meta["ego_pose"]
    sc, sp = sweep_meta["lidar_calibrated_sensor"], sweep_meta["ego_pose"]
    m = (
        np.linalg.inv(matrix_from_record(kc))
        @ np.linalg.inv(matrix_from_record(kp))
        @ matrix_from_record(sp)
        @ matrix_from_record(sc)
    )
    out = transform_sweep(points, sc, sp, kp, kc)
    assert out.dtype == np.float32 and out.shape == points.shape
    np.testing.assert_allclose(out[:, :3], apply(m, points[:, :3]), atol=2e-3)
    np.testing.assert_array_equal(out[:, 3], points[:, 3])
    # The ego moved about 5 m between the two key frames: the points moved by as much.
    shift = np.linalg.norm(out[:, :2] - points[:, :2], axis=1).mean()
    assert 3.0 < shift < 8.0


def test_merge_sweeps_drops_close_sweep_points_and_adds_lags():
    key_calib = {"translation": [1.0, 0.0, 1.8], "rotation": quat([0, 0, 1], -math.pi / 2)}
    key_pose = {"translation": [100.0, 50.0, 0.0], "rotation": quat([0, 0, 1], 0.3)}
    sweep_pose = {"translation": [99.0, 49.5, 0.1], "rotation": quat([0.1, 0, 1], 0.25)}
    key = np.array([[0.2, 0.1, 0.0, 5.0, 3.0], [10.0, 0.0, 1.0, 7.0, 4.0]], np.float32)
    sweep_pts = np.array(
        [[0.5, -0.9, 3.0, 1.0, 9.0], [0.5, 1.2, 0.0, 2.0, 9.0], [-20.0, 3.0, -1.0, 3.0, 9.0]],
        np.float32,
    )
    merged = merge_sweeps(
        key, [Sweep(sweep_pts, 0.05, key_calib, sweep_pose)], key_calib=key_calib, key_pose=key_pose
    )
    assert merged.shape == (4, 5) and merged.dtype == np.float32
    np.testing.assert_array_equal(merged[:2, :4], key[:, :4])  # key points all kept
    np.testing.assert_array_equal(merged[:, 4], np.float32([0, 0, 0.05, 0.05]))
    np.testing.assert_array_equal(merged[2:, 3], [2.0, 3.0])  # the close point was dropped
    m = (
        np.linalg.inv(matrix_from_record(key_calib))
        @ np.linalg.inv(matrix_from_record(key_pose))
        @ matrix_from_record(sweep_pose)
        @ matrix_from_record(key_calib)
    )
    np.testing.assert_allclose(merged[2:, :3], apply(m, sweep_pts[1:, :3]), atol=1e-4)


# ------------------------------------------------------------------------------------------------
# A fake nuScenes dataroot: 1 scene, 2 samples, each a key frame with 2 sweeps before it


def expected_merge(fake: dict, key: str, sweeps: list[str]) -> np.ndarray:
    kp = matrix_from_record(fake["poses"][key])
    calib = matrix_from_record(LIDAR_CALIB)
    rows = [np.c_[fake["points"][key][:, :4], np.zeros(len(fake["points"][key]))]]
    for tok in sweeps:
        pts = fake["points"][tok]
        pts = pts[~((np.abs(pts[:, 0]) < 1) & (np.abs(pts[:, 1]) < 1))]
        m = (
            np.linalg.inv(calib)
            @ np.linalg.inv(kp)
            @ matrix_from_record(fake["poses"][tok])
            @ calib
        )
        lag = (fake["stamps"][key] - fake["stamps"][tok]) / 1e6
        rows.append(np.c_[apply(m, pts[:, :3]), pts[:, 3], np.full(len(pts), lag)])
    return np.concatenate(rows)


def test_nuscenes_source_key_frames_only(tmp_path):
    fake = make_dataroot(tmp_path)
    src = NuScenesSource(tmp_path, "v1.0-mini", split=None, sweeps=0)
    assert len(src) == 2 and src.has_lidarseg
    for i, tok in enumerate(("k0", "k1")):
        frame = src[i]
        assert frame.name == tok and frame.occupancy is None
        np.testing.assert_array_equal(frame.points, fake["points"][tok])  # ring column kept
        np.testing.assert_array_equal(frame.point_labels, fake["labels"][tok])
        assert frame.point_labels.dtype == np.uint8


def test_nuscenes_source_merges_sweeps_exactly(tmp_path):
    fake = make_dataroot(tmp_path)
    src = NuScenesSource(tmp_path, "v1.0-mini", split=["scene-0061"], sweeps=2)
    frame = src[1]
    expected = expected_merge(fake, "k1", ["sw3", "sw2"])
    assert frame.points.shape == expected.shape and frame.points.dtype == np.float32
    np.testing.assert_allclose(frame.points[:, :3], expected[:, :3], atol=1e-4)
    np.testing.assert_array_equal(frame.points[:, 3], expected[:, 3].astype(np.float32))
    np.testing.assert_array_equal(frame.points[:, 4], expected[:, 4].astype(np.float32))
    assert set(frame.points[:, 4].tolist()) == set(np.float32([0.0, 0.05, 0.1]).tolist())
    n_key = len(fake["points"]["k1"])
    np.testing.assert_array_equal(frame.point_labels[:n_key], fake["labels"]["k1"])
    assert not frame.point_labels[n_key:].any()  # sweep points are unlabelled (ignore)

    ten = NuScenesSource(tmp_path, "v1.0-mini", split=None, sweeps=10)
    # k0 has only 2 earlier sweeps; k1 reaches back across k0 to the start of the chain.
    assert len(ten[0].points) == len(expected_merge(fake, "k0", ["sw1", "sw0"]))
    full = expected_merge(fake, "k1", ["sw3", "sw2", "k0", "sw1", "sw0"])
    np.testing.assert_allclose(ten[1].points, full, atol=1e-4)


def test_nuscenes_source_occupancy_and_errors(tmp_path):
    fake = make_dataroot(tmp_path / "nus", with_lidarseg=False)
    occ_root = tmp_path / "occ"
    folder = occ_root / f"scene_{fake['scene_token']}" / "occupancy"
    folder.mkdir(parents=True)
    np.save(folder / "k0.npy", np.array([[1, 2, 3, 5], [0, 0, 0, 0]]))
    src = NuScenesSource(tmp_path / "nus", "v1.0-mini", None, occupancy_root=occ_root)
    assert not src.has_lidarseg
    frame = src[0]
    assert frame.point_labels is None
    assert frame.occupancy.shape == OPENOCCUPANCY_SIZE  # the native grid: no resampling
    assert frame.occupancy[3, 2, 1] == 5 and frame.occupancy[0, 0, 0] == 255
    with pytest.raises(SourceError, match="OpenOccupancy ground truth .* is missing"):
        src[1]
    with pytest.raises(SourceError, match="scenes not in"):
        NuScenesSource(tmp_path / "nus", "v1.0-mini", "train")  # mini_train: 8 scenes, 1 here
    with pytest.raises(SourceError, match="not found"):
        NuScenesSource(tmp_path / "nus", "v1.0-trainval", None)
    with pytest.raises(SourceError, match="three positive ints"):
        NuScenesSource(tmp_path / "nus", "v1.0-mini", None, occ_size=(0, 4, 4))
    with pytest.raises(SourceError, match="does not overlap the OpenOccupancy range"):
        NuScenesSource(tmp_path / "nus", "v1.0-mini", None, occ_range=(60, 0, 0, 70, 10, 3))


def test_nuscenes_source_panoptic_labels_and_instances(tmp_path):
    """Panoptic labels (class * 1000 + instance): the semantics go through the same category
    mapping as lidarseg; instances are per key-frame point, 0 on merged sweep points. A release
    with panoptic labels only uses them for the semantics without being asked."""
    fake = make_dataroot(tmp_path / "both", with_lidarseg=True, with_panoptic=True)
    src = NuScenesSource(tmp_path / "both", "v1.0-mini", None, sweeps=2, panoptic=True)
    for i, tok in enumerate(("k0", "k1")):
        frame = src[i]
        n_key = len(fake["points"][tok])
        labels, instances = fake["panoptic"][tok]
        np.testing.assert_array_equal(frame.point_labels[:n_key], labels)
        np.testing.assert_array_equal(frame.point_instances[:n_key], instances)
        assert frame.point_instances.dtype == np.uint16
        assert len(frame.points) > n_key and not frame.point_instances[n_key:].any()
        assert set(np.unique(frame.point_labels[:n_key][instances > 0]).tolist()) <= {4}
    lidarseg = NuScenesSource(tmp_path / "both", "v1.0-mini", None)  # lidarseg preferred
    np.testing.assert_array_equal(lidarseg[1].point_labels, fake["labels"]["k1"])
    assert lidarseg[1].point_instances is None

    only = make_dataroot(tmp_path / "only", with_lidarseg=False, with_panoptic=True)
    src = NuScenesSource(tmp_path / "only", "v1.0-mini", None)
    assert src.has_lidarseg and src[0].point_instances is None
    np.testing.assert_array_equal(src[0].point_labels, only["labels"]["k0"])

    make_dataroot(tmp_path / "none", with_lidarseg=True)
    with pytest.raises(SourceError, match="panoptic=True but .* has no panoptic.json"):
        NuScenesSource(tmp_path / "none", "v1.0-mini", None, panoptic=True)
    bad = tmp_path / "only" / "panoptic" / "v1.0-mini" / "k1_panoptic.npz"
    np.savez(bad, labels=np.zeros(3, np.uint16))
    with pytest.raises(SourceError, match="expected key 'data'"):
        src[1]


def test_nuscenes_source_devkit_tables_need_the_devkit(tmp_path):
    """devkit=True reads the tables through the nuscenes-devkit (cross-checked against it by
    tests/devkit_crosscheck.py in CI's devkit environment); without it, a clear error."""
    try:
        import nuscenes  # noqa: F401
    except ImportError:
        make_dataroot(tmp_path)
        with pytest.raises(SourceError, match="needs the nuscenes-devkit"):
            NuScenesSource(tmp_path, "v1.0-mini", None, devkit=True)
        with pytest.raises(SourceError, match="needs the nuscenes-devkit"):
            open_source(f"nuscenes-devkit:{tmp_path}:v1.0-mini", get_config("nano-seg"), "val")
    else:
        fake = make_dataroot(tmp_path)
        src = NuScenesSource(tmp_path, "v1.0-mini", None, devkit=True)
        np.testing.assert_array_equal(src[0].point_labels, fake["labels"]["k0"])


def test_open_source_nuscenes(tmp_path):
    make_dataroot(tmp_path)
    (tmp_path / "v1.0-mini" / "splits.json").write_text(
        json.dumps({"train": ["scene-0061"], "val": ["scene-0061"]})
    )
    src = open_source(f"nuscenes:{tmp_path}:v1.0-mini", get_config("nano-seg"), "val")
    assert isinstance(src, NuScenesSource) and src.sweeps == 0 and len(src) == 2
    with pytest.raises(SourceError, match="OCCROOT"):
        open_source(f"nuscenes:{tmp_path}:v1.0-mini", get_config("nano-occ"), "train")
    nano = open_source(f"nuscenes:{tmp_path}:v1.0-mini:{tmp_path}", get_config("nano-occ"))
    assert nano.occ_size == (128, 128, 16) and nano.occ_range == get_config("nano-occ").occ_range
    occ = open_source(f"nuscenes:{tmp_path}:v1.0-mini:{tmp_path}", get_config("occ"), "train")
    assert occ.sweeps == 10 and occ.occupancy_root == tmp_path
    with pytest.raises(SourceError, match="needs a path"):
        open_source("nuscenes:", get_config("nano-seg"))


# ------------------------------------------------------------------------------------------------
# SemanticKITTI


def test_learning_map_tables():
    assert len(LEARNING_MAP) == 34 and len(SEMANTICKITTI19_CLASSES) == 19
    assert set(LEARNING_MAP.values()) == set(range(20))
    assert LEARNING_MAP[40] == SEMANTICKITTI19_CLASSES.index("road") + 1
    assert LEARNING_MAP[252] == LEARNING_MAP[10] == 1  # moving-car -> car


def test_semantickitti_real_scan():
    scan = shared("semantickitti", "000000.bin")
    shared("semantickitti", "000000.label")
    points = read_scan(scan)
    assert points.shape == (123389, 4) and points.dtype == np.float32
    assert 0 <= points[:, 3].min() and points[:, 3].max() <= 1
    semantic, instance = read_labels(scan.with_suffix(".label"))
    assert semantic.dtype == instance.dtype == np.uint16 and semantic.shape == (len(points),)
    assert set(np.unique(semantic).tolist()) <= set(LEARNING_MAP)
    src = SemanticKittiSource(scan.parent)
    frame = src[0]
    assert frame.name == "000000" and frame.points.shape == (123389, 4)
    labels = frame.point_labels
    assert labels.dtype == np.uint8 and labels.max() <= 19
    freq = np.bincount(labels, minlength=20) / len(labels)
    for name in ("road", "vegetation", "building", "car", "terrain"):
        assert freq[SEMANTICKITTI19_CLASSES.index(name) + 1] > 0.01, name
    assert freq[0] < 0.2
    via_cli = open_source(f"semantickitti:{scan.parent}", kitti_config())
    assert len(via_cli) == 1
    with pytest.raises(SourceError, match="num_classes = 20"):
        open_source(f"semantickitti:{scan.parent}", get_config("nano-seg"))
    with pytest.raises(SourceError, match="segmentation config"):
        open_source(f"semantickitti:{scan.parent}", get_config("nano-occ"))


def kitti_config():
    """nano-seg with SemanticKITTI's class set (unlabeled + 19)."""
    config = get_config("nano-seg-kitti")
    assert config.class_names[1:] == SEMANTICKITTI19_CLASSES and config.num_classes == 20
    return config


def test_semantickitti_sequence_tree(tmp_path):
    folder = tmp_path / "sequences" / "08"
    (folder / "velodyne").mkdir(parents=True)
    (folder / "labels").mkdir()
    np.arange(12, dtype=np.float32).tofile(folder / "velodyne" / "000000.bin")
    raw = np.array([40 | (3 << 16), 252, 52], np.uint32)
    raw.tofile(folder / "labels" / "000000.label")
    src = open_source(f"semantickitti:{tmp_path}", kitti_config(), "val")
    frame = src[0]
    assert frame.name == "08/000000" and frame.point_labels.tolist() == [9, 1, 0]
    assert read_labels(folder / "labels" / "000000.label")[1].tolist() == [3, 0, 0]
    with pytest.raises(SourceError, match="velodyne not found"):
        SemanticKittiSource(tmp_path, ["00"])
