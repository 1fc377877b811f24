"""``cues3d eval-summary`` on hand-made eval.json files: per-scene rows, means over scenes and pooled 3D AP, all
computed by hand here."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cues3d_ns.core import metrics
from cues3d_ns.runs.eval_summary import (
    AP_MATCHES_KEY,
    SummaryError,
    ap_matches,
    find_eval_files,
    pooled_ap,
    summarize,
    to_csv,
    to_markdown,
    write_summary,
)

BIN = Path(sys.executable).parent

SCENE_A = {
    "step": 7, "config": "/runs/sceneA/config.yml", "gt": "/data/sceneA/gt",
    "2d": {"frames": 2, "pq": 0.5, "miou": 0.4},
    "3d": {"points": 100, "ap": 0.2, "ap50": 0.6, "ap25": 0.8,
           "per_class": {"chair": {"ap": 0.2, "ap50": 0.5}, "table": {"ap": 0.4, "ap50": 0.9}}},
    "grouping": {"ari_before": 0.1, "ari_after": 0.3},
}
SCENE_B = {
    "step": 7, "config": "/runs/sceneB/config.yml", "gt": "/data/sceneB/gt",
    "2d": {"frames": 4, "pq": 0.7, "miou": 0.6, "note": "text is not a metric"},
    "3d": {"points": 300, "ap": 0.4, "ap50": 0.8, "ap25": 1.0, "per_class": {"chair": {"ap": 0.4, "ap50": 0.7}}},
    # a row a newer `cues3d eval` writes (protocol-named, nested): appears with no change to eval-summary
    "3d_sensor-depth": {"ap": 0.3, "superpoints": {"ap": 0.45}},
    "grouping": {"ari_before": 0.3, "ari_after": 0.5},
}


def _write(root: Path, name: str, data: dict) -> Path:
    path = root / name / "cues3d" / "run" / "eval.json"
    path.parent.mkdir(parents=True)
    path.write_text(json.dumps(data))
    return path


@pytest.fixture
def two_scenes(tmp_path):
    return [_write(tmp_path, "sceneA", SCENE_A), _write(tmp_path, "sceneB", SCENE_B)]


def test_means_over_scenes_by_hand(two_scenes):
    s = summarize(two_scenes)
    assert s.scenes == ["sceneA", "sceneB"]  # the scene folder above gt/
    assert s.mean["2d.pq"] == pytest.approx(0.6)
    assert s.mean["2d.miou"] == pytest.approx(0.5)
    assert s.mean["2d.frames"] == pytest.approx(3.0)
    assert s.mean["3d.ap"] == pytest.approx(0.3) and s.mean["3d.ap50"] == pytest.approx(0.7)
    assert s.mean["3d.ap25"] == pytest.approx(0.9) and s.mean["3d.points"] == pytest.approx(200)
    assert s.mean["grouping.ari_after"] == pytest.approx(0.4)
    # only scene B has the new protocol row: its mean is B's value, over 1 scene
    assert s.mean["3d_sensor-depth.ap"] == pytest.approx(0.3) and s.count["3d_sensor-depth.ap"] == 1
    assert s.mean["3d_sensor-depth.superpoints.ap"] == pytest.approx(0.45)
    # per class: chair in both (0.2, 0.4), table in A only
    assert s.mean["3d.per_class.chair.ap"] == pytest.approx(0.3) and s.mean["3d.per_class.table.ap"] == pytest.approx(0.4)
    assert "step" not in str(list(s.mean)) and "2d.note" not in s.mean  # metadata and text are not metrics
    assert not s.pooled and any("mean of per-scene values" in n for n in s.notes)


def test_markdown_tables(two_scenes):
    md = to_markdown(summarize(two_scenes))
    assert "## 2d" in md and "## 3d_sensor-depth.superpoints" in md and "## 3d.per_class" in md
    assert "| scene | frames | pq | miou |" in md
    assert "| sceneA | 2 | 50.0 | 40.0 |" in md
    assert "| **mean** | 3 | 60.0 | 50.0 |" in md
    assert "| **mean** | 200 | 30.0 | 70.0 | 90.0 |" in md  # 3d: points, ap, ap50, ap25
    assert "| chair | 30.0 | 60.0 | 2 |" in md and "| table | 40.0 | 90.0 | 1 |" in md  # class rows: mean, #scenes
    assert "| sceneA |  |" in md.split("## 3d_sensor-depth\n")[1]  # scene A has no such row: empty cell
    assert "mean of per-scene values" in md
    assert "(ap: mean over the 1 of 2 scenes that have it)" in md


def test_csv_rows(two_scenes, tmp_path):
    summary = write_summary(two_scenes, tmp_path / "out")
    rows = list(csv.DictReader((tmp_path / "out" / "summary.csv").read_text().splitlines()))
    assert [r["scene"] for r in rows] == ["sceneA", "sceneB", "mean"]
    assert float(rows[2]["3d.ap"]) == pytest.approx(0.3) and rows[0]["3d_sensor-depth.ap"] == ""
    assert float(rows[1]["3d.per_class.chair.ap50"]) == 0.7
    assert (tmp_path / "out" / "summary.md").read_text() == to_markdown(summary)


def _ap_scene(gt_labels, masks, scores):
    return {"gt_labels": np.asarray(gt_labels), "pred_masks": [np.asarray(m, bool) for m in masks],
            "pred_scores": np.asarray(scores, float)}


def test_pooled_ap_is_not_the_mean_by_hand(tmp_path):
    """Scene 1: one object found exactly (score 0.9): AP 1. Scene 2: two objects, one prediction (score 0.95)
    overlapping both with IoU 0.14 / 0.18 (a false positive at every threshold): AP 0. Mean 0.5.
    Pooled: sorted by score, FP (0.95) then TP (0.9), 3 GT: (P, R) = (0.5, 1/3) at >= 0.9, the benchmark's
    step rule gives AP = 0.5 * (1/3 - 0) / 2 + 0.5 * (1/3 - 0) / 2 ... = 1/12 at every threshold."""
    s1 = _ap_scene(np.r_[np.full(200, 5001), np.full(100, 0)], [np.r_[np.ones(200), np.zeros(100)]], [0.9])
    g2 = np.r_[np.full(200, 5001), np.full(800, 5002)]
    p2 = np.zeros(1000)
    p2[0:50] = 1
    p2[200:350] = 1
    s2 = _ap_scene(g2, [p2], [0.95])
    files = []
    for name, sc, ap in (("s1", s1, 1.0), ("s2", s2, 0.0)):
        single = metrics.scannet_instance_ap(sc["gt_labels"], sc["pred_masks"], sc["pred_scores"], valid_class_ids=[5])
        assert single["ap"] == pytest.approx(ap)
        m = ap_matches(sc["gt_labels"], sc["pred_masks"], sc["pred_scores"], valid_class_ids=[5])
        ev = {"gt": f"/data/{name}/gt", "3d": {"ap": single["ap"], "ap50": single["ap50"], "ap25": single["ap25"],
                                             AP_MATCHES_KEY: m}}
        files.append(_write(tmp_path, name, json.loads(json.dumps(ev))))  # through JSON, as eval.json would be
    s = summarize(files)
    assert s.mean["3d.ap"] == pytest.approx(0.5)
    for k in ("ap", "ap50", "ap25"):
        assert s.pooled[f"3d.{k}"] == pytest.approx(1 / 12)
    # the same as the benchmark port pooling the raw scenes
    ref = metrics.scannet_instance_ap_scenes([s1, s2], valid_class_ids=[5])
    assert s.pooled["3d.ap"] == pytest.approx(ref["ap"]) and s.pooled["3d.ap25"] == pytest.approx(ref["ap25"])
    md = to_markdown(s)
    assert "| **pooled** | 8.3 | 8.3 | 8.3 |" in md and "| **mean** | 50.0 | 50.0 | 50.0 |" in md
    assert "ScanNet benchmark" in md and "mean of per-scene values" not in md
    assert "ap_matches" not in to_csv(s).splitlines()[0]  # matches are input to pooling, not a column


def test_pooled_matches_random_scenes_like_the_benchmark_port():
    rng = np.random.default_rng(3)
    scenes = []
    for _ in range(3):
        gt = rng.integers(1, 6, 4000) * 1000 + rng.integers(1, 4, 4000)  # 15 objects of ~270 points, class 5 void
        gt[rng.random(4000) < 0.1] = 0
        masks = [rng.random(4000) < 0.05 + 0.1 * rng.random() for _ in range(12)]  # clutter
        for g in np.unique(gt)[1:10]:  # found objects, with some points missed and some extra
            masks.append(((gt == g) & (rng.random(4000) < rng.uniform(0.4, 1.0))) | (rng.random(4000) < 0.02))
        scenes.append(_ap_scene(gt, masks, rng.random(len(masks))))
    valid = [1, 2, 3, 4]
    got = pooled_ap([json.loads(json.dumps(ap_matches(s["gt_labels"], s["pred_masks"], s["pred_scores"], valid)))
                     for s in scenes])
    ref = metrics.scannet_instance_ap_scenes(scenes, valid_class_ids=valid)
    for k in ("ap", "ap50", "ap25"):
        assert got[k] == pytest.approx(ref[k], abs=1e-12)
    assert 0.01 < ref["ap"] < 0.95 and ref["ap25"] > ref["ap50"] > ref["ap"]  # a case that tests something


def test_inputs_and_errors(two_scenes, tmp_path):
    assert find_eval_files([tmp_path]) == [p.resolve() for p in two_scenes]  # a batch-like folder
    cfg = two_scenes[0].parent / "config.yml"
    cfg.write_text("x")
    assert find_eval_files([cfg, two_scenes[0].parent]) == [two_scenes[0].resolve()]  # config.yml, run folder, deduped
    with pytest.raises(SummaryError, match="nowhere: not found"):
        find_eval_files([tmp_path / "nowhere"])
    (tmp_path / "empty").mkdir()
    with pytest.raises(SummaryError, match="empty: no eval.json"):
        find_eval_files([tmp_path / "empty"])
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(SummaryError, match="bad.json: cannot read as JSON"):
        summarize([bad])


def test_keys_with_dots_and_class_names(tmp_path):
    """Per-class entries keyed by class id carry their name; threshold keys like "0.5" hold a dot."""
    a = {"gt": "/d/a/gt", "3d": {"per_threshold": {"0.5": 0.4, "0.25": 0.8},
                                 "per_class": {"5": {"name": "chair", "ap": 0.2}, "7": {"name": "table", "ap": 0.6}}}}
    b = {"gt": "/d/b/gt", "3d": {"per_threshold": {"0.5": 0.6, "0.25": 1.0}, "per_class": {"5": {"name": "chair", "ap": 0.4}}}}
    s = summarize([_write(tmp_path, "a", a), _write(tmp_path, "b", b)])
    assert s.mean["3d.per_threshold.0.5"] == pytest.approx(0.5) and s.mean["3d.per_threshold.0.25"] == pytest.approx(0.9)
    md = to_markdown(s)
    assert "## 3d.per_threshold" in md and "| scene | 0.5 | 0.25 |" in md and "| **mean** | 50.0 | 90.0 |" in md
    assert "| 5 chair | 30.0 | 2 |" in md and "| 7 table | 60.0 | 1 |" in md


def test_two_runs_of_one_scene_are_told_apart(tmp_path):
    a = _write(tmp_path / "cues3d", "sceneA", SCENE_A)
    b = _write(tmp_path / "ablation", "sceneA", SCENE_A)
    assert summarize([a, b]).scenes == ["cues3d/sceneA/cues3d/run", "ablation/sceneA/cues3d/run"]


def test_cli(two_scenes, tmp_path):
    proc = subprocess.run([str(BIN / "cues3d"), "eval-summary", str(tmp_path), "--output", str(tmp_path / "t.md")],
                          capture_output=True, text=True, env={"COLUMNS": "200", "PATH": str(BIN)})
    assert proc.returncode == 0, proc.stderr
    assert "mean" in proc.stdout and (tmp_path / "t.csv").is_file()
    assert "| **mean** | 3 | 60.0 | 50.0 |" in (tmp_path / "t.md").read_text()
    proc = subprocess.run([str(BIN / "cues3d"), "eval-summary", str(tmp_path / "nope")], capture_output=True, text=True)
    assert proc.returncode != 0 and "nope: not found" in proc.stderr and "Traceback" not in proc.stderr
