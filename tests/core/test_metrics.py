"""Hand-computed cases for cues3d_ns.core.metrics (ScanNet instance AP, PQ^scene, mIoU/mAcc).

Every expected value below is worked out by hand in the comments, following the benchmark /
Panoptic Lifting code paths the module ports.
"""

import math

import numpy as np
import pytest

from cues3d_ns.core.metrics import (
    SCANNET_OVERLAPS,
    confusion_matrix,
    instance_recall_by_size,
    panoptic_quality_scene,
    per_class_iou_table,
    scannet_instance_ap,
    scannet_instance_ap_scenes,
    semantic_scores,
)

NINE = [0.5, 0.55, 0.6, 0.65, 0.7, 0.75, 0.8, 0.85, 0.9]


def mask(p, *ranges):
    m = np.zeros(p, dtype=bool)
    for a, b in ranges:
        m[a:b] = True
    return m


def per_th(res, th):
    return res["per_threshold"][round(th, 4)]


# ------------------------------------------------------------------ ScanNet instance AP


def test_overlaps_are_the_benchmarks():
    assert len(SCANNET_OVERLAPS) == 10
    assert np.allclose(SCANNET_OVERLAPS, NINE + [0.25])  # 0.95 not included


def test_perfect_predictions():
    p = 1000
    gt = np.zeros(p, dtype=np.int64)
    gt[0:200] = 3001
    gt[200:500] = 3002
    gt[500:700] = 5001
    gt[700:900] = 1001  # wall: not a thing class -> void
    preds = [mask(p, (0, 200)), mask(p, (200, 500)), mask(p, (500, 700))]
    res = scannet_instance_ap(gt, preds, np.array([0.9, 0.8, 0.7]), valid_class_ids=[3, 5])
    assert res["ap"] == pytest.approx(1.0)
    assert res["ap50"] == pytest.approx(1.0)
    assert res["ap25"] == pytest.approx(1.0)
    assert res["num_gt"] == 3 and res["num_pred"] == 3
    # (K, P) array input is the same as a list
    res2 = scannet_instance_ap(gt, np.stack(preds), np.array([0.9, 0.8, 0.7]), valid_class_ids=[3, 5])
    assert res2 == res


def test_iou_06_gives_two_ninths():
    # GT 200 points, prediction 120 of them: IoU = 120/200 = 0.6 > 0.5, > 0.55, not > 0.6.
    p = 400
    gt = np.zeros(p, dtype=np.int64)
    gt[0:200] = 3001
    res = scannet_instance_ap(gt, [mask(p, (0, 120))], np.array([0.7]))
    assert res["ap50"] == pytest.approx(1.0)
    assert per_th(res, 0.55) == pytest.approx(1.0)
    for th in NINE[2:]:
        # unmatched prediction on annotated points -> FP, GT -> FN: AP 0
        assert per_th(res, th) == 0.0
    assert res["ap"] == pytest.approx(2 / 9)
    assert res["ap25"] == pytest.approx(1.0)


def _two_gt_scene():
    # GT1 = 3001 on [0,200), GT2 = 3002 on [200,400).  pred1 = GT1 exactly; pred2 = half of GT2
    # (IoU exactly 0.5: NOT a match at 0.5, a match at 0.25), entirely on annotated points.
    p = 500
    gt = np.zeros(p, dtype=np.int64)
    gt[0:200] = 3001
    gt[200:400] = 3002
    return gt, [mask(p, (0, 200)), mask(p, (200, 300))]


def test_strict_iou_and_fp_on_annotated_points():
    gt, preds = _two_gt_scene()
    # TP (0.9) ranked above FP (0.8), one FN.  Ascending scores [FP .8, TP .9]:
    #   at .8: tp=1 fp=1 fn=1 -> P=.5 R=.5 ; at .9: tp=1 fp=0 fn=1 -> P=1 R=.5 ; artificial (R=0, P=1)
    #   recall [.5,.5,0] -> widths [0, .25, .25] -> AP = .25 + .25 = 0.5
    res = scannet_instance_ap(gt, preds, np.array([0.9, 0.8]))
    for th in NINE:
        assert per_th(res, th) == pytest.approx(0.5)
    assert res["ap25"] == pytest.approx(1.0)  # IoU 0.5 > 0.25: both TP
    # FP ranked above the TP: curve P=.5,R=.5 then P=0,R=0 -> widths [.25,.25,0] -> AP = .125
    res = scannet_instance_ap(gt, preds, np.array([0.8, 0.9]))
    assert res["ap50"] == pytest.approx(0.125)


