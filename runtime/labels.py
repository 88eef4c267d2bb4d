"""Logits -> labels: the argmax rules of the two tasks, and the refusal of non-finite logits
(an argmax would silently turn NaN into a class). numpy only; the pipeline and the stream both
answer through these."""

from __future__ import annotations

import numpy as np


class NonFiniteLogitsError(RuntimeError):
    """The graphs produced NaN or Inf logits: no label is derived from them."""


def check_finite(logits: np.ndarray, what: str, axis: int = -1) -> None:
    """Raise NonFiniteLogitsError if any logit is NaN or Inf (an argmax would silently turn
    them into class labels); `axis` is the class axis."""
    finite = np.isfinite(logits)
    if not finite.all():
        bad = int((~finite).any(axis=axis).sum())
        raise NonFiniteLogitsError(
            f"{bad:,} {what} got NaN or Inf logits, so no labels were written; the input is "
            "outside what the model can represent (check the points' bounds) or the model "
            "directory is damaged (re-export it)"
        )


def labels_from_logits(logits: np.ndarray, task: str) -> np.ndarray:
    """(Q, classes) logits -> uint8 labels. Segmentation never predicts class 0 (noise), as the
    nuScenes-lidarseg benchmark requires labels 1..16; occupancy keeps 0 = empty.

    Raises:
        NonFiniteLogitsError: a logit is NaN or Inf.
    """
    check_finite(logits, "points" if task == "seg" else "voxels")
    if task == "seg":
        return (logits[:, 1:].argmax(axis=1) + 1).astype(np.uint8)
    return logits.argmax(axis=1).astype(np.uint8)


def expand(values: np.ndarray, keep: np.ndarray, fill) -> np.ndarray:
    """Rows of the kept points (K, ...) back at their places among all N (`keep` bool [N]),
    `fill` in the rows of the dropped ones -> (N, ...)."""
    out = np.full((len(keep), *values.shape[1:]), fill, values.dtype)
    out[keep] = values
    return out
