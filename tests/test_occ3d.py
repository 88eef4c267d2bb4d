"""Occ3D: the real labels, the mapping to nuScenes-16, the source, and Occ3D's labels as a
training target on a LiDAR-frame grid (against a loop reference)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from conftest import shared_file as shared
from fake_nuscenes import LIDAR_CALIB, make_dataroot, quat
from reference_geometry import apply, homogeneous, matrix_from_record, rodrigues

from pointocc.data.nuscenes import (
    GENERAL_TO_16,
    NUSCENES_GENERAL_CLASSES,
)
from pointocc.data.occ3d import (
    OCC3D_RANGE,
    OCC3D_SIZE,
    Occ3DSource,
    lidar_grid_to_occ3d,
    occ3d_to_lidar_grid,
    read_occ3d,
)
from pointocc.data.sources import SourceError, open_source
from pointocc_runtime.config import get_config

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
