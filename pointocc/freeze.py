"""Frozen backbone weights, the paper's ablation of which Swin weights are learnt.

The paper trains segmentation with the (ImageNet-initialised) Swin-T's attention weights, its
feed-forward weights, or both kept frozen, and reports the learnable parameters of each (24M /
15M / 7M against 32M). Here a part names the weights of every Swin block:

    attn  the window attention: relative position bias tables, qkv and output projections
    ffn   the feed-forward network: its two Linear layers

Everything else (patch embedding, the blocks' LayerNorms, patch merging, the stages' norms, the
projector, the neck, the head) stays learnable. A frozen tensor gets no gradient, so neither the
optimiser's update nor its weight decay touches it: it keeps its initial (or ImageNet) values
bit for bit.
"""

from __future__ import annotations

from collections.abc import Iterable

from torch import nn

#: Part -> the name fragment of its parameters inside a Swin block.
FREEZE_PARTS = {"attn": ".attn.", "ffn": ".ffn."}
#: Where the Swin blocks live in `PointOcc`.
BLOCKS = "lidar_backbone.stages."


def parse_freeze(text: str | Iterable[str] | None) -> tuple[str, ...]:
    """ "attn", "ffn", "attn,ffn" (or a sequence of them) -> the sorted parts; "" or None -> ()."""
    if text is None:
        return ()
    parts = [p.strip() for p in text.split(",")] if isinstance(text, str) else list(text)
    parts = [p for p in parts if p]
    unknown = sorted(set(parts) - set(FREEZE_PARTS))
    if unknown:
        raise ValueError(
            f"cannot freeze {', '.join(unknown)}: choose attn, ffn or attn,ffn (the Swin blocks' "
            "attention and feed-forward weights)"
        )
    return tuple(sorted(set(parts)))


def frozen_names(model: nn.Module, parts: Iterable[str]) -> list[str]:
    """The parameter names that freezing `parts` of the model's Swin blocks covers."""
    fragments = [FREEZE_PARTS[p] for p in parse_freeze(parts)]
    return [
        name
        for name, _ in model.named_parameters()
        if name.startswith(BLOCKS) and any(f in name for f in fragments)
    ]


def freeze(model: nn.Module, parts: Iterable[str]) -> list[str]:
    """Set requires_grad False on those parameters; returns their names."""
    names = frozen_names(model, parts)
    params = dict(model.named_parameters())
    for name in names:
        params[name].requires_grad_(False)
    return names


def learnable_count(model: nn.Module) -> int:
    """Parameters the optimiser updates (requires_grad)."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)