def test_constant_confidence_collapses_to_r_times_1_plus_p_over_2():
    gt, preds = _two_gt_scene()
    res = scannet_instance_ap(gt, preds, np.array([1.0, 1.0]))
    r, prec = 0.5, 0.5  # 1 TP, 1 FP, 1 FN
    assert res["ap50"] == pytest.approx(r * (1 + prec) / 2)  # 0.375 < 0.5 with real scores

    # A second case: 3 GT, 2 TP + 2 FP on annotated points -> R = 2/3, P = 1/2 -> 0.5
    p = 2000
    gt = np.zeros(p, dtype=np.int64)
    gt[0:200] = 3001
    gt[200:400] = 3002
    gt[400:1400] = 3003
    preds = [mask(p, (0, 200)), mask(p, (200, 400)), mask(p, (400, 500)), mask(p, (500, 600))]
    res = scannet_instance_ap(gt, preds, np.ones(4))
    assert res["ap50"] == pytest.approx((2 / 3) * (1 + 0.5) / 2)


def test_fp_on_unannotated_points_is_ignored():
    p = 600
    gt = np.zeros(p, dtype=np.int64)
    gt[0:200] = 3001
    # pred2 lies entirely on unannotated points (gt == 0), with the highest score
    preds = [mask(p, (0, 200)), mask(p, (300, 500))]
    res = scannet_instance_ap(gt, preds, np.array([0.5, 0.9]))
    assert res["ap"] == pytest.approx(1.0) and res["ap25"] == pytest.approx(1.0)


def test_partly_void_fp_uses_le_threshold_rule():
    # pred2 (score .9) = 132 unannotated points + 68 points of GT1: ignore fraction 0.66,
    # IoU with GT1 = 68 / 332 < 0.25.  It is ignored where 0.66 > th (0.25, 0.5 ... 0.65) and a
    # FP where 0.66 <= th (0.7 ... 0.9).  With the FP above the TP (.5):
    #   [TP .5, FP .9]: P=.5 R=1 ; P=0 R=0 ; (0,1) -> widths [.5,.5,0] -> AP = .25
    p = 600
    gt = np.zeros(p, dtype=np.int64)
    gt[0:200] = 3001
    preds = [mask(p, (0, 200)), mask(p, (132, 200), (300, 432))]
    res = scannet_instance_ap(gt, preds, np.array([0.5, 0.9]))
    for th in NINE[:4]:
        assert per_th(res, th) == pytest.approx(1.0)
    for th in NINE[4:]:
        assert per_th(res, th) == pytest.approx(0.25)
    assert res["ap"] == pytest.approx((4 * 1.0 + 5 * 0.25) / 9)
    assert res["ap25"] == pytest.approx(1.0)


def test_points_of_non_evaluated_classes_are_void():
    p = 600
    gt = np.zeros(p, dtype=np.int64)
    gt[0:200] = 3001
    gt[200:500] = 1001  # wall
    preds = [mask(p, (0, 200)), mask(p, (200, 500))]
    res = scannet_instance_ap(gt, preds, np.array([0.5, 0.9]), valid_class_ids=[3])
    assert res["ap"] == pytest.approx(1.0)
    # ... but an evaluated class when it is valid: the wall prediction is then a TP too
    res = scannet_instance_ap(gt, preds, np.array([0.5, 0.9]), valid_class_ids=[1, 3])
    assert res["ap"] == pytest.approx(1.0) and res["num_gt"] == 2


def test_duplicates_lower_score_is_fp():
    # GT1 [0,200), GT2 [200,400).  pred1 = GT1 (.9), dup = GT1 minus 10 points (.7, IoU .95),
    # pred3 = GT2 (.5).  y = TP .9, TP .5, FP .7 (the duplicate takes the lower score).
    #   [TP .5, FP .7, TP .9]: P=2/3 R=1 ; P=.5 R=.5 ; P=1 R=.5 ; (0, 1)
    #   recall_for_conv [1,1,.5,.5,0,0] -> widths [.25,.25,.25,.25]
    #   AP = .25 * (2/3 + .5 + 1 + 1) = 19/24
    p = 500
    gt = np.zeros(p, dtype=np.int64)
    gt[0:200] = 3001
    gt[200:400] = 3002
    pred1, dup, pred3 = mask(p, (0, 200)), mask(p, (0, 190)), mask(p, (200, 400))
    res = scannet_instance_ap(gt, [pred1, dup, pred3], np.array([0.9, 0.7, 0.5]))
    assert res["ap"] == pytest.approx(19 / 24)
    # The GT keeps the higher score whichever of the two comes first in the file.
    res = scannet_instance_ap(gt, [dup, pred1, pred3], np.array([0.7, 0.9, 0.5]))
    assert res["ap"] == pytest.approx(19 / 24)
    res = scannet_instance_ap(gt, [pred1, pred3], np.array([0.9, 0.5]))
    assert res["ap"] == pytest.approx(1.0)


