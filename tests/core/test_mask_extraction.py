"""Phase 2's 3D masks and ID correction (cues3d_ns.core.mask_extraction) on toy arrays with hand-counted answers."""

import numpy as np

from cues3d_ns.core.mask_extraction import MaskSet, corrected_maps, majority_rendered_ids, mask_gt_objects


def test_majority_rendered_ids_takes_the_largest_overlap_and_the_smaller_id_on_ties():
    masks = np.array([[1, 1, 1, 2],
                      [1, 1, 3, 2]])
    rendered = np.array([[5, 5, 4, 7],
                         [5, 4, 0, 6]])
    out = majority_rendered_ids(masks, rendered)
    # mask 1: u=5 on 3 pixels, u=4 on 2 → 5; mask 2: 7 and 6 once each → 6 (smaller); mask 3: only u=0
    assert out.tolist() == [0, 5, 6, 0]
    assert out.dtype.kind == "i" and len(out) == 4  # T + 1 entries, out[0] = 0


def test_majority_rendered_ids_ignore_zero_and_empty():
    masks = np.array([[1, 1, 2, 0]])
    gt = np.array([[0, 3, 0, 9]])
    # mask 1: 0 (unannotated) never wins → 3; mask 2 covers only 0 → counted nothing → empty
    assert majority_rendered_ids(masks, gt, ignore_zero=True, empty=-1).tolist() == [0, 3, -1]
    # without ignore_zero, 0 ties with 3 for mask 1 and is the smaller ID
    assert majority_rendered_ids(masks, gt).tolist() == [0, 0, 0]
    # a mask ID with no pixel at all (ID 2 absent, 3 present) gets ``empty``
    assert majority_rendered_ids(np.array([[3, 1]]), np.array([[4, 4]]), empty=-7).tolist() == [0, 4, -7, 4]


def _two_frames():
    # frame 0: masks 1 (3 px) and 2 (1 px); frame 1: mask 1 (2 px), mask 2 (2 px)
    maps = [np.array([[1, 1, 1, 2]], np.int16), np.array([[1, 1, 2, 2]], np.int16)]
    rendered = [np.array([[8, 8, 9, 9]]), np.array([[9, 9, 8, 8]])]
    points = [np.arange(12, dtype=np.float32).reshape(1, 4, 3), 10 + np.arange(12, dtype=np.float32).reshape(1, 4, 3)]
    return maps, rendered, points


def test_mask_set_add_frame_collects_points_groups_and_areas():
    maps, rendered, points = _two_frames()
    ms = MaskSet()
    for n in range(2):
        ms.add_frame(n, maps[n], rendered[n], points[n])
    assert len(ms) == 4
    assert ms.frame == [0, 0, 1, 1] and ms.mask_id == [1, 2, 1, 2]
    assert ms.group_ids == [8, 9, 9, 8]  # frame 0 mask 1: 8 twice, 9 once
    assert ms.area == [3, 1, 2, 2]
    np.testing.assert_array_equal(ms.points[0], points[0][0, :3])
    np.testing.assert_array_equal(ms.points[3], points[1][0, 2:])
    assert all(p.dtype == np.float32 for p in ms.points)


def test_mask_set_valid_pixels_drop_points_but_not_the_area():
    maps, rendered, points = _two_frames()
    valid = np.array([[True, False, True, False]])
    ms = MaskSet()
    ms.add_frame(0, maps[0], rendered[0], points[0], valid=valid)
    # mask 2's only pixel is invalid: no points, so no entry; mask 1 keeps 2 of 3 points, area stays 3
    assert ms.mask_id == [1] and ms.area == [3]
    np.testing.assert_array_equal(ms.points[0], points[0][0, [0, 2]])


def test_mask_set_voxel_size_keeps_one_point_per_voxel():
    mask = np.array([[1, 1, 1]])
    pts = np.array([[[0.01, 0.0, 0.0], [0.02, 0.0, 0.0], [0.51, 0.0, 0.0]]], np.float32)
    ms = MaskSet()
    ms.add_frame(0, mask, np.ones_like(mask), pts, voxel_size=0.1)
    got = ms.points[0][np.argsort(ms.points[0][:, 0])]
    np.testing.assert_allclose(got, [[0.015, 0, 0], [0.51, 0, 0]], atol=1e-6)
    assert ms.area == [3]


def test_corrected_maps_numbers_instances_by_total_area_and_caps_them():
    maps, rendered, points = _two_frames()
    ms = MaskSet()
    for n in range(2):
        ms.add_frame(n, maps[n], rendered[n], points[n])
    # instance A = masks (0,1) and (1,2): 3 + 2 px; instance B = (0,2) and (1,1): 1 + 2 px
    new_ids = np.array([40, 30, 30, 40])
    out, stats = corrected_maps(maps, ms, new_ids, max_instances=10)
    assert out[0].tolist() == [[1, 1, 1, 2]] and out[1].tolist() == [[2, 2, 1, 1]]
    assert stats == {"instances": 2, "instances_before_cap": 2, "instances_dropped": 0}
    capped, stats = corrected_maps(maps, ms, new_ids, max_instances=1)
    assert capped[0].tolist() == [[1, 1, 1, 0]] and capped[1].tolist() == [[0, 0, 1, 1]]
    assert stats == {"instances": 1, "instances_before_cap": 2, "instances_dropped": 1}


def test_corrected_maps_ties_go_to_the_smaller_id_and_unlisted_masks_become_zero():
    maps = [np.array([[1, 2, 3]], np.int16)]
    ms = MaskSet(points=[np.zeros((1, 3), np.float32)] * 2, group_ids=[1, 1], frame=[0, 0], mask_id=[1, 2], area=[1, 1])
    out, _ = corrected_maps(maps, ms, np.array([7, 5]), max_instances=5)
    # equal areas: ID 5 ranks first; mask 3 was not in the set (no valid pixel) → 0
    assert out[0].tolist() == [[2, 1, 0]] and out[0].dtype == np.int16


def test_mask_gt_objects_is_the_majority_gt_instance_or_minus_one():
    maps = [np.array([[1, 1, 2, 2]]), np.array([[1, 1, 1, 0]])]
    gt = [np.array([[4, 4, 0, 0]]), np.array([[0, 6, 6, 6]])]
    ms = MaskSet(points=[np.zeros((1, 3))] * 3, group_ids=[0, 0, 0], frame=[0, 0, 1], mask_id=[1, 2, 1], area=[2, 2, 3])
    assert mask_gt_objects(ms, maps, gt).tolist() == [4, -1, 6]
