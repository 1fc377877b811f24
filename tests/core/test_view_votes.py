"""The views' vote: views that drew one mask over two instances against views that drew them apart."""

import numpy as np
import pytest

from cues3d_ns.core.disambiguation import disambiguate, rejoin_within_groups
from cues3d_ns.core.view_votes import (
    ViewSurface,
    kept_apart,
    masks_by_view,
    points_surface,
    surface_cell,
    view_evidence,
    view_surface,
)

V, TAU_D, TAU_N = 0.05, 0.075, 50  # the paper's settings
H = W = 96
INTRINSICS = (90.0, 90.0, 48.0, 48.0)


def look_at(eye, target=(0.5, 0.5, 0.7)) -> np.ndarray:
    """nerfstudio (OpenGL) camera-to-world: the camera looks along its -z at ``target``, world z up."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    back = eye - target
    back /= np.linalg.norm(back)
    right = np.cross([0.0, 0.0, 1.0], back)
    right /= np.linalg.norm(right)
    up = np.cross(back, right)
    return np.concatenate([np.stack([right, up, back], axis=1), eye[:, None]], axis=1)


def splat(c2w, parts):
    """A tiny z-buffer renderer: (H, W, 3) nearest surface point, (H, W) mask IDs of densely sampled ``parts``
    (list of (points, mask ID)), and the pixels that saw something."""
    fx, fy, cx, cy = INTRINSICS
    p = np.concatenate([q for q, _ in parts])
    mid = np.concatenate([np.full(len(q), m) for q, m in parts])
    local = (p - c2w[:, 3]) @ c2w[:, :3]
    z = -local[:, 2]
    u = np.floor(fx * local[:, 0] / z + cx).astype(int)
    v = np.floor(-fy * local[:, 1] / z + cy).astype(int)
    ok = (z > 0) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
    p, mid, key, d = p[ok], mid[ok], (v * W + u)[ok], np.linalg.norm(local[ok], axis=1)
    order = np.lexsort((d, key))
    first = order[np.unique(key[order], return_index=True)[1]]  # the nearest point of each pixel
    pts = np.zeros((H * W, 3))
    ids = np.zeros(H * W, dtype=np.int64)
    pts[key[first]], ids[key[first]] = p[first], mid[first]
    return pts.reshape(H, W, 3), ids.reshape(H, W), ids.reshape(H, W) > 0


def table_and_cup_scene(rng, views=6, split_table_views=0, cup_merged_views=(), book=False):
    """One rendered group: a 1 m table top and a 6 x 6 x 6 cm cup on it (every cup point within tau_d of the table), seen from ``views`` cameras around it.
    In the first ``split_table_views`` views the segmenter drew the table as two halves (IDs 1, 2); in
    ``cup_merged_views`` it drew the cup inside the table's mask; elsewhere the cup is mask 3.  ``book``: also a
    20 x 20 x 2 cm book lying on the table (mask 4), so that each view has three masks and the tree's leaves pair
    masks of different views (view 0's book with view 1's table).

    Returns per-mask points / frames / mask IDs / what each mask is, and per view its :class:`ViewSurface`."""
    table = np.column_stack([rng.uniform(0, 1, (60000, 2)), np.full(60000, 0.7)])
    side = rng.uniform(0, 1, (8000, 3))
    cup = np.concatenate([  # top and four sides
        np.column_stack([0.47 + 0.06 * side[:, 0], 0.47 + 0.06 * side[:, 1], np.full(len(side), 0.76)]),
        *[np.column_stack([np.full(len(side), x), 0.47 + 0.06 * side[:, 0], 0.7 + 0.06 * side[:, 2]]) for x in (0.47, 0.53)],
        *[np.column_stack([0.47 + 0.06 * side[:, 0], np.full(len(side), y), 0.7 + 0.06 * side[:, 2]]) for y in (0.47, 0.53)],
    ])
    flat = rng.uniform(0, 1, (4000, 2))
    book_top = np.column_stack([0.15 + 0.2 * flat[:, 0], 0.15 + 0.2 * flat[:, 1], np.full(len(flat), 0.72)])
    points, frames, mask_ids, what, surfaces = [], [], [], [], {}
    for f in range(views):
        a = 2 * np.pi * f / views
        c2w = look_at((0.5 + 1.3 * np.cos(a), 0.5 + 1.3 * np.sin(a), 1.6))
        left = table[:, 0] < 0.5
        if f < split_table_views:
            parts = [(table[left], 1), (table[~left], 2)]
        else:
            parts = [(table, 1)]
        parts.append((cup, 1 if f in cup_merged_views else 3))
        if book:
            parts.append((book_top, 4))
        pts, ids, seen = splat(c2w, parts)
        surfaces[f] = view_surface(c2w, INTRINSICS, pts, ids, seen, surface_cell(H, W))
        for mid in np.unique(ids[seen]):
            points.append(pts[seen & (ids == mid)])
            frames.append(f), mask_ids.append(int(mid))
            what.append({3: "cup", 4: "book"}.get(int(mid), "table"))
    return points, np.asarray(frames), np.asarray(mask_ids), np.asarray(what), surfaces


def two_phase(points, frames, mask_ids, surfaces, k, tree_votes=False):
    groups = np.zeros(len(points), dtype=np.int64)
    ids = disambiguate(points, groups, V, TAU_D, TAU_N, frames=frames, separating_views=1, mask_ids=mask_ids,
                       surfaces=surfaces if tree_votes else None)
    return rejoin_within_groups(points, groups, ids, V, TAU_D, frames=frames, separating_views=k, mask_ids=mask_ids,
                                surfaces=surfaces)


def test_view_surface_keeps_the_nearest_mask_pixel_per_cell():
    c2w = look_at((0.5, -0.8, 1.6))
    pts = np.zeros((4, 6, 3))
    pts[..., 1] = 1.0  # every pixel 1.8 away in y... and two nearer pixels in cell (0, 0)
    ids = np.ones((4, 6), dtype=np.int64)
    pts[0, 0] = c2w[:, 3] + [0, 0.5, 0]
    ids[0, 0] = 7
    valid = np.ones((4, 6), bool)
    valid[2:, 4:] = False  # cell (1, 2) has no usable pixel
    s = view_surface(c2w, (10.0, 10.0, 3.0, 2.0), pts, ids, valid, cell=2)
    assert s.distance.shape == (2, 3) and s.intrinsics == (5.0, 5.0, 1.5, 1.0)
    assert s.distance[0, 0] == pytest.approx(0.5) and s.mask_id[0, 0] == 7
    assert np.isnan(s.distance[1, 2]) and s.mask_id[1, 2] == 0
    assert s.mask_id[0, 1] == 1
    assert surface_cell(120, 160) == 1 and surface_cell(120, 160, stride=2) == 2 and surface_cell(480, 640) == 4


def test_a_split_table_is_joined_by_the_views_that_drew_it_whole():
    points, frames, mask_ids, what, surfaces = table_and_cup_scene(np.random.default_rng(0), split_table_views=2)
    half = (what == "table") & (mask_ids == 2)
    rest = (what == "table") & ~half
    cat = lambda m: np.concatenate([points[i] for i in np.flatnonzero(m)])  # noqa: E731
    by_view = lambda m: masks_by_view(frames[m], mask_ids[m])  # noqa: E731
    # both have masks in views 0 and 1; the 4 views that drew the table whole see the right half on its mask
    assert view_evidence(cat(rest), by_view(rest), cat(half), by_view(half), surfaces, TAU_D) == (2, 4)
    assert not kept_apart((2, 4), 2) and kept_apart((2, 1), 2) and not kept_apart((2, 1), 3)
    assert not kept_apart((0, 0), 0)  # no view separates: never apart
    # the cup has its own mask wherever the table is seen: 6 views separate, none joins
    cup = what == "cup"
    assert view_evidence(cat(rest | half), by_view(rest | half), cat(cup), by_view(cup), surfaces, TAU_D) == (6, 0)


def test_a_mask_of_another_view_is_separated_by_the_view_that_drew_it_apart():
    """View 0's cup and view 1's table, alone (as at a tree leaf): view 1 sees the cup's points on its own cup mask,
    which is the cup seen from there, and view 0 sees the table's points on its table mask: two views separate.
    Without the masks' points to look up, neither view can tell, and nothing separates them."""
    points, frames, mask_ids, what, surfaces = table_and_cup_scene(np.random.default_rng(5))
    cup0 = int(np.flatnonzero((what == "cup") & (frames == 0))[0])
    table1 = int(np.flatnonzero((what == "table") & (frames == 1))[0])
    index = {(int(f), int(m)): i for i, (f, m) in enumerate(zip(frames, mask_ids))}
    lookup = lambda view, mask: points[index[(view, mask)]] if (view, mask) in index else None  # noqa: E731
    args = (points[cup0], {0: {3}}, points[table1], {1: {1}}, surfaces, TAU_D)
    assert view_evidence(*args, mask_points=lookup) == (2, 0)
    assert view_evidence(*args) == (0, 0)
    # two views of the table itself: each sees the other's points on its own table mask
    table0 = int(np.flatnonzero((what == "table") & (frames == 0))[0])
    assert view_evidence(points[table0], {0: {1}}, points[table1], {1: {1}}, surfaces, TAU_D,
                         mask_points=lookup) == (0, 2)


