"""Clustering scores for mask groupings: ARI and NMI (Cues3D appendix, Tab. "ARI / NMI").

The paper measures how well the 2D masks of a scene are grouped into objects, before and after
instance disambiguation, with scikit-learn's ``adjusted_rand_score`` and
``normalized_mutual_info_score`` (arithmetic-mean normalization).  This module re-implements both
in numpy from the (sparse) contingency table, so the project does not depend on scikit-learn; the
special cases follow scikit-learn exactly (tests compare against it when it is installed).

Labels may be any integers (or other sortable values).  In :func:`grouping_scores` a mask whose
true object is unknown is passed as ``-1``; ``-1`` is then an ordinary label, i.e. *all* unknown
masks form one cluster "-1" together (the convention in the project's reference notes), which
penalizes a method neither for splitting nor for merging them more than any other cluster would.
"""

from __future__ import annotations

import math
from typing import Dict, Tuple

import numpy as np

__all__ = [
    "adjusted_rand_score",
    "contingency_table",
    "grouping_scores",
    "normalized_mutual_info_score",
    "same_view_pairs",
    "unlabelled_as_singletons",
]


def _check(labels_true, labels_pred) -> Tuple[np.ndarray, np.ndarray]:
    t = np.asarray(labels_true).reshape(-1)
    p = np.asarray(labels_pred).reshape(-1)
    if t.shape[0] != p.shape[0]:
        raise ValueError(f"label arrays differ in length: {t.shape[0]} vs {p.shape[0]}")
    return t, p


def contingency_table(labels_true, labels_pred):
    """Sparse contingency table.

    Args:
        labels_true: (n,) true labels, any values ``np.unique`` can sort (e.g. object IDs).
        labels_pred: (n,) predicted labels of the same elements.

    Returns:
        ``(rows, cols, counts, n_true, n_pred)``: the non-zero cells ``counts[k]`` at
        ``(rows[k], cols[k])`` over the factorized true/pred labels, and the number of distinct true
        and predicted labels.

    Raises:
        ValueError: the two arrays differ in length.
    """
    t, p = _check(labels_true, labels_pred)
    if t.shape[0] == 0:
        e = np.zeros(0, dtype=np.int64)
        return e, e, e, 0, 0
    _, ti = np.unique(t, return_inverse=True)
    _, pi = np.unique(p, return_inverse=True)
    ti = ti.reshape(-1).astype(np.int64)
    pi = pi.reshape(-1).astype(np.int64)
    n_true, n_pred = int(ti.max()) + 1, int(pi.max()) + 1
    cell, counts = np.unique(ti * n_pred + pi, return_counts=True)
    rows, cols = np.divmod(cell, n_pred)
    return rows, cols, counts.astype(np.int64), n_true, n_pred


def _sizes(index: np.ndarray, counts: np.ndarray, k: int) -> np.ndarray:
    """Row or column sums of the contingency table (int64)."""
    out = np.zeros(k, dtype=np.int64)
    np.add.at(out, index, counts)
    return out


def adjusted_rand_score(labels_true, labels_pred) -> float:
    """Adjusted Rand index, equal to ``sklearn.metrics.adjusted_rand_score``.

    From the pair confusion matrix (as scikit-learn computes it)::

        tp = sum_ij n_ij^2 - n                (ordered pairs together in both)
        fp = sum_j b_j^2 - sum_ij n_ij^2      (together in pred only)   [b_j: pred sizes]
        fn = sum_i a_i^2 - sum_ij n_ij^2      (together in true only)   [a_i: true sizes]
        tn = n^2 - tp - fp - fn - n
        ARI = 2 (tp tn - fn fp) / ((tp + fn)(fn + tn) + (tp + fp)(fp + tn))

    and 1.0 when ``fn == fp == 0`` (identical partitions, including empty input, one cluster on
    both sides and all singletons on both sides).  Python integers avoid int64 overflow.

    Args:
        labels_true: (n,) true cluster labels.
        labels_pred: (n,) predicted cluster labels of the same elements.
    """
    rows, cols, counts, n_true, n_pred = contingency_table(labels_true, labels_pred)
    if counts.size == 0:
        return 1.0  # empty input, as scikit-learn
    n = int(counts.sum())
    a = _sizes(rows, counts, n_true)
    b = _sizes(cols, counts, n_pred)
    # Sums of squares in int64 are exact below ~3e9 masks; the products below use python ints.
    sum_sq = int(np.sum(counts * counts))
    sum_a2 = int(np.sum(a * a))
    sum_b2 = int(np.sum(b * b))
    tp = sum_sq - n
    fp = sum_b2 - sum_sq
    fn = sum_a2 - sum_sq
    tn = n * n - tp - fp - fn - n
    if fn == 0 and fp == 0:
        return 1.0
    return 2.0 * (tp * tn - fn * fp) / ((tp + fn) * (fn + tn) + (tp + fp) * (fp + tn))


def _entropy(sizes: np.ndarray) -> float:
    sizes = sizes[sizes > 0].astype(np.float64)
    if sizes.size <= 1:
        return 0.0
    s = sizes.sum()
    return float(-np.sum((sizes / s) * (np.log(sizes) - math.log(s))))


