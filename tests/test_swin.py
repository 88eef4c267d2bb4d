"""Swin backbone (docs/model.md, "Backbone") against a from-scratch reference, and ImageNet
weight loading.

The reference below re-derives every step of the original's Swin with explicit indices: each
padded token's shifted position, window, in-window offset and region label are computed one token
at a time; attention runs window by window and head by head; the relative position bias is looked
up from the offset of every token pair; 2x2 merging gathers by slicing. It reads the backbone's
weights by their state-dict names (docs/model.md) and shares no helper with `pointocc.model.swin`.

Tolerance: both sides run in float64 on O(1) activations (every output passes a LayerNorm), so they
agree to about 1e-14; ATOL = 1e-10 leaves room for summation order while every wrong reading of the
original that `test_reference_variants_are_distinguishable` tries moves outputs by more than 0.1.
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Mapping

import pytest
import torch
from torch import Tensor

from pointocc.model.swin import Swin, WeightsError, load_imagenet_swin
from pointocc_runtime.config import get_config

CONFIG = get_config("nano-occ")  # dims 16-32-64-128, heads 1-2-4-8, depths 2-2-2-2, C = 32
WINDOW = 7
SHIFT = 3  # odd blocks roll by (-3, -3)
LN_EPS = 1e-5  # nn.LayerNorm / mmcv default
MASK = -100.0
ATOL = 1e-10
BATCH = 2  # more than one plane, so the mask must broadcast over the batch correctly
# Microsoft / timm gather 2x2 neighbourhoods in this concat order: slot j holds (row, col) offset.
CONCAT = ((0, 0), (1, 0), (0, 1), (1, 1))


# ----------------------------------------------------------------------------------------------
# reference


@dataclasses.dataclass(frozen=True)
class Variant:
    """A reading of the original's Swin; the default is the faithful one, the others are plausible
    mistakes."""

    shift_sign: int = -1  # torch.roll(x, (-3, -3)); +1 rolls the wrong way, 0 never shifts
    use_mask: bool = True  # the 9-region mask in shifted blocks
    mask_on_padded: bool = True  # regions cut on the padded size (False: on the unpadded size)
    mask_padding: bool = False  # True also masks padded keys (the original does not)
    bias_transposed: bool = False  # True indexes the bias table column-offset-major
    merge_order: str = "unfold"  # "unfold" (c*4 + kh*2 + kw) or "concat" (j*C + c)


FAITHFUL = Variant()


def layer_norm(x: Tensor, weight: Tensor, bias: Tensor) -> Tensor:
    mean = x.mean(-1, keepdim=True)
    var = ((x - mean) ** 2).mean(-1, keepdim=True)
    return (x - mean) / torch.sqrt(var + LN_EPS) * weight + bias


def linear(x: Tensor, weight: Tensor, bias: Tensor | None = None) -> Tensor:
    y = x @ weight.T
    return y if bias is None else y + bias


def gelu(x: Tensor) -> Tensor:
    return 0.5 * x * (1.0 + torch.erf(x / math.sqrt(2.0)))


def band(i: int, size: int) -> int:
    """Region band of row (or column) i of the shifted frame: [0, n-7), [n-7, n-3), [n-3, n)."""
    if i < size - WINDOW:
        return 0
    return 1 if i < size - SHIFT else 2


def padded(n: int) -> int:
    return -(-n // WINDOW) * WINDOW


def window_attention(
    x: Tensor, p: Mapping[str, Tensor], prefix: str, heads: int, shifted: bool, v: Variant
) -> Tensor:
    """x (B, H, W, C) after LN1 -> attention output (B, H, W, C)."""
    b, h, w, c = x.shape
    hp, wp = padded(h), padded(w)
    xp = x.new_zeros(b, hp, wp, c)
    xp[:, :h, :w] = x  # zeros right and bottom
    shift = SHIFT if shifted else 0
    # torch.roll(x, -s) puts padded position r at (r - s) mod n; windows tile that shifted frame.
    windows: dict[tuple[int, int], list[tuple[int, int, int, int, int, bool]]] = {}
    for r in range(hp):
        for q in range(wp):
            sr, sq = (r + v.shift_sign * shift) % hp, (q + v.shift_sign * shift) % wp
            nr, nq = (hp, wp) if v.mask_on_padded else (h, w)
            label = band(sr, nr) * 3 + band(sq, nq)
            key = (sr // WINDOW, sq // WINDOW)
            windows.setdefault(key, []).append(
                (r, q, sr % WINDOW, sq % WINDOW, label, r < h and q < w)
            )
    table = p[prefix + "relative_position_bias_table"]  # ((2w-1)^2, heads)
    hd = c // heads
    out = torch.zeros_like(xp)
    for tokens in windows.values():
        rows, cols, lr, lc, label, valid = (torch.tensor(t) for t in zip(*tokens))
        xw = xp[:, rows, cols]  # (B, N, C)
        qkv = linear(xw, p[prefix + "qkv.weight"], p[prefix + "qkv.bias"])  # (B, N, [q|k|v])
        dh, dw = lr[:, None] - lr[None, :], lc[:, None] - lc[None, :]  # offset of query to key
        if v.bias_transposed:
            dh, dw = dw, dh
        index = (dh + WINDOW - 1) * (2 * WINDOW - 1) + (dw + WINDOW - 1)  # (N, N)
        extra = torch.zeros(len(tokens), len(tokens), dtype=x.dtype)
        if shift and v.use_mask:
            extra[label[:, None] != label[None, :]] = MASK
        if v.mask_padding:
            extra[:, ~valid] = MASK
        per_head = []
        for head in range(heads):
            cut = slice(head * hd, (head + 1) * hd)
            qh, kh, vh = qkv[..., cut], qkv[..., c:][..., cut], qkv[..., 2 * c :][..., cut]
            logits = (qh * hd**-0.5) @ kh.transpose(-1, -2) + table[index, head] + extra
            per_head.append(torch.softmax(logits, dim=-1) @ vh)  # (B, N, hd)
        out[:, rows, cols] = linear(
            torch.cat(per_head, -1), p[prefix + "proj.weight"], p[prefix + "proj.bias"]
        )
    return out[:, :h, :w]


def patch_embed(plane: Tensor, p: Mapping[str, Tensor]) -> Tensor:
    """(B, C, H, W) -> (B, H, W, D): 3 zeros right/bottom, 4x4 conv stride 1, LayerNorm."""
    b, cin, h, w = plane.shape
    weight = p["patch_embed_lidar.projection.weight"]  # (D, C, 4, 4)
    k = weight.shape[-1]
    xp = plane.new_zeros(b, cin, h + k - 1, w + k - 1)
    xp[:, :, :h, :w] = plane
    out = sum(
        torch.einsum("dc,bchw->bhwd", weight[:, :, i, j], xp[:, :, i : i + h, j : j + w])
        for i in range(k)
        for j in range(k)
    )
    out = out + p["patch_embed_lidar.projection.bias"]
    return layer_norm(out, p["patch_embed_lidar.norm.weight"], p["patch_embed_lidar.norm.bias"])


def pad_even(x: Tensor) -> Tensor:
    b, h, w, c = x.shape
    xp = x.new_zeros(b, h + h % 2, w + w % 2, c)
    xp[:, :h, :w] = x
    return xp


def gather_2x2(x: Tensor, order: str) -> Tensor:
    """(B, H, W, C) -> (B, ceil(H/2), ceil(W/2), 4C) in Unfold or concat order."""
    xp = pad_even(x)
    if order == "unfold":  # feature c * 4 + kh * 2 + kw
        parts = [xp[:, kh::2, kw::2] for kh in (0, 1) for kw in (0, 1)]
        return torch.stack(parts, dim=-1).flatten(-2)
    return torch.cat([xp[:, r::2, q::2] for r, q in CONCAT], dim=-1)  # feature j * C + c


def reference_swin(plane: Tensor, p: Mapping[str, Tensor], v: Variant = FAITHFUL) -> list[Tensor]:
    """(B, C, H, W) -> stages 1..3 through norm1..3, each (B, D_s, H_s, W_s)."""
    x = patch_embed(plane, p)
    outs = []
    for s, depth in enumerate(CONFIG.depths):
        for j in range(depth):
            pre = f"stages.{s}.blocks.{j}."
            y = layer_norm(x, p[pre + "norm1.weight"], p[pre + "norm1.bias"])
            x = x + window_attention(y, p, pre + "attn.w_msa.", CONFIG.num_heads[s], j % 2, v)
            y = layer_norm(x, p[pre + "norm2.weight"], p[pre + "norm2.bias"])
            y = gelu(linear(y, p[pre + "ffn.layers.0.0.weight"], p[pre + "ffn.layers.0.0.bias"]))
            x = x + linear(y, p[pre + "ffn.layers.1.weight"], p[pre + "ffn.layers.1.bias"])
        if s >= 1:
            out = layer_norm(x, p[f"norm{s}.weight"], p[f"norm{s}.bias"])
            outs.append(out.permute(0, 3, 1, 2))
        if s < len(CONFIG.depths) - 1:
            pre = f"stages.{s}.downsample."
            y = layer_norm(
                gather_2x2(x, v.merge_order), p[pre + "norm.weight"], p[pre + "norm.bias"]
            )
            x = linear(y, p[pre + "reduction.weight"])
    return outs


def reference_mask(hp: int, wp: int) -> Tensor:
    """(nW, 49, 49): windows and their tokens in raster order, -100 where region labels differ."""
    masks = []
    for a in range(hp // WINDOW):
        for b in range(wp // WINDOW):
            labels = torch.tensor(
                [
                    band(a * WINDOW + i, hp) * 3 + band(b * WINDOW + j, wp)
                    for i in range(WINDOW)
                    for j in range(WINDOW)
                ]
            )
            different = labels[:, None] != labels[None, :]
            masks.append(torch.where(different, MASK, 0.0).double())
    return torch.stack(masks)


def reference_position_index() -> Tensor:
    """(49, 49): (dh + 6) * 13 + (dw + 6) for tokens i, j of a window in row-major order."""
    index = torch.empty(WINDOW**2, WINDOW**2, dtype=torch.int64)
    for i in range(WINDOW**2):
        for j in range(WINDOW**2):
            dh, dw = i // WINDOW - j // WINDOW, i % WINDOW - j % WINDOW
            index[i, j] = (dh + WINDOW - 1) * (2 * WINDOW - 1) + (dw + WINDOW - 1)
    return index


def stage_sizes(h: int, w: int) -> list[tuple[int, int]]:
    sizes = [(h, w)]
    for _ in range(len(CONFIG.depths) - 1):
        sizes.append(((sizes[-1][0] + 1) // 2, (sizes[-1][1] + 1) // 2))
    return sizes


# ----------------------------------------------------------------------------------------------
# fixtures


def randomise(model: Swin, seed: int) -> None:
    """Every parameter random and O(1) in effect: bias tables N(0, 1), LayerNorm gains 1 + 0.3 N,
    biases 0.2 N, weights N(0, 1 / fan_in), so no term can vanish from the comparison."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in model.named_parameters():
            r = torch.randn(p.shape, generator=g, dtype=p.dtype)
            if name.endswith("relative_position_bias_table"):
                p.copy_(r)
            elif p.dim() >= 2:
                p.copy_(r / math.sqrt(p[0].numel()))
            elif name.endswith("weight"):
                p.copy_(1.0 + 0.3 * r)
            else:
                p.copy_(0.2 * r)


