"""PLY files coloured by class and the Occ3D-nuScenes submission layout."""

import numpy as np
import pytest

from pointocc.data.occ3d import OCC3D_RANGE, OCC3D_SIZE, check_occ3d
from pointocc.submission import occ3d_submission, read_lidar_calib, write_occ3d_submission
from pointocc_runtime.config import get_config
from pointocc_runtime.formats import (
    check_occ3d_submission,
    occupied_voxels,
    read_ply,
    save_occ3d_submission,
)
from pointocc_runtime.formats import save_ply as write_ply

SEG = get_config("seg")
TOKEN = "0123456789abcdef0123456789abcdef"


def test_ply_round_trip_holds_points_labels_and_class_colours(tmp_path):
    rng = np.random.default_rng(0)
    xyz = rng.normal(size=(500, 5)).astype(np.float32)
    labels = rng.integers(1, 17, 500).astype(np.uint8)
    count = write_ply(tmp_path / "p.ply", xyz, labels, SEG.class_colours, "nano-seg test")
    rows = read_ply(tmp_path / "p.ply")
    assert count == 500 and len(rows) == 500
    assert np.array_equal(rows["x"], xyz[:, 0]) and np.array_equal(rows["z"], xyz[:, 2])
    assert np.array_equal(rows["label"], labels)
    colours = np.array(SEG.class_colours)[labels]
    assert np.array_equal(np.stack([rows["red"], rows["green"], rows["blue"]], 1), colours)
    header = (tmp_path / "p.ply").read_bytes()[:400].decode("ascii", "replace")
    assert "format binary_little_endian 1.0" in header and "element vertex 500" in header
    assert "comment nano-seg test" in header


def test_ply_refuses_labels_without_a_colour_and_other_names(tmp_path):
    xyz = np.zeros((2, 3), np.float32)
    with pytest.raises(ValueError, match=r"labels must be 0\.\.16"):
        write_ply(tmp_path / "p.ply", xyz, np.array([1, 17]), SEG.class_colours)
    with pytest.raises(ValueError, match="use a .ply file name"):
        write_ply(tmp_path / "p.txt", xyz, np.array([1, 2]), SEG.class_colours)
    assert list(tmp_path.iterdir()) == []  # nothing half-written


def test_occupied_voxels_are_the_centres_of_the_labelled_cells():
    grid = np.zeros((4, 4, 2), np.uint8)
    grid[1, 2, 0], grid[3, 0, 1], grid[0, 0, 0] = 4, 11, 255
    xyz, labels = occupied_voxels(grid, (-2.0, -2.0, 0.0, 2.0, 2.0, 1.0))
    assert labels.tolist() == [4, 11]
    assert np.allclose(xyz, [[-0.5, 0.5, 0.25], [1.5, -1.5, 0.75]])


def occ3d_grid_config():
    """A LiDAR-frame config whose grid is exactly Occ3D's voxels (identity calibration)."""
    return get_config("occ").replace(occ_size=OCC3D_SIZE, occ_range=OCC3D_RANGE)


def test_occ3d_submission_is_the_benchmark_layout(tmp_path):
    config = occ3d_grid_config()
    pred = np.random.default_rng(1).integers(0, 17, OCC3D_SIZE).astype(np.uint8)
    path = write_occ3d_submission(tmp_path, TOKEN, pred, config, np.eye(4))
    assert path == tmp_path / f"{TOKEN}.npz"
    with np.load(path) as f:
        assert f.files == ["arr_0"]
        grid = f["arr_0"]
    assert grid.dtype == np.uint8 and grid.shape == (200, 200, 16)
    assert np.array_equal(grid, np.where(pred == 0, 17, pred))  # empty -> free, classes kept
    check_occ3d({"semantics": grid}, ("semantics",))  # what the project's Occ3D reader accepts


def test_occ3d_submission_of_the_openoccupancy_grid_uses_the_lidar_calibration(tmp_path):
    config = get_config("occ")  # 512 x 512 x 40 of 0.2 m over +-51.2 m, z -5..3, LiDAR frame
    pred = np.zeros(config.occ_size, np.uint8)
    pred[256:258, 256:258, 24:27] = 4  # x, y 0..0.4 m, z -0.2..0.4 m in the LiDAR frame
    lidar_to_ego = np.eye(4)
    lidar_to_ego[:3, 3] = [1.1, 0.1, 1.75]  # the LiDAR ahead of and above the ego origin
    grid = occ3d_submission(pred, config, lidar_to_ego)
    # EGO x 1.1..1.5, y 0.1..0.5, z 1.55..2.15 hold the Occ3D centres (1.4, 0.2, 1.6 and 2.0)
    assert np.argwhere(grid == 4).tolist() == [[103, 100, 6], [103, 100, 7]]
    assert set(np.unique(grid)) == {4, 17}  # free elsewhere, also above the LiDAR grid's top


def test_occ3d_submission_refuses_bad_grids_and_tokens(tmp_path):
    with pytest.raises(ValueError, match=r"\[200, 200, 16\]"):
        check_occ3d_submission(np.zeros((512, 512, 40), np.uint8))
    with pytest.raises(ValueError, match=r"0\.\.17"):
        check_occ3d_submission(np.full(OCC3D_SIZE, 18, np.uint8))
    with pytest.raises(ValueError, match="32 lowercase hex"):
        save_occ3d_submission(tmp_path, "scene-0061", np.zeros(OCC3D_SIZE, np.uint8))


def test_lidar_calibration_is_read_from_a_record_or_a_frame_meta(tmp_path):
    record = {"translation": [0.9, 0.0, 1.8], "rotation": [1.0, 0.0, 0.0, 0.0]}
    (tmp_path / "calib.json").write_text(__import__("json").dumps(record))
    (tmp_path / "meta.json").write_text(
        __import__("json").dumps({"lidar_calibrated_sensor": record})
    )
    assert read_lidar_calib(tmp_path / "calib.json") == record
    assert read_lidar_calib(tmp_path / "meta.json") == record
    (tmp_path / "bad.json").write_text("{}")
    with pytest.raises(ValueError, match="translation and rotation"):
        read_lidar_calib(tmp_path / "bad.json")
