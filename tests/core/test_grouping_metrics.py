"""ARI / NMI re-implementation: hand-computed cases, edge cases, and scikit-learn parity."""

import math

import numpy as np
import pytest

from cues3d_ns.core.grouping_metrics import (
    adjusted_rand_score,
    contingency_table,
    grouping_scores,
    normalized_mutual_info_score,
    same_view_pairs,
    unlabelled_as_singletons,
)


def test_contingency_table_cells():
    rows, cols, counts, nt, npred = contingency_table([0, 0, 1, 1], [0, 0, 0, 1])
    assert (nt, npred) == (2, 2)
    cells = {(int(r), int(c)): int(n) for r, c, n in zip(rows, cols, counts)}
    assert cells == {(0, 0): 2, (1, 0): 1, (1, 1): 1}


def test_ari_hand_computed_2x2_is_zero():
    # true = [0,0,1,1], pred = [0,0,0,1]
    #            pred0 pred1 | a
    #   true0      2     0   | 2
    #   true1      1     1   | 2
    #   b          3     1   | n = 4
    # sum C(n_ij,2) = 1; sum C(a,2) = 2; sum C(b,2) = 3; C(4,2) = 6
    # expected = 2*3/6 = 1; max = (2+3)/2 = 2.5; ARI = (1 - 1) / (2.5 - 1) = 0
    assert adjusted_rand_score([0, 0, 1, 1], [0, 0, 0, 1]) == pytest.approx(0.0, abs=1e-15)


def test_nmi_hand_computed_2x2():
    # Same table: p = n_ij / n, MI = sum p_ij log(p_ij / (p_i p_j)).
    mi = 0.5 * math.log(0.5 / (0.5 * 0.75)) + 0.25 * math.log(0.25 / (0.5 * 0.75)) + 0.25 * math.log(
        0.25 / (0.5 * 0.25)
    )
    h_true = math.log(2)
    h_pred = -(0.75 * math.log(0.75) + 0.25 * math.log(0.25))
    expected = mi / ((h_true + h_pred) / 2)
    assert normalized_mutual_info_score([0, 0, 1, 1], [0, 0, 0, 1]) == pytest.approx(expected, rel=1e-12)


def test_ari_hand_computed_2x3():
    # true = [0,0,0,1,1,1], pred = [0,0,1,1,2,2]
    #   cells: (0,0)=2 (0,1)=1 (1,1)=1 (1,2)=2 -> sum C(n_ij,2) = 1 + 1 = 2
    #   a = [3,3] -> 6;  b = [2,2,2] -> 3;  C(6,2) = 15
    #   expected = 6*3/15 = 1.2; max = 4.5; ARI = (2 - 1.2) / (4.5 - 1.2) = 8/33
    assert adjusted_rand_score([0, 0, 0, 1, 1, 1], [0, 0, 1, 1, 2, 2]) == pytest.approx(8 / 33, rel=1e-12)


def test_identical_partitions_are_one_even_with_renamed_labels():
    t = [3, 3, 7, 7, 7, 1]
    p = [10, 10, 2, 2, 2, 99]
    assert adjusted_rand_score(t, p) == 1.0
    assert normalized_mutual_info_score(t, p) == pytest.approx(1.0, rel=1e-12)


def test_edge_cases_follow_sklearn_conventions():
    # One cluster on both sides, all singletons on both sides, empty input: perfect.
    assert adjusted_rand_score([1, 1, 1], [4, 4, 4]) == 1.0
    assert normalized_mutual_info_score([1, 1, 1], [4, 4, 4]) == 1.0
    assert adjusted_rand_score([0, 1, 2, 3], [5, 6, 7, 8]) == 1.0
    assert normalized_mutual_info_score([0, 1, 2, 3], [5, 6, 7, 8]) == pytest.approx(1.0)
    assert adjusted_rand_score([], []) == 1.0
    assert normalized_mutual_info_score([], []) == 1.0
    # One cluster against all singletons: no agreement beyond chance, no information.
    assert adjusted_rand_score([0, 0, 0, 0], [0, 1, 2, 3]) == 0.0
    assert normalized_mutual_info_score([0, 0, 0, 0], [0, 1, 2, 3]) == 0.0
    assert normalized_mutual_info_score([0, 1, 2, 3], [0, 0, 0, 0]) == 0.0
    # A single sample.
    assert adjusted_rand_score([3], [9]) == 1.0
    assert normalized_mutual_info_score([3], [9]) == 1.0


