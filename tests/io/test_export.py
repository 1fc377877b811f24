"""Labelled point output (PLY/NPZ/ScanNet layout), frame round trip, and projection with occlusion."""

from pathlib import Path

import numpy as np
import pytest

from cues3d_ns.core.geometry import (
    LabelVotes,
    camera_intrinsics,
    instance_scores,
    ray_length_per_z,
    to_input_frame,
    to_model_frame,
    view_support,
    visible_pixels,
    voxel_majority,
)
from cues3d_ns.io import export as ex
from cues3d_ns.io.ply import read_ply


def test_ply_roundtrip_with_labels(tmp_path):
    rng = np.random.default_rng(0)
    xyz = rng.normal(size=(50, 3))
    rgb = rng.uniform(size=(50, 3))
    inst = rng.integers(0, 5, 50)
    sem = rng.integers(0, 3, 50)
    ex.write_labelled_points(tmp_path / "a.ply", xyz, rgb, inst, sem)
    v = read_ply(tmp_path / "a.ply")
    assert np.allclose(np.stack([v["x"], v["y"], v["z"]], 1), xyz, atol=1e-6)
    assert np.array_equal(v["instance"], inst) and np.array_equal(v["semantic"], sem)
    assert np.array_equal(v["red"], np.round(rgb[:, 0] * 255).astype(np.uint8))
    open3d = pytest.importorskip("open3d")  # the PLY opens in open3d too (needs libusb, installed by run.sh)
    cloud = open3d.io.read_point_cloud(str(tmp_path / "a.ply"))
    assert len(cloud.points) == 50


def test_read_ascii_ply(tmp_path):
    (tmp_path / "m.ply").write_text(
        "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nelement face 1\n"
        "property list uchar int vertex_indices\nend_header\n0 1 2 10 20 30\n3 4 5 40 50 60\n3 0 1 1\n"
    )
    v = read_ply(tmp_path / "m.ply")
    assert v["x"].tolist() == [0, 3] and v["blue"].tolist() == [30, 60]


def test_npz_has_per_instance_arrays(tmp_path):
    xyz = np.zeros((4, 3))
    ex.write_labelled_points(tmp_path / "a.npz", xyz, np.zeros((4, 3)), np.array([1, 1, 2, 0]), None,
                             np.array([1, 2]), np.array([0.9, 0.4]), np.array([3, 5]), ["unlabeled", "a", "b"])
    z = np.load(tmp_path / "a.npz")
    assert z["instance"].tolist() == [1, 1, 2, 0]
    assert z["instance_ids"].tolist() == [1, 2] and np.allclose(z["instance_scores"], [0.9, 0.4])
    assert z["instance_semantic"].tolist() == [3, 5]


def test_scannet_prediction_layout(tmp_path):
    inst = np.array([1, 1, 2, 0, 2])
    ex.write_scannet_predictions(tmp_path, "scene0000_00", inst, np.array([1, 2]), np.array([0.8, 0.3]), np.array([5, 7]))
    lines = (tmp_path / "scene0000_00.txt").read_text().splitlines()
    assert lines == ["pred_mask/scene0000_00_000.txt 5 0.800000", "pred_mask/scene0000_00_001.txt 7 0.300000"]
    assert np.loadtxt(tmp_path / "pred_mask/scene0000_00_001.txt").tolist() == [0, 0, 1, 0, 1]


def test_points_return_to_input_frame_and_units():
    rng = np.random.default_rng(1)
    angle = 0.7
    r = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
    transform = np.concatenate([r, [[0.3], [-1.2], [2.0]]], 1)
    pts = rng.normal(size=(20, 3)) * 3
    model = to_model_frame(pts, transform, 0.25)
    assert np.allclose(to_input_frame(model, transform, 0.25), pts)
    # distances scale by s: thresholds in metres must be multiplied by the dataparser scale
    assert np.isclose(np.linalg.norm(model[0] - model[1]), 0.25 * np.linalg.norm(pts[0] - pts[1]))


def test_projection_respects_occlusion():
    # Camera at the origin looking along -z (nerfstudio/OpenGL), 5x5 image, f = 5, centre 2.5.
    c2w = np.concatenate([np.eye(3), np.zeros((3, 1))], 1)
    depth = np.full((5, 5), 10.0)
    depth[2, 2] = 2.0  # a surface 2 m away at the centre pixel
    pts = np.array([[0.0, 0.0, -2.0],    # on the surface → seen at (2, 2)
                    [0.0, 0.0, -4.0],    # behind it on the same ray → occluded
                    [0.0, 0.0, 2.0],     # behind the camera
                    [100.0, 0.0, -1.0]])  # outside the image
    idx, rows, cols = visible_pixels(pts, c2w, (5.0, 5.0, 2.5, 2.5), depth, tolerance=0.05)
    assert idx.tolist() == [0] and rows.tolist() == [2] and cols.tolist() == [2]