@pytest.fixture(scope="module")
def swin() -> Swin:
    assert CONFIG.window_size == WINDOW and CONFIG.patch_size == 4
    torch.manual_seed(0)
    model = Swin(CONFIG).double().eval()  # eval: no drop path
    randomise(model, seed=1)
    return model


def random_plane(h: int, w: int, seed: int = 2) -> Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(BATCH, CONFIG.point_channels, h, w, generator=g, dtype=torch.float64)


def max_diff(a: list[Tensor], b: list[Tensor]) -> float:
    return max((x - y).abs().max().item() for x, y in zip(a, b))


# ----------------------------------------------------------------------------------------------
# forward semantics


@pytest.mark.parametrize(
    "hw",
    [
        (45, 4),  # WD plane's last stage size at full resolution: narrow, padded on the right
        (4, 60),  # DH plane's last stage size: a single padded window row
        (17, 23),  # several windows per axis, shift mask in 6 of 12 windows at stage 0
        (14, 21),  # exact multiple of the window at stage 0 (no padding there), odd later
    ],
)
def test_backbone_matches_reference(swin, hw):
    """All three outputs equal the reference to 1e-10 (float64), with the expected shapes."""
    plane = random_plane(*hw)
    with torch.no_grad():
        got = swin(plane)
        want = reference_swin(plane, swin.state_dict())
    sizes = stage_sizes(*hw)
    assert len(got) == 3
    for s, (g, w) in enumerate(zip(got, want), start=1):
        assert g.shape == w.shape == (BATCH, CONFIG.embed_dims * 2**s, *sizes[s])
        torch.testing.assert_close(g, w, rtol=0, atol=ATOL)


