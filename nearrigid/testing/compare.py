"""Comparing two segmentations of the same faces."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp


def adjusted_rand_index(labels_a, labels_b) -> float:
    """Adjusted Rand index (Hubert & Arabie 1985) between two labellings of the same items.

    Parameters
    ----------
    labels_a, labels_b : (m,) int

    Returns
    -------
    float
        1 for identical partitions (up to renumbering), about 0 for independent ones.
    """
    a = np.unique(np.asarray(labels_a), return_inverse=True)[1].ravel()
    b = np.unique(np.asarray(labels_b), return_inverse=True)[1].ravel()
    if a.shape != b.shape:
        raise ValueError(f"labellings differ in length: {a.shape[0]} vs {b.shape[0]}")
    n = a.size
    table = sp.csr_matrix((np.ones(n), (a, b))).toarray()

    def pairs(x):
        return float((x * (x - 1) / 2).sum())

    sum_ij = pairs(table)
    sum_a = pairs(table.sum(axis=1))
    sum_b = pairs(table.sum(axis=0))
    total = n * (n - 1) / 2
    expected = sum_a * sum_b / total if total else 0.0
    maximum = 0.5 * (sum_a + sum_b)
    if maximum == expected:
        return 1.0
    return (sum_ij - expected) / (maximum - expected)
