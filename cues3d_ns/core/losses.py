"""Instance losses of Cues3D (paper Sec. 3.2 and 3.4). Plain torch + scipy, no nerfstudio imports.

Probabilities: the model renders per-ray instance *logits* (volume-rendering weights detached, so the
instance loss never moves density, as in DM-NeRF) and turns them into a distribution over the U slots
with a **softmax**. We use the softmax (Panoptic Lifting's choice) rather than DM-NeRF's per-slot sigmoid
because phase 3 is a categorical cross-entropy (paper Eq. L_3rd) and inference takes the argmax: one
distribution for all three uses keeps them consistent.

Slot 0 is reserved for "no instance" (paper: "the 0th ID indicates empty"). 2D masks are numbered
1..T_n per image, phase-1 matching assigns them to slots 1..U-1, and phase-3 global IDs are slot indices
1..U-1 directly. Unlabeled pixels (ID 0) never enter either loss.
"""

from __future__ import annotations

from typing import Dict

import numpy as np
import torch
import torch.nn.functional as F
from scipy.optimize import linear_sum_assignment

EPS_LOG = 1e-8  # DM-NeRF's log(x + 1e-8)
EPS_IOU = 1e-6


def hungarian_costs(probs: torch.Tensor, onehot: torch.Tensor) -> Dict[str, torch.Tensor]:
    """Matching costs between GT masks (rows) and predicted slots (columns) over one image's rays.

    Args:
        probs: (J, S) predicted slot probabilities of the J labelled rays.
        onehot: (J, T) float one-hot of the rays' mask IDs (T masks present in the batch).

    Returns:
        dict with ``ce`` (T, S) mean binary cross-entropy and ``siou`` (T, S) soft IoU.
    """
    num_rays = probs.shape[0]
    # BCE(p, g) averaged over rays, written as two matmuls so it stays O(J·T·S) without a (J,T,S) tensor.
    log_p = torch.log(probs + EPS_LOG)
    log_1mp = torch.log(1.0 - probs + EPS_LOG)
    ce = -(onehot.T @ log_p + (1.0 - onehot).T @ log_1mp) / max(num_rays, 1)
    tp = onehot.T @ probs  # (T, S)
    fp = probs.sum(0, keepdim=True) - tp
    fn = onehot.sum(0).unsqueeze(1) - tp
    siou = tp / (tp + fp + fn + EPS_IOU)
    return {"ce": ce, "siou": siou}


def hungarian_instance_loss(
    logits: torch.Tensor,
    labels: torch.Tensor,
    unmatched_weight: float = 1.0,
) -> Dict[str, torch.Tensor]:
    """Phase-1 loss of one image's ray batch: Hungarian matching of slots to that image's mask IDs.

    The cost ``C = C_ce + (1 - sIoU)`` (the paper's ``-sIoU`` up to a constant) is matched with
    ``scipy.optimize.linear_sum_assignment`` (no gradient); the loss is the mean cost over matched pairs plus,
    as in DM-NeRF, the mean probability of the unmatched slots (which pushes them to zero).

    Args:
        logits: (J, U) rendered instance logits. Slot 0 is "empty" and is never matched.
        labels: (J,) integer mask IDs of the rays in this image, 0 = unlabeled (excluded).
        unmatched_weight: weight of the unmatched-slot term.

    Returns:
        dict of scalar tensors: ``loss`` (total), ``matched_ce``, ``matched_siou``, ``unmatched``,
        and ``num_masks`` (T_n actually matched, as a float tensor for logging).
    """
    keep = labels > 0
    zero = logits.sum() * 0.0  # keeps the graph (and the device) even when nothing is labelled
    if not bool(keep.any()):
        return {"loss": zero, "matched_ce": zero, "matched_siou": zero, "unmatched": zero, "num_masks": zero.detach()}
    logits = logits[keep]
    labels = labels[keep]
    probs = torch.softmax(logits, dim=-1)[:, 1:]  # slots 1..U-1
    num_slots = probs.shape[1]

    ids, inverse = torch.unique(labels, return_inverse=True)
    if ids.numel() > num_slots:
        # More masks in this batch than slots: keep the masks with the most rays (ties → smaller ID);
        # the data loader already caps each image at U-1 masks, so this only guards direct callers.
        counts = torch.bincount(inverse, minlength=ids.numel())
        order = torch.argsort(counts, descending=True, stable=True)[:num_slots]
        keep_mask = torch.zeros(ids.numel(), dtype=torch.bool, device=labels.device)
        keep_mask[order] = True
        ray_keep = keep_mask[inverse]
        probs = probs[ray_keep]
        remap = torch.full((ids.numel(),), -1, dtype=torch.long, device=labels.device)
        remap[keep_mask] = torch.arange(int(keep_mask.sum()), device=labels.device)
        inverse = remap[inverse[ray_keep]]
    num_masks = int(inverse.max()) + 1
    onehot = F.one_hot(inverse, num_masks).to(probs.dtype)

    costs = hungarian_costs(probs, onehot)
    total_cost = costs["ce"] + (1.0 - costs["siou"])
    rows, cols = linear_sum_assignment(total_cost.detach().float().cpu().numpy())
    rows_t = torch.as_tensor(rows, device=probs.device)
    cols_t = torch.as_tensor(cols, device=probs.device)
    matched_ce = costs["ce"][rows_t, cols_t].mean()
    matched_siou = costs["siou"][rows_t, cols_t].mean()

    unmatched_cols = np.setdiff1d(np.arange(num_slots), cols)
    if unmatched_cols.size:
        unmatched = probs[:, torch.as_tensor(unmatched_cols, device=probs.device)].mean()
    else:
        unmatched = zero
    loss = matched_ce + (1.0 - matched_siou) + unmatched_weight * unmatched
    return {
        "loss": loss,
        "matched_ce": matched_ce,
        "matched_siou": matched_siou,
        "unmatched": unmatched,
        "num_masks": torch.tensor(float(num_masks), device=probs.device),
    }