def test_vote_rejoins_a_split_table_and_keeps_the_cup_apart():
    """Separated in 2 views, joined in 4: the halves join back at K = 2 with the vote (the count alone keeps them
    apart); the cup, separated in every view and joined in none, stays one instance of its own."""
    points, frames, mask_ids, what, surfaces = table_and_cup_scene(np.random.default_rng(1), split_table_views=2)
    ids = two_phase(points, frames, mask_ids, surfaces, k=2)
    assert len(np.unique(ids[what == "table"])) == 1
    assert len(np.unique(ids[what == "cup"])) == 1 and ids[what == "cup"][0] != ids[what == "table"][0]
    count_alone = two_phase(points, frames, mask_ids, None, k=2)
    assert len(np.unique(count_alone[what == "table"])) == 2
    # the paper's rule puts the cup in the instance of the views that drew the table whole
    groups = np.zeros(len(points), dtype=np.int64)
    paper = disambiguate(points, groups, V, TAU_D, TAU_N)
    assert set(paper[what == "cup"]) == set(paper[(what == "table") & (frames >= 2)])


def test_vote_follows_the_majority_of_views():
    """A cup the segmenter drew inside the table's mask in 2 of 6 views is separated in 4 and joined in 2: apart.
    In 4 of 6 views: separated in 2, joined in 4: one instance with the table."""
    for merged, apart in (((4, 5), True), ((2, 3, 4, 5), False)):
        points, frames, mask_ids, what, surfaces = table_and_cup_scene(np.random.default_rng(2),
                                                                       cup_merged_views=merged)
        ids = two_phase(points, frames, mask_ids, surfaces, k=2)
        cup, table = np.unique(ids[what == "cup"]), np.unique(ids[what == "table"])
        assert len(table) == 1 and len(cup) == 1
        assert (cup[0] != table[0]) == apart


