"""Phase-1 Hungarian loss and phase-3 cross-entropy (cues3d_ns.core.losses)."""

import math

import pytest
import torch
import torch.nn.functional as F

from cues3d_ns.core.losses import hungarian_costs, hungarian_instance_loss, instance_cross_entropy, logit_decay


def _batch(num_rays=256, num_slots=20, num_masks=5, seed=0):
    g = torch.Generator().manual_seed(seed)
    logits = torch.randn(num_rays, num_slots, generator=g)
    labels = torch.randint(1, num_masks + 1, (num_rays,), generator=g)
    return logits, labels


def test_loss_invariant_to_permuting_mask_ids():
    logits, labels = _batch()
    base = hungarian_instance_loss(logits, labels)["loss"]
    # Arbitrary, non-contiguous per-image IDs (what a segmenter writes) must give exactly the same loss.
    for perm in ([3, 1, 5, 2, 4], [5, 4, 3, 2, 1]):
        lut = torch.tensor([0] + [p * 1000 + 7 for p in perm])
        permuted = hungarian_instance_loss(logits, lut[labels])["loss"]
        assert torch.allclose(base, permuted, atol=1e-6), (base, permuted)


def test_perfect_prediction_scores_lower_than_shuffled():
    _, labels = _batch(num_masks=6)
    logits = torch.full((labels.numel(), 20), -8.0)
    logits[torch.arange(labels.numel()), labels + 7] = 8.0  # a consistent slot per mask, not the mask ID itself
    perfect = hungarian_instance_loss(logits, labels)
    shuffled = hungarian_instance_loss(logits, labels[torch.randperm(labels.numel(), generator=torch.Generator().manual_seed(1))])
    assert perfect["loss"] < 0.05
    assert perfect["matched_siou"] > 0.99
    assert shuffled["loss"] > perfect["loss"] + 0.5


def test_unlabeled_pixels_do_not_contribute():
    logits, labels = _batch()
    base = hungarian_instance_loss(logits, labels)["loss"]
    extra_logits = torch.cat([logits, 50 * torch.randn(100, logits.shape[1])])
    extra_labels = torch.cat([labels, torch.zeros(100, dtype=labels.dtype)])
    assert torch.allclose(base, hungarian_instance_loss(extra_logits, extra_labels)["loss"], atol=1e-6)


def test_all_unlabeled_gives_zero_loss_with_graph():
    logits = torch.randn(32, 10, requires_grad=True)
    out = hungarian_instance_loss(logits, torch.zeros(32, dtype=torch.long))
    assert float(out["loss"]) == 0.0
    out["loss"].backward()  # still differentiable, so the training step does not special-case it


def test_more_masks_than_slots_keeps_the_largest():
    # U = 5 → 4 matchable slots, 10 masks present.
    labels = torch.cat([torch.full((n,), i + 1) for i, n in enumerate([40, 30, 25, 20, 5, 4, 3, 2, 2, 1])])
    logits = torch.randn(labels.numel(), 5, requires_grad=True)
    out = hungarian_instance_loss(logits, labels)
    assert math.isfinite(float(out["loss"]))
    assert float(out["num_masks"]) == 4
    out["loss"].backward()
    assert logits.grad is not None and torch.isfinite(logits.grad).all()


def test_slot_zero_is_never_matched():
    labels = torch.ones(64, dtype=torch.long)
    logits = torch.full((64, 4), -5.0)
    logits[:, 0] = 10.0  # everything predicted "empty"
    out = hungarian_instance_loss(logits, labels)
    assert out["matched_siou"] < 0.05  # matched to a real slot, which has ~0 probability


def test_costs_match_reference_formulas():
    probs = torch.tensor([[0.9, 0.1], [0.2, 0.8], [0.7, 0.3]])
    onehot = torch.tensor([[1.0], [0.0], [1.0]])
    costs = hungarian_costs(probs, onehot)
    tp = 0.9 + 0.7
    fp = (0.9 + 0.2 + 0.7) - tp
    fn = 2 - tp
    assert costs["siou"][0, 0].item() == pytest.approx(tp / (tp + fp + fn + 1e-6), rel=1e-5)
    ce = -(math.log(0.9 + 1e-8) + math.log(1 - 0.2 + 1e-8) + math.log(0.7 + 1e-8)) / 3
    assert costs["ce"][0, 0].item() == pytest.approx(ce, rel=1e-5)


