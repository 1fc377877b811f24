"""Carving nested instances out of phase 3's targets (core.nested_instances) on hand-made voxels and maps."""

import numpy as np
import pytest

from cues3d_ns.core.nested_instances import PixelVoxels, carve_nested_instances, nested_pixels


def _row(xs):
    """Voxels (x, 0, 0) for the given x."""
    return np.array([(x, 0, 0) for x in xs], dtype=np.int32).reshape(-1, 3)


def _shelf_and_book():
    """A shelf (ID 1) spans voxels x = 0..9 in three views; a book (ID 2) sits at x = 5. View 0's segmenter merged
    the book into the shelf's mask; views 1 and 2 give the book its own mask (the shelf's mask there stops at x = 4
    and resumes at x = 6)."""
    labels = [np.ones(10, dtype=np.int64), np.array([1] * 9 + [2]), np.array([1] * 9 + [2])]
    shelf_without_book = [x for x in range(10) if x != 5]
    voxels = [_row(range(10)), _row(shelf_without_book + [5]), _row(shelf_without_book + [5])]
    return labels, voxels


def test_a_merged_mask_loses_the_pixels_on_the_smaller_instance_only():
    labels, voxels = _shelf_and_book()
    verdict = nested_pixels(labels, voxels, min_views=2)
    # view 0: the merged mask's pixel at the book (x = 5) only; the shelf beside it (x = 4, 6) stays
    assert np.flatnonzero(verdict[0]).tolist() == [5]
    for v in (1, 2):  # the book's own pixel is never carved (nothing smaller owns its voxel), nor the shelf's
        assert not verdict[v].any()


def test_an_instance_seen_in_too_few_views_owns_nothing():
    labels, voxels = _shelf_and_book()
    assert not any(v.any() for v in nested_pixels(labels, voxels, min_views=3))
    # a single view where the book had its own mask: not enough for the default two
    assert not any(v.any() for v in nested_pixels(labels[:2], voxels[:2], min_views=2))


def test_the_verdict_depends_on_sizes_not_on_id_numbers():
    labels, voxels = _shelf_and_book()
    swapped = [np.where(lab == 1, 7, np.where(lab == 2, 3, lab)) for lab in labels]  # book 3 < shelf 7 now
    for a, b in zip(nested_pixels(labels, voxels, 2), nested_pixels(swapped, voxels, 2)):
        assert np.array_equal(a, b)


def test_unlabelled_pixels_are_never_carved_and_carve_nothing():
    labels, voxels = _shelf_and_book()
    labels = [np.where(lab == 2, 0, lab) for lab in labels]  # the book's own masks unlabelled (e.g. dropped)
    assert not any(v.any() for v in nested_pixels(labels, voxels, min_views=2))


def test_equal_sizes_do_not_carve_each_other():
    # two boxes of 3 voxels each touching at x = 2 / x = 3, both in two views
    labels = [np.array([1, 1, 1, 2, 2, 2])] * 2
    voxels = [_row(range(6))] * 2
    assert not any(v.any() for v in nested_pixels(labels, voxels, min_views=2))


def test_nested_pixels_checks_its_inputs():
    with pytest.raises(ValueError, match="min_views"):
        nested_pixels([np.ones(1)], [_row([0])], 0)
    with pytest.raises(ValueError, match="one voxel per"):
        nested_pixels([np.ones(2)], [_row([0])], 1)
    assert [v.tolist() for v in nested_pixels([np.zeros(0)], [_row([])], 1)] == [[]]


def test_pixel_voxels_floor_the_points_and_drop_the_non_finite():
    points = np.array([[[0.01, -0.01, 0.26], [np.nan, 0, 0]], [[0.3, 0.3, 0.3], [1.0, 1.0, 1.0]]], dtype=np.float32)
    selected = np.array([[True, True], [False, True]])
    pv = PixelVoxels.from_points(points, selected, voxel_size=0.25)
    assert pv.shape == (2, 2)
    assert pv.pixels.tolist() == [0, 3]  # the NaN pixel gives no point; pixel 2 was not selected
    assert pv.voxels.tolist() == [[0, -1, 1], [4, 4, 4]]
    with pytest.raises(ValueError, match="voxel_size"):
        PixelVoxels.from_points(points, selected, voxel_size=0)


def test_carving_spreads_to_unrendered_pixels_of_the_same_instance_and_upsamples():
    """Phase 2 rendered 2x4 maps (downscale 2) and gave points on row 0's first three pixels only; the 4x8 maps are
    carved at the decided pixel on the book, at the undecided pixels of the same ID within the fill radius of it,
    and at their 2x2 blocks of the full-resolution map."""
    merged = np.ones((4, 8), dtype=np.int16)  # view 0: the segmenter merged the book into the shelf's mask
    own = np.ones((4, 8), dtype=np.int16)
    own[:, 4:6] = 2  # views 1, 2: the book has its own mask (rendered column 2)
    maps = [merged, own, own.copy()]
    before = [m.copy() for m in maps]
    # voxel x of rendered columns 0, 1, 2: the shelf at x = 0 and 1, the book's surface at x = 10
    store = PixelVoxels((2, 4), np.array([0, 1, 2], dtype=np.int64), _row([0, 1, 10]))
    out, stats = carve_nested_instances(maps, {0: store, 1: store, 2: store}, min_views=2, fill_radius=1.0)
    assert all(np.array_equal(a, b) for a, b in zip(maps, before))  # inputs untouched
    # rendered map: (0, 2) decided and carved; (0, 3) and (1, 2) take its verdict (distance 1); (1, 3) is sqrt(2)
    # away, beyond the radius; (1, 0) and (1, 1) are nearest to decided shelf pixels that stay
    small = np.zeros((2, 4), dtype=bool)
    small[0, 2] = small[0, 3] = small[1, 2] = True
    expected = merged.copy()
    expected[np.kron(small, np.ones((2, 2), dtype=bool))] = 0
    assert np.array_equal(out[0], expected)
    assert np.array_equal(out[1], own) and np.array_equal(out[2], own)  # nothing is smaller than the book
    assert stats == {"carved_pixels": 12, "labelled_pixels": 96, "carved_views": 1}


def test_carving_keeps_the_label_boundary_of_the_full_resolution_map():
    """A carved rendered pixel marks only the full-resolution pixels that carry its label, not a neighbour's."""
    merged = np.ones((4, 8), dtype=np.int16)
    merged[1, 5] = 3  # a third mask inside the carved 2x2 block, at full resolution only
    own = np.ones((4, 8), dtype=np.int16)
    own[:, 4:6] = 2
    store = PixelVoxels((2, 4), np.array([0, 1, 2], dtype=np.int64), _row([0, 1, 10]))
    out, _ = carve_nested_instances([merged, own, own], {0: store, 1: store, 2: store}, min_views=2, fill_radius=0)
    assert out[0][1, 5] == 3 and (out[0][0:2, 4] == 0).all() and out[0][0, 5] == 0
    assert (out[0] == 0).sum() == 3  # radius 0: only the decided pixel's block, less the other mask's pixel
