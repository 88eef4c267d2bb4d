"""Training losses of the original recipe (docs/model.md, "Training recipe"): occupancy and
LiDAR segmentation.

Occupancy (OpenOccupancy): the head is trained at the coarse 256 x 256 x 20 grid against the fine
512 x 512 x 40 labels reduced per 2 x 2 x 2 block (`reduce_labels_2x2x2`), with
``CE(ignore 255) + Lovasz-softmax + sem_scal + geo_scal``, each weight 1, in float32
(`occupancy_loss`). A config whose head answers the full grid (occ_coarse_ratio 1, nano-occ)
trains against the fine labels themselves (`training_target`).

Segmentation (nuScenes-lidarseg): ``Lovasz-softmax on the point logits (ignore 0) + CE on the
logits of the occupied voxels (ignore 0)``, a voxel's target being the majority label of its
points (`voxel_majority_labels`, `segmentation_loss`).

Every loss here is a mean over the valid (non-ignored) elements of the whole batch, as in the
original (which only ever ran batch 1 per GPU). Where every element is ignored the loss is an
exact 0 that still back-propagates (zero gradients), instead of the NaN of a mean over nothing.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

#: Occupancy label of unknown / noise voxels (OpenOccupancy class 0 noise is mapped to it).
OCC_IGNORE = 255
#: Occupancy label of empty space, also the "empty" class of geo_scal.
OCC_EMPTY = 0
#: Segmentation label ignored by both segmentation losses (nuScenes-lidarseg noise).
SEG_IGNORE = 0


class LabelError(ValueError):
    """Labels whose shape or values do not fit the logits; the message says how to fix them."""


# ---------------------------------------------------------------------------------------------
# Label preparation
# ---------------------------------------------------------------------------------------------


def reduce_labels_2x2x2(labels: Tensor) -> Tensor:
    """Fine occupancy labels -> labels of the grid coarsened by 2 along every axis.

    Per 2 x 2 x 2 block of 8 voxels:

    - all 8 empty (0) -> 0;
    - otherwise the most frequent non-empty value if it occurs at least twice, else 255.

    "Non-empty" means every value except 0, and 255 (unknown) is a value like the classes: a
    block with three 255s and two 4s gives 255, and a block with one 4 and seven empties gives
    255 (no value occurs twice). Ties between equally frequent values go to the smallest value,
    so a class always wins a tie against 255. Empty voxels never win a non-empty block.

    This is the original's rule: it replaced the empty voxels of non-empty blocks by distinct
    negative ids, took ``torch.mode`` over the 8 values (the smallest most frequent one) and
    mapped a negative mode to 255. The one block where the two differ is 8 distinct non-empty
    values (no empty voxel to produce a negative id): the original keeps the smallest of them,
    this project gives 255, the rule above (a decision).

    Args:
        labels: integer (X, Y, Z) or (B, X, Y, Z) fine labels with values in 0..255 (0 empty,
            1..16 classes, 255 unknown); X, Y and Z must be even.

    Returns:
        int64 (X/2, Y/2, Z/2) or (B, X/2, Y/2, Z/2) coarse labels.
    """
    _check_occupancy_labels(labels, "reduce_labels_2x2x2")
    unbatched = labels.dim() == 3
    x = labels.unsqueeze(0) if unbatched else labels
    b, sx, sy, sz = x.shape
    if sx % 2 or sy % 2 or sz % 2:
        raise LabelError(
            f"reduce_labels_2x2x2 needs even grid sizes, got {(sx, sy, sz)}; crop or pad the "
            "labels to even sizes first"
        )
    x = x.to(torch.int16)  # 0..255, and scores up to 8 * 256 (`_block_mode`)
    cx, cy, cz = sx // 2, sy // 2, sz // 2
    blocks = (
        x.reshape(b, cx, 2, cy, 2, cz, 2).permute(0, 1, 3, 5, 2, 4, 6).reshape(b, cx, cy, cz, 8)
    )  # (B, X/2, Y/2, Z/2, 8)
    nonempty = (blocks != OCC_EMPTY).any(-1)  # (B, X/2, Y/2, Z/2)
    out = torch.zeros(nonempty.shape, dtype=torch.long, device=x.device)  # all-empty blocks: 0
    out[nonempty] = _block_mode(blocks[nonempty]).long()  # most blocks of a scene are empty
    return out[0] if unbatched else out


def training_target(labels: Tensor, ratio: int) -> Tensor:
    """Fine occupancy labels -> the labels of the grid the head answers, coarsened by `ratio`
    (a config's occ_coarse_ratio): 2 -> `reduce_labels_2x2x2` (the original's rule), 1 -> the
    labels themselves as int64, checked the same way.

    Args:
        labels: integer (X, Y, Z) or (B, X, Y, Z) labels in 0..255.
        ratio: 1 or 2.
    """
    if ratio == 2:
        return reduce_labels_2x2x2(labels)
    if ratio != 1:
        raise LabelError(f"occupancy labels can be coarsened by 1 or 2, not {ratio}")
    _check_occupancy_labels(labels, "training_target")
    return labels.long()


def _check_occupancy_labels(labels: Tensor, where: str) -> None:
    """Integer (X, Y, Z) or (B, X, Y, Z) labels in 0..255, or a LabelError naming `where`."""
    if labels.dim() not in (3, 4) or labels.is_floating_point():
        raise LabelError(
            f"{where} expects integer labels (X, Y, Z) or (B, X, Y, Z), got "
            f"{tuple(labels.shape)} {labels.dtype}"
        )
    if labels.numel() and (int(labels.min()) < 0 or int(labels.max()) > 255):
        raise LabelError(
            f"occupancy labels must lie in 0..255, found {int(labels.min())}..{int(labels.max())}"
        )


def _block_mode(blocks: Tensor) -> Tensor:
    """(N, 8) blocks with at least one non-empty voxel -> (N,) labels by the rule above."""
    occupied = blocks != OCC_EMPTY  # (N, 8)
    # How often each voxel's value occurs among the block's non-empty voxels; empties count 0.
    same = (blocks.unsqueeze(-1) == blocks.unsqueeze(-2)) & occupied.unsqueeze(-2)  # (N, 8, 8)
    counts = same.sum(-1) * occupied  # (N, 8)
    # One integer orders (count desc, value asc): values are < 256, so a larger count always
    # beats any value difference; equal scores mean the same value, so any index is right.
    score = counts * 256 - blocks  # (N, 8)
    best = score.argmax(-1, keepdim=True)  # (N, 1)
    best_count = counts.gather(-1, best).squeeze(-1)  # (N,)
    best_value = blocks.gather(-1, best).squeeze(-1)
    return torch.where(best_count >= 2, best_value, torch.full_like(best_value, OCC_IGNORE))


def voxel_majority_labels(
    cell_index: Tensor, point_labels: Tensor, ignore: int = SEG_IGNORE
) -> tuple[Tensor, Tensor]:
    """The occupied voxels of a point cloud and the majority label of the points in each.

    The majority is taken over the points whose label is not ``ignore``; ties go to the smallest
    label; a voxel that holds only ignored points gets ``ignore`` (so CE with ``ignore_index``
    skips it). The original built the same targets with a per-voxel argmax that also counted the
    noise points (a voxel of two noise points and one car point was ignored there, car here).

    Args:
        cell_index: int64 (N, K) integer cell coordinates of the points (K = 3 for (rho, phi, z);
            prepend a batch column to treat several frames at once).
        point_labels: integer (N,) labels.
        ignore: label excluded from the vote.

    Returns:
        voxels: int64 (V, K), the distinct rows of ``cell_index`` in lexicographic order.
        labels: int64 (V,), the majority label of each voxel.
    """
    if cell_index.dim() != 2 or point_labels.shape != cell_index.shape[:1]:
        raise LabelError(
            f"voxel_majority_labels expects cell_index (N, K) and point_labels (N,), got "
            f"{tuple(cell_index.shape)} and {tuple(point_labels.shape)}"
        )
    voxels, inverse = torch.unique(cell_index.long(), dim=0, return_inverse=True)  # (V, K), (N,)
    v = voxels.shape[0]
    point_labels = point_labels.long()
    out = torch.full((v,), ignore, dtype=torch.long, device=cell_index.device)
    valid = point_labels != ignore
    if not bool(valid.any()):
        return voxels, out
    # Compact the labels first so the (V, L) count table stays small whatever the label values.
    values, label_id = torch.unique(point_labels[valid], return_inverse=True)  # sorted (L,)
    n_values = values.shape[0]
    flat = inverse[valid] * n_values + label_id
    counts = torch.bincount(flat, minlength=v * n_values).reshape(v, n_values)  # (V, L)
    # argmax returns the first maximum: the smallest label, since `values` is sorted.
    winner = values[counts.argmax(1)]  # (V,)
    return voxels, torch.where(counts.amax(1) > 0, winner, out)


# ---------------------------------------------------------------------------------------------
# Building blocks
# ---------------------------------------------------------------------------------------------


def _flatten(scores: Tensor, labels: Tensor, ignore: int | None) -> tuple[Tensor, Tensor]:
    """(N, C) + (N,) or (B, C, ...) + (B, ...) -> the valid rows (P, C) and their labels (P,)."""
    if scores.dim() < 2:
        raise LabelError(f"scores must be (N, C) or (B, C, ...), got {tuple(scores.shape)}")
    expected = scores.shape[:1] + scores.shape[2:]
    if labels.shape != expected:
        raise LabelError(
            f"labels of shape {tuple(labels.shape)} do not match scores {tuple(scores.shape)}: "
            f"expected {tuple(expected)} (occupancy labels at the fine grid must be reduced "
            "to the head's grid first: training_target / reduce_labels_2x2x2)"
        )
    c = scores.shape[1]
    flat = scores.movedim(1, -1).reshape(-1, c)  # (N, C)
    labels = labels.reshape(-1).long()  # (N,)
    if ignore is not None:
        valid = labels != ignore
        flat, labels = flat[valid], labels[valid]
    if labels.numel() and (int(labels.min()) < 0 or int(labels.max()) >= c):
        raise LabelError(
            f"labels must lie in 0..{c - 1} (or equal ignore={ignore}), found "
            f"{int(labels.min())}..{int(labels.max())}"
        )
    return flat, labels


def _fp32(x: Tensor) -> Tensor:
    """Half-precision floats promoted to float32; float32 and float64 kept as they are."""
    return x.float() if x.dtype in (torch.float16, torch.bfloat16) else x


def _zero(x: Tensor) -> Tensor:
    """An exact 0 connected to ``x``'s graph, for losses over no valid element."""
    return x.sum() * 0.0


