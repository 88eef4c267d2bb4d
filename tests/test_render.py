"""Pictures: the painted pixels hold the class colours of known scenes, error maps are empty
when prediction equals ground truth, the legend lists the classes present; PLY and Occ3D files."""

import sys

import numpy as np
import pytest

from pointocc.data.synthetic import make_scene
from pointocc.viz.paint import (
    BACKGROUND,
    CORRECT,
    ERRORS,
    FALSE_POSITIVE,
    MISSED,
    SHADES,
    WRONG,
    class_palette,
    grid_view,
    occupancy_errors,
    paint_bev,
    paint_bev_errors,
    point_palette,
    top_classes,
)
from pointocc.viz.paint3d import grid_camera, paint_voxels
from pointocc.viz.paint_points import paint_points_top, paint_range, point_errors, points_view
from pointocc_runtime.config import get_config

NANO = get_config("nano-occ")  # 128 x 128 x 16 voxels of 0.8 x 0.8 x 0.5 m
SEG = get_config("seg")
ERROR_RGB = {name: rgb for name, rgb in ERRORS}


@pytest.fixture(scope="module")
def scene():
    return make_scene(3, occ_size=NANO.occ_size, occ_range=NANO.occ_range)


def rgb(config, cls):
    return tuple(config.class_colours[cls])


def colours_in(image) -> set:
    return set(map(tuple, image.reshape(-1, 3)))


def test_bev_pixels_hold_the_class_of_the_highest_occupied_voxel(scene):
    grid = scene.occupancy
    image, view, bar = paint_bev(grid, NANO, scale=4)
    ego_rows, ego_cols = view.pixel(0.0, 0.0)
    checked = 0
    for i in range(0, 128, 7):
        for j in range(0, 128, 5):
            column = grid[i, j]
            row, col = (127 - j) * 4 + 1, i * 4 + 1  # inside the 4 x 4 block of column (i, j)
            if abs(row - ego_rows) < 16 and abs(col - ego_cols) < 16 or row > bar.row - 40:
                continue  # the ego marker and the scale bar cover these
            occupied = [k for k in range(16) if column[k] != 0]
            expected = rgb(NANO, column[max(occupied)]) if occupied else BACKGROUND
            assert tuple(image[row, col]) == expected, (i, j)
            checked += 1
    assert checked > 300


def test_bev_marks_the_ego_vehicle_and_a_metric_scale_bar(scene):
    image, view, bar = paint_bev(scene.occupancy, NANO, scale=4)
    assert view.metres_per_pixel == pytest.approx(0.2)
    row, col = view.pixel(0.0, 0.0)
    assert tuple(image[row, col]) == (0, 0, 0)  # the ego vehicle, black
    assert bar.metres == 10.0 and bar.label == "10 m"
    assert bar.col1 - bar.col0 == 50  # 10 m at 0.2 m a pixel
    assert (image[bar.row, bar.col0 : bar.col1] == 0).all()
    assert tuple(image[bar.row, bar.col1 + 1]) == BACKGROUND


def test_error_map_is_empty_when_prediction_equals_ground_truth(scene):
    gt = scene.occupancy.copy()
    gt[:10] = 255  # an unobserved band
    codes = occupancy_errors(gt, gt)
    assert not np.isin(codes, [WRONG, MISSED, FALSE_POSITIVE]).any()
    assert (codes == CORRECT).sum() > 1000
    image, _, _ = paint_bev_errors(gt, gt, NANO)
    errors = {ERROR_RGB["wrong class"], ERROR_RGB["missed"], ERROR_RGB["false positive"]}
    assert not colours_in(image) & errors


def test_error_map_names_each_kind_of_error_where_it_is(scene):
    gt = scene.occupancy
    pred = gt.copy()
    occupied = np.argwhere((gt != 0).any(axis=2))
    (wi, wj), (mi, mj) = occupied[100], occupied[200]
    pred[wi, wj] = np.where(gt[wi, wj] != 0, np.where(gt[wi, wj] == 4, 5, 4), 0)  # other class
    pred[mi, mj] = 0  # the whole column missed
    fi, fj = np.argwhere(gt[:, :, 15] == 0)[300]
    pred[fi, fj, 15] = 7  # a pedestrian in the air
    codes = occupancy_errors(pred, gt)
    assert codes[127 - wj, wi] == WRONG
    assert codes[127 - mj, mi] == MISSED
    assert codes[127 - fj, fi] == FALSE_POSITIVE
    assert np.isin(codes, [WRONG, MISSED, FALSE_POSITIVE]).sum() == 3


