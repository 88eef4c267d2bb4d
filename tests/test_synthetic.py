"""Synthetic street scenes: determinism, value ranges, coverage, geometry and ground truth.

Most tests use a 0.4 m grid (256 x 256 x 20) over the OpenOccupancy range to stay fast; the
default 512 x 512 x 40 grid is built by the shape and timing tests.
"""

import subprocess
import sys

import numpy as np
import pytest

from pointocc.data import synthetic
from pointocc.data.synthetic import Scene, make_scene, scenes
from pointocc_runtime.config import NUSCENES16_CLASSES, PointOccConfig

SMALL = (256, 256, 20)
RANGE = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)
ROAD_Z = -synthetic.SENSOR_HEIGHT
BOX_CLASSES = range(1, 11)


@pytest.fixture(scope="module")
def small_scenes() -> dict[int, Scene]:
    """Seeds 0..9 on the 0.4 m grid (about 0.07 s each)."""
    return {seed: make_scene(seed, occ_size=SMALL) for seed in range(10)}


def voxel_of(points: np.ndarray, size: tuple, bounds: tuple) -> tuple[np.ndarray, np.ndarray]:
    """Voxel index [N, 3] of each point and whether it lies inside the grid."""
    lo, hi = np.array(bounds[:3]), np.array(bounds[3:])
    idx = np.floor((points[:, :3] - lo) / ((hi - lo) / np.array(size))).astype(np.int64)
    return idx, np.all((idx >= 0) & (idx < np.array(size)), axis=1)


def in_box(points: np.ndarray, box: np.ndarray, tol: float) -> np.ndarray:
    """Whether points [N, 3] lie in a box (x, y, z_bottom, length, width, height, yaw) + tol."""
    x, y, z0, ln, wd, ht, yaw = box
    dx, dy = points[:, 0] - x, points[:, 1] - y
    along = np.cos(yaw) * dx + np.sin(yaw) * dy
    across = -np.sin(yaw) * dx + np.cos(yaw) * dy
    return (
        (np.abs(along) <= 0.5 * ln + tol)
        & (np.abs(across) <= 0.5 * wd + tol)
        & (points[:, 2] >= z0 - tol)
        & (points[:, 2] <= z0 + ht + tol)
    )


def test_class_constants_follow_the_nuscenes16_names():
    # The module's ids must be the project's class table, or labels would silently shift.
    names = {
        "barrier": synthetic.BARRIER,
        "bicycle": synthetic.BICYCLE,
        "bus": synthetic.BUS,
        "car": synthetic.CAR,
        "construction_vehicle": synthetic.CONSTRUCTION_VEHICLE,
        "motorcycle": synthetic.MOTORCYCLE,
        "pedestrian": synthetic.PEDESTRIAN,
        "traffic_cone": synthetic.TRAFFIC_CONE,
        "trailer": synthetic.TRAILER,
        "truck": synthetic.TRUCK,
        "driveable_surface": synthetic.DRIVEABLE_SURFACE,
        "other_flat": synthetic.OTHER_FLAT,
        "sidewalk": synthetic.SIDEWALK,
        "terrain": synthetic.TERRAIN,
        "manmade": synthetic.MANMADE,
        "vegetation": synthetic.VEGETATION,
    }
    assert {n: NUSCENES16_CLASSES.index(n) for n in names} == names


def test_same_seed_gives_identical_arrays_and_other_seeds_differ(small_scenes):
    a, b = small_scenes[3], make_scene(3, occ_size=SMALL)
    for field in ("points", "labels", "occupancy", "boxes", "box_labels"):
        assert np.array_equal(getattr(a, field), getattr(b, field)), field
    assert a.seed == 3
    c = small_scenes[4]
    assert a.points.shape != c.points.shape or not np.array_equal(a.points, c.points)
    assert not np.array_equal(a.occupancy, c.occupancy)
    assert not np.array_equal(a.boxes[:5], c.boxes[:5])


def test_layout_does_not_depend_on_sensor_or_grid_options(small_scenes):
    # Same street whatever the resolution: the boxes match exactly, only the sampling changes.
    coarse = make_scene(3, occ_size=(64, 64, 8), beams=16, azimuth_steps=400, max_range=40.0)
    assert np.array_equal(coarse.boxes, small_scenes[3].boxes)
    assert len(coarse.points) < len(small_scenes[3].points) / 2


