"""Losses against straightforward references written with Python loops, on tiny inputs.

The references follow the definitions literally: a Counter per 2x2x2 block, the Lovasz loss as a
sum over explicitly sorted errors of Jaccard-loss differences of growing top-k sets, sem_scal and
geo_scal as per-class loops of MonoScene's formulas with math.log, and a dict of Counters per
voxel for the majority labels. Float references run in float64.
"""

from __future__ import annotations

import itertools
import math
from collections import Counter

import pytest
import torch
import torch.nn.functional as F

from pointocc.losses import (
    LabelError,
    geo_scal_loss,
    lovasz_softmax,
    occupancy_loss,
    occupancy_loss_terms,
    reduce_labels_2x2x2,
    segmentation_loss,
    segmentation_loss_terms,
    sem_scal_loss,
    training_target,
    voxel_majority_labels,
)

#: float64 runs against float64 references: only summation order differs.
ATOL_F64 = 1e-10
#: float32 runs against float64 references.
ATOL_F32 = 1e-5


# ---------------------------------------------------------------------------------------------
# 2x2x2 reduction
# ---------------------------------------------------------------------------------------------


def reference_block_label(values: list[int]) -> int:
    """The block rule read literally (docs/model.md, "Training recipe"): all empty -> 0; else
    the most frequent non-empty value (smallest on ties) if it occurs at least twice, else
    255."""
    if all(v == 0 for v in values):
        return 0
    counts = Counter(v for v in values if v != 0)
    top = max(counts.values())
    if top < 2:
        return 255
    return min(v for v, n in counts.items() if n == top)