def test_cross_entropy_ignores_unlabeled_and_prefers_truth():
    labels = torch.tensor([1, 2, 3, 0, 0])
    good = torch.full((5, 6), -5.0)
    good[torch.arange(3), labels[:3]] = 5.0
    bad = good.roll(1, dims=1)
    assert instance_cross_entropy(good, labels) < 0.01 < instance_cross_entropy(bad, labels)
    noisy = good.clone()
    noisy[3:] = torch.randn(2, 6) * 100
    assert torch.allclose(instance_cross_entropy(good, labels), instance_cross_entropy(noisy, labels))


def test_cross_entropy_balance_counts_every_instance_equally():
    """b = 1: a 2-ray instance weighs as much as a 6-ray one; b = 0 is the plain per-ray mean (hand-computed)."""
    labels = torch.tensor([1, 1, 1, 1, 1, 1, 2, 2, 0])
    logits = torch.zeros(9, 4)
    logits[:6, 1] = 10.0  # instance 1 right (loss ~0)
    # instance 2 uniform over 4 slots: loss ln 4 per ray; the label-0 ray is excluded whatever its logits.
    per2 = math.log(4.0)
    plain = instance_cross_entropy(logits, labels)
    balanced = instance_cross_entropy(logits, labels, balance=1.0)
    small_right = float(F.cross_entropy(logits[:1], labels[:1]))
    assert plain.item() == pytest.approx((6 * small_right + 2 * per2) / 8, rel=1e-5)
    assert balanced.item() == pytest.approx((small_right + per2) / 2, rel=1e-5)
    half = instance_cross_entropy(logits, labels, balance=0.5)
    w1, w2 = 6 ** -0.5, 2 ** -0.5
    assert half.item() == pytest.approx((6 * w1 * small_right + 2 * w2 * per2) / (6 * w1 + 2 * w2), rel=1e-5)
    # Balancing changes weights only: relabelling IDs leaves it unchanged, and one ID alone equals the plain mean.
    assert instance_cross_entropy(logits[:, [0, 2, 1, 3]], torch.tensor([2] * 6 + [1, 1, 0]), 1.0).item() == \
        pytest.approx(balanced.item(), rel=1e-6)
    assert instance_cross_entropy(logits[:6], labels[:6], 1.0).item() == pytest.approx(small_right, rel=1e-5)


def test_logit_decay_revives_rays_that_saturated_logits_left_without_gradient():
    assert float(logit_decay(torch.tensor([[1.0, -3.0], [0.0, 2.0]]))) == pytest.approx((1 + 9 + 0 + 4) / 4)

    # Three of mask 1's rays are on slot 1, the fourth sits on slot 5 with a 60-nat gap (the p90 gap of a
    # machine-seed-1 run at step 999). Matching gives mask 1 slot 1, where that ray's probability is 0 in float32,
    # so the Hungarian loss gives it no gradient at all and it stays wrong forever. The decay pulls its gap down
    # until the Hungarian loss can move it onto its mask's slot.
    labels = torch.tensor([1, 1, 1, 1, 2, 2])
    start = torch.zeros(6, 20)
    start[[0, 2, 3], 1] = 8.0
    start[[4, 5], 2] = 8.0
    start[1, 5] = 60.0

    logits = start.clone().requires_grad_(True)
    hungarian_instance_loss(logits, labels)["loss"].backward()
    assert float(logits.grad[1].abs().max()) < 1e-12

    def slot_of_stuck_ray(weight: float) -> int:
        logits = start.clone().requires_grad_(True)
        opt = torch.optim.Adam([logits], lr=0.05)
        for _ in range(1000):
            opt.zero_grad()
            (hungarian_instance_loss(logits, labels)["loss"] + weight * logit_decay(logits)).backward()
            opt.step()
        return int(logits[1].argmax())

    assert slot_of_stuck_ray(0.0) == 5
    assert slot_of_stuck_ray(1e-3) == 1
