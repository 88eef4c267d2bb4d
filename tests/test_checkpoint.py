"""Checkpoints: the original's key names load with strict=True; our files round-trip."""

import json

import pytest
import torch

from pointocc.model import CheckpointError, PointOcc, load_checkpoint, save_checkpoint
from pointocc_runtime.config import PoolingMismatchError, get_config


def original_keys(config) -> dict[str, tuple[int, ...]]:
    """Every state-dict entry of the authors' model and its shape, written from the original's
    module layout and the config alone (not from this package's modules)."""
    c, k = config.point_channels, config.groups
    keys: dict[str, tuple[int, ...]] = {}
    t = "lidar_tokenizer."
    widths = [10, 64, 128, 256]
    for i, n in zip((0, 2, 5, 8), widths):
        keys[f"{t}point_mlp.{i}.weight"] = (n,)
        keys[f"{t}point_mlp.{i}.bias"] = (n,)
    for i, (a, b) in zip((1, 4, 7, 10), [(10, 64), (64, 128), (128, 256), (256, c)]):
        keys[f"{t}point_mlp.{i}.weight"] = (b, a)
        keys[f"{t}point_mlp.{i}.bias"] = (b,)
    for plane in ("mlp_xy", "mlp_yz", "mlp_zx"):
        keys[f"{t}{plane}.0.weight"] = (c, k * c)
        keys[f"{t}{plane}.0.bias"] = (c,)
        keys[f"{t}{plane}.2.weight"] = (c, c)
        keys[f"{t}{plane}.2.bias"] = (c,)
    b = "lidar_backbone."
    d = config.embed_dims
    keys[f"{b}patch_embed_lidar.projection.weight"] = (d, c, 4, 4)
    keys[f"{b}patch_embed_lidar.projection.bias"] = (d,)
    keys[f"{b}patch_embed_lidar.norm.weight"] = (d,)
    keys[f"{b}patch_embed_lidar.norm.bias"] = (d,)
    w = config.window_size
    for s, (depth, heads) in enumerate(zip(config.depths, config.num_heads)):
        dim = d * 2**s
        for blk in range(depth):
            p = f"{b}stages.{s}.blocks.{blk}."
            for n in ("norm1", "norm2"):
                keys[p + n + ".weight"] = (dim,)
                keys[p + n + ".bias"] = (dim,)
            keys[p + "attn.w_msa.qkv.weight"] = (3 * dim, dim)
            keys[p + "attn.w_msa.qkv.bias"] = (3 * dim,)
            keys[p + "attn.w_msa.proj.weight"] = (dim, dim)
            keys[p + "attn.w_msa.proj.bias"] = (dim,)
            keys[p + "attn.w_msa.relative_position_bias_table"] = ((2 * w - 1) ** 2, heads)
            keys[p + "attn.w_msa.relative_position_index"] = (w * w, w * w)
            keys[p + "ffn.layers.0.0.weight"] = (4 * dim, dim)
            keys[p + "ffn.layers.0.0.bias"] = (4 * dim,)
            keys[p + "ffn.layers.1.weight"] = (dim, 4 * dim)
            keys[p + "ffn.layers.1.bias"] = (dim,)
        if s < 3:
            keys[f"{b}stages.{s}.downsample.norm.weight"] = (4 * dim,)
            keys[f"{b}stages.{s}.downsample.norm.bias"] = (4 * dim,)
            keys[f"{b}stages.{s}.downsample.reduction.weight"] = (2 * dim, 4 * dim)
    for i in (1, 2, 3):
        keys[f"{b}norm{i}.weight"] = (d * 2**i,)
        keys[f"{b}norm{i}.bias"] = (d * 2**i,)
    f = config.neck_channels
    n = "lidar_neck."
    d1, d2, d3 = d * 2, d * 4, d * 8
    for i, (cin, kernel) in enumerate([(d1 + f, 1), (d2 + d3, 1)]):
        keys[f"{n}lateral_convs.{i}.conv.weight"] = (f, cin, kernel, kernel)
        keys[f"{n}lateral_convs.{i}.bn.weight"] = (f,)
        keys[f"{n}lateral_convs.{i}.bn.bias"] = (f,)
        keys[f"{n}fpn_convs.{i}.conv.weight"] = (f, f, 3, 3)
        keys[f"{n}fpn_convs.{i}.bn.weight"] = (f,)
        keys[f"{n}fpn_convs.{i}.bn.bias"] = (f,)
    h = "tpv_aggregator."
    keys[f"{h}decoder.0.weight"] = (config.head_hidden, f)
    keys[f"{h}decoder.0.bias"] = (config.head_hidden,)
    keys[f"{h}decoder.2.weight"] = (f, config.head_hidden)
    keys[f"{h}decoder.2.bias"] = (f,)
    keys[f"{h}classifier.weight"] = (config.num_classes, f)
    keys[f"{h}classifier.bias"] = (config.num_classes,)
    return keys