def test_duplicate_is_not_marked_visited_benchmark_quirk():
    # At 0.25, pred2 (.5) overlaps GT1 (IoU 100/350) and GT2 (IoU 150/300).  GT1 is processed
    # first: pred1 (.9) is its TP and pred2 becomes a duplicate FP (score min(.9,.5) = .5) but is
    # not marked visited, so GT2 then takes it as its TP (.5).  y = TP .9, FP .5, TP .5:
    #   unique scores [.5, .9]: P=2/3 R=1 ; P=1 R=.5 ; (0,1) -> widths [.25,.5,.25]
    #   AP25 = 2/3*.25 + .5 + .25 = 11/12   (a one-to-one matching would give 1)
    p = 500
    gt = np.zeros(p, dtype=np.int64)
    gt[0:200] = 3001
    gt[200:400] = 3002
    preds = [mask(p, (0, 200)), mask(p, (0, 100), (200, 350))]
    res = scannet_instance_ap(gt, preds, np.array([0.9, 0.5]))
    assert res["ap25"] == pytest.approx(11 / 12)


def test_small_gt_and_small_predictions_are_skipped():
    p = 700
    gt = np.zeros(p, dtype=np.int64)
    gt[0:200] = 3001
    gt[200:250] = 3002  # 50 points < 100: neither TP nor FN
    gt[300:600] = 3003
    preds = [
        mask(p, (0, 200)),  # TP
        mask(p, (200, 250), (620, 680)),  # on the small GT + void: ignore fraction 1 -> ignored
        mask(p, (300, 600)),  # TP
        mask(p, (300, 399)),  # 99 points: dropped before matching, never a FP
    ]
    res = scannet_instance_ap(gt, preds, np.array([0.3, 0.9, 0.4, 0.95]))
    assert res["ap"] == pytest.approx(1.0) and res["ap25"] == pytest.approx(1.0)
    assert res["num_pred"] == 3
    # With min_region_size=40 the small GT and its prediction count (IoU 50/110 < .5: FP + FN).
    res = scannet_instance_ap(gt, preds[:3], np.array([0.3, 0.9, 0.4]), min_region_size=40)
    assert res["ap50"] < 1.0


def test_no_gt_is_nan_and_no_pred_is_zero():
    p = 300
    gt = np.zeros(p, dtype=np.int64)
    gt[0:200] = 3001
    assert scannet_instance_ap(gt, [], np.zeros(0))["ap"] == 0.0
    res = scannet_instance_ap(np.zeros(p, dtype=np.int64), [mask(p, (0, 200))], np.array([0.5]))
    assert math.isnan(res["ap"])


def test_class_specific_mode_averages_over_classes_with_gt():
    p = 600
    gt = np.zeros(p, dtype=np.int64)
    gt[0:200] = 3001
    gt[200:400] = 5001
    preds = [mask(p, (0, 200)), mask(p, (200, 400))]
    # pred2 covers the class-5 object but says class 4: class 3 AP 1, class 4 (no GT, a pred) NaN
    # (skipped), class 5 (GT, no pred) 0 -> mean 0.5
    res = scannet_instance_ap(
        gt, preds, np.array([0.9, 0.8]), pred_classes=np.array([3, 4]), valid_class_ids=[3, 4, 5], class_agnostic=False
    )
    assert res["ap"] == pytest.approx(0.5)
    assert res["classes"][3]["ap"] == pytest.approx(1.0)
    assert math.isnan(res["classes"][4]["ap"])
    assert res["classes"][5]["ap"] == 0.0
    # class-agnostic: the same masks are perfect
    assert scannet_instance_ap(gt, preds, np.array([0.9, 0.8]))["ap"] == pytest.approx(1.0)


