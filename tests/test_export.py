"""Labelled point output (PLY/NPZ/ScanNet layout), frame round trip, and projection with occlusion."""

import numpy as np
import pytest

from cues3d_ns import export as ex
from cues3d_ns.inference import instance_scores, to_input_frame, to_model_frame, visible_pixels, voxel_majority


def test_ply_roundtrip_with_labels(tmp_path):
    rng = np.random.default_rng(0)
    xyz = rng.normal(size=(50, 3))
    rgb = rng.uniform(size=(50, 3))
    inst = rng.integers(0, 5, 50)
    sem = rng.integers(0, 3, 50)
    ex.write_labelled_points(tmp_path / "a.ply", xyz, rgb, inst, sem)
    v = ex.read_ply(tmp_path / "a.ply")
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
    v = ex.read_ply(tmp_path / "m.ply")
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


def test_voxel_majority_and_instance_scores():
    pts = np.array([[0.01, 0, 0], [0.02, 0, 0], [0.03, 0, 0], [1.0, 0, 0]])
    mean, lab, (conf,) = voxel_majority(pts, np.array([4, 4, 7, 9]), 0.1, np.array([[0.2], [0.4], [0.6], [1.0]]))
    assert len(mean) == 2 and lab.tolist() == [4, 9] and np.allclose(conf[:, 0], [0.4, 1.0])
    ids, scores = instance_scores(np.array([3, 3, 5, 0]), np.array([0.5, 1.0, 0.2, 0.9]))
    assert ids.tolist() == [3, 5] and np.allclose(scores, [0.75, 0.2])