def test_ignored_ground_truth_is_drawn_unobserved_and_not_scored():
    grid = np.zeros(NANO.occ_size, np.uint8)
    grid[10, 20, :] = 255
    grid[30, 40, 2] = 255
    grid[30, 40, 1] = 11
    top = top_classes(grid)
    assert top[127 - 20, 10] == 255 and top[127 - 40, 30] == 11
    assert tuple(class_palette(NANO)[255]) != BACKGROUND
    pred = np.zeros_like(grid)
    pred[10, 20, :] = 4  # predicted where nothing is scored: no error
    assert occupancy_errors(pred, grid)[127 - 20, 10] == 255


def test_perspective_shows_a_block_in_its_class_colour_and_hides_what_is_behind_a_wall():
    grid = np.zeros(NANO.occ_size, np.uint8)
    x0, y0, z0 = NANO.occ_range[:3]
    step = 0.8

    def idx(x, y):
        return int((x - x0) / step), int((y - y0) / step)

    i, j = idx(20.0, 20.0)
    grid[i : i + 6, j : j + 6, 0:6] = 4  # a car-coloured block, 3 m tall
    wi, wj = idx(-8.0, -2.0)
    grid[wi : wi + 20, wj : wj + 2, :] = 15  # a manmade wall, full height
    bi, bj = idx(0.0, 2.0)
    grid[bi : bi + 2, bj : bj + 2, 0] = 7  # a low pedestrian box behind the wall
    camera = grid_camera(NANO)
    image = paint_voxels(grid, NANO, camera)
    u, v, _ = camera.project(np.array([[20.0 + 2.4, 20.0 + 2.4, z0 + 3.0]]))  # block's top centre
    assert tuple(image[int(v[0]), int(u[0])]) == rgb(NANO, 4)
    u, v, _ = camera.project(np.array([[0.8, 2.8, z0 + 0.5]]))  # the box behind the wall
    wall = {tuple(np.round(np.array(rgb(NANO, 15)) * f).astype(int)) for f in SHADES}
    assert tuple(image[int(v[0]), int(u[0])]) in wall  # the wall in front of it, any face
    assert rgb(NANO, 7) not in colours_in(image)
    assert tuple(image[2, 2]) == BACKGROUND
    assert paint_voxels(np.zeros_like(grid), NANO, camera).min() == 255  # nothing: all white


def test_points_from_above_keep_the_highest_point_of_a_pixel():
    view = points_view(50.0, size=400)  # 0.25 m a pixel
    points = np.array(
        [[10.02, 10.02, -1.0], [10.1, 10.1, 2.0], [-20.0, 5.0, 0.0], [30.0, -30.0, 0.0]],
        np.float32,
    )
    labels = np.array([11, 4, 16, 15], np.uint8)
    image, _ = paint_points_top(points, labels, point_palette(SEG), view, dot=1)
    for (x, y, _), cls in zip(points[[1, 2, 3]], [4, 16, 15]):
        row, col = view.pixel(x, y)
        assert tuple(image[row, col]) == rgb(SEG, cls)
    nothing, _ = paint_points_top(points[:0], labels[:0], point_palette(SEG), view)  # ego, bar
    drawn = (image != nothing).any(axis=2)
    assert drawn.sum() == 3


def test_range_image_rows_follow_rings_by_elevation_and_the_nearest_point_wins():
    # ring 0 points up, ring 1 down: ring 0 must be the top row; +y (forward) in the middle
    points = np.array(
        [
            [0.0, 10.0, 2.0, 0, 0],
            [0.0, 20.0, 4.0, 0, 0],
            [0.0, 10.0, -2.0, 0, 1],
            [10.0, 0, -2, 0, 1],
        ],
        np.float32,
    )
    labels = np.array([4, 16, 11, 15], np.uint8)
    image = paint_range(points, labels, point_palette(SEG), columns=64)
    assert image.shape == (2, 64, 3)
    assert tuple(image[0, 32]) == rgb(SEG, 4)  # the nearer of the two forward points of ring 0
    assert tuple(image[1, 32]) == rgb(SEG, 11)
    assert tuple(image[1, 48]) == rgb(SEG, 15)  # +x: a quarter turn to the right
    assert (image == BACKGROUND).all(axis=2).sum() == 2 * 64 - 3


