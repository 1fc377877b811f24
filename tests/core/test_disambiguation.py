"""Tests for the 3D instance identity disambiguation (Cues3D Alg. 1)."""

import numpy as np
import pytest
from benchmark_scripts import load_benchmark
from scipy.spatial import cKDTree

from cues3d_ns.core.disambiguation import (
    DisambiguationStats,
    absorb_unsupported,
    adopt_unsupported_stuff,
    disambiguate,
    disambiguate_group,
    rejoin_same_class,
    rejoin_within_groups,
    voxel_downsample,
)

V, TAU_D, TAU_N = 0.05, 0.075, 50  # the paper's settings (metres)


# ------------------------------------------------------------------------------------------
# Synthetic masks
# ------------------------------------------------------------------------------------------


def _unit(v):
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


def sphere_view(rng, centre, radius, view_dir, n=1500, noise=0.005):
    """Visible cap of a sphere seen from ``view_dir`` (a partial-view mask point cloud)."""
    u = rng.normal(size=(4 * n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    u = u[u @ _unit(view_dir) > 0.2][:n]
    return np.asarray(centre) + radius * u + noise * rng.normal(size=u.shape)


def wall_view(rng, x0, x1, density=2500, noise=0.004):
    """A window [x0, x1] x [0, 1] of a long flat wall (z = 0): a large object seen partially."""
    n = int(density * (x1 - x0))
    p = np.c_[rng.uniform(x0, x1, n), rng.uniform(0, 1, n), noise * rng.normal(size=n)]
    return p


def three_objects_scene(rng, views=4):
    """3 look-alike spheres 2 m apart, ``views`` partial views each, interleaved in frame order."""
    centres = [(0, 0, 0), (2, 0, 0), (0, 2, 0)]
    pts, truth = [], []
    for v in range(views):
        for o, c in enumerate(centres):
            d = _unit([1, 0.3 * np.sin(v + o), 0.3 * np.cos(2 * v + o)])
            pts.append(sphere_view(rng, c, 0.3, d))
            truth.append(o)
    return pts, np.array(truth)


def same_partition(a, b):
    a, b = np.asarray(a), np.asarray(b)
    pairs = set(zip(a.tolist(), b.tolist()))
    return len(pairs) == len(set(a.tolist())) == len(set(b.tolist()))


# ------------------------------------------------------------------------------------------
# Behaviour
# ------------------------------------------------------------------------------------------


def test_separated_objects_sharing_an_id_are_split():
    rng = np.random.default_rng(0)
    a1, a2 = sphere_view(rng, (0, 0, 0), 0.3, (1, 0, 0)), sphere_view(rng, (0, 0, 0), 0.3, (1, 0.2, 0))
    b1, b2 = sphere_view(rng, (2.5, 0, 0), 0.3, (1, 0, 0)), sphere_view(rng, (2.5, 0, 0), 0.3, (1, 0, 0.2))
    ids = disambiguate([a1, b1, a2, b2], [7, 7, 7, 7], V, TAU_D, TAU_N)
    assert ids.tolist() == [1, 2, 1, 2]


def test_large_object_with_small_relative_overlap_joins_via_min_matches():
    rng = np.random.default_rng(1)
    left, right = wall_view(rng, 0.0, 2.2), wall_view(rng, 1.7, 4.0)
    # Overlap ~0.5 m of a 1 m high wall: ~250 matched voxels, far below half of either view
    # (~900 voxels each) but far above tau_n = 50.
    ids = disambiguate([left, right], [1, 1], V, TAU_D, TAU_N)
    assert ids.tolist() == [1, 1]
    # Without the tau_n rule the half-overlap rule alone keeps them apart.
    ids = disambiguate([left, right], [1, 1], V, TAU_D, min_matches=10**6)
    assert ids.tolist() == [1, 2]


def test_three_objects_four_views_each():
    pts, truth = three_objects_scene(np.random.default_rng(2), views=4)
    ids = disambiguate(pts, np.zeros(len(pts), dtype=int), V, TAU_D, TAU_N)
    assert len(set(ids.tolist())) == 3
    assert same_partition(ids, truth)
    assert ids.tolist() == (truth + 1).tolist()  # numbered in order of first appearance


@pytest.mark.parametrize("n_views", [1, 3, 5])
def test_odd_number_of_masks(n_views):
    rng = np.random.default_rng(3)
    pts, truth = three_objects_scene(rng, views=n_views)  # 3, 9, 15 masks: odd counts
    ids = disambiguate(pts, np.ones(len(pts), dtype=int), V, TAU_D, TAU_N)
    assert same_partition(ids, truth)
    # 7 masks of one object: 3 rounds with pass-throughs.
    one = [sphere_view(rng, (0, 0, 0), 0.3, (1, 0.1 * i, 0)) for i in range(7)]
    assert disambiguate(one, [0] * 7).tolist() == [1] * 7


def test_empty_and_tiny_masks():
    rng = np.random.default_rng(4)
    a = sphere_view(rng, (0, 0, 0), 0.3, (1, 0, 0))
    b = sphere_view(rng, (0, 0, 0), 0.3, (1, 0.2, 0))
    tiny_inside = a[:1] + 0.001  # one point on the object: 1 > 1/2 matched -> joins
    tiny_far = np.array([[10.0, 10.0, 10.0]])
    empty = np.zeros((0, 3))
    nan_only = np.array([[np.nan, 0.0, 0.0], [np.inf, 1.0, 1.0]])
    pts = [empty, a, tiny_far, tiny_inside, empty, b, nan_only, np.zeros((0,))]
    ids, stats = disambiguate(pts, [0] * len(pts), V, TAU_D, TAU_N, return_stats=True)
    assert ids[1] == ids[3] == ids[5]
    others = [ids[0], ids[2], ids[4], ids[6], ids[7]]
    assert len(set(others)) == 5 and ids[1] not in others  # every empty/far mask: its own ID
    assert stats.num_empty_masks == 4
    # A group made only of empty masks, and a single tiny mask.
    assert disambiguate([empty, empty], [3, 3]).tolist() == [1, 2]
    assert disambiguate([tiny_far], [3]).tolist() == [1]
    assert disambiguate([], []).tolist() == []


def test_groups_are_independent():
    rng = np.random.default_rng(5)
    a = sphere_view(rng, (0, 0, 0), 0.3, (1, 0, 0))
    b = sphere_view(rng, (0, 0, 0), 0.3, (1, 0.1, 0))
    ids = disambiguate([a, b, a.copy(), b.copy()], [1, 1, 2, 2])
    assert ids.tolist() == [1, 1, 2, 2]
    ids = disambiguate([a, a.copy(), a.copy()], [5, 9, 5])
    assert ids.tolist() == [1, 2, 1]


def test_ids_globally_unique_positive_and_numbered_by_first_appearance():
    rng = np.random.default_rng(6)
    pts, truth = three_objects_scene(rng, views=3)
    groups = np.array([10, 20, 10, 20, 10, 20, 10, 20, 10])  # splits objects across two IDs
    ids = disambiguate(pts, groups)
    assert ids.dtype == np.int64 and ids.min() >= 1
    k = int(ids.max())
    assert set(ids.tolist()) == set(range(1, k + 1))
    first = [ids.tolist().index(i) for i in range(1, k + 1)]
    assert first == sorted(first)
    # No ID spans two groups; inside a group, the true objects are recovered.
    for i in range(1, k + 1):
        assert len(set(groups[ids == i].tolist())) == 1
    assert same_partition(ids, truth * 100 + groups)


def _mixed_scene():
    rng = np.random.default_rng(7)
    pts, truth = three_objects_scene(rng, views=4)
    pts = pts + [wall_view(rng, 0.0, 2.2) + [5, 5, 0], wall_view(rng, 1.7, 4.0) + [5, 5, 0]]
    pts = pts + [sphere_view(rng, (0.05, 0, 0), 0.3, (1, 0, 0))]  # a 5th view of object 0
    return pts, np.zeros(len(pts), dtype=int)


@pytest.mark.parametrize("s", [0.37, 2.0, 10.0])
def test_thresholds_are_in_input_units(s):
    pts, groups = _mixed_scene()
    ref = disambiguate(pts, groups, V, TAU_D, TAU_N)
    scaled = disambiguate([p * s for p in pts], groups, V * s, TAU_D * s, TAU_N)
    assert scaled.tolist() == ref.tolist()
    assert len(set(ref.tolist())) == 4  # 3 spheres + the wall


def test_frame_order_does_not_matter_on_a_clean_case():
    pts, truth = three_objects_scene(np.random.default_rng(8), views=4)
    rng = np.random.default_rng(9)
    for _ in range(5):
        perm = rng.permutation(len(pts))
        ids = disambiguate([pts[i] for i in perm], np.zeros(len(pts), dtype=int))
        assert same_partition(ids, truth[perm])


def test_deterministic_and_float32():
    pts, groups = _mixed_scene()
    pts32 = [p.astype(np.float32) for p in pts]
    a = disambiguate(pts32, groups)
    b = disambiguate(pts32, groups)
    assert a.tolist() == b.tolist()
    # float32 values are exact in float64: the same decisions.
    c = disambiguate([p.astype(np.float64) for p in pts32], groups)
    assert a.tolist() == c.tolist()
    assert disambiguate(pts32, groups, workers=1).tolist() == a.tolist()


def test_strict_half_overlap_rule():
    # Points at voxel centres: one representative per point, distances exact.
    c = lambda *ijk: (np.array(ijk, dtype=np.float64) + 0.5) * V  # noqa: E731
    A = np.stack([c(0, 0, 0), c(40, 0, 0)])  # label size 2
    B_half = np.stack([c(0, 0, 0), c(80, 0, 0)])  # 1 match of min(2, 2): 1 > 1 is false
    B_more = np.stack([c(0, 0, 0)])  # 1 match of min(2, 1): 1 > 0.5
    assert disambiguate([A, B_half], [0, 0]).tolist() == [1, 2]  # SAM3D's >= would join
    assert disambiguate([A, B_more], [0, 0]).tolist() == [1, 1]


def test_strict_min_matches_rule():
    c = lambda i, j: (np.array([i, j, 0], dtype=np.float64) + 0.5) * V  # noqa: E731
    A = np.stack([c(i, j) for i in range(30) for j in range(30)])  # 900 voxels
    B = np.stack([c(i, 0) for i in range(10)] + [c(100 + i, j) for i in range(30) for j in range(33)])
    # Exactly 10 matched points (< half of min(900, 1000)): joins iff 10 > min_matches.
    assert disambiguate([A, B], [0, 0], min_matches=10).tolist() == [1, 2]
    assert disambiguate([A, B], [0, 0], min_matches=9).tolist() == [1, 1]


def test_strict_match_distance():
    # Binary fractions make every coordinate and difference exact: B sits exactly one voxel
    # (= match_distance) above A, which must not match (strict "<"), while a hair more does.
    v = 0.0625
    A = np.array([[(i + 0.5) * v, 0.5 * v, 0.5 * v] for i in range(8)])
    B = A + [0.0, 0.0, v]
    assert disambiguate([A, B], [0, 0], voxel_size=v, match_distance=v).tolist() == [1, 2]
    assert disambiguate([A, B], [0, 0], voxel_size=v, match_distance=v * 1.001).tolist() == [1, 1]


def test_multi_match_best_vs_union():
    # Round 0 merges (m0, m1) -- two disjoint parts of a bar stay two labels -- and (m2, m3);
    # round 1: m2 (the whole bar) qualifies for both parts.
    rng = np.random.default_rng(10)

    def bar(x0, x1):
        n = int(4000 * (x1 - x0))
        return np.c_[rng.uniform(x0, x1, n), rng.uniform(0, 0.2, n), 0.003 * rng.normal(size=n)]

    m0, m1, m2 = bar(0.0, 1.2), bar(1.4, 2.0), bar(0.0, 2.0)
    m3 = sphere_view(rng, (5, 5, 5), 0.3, (1, 0, 0))
    best = disambiguate([m0, m1, m2, m3], [0] * 4)
    union = disambiguate([m0, m1, m2, m3], [0] * 4, multi_match="union")
    assert best.tolist() == [1, 2, 1, 3]  # the larger overlap (m0) wins
    assert union.tolist() == [1, 1, 1, 2]


def test_stats_and_group_function():
    pts, truth = three_objects_scene(np.random.default_rng(11), views=4)
    groups = np.zeros(len(pts), dtype=int)
    ids, stats = disambiguate(pts, groups, return_stats=True)
    assert isinstance(stats, DisambiguationStats)
    assert stats.num_masks == 12 and stats.num_groups == 1 and stats.num_instances == 3
    assert stats.num_split_groups == 1 and stats.num_merges == 12 - 3
    assert stats.num_comparisons == 11 and stats.max_rounds == 4 and stats.num_leaf_voxels > 0
    assert stats.as_dict()["num_instances"] == 3
    local = disambiguate_group(pts)
    assert local.tolist() == (ids - 1).tolist()


def test_input_validation():
    p = np.zeros((3, 3))
    with pytest.raises(ValueError):
        disambiguate([p, p], [0])
    with pytest.raises(ValueError):
        disambiguate([np.zeros((3, 2))], [0])
    with pytest.raises(ValueError):
        disambiguate([p], [0], voxel_size=0)
    with pytest.raises(ValueError):
        disambiguate([p], [0], multi_match="first")


def test_workers_do_not_change_the_result():
    pts, truth = three_objects_scene(np.random.default_rng(14), views=4)
    groups = np.arange(len(pts)) % 3  # several groups, so the thread pool is used
    a = disambiguate(pts, groups, workers=1)
    assert disambiguate(pts, groups, workers=2).tolist() == a.tolist()
    assert disambiguate(pts, groups, workers=-1).tolist() == a.tolist()
    with pytest.raises(ValueError):
        disambiguate(pts, groups, workers=0)


def test_outliers_take_the_sorting_path_with_the_same_result():
    # A far outlier makes a mask's bounding grid mostly empty, so voxelization falls back from
    # dense counting to sorting; the decisions must not change (the outlier is its own voxel).
    pts, truth = three_objects_scene(np.random.default_rng(15), views=4)
    groups = np.zeros(len(pts), dtype=int)
    clean = disambiguate(pts, groups)
    with_outlier = [np.vstack([p, [[40.0, -30.0, 25.0 + i]]]) for i, p in enumerate(pts)]
    assert disambiguate(with_outlier, groups).tolist() == clean.tolist()


def test_matches_the_straightforward_reference():
    """Same IDs as the loop-and-dict implementation of Alg. 1 in benchmarks/ on a small scene."""
    bench = load_benchmark("disambiguation")
    pts, gids, tids = bench.make_scene(
        views=12, point_scale=0.01, groups=12, multi_groups=6, seen_once=6, seed=3
    )
    ours = disambiguate(pts, gids)
    ref = bench.reference_disambiguate(pts, gids)
    assert ours.tolist() == ref.tolist()
    assert len(set(ours.tolist())) > len(set(gids.tolist()))  # something was split


def test_benchmark_surfaces_hold_each_masks_points_on_its_own_mask():
    """benchmarks/disambiguation.py --views-vote times the vote on per-frame surfaces it z-buffers itself: they must
    be in the masks' frame and camera convention (seen from its view, a mask's visible points lie on its own mask),
    and the vote must then leave the benchmark's far-apart look-alikes as the tree alone groups them."""
    from cues3d_ns.core.geometry import visible_pixels

    bench = load_benchmark("disambiguation")
    pts, gids, _, frames, dirs, centres = bench.make_scene(views=12, point_scale=0.01, groups=12, multi_groups=6,
                                                           seen_once=6, seed=3, with_frames=True, with_views=True)
    mids, surfaces = bench.frame_surfaces(pts, frames, dirs, centres)
    assert set(surfaces) == set(frames.tolist()) and mids.min() == 1
    own = seen = 0
    for i, p in enumerate(pts):
        s = surfaces[int(frames[i])]
        _, rows, cols = visible_pixels(p, s.c2w, s.intrinsics, s.distance, 0.075)
        own += int(np.count_nonzero(s.mask_id[rows, cols] == mids[i]))
        seen += rows.shape[0]
    # the frames' masks are scattered over the room (no one camera sees them all): ~9 % of the points lie in
    # their frame's view, and those on their own mask
    assert seen > 0.05 * sum(p.shape[0] for p in pts) and own > 0.95 * seen
    tree = disambiguate(pts, gids)
    voted = disambiguate(pts, gids, frames=frames, separating_views=1, mask_ids=mids, surfaces=surfaces)
    assert voted.tolist() == tree.tolist()


def test_many_huge_sparse_grids_fall_back_to_rows():
    # 1400 two-point masks whose grids each hold ~3e15 cells: (mask, cell) sort keys would
    # overflow int64 for the chunk, so the row path runs.  Identical masks: one object.
    far = 1.5e5 * V
    pts = [np.array([[0.01, 0.01, 0.01], [far, far, far]]) for _ in range(1400)]
    assert set(disambiguate(pts, np.zeros(1400, dtype=int)).tolist()) == {1}


def test_huge_extent_falls_back_to_compact_voxel_keys():
    # 1e9 voxels per axis: packed keys would overflow int64, the compact path must take over.
    rng = np.random.default_rng(12)
    s = 1e6
    a1 = sphere_view(rng, (0, 0, 0), 0.3, (1, 0, 0))
    a2 = sphere_view(rng, (0, 0, 0), 0.3, (1, 0.2, 0))
    far = sphere_view(rng, (s, s, s), 0.3, (1, 0, 0))
    far2 = sphere_view(rng, (s, s, s), 0.3, (1, 0, 0.2))
    ids = disambiguate([a1, far, a2, far2], [0] * 4, voxel_size=1e-3, match_distance=2e-2, min_matches=5)
    assert ids.tolist() == [1, 2, 1, 2]


# ------------------------------------------------------------------------------------------
# voxel_downsample
# ------------------------------------------------------------------------------------------


def test_voxel_downsample_means_and_dtype():
    p = np.array([[0.01, 0.01, 0.01], [0.03, 0.03, 0.03], [0.26, 0.01, 0.01], [np.nan, 0, 0]])
    out = voxel_downsample(p, 0.05)
    assert out.shape == (2, 3) and out.dtype == np.float64
    np.testing.assert_allclose(out, [[0.02, 0.02, 0.02], [0.26, 0.01, 0.01]])
    out32 = voxel_downsample(p.astype(np.float32), 0.05)
    assert out32.dtype == np.float32 and out32.shape == (2, 3)
    empty = voxel_downsample(np.zeros((0, 3), dtype=np.float32), 0.05)
    assert empty.shape == (0, 3) and empty.dtype == np.float32


# Far outliers make the mask's bounding grid sparse (sorting path) or astronomically large
# (row path); the plain cloud takes the dense counting path.
@pytest.mark.parametrize("outlier", [None, 100.0, 1e12])
def test_voxel_downsample_matches_naive(outlier):
    rng = np.random.default_rng(13)
    q = rng.uniform(-1, 1, size=(5000, 3))
    if outlier is not None:
        q = np.vstack([q, [[outlier, -outlier, outlier]]])
    d = voxel_downsample(q, 0.1)
    keys, inv = np.unique(np.floor(q / 0.1), axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    naive = np.stack([np.bincount(inv, weights=q[:, k]) for k in range(3)], axis=1)
    naive /= np.bincount(inv)[:, None]
    np.testing.assert_allclose(d, naive, rtol=0, atol=1e-12)  # same (x-major) order


# ------------------------------------------------------------------------------------------
# Passes after the tree
# ------------------------------------------------------------------------------------------


def test_rejoin_repairs_a_wall_the_tree_leaves_split():
    """Views 0 and 1 see disjoint halves of one wall (the tree pairs them first: no overlap, two labels); view 2
    sees both halves but joins only its best one ("best"). The all-pairs pass compares the two halves' instances
    again, now with view 2's points inside one of them, and joins them. A far object of the same group stays apart."""
    rng = np.random.default_rng(0)
    wall = [wall_view(rng, 0.0, 1.0, density=600), wall_view(rng, 1.2, 2.2, density=600),
            wall_view(rng, 0.5, 1.7, density=600)]
    far = [p + [0, 0, 3.0] for p in (wall_view(rng, 0.0, 0.5, density=600), wall_view(rng, 0.1, 0.6, density=600))]
    points = wall + far
    groups = np.zeros(len(points), dtype=np.int64)
    tree = disambiguate(points, groups, V, TAU_D, TAU_N)
    assert len(np.unique(tree[:3])) == 2  # the tree's limitation, on purpose
    ids = rejoin_within_groups(points, groups, tree, V, TAU_D, TAU_N)
    assert len(np.unique(ids[:3])) == 1
    assert ids[3] == ids[4] and ids[3] != ids[0]
    assert sorted(np.unique(ids)) == [1, 2]


def test_rejoin_never_joins_across_groups_and_is_idempotent():
    rng = np.random.default_rng(1)
    a = sphere_view(rng, [0, 0, 0], 0.3, [1, 0, 0])
    b = sphere_view(rng, [0, 0, 0], 0.3, [0, 1, 0])  # the same place, but the instance field said: another object
    points, groups = [a, b], np.array([7, 9])
    ids = rejoin_within_groups(points, groups, disambiguate(points, groups), V, TAU_D, TAU_N)
    assert ids[0] != ids[1]
    again = rejoin_within_groups(points, groups, ids, V, TAU_D, TAU_N)
    np.testing.assert_array_equal(again, ids)


def test_rejoin_best_partner_only_per_sweep():
    """A small instance that qualifies (o > tau_n) with two apart instances of its group joins only the one it
    overlaps most in a sweep; the next sweep compares the joined cloud with the other one by the same rule."""
    rng = np.random.default_rng(2)
    left = wall_view(rng, 0.0, 2.0, density=2000)
    right = wall_view(rng, 2.3, 4.3, density=2000)
    bridge = wall_view(rng, 1.45, 2.75, density=2000)  # ~250 voxels (48 %) within tau_d of left, ~210 (40 %) of right
    points, groups = [left, right, bridge], np.zeros(3, dtype=np.int64)
    one = rejoin_within_groups(points, groups, np.array([1, 2, 3]), V, TAU_D, 100, max_sweeps=1)
    np.testing.assert_array_equal(one, [1, 2, 1])
    full = rejoin_within_groups(points, groups, np.array([1, 2, 3]), V, TAU_D, 100)
    np.testing.assert_array_equal(full, [1, 1, 1])  # right overlaps left+bridge by ~190 > 100 points
    strict = rejoin_within_groups(points, groups, np.array([1, 2, 3]), V, TAU_D, 10_000)
    np.testing.assert_array_equal(strict, [1, 2, 3])  # under half of the bridge near either side: nothing joins


def box_on_floor(rng):
    """A 0.8 x 0.8 x 0.6 box standing on a 2 x 2 floor (z = 0) that is not seen under the box: two large touching
    surfaces, as a bed on the floor."""
    n = 40000
    xy = rng.uniform(0, 2, (n, 2))
    xy = xy[~((np.abs(xy - 1.0) < 0.4).all(axis=1))]
    floor = np.c_[xy, 0.004 * rng.normal(size=len(xy))]
    sides = []
    for axis, at in ((0, 0.6), (0, 1.4), (1, 0.6), (1, 1.4)):
        q = np.c_[rng.uniform(0.6, 1.4, 4000), rng.uniform(0.6, 1.4, 4000), rng.uniform(0, 0.6, 4000)]
        q[:, axis] = at + 0.004 * rng.normal(size=4000)
        sides.append(q)
    top = np.c_[rng.uniform(0.6, 1.4, 5000), rng.uniform(0.6, 1.4, 5000), 0.6 + 0.004 * rng.normal(size=5000)]
    return floor, np.vstack(sides + [top])


def test_rejoin_keeps_large_touching_instances_apart_by_default():
    """One rendered group holds a box and the floor it stands on (phase 1 gave both one slot), each one instance
    after the tree. Their contact strip passes the tree's tau_n = 50 (more than 50 voxels match) but is far under
    half of the box: the rejoin pass, by default on the half-overlap rule only, keeps them apart; with the tree's
    tau_n it joins them (what happened to a bed and the floor on the tabletop room's second capture)."""
    floor, box = box_on_floor(np.random.default_rng(3))
    points, groups, ids = [floor, box], np.zeros(2, dtype=np.int64), np.array([1, 2])
    cloud_f, cloud_b = voxel_downsample(floor, V), voxel_downsample(box, V)
    dist, _ = cKDTree(cloud_f).query(cloud_b, k=1)
    touching = int(np.count_nonzero(dist < TAU_D))
    assert TAU_N < touching < len(cloud_b) / 4  # the case in point: passes tau_n, nowhere near half
    np.testing.assert_array_equal(rejoin_within_groups(points, groups, ids, V, TAU_D), [1, 2])
    np.testing.assert_array_equal(rejoin_within_groups(points, groups, ids, V, TAU_D, TAU_N), [1, 1])
    # Two views of one large wall that overlap by more than half of the smaller still join without tau_n.
    rng = np.random.default_rng(4)
    wall = [wall_view(rng, 0.0, 1.0, density=600), wall_view(rng, 0.4, 1.6, density=600)]
    np.testing.assert_array_equal(rejoin_within_groups(wall, np.zeros(2, np.int64), np.array([1, 2]), V, TAU_D),
                                  [1, 1])


def test_rejoin_same_class_joins_an_object_split_over_two_rendered_groups():
    """The floor in two rendered groups (two instances whose clouds overlap by more than half of the smaller) joins
    when both halves vote for one class; a flat thing lying on it (every voxel within tau_d of the floor) stays
    apart because it votes for another class -- with the floor's class it would join, which is why the pass needs
    the class. A far floor-class object, a mask without an ID and an instance without a class join nothing."""
    rng = np.random.default_rng(7)
    half_a, half_b = wall_view(rng, 0.0, 1.0, density=600), wall_view(rng, 0.4, 1.6, density=600)
    toy = wall_view(rng, 0.2, 0.35, density=3000) + [0, 0, 0.02]
    far = wall_view(rng, 5.0, 6.0, density=600)
    points = [half_a, half_b, toy, far, half_a + [0.01, 0, 0], half_b[::2], half_b[1::2]]
    ids = np.array([1, 2, 3, 4, 0, 5, 2])
    classes = np.array([3, 3, 5, 3, 3, 0, 5])  # the second half's last mask mis-classified: a 3-5 tie, to the smaller
    np.testing.assert_array_equal(rejoin_same_class(points, ids, classes, V, TAU_D), [1, 1, 2, 3, 0, 4, 1])
    np.testing.assert_array_equal(rejoin_same_class(points, ids, np.where(classes == 5, 3, classes), V, TAU_D),
                                  [1, 1, 1, 2, 0, 3, 1])
    # Nothing of one class overlaps: IDs are only renumbered, 0 kept.
    np.testing.assert_array_equal(rejoin_same_class(points, ids, np.arange(1, 8), V, TAU_D), [1, 2, 3, 4, 0, 5, 2])
    # Only the listed classes are compared (the pipeline's 'stuff'): class 3 listed joins the halves, 5 does not.
    np.testing.assert_array_equal(rejoin_same_class(points, ids, np.where(classes == 5, 3, classes), V, TAU_D,
                                                    classes=[1, 3]), [1, 1, 1, 2, 0, 3, 1])
    np.testing.assert_array_equal(rejoin_same_class(points, ids, classes, V, TAU_D, classes=[5]),
                                  [1, 2, 3, 4, 0, 5, 2])
    with pytest.raises(ValueError, match="mask classes"):
        rejoin_same_class(points, ids, classes[:3], V, TAU_D)


def test_absorb_unsupported_single_view_instances():
    # group 5: instance 1 seen in views 0, 1, 2; instance 2 seen once (a mask with wrong depth); instance 3 is a
    # mask without points. group 8: one single-view instance only -> kept (nothing better to join).
    ids = np.array([1, 1, 1, 2, 3, 4])
    groups = np.array([5, 5, 5, 5, 5, 8])
    frames = np.array([0, 1, 2, 1, 3, 0])
    npts = np.array([40, 30, 50, 20, 0, 10])
    out = absorb_unsupported(ids, groups, frames, npts, min_views=2)
    np.testing.assert_array_equal(out, [1, 1, 1, 1, 1, 2])
    # two masks of ONE view are still one view
    out = absorb_unsupported(np.array([1, 1, 2, 2]), np.zeros(4), np.array([0, 1, 2, 2]), np.ones(4), min_views=2)
    np.testing.assert_array_equal(out, [1, 1, 1, 1])
    # min_views=1 is off: only renumbering
    np.testing.assert_array_equal(absorb_unsupported(ids * 10, groups, frames, npts, min_views=1), [1, 1, 1, 2, 3, 4])



def test_absorb_unsupported_drop_leaves_single_view_instances_unlabelled():
    # as test_absorb_unsupported_single_view_instances, but the weak instances 2 and 3 get ID 0 instead of joining
    # instance 1 of their group; group 8's lone single-view instance still stays (nothing better in its group)
    ids = np.array([1, 1, 1, 2, 3, 4])
    groups = np.array([5, 5, 5, 5, 5, 8])
    frames = np.array([0, 1, 2, 1, 3, 0])
    npts = np.array([40, 30, 50, 20, 0, 10])
    out = absorb_unsupported(ids * 3, groups, frames, npts, min_views=2, unsupported="drop")
    np.testing.assert_array_equal(out, [1, 1, 1, 0, 0, 2])
    # min_views=1 drops nothing
    np.testing.assert_array_equal(absorb_unsupported(ids, groups, frames, npts, min_views=1, unsupported="drop"),
                                  [1, 1, 1, 2, 3, 4])
    with pytest.raises(ValueError, match="unsupported"):
        absorb_unsupported(ids, groups, frames, npts, unsupported="keep")

def test_adopt_unsupported_stuff_gives_dropped_stuff_its_class():
    """Masks 0-7: a ceiling seen in views 0-2 (instance 1, rendered group 5), a second ceiling instance seen in views
    3-7 (instance 2, group 6: the better supported), a wall (instance 3, group 5), and four one-view instances that
    min-views dropped: a ceiling fragment of group 5, a ceiling fragment of group 9 (no ceiling there), a cup (a
    thing) and a mask without any class vote. Each dropped stuff fragment joins its class: group 5's ceiling
    (its own group first, although group 6's has more views), group 9's the best-supported ceiling of the scene;
    the cup and the unclassed mask stay dropped, as does a floor fragment when no floor instance is kept."""
    before = np.array([1, 1, 1, 2, 2, 2, 2, 2, 3, 3, 4, 5, 6, 7])
    after = np.array([1, 1, 1, 2, 2, 2, 2, 2, 3, 3, 0, 0, 0, 0])
    groups = np.array([5, 5, 5, 6, 6, 6, 6, 6, 5, 5, 5, 9, 5, 5])
    frames = np.array([0, 1, 2, 3, 4, 5, 6, 7, 0, 1, 4, 5, 6, 7])
    npts = np.full(14, 10)
    CEILING, WALL, CUP = 3, 1, 14
    classes = np.array([CEILING] * 8 + [WALL, WALL, CEILING, CEILING, CUP, 0])
    out = adopt_unsupported_stuff(before, after, groups, frames, npts, classes, stuff_classes=[1, 2, 3])
    np.testing.assert_array_equal(out, [1, 1, 1, 2, 2, 2, 2, 2, 3, 3, 1, 2, 0, 0])
    # Not a stuff class: nothing adopted (IDs unchanged).
    np.testing.assert_array_equal(adopt_unsupported_stuff(before, after, groups, frames, npts, classes, [1, 2]), after)
    # The adopting instance is the one with most views: group 5 holding two ceilings, the one seen in 3 views (not 2).
    after2 = after.copy()
    after2[8:10] = 4  # the wall masks turn into a ceiling instance seen in views 0, 1 only
    classes2 = classes.copy()
    classes2[8:10] = CEILING
    np.testing.assert_array_equal(adopt_unsupported_stuff(before, after2, groups, frames, npts, classes2, [3])[10], 1)
    # No kept instance of the class (two floor fragments, no floor instance): they stay dropped.
    floor_frags = classes.copy()
    floor_frags[10:12] = 2
    np.testing.assert_array_equal(adopt_unsupported_stuff(before, after, groups, frames, npts, floor_frags, [1, 2, 3]),
                                  after)
    with pytest.raises(ValueError, match="one entry per mask"):
        adopt_unsupported_stuff(before, after[:3], groups, frames, npts, classes, [3])


def test_absorb_picks_the_instance_with_most_views_then_points():
    ids = np.array([1, 1, 2, 2, 3])
    frames = np.array([0, 1, 2, 3, 4])
    npts = np.array([1, 1, 50, 50, 5])
    out = absorb_unsupported(ids, np.zeros(5), frames, npts, min_views=2)
    assert out[4] == out[2]  # instances 1 and 2 both have 2 views; 2 has more points
    assert out[0] != out[2]
    with pytest.raises(ValueError):
        absorb_unsupported(ids, np.zeros(5), frames, npts, min_views=0)


def _cup_on_table_views(rng, views=6, split_table_views=0):
    """One rendered group: per view a 1 m table top and a 6 cm cup standing on it (every cup point within tau_d of
    the table); in the first ``split_table_views`` views the segmenter drew the table as two halves."""
    points, frames, what = [], [], []
    for f in range(views):
        table = rng.uniform([0.0, 0.0, 0.7], [1.0, 1.0, 0.7], (2000, 3))
        parts = [table[table[:, 0] < 0.5], table[table[:, 0] >= 0.5]] if f < split_table_views else [table]
        for p in parts:
            points.append(p), frames.append(f), what.append("table")
        points.append(rng.uniform([0.47, 0.47, 0.7], [0.53, 0.53, 0.8], (200, 3)))
        frames.append(f), what.append("cup")
    return points, np.asarray(frames), np.asarray(what)


def test_separating_views_keeps_a_cup_on_a_table_apart():
    """The paper's rule joins the cup to the table it stands on (half-overlap: every cup voxel has a table voxel
    within tau_d). With separating views the tree never joins two masks of one view and the rejoin pass keeps two
    instances that have their own masks in >= K views apart: table and cup are one instance each."""
    points, frames, what = _cup_on_table_views(np.random.default_rng(7))
    groups = np.zeros(len(points), dtype=np.int64)
    assert len(np.unique(disambiguate(points, groups, V, TAU_D, TAU_N))) == 1  # the paper's tree: one instance
    ids = disambiguate(points, groups, V, TAU_D, TAU_N, frames=frames, separating_views=1)
    ids = rejoin_within_groups(points, groups, ids, V, TAU_D, frames=frames, separating_views=2)
    assert len(np.unique(ids[what == "table"])) == 1 and len(np.unique(ids[what == "cup"])) == 1
    assert ids[what == "table"][0] != ids[what == "cup"][0]
    # without the rule the rejoin pass joins what the tree kept apart
    assert len(np.unique(rejoin_within_groups(points, groups, ids, V, TAU_D))) == 1


def test_separating_views_rejoins_an_object_split_in_fewer_views():
    """A table the segmenter split into halves in 2 of 6 views: at K = 3 the rejoin pass joins the halves back (they
    share 2 views), so every table mask ends in one instance, and the cup stays its own instance in at least 5 of
    its 6 views. Not all 6: the tree compares masks of different views one pair at a time, and view 0's cup meets
    view 1's table half alone at a leaf, where no view is shared yet (the known limit of a rule that sees views)."""
    points, frames, what = _cup_on_table_views(np.random.default_rng(8), split_table_views=2)
    groups = np.zeros(len(points), dtype=np.int64)
    ids = disambiguate(points, groups, V, TAU_D, TAU_N, frames=frames, separating_views=1)
    ids = rejoin_within_groups(points, groups, ids, V, TAU_D, frames=frames, separating_views=3)
    table = np.unique(ids[what == "table"])
    assert len(table) == 1
    cup_ids, counts = np.unique(ids[what == "cup"], return_counts=True)
    assert cup_ids[counts.argmax()] != table[0] and counts.max() >= 5


def test_separating_views_off_is_the_paper_rule_and_checks_its_inputs():
    points, frames, _ = _cup_on_table_views(np.random.default_rng(9), views=3)
    groups = np.zeros(len(points), dtype=np.int64)
    np.testing.assert_array_equal(disambiguate(points, groups, V, TAU_D, TAU_N, frames=frames, separating_views=0),
                                  disambiguate(points, groups, V, TAU_D, TAU_N))
    with pytest.raises(ValueError, match="frame"):
        disambiguate(points, groups, V, TAU_D, TAU_N, separating_views=1)
    with pytest.raises(ValueError, match="best"):
        disambiguate(points, groups, V, TAU_D, TAU_N, frames=frames, separating_views=1, multi_match="union")