def test_scenes_are_pooled_not_averaged():
    # Scene A: one exact TP (.9).  Scene B: one exact TP (.5); a FP (.7) of 100 points inside a
    # 1000-point GT (IoU .1, that GT is a FN).  Pooled: y = TP .9, TP .5, FP .7, hard FN = 1:
    #   [TP .5, FP .7, TP .9]: P=2/3 R=2/3 ; P=.5 R=1/3 ; P=1 R=1/3 ; (0,1)
    #   widths all 1/6 -> AP = (2/3 + .5 + 1 + 1) / 6 = 19/36   (mean of per-scene APs: (1 + .125)/2)
    pa = 300
    gta = np.zeros(pa, dtype=np.int64)
    gta[0:200] = 3001
    pb = 1500
    gtb = np.zeros(pb, dtype=np.int64)
    gtb[0:200] = 3001
    gtb[200:1200] = 3002
    scenes = [
        {"gt_labels": gta, "pred_masks": [mask(pa, (0, 200))], "pred_scores": np.array([0.9])},
        {"gt_labels": gtb, "pred_masks": [mask(pb, (0, 200)), mask(pb, (200, 300))], "pred_scores": np.array([0.5, 0.7])},
    ]
    res = scannet_instance_ap_scenes(scenes)
    assert res["ap"] == pytest.approx(19 / 36)
    assert scannet_instance_ap(**scenes[1])["ap"] == pytest.approx(0.125)


# ------------------------------------------------------------------ PQ^scene

THINGS = {5, 6}  # chair, table; 1 = wall and 2 = floor are stuff


def _hand_case():
    # Two 1-D "frames" of 100 pixels.  GT                       Pred
    # A: [0,10) void  [10,50) wall  [50,70) chair7  [70,100) table9 | [0,10) chair3 [10,45) wall
    #                                                               [45,70) chair3 [70,100) table4
    # B: [0,40) floor [40,60) chair7 [60,80) chair8 [80,100) wall   | [0,40) floor [40,60) chair3
    #                                                               [60,68) chair5 [68,80) table4
    #                                                               [80,100) wall
    gs = [np.zeros(100, int), np.zeros(100, int)]
    gi = [np.zeros(100, int), np.zeros(100, int)]
    ps = [np.zeros(100, int), np.zeros(100, int)]
    pi = [np.zeros(100, int), np.zeros(100, int)]
    gs[0][10:50] = 1
    gs[0][50:70], gi[0][50:70] = 5, 7
    gs[0][70:100], gi[0][70:100] = 6, 9
    gs[1][0:40] = 2
    gs[1][40:60], gi[1][40:60] = 5, 7
    gs[1][60:80], gi[1][60:80] = 5, 8
    gs[1][80:100] = 1
    ps[0][0:10], pi[0][0:10] = 5, 3  # on GT void: dropped
    ps[0][10:45] = 1
    ps[0][45:70], pi[0][45:70] = 5, 3
    ps[0][70:100], pi[0][70:100] = 6, 4
    ps[1][0:40] = 2
    ps[1][40:60], pi[1][40:60] = 5, 3
    ps[1][60:68], pi[1][60:68] = 5, 5
    ps[1][68:80], pi[1][68:80] = 6, 4
    ps[1][80:100] = 1
    gi[1][0:40] = 77  # stuff instance ids are ignored
    pi[0][10:45] = 12
    return ps, pi, gs, gi


def test_pq_perfect_prediction():
    ps, pi, gs, gi = _hand_case()
    # Predicted instance ids need not equal GT ids, only be consistent: use GT ids + 100.
    res = panoptic_quality_scene(gs, [g + 100 for g in gi], gs, gi, THINGS)
    assert res["pq"] == pytest.approx(1.0) and res["sq"] == pytest.approx(1.0) and res["rq"] == pytest.approx(1.0)
    assert res["pq_things"] == pytest.approx(1.0) and res["pq_stuff"] == pytest.approx(1.0)
    assert res["num_pixels"] == 190


