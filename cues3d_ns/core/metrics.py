"""Evaluation metrics reported by the Cues3D paper (Sec. 4.1 "Evaluation Metrics").

All functions are pure numpy; nothing here imports torch or nerfstudio.  Each protocol follows the
code the numbers in the paper (and the baselines it compares with) were produced with, as summarized
in section 3 of the team's reference notes (``shared/docs/reference-notes.md``, kept beside the repository, not in it):

* **3D class-agnostic instance AP / AP50 / AP25** -- :func:`scannet_instance_ap`,
  :func:`scannet_instance_ap_scenes`.  A faithful port of the ScanNet benchmark script
  ``ScanNet/BenchmarkScripts/3d_evaluation/evaluate_semantic_instance.py`` (functions
  ``assign_instances_for_scan``, ``evaluate_matches`` and ``compute_averages``; the Python-3
  version, whose void mask is ``not in1d(gt_ids // 1000, VALID_CLASS_IDS)``).  The paper writes
  "mAP from 50 % to 95 % at 5 % intervals", the usual wording for this benchmark; the benchmark
  itself averages over ``np.arange(0.5, 0.95, 0.05)`` = 0.50 ... 0.90 (nine values, 0.95 is not
  included), and these exact floating-point thresholds are used here.
* **PQ^scene** -- :func:`panoptic_quality_scene`.  A port of Panoptic Lifting's
  ``calculate_panoptic_quality_folders`` + ``util/panoptic_quality.panoptic_quality``
  (nihalsid/panoptic-lifting, itself derived from torchmetrics' panoptic quality): the pixels of all
  test frames are pooled into one list, so a segment is a scene-level object.
* **Semantic mIoU / mAcc** -- :func:`confusion_matrix`, :func:`semantic_scores`: one confusion
  matrix over all evaluated pixels (2D) or points (3D), class means over the classes present in
  the ground truth (reference notes; see :func:`semantic_scores` for how this differs from Panoptic
  Lifting's own mIoU helper).  :func:`per_class_iou_table` sets two such matrices side by side per
  class (e.g. the voted semantic renders vs the 2D semantic maps they were voted from).
* **Instance recall by size** -- :func:`instance_recall_by_size` (not a paper metric; issue 17): the
  fraction of GT thing instances matched by a predicted instance at IoU > 0.5, pixels pooled over
  the frames as PQ^scene pools them, bucketed by each GT instance's mean pixel area.

ARI / NMI for mask groupings live in :mod:`cues3d_ns.core.grouping_metrics`.
"""

from __future__ import annotations

import math
import warnings
from typing import Dict, List, Mapping, Optional, Sequence, Set, Union

import numpy as np

__all__ = [
    "RECALL_SIZE_EDGES",
    "SCANNET_OVERLAPS",
    "confusion_matrix",
    "instance_recall_by_size",
    "per_class_iou_table",
    "panoptic_quality_scene",
    "scannet_instance_ap",
    "scannet_instance_ap_scenes",
    "semantic_scores",
]

# The benchmark's `opt.overlaps`: np.append(np.arange(0.5, 0.95, 0.05), 0.25).  Kept bit-for-bit
# (np.arange yields 0.6000000000000001, 0.7000000000000002, ...), because both the strict IoU test
# and the `proportion_ignore <= overlap_th` test compare against these exact values.
SCANNET_OVERLAPS = np.append(np.arange(0.5, 0.95, 0.05), 0.25)

_AGNOSTIC = "object"  # the single label of class-agnostic evaluation


# ----------------------------------------------------------------------------------------------
# 3D instance AP (ScanNet benchmark)
# ----------------------------------------------------------------------------------------------


def _as_mask_list(pred_masks, num_points: int) -> List[np.ndarray]:
    """Predictions as a list of (P,) bool arrays in file order ((K, P) arrays are split by row)."""
    if isinstance(pred_masks, np.ndarray):
        if pred_masks.ndim == 1 and pred_masks.size == 0:
            return []
        if pred_masks.ndim != 2:
            raise ValueError(f"pred_masks array must be (K, P), got shape {pred_masks.shape}")
        masks = list(pred_masks)
    else:
        masks = list(pred_masks)
    out = []
    for k, m in enumerate(masks):
        m = np.asarray(m).reshape(-1)
        if m.shape[0] != num_points:
            raise ValueError(f"prediction {k} has {m.shape[0]} points, the GT has {num_points}")
        # The benchmark reads integer mask files and binarizes them with `!= 0`.
        out.append(m if m.dtype == bool else m != 0)
    return out