def normalized_mutual_info_score(labels_true, labels_pred) -> float:
    """NMI with arithmetic-mean normalization, equal to scikit-learn's default.

    ``NMI = MI / ((H(true) + H(pred)) / 2)`` with natural logs, where
    ``MI = sum_ij (n_ij / n) log(n n_ij / (a_i b_j))``.  Like scikit-learn: 1.0 when both sides
    have one cluster (or the input is empty), 0.0 when MI is 0 otherwise.

    Args:
        labels_true: (n,) true cluster labels.
        labels_pred: (n,) predicted cluster labels of the same elements.
    """
    rows, cols, counts, n_true, n_pred = contingency_table(labels_true, labels_pred)
    if n_true == n_pred and n_true <= 1:
        return 1.0
    if n_true == 1 or n_pred == 1:
        return 0.0  # one side carries no information: MI = 0
    n = float(counts.sum())
    a = _sizes(rows, counts, n_true).astype(np.float64)
    b = _sizes(cols, counts, n_pred).astype(np.float64)
    c = counts.astype(np.float64)
    # Same arrangement of terms as scikit-learn, so the results agree to the last bits.
    outer = a[rows] * b[cols]
    pij = c / n
    mi_terms = pij * (np.log(c) - math.log(n)) + pij * (-np.log(outer) + math.log(a.sum()) + math.log(b.sum()))
    mi_terms = np.where(np.abs(mi_terms) < np.finfo(np.float64).eps, 0.0, mi_terms)
    mi = max(float(mi_terms.sum()), 0.0)
    if mi == 0.0:
        return 0.0
    denom = (_entropy(a) + _entropy(b)) / 2.0
    return float(mi / denom)


def grouping_scores(pred_ids, true_ids) -> Dict[str, float]:
    """Score a grouping of masks (``pred_ids``) against ground-truth objects (``true_ids``).

    Args:
        pred_ids: (n,) predicted group ID of each mask.
        true_ids: (n,) ground-truth object of each mask; -1 marks masks without a known object, which count as one
            cluster "-1" (see the module docstring).

    Returns:
        ``ari``, ``nmi`` and the counts ``num_masks``, ``num_pred`` (distinct predicted IDs), ``num_true`` (distinct
        true labels, the "-1" cluster included) and ``num_unknown`` (masks with true id -1).
    """
    t, p = _check(true_ids, pred_ids)
    return {
        "ari": adjusted_rand_score(t, p),
        "nmi": normalized_mutual_info_score(t, p),
        "num_masks": int(t.shape[0]),
        "num_pred": int(np.unique(p).shape[0]),
        "num_true": int(np.unique(t).shape[0]),
        "num_unknown": int(np.count_nonzero(t == -1)) if np.issubdtype(t.dtype, np.number) else 0,
    }


def unlabelled_as_singletons(pred_ids) -> np.ndarray:
    """Give each mask of predicted ID 0 (left without a label) an ID of its own, so it joins no other mask.

    A mask phase 2 drops is grouped with nothing: scoring the dropped masks as one cluster "0" would count pairs of
    unrelated masks as grouped.  As singletons they lose the pairs they have with their true object, which is
    what an unlabelled mask costs.
    """
    p = np.asarray(pred_ids, dtype=np.int64).reshape(-1).copy()
    zero = np.flatnonzero(p == 0)
    p[zero] = p.max(initial=0) + 1 + np.arange(zero.shape[0])
    return p


def _pairs_within(*keys: np.ndarray) -> int:
    """Number of unordered pairs of rows that agree on every key."""
    if keys[0].shape[0] == 0:
        return 0
    _, counts = np.unique(np.stack(keys, axis=1), axis=0, return_counts=True)
    return int((counts * (counts - 1) // 2).sum())


def same_view_pairs(frames, pred_ids, true_ids) -> Dict[str, int]:
    """The grouping's errors where they are unambiguous: pairs of masks *of one view*, by ground-truth object.

    One segmenter view rarely draws one object as two masks and never draws two objects as one mask, so two masks
    of one view in one predicted instance are (mostly) a merge of two objects, and two masks of one object in two
    instances a split.  ARI mixes both over all pairs; these counts say which it is.  Masks with predicted ID 0
    (dropped) or true object -1 (unknown) are left out.

    Returns:
        ``merged`` (different objects, one instance), ``split`` (one object, two instances), ``kept`` (one
        object, one instance): counts of same-view pairs.
    """
    f = np.asarray(frames, dtype=np.int64).reshape(-1)
    p = np.asarray(pred_ids, dtype=np.int64).reshape(-1)
    t = np.asarray(true_ids, dtype=np.int64).reshape(-1)
    if not f.shape == p.shape == t.shape:
        raise ValueError(f"got {f.shape[0]} frames, {p.shape[0]} predicted and {t.shape[0]} true ids")
    keep = (p != 0) & (t != -1)
    f, p, t = f[keep], p[keep], t[keep]
    both = _pairs_within(f, p, t)
    return {"merged": _pairs_within(f, p) - both, "split": _pairs_within(f, t) - both, "kept": both}