def instance_cross_entropy(logits: torch.Tensor, labels: torch.Tensor, balance: float = 0.0) -> torch.Tensor:
    """Phase-3 loss (paper Eq. L_3rd): softmax cross-entropy against the corrected global IDs.

    The paper's extra ``1/U`` factor is a constant scale folded into the loss weight. Rays whose corrected label
    is 0 (no mask) are excluded.

    Args:
        logits: (num_rays, U) instance logits.
        labels: (num_rays,) corrected global IDs, 0 = no mask.
        balance: b >= 0. Each ray is weighted by n_u^-b, n_u = the rays of its ID in this batch, weights rescaled to
            mean 1 over the kept rays. 0 is the paper's plain mean; 1 makes every instance of the batch count
            equally, so a cup's few rays are not outvoted by the table's many (issue 17).
    """
    keep = labels > 0
    if not bool(keep.any()):
        return logits.sum() * 0.0
    labels = labels[keep].long()
    per_ray = F.cross_entropy(logits[keep], labels, reduction="none")
    if balance == 0.0:
        return per_ray.mean()
    _, inverse, counts = torch.unique(labels, return_inverse=True, return_counts=True)
    weights = counts[inverse].to(per_ray.dtype).pow(-balance)
    return (weights * per_ray).sum() / weights.sum()


def logit_decay(logits: torch.Tensor) -> torch.Tensor:
    """Mean squared rendered instance logit, ``mean(z^2)`` over rays and slots: a bound on the logit scale.

    Neither instance loss bounds it, and in the field (shared hash grid and MLP, not free logits) it grows: on the
    tabletop room the step-999 gap between the two best slots had a 90th percentile of 11 nats on the run that
    grouped best, 40 on another training seed and 10,245 on a run whose phase 1 collapsed. Past ~18 nats the
    softmax is exactly 0/1 in float32: a ray stuck on the wrong slot gets no gradient from the Hungarian loss at all
    (its BCE is DM-NeRF's ``log(p + 1e-8)``, its soft IoU goes through the saturated softmax), and phase 3 starts
    from a cross-entropy of 34 to 51,464 (sessions 17-18). Penalising ``z^2`` pulls every slot towards 0, most where the
    instance losses have nothing left to say, so saturated rays come back to where the instance losses can move
    them. Softmax-invariant shifts are penalised too, which is harmless: the mean logit carries no information.
    Measured on the tabletop room (README, "A bound on the instance logits"): it bounds the scale as meant, helps one
    training seed and hurts another, so its weight defaults to 0.

    Args:
        logits: (num_rays, U) rendered instance logits.
    """
    return logits.float().pow(2).mean()