def test_pq_hand_computed():
    # 190 evaluated pixels (10 GT-void dropped); every class >= 0.5 %.
    # wall:  pred 35+20=55 inside GT 40+20=60 -> IoU 55/60       TP          PQ 11/12
    # floor: 40/40                                               TP          PQ 1
    # chair: chair3 (25+20) vs chair7 (20+20): 40/45 = 8/9       TP
    #        chair5 (8) vs chair8 (20): 8/20 = .4                FP + FN     PQ (8/9)/(1+.5+.5) = 4/9
    # table: table4 (30+12) vs table9 (30): 30/42 = 5/7          TP          PQ 5/7
    ps, pi, gs, gi = _hand_case()
    res = panoptic_quality_scene(ps, pi, gs, gi, THINGS)
    c = res["classes"]
    assert (c[5]["tp"], c[5]["fp"], c[5]["fn"]) == (1, 1, 1)
    assert c[5]["pq"] == pytest.approx(4 / 9) and c[5]["sq"] == pytest.approx(8 / 9) and c[5]["rq"] == pytest.approx(0.5)
    assert c[1]["pq"] == pytest.approx(11 / 12)
    assert c[2]["pq"] == pytest.approx(1.0)
    assert c[6]["pq"] == pytest.approx(5 / 7)
    assert res["pq"] == pytest.approx((11 / 12 + 1 + 4 / 9 + 5 / 7) / 4)
    assert res["pq_things"] == pytest.approx((4 / 9 + 5 / 7) / 2)
    assert res["pq_stuff"] == pytest.approx((11 / 12 + 1) / 2)
    assert res["sq"] == pytest.approx((11 / 12 + 1 + 8 / 9 + 5 / 7) / 4)
    assert res["rq"] == pytest.approx((1 + 1 + 0.5 + 1) / 4)


def test_pq_instance_ids_are_not_reindexed_per_frame():
    # If the predicted chair had another id in frame B (ids re-indexed per frame), the scene-level
    # chair splits: chair3 (A, 25 px) vs chair7: 20/45; chair13 (B, 20 px) vs chair7: 20/40 = .5,
    # not > .5 -> no chair TP: 3 FP (chair3, chair13, chair5), 2 FN.
    ps, pi, gs, gi = _hand_case()
    pi[1] = np.where(pi[1] == 3, 13, pi[1])
    res = panoptic_quality_scene(ps, pi, gs, gi, THINGS)
    c = res["classes"][5]
    assert (c["tp"], c["fp"], c["fn"]) == (0, 3, 2) and c["pq"] == 0.0


def test_pq_rare_gt_class_removed_and_void_left_out_of_union():
    # 1000 px: GT wall 600, chair 396, class 9 on 4 px (0.4 % < 0.5 %).  Pred: wall 600, one chair
    # over the chair and the class-9 pixels (400).  Class 9 is removed -> its GT pixels are void,
    # the union leaves them out: IoU 396 / (400 - 4 + 396 - 396) = 1.
    gs = np.r_[np.full(600, 1), np.full(396, 5), np.full(4, 9)]
    gi = np.r_[np.zeros(600, int), np.ones(396, int), np.zeros(4, int)]
    ps = np.r_[np.full(600, 1), np.full(400, 5)]
    pi = np.r_[np.zeros(600, int), np.ones(400, int)]
    res = panoptic_quality_scene([ps], [pi], [gs], [gi], THINGS)
    assert res["removed_classes"] == [9]
    assert res["pq"] == pytest.approx(1.0)
    assert sorted(res["classes"]) == [1, 5]


def test_pq_rare_pred_class_removed():
    # Pred class 7 on 3 of 1000 px (0.3 %) inside the wall: removed -> predicted void; the wall's
    # union leaves those pixels out: 597 / (597 + 600 - 3 - 597) = 1.  No FP for class 7.
    gs = np.r_[np.full(600, 1), np.full(400, 5)]
    gi = np.r_[np.zeros(600, int), np.ones(400, int)]
    ps = gs.copy()
    ps[:3] = 7
    res = panoptic_quality_scene(ps, gi, gs, gi, THINGS)
    assert res["removed_classes"] == [7] and res["pq"] == pytest.approx(1.0)


def test_pq_class_rare_on_one_side_is_removed_from_both():
    # GT class 9 covers 100 px (10 %) but is predicted on only 2 px (0.2 %): removed on both sides,
    # so its GT pixels are void -- no FN, and the wall predicted over them is not penalized.
    gs = np.r_[np.full(900, 1), np.full(100, 9)]
    ps = np.r_[np.full(998, 1), np.full(2, 9)]
    z = np.zeros(1000, int)
    res = panoptic_quality_scene(ps, z, gs, z, THINGS)
    assert res["removed_classes"] == [9] and res["pq"] == pytest.approx(1.0)
    # A class that is absent from one side is not "rare" there: never predicted -> kept, FN.
    #   wall IoU 900/1000, class 9 PQ 0 -> PQ = .45
    res = panoptic_quality_scene(np.full(1000, 1), z, gs, z, THINGS)
    assert res["removed_classes"] == []
    assert res["classes"][9]["fn"] == 1
    assert res["pq"] == pytest.approx(0.45)