def _neg_log(x: Tensor) -> Tensor:
    """-log(x) for x in [0, 1], elementwise, exactly as MonoScene computes it.

    MonoScene writes it as ``binary_cross_entropy(x, 1)``: min(-log x, 100), and a gradient
    bounded by 1e12 where x -> 0. BCE refuses autocast and inputs above 1, so it runs with
    autocast off (float32 at least), on x clamped to [0, 1] (ratios of sums can exceed 1 by a
    rounding).
    """
    with torch.autocast(device_type=x.device.type, enabled=False):
        x = _fp32(x).clamp(0.0, 1.0)
        return F.binary_cross_entropy(x, torch.ones_like(x), reduction="none")


def _lovasz_grad(fg_sorted: Tensor) -> Tensor:
    """Gradient of the Lovasz extension of the Jaccard loss w.r.t. the sorted errors.

    Args:
        fg_sorted: (K, P) float foreground indicators of K classes, each row sorted by
            decreasing error of that class.

    Returns:
        (K, P): J(top-k) - J(top-(k-1)) per row, J(S) = 1 - |fg \\ S| / |fg u S| the Jaccard
        loss of predicting the k largest errors wrong (Berman et al. 2018, Alg. 1).
    """
    gts = fg_sorted.sum(1, keepdim=True)  # (K, 1)
    intersection = gts - fg_sorted.cumsum(1)  # (K, P)
    union = gts + (1.0 - fg_sorted).cumsum(1)  # (K, P), >= 1 everywhere
    jaccard = 1.0 - intersection / union
    return torch.cat([jaccard[:, :1], jaccard[:, 1:] - jaccard[:, :-1]], 1)