def test_default_grid_shape_dtypes_and_value_ranges():
    scene = make_scene(0)
    cfg = PointOccConfig(name="occ", task="occ")
    assert scene.occupancy.shape == cfg.occ_size == (512, 512, 40)
    assert cfg.occ_range == RANGE
    assert scene.occupancy.dtype == np.uint8 and scene.occupancy.max() <= 16
    p = scene.points
    assert p.dtype == np.float32 and p.ndim == 2 and p.shape[1] == 5
    assert scene.labels.dtype == np.uint8 and scene.labels.shape == (len(p),)
    assert scene.labels.min() >= 1 and scene.labels.max() <= 16
    ring, inten = p[:, 4], p[:, 3]
    assert np.array_equal(ring, np.round(ring)) and ring.min() == 0 and ring.max() == 31
    assert np.array_equal(inten, np.round(inten)) and inten.min() >= 0 and inten.max() <= 255
    assert np.isfinite(p).all()
    assert scene.boxes.dtype == np.float32 and scene.boxes.shape == (len(scene.box_labels), 7)
    assert set(np.unique(scene.box_labels)) <= set(BOX_CLASSES)
    # Frozen scene: the arrays cannot be changed in place by a consumer by accident.
    with pytest.raises(ValueError):
        scene.points[0, 0] = 1.0


def test_point_count_and_beam_layout_look_like_a_nuscenes_key_frame(small_scenes):
    for scene in small_scenes.values():
        assert 20_000 <= len(scene.points) <= 40_000
    p = small_scenes[0].points
    elevation = np.degrees(np.arctan2(p[:, 2], np.hypot(p[:, 0], p[:, 1])))
    medians = [np.median(elevation[p[:, 4] == ring]) for ring in range(32)]
    # Ring 0 is the lowest beam, ring 31 the highest, about 1.33 degrees apart.
    assert medians[0] == pytest.approx(-30.67, abs=0.1)
    assert medians[31] == pytest.approx(10.67, abs=0.1)
    assert np.all(np.diff(medians) > 1.2)
    # Every downward ray meets the ground within range, so those rings lose only dropout.
    counts = np.bincount(p[:, 4].astype(int), minlength=32)
    assert counts[:20].min() >= 0.93 * 1084 and counts.max() <= 1084


def test_classes_appear_in_every_scene_and_all_sixteen_over_ten_seeds(small_scenes):
    seen = set()
    for scene in small_scenes.values():
        present = set(np.unique(scene.labels).tolist())
        assert len(present) >= 8, sorted(present)
        assert {4, 7, 11, 13, 15, 16} <= present  # car, pedestrian, road, walk, manmade, trees
        seen |= present
    assert seen == set(range(1, 17))


def test_ground_points_lie_on_their_surfaces(small_scenes):
    for scene in small_scenes.values():
        z, labels = scene.points[:, 2], scene.labels
        road = z[labels == synthetic.DRIVEABLE_SURFACE]
        assert np.abs(road - ROAD_Z).max() < 0.1
        # Sidewalks sit one kerb (0.10-0.18 m) above the road; nothing returns from under it.
        walk = np.median(z[labels == synthetic.SIDEWALK])
        assert 0.08 < walk - ROAD_Z < 0.2
        assert z.min() > ROAD_Z - 0.1


def test_no_point_beyond_max_range_and_rings_follow_beams():
    scene = make_scene(1, occ_size=(64, 64, 8), beams=16, azimuth_steps=600, max_range=30.0)
    p = scene.points
    assert np.linalg.norm(p[:, :3], axis=1).max() <= 30.0
    assert p[:, 4].max() == 15
    assert np.linalg.norm(make_scene(1, occ_size=(64, 64, 8)).points[:, :3], axis=1).max() <= 70.0


def test_points_of_instance_classes_lie_on_their_class_boxes(small_scenes):
    checked = 0
    for scene in small_scenes.values():
        for cls in BOX_CLASSES:
            pts = scene.points[scene.labels == cls, :3]
            boxes = scene.boxes[scene.box_labels == cls]
            if not len(pts):
                continue
            inside = np.zeros(len(pts), bool)
            for box in boxes:
                inside |= in_box(pts, box, tol=0.15)  # 7.5 sigma of the range noise
            assert inside.all(), (cls, int((~inside).sum()))
            checked += len(pts)
    assert checked > 10_000


@pytest.mark.parametrize("size", [SMALL, (512, 512, 40)])
def test_occupancy_agrees_with_the_points(small_scenes, size):
    for seed in (0, 5):
        scene = small_scenes[seed] if size == SMALL else make_scene(seed)
        idx, inside = voxel_of(scene.points, size, RANGE)
        assert inside.mean() > 0.8
        values = scene.occupancy[tuple(idx[inside].T)]
        assert (values > 0).mean() >= 0.9
        assert (values == scene.labels[inside]).mean() >= 0.8