def _assign_instances_for_scan(
    gt_labels,
    pred_masks,
    pred_scores,
    pred_classes,
    valid_class_ids: np.ndarray,
    class_agnostic: bool,
    min_region_size: int,
):
    """Port of the benchmark's ``assign_instances_for_scan`` (plus ``util_3d.get_instances``).

    Returns ``(gt2pred, pred2gt)``: per label, the GT instances (ascending encoded id) each with
    the predictions that intersect it (in file order), and the predictions (file order) each with
    the GT instances of its label that it intersects.
    """
    gt_ids = np.asarray(gt_labels).reshape(-1).astype(np.int64)
    num_points = gt_ids.shape[0]
    masks = _as_mask_list(pred_masks, num_points)
    scores = np.asarray(pred_scores, dtype=np.float64).reshape(-1)
    if scores.shape[0] != len(masks):
        raise ValueError(f"{len(masks)} prediction masks but {scores.shape[0]} scores")
    if not class_agnostic:
        if pred_classes is None:
            raise ValueError("pred_classes is required when class_agnostic=False")
        pred_classes = np.asarray(pred_classes).reshape(-1).astype(np.int64)
        if pred_classes.shape[0] != len(masks):
            raise ValueError(f"{len(masks)} prediction masks but {pred_classes.shape[0]} classes")
    valid_set = {int(c) for c in valid_class_ids}

    def label_of(class_id: int):
        return _AGNOSTIC if class_agnostic else int(class_id)

    labels = [_AGNOSTIC] if class_agnostic else sorted(valid_set)

    # GT instances: distinct non-zero ids of a valid class, ascending (np.unique order), as in
    # util_3d.get_instances.  `instance_id >= 1000` (class 0 "groups") never passes: 0 is never valid.
    gt2pred: Dict = {lab: [] for lab in labels}
    gt_list = []
    uniq, inverse, counts = np.unique(gt_ids, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    uniq_to_gt = np.full(uniq.shape[0], -1, dtype=np.int64)
    for u, (iid, cnt) in enumerate(zip(uniq.tolist(), counts.tolist())):
        if iid == 0 or (iid // 1000) not in valid_set:
            continue
        gt = {"instance_id": int(iid), "label": label_of(iid // 1000), "vert_count": int(cnt), "matched_pred": []}
        uniq_to_gt[u] = len(gt_list)
        gt_list.append(gt)
        gt2pred[gt["label"]].append(gt)
    gt_index = uniq_to_gt[inverse]  # point -> index into `gt_list`, -1 = no evaluated GT
    gt_label_of = [g["label"] for g in gt_list]

    # Void: every point whose class is not evaluated (unannotated 0, wall/floor/..., class-0 groups).
    bool_void = ~np.isin(gt_ids // 1000, np.asarray(sorted(valid_set), dtype=np.int64))

    pred2gt: Dict = {lab: [] for lab in labels}
    for k, mask in enumerate(masks):
        if class_agnostic:
            label = _AGNOSTIC
        else:
            if int(pred_classes[k]) not in valid_set:
                continue  # benchmark: `if not label_id in ID_TO_LABEL: continue`
            label = int(pred_classes[k])
        num = int(np.count_nonzero(mask))
        if num < min_region_size:
            continue  # benchmark: small (or empty) predictions are dropped before matching
        pred = {
            "pred_id": k,
            "vert_count": num,
            "confidence": float(scores[k]),
            "void_intersection": int(np.count_nonzero(bool_void & mask)),
            "matched_gt": [],
        }
        idx = gt_index[mask]
        inter = np.bincount(idx[idx >= 0], minlength=len(gt_list))
        # Only GT of the prediction's own label is associated (all GT in class-agnostic mode).
        for g in np.flatnonzero(inter).tolist():
            if gt_label_of[g] != label:
                continue
            n = int(inter[g])
            pred["matched_gt"].append((gt_list[g], n))
            gt_list[g]["matched_pred"].append((pred, n))
        pred2gt[label].append(pred)
    return gt2pred, pred2gt


def _benchmark_ap(y_true: np.ndarray, y_score: np.ndarray, hard_false_negatives: int) -> float:
    """The benchmark's precision-recall integration (``evaluate_matches``, "compute average precision").

    Precision/recall are taken at every unique score (all examples scoring >= it), an artificial
    point (recall 0, precision 1) is appended, and the curve is integrated with step widths
    ``0.5 * (r[i-1] - r[i+1])`` obtained by ``np.convolve(recall_for_conv, [-0.5, 0, 0.5], 'valid')``.
    With constant confidences the curve has one real point (R, P) and this yields R * (1 + P) / 2.
    """
    if y_score.shape[0] == 0:
        # Every prediction was ignored and no GT was matched: the benchmark would index an empty
        # cumsum here (IndexError); recall is 0 at every threshold, so the AP is 0.
        return 0.0
    score_arg_sort = np.argsort(y_score)
    y_score_sorted = y_score[score_arg_sort]
    y_true_sorted = y_true[score_arg_sort]
    y_true_sorted_cumsum = np.cumsum(y_true_sorted)

    _, unique_indices = np.unique(y_score_sorted, return_index=True)
    num_prec_recall = len(unique_indices) + 1

    num_examples = len(y_score_sorted)
    num_true_examples = y_true_sorted_cumsum[-1]
    precision = np.zeros(num_prec_recall)
    recall = np.zeros(num_prec_recall)

    # index -1 (first unique score) then reads this appended 0
    y_true_sorted_cumsum = np.append(y_true_sorted_cumsum, 0)
    for idx_res, idx_scores in enumerate(unique_indices):
        cumsum = y_true_sorted_cumsum[idx_scores - 1]
        tp = num_true_examples - cumsum
        fp = num_examples - idx_scores - tp
        fn = cumsum + hard_false_negatives
        precision[idx_res] = float(tp) / (tp + fp)
        recall[idx_res] = float(tp) / (tp + fn)

    # first point in curve is artificial
    precision[-1] = 1.0
    recall[-1] = 0.0

    recall_for_conv = np.copy(recall)
    recall_for_conv = np.append(recall_for_conv[0], recall_for_conv)
    recall_for_conv = np.append(recall_for_conv, 0.0)
    step_widths = np.convolve(recall_for_conv, [-0.5, 0, 0.5], "valid")
    return float(np.dot(precision, step_widths))


def _evaluate_matches(scenes, labels, overlaps: np.ndarray, min_region_size: int) -> np.ndarray:
    """Port of the benchmark's ``evaluate_matches``: AP per (label, overlap); NaN = no GT, no pred.

    ``scenes`` is a list of ``(gt2pred, pred2gt)``; true/false positives are pooled over scenes
    before the precision-recall curve is built (not an average of per-scene APs).
    """
    ap = np.zeros((len(labels), len(overlaps)), dtype=np.float64)
    for oi, overlap_th in enumerate(overlaps):
        # Reset per threshold, shared by all labels (a prediction has one label anyway).
        pred_visited = {}
        for si, (_, pred2gt) in enumerate(scenes):
            for preds in pred2gt.values():
                for p in preds:
                    pred_visited[(si, p["pred_id"])] = False
        for li, label in enumerate(labels):
            y_true: List[float] = []
            y_score: List[float] = []
            hard_false_negatives = 0
            has_gt = False
            has_pred = False
            for si, (gt2pred, pred2gt) in enumerate(scenes):
                pred_instances = pred2gt[label]
                # Small GT is left out of the TP/FN bookkeeping (it still counts as "ignore" below).
                gt_instances = [g for g in gt2pred[label] if g["vert_count"] >= min_region_size]
                has_gt = has_gt or bool(gt_instances)
                has_pred = has_pred or bool(pred_instances)

                cur_true = [1.0] * len(gt_instances)
                cur_score = [-math.inf] * len(gt_instances)
                cur_match = [False] * len(gt_instances)
                # Greedy assignment: GT in ascending id order, its predictions in file order.
                for gti, gt in enumerate(gt_instances):
                    found_match = False
                    for pred, intersection in gt["matched_pred"]:
                        if pred_visited[(si, pred["pred_id"])]:
                            continue
                        overlap = float(intersection) / (gt["vert_count"] + pred["vert_count"] - intersection)
                        if overlap > overlap_th:  # strict
                            confidence = pred["confidence"]
                            if cur_match[gti]:
                                # A second match for this GT: the GT keeps the higher score and the
                                # lower score becomes a false positive.  As in the benchmark, this
                                # prediction is *not* marked visited (it may still match a later GT).
                                max_score = max(cur_score[gti], confidence)
                                min_score = min(cur_score[gti], confidence)
                                cur_score[gti] = max_score
                                cur_true.append(0.0)
                                cur_score.append(min_score)
                                cur_match.append(True)
                            else:
                                found_match = True
                                cur_match[gti] = True
                                cur_score[gti] = confidence
                                pred_visited[(si, pred["pred_id"])] = True
                    if not found_match:
                        hard_false_negatives += 1
                # remove non-matched ground truth instances (they are the hard false negatives)
                cur_true = [t for t, m in zip(cur_true, cur_match) if m]
                cur_score = [s for s, m in zip(cur_score, cur_match) if m]

                # Non-matched predictions are false positives unless mostly on ignored points.
                for pred in pred_instances:
                    found_gt = False
                    # `matched_gt` includes small GT: a match to it makes the prediction neither TP nor FP.
                    for gt, intersection in pred["matched_gt"]:
                        overlap = float(intersection) / (gt["vert_count"] + pred["vert_count"] - intersection)
                        if overlap > overlap_th:
                            found_gt = True
                            break
                    if not found_gt:
                        num_ignore = pred["void_intersection"]
                        for gt, intersection in pred["matched_gt"]:
                            # (the benchmark also adds GT "groups", instance_id < 1000; they never
                            # exist here because class 0 is never a valid class)
                            if gt["vert_count"] < min_region_size:
                                num_ignore += intersection
                        proportion_ignore = float(num_ignore) / pred["vert_count"]
                        if proportion_ignore <= overlap_th:
                            cur_true.append(0.0)
                            cur_score.append(pred["confidence"])

                y_true.extend(cur_true)
                y_score.extend(cur_score)

            if has_gt and has_pred:
                ap[li, oi] = _benchmark_ap(np.asarray(y_true), np.asarray(y_score), hard_false_negatives)
            elif has_gt:
                ap[li, oi] = 0.0
            else:
                ap[li, oi] = math.nan
    return ap


def _nanmean(x) -> float:
    x = np.asarray(x, dtype=np.float64)
    return float(np.mean(x[np.isfinite(x)])) if np.isfinite(x).any() else math.nan


def scannet_instance_ap_scenes(
    scenes: Sequence[Mapping],
    valid_class_ids: Optional[Sequence[int]] = None,
    class_agnostic: bool = True,
    min_region_size: int = 100,
    overlaps: Optional[Sequence[float]] = None,
) -> dict:
    """ScanNet-benchmark AP over several scenes, pooled the way the benchmark pools them.

    True/false positives of all scenes enter one precision-recall curve per class and threshold,
    so the result is *not* the mean of per-scene APs.

    Args:
        scenes: one mapping per scene with keys ``gt_labels``, ``pred_masks``, ``pred_scores`` and (for
            ``class_agnostic=False``) ``pred_classes`` -- the arguments of :func:`scannet_instance_ap`.
        valid_class_ids: the evaluated classes; default: every non-zero class present in any scene's GT.
        class_agnostic: all GT instances and predictions get one label ("object").
        min_region_size: predictions and GT with fewer points are skipped (benchmark: 100).
        overlaps: IoU thresholds; default :data:`SCANNET_OVERLAPS`.

    Returns:
        The same dictionary as :func:`scannet_instance_ap`.
    """
    overlaps = SCANNET_OVERLAPS if overlaps is None else np.asarray(overlaps, dtype=np.float64).reshape(-1)
    if valid_class_ids is None:
        present = set()
        for s in scenes:
            g = np.asarray(s["gt_labels"]).reshape(-1).astype(np.int64)
            present.update((np.unique(g[g != 0]) // 1000).tolist())
        valid_class_ids = sorted(present)
    # 0 is "unannotated" (and ids < 1000 are the benchmark's class-0 "groups"): never a GT class.
    valid = np.asarray(sorted({int(c) for c in valid_class_ids} - {0}), dtype=np.int64)
    labels = [_AGNOSTIC] if class_agnostic else valid.tolist()

    matched = [
        _assign_instances_for_scan(
            s["gt_labels"], s["pred_masks"], s["pred_scores"], s.get("pred_classes"),
            valid, class_agnostic, min_region_size,
        )
        for s in scenes
    ]
    ap = _evaluate_matches(matched, labels, overlaps, min_region_size)

    # compute_averages: AP over all thresholds except 0.25; NaN classes (no GT, no prediction) skipped.
    o50 = np.isclose(overlaps, 0.5)
    o25 = np.isclose(overlaps, 0.25)
    o_all = ~o25

    def summary(rows: np.ndarray) -> dict:
        return {
            "ap": _nanmean(rows[:, o_all]),
            "ap50": _nanmean(rows[:, o50]),
            "ap25": _nanmean(rows[:, o25]),
            "per_threshold": {round(float(t), 4): _nanmean(rows[:, i]) for i, t in enumerate(overlaps)},
        }

    result = summary(ap)
    result["num_gt"] = int(sum(len(g) for gt2pred, _ in matched for g in gt2pred.values()))
    result["num_pred"] = int(sum(len(p) for _, pred2gt in matched for p in pred2gt.values()))
    if not class_agnostic:
        result["classes"] = {lab: summary(ap[li : li + 1]) for li, lab in enumerate(labels)}
    return result


def scannet_instance_ap(
    gt_labels: np.ndarray,
    pred_masks: Union[Sequence[np.ndarray], np.ndarray],
    pred_scores: np.ndarray,
    pred_classes: Optional[np.ndarray] = None,
    valid_class_ids: Optional[Sequence[int]] = None,
    class_agnostic: bool = True,
    min_region_size: int = 100,
    overlaps: Optional[Sequence[float]] = None,
) -> dict:
    """3D instance AP of one scene, exactly as the ScanNet benchmark computes it.

    Args:
        gt_labels: (P,) ints per point, ``class_id * 1000 + instance``; 0 = unannotated.
        pred_masks: K masks over the same P points, as a list of (P,) arrays or a (K, P) array
            (non-zero = inside), in file order -- greedy matching depends on this order.
        pred_scores: (K,) confidences.  They must be real scores: with constant confidences the
            AP collapses to ``R * (1 + P) / 2`` (R, P: recall and precision of the whole set).
        pred_classes: (K,) class ids, needed only for ``class_agnostic=False``; predictions of a
            class outside ``valid_class_ids`` are skipped, like the benchmark does.
        valid_class_ids: the evaluated classes (e.g. the thing classes, without wall/floor/
            ceiling).  Default: every non-zero class present in ``gt_labels``.
        class_agnostic: all GT instances and predictions get one label ("object").
        min_region_size: predictions and GT with fewer points are skipped (benchmark: 100).
        overlaps: IoU thresholds; default :data:`SCANNET_OVERLAPS` (0.50:0.05:0.90 and 0.25).

    Protocol (``evaluate_semantic_instance.py``):

    * GT instances are the distinct non-zero ids of valid classes, in ascending id order; points
      of any other class (and unannotated points) are *void*.
    * A prediction matches a GT when IoU > threshold (strict).  For each GT (ascending id), its
      intersecting, not yet visited predictions are scanned in file order: the first match is
      marked visited; every further match adds one false positive carrying the lower of the two
      scores while the GT (true positive) keeps the higher one.
    * A GT with no match is a false negative.  GT smaller than ``min_region_size`` is neither.
    * A prediction matching no GT (small GT included) is a false positive only if the fraction of
      its points on void or small-GT points is ``<= threshold``; otherwise it is ignored.
    * AP integrates the precision-recall curve with the benchmark's step rule (see
      :func:`_benchmark_ap`); a class with GT but no prediction scores 0, a class with neither is
      NaN and left out of the means.

    Returns:
        ``{"ap": mean over 0.50..0.90, "ap50", "ap25", "per_threshold": {th: AP}, "num_gt",
        "num_pred"}`` (``num_*`` count evaluated GT instances/predictions, small GT included,
        small predictions excluded), plus ``"classes": {class_id: {...same keys...}}`` when
        ``class_agnostic=False`` (then the top-level values average over classes, NaN skipped).
    """
    scene = {"gt_labels": gt_labels, "pred_masks": pred_masks, "pred_scores": pred_scores, "pred_classes": pred_classes}
    return scannet_instance_ap_scenes(
        [scene],
        valid_class_ids=valid_class_ids,
        class_agnostic=class_agnostic,
        min_region_size=min_region_size,
        overlaps=overlaps,
    )


# ----------------------------------------------------------------------------------------------
# PQ^scene (Panoptic Lifting)
# ----------------------------------------------------------------------------------------------


def _pool(frames, name: str) -> np.ndarray:
    if isinstance(frames, np.ndarray):
        frames = [frames]
    arrs = [np.asarray(f).reshape(-1) for f in frames]
    if not arrs:
        raise ValueError(f"{name}: no frames")
    return np.concatenate(arrs).astype(np.int64)


def _segments(sem: np.ndarray, inst: np.ndarray, void: np.ndarray):
    """Factorize (class, instance) pairs: per-pixel segment index (-1 = void) and each segment's class."""
    u_c, c_idx = np.unique(sem, return_inverse=True)
    u_i, i_idx = np.unique(inst, return_inverse=True)
    key = c_idx.reshape(-1).astype(np.int64) * max(len(u_i), 1) + i_idx.reshape(-1)
    key[void] = -1
    seg_keys, seg_idx = np.unique(key, return_inverse=True)
    seg_idx = seg_idx.reshape(-1).astype(np.int64)
    if seg_keys.size and seg_keys[0] == -1:
        seg_idx -= 1  # void pixels -> -1, segments -> 0..S-1
        seg_keys = seg_keys[1:]
    seg_class = u_c[seg_keys // max(len(u_i), 1)] if seg_keys.size else np.zeros(0, dtype=np.int64)
    return seg_idx, seg_class.astype(np.int64)


def panoptic_quality_scene(
    pred_sem: Union[Sequence[np.ndarray], np.ndarray],
    pred_inst: Union[Sequence[np.ndarray], np.ndarray],
    gt_sem: Union[Sequence[np.ndarray], np.ndarray],
    gt_inst: Union[Sequence[np.ndarray], np.ndarray],
    thing_classes: Set[int],
    void_class: int = 0,
    min_class_fraction: float = 0.005,
    stuff_classes: Optional[Set[int]] = None,
    pred_void_is_class: bool = True,
) -> dict:
    """Scene-level panoptic quality PQ^scene of Panoptic Lifting (Siddiqui et al., CVPR 2023).

    Args:
        pred_sem, pred_inst, gt_sem, gt_inst: per test frame, semantic class and instance id maps
            (any shape; a single array is one frame).  Instance ids must already be consistent
            across frames (one id per object in the whole scene); they are *not* re-indexed per
            frame -- that is what makes the metric scene-level.
        thing_classes: classes whose segments are (class, instance) pairs.  Every other class is
            stuff: its instance ids are ignored and it forms one segment per class.
        void_class: GT pixels of this class are dropped before anything else.
        min_class_fraction: classes under this fraction (0.5 %) of the pooled pixels on either side
            are removed (see below).
        stuff_classes: optional fixed stuff set; classes in neither set become void on both sides
            (Panoptic Lifting's ``allow_unknown_preds_category=True``).  Default: every observed
            non-thing, non-void class is stuff.
        pred_void_is_class: True (default, Panoptic Lifting's scorer, which lists class 0 among its
            stuff classes): a predicted ``void_class`` pixel belongs to a stuff class of its own, which
            can only produce false positives, so unlabelled predictions cost PQ. False: predicted
            ``void_class`` pixels are "no prediction" (void) and only leave the unions.

    Protocol (``calculate_panoptic_quality_folders`` -> ``panoptic_quality``):

    1. Pool all frames into one pixel list; drop the pixels whose GT class is ``void_class``.
    2. Class filter (``get_non_robust_classes_for_image`` + ``unused_classes``): a class is removed
       when, among the classes that *occur* on a side, it covers < ``min_class_fraction`` of the
       pooled pixels on the prediction side or on the GT side (both fractions use the same pooled
       count).  A class absent from one side is not "under 0.5 %" there.  Removed classes vanish
       from both sides: their pixels become void in the prediction and in the GT (segments are
       removed, pixels are not), and they leave the class means.
    3. A predicted and a GT segment of the same class match when IoU > 0.5, where the union leaves
       out the predicted segment's pixels on GT void and the GT segment's pixels predicted void.
    4. Unmatched GT segments are false negatives unless > 50 % of them is predicted void;
       unmatched predicted segments are false positives unless > 50 % of them lies on GT void.
    5. Per class: ``PQ = sum IoU / (TP + FP/2 + FN/2)``, ``SQ = sum IoU / TP``, ``RQ = TP / (TP +
       FP/2 + FN/2)`` (0 when the denominator is 0).  ``pq``, ``sq``, ``rq`` are each averaged over
       all classes that survive step 2 -- including, as in Panoptic Lifting, a class whose
       segments were all skipped in step 4 (it scores 0) -- and ``*_things`` / ``*_stuff`` over
       those subsets (NaN when empty).  Thing pixels with instance id 0 form an ordinary segment
       ``(class, 0)``, as in Panoptic Lifting.  (Panoptic Lifting divides integer tensors, so its
       IoUs are float32; here they are float64 -- differences of ~1e-8.)

    Returns:
        ``{"pq", "sq", "rq", "pq_things", "sq_things", "rq_things", "pq_stuff", "sq_stuff",
        "rq_stuff", "classes": {c: {"pq", "sq", "rq", "tp", "fp", "fn", "iou_sum", "is_thing"}},
        "removed_classes": sorted list, "num_pixels": evaluated pixel count}``.
    """
    ps, pi, gs, gi = (_pool(x, n) for x, n in ((pred_sem, "pred_sem"), (pred_inst, "pred_inst"), (gt_sem, "gt_sem"), (gt_inst, "gt_inst")))
    if not (ps.shape == pi.shape == gs.shape == gi.shape):
        raise ValueError(f"pooled sizes differ: pred_sem {ps.shape}, pred_inst {pi.shape}, gt_sem {gs.shape}, gt_inst {gi.shape}")
    things = {int(c) for c in thing_classes}

    # 1. drop GT-void pixels (Panoptic Lifting: `valid_mask = ~np.isin(img_target_sem, faulty_gt)`)
    keep = gs != void_class
    ps, pi, gs, gi = ps[keep], pi[keep], gs[keep], gi[keep]
    n = int(ps.shape[0])

    # 2. class sets
    pred_u, pred_n = np.unique(ps, return_counts=True)
    gt_u, gt_n = np.unique(gs, return_counts=True)
    present = set(pred_u.tolist()) | set(gt_u.tolist())
    if stuff_classes is None:
        stuff = present - things - {void_class}
    else:
        stuff = {int(c) for c in stuff_classes} - things
    if pred_void_is_class:
        stuff.add(void_class)
    else:
        stuff.discard(void_class)
    non_robust = set()
    if n > 0:
        non_robust = set(pred_u[pred_n / n < min_class_fraction].tolist()) | set(gt_u[gt_n / n < min_class_fraction].tolist())
    things_eval = (things & present) - non_robust
    stuff_eval = (stuff & present) - non_robust
    classes = sorted(things_eval | stuff_eval)
    removed = sorted(((things | stuff) & present) - set(classes))

    # Preprocess (`_prepocess_image`): stuff instance ids -> 0, pixels of other classes -> void.
    cls_arr = np.asarray(classes, dtype=np.int64)
    thing_arr = np.asarray(sorted(things_eval), dtype=np.int64)
    p_void = ~np.isin(ps, cls_arr)
    g_void = ~np.isin(gs, cls_arr)
    pi = np.where(np.isin(ps, thing_arr), pi, 0)
    gi = np.where(np.isin(gs, thing_arr), gi, 0)
    p_seg, p_cls = _segments(ps, pi, p_void)
    g_seg, g_cls = _segments(gs, gi, g_void)
    n_p, n_g = len(p_cls), len(g_cls)

    # Intersection table with a void row/column (index n_p / n_g).
    pv = np.where(p_seg < 0, n_p, p_seg)
    gv = np.where(g_seg < 0, n_g, g_seg)
    table = np.bincount(pv * (n_g + 1) + gv, minlength=(n_p + 1) * (n_g + 1)).reshape(n_p + 1, n_g + 1)
    pred_area = table[:n_p].sum(axis=1)  # includes pixels on GT void
    gt_area = table[:, :n_g].sum(axis=0)  # includes pixels predicted void
    pred_void_area = table[:n_p, n_g]  # predicted segment on GT void
    void_gt_area = table[n_p, :n_g]  # GT segment predicted void

    col = {c: j for j, c in enumerate(classes)}
    iou_sum = np.zeros(len(classes))
    tp = np.zeros(len(classes), dtype=np.int64)
    fp = np.zeros(len(classes), dtype=np.int64)
    fn = np.zeros(len(classes), dtype=np.int64)

    # 3. matching; IoU > 0.5 makes each match unique, so no assignment step is needed.
    p_matched = np.zeros(n_p, dtype=bool)
    g_matched = np.zeros(n_g, dtype=bool)
    for a, b in zip(*np.nonzero(table[:n_p, :n_g])):
        if p_cls[a] != g_cls[b]:
            continue
        inter = table[a, b]
        union = pred_area[a] - pred_void_area[a] + gt_area[b] - void_gt_area[b] - inter
        iou = inter / union
        if iou > 0.5:
            p_matched[a] = g_matched[b] = True
            j = col[int(p_cls[a])]
            iou_sum[j] += iou
            tp[j] += 1

    # 4. unmatched segments, skipping the mostly-void ones
    for b in np.flatnonzero(~g_matched):
        if void_gt_area[b] / gt_area[b] > 0.5:
            continue
        fn[col[int(g_cls[b])]] += 1
    for a in np.flatnonzero(~p_matched):
        if pred_void_area[a] / pred_area[a] > 0.5:
            continue
        fp[col[int(p_cls[a])]] += 1

    # 5. per-class and averaged scores (`_panoptic_quality_compute`)
    denom = tp + 0.5 * fp + 0.5 * fn
    with np.errstate(divide="ignore", invalid="ignore"):
        pq = np.where(denom > 0, iou_sum / np.where(denom > 0, denom, 1), 0.0)
        sq = np.where(tp > 0, iou_sum / np.where(tp > 0, tp, 1), 0.0)
        rq = np.where(denom > 0, tp / np.where(denom > 0, denom, 1), 0.0)
    is_thing = np.asarray([c in things_eval for c in classes], dtype=bool)

    def mean(x: np.ndarray, sel: np.ndarray) -> float:
        return float(np.mean(x[sel])) if sel.any() else math.nan

    every = np.ones(len(classes), dtype=bool)
    out = {}
    for suffix, sel in (("", every), ("_things", is_thing), ("_stuff", ~is_thing)):
        out["pq" + suffix] = mean(pq, sel)
        out["sq" + suffix] = mean(sq, sel)
        out["rq" + suffix] = mean(rq, sel)
    out["classes"] = {
        c: {
            "pq": float(pq[j]), "sq": float(sq[j]), "rq": float(rq[j]),
            "tp": int(tp[j]), "fp": int(fp[j]), "fn": int(fn[j]),
            "iou_sum": float(iou_sum[j]), "is_thing": bool(is_thing[j]),
        }
        for j, c in enumerate(classes)
    }
    out["removed_classes"] = removed
    out["num_pixels"] = n
    return out


# ----------------------------------------------------------------------------------------------
# Semantic mIoU / mAcc
# ----------------------------------------------------------------------------------------------


def confusion_matrix(pred: np.ndarray, gt: np.ndarray, num_classes: int, ignore: Optional[int] = 0) -> np.ndarray:
    """(num_classes, num_classes) int64 counts, rows = GT class, columns = predicted class.

    Accumulate one matrix over all evaluated pixels (2D) or points (3D) of a scene/dataset by summing -- the
    scores are computed once from the total, not averaged per frame.

    Args:
        pred: predicted class per element (any shape; flattened).
        gt: GT class per element, same number of elements as ``pred``.
        num_classes: the number of classes; labels must lie in ``[0, num_classes)``.
        ignore: elements whose GT is this class are left out (``None`` keeps all); a prediction of the
            ``ignore`` class on an evaluated element is an ordinary miss (column ``ignore``).

    Raises:
        ValueError: ``pred`` and ``gt`` differ in size, or a kept label is outside ``[0, num_classes)`` (map "no
            prediction" to a class first).
    """
    p = np.asarray(pred).reshape(-1).astype(np.int64)
    g = np.asarray(gt).reshape(-1).astype(np.int64)
    if p.shape != g.shape:
        raise ValueError(f"pred has {p.shape[0]} elements, gt has {g.shape[0]}")
    if ignore is not None:
        keep = g != ignore
        p, g = p[keep], g[keep]
    for name, a in (("pred", p), ("gt", g)):
        if a.size and (a.min() < 0 or a.max() >= num_classes):
            raise ValueError(f"{name} labels must lie in [0, {num_classes}), got [{a.min()}, {a.max()}]")
    return np.bincount(g * num_classes + p, minlength=num_classes * num_classes).reshape(num_classes, num_classes).astype(np.int64)


def semantic_scores(conf: np.ndarray, ignore: Optional[int] = 0) -> dict:
    """mIoU / mAcc from one accumulated confusion matrix (rows GT, columns prediction).

    ``IoU_c = TP / (TP + FP + FN)`` and ``Acc_c = TP / (TP + FN)`` (per-class recall); the means run
    over the classes present in the GT (row sum > 0), excluding ``ignore`` -- the reference-notes
    protocol.  (Panoptic Lifting's own ``calculate_miou`` instead averages over classes present on
    either side minus rarely seen ones; the paper follows the notes here.)  Classes absent from the
    GT get NaN per-class values.

    Args:
        conf: (C, C) confusion matrix (:func:`confusion_matrix`, summed).
        ignore: class left out of the means (None: none).

    Returns:
        ``miou``, ``macc``, the overall accuracy ``oacc`` (trace / total over evaluated GT rows), and the
        per-class arrays ``iou``, ``acc`` and ``present`` (the classes the means run over).

    Raises:
        ValueError: ``conf`` is not a square matrix.
    """
    conf = np.asarray(conf, dtype=np.float64)
    if conf.ndim != 2 or conf.shape[0] != conf.shape[1]:
        raise ValueError(f"confusion matrix must be square, got {conf.shape}")
    k = conf.shape[0]
    tp = np.diag(conf)
    gt_count = conf.sum(axis=1)
    pred_count = conf.sum(axis=0)
    present = gt_count > 0
    if ignore is not None and 0 <= ignore < k:
        present[ignore] = False
    with warnings.catch_warnings(), np.errstate(divide="ignore", invalid="ignore"):
        warnings.simplefilter("ignore", RuntimeWarning)
        iou = np.where(present, tp / (gt_count + pred_count - tp), math.nan)
        acc = np.where(present, tp / gt_count, math.nan)
    total = gt_count[present].sum()
    return {
        "miou": float(np.mean(iou[present])) if present.any() else math.nan,
        "macc": float(np.mean(acc[present])) if present.any() else math.nan,
        "oacc": float(tp[present].sum() / total) if total > 0 else math.nan,
        "iou": iou,
        "acc": acc,
        "present": present,
    }


def per_class_iou_table(conf: np.ndarray, conf_input: Optional[np.ndarray] = None,
                        names: Optional[Mapping[int, str]] = None, ignore: Optional[int] = 0) -> dict:
    """Per-class IoU of a prediction and, optionally, of a second one scored on the same pixels (the input maps).

    Args:
        conf: accumulated :func:`confusion_matrix` (rows GT, columns prediction).
        conf_input: optional second matrix over the *same* evaluated pixels (e.g. of the input maps).
        names: class id → name for the row keys (default: the id as a string).
        ignore: class left out (as in :func:`semantic_scores`).

    Returns:
        ``{"miou", "per_class"}`` (plus ``miou_input`` with ``conf_input``): ``per_class`` has a row per class
        present in the GT (row sum > 0, ``ignore`` left out), keyed by name, in class-id order:
        ``{"class_id", "gt_pixels", "iou", "iou_input", "iou_delta"}`` (``iou - iou_input``; the two
        input keys only with ``conf_input``). ``miou`` / ``miou_input`` are the means of those rows,
        i.e. exactly :func:`semantic_scores`' ``miou`` of each matrix.

    Raises:
        ValueError: the two matrices differ in shape or in their GT row sums.
    """
    conf = np.asarray(conf, dtype=np.int64)
    sc = semantic_scores(conf, ignore=ignore)
    sc_in = None
    if conf_input is not None:
        conf_input = np.asarray(conf_input, dtype=np.int64)
        if conf_input.shape != conf.shape:
            raise ValueError(f"confusion matrices differ in shape: {conf.shape} vs {conf_input.shape}")
        if not np.array_equal(conf.sum(axis=1), conf_input.sum(axis=1)):
            raise ValueError("the two confusion matrices were not accumulated over the same GT pixels")
        sc_in = semantic_scores(conf_input, ignore=ignore)
    gt_pixels = conf.sum(axis=1)
    rows = {}
    for c in np.flatnonzero(sc["present"]).tolist():
        row = {"class_id": int(c), "gt_pixels": int(gt_pixels[c]), "iou": float(sc["iou"][c])}
        if sc_in is not None:
            row["iou_input"] = float(sc_in["iou"][c])
            row["iou_delta"] = row["iou"] - row["iou_input"]
        rows[str(names.get(c, c)) if names is not None else str(c)] = row
    out = {"miou": sc["miou"], "per_class": rows}
    if sc_in is not None:
        out["miou_input"] = sc_in["miou"]
    return out


RECALL_SIZE_EDGES = (100, 500, 2000)
"""Default bucket edges (pixels) of :func:`instance_recall_by_size`: <100, 100-500, 500-2000, >=2000."""


def _bucket_key(lo: Optional[float], hi: Optional[float]) -> str:
    """``lt100``, ``100_500``, ``ge2000``: a bucket's name, usable in a flat JSON key."""
    if lo is None:
        return f"lt{hi:g}"
    if hi is None:
        return f"ge{lo:g}"
    return f"{lo:g}_{hi:g}"


def instance_recall_by_size(
    pred_inst: Union[Sequence[np.ndarray], np.ndarray],
    gt_inst: Union[Sequence[np.ndarray], np.ndarray],
    gt_sem: Union[Sequence[np.ndarray], np.ndarray],
    thing_classes: Set[int],
    edges: Sequence[float] = RECALL_SIZE_EDGES,
    split: Optional[float] = 500,
    iou_threshold: float = 0.5,
    void_class: int = 0,
) -> dict:
    """Recall of GT thing instances by their size in the images: how many a predicted instance recovers.

    Args:
        pred_inst, gt_inst, gt_sem: per frame, predicted instance ids, GT instance ids and GT classes
            (any shape; a single array is one frame).  Instance ids must be consistent across frames,
            as for :func:`panoptic_quality_scene`.  Predicted id 0 is "no instance".
        thing_classes: the GT classes whose instances are counted (stuff is not).
        edges: increasing bucket edges in pixels; buckets are ``[0, e0)``, ``[e0, e1)``, ...,
            ``[e_last, inf)``.
        split: one more pair of summary buckets, ``< split`` and ``>= split`` (None: none).
        iou_threshold: a GT instance is matched when some predicted instance has IoU > this (strict).

    Protocol (the matching of :func:`panoptic_quality_scene`, class-agnostic):

    1. Pool the pixels of all frames; drop the pixels whose GT class is ``void_class``.
    2. A GT instance is a non-zero GT id on pixels of a thing class.  Its size is its **mean pixel
       area over the frames it appears in** (total pixels / number of frames with at least one).
    3. IoU of a GT instance and a predicted instance (id > 0) over the pooled pixels: intersection /
       (GT pixels + predicted pixels - intersection).  The predicted instance's pixels on stuff or on
       other instances count in its area, and the GT instance's pixels predicted 0 in the GT area (as
       PQ^scene counts them by default).  IoU > 0.5 makes the match unique, so no assignment is needed.

    Returns ``{"iou_threshold", "frames", "things", "matched", "recall", "buckets": [{"key", "lo", "hi",
    "things", "matched", "recall"}, ...], "split": [the two summary buckets] or [], "instances": [{"id",
    "class_id", "frames", "mean_area", "iou", "pred_id", "matched"}, ...]}`` (recall NaN for an empty
    bucket; ``pred_id`` is the predicted instance of highest IoU, 0 when none overlaps).
    """
    pi, gi, gs = (_pool(x, n) for x, n in ((pred_inst, "pred_inst"), (gt_inst, "gt_inst"), (gt_sem, "gt_sem")))
    if not (pi.shape == gi.shape == gs.shape):
        raise ValueError(f"pooled sizes differ: pred_inst {pi.shape}, gt_inst {gi.shape}, gt_sem {gs.shape}")
    frames = [gt_inst] if isinstance(gt_inst, np.ndarray) else list(gt_inst)
    frame_of = np.concatenate([np.full(np.asarray(f).size, k, dtype=np.int64) for k, f in enumerate(frames)])
    edges = [float(e) for e in edges]
    if any(b <= a for a, b in zip(edges, edges[1:])) or any(e <= 0 for e in edges):
        raise ValueError(f"bucket edges must be positive and increasing, got {edges}")

    keep = gs != void_class
    pi, gi, gs, frame_of = pi[keep], gi[keep], gs[keep], frame_of[keep]
    things = np.isin(gs, np.asarray(sorted({int(c) for c in thing_classes}), dtype=np.int64))
    g = np.where(things & (gi != 0), gi, 0)  # GT thing instance per pixel, 0 = none

    ids, g_idx = np.unique(g, return_inverse=True)
    g_idx = g_idx.reshape(-1)
    has_zero = ids.size > 0 and ids[0] == 0
    if has_zero:
        ids, g_idx = ids[1:], g_idx - 1  # -1 = no GT thing
    n = len(ids)
    on = g_idx >= 0
    gt_area = np.bincount(g_idx[on], minlength=n)
    n_frames = np.zeros(n, dtype=np.int64)
    if n:
        fk = np.unique(g_idx[on] * len(frames) + frame_of[on])
        n_frames = np.bincount(fk // len(frames), minlength=n)
    mean_area = gt_area / np.maximum(n_frames, 1)
    cls = np.zeros(n, dtype=np.int64)
    cls[g_idx[on]] = gs[on]  # one class per GT instance id (the last written wins on inconsistent data)

    p_ids, p_idx = np.unique(pi, return_inverse=True)
    p_idx = p_idx.reshape(-1)
    pred_area = np.bincount(p_idx, minlength=len(p_ids))
    best_iou = np.zeros(n)
    best_pred = np.zeros(n, dtype=np.int64)
    sel = on & (pi != 0)
    if sel.any():
        pairs, inter = np.unique(g_idx[sel] * len(p_ids) + p_idx[sel], return_counts=True)
        gg, pp = pairs // len(p_ids), pairs % len(p_ids)
        iou = inter / (gt_area[gg] + pred_area[pp] - inter)
        # per GT the highest IoU (ties: the smaller predicted id): sort by GT, IoU, -id and take each GT's last
        order = np.lexsort((-p_ids[pp], iou, gg))
        last = np.ones(len(order), dtype=bool)
        last[:-1] = gg[order][1:] != gg[order][:-1]
        win = order[last]
        best_iou[gg[win]] = iou[win]
        best_pred[gg[win]] = p_ids[pp[win]]
    matched = best_iou > iou_threshold

    def bucket(lo: Optional[float], hi: Optional[float]) -> dict:
        inside = np.ones(n, dtype=bool)
        if lo is not None:
            inside &= mean_area >= lo
        if hi is not None:
            inside &= mean_area < hi
        k = int(inside.sum())
        m = int((matched & inside).sum())
        return {"key": _bucket_key(lo, hi), "lo": lo, "hi": hi, "things": k, "matched": m,
                "recall": m / k if k else math.nan}

    bounds = [None] + edges + [None]
    buckets = [bucket(lo, hi) for lo, hi in zip(bounds[:-1], bounds[1:])]
    summary = [bucket(None, float(split)), bucket(float(split), None)] if split is not None else []
    return {
        "iou_threshold": float(iou_threshold),
        "frames": len(frames),
        "things": int(n),
        "matched": int(matched.sum()),
        "recall": float(matched.mean()) if n else math.nan,
        "buckets": buckets,
        "split": summary,
        "instances": [
            {"id": int(ids[j]), "class_id": int(cls[j]), "frames": int(n_frames[j]), "mean_area": float(mean_area[j]),
             "iou": float(best_iou[j]), "pred_id": int(best_pred[j]), "matched": bool(matched[j])}
            for j in range(n)
        ],
    }
