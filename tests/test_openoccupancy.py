"""OpenOccupancy's ground truth resampled onto other grids: majority, ties, noise, crops and
cell faces, against a loop reference."""

from __future__ import annotations

import json
import math
from collections import Counter
from fractions import Fraction

import numpy as np
import pytest
from fake_nuscenes import make_dataroot

from pointocc.data.nuscenes import (
    OPENOCCUPANCY_RANGE,
    OPENOCCUPANCY_SIZE,
    NuScenesSource,
    openoccupancy_dense,
    openoccupancy_resampled,
)
from pointocc.data.sources import SourceError, open_source
from pointocc_runtime.config import get_config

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
