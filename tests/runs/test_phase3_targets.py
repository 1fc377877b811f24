"""benchmarks/phase3_targets.py on hand-made maps: a cup whose masks went to the table in one view, and phase 3
rendering it as the table."""

import numpy as np
from benchmark_scripts import load_benchmark


def _script():
    return load_benchmark("phase3_targets")


def _views():
    # GT: a table (object 6) of 8 px with a cup (object 5) of 4 px on it; the rest is wall (object 1, stuff)
    gt = np.ones((4, 6), np.int64)
    gt[2:, :4] = 6
    gt[2:, 4:] = 5
    # view a: the cup has a mask of its own (M̃ ID 3); view b: the segmenter merged it into the table's mask (ID 2)
    target_a = np.where(gt == 6, 2, np.where(gt == 5, 3, 1))
    target_b = np.where(gt == 5, 2, target_a)
    target_b[0, 0] = 0  # one wall pixel without a mask
    # the render: the table's ID on the cup in both views except one cup pixel of view a
    render_a = np.where(gt == 5, 2, target_a)
    render_a[2, 4] = 3
    render_b = np.where(gt == 5, 2, target_a)
    return [(gt, target_a, render_a), (gt, target_b, render_b)]


def test_cup_told_table_in_one_view_and_rendered_as_table():
    mod = _script()
    counts = mod.count_pairs(_views(), num_ids=4)
    rows = mod.target_rows(*counts, things=[5, 6], names={1: "wall_1", 5: "cup_1", 6: "table_1"})
    cup, table = rows  # smallest first
    assert cup == {"object": "cup_1", "pixels": 8, "own_ids": [3], "target_own": 4, "other_id": 2,
                   "other_owner": "table_1", "target_other": 4, "target_none": 0, "rendered_own": 1,
                   "rendered_other": 7, "recall": 0.25}
    # the table owns ID 2 (16 table px against 4 cup px) and renders it everywhere: recall 1, nothing "other"
    assert table["own_ids"] == [2] and table["target_own"] == 16 and table["recall"] == 1.0
    assert table["other_id"] == 0 and table["target_other"] == 0


def test_max_pixels_keeps_the_small_things_only():
    mod = _script()
    counts = mod.count_pairs(_views(), num_ids=4)
    rows = mod.target_rows(*counts, things=[5, 6], names={}, max_pixels=10)
    assert [r["object"] for r in rows] == ["5"]


def test_thing_without_an_instance_of_its_own_has_recall_zero():
    mod = _script()
    gt = np.array([[5, 5, 6, 6]])
    target = np.array([[2, 2, 2, 2]])  # phase 2 put the cup's only mask into the table's instance
    counts = mod.count_pairs([(gt, target, target)], num_ids=3)
    cup = mod.target_rows(*counts, things=[5, 6], names={6: "table_1"})[0]
    # ID 2 is half cup, half table: argmax ties to the smaller object ID, the cup (5), so the cup "owns" it
    assert cup["own_ids"] == [2] and cup["recall"] == 1.0
    target = np.array([[2, 2, 2, 2, 2, 2]])
    gt = np.array([[5, 5, 6, 6, 6, 6]])
    counts = mod.count_pairs([(gt, target, target)], num_ids=3)
    cup = mod.target_rows(*counts, things=[5, 6], names={6: "table_1"})[0]
    assert cup["own_ids"] == [] and cup["recall"] == 0.0
    assert cup["other_id"] == 2 and cup["other_owner"] == "table_1" and cup["target_other"] == 2