def test_pq_fp_mostly_on_void_is_skipped():
    # 1000 px: GT wall 996 + class 9 on 4 px (removed -> void).  Pred: chair (0.6 %, kept) on the
    # 4 void px + 2 wall px, wall on the other 994.  The chair is 4/6 > 50 % void: not a FP.
    # Wall IoU 994 / (994 + 996 - 994) = 994/996.  As in Panoptic Lifting the chair class stays in
    # the mean with PQ 0 (TP = FP = FN = 0).
    gs = np.r_[np.full(4, 9), np.full(996, 1)]
    ps = np.r_[np.full(6, 5), np.full(994, 1)]
    pi = np.r_[np.ones(6, int), np.zeros(994, int)]
    res = panoptic_quality_scene(ps, pi, gs, np.zeros(1000, int), THINGS)
    c = res["classes"]
    assert (c[5]["tp"], c[5]["fp"], c[5]["fn"]) == (0, 0, 0)
    assert res["pq_stuff"] == pytest.approx(994 / 996)
    assert res["pq"] == pytest.approx((994 / 996 + 0) / 2)


def test_pq_fn_mostly_predicted_void_is_skipped():
    # 1000 px: GT wall 980 + chair 20.  Pred: wall on the wall, on 9 chair px; void (0) on 11 chair px.
    # The chair is 11/20 > 50 % predicted void: not a FN.  Wall IoU 980 / 989.
    gs = np.r_[np.full(980, 1), np.full(20, 5)]
    gi = np.r_[np.zeros(980, int), np.ones(20, int)]
    ps = np.r_[np.full(989, 1), np.zeros(11, int)]
    z = np.zeros(1000, int)
    res = panoptic_quality_scene(ps, z, gs, gi, THINGS, pred_void_is_class=False)
    assert res["classes"][5]["fn"] == 0
    assert res["pq"] == pytest.approx((980 / 989 + 0) / 2)
    # The default is Panoptic Lifting's own convention (class 0 is one of its stuff classes): the
    # predicted 0s are a class-0 FP segment and the chair becomes a FN.
    for res in (panoptic_quality_scene(ps, z, gs, gi, THINGS), panoptic_quality_scene(ps, z, gs, gi, THINGS, pred_void_is_class=True)):
        assert res["classes"][5]["fn"] == 1 and res["classes"][0]["fp"] == 1
        assert res["pq"] == pytest.approx((980 / 989 + 0 + 0) / 3)


# ------------------------------------------------------------------ semantic mIoU / mAcc


def test_semantic_scores_hand_computed():
    gt = np.array([1, 1, 1, 2, 2, 0, 0, 3])
    pred = np.array([1, 1, 2, 2, 0, 1, 3, 3])
    conf = confusion_matrix(pred, gt, num_classes=5, ignore=0)
    # GT-0 elements dropped; a predicted 0 on GT 2 is a miss for class 2.
    expected = np.zeros((5, 5), int)
    expected[1, 1], expected[1, 2], expected[2, 2], expected[2, 0], expected[3, 3] = 2, 1, 1, 1, 1
    assert np.array_equal(conf, expected)
    s = semantic_scores(conf, ignore=0)
    # IoU: c1 2/(3+2-2)=2/3, c2 1/(2+2-1)=1/3, c3 1; Acc: 2/3, 1/2, 1; class 4 absent -> NaN
    assert s["iou"][1:4] == pytest.approx([2 / 3, 1 / 3, 1.0])
    assert s["acc"][1:4] == pytest.approx([2 / 3, 1 / 2, 1.0])
    assert math.isnan(s["iou"][4]) and math.isnan(s["iou"][0])
    assert s["miou"] == pytest.approx(2 / 3)
    assert s["macc"] == pytest.approx(13 / 18)
    assert s["oacc"] == pytest.approx(4 / 6)