def fake_original_state(config, prefix: str = "") -> dict[str, torch.Tensor]:
    gen = torch.Generator().manual_seed(0)
    model = PointOcc(config)  # only for the relative_position_index values
    state = {}
    for key, shape in original_keys(config).items():
        if key.endswith("relative_position_index"):
            state[prefix + key] = model.state_dict()[key].clone()
        else:
            state[prefix + key] = torch.randn(shape, generator=gen)
    return state


def test_paper_configs_have_233_entries_and_the_original_parameter_counts():
    for name, params in (("occ", 29_342_815), ("seg", 32_473_055)):
        with torch.device("meta"):
            model = PointOcc(get_config(name))
        assert sum(p.numel() for p in model.parameters()) == params
        assert len(model.state_dict()) == 233
        expected = original_keys(get_config(name))
        assert {k: tuple(v.shape) for k, v in model.state_dict().items()} == expected


@pytest.mark.parametrize("prefix", ["", "module."])
@pytest.mark.parametrize("name", ["nano-occ", "nano-seg"])
def test_original_state_dict_loads_strictly(name, prefix):
    config = get_config(name)
    state = fake_original_state(config, prefix)
    model = PointOcc(config)
    model.load_original({"state_dict": state, "optimizer": {}, "epoch": 3, "global_iter": 10})
    ours = model.state_dict()
    for key, value in state.items():
        assert torch.equal(ours[key[len(prefix) :]], value), key


def test_checkpoint_of_another_config_is_refused_with_a_hint():
    state = fake_original_state(get_config("nano-occ"))
    with pytest.raises(CheckpointError, match="does not fit config 'nano-seg'"):
        PointOcc(get_config("nano-seg")).load_original(state)


def test_save_and_load_round_trip_keeps_config_and_weights(tmp_path):
    torch.manual_seed(0)
    model = PointOcc(get_config("nano-seg"))
    path = tmp_path / "model.pt"
    save_checkpoint(model, str(path), epoch=2)
    assert [p.name for p in tmp_path.iterdir()] == ["model.pt"]  # no temporary file left
    loaded = load_checkpoint(str(path))
    assert loaded.config == model.config
    for (k, a), b in zip(model.state_dict().items(), loaded.state_dict().values()):
        assert torch.equal(a, b), k


def test_a_checkpoint_of_one_variant_is_refused_for_another_naming_both(tmp_path):
    """The quarter partition has the same weight shapes (the partition sizes no weight), so only
    the configs tell them apart: a checkpoint loads into its own variant only."""
    torch.manual_seed(0)
    model = PointOcc(get_config("nano-seg"))
    path = tmp_path / "nano-seg.pt"
    save_checkpoint(model, str(path))
    other = get_config("nano-seg").replace(name="nano-seg-t", grid_size=(32, 22, 8))
    assert PointOcc(other).load_original(torch.load(path, weights_only=True)) is None  # fits
    with pytest.raises(CheckpointError, match="holds a 'nano-seg' model, not 'nano-seg-t' "
                       r"\(they differ in grid_size, name\)"):  # fmt: skip
        load_checkpoint(str(path), other)
    assert load_checkpoint(str(path), get_config("nano-seg")).config == get_config("nano-seg")


def test_original_checkpoint_without_config_needs_one(tmp_path):
    config = get_config("nano-occ")
    path = tmp_path / "epoch_24.pth"
    torch.save({"state_dict": fake_original_state(config, "module.")}, path)
    with pytest.raises(CheckpointError, match="pass the config"):
        load_checkpoint(str(path))
    assert load_checkpoint(str(path), config).config == config


def test_checkpoint_with_the_old_partial_pooling_floor_is_refused(tmp_path):
    """A checkpoint written when only some planes were floored at 0 holds weights trained for
    another function: loading it fails and says to retrain, never runs with today's pooling."""
    torch.manual_seed(0)
    model = PointOcc(get_config("nano-occ"))
    path = tmp_path / "old.pt"
    save_checkpoint(model, str(path))
    payload = torch.load(path, weights_only=True)
    config = json.loads(payload["config"])
    del config["pooling"]
    config["pool_zero_floor"] = [False, True, True]
    payload["config"] = json.dumps(config)
    torch.save(payload, path)
    with pytest.raises(PoolingMismatchError, match="hw plane.*retrain"):
        load_checkpoint(str(path))
