"""benchmarks/phase2_small_objects.py on a hand-made two-view run: masks → GT owners, splits and merges counted."""

import json
from pathlib import Path

import cv2
import numpy as np
from benchmark_scripts import load_benchmark


def _script():
    return load_benchmark("phase2_small_objects")


def _scene(tmp_path: Path) -> Path:
    scene = tmp_path / "scene"
    for d in ("instances", "gt/instance", "gt/semantic"):
        (scene / d).mkdir(parents=True)
    gt = np.ones((4, 6), np.uint16)          # object 1: the wall (stuff, class 3)
    gt[2:, :4] = 6                           # object 6: a table, 8 px (class 1)
    gt[2:, 4:] = 5                           # object 5: a cup, 4 px (class 2)
    sem = np.choose(np.searchsorted([1, 5, 6], gt), [3, 2, 1]).astype(np.uint16)
    masks = np.zeros((4, 6), np.uint16)
    masks[2:, :4] = 40                       # the segmenter's arbitrary IDs: table 40, cup 17, wall 3
    masks[2:, 4:] = 17
    masks[:2] = 3
    for stem in ("frame_a", "frame_b"):
        cv2.imwrite(str(scene / "instances" / f"{stem}.png"), masks)
        cv2.imwrite(str(scene / "gt/instance" / f"{stem}.png"), gt)
        cv2.imwrite(str(scene / "gt/semantic" / f"{stem}.png"), sem)
    (scene / "gt/classes.json").write_text(json.dumps(
        [{"id": 0, "name": "unlabeled"}, {"id": 1, "name": "table"}, {"id": 2, "name": "cup"},
         {"id": 3, "name": "wall", "stuff": True}]))
    (scene / "gt/instances.json").write_text(json.dumps([{"id": 1, "name": "wall_1"}, {"id": 5, "name": "cup_1"},
                                                         {"id": 6, "name": "table_1"}]))
    return scene


def test_small_thing_merged_into_its_table_has_owner_share_one_half(tmp_path):
    scene = _scene(tmp_path)
    run = tmp_path / "run"
    (run / "corrected_instances").mkdir(parents=True)
    for stem in ("frame_a", "frame_b"):
        cv2.imwrite(str(run / "corrected_instances" / f"{stem}.png"), np.zeros((4, 6), np.uint16))
    # Compact IDs as training reads them (largest first): wall 12 px -> 1, table 8 px -> 2, cup 4 px -> 3.
    # Both cup masks were joined into the table's instance 9; the walls are instance 4.
    np.savez(run / "phase2_masks.npz", frame=np.array([0, 0, 0, 1, 1, 1]), mask_id=np.array([1, 2, 3, 1, 2, 3]),
             group_id=np.array([1, 2, 2, 1, 2, 2]), new_id=np.array([4, 9, 9, 4, 9, 9]), area=np.array([12, 8, 4] * 2))
    rows = _script().small_object_rows(run, scene, max_area=6)
    # the wall is stuff and the table (8 px) is not small: only the cup is reported
    assert rows == [{"object": "cup_1", "id": 5, "mean_area": 4.0, "masks": 2, "unlabelled": 0, "groups": 1,
                     "final_ids": 1, "main_share": 1.0, "owner_share": 0.5}]
    rows = _script().small_object_rows(run, scene, max_area=100)
    assert [(r["object"], r["owner_share"]) for r in rows] == [("cup_1", 0.5), ("table_1", 0.5)]
    # phase 2 left the second view's cup mask without a label (ID 0): counted, never the main instance (9: 2 table + 1 cup)
    np.savez(run / "phase2_masks.npz", frame=np.array([0, 0, 0, 1, 1, 1]), mask_id=np.array([1, 2, 3, 1, 2, 3]),
             group_id=np.array([1, 2, 2, 1, 2, 2]), new_id=np.array([4, 9, 9, 4, 9, 0]), area=np.array([12, 8, 4] * 2))
    (cup,) = _script().small_object_rows(run, scene, max_area=6)
    assert (cup["unlabelled"], cup["final_ids"], cup["main_share"], cup["owner_share"]) == (1, 1, 0.5, 0.333)