def test_semantic_one_matrix_and_only_gt_classes():
    # A class that is predicted but absent from the GT lowers the IoU of the class it steals from,
    # but is not itself in the mean: gt [1,1], pred [1,4] -> IoU_1 = 1/2 -> mIoU = 1/2.
    s = semantic_scores(confusion_matrix(np.array([1, 4]), np.array([1, 1]), 5))
    assert s["miou"] == pytest.approx(0.5) and s["macc"] == pytest.approx(0.5)
    # Accumulating per-frame matrices == one matrix over all pixels (not a mean of per-frame mIoU).
    rng = np.random.default_rng(0)
    frames = [(rng.integers(0, 4, 50), rng.integers(0, 4, 50)) for _ in range(3)]
    acc = sum(confusion_matrix(p, g, 4) for p, g in frames)
    allp = np.concatenate([p for p, _ in frames])
    allg = np.concatenate([g for _, g in frames])
    assert np.array_equal(acc, confusion_matrix(allp, allg, 4))
    with pytest.raises(ValueError):
        confusion_matrix(np.array([5]), np.array([1]), 4)


# ------------------------------------------------------------------ per-class 2D table (voted vs input)


def test_per_class_iou_table_voted_vs_input_hand_computed():
    gt = np.array([1, 1, 1, 2, 2, 0])
    voted = np.array([1, 1, 2, 2, 2, 1])
    inp = np.array([1, 2, 2, 2, 0, 1])
    conf = confusion_matrix(voted, gt, 4)
    conf_in = confusion_matrix(inp, gt, 4)
    t = per_class_iou_table(conf, conf_in, names={1: "wall", 2: "cup"})
    # the last pixel is GT 0: not evaluated.  Class 3 occurs nowhere: no row.
    # voted: wall TP 2, GT 3, predicted 2 -> 2 / (3 + 2 - 2) = 2/3; cup TP 2, GT 2, predicted 3 -> 2/3
    # input: wall TP 1, GT 3, predicted 1 -> 1/3; cup TP 1, GT 2, predicted 3 (two on wall, one on cup; the 0
    #        on the second cup pixel is a miss) -> 1 / (2 + 3 - 1) = 1/4
    assert list(t["per_class"]) == ["wall", "cup"]
    wall, cup = t["per_class"]["wall"], t["per_class"]["cup"]
    assert (wall["class_id"], wall["gt_pixels"], cup["class_id"], cup["gt_pixels"]) == (1, 3, 2, 2)
    assert wall["iou"] == pytest.approx(2 / 3) and cup["iou"] == pytest.approx(2 / 3)
    assert wall["iou_input"] == pytest.approx(1 / 3) and cup["iou_input"] == pytest.approx(1 / 4)
    assert wall["iou_delta"] == pytest.approx(1 / 3) and cup["iou_delta"] == pytest.approx(5 / 12)
    assert t["miou"] == pytest.approx(2 / 3) and t["miou_input"] == pytest.approx(7 / 24)
    assert t["miou"] == pytest.approx(semantic_scores(conf)["miou"])  # the same mean as the 2D row's mIoU
    # without input maps: the prediction's columns only; names default to the class id
    alone = per_class_iou_table(conf)
    assert list(alone["per_class"]) == ["1", "2"] and "iou_input" not in alone["per_class"]["1"]
    assert "miou_input" not in alone
    with pytest.raises(ValueError, match="same GT pixels"):
        per_class_iou_table(conf, confusion_matrix(inp[:5], gt[:5] * 0 + 1, 4))


# ------------------------------------------------------------------ instance recall by size


def _recall_case():
    # frame A (10 px): GT thing 7 on 0-3, GT thing 8 on 4-5, wall (stuff, id 1) on 6-8, GT void on 9
    gs_a = np.array([5, 5, 5, 5, 5, 5, 1, 1, 1, 0])
    gi_a = np.array([7, 7, 7, 7, 8, 8, 1, 1, 1, 0])
    pi_a = np.array([20, 20, 20, 21, 0, 22, 23, 23, 23, 20])
    # frame B (6 px): GT thing 7 on 0-1, GT thing 9 on 2, wall on 3-5
    gs_b = np.array([5, 5, 5, 1, 1, 1])
    gi_b = np.array([7, 7, 9, 1, 1, 1])
    pi_b = np.array([20, 20, 22, 23, 23, 23])
    return [pi_a, pi_b], [gi_a, gi_b], [gs_a, gs_b]


