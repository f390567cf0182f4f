"""Scores against ground truth: clustering agreement, segment IoU, motion error.

Used by the tests, the benchmarks and the report; never by the pipeline itself.
"""

from __future__ import annotations

import torch

from .errors import ShapeError, check_shape


def adjusted_rand_index(labels_a: torch.Tensor, labels_b: torch.Tensor) -> float:
    """Adjusted Rand index of two labellings (N,) of the same items (1.0: identical up to renaming)."""
    check_shape("labels_a", labels_a, ("N",))
    check_shape("labels_b", labels_b, ("N",))
    if labels_a.shape != labels_b.shape:
        raise ShapeError(f"labels: expected equal lengths, got {labels_a.shape[0]} and {labels_b.shape[0]}")
    n = labels_a.shape[0]
    if n < 2:
        return 1.0
    _, a = torch.unique(labels_a, return_inverse=True)
    _, b = torch.unique(labels_b, return_inverse=True)
    table = torch.zeros(int(a.max()) + 1, int(b.max()) + 1, dtype=torch.float64)
    table.index_put_((a.cpu(), b.cpu()), torch.ones(n, dtype=torch.float64), accumulate=True)

    def comb2(x):
        return (x * (x - 1) / 2).sum()

    index = comb2(table)
    sum_a, sum_b = comb2(table.sum(1)), comb2(table.sum(0))
    expected = sum_a * sum_b / (n * (n - 1) / 2)
    maximum = (sum_a + sum_b) / 2
    if maximum == expected:
        return 1.0
    return float((index - expected) / (maximum - expected))


def mask_iou(a: torch.Tensor, b: torch.Tensor) -> float:
    """Intersection over union of two boolean masks of one shape (1.0 when both are empty)."""
    if a.shape != b.shape:
        raise ShapeError(f"masks: expected equal shapes, got {tuple(a.shape)} and {tuple(b.shape)}")
    union = (a | b).sum()
    if union == 0:
        return 1.0
    return float((a & b).sum() / union)
