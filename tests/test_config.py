"""Configs: presets, JSON round trip, size checks, and the original's parameter counts."""

import json

import pytest

from pointocc_runtime.config import (
    POOLING,
    PRESETS,
    ConfigError,
    PointOccConfig,
    PoolingMismatchError,
    get_config,
)


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_json_round_trip_is_identity(name):
    config = get_config(name)
    text = config.to_json()
    assert PointOccConfig.from_json(text) == config
    assert json.loads(text)["name"] == name


def test_paper_presets_match_the_spec():
    occ, seg = get_config("occ"), get_config("seg")
    assert occ.grid_size == seg.grid_size == (480, 360, 32)
    assert (occ.point_channels, occ.groups) == (128, 8)
    assert (seg.point_channels, seg.groups) == (256, 16)
    # group sizes: occupancy z 4, rho 60, phi 45; segmentation z 2, rho 30, phi int(360/16) = 22
    assert [occ.group_size(a) for a in (2, 0, 1)] == [4, 60, 45]
    assert [seg.group_size(a) for a in (2, 0, 1)] == [2, 30, 22]
    # spconv's SparseMaxPool3d floors every pooled value at 0, on every plane of every preset
    assert all(config.pooling == POOLING == "spconv-max-floor0" for config in PRESETS.values())
    assert get_config("occ-s").grid_size == (240, 180, 16)
    assert get_config("occ-t").grid_size == (120, 90, 8)
    assert occ.occ_coarse_size == (256, 256, 20)


@pytest.mark.parametrize(
    "name, grid, groups",
    [("seg-s", (240, 180, 16), 16), ("seg-t", (120, 90, 8), 8), ("seg-k1", (480, 360, 32), 1),
     ("seg-k4", (480, 360, 32), 4)],
)  # fmt: skip
def test_the_segmentation_ablations_change_only_their_row(name, grid, groups):
    """Each preset of the paper's resolution and group-size tables is seg with its row's
    partition or K, nothing else."""
    config = get_config(name)
    assert (config.grid_size, config.groups) == (grid, groups)
    assert config == get_config("seg").replace(name=name, grid_size=grid, groups=groups)
    assert min(config.group_size(a) for a in range(3)) >= 1


def test_the_group_count_sets_the_plane_mlp_width_and_nothing_else():
    """K changes the projector's plane MLP input (K x C) only: the same state-dict names, fewer
    parameters in exactly those weights."""
    import torch

    from pointocc.model import PointOcc

    with torch.device("meta"):
        full, k4 = PointOcc(get_config("seg")), PointOcc(get_config("seg-k4"))
    a, b = full.state_dict(), k4.state_dict()
    assert list(a) == list(b)
    changed = sorted(k for k in a if a[k].shape != b[k].shape)
    # the first layer of each plane's MLP reads K groups of C = 256 channels
    assert changed == [f"lidar_tokenizer.mlp_{p}.0.weight" for p in ("xy", "yz", "zx")]
    for k in changed:
        assert tuple(a[k].shape) == (256, 16 * 256) and tuple(b[k].shape) == (256, 4 * 256)


def test_derived_plane_and_stage_shapes():
    occ = get_config("occ")
    assert occ.plane_shape("hw") == (480, 360)
    assert occ.plane_shape("wd") == (360, 32)
    assert occ.plane_shape("dh") == (32, 480)
    assert occ.stage_shapes("wd") == [(360, 32), (180, 16), (90, 8), (45, 4)]
    assert occ.stage_shapes("dh") == [(32, 480), (16, 240), (8, 120), (4, 60)]
    assert occ.tpv_shape("hw") == (240, 180)


@pytest.mark.parametrize(
    "changes, message",
    [
        ({"grid_size": (481, 360, 32)}, "odd"),
        ({"task": "detection"}, "task"),
        ({"group_remainder": "error", "groups": 16}, "not divisible by groups"),
        ({"num_heads": (5, 6, 12, 24)}, "not divisible by its 5 heads"),
        ({"range_max": (0.0, 3.0, 3.0)}, "must exceed"),
        ({"num_classes": 20}, "class names"),
        ({"groups": 33}, "groups = 33"),
        ({"occ_coarse_ratio": 4}, "occ_coarse_ratio must be 2 .* or 1"),
    ],
)
def test_bad_sizes_are_rejected_with_a_reason(changes, message):
    with pytest.raises(ConfigError, match=message):
        get_config("occ").replace(**changes)


def test_unknown_preset_and_unknown_field_errors_name_the_fix():
    with pytest.raises(ConfigError, match="choose one of occ"):
        get_config("occ-xl")
    data = get_config("occ").to_dict()
    data["future_field"] = 1
    with pytest.raises(ConfigError, match="upgrade"):
        PointOccConfig.from_dict(data)


def legacy(name: str, floor: list[bool]) -> dict:
    """A config as versions before `pooling` wrote it: one floor flag per plane."""
    data = get_config(name).to_dict()
    del data["pooling"]
    data["pool_zero_floor"] = floor
    return data


@pytest.mark.parametrize(
    "floor, planes",
    [([False, True, True], "hw"), ([False, False, False], "hw/wd/dh"), ([True, True, False], "dh")],
)
def test_configs_with_the_old_partial_floor_are_refused(floor, planes):
    """Checkpoints and model directories carry their config: one written when only some planes
    were floored computes another function, and loading it says so and what to do."""
    with pytest.raises(PoolingMismatchError, match=rf"pooled the {planes} plane\(s\) without") as e:
        PointOccConfig.from_dict(legacy("occ", floor))
    assert "Re-export" in str(e.value) and "retrain" in str(e.value)
    with pytest.raises(ConfigError):  # the family of every config error
        PointOccConfig.from_json(json.dumps(legacy("nano-seg", floor)))


def test_an_old_config_that_floored_every_plane_is_todays_function():
    assert PointOccConfig.from_dict(legacy("nano-occ", [True, True, True])) == get_config(
        "nano-occ"
    )


@pytest.mark.parametrize("value", ["max", "", None])
def test_another_pooling_is_rejected(value):
    with pytest.raises(ConfigError, match="pooling must be 'spconv-max-floor0'"):
        get_config("occ").replace(pooling=value)


def test_config_is_frozen():
    with pytest.raises(AttributeError):
        get_config("occ").groups = 4