# ---------------------------------------------------------------------------------------------
# Losses
# ---------------------------------------------------------------------------------------------


def lovasz_softmax(
    probs: Tensor,
    labels: Tensor,
    ignore: int | None = OCC_IGNORE,
    classes: str | Sequence[int] = "present",
) -> Tensor:
    """Lovasz-softmax loss (Berman et al. 2018) on class probabilities.

    Per class c: errors e_i = |[y_i = c] - p_i(c)| over the valid elements, sorted in decreasing
    order; loss_c = sum_k e_(k) * (J_k - J_(k-1)) with J_k the Jaccard loss of the k largest
    errors (the Lovasz extension of the Jaccard loss). The result is the mean of loss_c over the
    chosen classes. Only the chosen classes are sorted, all at once (one contiguous row each:
    on 262k voxels of 17 classes that is 0.35 s against 0.55 s for columns, one CPU thread).

    Args:
        probs: (N, C) or (B, C, ...) probabilities (softmax of the logits).
        labels: (N,) or (B, ...) integer labels in 0..C-1 or ``ignore``.
        ignore: label excluded from the loss; None keeps every element.
        classes: "present" (classes that occur in the valid labels), "all", or a list of class
            indices to average.

    Returns:
        Scalar loss, 0 when no element is valid or no class is selected.
    """
    flat, target = _flatten(probs, labels, ignore)  # (P, C), (P,)
    if target.numel() == 0:
        return _zero(probs)
    c = flat.shape[1]
    if classes == "present":
        chosen = torch.bincount(target, minlength=c).nonzero().squeeze(1)  # (K,)
    elif classes == "all":
        chosen = torch.arange(c, device=flat.device)
    else:
        chosen = torch.as_tensor(list(classes), dtype=torch.long, device=flat.device)
    if chosen.numel() == 0:
        return _zero(probs)
    fg = (target[None, :] == chosen[:, None]).to(flat.dtype)  # (K, P)
    errors = (fg - flat.t()[chosen]).abs()  # (K, P), rows contiguous
    errors_sorted, perm = errors.sort(dim=1, descending=True)  # (K, P) each
    grad = _lovasz_grad(fg.gather(1, perm))  # constant: depends on the labels and the order only
    return (errors_sorted * grad).sum(1).mean()