def test_ray_length_per_z_turns_camera_z_into_distance_along_the_ray():
    # 3x3 image, f = 1, centre at 1.5: the centre pixel's ray is the optical axis; a corner's ends at (±1, ±1, 1)
    k = ray_length_per_z(3, 3, (1.0, 1.0, 1.5, 1.5))
    assert k.shape == (3, 3) and k[1, 1] == 1.0
    assert np.allclose(k[[0, 0, 2, 2], [0, 2, 0, 2]], np.sqrt(3.0)) and np.isclose(k[0, 1], np.sqrt(2.0))


def test_camera_intrinsics_reads_one_cameras_fx_fy_cx_cy_as_floats():
    # nerfstudio's Cameras keep each as a (1, 1) tensor; read by attribute, in the order projections take
    from types import SimpleNamespace

    import torch

    cam = SimpleNamespace(fx=torch.tensor([[100.0]]), fy=torch.tensor([[90.0]]), cx=torch.tensor([[80.0]]),
                          cy=torch.tensor([[60.0]]))
    k = camera_intrinsics(cam)
    assert k == (100.0, 90.0, 80.0, 60.0) and all(type(v) is float for v in k)


def test_label_votes_take_the_majority_of_the_views_that_see_a_point():
    # Camera at the origin looking along -z, 5x5 image, f = 5: point 0 on the centre ray 2 m away, point 1 on the
    # next pixel's ray, point 2 behind point 0's surface (occluded in every view).
    c2w = np.concatenate([np.eye(3), np.zeros((3, 1))], 1)
    k = (5.0, 5.0, 2.5, 2.5)
    pts = np.array([[0.0, 0.0, -2.0], [0.4, 0.0, -2.0], [0.0, 0.0, -3.0]])
    depth = np.full((5, 5), 2.0)
    depth[2, 3] = np.linalg.norm(pts[1])  # distance along the ray, not z
    votes = LabelVotes(len(pts), 8)
    for centre, right, conf in ((3, 5, 0.8), (3, 0, 0.6), (7, 5, 0.2)):
        labels = np.zeros((5, 5), np.int64)
        labels[2, 2], labels[2, 3] = centre, right
        votes.add_view(pts, c2w, k, depth, labels, np.full((5, 5), conf, np.float32), tolerance=0.05)
    res = votes.result()
    # point 0: label 3 twice (0.8, 0.6) against 7 once; point 1: 5 twice, label 0 casts no vote; point 2: unseen
    assert res["instance"].tolist() == [3, 5, 0]
    assert np.allclose(res["confidence"], [0.7, 0.5, 0.0])
    assert res["views"].tolist() == [3, 2, 0]
    assert np.allclose(res["share"], [2 / 3, 1.0, 0.0])  # 2 of 3 views; both views that see point 1


def test_voxel_majority_and_instance_scores():
    pts = np.array([[0.01, 0, 0], [0.02, 0, 0], [0.03, 0, 0], [1.0, 0, 0]])
    mean, lab, (conf,) = voxel_majority(pts, np.array([4, 4, 7, 9]), 0.1, np.array([[0.2], [0.4], [0.6], [1.0]]))
    assert len(mean) == 2 and lab.tolist() == [4, 9] and np.allclose(conf[:, 0], [0.4, 1.0])
    ids, scores = instance_scores(np.array([3, 3, 5, 0]), np.array([0.5, 1.0, 0.2, 0.9]))
    assert ids.tolist() == [3, 5] and np.allclose(scores, [0.75, 0.2])


def test_view_support_counts_the_views_that_hold_an_instance():
    maps = [np.array([[1, 1], [2, 0]]), np.array([[1, 0], [0, 0]]), np.array([[0, 0], [0, 0]]),
            np.array([[1, 9], [3, 3]])]
    # id 1 in three of four views, 2 and 3 in one each, 9 is beyond num_ids (ignored), 0 is never an instance
    assert np.allclose(view_support(maps, 5), [0.0, 0.75, 0.25, 0.25, 0.0])
    assert np.allclose(view_support([], 3), 0.0)