def reference_reduce(labels: torch.Tensor) -> torch.Tensor:
    b, sx, sy, sz = labels.shape
    out = torch.zeros(b, sx // 2, sy // 2, sz // 2, dtype=torch.long)
    for n, i, j, k in itertools.product(range(b), range(sx // 2), range(sy // 2), range(sz // 2)):
        block = labels[n, 2 * i : 2 * i + 2, 2 * j : 2 * j + 2, 2 * k : 2 * k + 2]
        out[n, i, j, k] = reference_block_label(block.reshape(-1).tolist())
    return out


def original_reduce(labels: torch.Tensor) -> torch.Tensor:
    """The original's scheme: empties of non-empty blocks -> distinct negative ids, torch.mode,
    negative -> 255."""
    b, sx, sy, sz = labels.shape
    blocks = labels.long().reshape(b, sx // 2, 2, sy // 2, 2, sz // 2, 2)
    blocks = blocks.permute(0, 1, 3, 5, 2, 4, 6).reshape(-1, 8).clone()
    nonempty = blocks.sum(1) > 0
    sub = blocks[nonempty]
    zeros = sub == 0
    sub[zeros] = -torch.arange(1, int(zeros.sum()) + 1)
    blocks[nonempty] = sub
    mode = torch.mode(blocks, dim=1).values
    mode[mode < 0] = 255
    return mode.reshape(b, sx // 2, sy // 2, sz // 2)


#: Hand-made blocks: (8 values, expected coarse label, why).
EDGE_BLOCKS = [
    ([0] * 8, 0, "all empty"),
    ([5] + [0] * 7, 255, "a single voxel: no value occurs twice"),
    ([5, 5] + [0] * 6, 5, "two of one class beat six empties"),
    ([3, 3, 5, 5, 0, 0, 0, 0], 3, "tie between classes: the smallest"),
    ([5, 5, 3, 3, 7, 7, 0, 0], 3, "three-way tie: the smallest"),
    ([255, 255, 4, 4, 0, 0, 0, 0], 4, "tie with 255: the class (smaller) wins"),
    ([255, 255, 255, 4, 4, 0, 0, 0], 255, "255 is a value like the others"),
    ([255] + [0] * 7, 255, "a lone 255"),
    ([255] * 8, 255, "all unknown"),
    ([1, 2, 3, 4, 5, 6, 7, 8], 255, "8 distinct classes: 255, a decision"),
    ([1, 2, 3, 4, 5, 6, 7, 7], 7, "no empty voxel, one pair"),
    ([9] * 8, 9, "full block of one class"),
]


def blocks_to_grid(blocks: list[list[int]]) -> torch.Tensor:
    """Lay 8-value blocks along x of a (1, 2 * n, 2, 2) grid, in x-major order inside a block."""
    grid = torch.zeros(1, 2 * len(blocks), 2, 2, dtype=torch.long)
    for n, values in enumerate(blocks):
        grid[0, 2 * n : 2 * n + 2] = torch.tensor(values).reshape(2, 2, 2)
    return grid


def test_reduce_edge_blocks():
    grid = blocks_to_grid([values for values, _, _ in EDGE_BLOCKS])
    got = reduce_labels_2x2x2(grid)[0, :, 0, 0].tolist()
    for (values, expected, why), g in zip(EDGE_BLOCKS, got):
        assert g == expected, f"{values}: {why}: expected {expected}, got {g}"
        assert reference_block_label(values) == expected, why


@pytest.mark.parametrize("dtype", [torch.uint8, torch.int64])
def test_reduce_matches_counter_reference(dtype):
    g = torch.Generator().manual_seed(0)
    # Few values so ties and repeated labels are frequent; many zeros so all-empty blocks occur.
    values = torch.tensor([0, 0, 0, 0, 1, 2, 3, 255])
    labels = values[torch.randint(0, len(values), (2, 8, 6, 4), generator=g)]
    labels[0, :2, :2, :2] = 0  # one guaranteed all-empty block
    got = reduce_labels_2x2x2(labels.to(dtype))
    assert got.dtype == torch.int64 and got.shape == (2, 4, 3, 2)
    assert torch.equal(got, reference_reduce(labels))
    assert torch.equal(reduce_labels_2x2x2(labels[1].to(dtype)), got[1])  # unbatched input


def test_reduce_matches_original_except_all_distinct_blocks():
    g = torch.Generator().manual_seed(1)
    values = torch.tensor([0, 0, 0, 1, 1, 2, 4, 255])
    labels = values[torch.randint(0, len(values), (1, 10, 10, 6), generator=g)]
    # With only 4 non-empty values a block can never hold 8 distinct ones: equal everywhere.
    assert torch.equal(reduce_labels_2x2x2(labels), original_reduce(labels))
    # The documented difference: 8 distinct classes -> smallest in the original, 255 here.
    distinct = blocks_to_grid([[1, 2, 3, 4, 5, 6, 7, 8]])
    assert original_reduce(distinct).item() == 1
    assert reduce_labels_2x2x2(distinct).item() == 255


def test_reduce_rejects_bad_input():
    with pytest.raises(LabelError, match="even"):
        reduce_labels_2x2x2(torch.zeros(1, 3, 2, 2, dtype=torch.long))
    with pytest.raises(LabelError, match="0..255"):
        reduce_labels_2x2x2(torch.full((2, 2, 2), 256))
    with pytest.raises(LabelError, match="integer"):
        reduce_labels_2x2x2(torch.zeros(2, 2, 2))


def test_the_training_target_is_the_reduction_at_ratio_2_and_the_labels_at_ratio_1():
    g = torch.Generator().manual_seed(2)
    values = torch.tensor([0, 0, 0, 4, 11, 255])
    labels = values[torch.randint(0, len(values), (2, 6, 4, 2), generator=g)].to(torch.uint8)
    assert torch.equal(training_target(labels, 2), reduce_labels_2x2x2(labels))
    same = training_target(labels, 1)
    assert same.dtype == torch.int64 and torch.equal(same, labels.long())
    odd = torch.zeros(3, 5, 7, dtype=torch.long)  # odd sizes need no reduction at ratio 1
    assert torch.equal(training_target(odd, 1), odd)
    with pytest.raises(LabelError, match="coarsened by 1 or 2, not 3"):
        training_target(labels, 3)
    with pytest.raises(LabelError, match="0..255"):
        training_target(torch.full((2, 2, 2), -1), 1)
    with pytest.raises(LabelError, match="integer"):
        training_target(torch.zeros(2, 2, 2), 1)


# ---------------------------------------------------------------------------------------------
# Lovasz-softmax
# ---------------------------------------------------------------------------------------------


def reference_lovasz(probs: torch.Tensor, labels: torch.Tensor, ignore, classes="present"):
    """Loops: per class, sort the errors (Python sorted), add e_(k) * (J(top k) - J(top k-1))."""
    rows = [(p.tolist(), int(y)) for p, y in zip(probs, labels) if ignore is None or y != ignore]
    if not rows:
        return 0.0
    n_classes = len(rows[0][0])
    chosen = range(n_classes) if classes in ("present", "all") else classes
    losses = []
    for c in chosen:
        fg = [1.0 if y == c else 0.0 for _, y in rows]
        if classes == "present" and sum(fg) == 0:
            continue
        errors = [abs(f - p[c]) for f, (p, _) in zip(fg, rows)]
        order = sorted(range(len(rows)), key=lambda i: -errors[i])
        gts = sum(fg)
        loss, previous = 0.0, 0.0
        for k in range(1, len(order) + 1):
            top = order[:k]
            fg_in = sum(fg[i] for i in top)
            jaccard = 1.0 - (gts - fg_in) / (gts + (k - fg_in))
            loss += errors[order[k - 1]] * (jaccard - previous)
            previous = jaccard
        losses.append(loss)
    return sum(losses) / len(losses) if losses else 0.0


def random_probs(n: int, c: int, seed: int, dtype=torch.float64) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(n, c, generator=g, dtype=dtype).mul(2).softmax(1)


@pytest.mark.parametrize("classes", ["present", "all", [0, 2, 3]])
def test_lovasz_matches_reference(classes):
    g = torch.Generator().manual_seed(2)
    probs = random_probs(60, 5, seed=3)
    labels = torch.randint(0, 4, (60,), generator=g)  # class 4 never occurs
    labels[::7] = 255
    got = lovasz_softmax(probs, labels, ignore=255, classes=classes)
    want = reference_lovasz(probs, labels, 255, classes)
    assert abs(got.item() - want) < ATOL_F64


def test_lovasz_tied_errors_and_single_element():
    # Equal probabilities make equal errors: the value must not depend on the sort's tie order.
    probs = torch.full((12, 3), 1 / 3, dtype=torch.float64)
    labels = torch.tensor([0, 1, 2, 0, 0, 1, 2, 2, 0, 1, 1, 0])
    assert abs(lovasz_softmax(probs, labels).item() - reference_lovasz(probs, labels, 255)) < 1e-12
    one = random_probs(1, 3, seed=4)
    labels = torch.tensor([1])
    assert abs(lovasz_softmax(one, labels).item() - reference_lovasz(one, labels, 255)) < 1e-12


def test_lovasz_batched_layout_equals_flat():
    probs = torch.randn(2, 4, 3, 2, 5, dtype=torch.float64).softmax(1)  # (B, C, X, Y, Z)
    labels = torch.randint(0, 4, (2, 3, 2, 5))
    labels[0, 0] = 255
    flat = probs.movedim(1, -1).reshape(-1, 4)
    got = lovasz_softmax(probs, labels)
    assert abs(got.item() - reference_lovasz(flat, labels.reshape(-1), 255)) < ATOL_F64


def test_lovasz_properties():
    labels = torch.tensor([0, 1, 2, 2, 1, 0, 3])
    perfect = F.one_hot(labels, 4).double()
    assert lovasz_softmax(perfect, labels).item() == 0.0
    probs = random_probs(7, 4, seed=5).requires_grad_()
    loss = lovasz_softmax(probs, labels)
    assert loss.item() >= 0
    loss.backward()
    assert torch.isfinite(probs.grad).all() and probs.grad.abs().sum() > 0
    # Everything ignored: an exact 0 that still back-propagates.
    empty = random_probs(3, 4, seed=6).requires_grad_()
    zero = lovasz_softmax(empty, torch.full((3,), 255))
    zero.backward()
    assert zero.item() == 0.0 and torch.equal(empty.grad, torch.zeros_like(empty))


def test_lovasz_rejects_labels_out_of_range():
    with pytest.raises(LabelError, match="0..3"):
        lovasz_softmax(random_probs(3, 4, seed=7), torch.tensor([0, 4, 1]), ignore=None)


# ---------------------------------------------------------------------------------------------
# sem_scal and geo_scal
# ---------------------------------------------------------------------------------------------


def neg_log(x: float) -> float:
    """MonoScene's -log through binary_cross_entropy: clipped at 100."""
    return min(-math.log(x), 100.0) if x > 0 else 100.0


def reference_sem_scal(logits: torch.Tensor, labels: torch.Tensor, ignore=255) -> float:
    probs = logits.movedim(1, -1).reshape(-1, logits.shape[1]).softmax(1).tolist()
    target = labels.reshape(-1).tolist()
    rows = [(p, t) for p, t in zip(probs, target) if t != ignore]
    total, counted = 0.0, 0
    for c in range(logits.shape[1]):
        tp = sum(p[c] for p, t in rows if t == c)
        p_sum = sum(p[c] for p, _ in rows)
        positives = sum(1 for _, t in rows if t == c)
        negatives = len(rows) - positives
        tn = sum(1 - p[c] for p, t in rows if t != c)
        if positives == 0:
            continue
        counted += 1
        if p_sum > 0:
            total += neg_log(tp / p_sum)
        total += neg_log(tp / positives)
        if negatives > 0:
            total += neg_log(tn / negatives)
    return total / counted if counted else 0.0


def reference_geo_scal(logits: torch.Tensor, labels: torch.Tensor, ignore=255, empty=0) -> float:
    probs = logits.movedim(1, -1).reshape(-1, logits.shape[1]).softmax(1).tolist()
    rows = [(1 - p[empty], float(t != empty)) for p, t in zip(probs, labels.reshape(-1).tolist())]
    rows = [r for r, t in zip(rows, labels.reshape(-1).tolist()) if t != ignore]
    inter = sum(q * o for q, o in rows)
    q_sum, o_sum = sum(q for q, _ in rows), sum(o for _, o in rows)
    e_sum = sum(1 - o for _, o in rows)
    loss = 0.0
    if q_sum > 0:
        loss += neg_log(inter / q_sum)
    if o_sum > 0:
        loss += neg_log(inter / o_sum)
    if e_sum > 0:
        loss += neg_log(sum((1 - q) * (1 - o) for q, o in rows) / e_sum)
    return loss


def occupancy_case(seed: int, dtype=torch.float64):
    """(B, C, X, Y, Z) logits, labels with empties, classes, 255s; class 4 absent."""
    g = torch.Generator().manual_seed(seed)
    logits = torch.randn(2, 5, 3, 4, 2, generator=g, dtype=dtype) * 2
    labels = torch.tensor([0, 0, 0, 1, 2, 3, 255])[torch.randint(0, 7, (2, 3, 4, 2), generator=g)]
    return logits, labels


@pytest.mark.parametrize("seed", [0, 1])
def test_sem_scal_matches_reference(seed):
    logits, labels = occupancy_case(seed)
    got = sem_scal_loss(logits, labels)
    assert abs(got.item() - reference_sem_scal(logits, labels)) < ATOL_F64


@pytest.mark.parametrize("seed", [0, 1])
def test_geo_scal_matches_reference(seed):
    logits, labels = occupancy_case(seed)
    got = geo_scal_loss(logits, labels)
    assert abs(got.item() - reference_geo_scal(logits, labels)) < ATOL_F64


def test_scal_zero_denominators():
    logits = torch.randn(1, 3, 2, 2, 2, dtype=torch.float64)
    # Every valid voxel is class 1: its specificity term (no negatives) is skipped; geo_scal has
    # no empty voxel, so its specificity term is skipped too.
    ones = torch.ones(1, 2, 2, 2, dtype=torch.long)
    ones[0, 0, 0, 0] = 255
    assert abs(sem_scal_loss(logits, ones).item() - reference_sem_scal(logits, ones)) < ATOL_F64
    assert abs(geo_scal_loss(logits, ones).item() - reference_geo_scal(logits, ones)) < ATOL_F64
    # All empty: geo_scal's precision and recall denominators are 0 (only specificity counts).
    zeros = torch.zeros(1, 2, 2, 2, dtype=torch.long)
    got = geo_scal_loss(logits, zeros)
    assert math.isfinite(got.item())
    assert abs(got.item() - reference_geo_scal(logits, zeros)) < ATOL_F64
    # A present class that is never predicted (p = 0 exactly): precision skipped, recall = 0
    # costs the clip value 100.
    never = logits.clone()
    never[:, 2] = -1e4
    mixed = torch.tensor([0, 1, 2, 2, 0, 1, 0, 1]).reshape(1, 2, 2, 2)
    got = sem_scal_loss(never, mixed)
    assert abs(got.item() - reference_sem_scal(never, mixed)) < ATOL_F64
    assert got.item() > 100 / 3
    # Nothing valid: 0, not NaN.
    assert sem_scal_loss(logits, torch.full((1, 2, 2, 2), 255)).item() == 0.0
    assert geo_scal_loss(logits, torch.full((1, 2, 2, 2), 255)).item() == 0.0


# ---------------------------------------------------------------------------------------------
# Occupancy and segmentation losses
# ---------------------------------------------------------------------------------------------


def test_occupancy_loss_is_the_sum_of_its_terms():
    logits, labels = occupancy_case(2)
    terms = occupancy_loss_terms(logits, labels)
    ce = F.cross_entropy(logits, labels, ignore_index=255)
    probs_flat = logits.softmax(1).movedim(1, -1).reshape(-1, 5)
    assert abs(terms["ce"].item() - ce.item()) < ATOL_F64
    lovasz = reference_lovasz(probs_flat, labels.reshape(-1), 255)
    assert abs(terms["lovasz"].item() - lovasz) < ATOL_F64
    assert abs(terms["sem_scal"].item() - reference_sem_scal(logits, labels)) < ATOL_F64
    assert abs(terms["geo_scal"].item() - reference_geo_scal(logits, labels)) < ATOL_F64
    total = occupancy_loss(logits, labels)
    assert abs(total.item() - sum(t.item() for t in terms.values())) < ATOL_F64
    assert all(t.item() >= 0 for t in terms.values())


def test_occupancy_loss_fp32_gradients_and_autocast():
    logits, labels = occupancy_case(3, dtype=torch.float32)
    logits.requires_grad_()
    loss = occupancy_loss(logits, labels)
    assert loss.dtype == torch.float32 and loss.item() >= 0
    loss.backward()
    assert torch.isfinite(logits.grad).all() and logits.grad.abs().sum() > 0
    want = reference_sem_scal(logits.detach().double(), labels)
    assert abs(sem_scal_loss(logits.detach(), labels).item() - want) < ATOL_F32
    # Half-precision logits under autocast: the losses still run in float32 (BCE would refuse).
    with torch.autocast("cpu", dtype=torch.bfloat16):
        half = occupancy_loss(logits.detach().bfloat16(), labels)
    assert half.dtype == torch.float32 and math.isfinite(half.item())


def test_occupancy_loss_all_ignored_and_shape_errors():
    logits, _ = occupancy_case(4)
    logits.requires_grad_()
    loss = occupancy_loss(logits, torch.full((2, 3, 4, 2), 255))
    loss.backward()
    assert loss.item() == 0.0 and torch.equal(logits.grad, torch.zeros_like(logits))
    with pytest.raises(LabelError, match="reduce_labels_2x2x2"):
        occupancy_loss(logits, torch.zeros(2, 6, 8, 4, dtype=torch.long))


def test_segmentation_loss():
    g = torch.Generator().manual_seed(5)
    point_logits = torch.randn(40, 6, generator=g, dtype=torch.float64, requires_grad=True)
    point_labels = torch.randint(0, 6, (40,), generator=g)
    voxel_logits = torch.randn(9, 6, generator=g, dtype=torch.float64, requires_grad=True)
    voxel_labels = torch.randint(0, 6, (9,), generator=g)
    lovasz = reference_lovasz(point_logits.detach().softmax(1), point_labels, 0)
    terms = segmentation_loss_terms(point_logits, point_labels, voxel_logits, voxel_labels)
    assert abs(terms["lovasz"].item() - lovasz) < ATOL_F64
    ce_vox = F.cross_entropy(voxel_logits, voxel_labels, ignore_index=0).item()
    assert abs(terms["ce"].item() - ce_vox) < ATOL_F64
    loss = segmentation_loss(point_logits, point_labels, voxel_logits, voxel_labels)
    loss.backward()
    assert torch.isfinite(point_logits.grad).all() and torch.isfinite(voxel_logits.grad).all()
    # Without voxel logits the CE goes on the points.
    ce_pts = F.cross_entropy(point_logits, point_labels, ignore_index=0).item()
    points_only = segmentation_loss(point_logits, point_labels).item()
    assert abs(points_only - (lovasz + ce_pts)) < ATOL_F64
    with pytest.raises(LabelError, match="both"):
        segmentation_loss(point_logits, point_labels, voxel_logits, None)


def reference_majority(cells: list[tuple[int, ...]], labels: list[int], ignore=0):
    votes: dict[tuple[int, ...], Counter] = {}
    for cell, label in zip(cells, labels):
        votes.setdefault(cell, Counter())
        if label != ignore:
            votes[cell][label] += 1
    out = {}
    for cell, counter in votes.items():
        if not counter:
            out[cell] = ignore
        else:
            top = max(counter.values())
            out[cell] = min(label for label, n in counter.items() if n == top)
    return out


def test_voxel_majority_labels():
    g = torch.Generator().manual_seed(6)
    cells = torch.randint(0, 3, (80, 3), generator=g)
    labels = torch.tensor([0, 0, 1, 2, 3, 16])[torch.randint(0, 6, (80,), generator=g)]
    # Hand-made voxels far from the random ones: a tie (2 vs 5 -> 2), only noise (-> 0), and
    # noise in the majority (3 noise + 1 car -> car).
    extra = [((9, 9, 9), 5), ((9, 9, 9), 2), ((9, 9, 9), 5), ((9, 9, 9), 2), ((8, 0, 0), 0)]
    extra += [((7, 1, 1), 0), ((7, 1, 1), 0), ((7, 1, 1), 0), ((7, 1, 1), 4)]
    cells = torch.cat([cells, torch.tensor([c for c, _ in extra])])
    labels = torch.cat([labels, torch.tensor([lab for _, lab in extra])])
    voxels, majority = voxel_majority_labels(cells, labels)
    want = reference_majority([tuple(c) for c in cells.tolist()], labels.tolist())
    assert [tuple(v) for v in voxels.tolist()] == sorted(want)  # lexicographic order
    assert majority.tolist() == [want[tuple(v)] for v in voxels.tolist()]
    got = dict(zip(map(tuple, voxels.tolist()), majority.tolist()))
    assert got[(9, 9, 9)] == 2 and got[(8, 0, 0)] == 0 and got[(7, 1, 1)] == 4