@pytest.mark.parametrize(
    "variant",
    [
        Variant(shift_sign=+1),
        Variant(shift_sign=0, use_mask=False),
        Variant(use_mask=False),
        Variant(mask_on_padded=False),
        Variant(mask_padding=True),
        Variant(bias_transposed=True),
        Variant(merge_order="concat"),
    ],
    ids=lambda v: ",".join(
        f"{f.name}={getattr(v, f.name)}"
        for f in dataclasses.fields(v)
        if getattr(v, f.name) != getattr(FAITHFUL, f.name)
    ),
)
def test_reference_variants_are_distinguishable(swin, variant):
    """Each wrong reading of the original (roll direction, no shift, no mask, mask on the unpadded
    size, masked padding, transposed bias index, concat merge order) differs from the module by more
    than 0.1 at 17x23, so the 1e-10 parity above rules every one of them out."""
    plane = random_plane(17, 23)
    with torch.no_grad():
        got = swin(plane)
        wrong = reference_swin(plane, swin.state_dict(), variant)
    assert max_diff(got, wrong) > 0.1


def test_shift_mask_given_to_window_attention(swin):
    """Even blocks attend without a mask; odd blocks get the 9-region mask of the padded size,
    exactly 0 within a region and -100 across, for windows in raster order (padded tokens are
    not masked: their rows and columns carry only region values)."""
    captured: dict[tuple[int, int], Tensor | None] = {}
    handles = []
    for s, stage in enumerate(swin.stages):
        for j, block in enumerate(stage.blocks):

            def hook(module, args, kwargs, key=(s, j)):
                captured[key] = kwargs["mask"] if "mask" in kwargs else args[1]

            handles.append(block.attn.w_msa.register_forward_pre_hook(hook, with_kwargs=True))
    try:
        with torch.no_grad():
            swin(random_plane(17, 23))
    finally:
        for handle in handles:
            handle.remove()
    masked_windows = []
    for s, (h, w) in enumerate(stage_sizes(17, 23)):
        for j in range(CONFIG.depths[s]):
            mask = captured[(s, j)]
            if j % 2 == 0:
                assert mask is None, (s, j)
                continue
            want = reference_mask(padded(h), padded(w))
            assert mask.shape == want.shape == (padded(h) * padded(w) // 49, 49, 49)
            assert set(mask.unique().tolist()) <= {0.0, MASK}
            assert torch.equal(mask.double(), want), (s, j)
            masked_windows.append(int((mask != 0).any(-1).any(-1).sum()))
    # stage 0 pads 17x23 to 21x28: windows in the last window row or column are masked
    assert masked_windows[0] == 3 + 4 - 1


def test_relative_position_index_buffer(swin):
    """Every block's relative_position_index is in the state dict (the original's checkpoints
    hold it) and equals (dh + 6) * 13 + (dw + 6) over row-major token pairs."""
    state = swin.state_dict()
    want = reference_position_index()
    for s, depth in enumerate(CONFIG.depths):
        for j in range(depth):
            index = state[f"stages.{s}.blocks.{j}.attn.w_msa.relative_position_index"]
            assert index.dtype == torch.int64
            assert torch.equal(index, want)
    assert set(want.flatten().tolist()) == set(range((2 * WINDOW - 1) ** 2))


def backbone_keys() -> set[str]:
    """The backbone's state-dict names, written out from the original's module layout."""
    keys = {
        f"patch_embed_lidar.{m}.{t}" for m in ("projection", "norm") for t in ("weight", "bias")
    }
    block = [f"norm{i}.{t}" for i in (1, 2) for t in ("weight", "bias")]
    block += [f"attn.w_msa.{m}.{t}" for m in ("qkv", "proj") for t in ("weight", "bias")]
    block += ["attn.w_msa.relative_position_bias_table", "attn.w_msa.relative_position_index"]
    block += [f"ffn.layers.{m}.{t}" for m in ("0.0", "1") for t in ("weight", "bias")]
    for s, depth in enumerate(CONFIG.depths):
        keys |= {f"stages.{s}.blocks.{j}.{k}" for j in range(depth) for k in block}
    for s in range(3):
        keys |= {f"stages.{s}.downsample.{k}" for k in ("norm.weight", "norm.bias")}
        keys.add(f"stages.{s}.downsample.reduction.weight")
    keys |= {f"norm{i}.{t}" for i in (1, 2, 3) for t in ("weight", "bias")}
    return keys


def test_state_dict_names_follow_the_original(swin):
    """The backbone's state dict has exactly the original's `lidar_backbone` names."""
    assert set(swin.state_dict()) == backbone_keys()


# ----------------------------------------------------------------------------------------------
# ImageNet weights


def imagenet_name(key: str, timm: bool) -> str:
    """Backbone stage key -> its ImageNet Swin-T name (Microsoft, or timm >= 0.9 with each
    downsample at the start of the next stage)."""
    _, stage, rest = key.split(".", 2)
    s = int(stage) + (1 if timm and rest.startswith("downsample.") else 0)
    rest = rest.replace("attn.w_msa.", "attn.")
    rest = rest.replace("ffn.layers.0.0.", "mlp.fc1.").replace("ffn.layers.1.", "mlp.fc2.")
    return f"layers.{s}.{rest}"


def concat_to_unfold(t: Tensor, axis: int) -> Tensor:
    """Move a 4C axis from concat order (j * C + c) to Unfold order (c * 4 + kh * 2 + kw)."""
    t = t.movedim(axis, 0)
    c = t.shape[0] // 4
    out = torch.empty_like(t)
    for ch in range(c):
        for j, (kh, kw) in enumerate(CONCAT):
            out[ch * 4 + kh * 2 + kw] = t[j * c + ch]
    return out.movedim(0, axis)


def imagenet_state(model: Swin, timm: bool, seed: int = 3, classes: int = 10) -> tuple[dict, dict]:
    """A synthetic ImageNet Swin state dict shaped for `model` with a `classes`-way head, and the
    backbone tensors it must load into (merge weights permuted to Unfold order)."""
    g = torch.Generator().manual_seed(seed)
    file: dict[str, Tensor] = {}
    expected: dict[str, Tensor] = {}
    for key, value in model.state_dict().items():
        if not key.startswith("stages."):
            continue
        name = imagenet_name(key, timm)
        if key.endswith("relative_position_index"):
            if not timm:  # a persistent buffer in Microsoft checkpoints, not in timm >= 0.9
                file[name] = reference_position_index()
            continue
        t = torch.randn(value.shape, generator=g)
        file[name] = t
        if key.endswith("downsample.reduction.weight"):
            expected[key] = concat_to_unfold(t, 1)
        elif ".downsample.norm." in key:
            expected[key] = concat_to_unfold(t, 0)
        else:
            expected[key] = t
    d, top = CONFIG.embed_dims, CONFIG.embed_dims * 8
    file["patch_embed.proj.weight"] = torch.randn(d, 3, 4, 4, generator=g)  # RGB, not C planes
    for k in ("patch_embed.proj.bias", "patch_embed.norm.weight", "patch_embed.norm.bias"):
        file[k] = torch.randn(d, generator=g)
    file["norm.weight"], file["norm.bias"] = torch.randn(top, generator=g), torch.zeros(top)
    head = "head.fc" if timm else "head"
    file[f"{head}.weight"], file[f"{head}.bias"] = torch.randn(classes, top), torch.zeros(classes)
    if not timm:
        for s, depth in enumerate(CONFIG.depths):
            for j in range(1, depth, 2):
                file[f"layers.{s}.blocks.{j}.attn_mask"] = torch.zeros(4, 49, 49)
    return file, expected


def fresh_swin() -> Swin:
    torch.manual_seed(4)
    return Swin(CONFIG).eval()


LAYOUTS = ["microsoft", "timm"]


@pytest.mark.parametrize("layout", [*LAYOUTS, "microsoft-21k"])
def test_imagenet_weights_load_exactly(tmp_path, layout):
    """Every stage tensor equals the file's (merge norm and reduction permuted to Unfold order);
    patch_embed_lidar, norm1..3 and the index buffers keep their values, and they are exactly the
    keys returned as untouched. The ImageNet-21K release (the paper's third initialisation row)
    differs from the 1K one only in its 21,841-way head, which is not loaded."""
    timm = layout == "timm"
    model = fresh_swin()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    file, expected = imagenet_state(model, timm, classes=21841 if "21k" in layout else 1000)
    path = tmp_path / "swin_tiny.pth"
    torch.save(file if timm else {"model": file}, path)
    untouched = load_imagenet_swin(model, str(path))
    after = model.state_dict()
    for key, value in expected.items():
        assert torch.equal(after[key], value), key
    kept = sorted(
        k
        for k in before
        if k.startswith(("patch_embed_lidar.", "norm")) or k.endswith("relative_position_index")
    )
    assert len(kept) == 4 + 6 + sum(CONFIG.depths)
    for key in kept:
        assert torch.equal(after[key], before[key]), key
    assert untouched == kept
    assert set(expected) | set(kept) == set(after)


def microsoft_merge(x: Tensor, norm_w: Tensor, norm_b: Tensor, reduction: Tensor) -> Tensor:
    """Microsoft PatchMerging: pad to even, cat(x0, x1, x2, x3), norm, reduction."""
    xp = pad_even(x)
    x0, x1, x2, x3 = xp[:, 0::2, 0::2], xp[:, 1::2, 0::2], xp[:, 0::2, 1::2], xp[:, 1::2, 1::2]
    return linear(layer_norm(torch.cat([x0, x1, x2, x3], -1), norm_w, norm_b), reduction)


def timm_merge(x: Tensor, norm_w: Tensor, norm_b: Tensor, reduction: Tensor) -> Tensor:
    """timm >= 0.9 PatchMerging: pad to even, reshape/permute/flatten, norm, reduction."""
    xp = pad_even(x)
    b, h, w, c = xp.shape
    xp = xp.reshape(b, h // 2, 2, w // 2, 2, c).permute(0, 1, 3, 4, 2, 5).flatten(3)
    return linear(layer_norm(xp, norm_w, norm_b), reduction)


@pytest.mark.parametrize("layout", LAYOUTS)
def test_imagenet_patch_merging_is_functionally_preserved(layout):
    """With converted weights, each PatchMerging equals the source implementation's merge with
    the file's weights (float64, 1e-12), on an odd 5x7 map."""
    timm = layout == "timm"
    model = fresh_swin()
    file, _ = imagenet_state(model, timm)
    load_imagenet_swin(model, file)
    model.double()
    g = torch.Generator().manual_seed(5)
    merge = timm_merge if timm else microsoft_merge
    for s in range(3):
        c = CONFIG.embed_dims * 2**s
        pre = f"layers.{s + 1 if timm else s}.downsample."
        x = torch.randn(BATCH, 5, 7, c, generator=g, dtype=torch.float64)
        want = merge(
            x,
            *(file[pre + k].double() for k in ("norm.weight", "norm.bias")),
            file[pre + "reduction.weight"].double(),
        )
        with torch.no_grad():
            got, hw = model.stages[s].downsample(x.reshape(BATCH, 35, c), (5, 7))
        assert hw == (3, 4)
        torch.testing.assert_close(got.reshape(BATCH, 3, 4, 2 * c), want, rtol=0, atol=1e-12)


@pytest.mark.parametrize("layout", LAYOUTS)
def test_imagenet_backbone_is_functionally_preserved(layout):
    """The loaded backbone equals the reference run directly on the file's weights with the
    source's concat-order merge (own patch embedding and norm1..3), to 1e-10 at 17x23."""
    timm = layout == "timm"
    model = fresh_swin()
    randomise(model, seed=6)  # random patch embedding and output norms, kept by the loader
    file, _ = imagenet_state(model, timm)
    load_imagenet_swin(model, {"state_dict": file})
    model.double()
    params = {}
    for key, value in model.state_dict().items():
        if key.startswith("stages.") and not key.endswith("relative_position_index"):
            params[key] = file[imagenet_name(key, timm)].double()
        else:
            params[key] = value
    plane = random_plane(17, 23)
    with torch.no_grad():
        got = model(plane)
        want = reference_swin(plane, params, Variant(merge_order="concat"))
    for g, w in zip(got, want):
        torch.testing.assert_close(g, w, rtol=0, atol=ATOL)


@pytest.mark.parametrize(
    "edit, message",
    [
        (
            lambda f: f.__setitem__("layers.0.blocks.0.attn.qkv.weight", torch.zeros(51, 16)),
            "shape stages.0.blocks.0.attn.w_msa.qkv.weight: file (51, 16) vs model (48, 16)",
        ),
        (
            lambda f: f.__setitem__("layers.1.downsample.reduction.weight", torch.zeros(64, 64)),
            "shape stages.1.downsample.reduction.weight: file (64, 64) vs model (64, 128)",
        ),
        (
            lambda f: f.pop("layers.2.blocks.1.mlp.fc2.bias"),
            "missing stages.2.blocks.1.ffn.layers.1.bias",
        ),
        (
            lambda f: f.__setitem__("layers.2.blocks.2.norm1.weight", torch.zeros(64)),
            "unexpected stages.2.blocks.2.norm1.weight",
        ),
    ],
    ids=["shape", "merge-shape", "missing", "unexpected"],
)
def test_imagenet_mismatch_raises_and_names_the_key(edit, message):
    """A wrong shape, a missing stage key or an extra one raises WeightsError naming the backbone
    key, and the backbone is left as it was."""
    model = fresh_swin()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    file, _ = imagenet_state(model, timm=False)
    edit(file)
    with pytest.raises(WeightsError, match=re.escape(message)):
        load_imagenet_swin(model, {"model": file})
    for key, value in model.state_dict().items():
        assert torch.equal(value, before[key]), key