def test_length_mismatch_raises():
    with pytest.raises(ValueError):
        adjusted_rand_score([0, 1], [0])


def test_grouping_scores_unknown_masks_form_one_cluster():
    # The two unknown masks (-1) are one cluster: keeping them together is perfect ...
    s = grouping_scores(pred_ids=[5, 5, 7, 7], true_ids=[-1, -1, 0, 0])
    assert s["ari"] == 1.0 and s["nmi"] == pytest.approx(1.0)
    assert s["num_masks"] == 4 and s["num_pred"] == 2 and s["num_true"] == 2 and s["num_unknown"] == 2
    # ... and splitting them is penalized like splitting any object.
    s2 = grouping_scores(pred_ids=[5, 6, 7, 7], true_ids=[-1, -1, 0, 0])
    s3 = grouping_scores(pred_ids=[5, 5, 7, 8], true_ids=[-1, -1, 0, 0])
    assert s2["ari"] < 1.0 and s2["ari"] == pytest.approx(s3["ari"])


def test_large_inputs_do_not_overflow():
    rng = np.random.default_rng(0)
    t = rng.integers(0, 50, size=200_000)
    p = t.copy()
    p[:1000] = rng.integers(0, 50, size=1000)
    ari = adjusted_rand_score(t, p)
    assert 0.98 < ari < 1.0
    assert 0.98 < normalized_mutual_info_score(t, p) < 1.0


def test_matches_sklearn():
    metrics = pytest.importorskip("sklearn.metrics")
    rng = np.random.default_rng(1)
    for _ in range(300):
        n = int(rng.integers(1, 80))
        t = rng.integers(-1, int(rng.integers(1, 10)), size=n)
        p = rng.integers(0, int(rng.integers(1, 10)), size=n)
        if rng.random() < 0.2:
            p = t.copy()
        assert adjusted_rand_score(t, p) == pytest.approx(metrics.adjusted_rand_score(t, p), abs=1e-12)
        assert normalized_mutual_info_score(t, p) == pytest.approx(
            metrics.normalized_mutual_info_score(t, p), abs=1e-12
        )
    for t, p in [([1, 1, 1], [4, 4, 4]), ([0, 1, 2], [3, 4, 5]), ([0, 0, 0], [0, 1, 2]), ([0], [0])]:
        assert adjusted_rand_score(t, p) == metrics.adjusted_rand_score(t, p)
        assert normalized_mutual_info_score(t, p) == pytest.approx(metrics.normalized_mutual_info_score(t, p))


def test_unlabelled_masks_score_as_singletons():
    truth = np.array([1, 1, 1, 2, 2])
    # masks 2 and 4 left without a label (0): each its own cluster, never grouped with each other
    p = unlabelled_as_singletons(np.array([5, 5, 0, 7, 0]))
    assert len(set(p.tolist())) == 4 and p[2] != p[4] and p[0] == p[1] == 5
    # scored as the partition {0,1} {2} {3} {4}, not as if the two unlabelled masks formed a group
    assert grouping_scores(p, truth)["ari"] == pytest.approx(adjusted_rand_score(truth, np.array([5, 5, 8, 7, 9])))


def test_same_view_pairs_count_merges_and_splits_inside_each_view():
    # view 0: masks of objects 1, 2, 2, 3 predicted 7, 7, 8, 8 -> objects 1 + 2 and 2 + 3 merged, object 2 split;
    # view 1: objects 1, 1 in instance 7 (kept), an unknown mask (-1) and a dropped one (0) that count nowhere.
    # Pairs across views never count (object 1 in views 0 and 1 is not a pair).
    frames = [0, 0, 0, 0, 1, 1, 1, 1]
    pred = [7, 7, 8, 8, 7, 7, 7, 0]
    true = [1, 2, 2, 3, 1, 1, -1, 1]
    assert same_view_pairs(frames, pred, true) == {"merged": 2, "split": 1, "kept": 1}
    # relabelling predicted instances or GT objects changes nothing
    assert same_view_pairs(frames, [3, 3, 9, 9, 3, 3, 3, 0], [5, 4, 4, 6, 5, 5, -1, 5]) == {
        "merged": 2, "split": 1, "kept": 1}
    assert same_view_pairs([], [], []) == {"merged": 0, "split": 0, "kept": 0}
    with pytest.raises(ValueError):
        same_view_pairs([0], [1, 2], [1, 2])