def _sem_scal_from_probs(probs: Tensor, target: Tensor) -> Tensor:
    """sem_scal on valid rows: probs (P, C), target (P,). See `sem_scal_loss`."""
    c = probs.shape[1]
    onehot = F.one_hot(target, c).to(probs.dtype)  # (P, C)
    count = onehot.sum(0)  # (C,) voxels of each class
    tp = (probs * onehot).sum(0)  # (C,) soft true positives
    p_sum = probs.sum(0)  # (C,)
    negatives = target.numel() - count
    tn = ((1.0 - probs) * (1.0 - onehot)).sum(0)  # (C,) soft true negatives
    counted = count > 0
    if not bool(counted.any()):
        return _zero(probs)
    ones = torch.ones_like(tp)
    # MonoScene skips a term whose denominator is 0 (it tests sum(p) > 0 and sum(1 - t) > 0);
    # the safe denominators only avoid 0/0 in the skipped entries.
    precision = tp / torch.where(p_sum > 0, p_sum, ones)
    recall = tp / torch.where(counted, count, ones)
    specificity = tn / torch.where(negatives > 0, negatives, ones)
    loss = (
        torch.where(p_sum > 0, _neg_log(precision), 0.0)
        + _neg_log(recall)
        + torch.where(negatives > 0, _neg_log(specificity), 0.0)
    )  # (C,)
    return loss[counted].sum() / counted.sum()


