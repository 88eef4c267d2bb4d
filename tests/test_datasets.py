"""Dataset readers: nuScenes (helpers + a fake table dataroot), SemanticKITTI, Occ3D."""

from __future__ import annotations

import json
import math
from collections import Counter
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest
from conftest import shared_file as shared
from fake_nuscenes import LIDAR_CALIB, make_dataroot, quat

from pointocc.data.nuscenes import (
    GENERAL_TO_16,
    NUSCENES_GENERAL_CLASSES,
    OFFICIAL_GENERAL_TO_16,
    OPENOCCUPANCY_RANGE,
    OPENOCCUPANCY_SIZE,
    NuScenesSource,
    Sweep,
    lidarseg_16_from_general,
    merge_sweeps,
    openoccupancy_dense,
    openoccupancy_resampled,
    panoptic_semantic,
    transform_sweep,
)
from pointocc.data.occ3d import (
    OCC3D_RANGE,
    OCC3D_SIZE,
    Occ3DSource,
    lidar_grid_to_occ3d,
    occ3d_to_lidar_grid,
    read_occ3d,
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
# Reference geometry, written independently of the module (axis-angle + Rodrigues)


def rodrigues(axis, angle: float) -> np.ndarray:
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * kx + (1 - math.cos(angle)) * kx @ kx


def homogeneous(rot: np.ndarray, t) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = rot, t
    return m


def matrix_from_record(rec: dict) -> np.ndarray:
    """4x4 of a {translation, rotation [w, x, y, z]} record, via its axis-angle."""
    w, *v = np.asarray(rec["rotation"], float) / np.linalg.norm(rec["rotation"])
    s = np.linalg.norm(v)
    angle = 2 * math.atan2(s, w)
    rot = rodrigues(v, angle) if s > 1e-12 else np.eye(3)
    return homogeneous(rot, rec["translation"])


def apply(m: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    return (np.c_[xyz, np.ones(len(xyz))] @ m.T)[:, :3]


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


# ------------------------------------------------------------------------------------------------
# Occ3D


def test_occ3d_real_labels():
    grid = read_occ3d(shared("occ3d", "labels.npz"))
    assert set(grid) == {"semantics", "mask_lidar", "mask_camera"}
    for value in grid.values():
        assert value.shape == OCC3D_SIZE == (200, 200, 16) and value.dtype == np.uint8
    sem = grid["semantics"]
    assert sem.max() <= 17 and (sem == 17).mean() > 0.5  # mostly free
    assert set(np.unique(grid["mask_lidar"]).tolist()) <= {0, 1}
    assert set(np.unique(grid["mask_camera"]).tolist()) <= {0, 1}
    assert 0 < grid["mask_camera"].mean() < 1
    assert (sem[grid["mask_camera"] == 1] != 17).any()


def test_lidar_grid_to_occ3d():
    rng = np.random.default_rng(1)
    pred = rng.integers(0, 17, (200, 200, 16)).astype(np.uint8)
    same = lidar_grid_to_occ3d(pred, [-40, -40, -1, 40, 40, 5.4], np.eye(4))
    np.testing.assert_array_equal(same, np.where(pred == 0, 17, pred))
    # LiDAR 2 m above the ego origin, same axes: the Occ3D voxel at ego z is LiDAR z - 2.
    calib = {"translation": [0.0, 0.0, 2.0], "rotation": [1.0, 0.0, 0.0, 0.0]}
    pred2 = np.zeros((200, 200, 16), np.uint8)
    pred2[:, :, 0] = 5  # LiDAR z in [-3, -2.6) -> ego z in [-1, -0.6): Occ3D z index 0
    out = lidar_grid_to_occ3d(pred2, [-40, -40, -3, 40, 40, 3.4], calib)
    assert (out[:, :, 0] == 5).all() and (out[:, :, 1:] == 17).all()
    # Occ3D voxels above the LiDAR grid's top are reported as outside.
    out = lidar_grid_to_occ3d(pred2, [-40, -40, -3, 40, 40, 0.2], calib)
    assert (out[:, :, -1] == 255).all()
    # A quarter turn about z: LiDAR +x is ego +y.
    turn = {"translation": [0.0, 0.0, 0.0], "rotation": quat([0, 0, 1], math.pi / 2)}
    pred3 = np.zeros((200, 200, 16), np.uint8)
    pred3[150, 100, :] = 3  # LiDAR x in [20, 20.4), y in [0, 0.4)
    out = lidar_grid_to_occ3d(pred3, [-40, -40, -1, 40, 40, 5.4], turn)
    assert (out[99, 150, :] == 3).all()  # ego x in [-0.4, 0), y in [20, 20.4)
    assert (out == 3).sum() == 16
    with pytest.raises(ValueError, match=r"\[X, Y, Z\]"):
        lidar_grid_to_occ3d(pred[0], [-40, -40, -1, 40, 40, 5.4], np.eye(4))


def test_general_to_16_covers_every_general_class():
    assert set(GENERAL_TO_16) == set(NUSCENES_GENERAL_CLASSES)


def test_official_split_needs_devkit_or_splits_json(tmp_path):
    from pointocc.data.nuscenes import split_scene_names

    assert split_scene_names("val", "v1.0-mini", tmp_path) == ["scene-0103", "scene-0916"]
    assert split_scene_names(None, "v1.0-trainval", tmp_path) == []
    try:
        import nuscenes.utils.splits  # noqa: F401
    except ImportError:
        with pytest.raises(SourceError, match=r"pointocc\[nuscenes\]"):
            split_scene_names("train", "v1.0-trainval", tmp_path)
    else:
        assert len(split_scene_names("val", "v1.0-trainval", tmp_path)) == 150
    (tmp_path / "splits.json").write_text(json.dumps({"train": ["scene-0001"]}))
    assert split_scene_names("train", "v1.0-trainval", tmp_path) == ["scene-0001"]


# ------------------------------------------------------------------------------------------------
# OpenOccupancy resampled onto other grids


def resample_reference(rows: np.ndarray, occ_size, occ_range) -> np.ndarray:
    """Loop reference in exact rational arithmetic: rows vote per native voxel, voxels per cell."""
    per_native: dict[tuple[int, int, int], Counter] = {}
    for z, y, x, cls in rows.tolist():
        per_native.setdefault((x, y, z), Counter())[cls] += 1
    native_lo = [Fraction(str(v)) for v in OPENOCCUPANCY_RANGE[:3]]
    native_cell = Fraction(2, 10)  # 0.2 m on every axis
    lo = [Fraction(str(v)) for v in occ_range[:3]]
    cell = [(Fraction(str(occ_range[a + 3])) - lo[a]) / occ_size[a] for a in range(3)]
    per_target: dict[tuple[int, ...], Counter] = {}
    for voxel, counts in per_native.items():
        label = min(counts, key=lambda c: (-counts[c], c))
        centre = [native_lo[a] + (voxel[a] + Fraction(1, 2)) * native_cell for a in range(3)]
        target = tuple(math.floor((centre[a] - lo[a]) / cell[a]) for a in range(3))
        if all(0 <= target[a] < occ_size[a] for a in range(3)):
            per_target.setdefault(target, Counter())[label] += 1
    out = np.zeros(occ_size, np.uint8)
    for target, votes in per_target.items():
        classes = {c: n for c, n in votes.items() if c != 0}
        out[target] = min(classes, key=lambda c: (-classes[c], c)) if classes else 255
    return out


def random_rows(rng: np.random.Generator) -> np.ndarray:
    """OpenOccupancy rows [z, y, x, cls]: a dense cluster (many votes per target), duplicate
    rows (several rows per native voxel) and a sprinkle over the whole grid."""
    n = 4000
    cluster = np.c_[
        rng.integers(0, 40, n), rng.integers(240, 262, n), rng.integers(240, 276, n),
        rng.choice([0, 1, 2, 3, 4, 5], n, p=[0.3, 0.2, 0.2, 0.1, 0.1, 0.1]),
    ]  # fmt: skip
    again = np.c_[cluster[:800, :3], rng.integers(0, 6, 800)]
    sprinkle = np.c_[
        rng.integers(0, 40, 500), rng.integers(0, 512, 500), rng.integers(0, 512, 500),
        rng.integers(0, 17, 500),
    ]  # fmt: skip
    return np.concatenate([cluster, again, sprinkle])


def test_openoccupancy_resampled_native_grid_equals_dense():
    rows = random_rows(np.random.default_rng(3))
    dense = openoccupancy_dense(rows)
    for occ_range in (OPENOCCUPANCY_RANGE, get_config("occ").occ_range):
        got = openoccupancy_resampled(rows, OPENOCCUPANCY_SIZE, occ_range)
        assert got.dtype == np.uint8 and got.shape == OPENOCCUPANCY_SIZE
        np.testing.assert_array_equal(got, dense)
    empty = openoccupancy_resampled(np.zeros((0, 4), int), OPENOCCUPANCY_SIZE, OPENOCCUPANCY_RANGE)
    assert empty.shape == OPENOCCUPANCY_SIZE and not empty.any()


def test_openoccupancy_resampled_2x_majority_ties_and_noise():
    voxels = [  # native (x, y, z), cls
        ((0, 0, 0), 4), ((1, 0, 0), 4), ((0, 1, 0), 9), ((0, 0, 1), 0), ((1, 1, 1), 0),
        ((2, 0, 0), 7), ((3, 1, 1), 2),
        ((0, 2, 0), 0), ((1, 3, 1), 0),
        ((4, 4, 4), 0), ((4, 5, 4), 0), ((5, 4, 4), 0), ((5, 5, 5), 11),
        ((6, 0, 0), 5), ((6, 0, 0), 5), ((6, 0, 0), 5), ((7, 0, 0), 3), ((7, 1, 0), 3),
        ((8, 0, 0), 11), ((8, 0, 0), 0),
        ((511, 511, 39), 16),
    ]  # fmt: skip
    rows = np.array([[z, y, x, c] for (x, y, z), c in voxels])
    occ = openoccupancy_resampled(rows, (256, 256, 20), OPENOCCUPANCY_RANGE)
    assert occ.shape == (256, 256, 20) and occ.dtype == np.uint8
    expected = {
        (0, 0, 0): 4,  # 4 x2 beats 9 x1; the two noise voxels do not count against 4
        (1, 0, 0): 2,  # 7 vs 2, one voxel each: tie -> smallest class
        (0, 1, 0): 255,  # noise only -> ignore
        (2, 2, 2): 11,  # three noise voxels never outvote one labelled voxel
        (3, 0, 0): 3,  # voxels vote, not rows: (6,0,0) is one vote for 5 despite its 3 rows
        (4, 0, 0): 255,  # (8,0,0) ties 11 vs noise -> noise, as openoccupancy_dense does
        (255, 255, 19): 16,  # the last voxel of the grid
    }
    for voxel, cls in expected.items():
        assert occ[voxel] == cls, voxel
    assert np.count_nonzero(occ) == len(expected)


def test_openoccupancy_resampled_crop_and_errors():
    rows = np.array([[0, 0, 255, 4], [0, 0, 256, 7], [39, 511, 511, 9]])  # x centres -0.1, 0.1
    occ = openoccupancy_resampled(rows, (128, 256, 40), (0.0, -51.2, -5.0, 51.2, 51.2, 3.0))
    assert occ[0, 0, 0] == 7 and occ[127, 255, 39] == 9 and np.count_nonzero(occ) == 2
    with pytest.raises(ValueError, match="three positive ints"):
        openoccupancy_resampled(rows, (0, 4, 4), OPENOCCUPANCY_RANGE)
    with pytest.raises(ValueError, match="max > min"):
        openoccupancy_resampled(rows, (4, 4, 4), (0, 0, 3, 1, 1, -5))
    with pytest.raises(ValueError, match="six finite floats"):
        openoccupancy_resampled(rows, (4, 4, 4), (0, 0, 0, 1, 1))
    with pytest.raises(ValueError, match="x indices must be in 0..511"):
        openoccupancy_resampled(np.array([[0, 0, 512, 1]]), (4, 4, 4), OPENOCCUPANCY_RANGE)


def exact_cell(axis: int, native: int, occ_size, occ_range) -> int:
    """Target cell of a native voxel centre along one axis, in exact rational arithmetic."""
    centre = Fraction(str(OPENOCCUPANCY_RANGE[axis])) + (native + Fraction(1, 2)) * Fraction(2, 10)
    lo, hi = Fraction(str(occ_range[axis])), Fraction(str(occ_range[axis + 3]))
    return math.floor((centre - lo) / ((hi - lo) / occ_size[axis]))


@pytest.mark.parametrize(
    "occ_size, occ_range",
    [
        ((128, 128, 16), OPENOCCUPANCY_RANGE),
        # here a plain float floor puts some centres on faces (e.g. native x 318) in the lower cell
        ((96, 96, 20), (-50.0, -50.0, -4.0, 50.0, 50.0, 2.0)),
    ],
)
def test_openoccupancy_resampled_centres_on_faces_go_up(occ_size, occ_range):
    for axis, n in enumerate(OPENOCCUPANCY_SIZE):
        for k in range(n):
            voxel = [256, 256, 20]
            voxel[axis] = k
            rows = np.array([[voxel[2], voxel[1], voxel[0], 3]])
            found = np.argwhere(openoccupancy_resampled(rows, occ_size, occ_range))
            cell = exact_cell(axis, k, occ_size, occ_range)
            expected = [[exact_cell(a, voxel[a], occ_size, occ_range) for a in range(3)]]
            assert found.tolist() == (expected if 0 <= cell < occ_size[axis] else []), (axis, k)


@pytest.mark.parametrize(
    "occ_size, occ_range",
    [
        ((128, 128, 16), OPENOCCUPANCY_RANGE),  # nano-occ: z factor 2.5, centres on z faces
        ((96, 80, 12), (-40.0, -30.0, -3.0, 40.0, 34.0, 4.0)),  # cropped, 5/6 m x 0.8 m x 7/12 m
    ],
)
def test_openoccupancy_resampled_matches_loop_reference(occ_size, occ_range):
    rows = random_rows(np.random.default_rng(11))
    got = openoccupancy_resampled(rows, occ_size, occ_range)
    expected = resample_reference(rows, occ_size, occ_range)
    assert got.shape == occ_size and np.count_nonzero(expected) > 100
    assert (expected == 255).any() and len(np.unique(expected)) > 4
    np.testing.assert_array_equal(got, expected)


def test_open_source_nuscenes_nano_occ_resamples(tmp_path):
    fake = make_dataroot(tmp_path / "nus", with_lidarseg=False)
    (tmp_path / "nus" / "v1.0-mini" / "splits.json").write_text(
        json.dumps({"train": ["scene-0061"], "val": ["scene-0061"]})
    )
    folder = tmp_path / "occ" / f"scene_{fake['scene_token']}" / "occupancy"
    folder.mkdir(parents=True)
    rows = random_rows(np.random.default_rng(5))
    for tok in ("k0", "k1"):
        np.save(folder / f"{tok}.npy", rows)
    config = get_config("nano-occ")
    spec = f"nuscenes:{tmp_path / 'nus'}:v1.0-mini:{tmp_path / 'occ'}"
    src = open_source(spec, config, "train")
    assert isinstance(src, NuScenesSource) and src.sweeps == 10 and len(src) == 2
    occ = src[0].occupancy
    assert occ.shape == config.occ_size == (128, 128, 16) and occ.dtype == np.uint8
    np.testing.assert_array_equal(occ, resample_reference(rows, config.occ_size, config.occ_range))
    far = config.replace(occ_range=(60.0, 60.0, 5.0, 70.0, 70.0, 8.0))
    with pytest.raises(SourceError, match="does not overlap the OpenOccupancy range"):
        open_source(spec, far, "train")


# ------------------------------------------------------------------------------------------------
# Occ3D as a training target on a LiDAR-frame grid


def train_label(semantic: int) -> int:
    """The Occ3D -> training mapping written out: free -> empty, others -> ignore, classes kept."""
    return {17: 0, 0: 255}.get(semantic, semantic)


def occ3d_sample(rng: np.random.Generator) -> dict:
    """Random Occ3D labels: every semantic value, both masks partly 0."""
    return {
        "semantics": rng.integers(0, 18, OCC3D_SIZE).astype(np.uint8),
        "mask_lidar": (rng.random(OCC3D_SIZE) < 0.7).astype(np.uint8),
        "mask_camera": (rng.random(OCC3D_SIZE) < 0.4).astype(np.uint8),
    }


def test_occ3d_to_lidar_grid_identity_gives_mapped_semantics():
    labels = occ3d_sample(np.random.default_rng(2))
    sem = labels["semantics"]
    mapped = np.where(sem == 17, 0, np.where(sem == 0, 255, sem)).astype(np.uint8)
    for mask, key in (("lidar", "mask_lidar"), ("camera", "mask_camera"), (None, None)):
        got = occ3d_to_lidar_grid(labels, np.eye(4), OCC3D_SIZE, OCC3D_RANGE, mask=mask)
        assert got.dtype == np.uint8 and got.shape == OCC3D_SIZE
        expected = mapped if key is None else np.where(labels[key] == 1, mapped, 255)
        np.testing.assert_array_equal(got, expected)
        if key is not None:
            assert (got[labels[key] == 0] == 255).all()
    default = occ3d_to_lidar_grid(labels, np.eye(4), OCC3D_SIZE, OCC3D_RANGE)
    np.testing.assert_array_equal(default, np.where(labels["mask_lidar"] == 1, mapped, 255))
    seen = (labels["mask_lidar"] == 1) & (sem == 9)
    assert (default[seen] == 9).all() and seen.any()


def occ3d_loop_reference(labels, rot, shift_mm, occ_size, lo_mm, cell_mm, mask_key):
    """Per-voxel loop in exact integer arithmetic, in half millimetres.

    lidar_from_ego = [rot | shift]: rot an integer signed permutation, shift in mm. Target voxel v
    has its LiDAR centre at lo + (v + 1/2) cell = (2 lo + (2 v + 1) cell) half-mm; its EGO point is
    rot^T (c - shift); the Occ3D voxel is floor((e - range_min) / 0.4 m) (800 half-mm).
    """
    rot = np.asarray(rot).astype(int).tolist()
    occ3d_lo = [round(2000 * v) for v in OCC3D_RANGE[:3]]
    out = np.zeros(occ_size, np.uint8)
    for v in np.ndindex(*occ_size):
        d = [2 * lo_mm[a] + (2 * v[a] + 1) * cell_mm[a] - 2 * shift_mm[a] for a in range(3)]
        ego = [sum(rot[b][a] * d[b] for b in range(3)) for a in range(3)]
        cell = tuple((ego[a] - occ3d_lo[a]) // 800 for a in range(3))
        if not all(0 <= cell[a] < OCC3D_SIZE[a] for a in range(3)):
            out[v] = 255
        elif mask_key is not None and labels[mask_key][cell] == 0:
            out[v] = 255
        else:
            out[v] = train_label(int(labels["semantics"][cell]))
    return out


@pytest.mark.parametrize(
    "yaw_degrees, shift_mm, mask",
    [
        (0, (900, -600, -1800), "lidar"),  # pure translation, many centres on Occ3D faces
        (0, (1234, -567, 89), None),
        (90, (500, -1200, -1840), "camera"),  # LiDAR x = ego y
        (-90, (940, 0, 1840), "lidar"),  # about LIDAR_TOP's yaw
    ],
)
def test_occ3d_to_lidar_grid_matches_loop_reference(yaw_degrees, shift_mm, mask):
    labels = occ3d_sample(np.random.default_rng(4))
    occ_size, lo_mm, cell_mm = (40, 30, 20), (-44000, -30000, -3000), (2200, 2000, 400)
    occ_range = [lo_mm[a] / 1000 for a in range(3)] + [
        (lo_mm[a] + occ_size[a] * cell_mm[a]) / 1000 for a in range(3)
    ]
    # The module gets a float matrix (Rodrigues: cos 90 is not exactly 0), the reference integers.
    rot = rodrigues([0, 0, 1], math.radians(yaw_degrees))
    lidar_from_ego = homogeneous(rot, np.asarray(shift_mm) / 1000)
    rot = np.rint(rot).astype(int)
    got = occ3d_to_lidar_grid(labels, lidar_from_ego, occ_size, occ_range, mask=mask)
    key = {"lidar": "mask_lidar", "camera": "mask_camera", None: None}[mask]
    expected = occ3d_loop_reference(labels, rot, shift_mm, occ_size, lo_mm, cell_mm, key)
    assert got.shape == occ_size and got.dtype == np.uint8
    assert (expected == 255).any() and (expected == 0).any() and len(np.unique(expected)) > 10
    np.testing.assert_array_equal(got, expected)


def fake_occ3d_labels() -> dict[str, dict]:
    """Occ3D labels of the fake samples s0, s1 (ego frame; voxel i covers -40 + 0.4 [i, i + 1))."""
    free = np.full(OCC3D_SIZE, 17, np.uint8)
    ones = np.ones(OCC3D_SIZE, np.uint8)
    s0 = {"semantics": free.copy(), "mask_lidar": ones.copy(), "mask_camera": ones.copy()}
    s0["semantics"][100:110, 90:100, 2:6] = 4  # a car: x [0, 4), y [-4, 0), z [-0.2, 1.4)
    s0["semantics"][40:60, 40:60, :] = 0  # others: x, y [-24, -16)
    s0["mask_lidar"][120:140, 120:140, :] = 0  # unobserved: x, y [8, 16)
    s1 = {"semantics": np.full(OCC3D_SIZE, 16, np.uint8), "mask_lidar": ones, "mask_camera": ones}
    return {"s0": s0, "s1": s1}


def write_occ3d_root(root: Path, labels: dict[str, dict]) -> Path:
    """The Occ3D-nuScenes `gts` layout for the fake scene: root/scene-0061/<sample>/labels.npz."""
    for sample, arrays in labels.items():
        folder = root / "scene-0061" / sample
        folder.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(folder / "labels.npz", **arrays)
    return root


def fake_occ3d_dataroot(tmp_path: Path) -> tuple[Path, Path]:
    make_dataroot(tmp_path / "nus", with_lidarseg=False)
    (tmp_path / "nus" / "v1.0-mini" / "splits.json").write_text(
        json.dumps({"train": ["scene-0061"], "val": ["scene-0061"]})
    )
    return tmp_path / "nus", write_occ3d_root(tmp_path / "gts", fake_occ3d_labels())


def test_open_source_occ3d_nano_occ(tmp_path):
    dataroot, gts = fake_occ3d_dataroot(tmp_path)
    config = get_config("nano-occ")
    src = open_source(f"occ3d:{dataroot}:v1.0-mini:{gts}", config, "train")
    assert isinstance(src, Occ3DSource) and src.sweeps == 10 and len(src) == 2
    frame = src[0]
    occ = frame.occupancy
    assert frame.name == "k0" and occ.shape == config.occ_size == (128, 128, 16)
    assert occ.dtype == np.uint8 and set(np.unique(occ).tolist()) == {0, 4, 255}
    # nano-occ: 0.8 x 0.8 x 0.5 m voxels from (-51.2, -51.2, -5); LIDAR_TOP is about a -90 degree
    # yaw at (0.94, 0, 1.84): ego ~ (y + 0.94, -x, z + 1.84).
    hand = {
        (65, 64, 6): 4,  # LiDAR (1.2, 0.4, -1.75) -> ego (1.36, -1.25, 0.13): Occ3D (103, 96, 2)
        (64, 64, 10): 0,  # (0.4, 0.4, 0.25) -> (1.34, -0.39, 2.11): (103, 99, 7), free
        (86, 40, 8): 255,  # (18, -18.8, -0.75) -> (-17.85, -18.02, 1.44): (55, 54, 6), others
        (50, 75, 8): 255,  # (-10.8, 9.2, -0.75) -> (10.15, 10.78, 0.86): (125, 126, 4), unobserved
        (0, 0, 0): 255,  # (-50.8, -50.8, -4.75) -> (-49.8, 50.6, -4.9): outside Occ3D
    }
    for voxel, value in hand.items():
        assert occ[voxel] == value, voxel
    # The same voxels and a random sample against the test's own geometry (Rodrigues).
    ego_from_lidar = matrix_from_record(LIDAR_CALIB)
    labels = fake_occ3d_labels()["s0"]
    rng = np.random.default_rng(8)
    voxels = [*hand, *map(tuple, rng.integers(0, config.occ_size, (400, 3)))]
    lo, cell = np.array(config.occ_range[:3]), np.array([0.8, 0.8, 0.5])
    for voxel in voxels:
        ego = apply(ego_from_lidar, (lo + (np.array(voxel) + 0.5) * cell)[None])[0]
        index = tuple(np.floor((ego - np.array(OCC3D_RANGE[:3])) / 0.4).astype(int))
        if not all(0 <= index[a] < OCC3D_SIZE[a] for a in range(3)):
            want = 255
        elif labels["mask_lidar"][index] == 0:
            want = 255
        else:
            want = train_label(int(labels["semantics"][index]))
        assert occ[voxel] == want, voxel
    assert src[1].occupancy[64, 64, 10] == 16  # s1 reads its own labels.npz
    unmasked = Occ3DSource(
        dataroot,
        "v1.0-mini",
        "train",
        occ3d_root=gts,
        mask=None,
        occ_size=config.occ_size,
        occ_range=config.occ_range,
    )
    assert unmasked[0].occupancy[50, 75, 8] == 0  # free once the LiDAR mask is off
    assert unmasked[0].occupancy[86, 40, 8] == 255  # others stays ignored


def test_occ3d_to_lidar_grid_errors():
    labels = occ3d_sample(np.random.default_rng(0))
    grid = (OCC3D_SIZE, OCC3D_RANGE)
    with pytest.raises(ValueError, match=r"missing \['mask_lidar'\]"):
        occ3d_to_lidar_grid({"semantics": labels["semantics"]}, np.eye(4), *grid)
    assert occ3d_to_lidar_grid(
        {"semantics": labels["semantics"]}, np.eye(4), *grid, mask=None
    ).any()
    short = {**labels, "semantics": labels["semantics"][:, :, :15]}
    with pytest.raises(
        ValueError, match=r"semantics must be \(200, 200, 16\), found \(200, 200, 15\)"
    ):
        occ3d_to_lidar_grid(short, np.eye(4), *grid)
    bad = {**labels, "semantics": np.full(OCC3D_SIZE, 18, np.uint8)}
    with pytest.raises(ValueError, match=r"semantics must be 0..17, found 18..18"):
        occ3d_to_lidar_grid(bad, np.eye(4), *grid)
    with pytest.raises(ValueError, match="must be integer, found float"):
        occ3d_to_lidar_grid({**labels, "mask_lidar": np.ones(OCC3D_SIZE)}, np.eye(4), *grid)
    with pytest.raises(ValueError, match=r"mask_camera must be 0..1, found 0..2"):
        twos = np.zeros(OCC3D_SIZE, np.uint8)
        twos[0, 0, 0] = 2
        occ3d_to_lidar_grid({**labels, "mask_camera": twos}, np.eye(4), *grid, mask="camera")
    with pytest.raises(ValueError, match='mask must be "lidar", "camera" or None'):
        occ3d_to_lidar_grid(labels, np.eye(4), *grid, mask="radar")
    with pytest.raises(ValueError, match=r"\[4, 4\] matrix, found shape \(3, 4\)"):
        occ3d_to_lidar_grid(labels, np.eye(4)[:3], *grid)
    with pytest.raises(ValueError, match="singular"):
        occ3d_to_lidar_grid(labels, np.diag([1.0, 0.0, 1.0, 1.0]), *grid)
    with pytest.raises(ValueError, match=r"row \[0, 0, 0, 1\]"):
        occ3d_to_lidar_grid(labels, np.ones((4, 4)), *grid)
    with pytest.raises(ValueError, match="three positive ints"):
        occ3d_to_lidar_grid(labels, np.eye(4), (0, 4, 4), OCC3D_RANGE)


def test_occ3d_source_errors(tmp_path):
    dataroot, gts = fake_occ3d_dataroot(tmp_path)
    occ, spec = get_config("nano-occ"), f"occ3d:{dataroot}:v1.0-mini:{gts}"
    with pytest.raises(SourceError, match="use an occupancy config"):
        open_source(spec, get_config("nano-seg"))
    with pytest.raises(SourceError, match="is not a directory"):
        open_source(f"occ3d:{dataroot}:v1.0-mini:{tmp_path / 'nowhere'}", occ)
    with pytest.raises(SourceError, match="OCC3DROOT"):
        open_source(f"occ3d:{dataroot}:v1.0-mini", occ)
    with pytest.raises(SourceError, match="needs a path"):
        open_source("occ3d:", occ)
    far = occ.replace(occ_range=(60.0, 60.0, 5.0, 70.0, 70.0, 8.0))
    with pytest.raises(SourceError, match="does not overlap the Occ3D range"):
        open_source(spec, far)
    with pytest.raises(SourceError, match="Occ3D mask"):
        Occ3DSource(dataroot, "v1.0-mini", "train", occ3d_root=gts, mask="radar")
    src = open_source(spec, occ)
    s0 = gts / "scene-0061" / "s0" / "labels.npz"
    (gts / "scene-0061" / "s1" / "labels.npz").unlink()
    with pytest.raises(SourceError, match=r"Occ3D ground truth .*s1.*labels.npz is missing"):
        src[1]
    labels = fake_occ3d_labels()["s0"]
    np.savez(s0, semantics=labels["semantics"], mask=labels["mask_lidar"])
    with pytest.raises(SourceError, match=r"missing \['mask_lidar', 'mask_camera'\]"):
        src[0]
    np.savez(s0, **{**labels, "mask_lidar": labels["mask_lidar"][:100]})
    with pytest.raises(SourceError, match=r"mask_lidar must be \(200, 200, 16\), found \(100, 200"):
        src[0]
    s0.write_bytes(b"not an archive")
    with pytest.raises(SourceError, match="expected an npz archive"):
        src[0]
    with open(s0, "wb") as f:
        np.save(f, labels["semantics"])
    with pytest.raises(SourceError, match="found a single array"):
        src[0]