def test_point_errors_are_empty_when_labels_agree_and_skip_unlabelled(scene):
    gt = scene.labels.copy()
    gt[:50] = 0
    assert not (point_errors(gt, gt) == WRONG).any()
    pred = gt.copy()
    pred[100] = 1 if gt[100] != 1 else 2
    pred[10] = 5  # unlabelled in the ground truth: not an error
    codes = point_errors(pred, gt)
    assert np.flatnonzero(codes == WRONG).tolist() == [100]
    assert (codes[:50] == 0).all()


def test_legend_lists_the_classes_present_and_the_error_colours(scene):
    from pointocc.viz.render import compose, occupancy_layout

    pytest.importorskip("matplotlib")
    gt = scene.occupancy
    pred = gt.copy()
    pred[pred == 16] = 3  # vegetation predicted as bus
    layout = occupancy_layout(pred, NANO, gt)
    present = sorted(set(np.unique(gt)) | set(np.unique(pred)) - {0})
    names = [NANO.class_names[c] for c in present if c != 0]
    assert [n for n, _ in layout.legend][: len(names)] == names
    assert [n for n, _ in layout.legend][len(names) :] == [n for n, _ in ERRORS] + ["ego vehicle"]
    fig = compose(layout, "t")
    assert [t.get_text() for t in fig.legends[0].get_texts()] == [n for n, _ in layout.legend]
    assert "errors, from above" in [p.title for row in layout.rows for p in row]


def test_rendered_png_holds_the_panels_colours(scene, tmp_path):
    from pointocc.viz.render import render

    image_io = pytest.importorskip("matplotlib.image")
    gt = scene.occupancy
    doc = render(tmp_path / "occ.png", NANO, gt, gt, title="same")
    png = (image_io.imread(tmp_path / "occ.png")[:, :, :3] * 255).round().astype(np.uint8)
    found = colours_in(png)
    for cls in np.unique(gt[gt != 0]):
        assert rgb(NANO, cls) in found, NANO.class_names[cls]
    assert doc["panels"][:3] == ["prediction, from above", "ground truth, from above",
                                 "errors, from above"]  # fmt: skip
    with pytest.raises(ValueError, match=r"expected shape \[128, 128, 16\]"):
        render(tmp_path / "bad.png", NANO, gt[:64], None)
    with pytest.raises(ValueError, match="written as .png"):
        render(tmp_path / "bad.jpg", NANO, gt, None)


def test_segmentation_layout_has_top_and_range_views(scene):
    from pointocc.viz.render import segmentation_layout

    layout = segmentation_layout(scene.points, scene.labels, SEG, scene.labels)
    errors = layout.panel("errors, range image").image
    assert ERROR_RGB["wrong class"] not in colours_in(errors)
    assert rgb(SEG, 11) in colours_in(layout.panel("prediction, range image").image)
    assert [n for n, _ in layout.legend][-3:] == ["correct", "wrong class", "ego vehicle"]


def test_missing_matplotlib_is_one_line_naming_the_extra(monkeypatch):
    from pointocc.viz.render import require_matplotlib

    monkeypatch.setitem(sys.modules, "matplotlib", None)
    monkeypatch.setitem(sys.modules, "matplotlib.figure", None)
    with pytest.raises(RuntimeError, match=r"pip install 'pointocc\[plot\]'") as err:
        require_matplotlib()
    assert "\n" not in str(err.value)


def test_grid_view_maps_metres_to_pixels():
    view = grid_view(get_config("occ"), 1)
    assert view.shape == (512, 512)
    assert view.pixel(-51.2, 51.2 - 1e-9) == (0, 0)  # top-left corner: x min, y max
    assert view.pixel(0.1, -0.1) == (256, 256)
