"""Phase 2's 3D masks and ID correction (cues3d_ns.core.mask_extraction) on toy arrays with hand-counted answers."""

import numpy as np

from cues3d_ns.core.mask_extraction import (
    MaskSet,
    corrected_maps,
    dominant_clusters,
    majority_rendered_ids,
    mask_gt_objects,
)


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
    assert stats == {"instances": 2, "instances_before_cap": 2, "instances_dropped": 0, "masks_unlabelled": 0}
    capped, stats = corrected_maps(maps, ms, new_ids, max_instances=1)
    assert capped[0].tolist() == [[1, 1, 1, 0]] and capped[1].tolist() == [[0, 0, 1, 1]]
    assert stats == {"instances": 1, "instances_before_cap": 2, "instances_dropped": 1, "masks_unlabelled": 0}


def test_corrected_maps_ties_go_to_the_smaller_id_and_unlisted_masks_become_zero():
    maps = [np.array([[1, 2, 3]], np.int16)]
    ms = MaskSet(points=[np.zeros((1, 3), np.float32)] * 2, group_ids=[1, 1], frame=[0, 0], mask_id=[1, 2], area=[1, 1])
    out, _ = corrected_maps(maps, ms, np.array([7, 5]), max_instances=5)
    # equal areas: ID 5 ranks first; mask 3 was not in the set (no valid pixel) → 0
    assert out[0].tolist() == [[2, 1, 0]] and out[0].dtype == np.int16



def test_corrected_maps_leave_masks_of_id_zero_unlabelled_and_uncounted():
    maps = [np.array([[1, 2, 3, 3]], np.int16)]
    ms = MaskSet(points=[np.zeros((1, 3), np.float32)] * 3, group_ids=[1, 1, 1], frame=[0, 0, 0], mask_id=[1, 2, 3],
                 area=[1, 1, 2])
    # mask 3 (the largest) was dropped by phase 2 (ID 0): no label, and not an instance that ranks or takes a slot
    out, stats = corrected_maps(maps, ms, np.array([4, 9, 0]), max_instances=5)
    assert out[0].tolist() == [[1, 2, 0, 0]]
    assert stats == {"instances": 2, "instances_before_cap": 2, "instances_dropped": 0, "masks_unlabelled": 1}

def test_rendered_numbering_keeps_each_instance_in_the_slot_it_rendered_where_it_can():
    # frame 0: masks 1..4; frame 1: masks 1..2. Rendered slots (M̂): 1, 7 and 9.
    maps = [np.array([[1, 1, 1, 1, 2, 2, 3, 4]], np.int16), np.array([[1, 1, 2, 2, 2, 0, 0, 0]], np.int16)]
    ms = MaskSet(points=[np.zeros((1, 3), np.float32)] * 6, group_ids=[7, 7, 9, 9, 1, 7],
                 frame=[0, 0, 0, 0, 1, 1], mask_id=[1, 2, 3, 4, 1, 2], area=[4, 2, 1, 1, 2, 3])
    # A = (0,1)+(0,2)+(1,2): all slot 7, 9 px. B = (0,3)+(1,1): slots 9 and 1. C = (0,4): slot 9, split from B's.
    new_ids = np.array([5, 5, 6, 8, 6, 5])
    by_area, stats_area = corrected_maps(maps, ms, new_ids, max_instances=10)
    out, stats = corrected_maps(maps, ms, new_ids, max_instances=10, numbering="rendered")
    assert stats == stats_area
    # A keeps 7; B takes 1 (2 px) rather than 9 (1 px) because C can only keep 9: the assignment keeps 12 of 15 px
    assert out[0].tolist() == [[7, 7, 7, 7, 7, 7, 1, 9]] and out[1].tolist() == [[1, 1, 7, 7, 7, 0, 0, 0]]
    # the same partition as the area numbering, only other IDs
    pairs = {(a, b) for m, n in zip(by_area, out) for a, b in zip(m.ravel().tolist(), n.ravel().tolist())}
    assert len(pairs) == len({a for a, _ in pairs}) == len({b for _, b in pairs})
    # a split group: both halves rendered slot 3; the larger keeps it, the other takes the lowest free ID
    ms2 = MaskSet(points=[np.zeros((1, 3), np.float32)] * 2, group_ids=[3, 3], frame=[0, 0], mask_id=[1, 2],
                  area=[1, 3])
    out2, _ = corrected_maps([np.array([[1, 2, 2, 2]], np.int16)], ms2, np.array([4, 9]), max_instances=5,
                             numbering="rendered")
    assert out2[0].tolist() == [[1, 3, 3, 3]]