def _geo_scal_from_probs(probs: Tensor, target: Tensor, empty: int) -> Tensor:
    """geo_scal on valid rows: probs (P, C), target (P,). See `geo_scal_loss`."""
    if target.numel() == 0:
        return _zero(probs)
    p_empty = probs[:, empty]  # (P,)
    p_occupied = 1.0 - p_empty
    t_occupied = (target != empty).to(p_empty.dtype)  # (P,)
    intersection = (t_occupied * p_occupied).sum()
    pred_sum, occ_sum = p_occupied.sum(), t_occupied.sum()
    empty_sum = (1.0 - t_occupied).sum()
    loss = _zero(probs)
    # MonoScene divides without a guard (0/0 = NaN on a frame with no occupied or no empty
    # voxel; the PointOcc copy adds 1e-5 to each denominator, which turns the same case into a
    # penalty of 100). Here a term with a zero denominator is skipped, as sem_scal does.
    if bool(pred_sum > 0):
        loss = loss + _neg_log(intersection / pred_sum)
    if bool(occ_sum > 0):
        loss = loss + _neg_log(intersection / occ_sum)
    if bool(empty_sum > 0):
        loss = loss + _neg_log(((1.0 - t_occupied) * p_empty).sum() / empty_sum)
    return loss


def sem_scal_loss(logits: Tensor, labels: Tensor, ignore: int | None = OCC_IGNORE) -> Tensor:
    """MonoScene's semantic scene-class affinity loss.

    With p = softmax(logits) over the voxels whose label is not ``ignore`` and t_c = [label = c],
    for every class c that occurs in the valid labels (the empty class included):

        precision_c   = sum(p_c t_c) / sum(p_c)                  (term skipped if sum(p_c) = 0)
        recall_c      = sum(p_c t_c) / sum(t_c)
        specificity_c = sum((1 - p_c)(1 - t_c)) / sum(1 - t_c)   (skipped if sum(1 - t_c) = 0)
        loss_c = -log precision_c - log recall_c - log specificity_c

    with -log x = min(-log x, 100) (MonoScene's binary_cross_entropy against 1). The loss is the
    mean of loss_c over the counted classes, 0 when no voxel is valid.

    Args:
        logits: (B, C, ...) or (N, C) logits.
        labels: (B, ...) or (N,) labels in 0..C-1 or ``ignore``.
        ignore: label of the voxels left out.

    Returns:
        Scalar float32 loss.
    """
    with torch.autocast(device_type=logits.device.type, enabled=False):
        flat, target = _flatten(_fp32(logits), labels, ignore)
        return _sem_scal_from_probs(flat.softmax(1), target)


def geo_scal_loss(
    logits: Tensor, labels: Tensor, ignore: int | None = OCC_IGNORE, empty: int = OCC_EMPTY
) -> Tensor:
    """MonoScene's geometric scene-class affinity loss (occupied vs empty).

    Over the voxels whose label is not ``ignore``, with q = 1 - softmax(logits)[empty] the soft
    occupancy and o = [label != empty]:

        precision = sum(q o) / sum(q),  recall = sum(q o) / sum(o),
        specificity = sum((1 - q)(1 - o)) / sum(1 - o),
        loss = -log precision - log recall - log specificity,

    -log clipped at 100 as in `sem_scal_loss`; a term whose denominator is 0 is skipped.

    Args:
        logits: (B, C, ...) or (N, C) logits.
        labels: (B, ...) or (N,) labels in 0..C-1 or ``ignore``.
        ignore: label of the voxels left out.
        empty: index of the empty class.

    Returns:
        Scalar float32 loss.
    """
    with torch.autocast(device_type=logits.device.type, enabled=False):
        flat, target = _flatten(_fp32(logits), labels, ignore)
        return _geo_scal_from_probs(flat.softmax(1), target, empty)


def _cross_entropy(logits: Tensor, target: Tensor) -> Tensor:
    """Mean CE over already-valid rows (P, C), (P,); 0 (not NaN) when there are none."""
    if target.numel() == 0:
        return _zero(logits)
    return F.cross_entropy(logits, target)