def test_tree_vote_keeps_a_book_of_one_view_off_the_table_of_another():
    """Three masks per view (table, cup, book): the tree's leaves pair view 0's book with view 1's table, which
    share no view, and the count joins them (the book lies within tau_d of the table) -- for good, since later
    passes only join.  With the tree voting, view 1 sees view 0's book points on its own book mask and view 0
    sees view 1's table points on the table mask: two views separate, none joins, and every object is one
    instance."""
    points, frames, mask_ids, what, surfaces = table_and_cup_scene(np.random.default_rng(4), book=True)
    count = two_phase(points, frames, mask_ids, None, k=2)
    assert set(count[what == "book"]) & set(count[what == "table"])  # a book mask in the table's instance
    ids = two_phase(points, frames, mask_ids, surfaces, k=2, tree_votes=True)
    per = {w: set(ids[what == w]) for w in ("table", "cup", "book")}
    assert all(len(v) == 1 for v in per.values()), per
    assert len(set.union(*per.values())) == 3


def test_vote_needs_mask_ids():
    points, frames, mask_ids, _, surfaces = table_and_cup_scene(np.random.default_rng(3), views=3)
    groups = np.zeros(len(points), dtype=np.int64)
    with pytest.raises(ValueError, match="mask_ids"):
        rejoin_within_groups(points, groups, np.arange(1, len(points) + 1), V, TAU_D, frames=frames,
                             separating_views=2, surfaces=surfaces)
    # off (separating_views 0): surfaces change nothing
    ids = np.arange(1, len(points) + 1)
    np.testing.assert_array_equal(
        rejoin_within_groups(points, groups, ids, V, TAU_D, mask_ids=mask_ids, surfaces=surfaces),
        rejoin_within_groups(points, groups, ids, V, TAU_D))
    assert isinstance(next(iter(surfaces.values())), ViewSurface)


def test_points_surface_is_the_z_buffer_that_view_surface_keeps_of_a_rendered_view():
    # Labelled 3D points straight into a view (a benchmark's views were never rendered) must give the surface that
    # phase 2 keeps of the same points rendered there: per pixel the nearest point's distance and mask ID.
    rng = np.random.default_rng(3)
    table = np.column_stack([rng.uniform(0, 1, (40000, 2)), np.full(40000, 0.7)])
    box = np.column_stack([rng.uniform(0.4, 0.6, (8000, 2)), np.full(8000, 0.9)])  # hides the table below it
    behind = np.array([[0.5, 0.5, 3.0]])  # above the camera's eye: behind it, dropped
    c2w = look_at((0.5, -0.6, 1.6))
    pts, ids, seen = splat(c2w, [(table, 1), (box, 2)])
    rendered = view_surface(c2w, INTRINSICS, pts, ids, seen, cell=1)
    drawn = points_surface(c2w, INTRINSICS, np.concatenate([table, box, behind]),
                           np.concatenate([np.full(len(table), 1), np.full(len(box), 2), [3]]), H, W)
    assert drawn.intrinsics == rendered.intrinsics
    np.testing.assert_array_equal(np.isnan(drawn.distance), np.isnan(rendered.distance))
    np.testing.assert_allclose(drawn.distance, rendered.distance, atol=1e-6, equal_nan=True)
    np.testing.assert_array_equal(drawn.mask_id, rendered.mask_id)
    assert (drawn.mask_id == 2).sum() > 100 and (drawn.mask_id == 1).sum() > 100 and not (drawn.mask_id == 3).any()