def test_occupancy_is_a_thin_ground_layer_under_solid_objects(small_scenes):
    occ = small_scenes[2].occupancy
    road_layer = int((ROAD_Z - RANGE[2]) // 0.4)
    _, _, k = np.nonzero(occ == synthetic.DRIVEABLE_SURFACE)
    assert (k == road_layer).mean() > 0.9  # the road is one voxel layer at its height
    assert not occ[:, :, : road_layer - 2].any()  # nothing deep under the ground
    # Objects are filled: a car or building column holds more than a surface voxel.
    for cls in (synthetic.CAR, synthetic.MANMADE):
        per_column = (occ == cls).sum(axis=2)
        assert np.median(per_column[per_column > 0]) >= 3


def test_occupied_object_voxels_stay_inside_their_boxes(small_scenes):
    scene = small_scenes[0]
    lo, vox = np.array(RANGE[:3]), 0.4
    for cls in (synthetic.CAR, synthetic.PEDESTRIAN, synthetic.BUS):
        centres = lo + (np.argwhere(scene.occupancy == cls) + 0.5) * vox
        inside = np.zeros(len(centres), bool)
        for box in scene.boxes[scene.box_labels == cls]:
            inside |= in_box(centres, box, tol=vox * 0.75)  # a voxel may just touch the box
        assert len(centres) and inside.all(), cls


def test_ray_primitive_hits_match_brute_force_marching():
    # The closed-form entry distances against marching 2 mm steps along rays through random
    # boxes, cylinders and ellipsoids placed 3-12 m out.
    rng = np.random.default_rng(0)
    n = 300
    az, el = rng.uniform(-np.pi, np.pi, n), rng.uniform(-0.5, 0.2, n)
    d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], 1)
    centre = d * rng.uniform(3.0, 12.0, (n, 1)) + rng.normal(0, 0.4, (n, 3))
    t = np.arange(0.0, 16.0, 0.002)
    p = d[:, None, :] * t[None, :, None] - centre[:, None, :]

    yaw = rng.uniform(-np.pi, np.pi, n)
    half = rng.uniform(0.2, 1.5, (n, 3))
    boxes = np.concatenate([centre, half, yaw[:, None]], 1)
    along = np.cos(yaw)[:, None] * p[..., 0] + np.sin(yaw)[:, None] * p[..., 1]
    across = -np.sin(yaw)[:, None] * p[..., 0] + np.cos(yaw)[:, None] * p[..., 1]
    box_in = (
        (np.abs(along) <= half[:, None, 0])
        & (np.abs(across) <= half[:, None, 1])
        & (np.abs(p[..., 2]) <= half[:, None, 2])
    )
    radius = rng.uniform(0.1, 1.0, n)
    cyls = np.stack(
        [centre[:, 0], centre[:, 1], centre[:, 2] - half[:, 2], centre[:, 2] + half[:, 2], radius],
        1,
    )
    cyl_in = (np.hypot(p[..., 0], p[..., 1]) <= radius[:, None]) & (
        np.abs(p[..., 2]) <= half[:, None, 2]
    )
    ell_in = ((p / half[:, None, :]) ** 2).sum(-1) <= 1.0
    ells = np.concatenate([centre, half], 1)

    for hit, params, solid in (
        (synthetic._hit_boxes, boxes, box_in),
        (synthetic._hit_cylinders, cyls, cyl_in),
        (synthetic._hit_ellipsoids, ells, ell_in),
    ):
        expected = np.where(solid.any(1), t[np.argmax(solid, 1)], np.inf)
        got = hit(d, params)
        # Hit or miss agree except for grazing rays whose chord is shorter than a march step.
        assert (np.isinf(got) == np.isinf(expected)).mean() >= 0.99, hit.__name__
        both = np.isfinite(got) & np.isfinite(expected)
        assert both.sum() > 100
        assert np.abs(got[both] - expected[both]).max() < 0.01, hit.__name__


def test_ground_hits_match_brute_force_marching():
    # March 5 mm steps down random rays over a random street (kerbs, terrain bumps included).
    for seed in (1, 2):
        street = synthetic._make_street(np.random.default_rng(seed), synthetic.SENSOR_HEIGHT)
        rng = np.random.default_rng(seed)
        az, el = rng.uniform(-np.pi, np.pi, 200), np.radians(rng.uniform(-30.0, -3.0, 200))
        d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], 1)
        t = np.arange(0.0, 45.0, 0.005)
        height, _ = street.ground(d[:, None, 0] * t, d[:, None, 1] * t)
        expected = t[np.argmax(d[:, None, 2] * t <= height, axis=1)]
        got, cls, _ = synthetic._hit_ground(street, d, np.full(200, np.inf), 70.0)
        # A ray that skims a terrain bump by millimetres between two march samples may be
        # missed there and land farther on; such grazes must stay rare.
        assert (np.abs(got - expected) < 0.01).mean() >= 0.98
        assert np.all(got >= expected - 0.01)
        assert np.array_equal(cls, street.ground(d[:, 0] * got, d[:, 1] * got)[1])


def test_scenes_yields_consecutive_seeds(small_scenes):
    got = list(scenes(2, seed=3, occ_size=SMALL))
    assert [s.seed for s in got] == [3, 4]
    assert np.array_equal(got[1].points, small_scenes[4].points)


def test_bad_arguments_are_rejected():
    with pytest.raises(ValueError):
        make_scene(-1)
    with pytest.raises(ValueError):
        make_scene(0, beams=0)


def test_module_does_not_import_torch():
    code = "import sys, pointocc.data.synthetic; sys.exit('torch' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0