def occupancy_loss_terms(logits: Tensor, labels: Tensor) -> dict[str, Tensor]:
    """The four occupancy losses, each a float32 scalar: ce, lovasz, sem_scal, geo_scal.

    Args:
        logits: (B, C, X, Y, Z) logits at the coarse grid (float16 / bfloat16 are promoted).
        labels: (B, X, Y, Z) labels of the head's grid (`training_target`): 0 empty,
            1..C-1 classes, 255 ignored by all four.

    Returns:
        {"ce", "lovasz", "sem_scal", "geo_scal"}, each a scalar tensor.
    """
    # fp32 as the original (it disabled autocast around the losses): softmax ratios and logs of
    # sums over ~1.3M voxels are not safe in half precision.
    with torch.autocast(device_type=logits.device.type, enabled=False):
        flat, target = _flatten(_fp32(logits), labels, OCC_IGNORE)  # (P, C), (P,)
        probs = flat.softmax(1)
        return {
            "ce": _cross_entropy(flat, target),
            "lovasz": lovasz_softmax(probs, target, ignore=None),
            "sem_scal": _sem_scal_from_probs(probs, target),
            "geo_scal": _geo_scal_from_probs(probs, target, OCC_EMPTY),
        }


def occupancy_loss(logits: Tensor, labels: Tensor) -> Tensor:
    """CE(ignore 255) + Lovasz-softmax + sem_scal + geo_scal, weights 1, float32.

    Args:
        logits: (B, C, X, Y, Z) coarse logits.
        labels: (B, X, Y, Z) coarse labels, 255 ignored.

    Returns:
        Scalar float32 loss; see `occupancy_loss_terms` for the parts.
    """
    return sum(occupancy_loss_terms(logits, labels).values())


def segmentation_loss_terms(
    point_logits: Tensor,
    point_labels: Tensor,
    voxel_logits: Tensor | None = None,
    voxel_labels: Tensor | None = None,
) -> dict[str, Tensor]:
    """The two segmentation losses, each a float32 scalar: lovasz and ce.

    Args:
        point_logits: (N, C) or (B, C, N) logits at the points.
        point_labels: (N,) or (B, N) labels, 0 ignored.
        voxel_logits: (V, C) or (B, C, ...) logits of the occupied voxels, or None to put the CE
            on the point logits instead.
        voxel_labels: labels matching voxel_logits (from `voxel_majority_labels`), 0 ignored.

    Returns:
        {"lovasz": Lovasz-softmax of softmax(point logits), "ce": CE on the voxel (or point)
        logits}.
    """
    if (voxel_logits is None) != (voxel_labels is None):
        raise LabelError("pass both voxel_logits and voxel_labels, or neither")
    with torch.autocast(device_type=point_logits.device.type, enabled=False):
        flat, target = _flatten(_fp32(point_logits), point_labels, SEG_IGNORE)
        lovasz = lovasz_softmax(flat.softmax(1), target, ignore=None)
        if voxel_logits is not None:
            flat, target = _flatten(_fp32(voxel_logits), voxel_labels, SEG_IGNORE)
        return {"lovasz": lovasz, "ce": _cross_entropy(flat, target)}


def segmentation_loss(
    point_logits: Tensor,
    point_labels: Tensor,
    voxel_logits: Tensor | None = None,
    voxel_labels: Tensor | None = None,
) -> Tensor:
    """Lovasz-softmax on the point logits + CE on the voxel logits (or the point logits), ignore 0.

    Args:
        point_logits: (N, C) or (B, C, N) logits at the points.
        point_labels: (N,) or (B, N) labels, 0 ignored.
        voxel_logits: (V, C) logits of the occupied voxels, or None.
        voxel_labels: (V,) majority labels of those voxels (`voxel_majority_labels`), or None.

    Returns:
        Scalar float32 loss; see `segmentation_loss_terms` for the parts.
    """
    terms = segmentation_loss_terms(point_logits, point_labels, voxel_logits, voxel_labels)
    return terms["lovasz"] + terms["ce"]


__all__ = [
    "OCC_EMPTY",
    "OCC_IGNORE",
    "SEG_IGNORE",
    "LabelError",
    "geo_scal_loss",
    "lovasz_softmax",
    "occupancy_loss",
    "occupancy_loss_terms",
    "reduce_labels_2x2x2",
    "segmentation_loss",
    "segmentation_loss_terms",
    "sem_scal_loss",
    "training_target",
    "voxel_majority_labels",
]