def test_instance_recall_by_size_hand_computed():
    pred, gi, gs = _recall_case()
    r = instance_recall_by_size(pred, gi, gs, thing_classes={5}, edges=(2, 3), split=2.5)
    # GT 7: 4 + 2 = 6 px over 2 frames -> mean area 3.  Prediction 20: 3 + 2 px (its pixel on GT void is dropped)
    #       = 5, all on GT 7 -> IoU 5 / (6 + 5 - 5) = 5/6 > 0.5: matched (with the void pixel it would be 5/7).
    # GT 8: 2 px in 1 frame -> mean 2.  Prediction 22: A5 + B2 = 2 px, 1 on GT 8 -> IoU 1 / (2 + 2 - 1) = 1/3;
    #       its pixel predicted 0 stays in the GT area (1/2 otherwise): not matched.
    # GT 9: 1 px -> mean 1.  Prediction 22: IoU 1 / (1 + 2 - 1) = 1/2, not > 0.5: not matched.
    # The wall (stuff) is not counted.
    assert (r["things"], r["matched"], r["frames"]) == (3, 1, 2) and r["recall"] == pytest.approx(1 / 3)
    inst = {d["id"]: d for d in r["instances"]}
    assert sorted(inst) == [7, 8, 9]
    assert (inst[7]["frames"], inst[7]["mean_area"], inst[7]["pred_id"], inst[7]["matched"]) == (2, 3.0, 20, True)
    assert inst[7]["iou"] == pytest.approx(5 / 6) and inst[7]["class_id"] == 5
    assert (inst[8]["mean_area"], inst[8]["pred_id"], inst[8]["matched"]) == (2.0, 22, False)
    assert inst[8]["iou"] == pytest.approx(1 / 3) and inst[9]["iou"] == pytest.approx(1 / 2)
    # buckets [0, 2) = {9}, [2, 3) = {8}, [3, inf) = {7}; summary < 2.5 = {8, 9}, >= 2.5 = {7}
    b = [(x["key"], x["things"], x["matched"]) for x in r["buckets"]]
    assert b == [("lt2", 1, 0), ("2_3", 1, 0), ("ge3", 1, 1)]
    assert [x["recall"] for x in r["buckets"]] == [0.0, 0.0, 1.0]
    assert [(x["key"], x["things"], x["matched"], x["recall"]) for x in r["split"]] == [("lt2.5", 2, 0, 0.0),
                                                                                       ("ge2.5", 1, 1, 1.0)]
    # a lower threshold matches GT 9 (IoU 1/2); the strict test keeps IoU == threshold out
    assert instance_recall_by_size(pred, gi, gs, {5}, edges=(2, 3), iou_threshold=0.4)["matched"] == 2
    # default buckets: <100, 100-500, 500-2000, >=2000 and the <500 / >=500 summary; empty buckets: NaN
    d = instance_recall_by_size(pred, gi, gs, {5})
    assert [x["key"] for x in d["buckets"]] == ["lt100", "100_500", "500_2000", "ge2000"]
    assert [x["key"] for x in d["split"]] == ["lt500", "ge500"]
    assert d["buckets"][0]["things"] == 3 and math.isnan(d["buckets"][1]["recall"])


def test_instance_recall_ties_frames_and_errors():
    # two predictions cover half of GT 10 each: IoU 1/2 for both -> not matched, the smaller id reported
    r = instance_recall_by_size(np.array([31, 31, 30, 30]), np.array([10, 10, 10, 10]), np.full(4, 5), {5})
    assert r["instances"][0]["pred_id"] == 30 and r["instances"][0]["iou"] == pytest.approx(0.5)
    assert r["matched"] == 0
    # 2D frames of different sizes; a thing seen in one frame of three has the area of that frame
    gi = [np.zeros((2, 2), int), np.full((3, 3), 4), np.zeros((1, 2), int)]
    gs = [np.ones((2, 2), int), np.full((3, 3), 5), np.ones((1, 2), int)]
    pred = [np.zeros((2, 2), int), np.full((3, 3), 9), np.zeros((1, 2), int)]
    r = instance_recall_by_size(pred, gi, gs, {5})
    assert r["instances"][0]["mean_area"] == 9.0 and r["instances"][0]["frames"] == 1 and r["recall"] == 1.0
    empty = instance_recall_by_size(pred, gi, gs, {6})  # no thing of that class
    assert empty["things"] == 0 and math.isnan(empty["recall"]) and empty["instances"] == []
    with pytest.raises(ValueError, match="pooled sizes differ"):
        instance_recall_by_size([np.zeros(3)], [np.zeros(4)], [np.zeros(4)], {5})
    with pytest.raises(ValueError, match="increasing"):
        instance_recall_by_size(pred, gi, gs, {5}, edges=(500, 100))
