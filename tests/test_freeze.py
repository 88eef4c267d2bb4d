"""Frozen Swin weights (`pointocc.freeze`, `train --freeze`): tested by what freezing does.

Frozen tensors stay bitwise unchanged through optimiser steps (weight decay included) while the
others move; the learnable count is the sum over the unfrozen parameters; the paper's seg model
gives the paper's learnable counts (24M / 15M / 7M against 32M, as the paper rounds them).
"""

from __future__ import annotations

import json

import pytest
import torch

from pointocc.cli import main
from pointocc.data.sources import open_source
from pointocc.freeze import FREEZE_PARTS, freeze, frozen_names, learnable_count, parse_freeze
from pointocc.model import PointOcc
from pointocc.train import Trainer, TrainSettings
from pointocc_runtime.config import get_config


def meta_model(name: str) -> PointOcc:
    with torch.device("meta"):
        return PointOcc(get_config(name))


def test_parse_freeze_sorts_and_refuses_unknown_parts():
    assert parse_freeze("ffn,attn") == parse_freeze(["attn", "ffn"]) == ("attn", "ffn")
    assert parse_freeze("attn") == ("attn",) and parse_freeze("") == parse_freeze(None) == ()
    with pytest.raises(ValueError, match="cannot freeze mlp: choose attn, ffn or attn,ffn"):
        parse_freeze("attn,mlp")


@pytest.mark.parametrize("parts", [("attn",), ("ffn",), ("attn", "ffn")])
def test_frozen_names_are_exactly_the_swin_blocks_parts(parts):
    model = meta_model("nano-seg")
    names = set(frozen_names(model, parts))
    fragments = [FREEZE_PARTS[p] for p in parts]
    expected = {
        n
        for n, _ in model.named_parameters()
        if ".blocks." in n and n.startswith("lidar_backbone") and any(f in n for f in fragments)
    }
    assert names == expected and names  # every block's, and nothing outside the blocks
    assert not any(n.startswith(("lidar_tokenizer", "lidar_neck", "tpv_aggregator")) for n in names)
    total = sum(p.numel() for p in model.parameters())
    sizes = dict((n, p.numel()) for n, p in model.named_parameters())
    freeze(model, parts)
    assert learnable_count(model) == total - sum(sizes[n] for n in names)


@pytest.mark.parametrize(
    "parts, paper_millions", [((), 32), (("attn",), 24), (("ffn",), 15), (("attn", "ffn"), 7)]
)
def test_the_paper_seg_models_learnable_parameters_are_the_papers(parts, paper_millions):
    model = meta_model("seg")
    freeze(model, parts)
    assert round(learnable_count(model) / 1e6) == paper_millions


def test_frozen_weights_are_bitwise_unchanged_by_training_and_resume_checks_them(tmp_path):
    config = get_config("nano-seg")
    source = open_source("synthetic:2", config)
    quiet = {"log": lambda s: None}
    settings = TrainSettings(iters=2, warmup_iters=0, log_every=100, freeze=("attn",))
    trainer = Trainer(config, source, tmp_path / "frozen", settings, **quiet)
    before = {n: p.detach().clone() for n, p in trainer.model.named_parameters()}
    frozen = set(frozen_names(trainer.model, ("attn",)))
    assert all(not p.requires_grad for n, p in trainer.model.named_parameters() if n in frozen)
    trainer.fit()
    after = dict(trainer.model.named_parameters())
    for name in frozen:
        assert torch.equal(after[name], before[name]), name
    moved = [n for n in before if n not in frozen and not torch.equal(after[n], before[n])]
    assert any(".ffn." in n for n in moved) and any(n.startswith("tpv_aggregator") for n in moved)
    unfrozen = Trainer(config, source, tmp_path / "x", TrainSettings(iters=2), **quiet)
    with pytest.raises(ValueError, match="trained with --freeze attn; resume with the same, not"):
        unfrozen.resume(tmp_path / "frozen" / "last.pt")


def test_info_counts_the_learnable_parameters(capsys):
    assert main(["info", "--config", "nano-seg", "--freeze", "ffn", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    model = meta_model("nano-seg")
    freeze(model, ("ffn",))
    assert doc["learnable"] == {"freeze": ["ffn"], "params": learnable_count(model)}
    assert doc["learnable"]["params"] < doc["params"]["total"]