def test_view_support_ranks_a_well_seen_object_above_a_confident_fragment():
    """Session 22's score: the mean probability times the view support. A fragment that one view's mask left
    behind (probability 0.9, 1 of 10 views) ranks below an object held by 8 of 10 views (probability 0.7)."""
    instance = np.array([1, 1, 1, 2, 2, 0])
    confidence = np.array([0.7, 0.6, 0.8, 0.9, 0.9, 1.0])
    support = np.zeros(3)
    support[1], support[2] = 0.8, 0.1
    ids, prob = instance_scores(instance, confidence)
    assert ids.tolist() == [1, 2] and prob[1] > prob[0]  # by probability alone the fragment comes first
    ids, scores = instance_scores(instance, confidence, support=support)
    assert np.allclose(scores, [0.7 * 0.8, 0.9 * 0.1]) and scores[0] > scores[1]
    # the scored-points mask still decides which points enter the mean
    _, part = instance_scores(instance, confidence, np.array([1, 0, 0, 1, 1, 1], bool), support)
    assert np.allclose(part, [0.7 * 0.8, 0.9 * 0.1])
    with pytest.raises(ValueError, match="instance id 2 has no support value"):
        instance_scores(instance, confidence, support=support[:2])


# A copy of the official evaluator's prediction reader (ScanNet BenchmarkScripts/util_3d.py,
# read_instance_prediction_file + load_ids; util.print_error -> raise), to check our files as it reads them.
def _official_read_instance_prediction_file(filename, pred_path):
    import os

    lines = open(filename).read().splitlines()
    instance_info = {}
    abs_pred_path = os.path.abspath(pred_path)
    for line in lines:
        parts = line.split(' ')
        if len(parts) != 3:
            raise AssertionError('invalid instance prediction file. Expected (per line): [rel path prediction] '
                                 '[label id prediction] [confidence prediction]')
        if os.path.isabs(parts[0]):
            raise AssertionError('invalid instance prediction file. First entry in line must be a relative path')
        mask_file = os.path.join(os.path.dirname(filename), parts[0])
        mask_file = os.path.abspath(mask_file)
        if os.path.commonprefix([mask_file, abs_pred_path]) != abs_pred_path:
            raise AssertionError('predicted mask {} in prediction text file {} points outside of prediction path.'
                                 .format(mask_file, filename))
        info = {}
        info["label_id"] = int(float(parts[1]))
        info["conf"] = float(parts[2])
        instance_info[mask_file] = info
    return instance_info


def _official_load_ids(filename):
    ids = open(filename).read().splitlines()
    return np.array(ids, dtype=np.int64)


def test_scannet_export_speaks_the_benchmark_ids(tmp_path):
    """Our class indices (classes.txt order) become NYU40 ids in <scene>.txt, as the official evaluator reads it."""
    import json

    from cues3d_ns.data.convert.common import SCANNET20_IDS, SCANNET20_NAMES

    names = ["unlabeled", *SCANNET20_NAMES]
    classes = [{"id": i, "name": n, "stuff": n in ("wall", "floor")} for i, n in enumerate(names)]
    for c, bid in zip(classes[1:], SCANNET20_IDS):
        c["benchmark_id"] = bid
    (tmp_path / "classes.json").write_text(json.dumps(classes))
    chair, table, desk = names.index("chair"), names.index("table"), names.index("desk")  # ours: 5, 7, 13
    ids, note = ex.benchmark_label_ids(np.array([chair, table, desk, 0]), tmp_path / "classes.json", names)
    assert note is None and ids.tolist() == [5, 7, 14, 0]  # NYU40: chair 5, table 7, desk 14; 0 skipped

    inst = np.array([1, 1, 2, 3, 0, 4])
    pred = tmp_path / "pred"
    summary = ex.write_scannet_predictions(pred, "scene0011_00", inst, np.array([1, 2, 3, 4]),
                                           np.array([0.9, 0.8, 0.7, 0.1]), ids)
    info = _official_read_instance_prediction_file(str(summary), str(pred))
    got = {Path(k).name: v for k, v in info.items()}
    assert [got[f"scene0011_00_{k:03d}.txt"]["label_id"] for k in range(4)] == [5, 7, 14, 0]
    assert got["scene0011_00_000.txt"]["conf"] == pytest.approx(0.9)
    valid = set(SCANNET20_IDS[2:])  # the benchmark's VALID_CLASS_IDS (no wall, floor) keep chair, table, desk
    assert {v["label_id"] for v in info.values()} & valid == {5, 7, 14}
    mask = _official_load_ids(str(pred / "pred_mask" / "scene0011_00_001.txt"))
    assert mask.tolist() == [0, 0, 1, 0, 0, 0]

    # a run trained with another class list is refused; no benchmark ids: our indices, with a note
    with pytest.raises(ValueError, match="class 5 is 'chair' but the run's class 5 is 'sofa'"):
        ex.benchmark_label_ids(np.array([chair]), tmp_path / "classes.json", [*names[:5], "sofa", *names[6:]])
    (tmp_path / "plain.json").write_text(json.dumps([{"id": 0, "name": "unlabeled"}, {"id": 1, "name": "chair"}]))
    ids, note = ex.benchmark_label_ids(np.array([1]), tmp_path / "plain.json")
    assert ids.tolist() == [1] and "no benchmark_id" in note