def test_mask_gt_objects_is_the_majority_gt_instance_or_minus_one():
    maps = [np.array([[1, 1, 2, 2]]), np.array([[1, 1, 1, 0]])]
    gt = [np.array([[4, 4, 0, 0]]), np.array([[0, 6, 6, 6]])]
    ms = MaskSet(points=[np.zeros((1, 3))] * 3, group_ids=[0, 0, 0], frame=[0, 0, 1], mask_id=[1, 2, 1], area=[2, 2, 3])
    assert mask_gt_objects(ms, maps, gt).tolist() == [4, -1, 6]


def _toy_with_tail(rng):
    """A 10 cm toy sampled by 60 pixels, and 20 border pixels whose depth is the wall 1 m behind (spread out)."""
    toy = rng.uniform(0.0, 0.1, size=(60, 3))
    tail = np.column_stack([rng.uniform(-0.5, 0.5, 20), rng.uniform(-0.5, 0.5, 20), np.full(20, 1.1)])
    return np.concatenate([toy, tail])


def test_dominant_clusters_drops_the_background_tail_behind_a_small_object():
    pts = _toy_with_tail(np.random.default_rng(0))
    keep = dominant_clusters(pts, cell=0.3, min_share=0.5)
    assert keep[:60].all() and not keep[60:].any()
    # voxelized at 5 cm the tail holds more voxels than the toy: that is what spoiled the half-overlap rule
    toy_vox = len(np.unique(np.floor(pts[:60] / 0.05), axis=0))
    tail_vox = len(np.unique(np.floor(pts[60:] / 0.05), axis=0))
    assert tail_vox > toy_vox


def test_dominant_clusters_keeps_touching_cells_and_clusters_above_the_share():
    # two clusters 2 m apart: 30 and 20 points; a chain of points 0.25 apart is one cluster with cell 0.3
    a = np.column_stack([np.arange(30) * 0.25, np.zeros(30), np.zeros(30)])
    b = np.array([[20.0, 0.0, 0.0]]) + np.column_stack([np.zeros(20), np.arange(20) * 0.01, np.zeros(20)])
    pts = np.concatenate([a, b])
    assert dominant_clusters(pts, 0.3, 0.5).all()  # 20 >= 0.5 * 30
    keep = dominant_clusters(pts, 0.3, 0.7)  # 20 < 0.7 * 30
    assert keep[:30].all() and not keep[30:].any()
    # diagonal neighbours (26-neighbourhood) touch: (0,0,0) and (0.35, 0.35, 0.35) sit in cells (0,0,0), (1,1,1)
    diag = np.array([[0.01, 0.01, 0.01], [0.35, 0.35, 0.35], [5.0, 5.0, 5.0]])
    assert dominant_clusters(diag, 0.3, 0.6).tolist() == [True, True, False]


def test_dominant_clusters_off_non_finite_and_far_points():
    pts = np.array([[0.0, 0.0, 0.0], [np.nan, 0.0, 0.0], [0.1, 0.0, 0.0], [1e9, -1e9, 1e9]])
    assert dominant_clusters(pts, 0.0).tolist() == [True, False, True, True]  # cell 0: off (finite points only)
    assert dominant_clusters(pts, 0.3, 0.6).tolist() == [True, False, True, False]  # no overflow at 1e9
    assert dominant_clusters(np.zeros((0, 3)), 0.3).shape == (0,)
    # permuting the points permutes the answer
    pts = _toy_with_tail(np.random.default_rng(1))
    perm = np.random.default_rng(2).permutation(len(pts))
    np.testing.assert_array_equal(dominant_clusters(pts[perm], 0.3), dominant_clusters(pts, 0.3)[perm])


def test_mask_set_cluster_cell_filters_each_mask_before_voxelizing():
    pts = _toy_with_tail(np.random.default_rng(3)).astype(np.float32)
    mask = np.ones((1, 80), np.int16)
    mask[0, 70:] = 2  # mask 2: ten tail pixels alone form its only cluster and stay
    ms = MaskSet()
    ms.add_frame(0, mask, np.ones_like(mask), pts.reshape(1, 80, 3), cluster_cell=0.3)
    assert ms.mask_id == [1, 2] and ms.area == [70, 10]
    np.testing.assert_array_equal(ms.points[0], pts[:60])  # mask 1 loses its 10 tail points
    np.testing.assert_array_equal(ms.points[1], pts[70:])
