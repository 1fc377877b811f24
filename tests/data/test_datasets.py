"""Dataset converters on tiny fixtures written in each dataset's real on-disk format."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from cues3d_ns.data.convert import DatasetError, convert_replica, convert_scannet, convert_scannetpp
from cues3d_ns.data.convert import common as ds
from cues3d_ns.io.ply import read_ply_vertices, write_ply_points

GL = np.diag([1.0, -1.0, -1.0, 1.0])


def _rot(axis, deg):
    a = np.radians(deg)
    c, s = np.cos(a), np.sin(a)
    x, y, z = np.asarray(axis, float) / np.linalg.norm(axis)
    return np.array([[c + x * x * (1 - c), x * y * (1 - c) - z * s, x * z * (1 - c) + y * s],
                     [y * x * (1 - c) + z * s, c + y * y * (1 - c), y * z * (1 - c) - x * s],
                     [z * x * (1 - c) - y * s, z * y * (1 - c) + x * s, c + z * z * (1 - c)]])


def _pose(R, t):
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = R, t
    return m


def _img(w, h, seed):
    rng = np.random.default_rng(seed)
    return rng.integers(0, 255, size=(h, w, 3), dtype=np.uint8)


def _write_scannet_ply(path: Path, xyz: np.ndarray, rgb: np.ndarray) -> None:
    """ScanNet _vh_clean_2.ply layout: binary LE, x y z float, red green blue alpha uchar, then faces."""
    n = len(xyz)
    v = np.empty(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"),
                           ("blue", "u1"), ("alpha", "u1")])
    v["x"], v["y"], v["z"] = xyz.T
    v["red"], v["green"], v["blue"] = rgb.T
    v["alpha"] = 255
    faces = np.array([(3, 0, 1, 2), (3, 2, 3, 4)], dtype=[("n", "u1"), ("a", "<i4"), ("b", "<i4"), ("c", "<i4")])
    header = ("ply\nformat binary_little_endian 1.0\ncomment VCGLIB generated\n"
              f"element vertex {n}\nproperty float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\nproperty uchar alpha\n"
              f"element face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n")
    path.write_bytes(header.encode() + v.tobytes() + faces.tobytes())


TSV = ("id\traw_category\tcategory\tcount\tnyu40id\teigen13id\tnyu40class\tmpcat40index\tmpcat40\n"
       "1\twall\twall\t8277\t1\t12\twall\t1\twall\n"
       "2\tchair\tchair\t4646\t5\t4\tchair\t3\tchair\n"
       "3\tfloor\tfloor\t2513\t2\t5\tfloor\t2\tfloor\n"
       "22\tbooks\tbook\t1678\t40\t7\totherprop\t39\tobjects\n"
       "5\ttable\ttable\t1170\t7\t10\ttable\t5\ttable\n")

XYZ = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [0, 0, 1], [1, 0, 1], [0, 1, 1], [1, 1, 1]], np.float32)
SEG_INDICES = [10, 10, 11, 11, 12, 12, 13, 14]
# objectId 0 wall (segment 10), 1 chair (11, 13), 2 books (12: nyu40 40, outside scannet20), 3 lamp (14: not in TSV)
GROUPS = [{"id": 0, "objectId": 0, "segments": [10], "label": "wall"},
          {"id": 1, "objectId": 1, "segments": [11, 13], "label": "chair"},
          {"id": 2, "objectId": 2, "segments": [12], "label": "books"},
          {"id": 3, "objectId": 3, "segments": [14], "label": "lamp"}]
K_COLOR = np.array([[50.0, 0, 20.0, 0], [0, 45.0, 15.0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
K_DEPTH = np.array([[19.0, 0, 8.0, 0], [0, 18.0, 6.0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
R0 = _rot([0.3, 1.0, 0.2], 35.0)


@pytest.fixture()
def scannet(tmp_path):
    """tmp/scans/scene0000_00 (SensReader export + label zips + scan files), TSV two folders up."""
    scene = tmp_path / "scans" / "scene0000_00"
    for sub in ("color", "pose", "intrinsic", "label-filt", "instance-filt", "depth"):
        (scene / sub).mkdir(parents=True)
    poses = [_pose(R0, [1.0, 2.0, 3.0]), None, _pose(np.eye(3), [0.5, 0.0, 1.0])]
    sem = np.zeros((15, 20), np.uint16)
    sem[:, :8], sem[:, 8:14], sem[:, 14:] = 1, 2, 22  # wall | chair | books (TSV ids)
    inst = np.zeros((15, 20), np.uint8)
    inst[:, :8], inst[:, 8:14], inst[:, 14:] = 1, 2, 3  # objectId + 1
    for i in range(3):
        cv2.imwrite(str(scene / "color" / f"{i}.jpg"), _img(40, 30, i))
        if poses[i] is None:
            (scene / "pose" / f"{i}.txt").write_text("\n".join(["-inf -inf -inf -inf"] * 4) + "\n")
        else:
            np.savetxt(scene / "pose" / f"{i}.txt", poses[i])
        cv2.imwrite(str(scene / "label-filt" / f"{i}.png"), sem)
        cv2.imwrite(str(scene / "instance-filt" / f"{i}.png"), inst)
        cv2.imwrite(str(scene / "depth" / f"{i}.png"), np.full((12, 16), 1000 + i, np.uint16))  # SensReader: mm
    np.savetxt(scene / "intrinsic" / "intrinsic_color.txt", K_COLOR)
    np.savetxt(scene / "intrinsic" / "intrinsic_depth.txt", K_DEPTH)
    rgb = (np.arange(24).reshape(8, 3) * 10).astype(np.uint8)
    _write_scannet_ply(scene / "scene0000_00_vh_clean_2.ply", XYZ, rgb)
    (scene / "scene0000_00_vh_clean_2.0.010000.segs.json").write_text(
        json.dumps({"params": {}, "sceneId": "scene0000_00", "segIndices": SEG_INDICES}))
    (scene / "scene0000_00.aggregation.json").write_text(
        json.dumps({"sceneId": "scannet.scene0000_00", "appId": "Aggregator.v2", "segGroups": GROUPS,
                    "segmentsFile": "scannet.scene0000_00_vh_clean_2.0.010000.segs.json"}))
    (tmp_path / "scannetv2-labels.combined.tsv").write_text(TSV)
    return scene, poses, rgb


def test_scannet_frames_poses_intrinsics_and_labels(scannet, tmp_path):
    scene, poses, rgb = scannet
    dst = tmp_path / "out"
    s = convert_scannet(scene, dst, size=(32, 24), verbose=False)
    meta = json.loads((dst / "transforms.json").read_text())
    assert meta["camera_model"] == "OPENCV"
    assert [f["file_path"] for f in meta["frames"]] == ["images/000000.jpg", "images/000002.jpg"]
    assert s["frames_kept"] == 2 and s["frames_dropped"] == 1
    assert s["dropped"] == [{"frame": "1", "reason": "invalid pose (-inf/nan)"}]
    # intrinsics follow the 40x30 -> 32x24 resize
    assert (meta["w"], meta["h"]) == (32, 24)
    assert meta["fl_x"] == pytest.approx(50 * 32 / 40) and meta["cx"] == pytest.approx(20 * 32 / 40)
    assert meta["fl_y"] == pytest.approx(45 * 24 / 30) and meta["cy"] == pytest.approx(15 * 24 / 30)
    assert all(meta[k] == 0.0 for k in ("k1", "k2", "p1", "p2"))
    # OpenCV -> OpenGL: columns 1, 2 flip, the viewing direction (+z_cv) is -z_gl, position unchanged
    T0 = np.array(meta["frames"][0]["transform_matrix"])
    np.testing.assert_allclose(T0[:3, 2], -R0[:, 2], atol=1e-12)
    np.testing.assert_allclose(T0[:3, 1], -R0[:, 1], atol=1e-12)
    np.testing.assert_allclose(T0[:3, 0], R0[:, 0], atol=1e-12)
    np.testing.assert_allclose(T0[:3, 3], [1, 2, 3])
    T2 = np.array(meta["frames"][1]["transform_matrix"])  # identity camera looks along world +z
    np.testing.assert_allclose(-T2[:3, 2], [0, 0, 1], atol=1e-12)
    img = cv2.imread(str(dst / "images" / "000000.jpg"))
    assert img.shape == (24, 32, 3)
    assert "instance_file_path" not in meta["frames"][0]

    # classes: scannet20, contiguous ids in classes.txt order, wall/floor are stuff
    names = (dst / "classes.txt").read_text().splitlines()
    assert names[0] == "unlabeled" and names[1:] == list(ds.SCANNET20_NAMES)
    classes = json.loads((dst / "gt" / "classes.json").read_text())
    assert [c["name"] for c in classes if c["stuff"]] == ["wall", "floor"]
    # each class keeps its benchmark id (NYU40 for ScanNet v2) for `cues3d export --format scannet`
    assert [c.get("benchmark_id") for c in classes] == [None, *ds.SCANNET20_IDS]
    # sensor depth, as SensReader wrote it (mm, the depth camera's own size), with the depth intrinsics
    assert sorted(p.name for p in (dst / "gt" / "depth").glob("*.png")) == ["000000.png", "000002.png"]
    depth = cv2.imread(str(dst / "gt" / "depth" / "000002.png"), cv2.IMREAD_UNCHANGED)
    assert depth.dtype == np.uint16 and depth.shape == (12, 16) and depth[0, 0] == 1002
    assert json.loads((dst / "gt" / "depth" / "intrinsics.json").read_text()) == \
        {"fl_x": 19.0, "fl_y": 18.0, "cx": 8.0, "cy": 6.0, "w": 16, "h": 12}
    assert s["gt_depth_frames"] == 2
    # vertex labels: class*1000 + objectId+1 with OUR class ids; books (otherprop) and lamp (unmapped) -> 0
    labels = np.loadtxt(dst / "gt" / "points_labels.txt", dtype=np.int64)
    chair = names.index("chair")
    np.testing.assert_array_equal(labels, [1001, 1001, chair * 1000 + 2, chair * 1000 + 2, 0, 0,
                                           chair * 1000 + 2, 0])
    v = read_ply_vertices(dst / "gt" / "points.ply")
    np.testing.assert_allclose(np.stack([v["x"], v["y"], v["z"]], 1), XYZ)
    np.testing.assert_array_equal(np.stack([v["red"], v["green"], v["blue"]], 1), rgb)
    assert s["gt_vertices"] == 8 and s["gt_objects"] == 2
    assert any("lamp" in w for w in s["warnings"])
    objs = {o["object_id"]: o for o in json.loads((dst / "gt" / "instances.json").read_text())}
    assert objs[1]["class"] == "chair" and objs[1]["vertices"] == 3 and objs[2]["class_id"] == 0

    # 2D GT at the output size (label-filt was 20x15): TSV id -> our class, objects outside the set -> 0
    sem = cv2.imread(str(dst / "gt" / "semantic" / "000000.png"), cv2.IMREAD_UNCHANGED)
    inst = cv2.imread(str(dst / "gt" / "instance" / "000000.png"), cv2.IMREAD_UNCHANGED)
    assert sem.shape == (24, 32) and inst.dtype == np.uint16
    assert set(np.unique(sem)) == {0, 1, chair}
    assert set(np.unique(inst)) == {0, 1, 2}
    assert np.all((inst == 0) == (sem == 0))
    assert s["gt_2d_frames"] == 2


def test_scannet_stride_sharpest_default_size_and_rerun(scannet, tmp_path):
    scene, _, _ = scannet
    s = convert_scannet(scene, tmp_path / "s2", stride=2, size=(32, 24), gt=False, verbose=False)
    meta = json.loads((tmp_path / "s2" / "transforms.json").read_text())
    assert [f["file_path"] for f in meta["frames"]] == ["images/000000.jpg", "images/000002.jpg"]
    assert s["frames_dropped"] == 0 and not (tmp_path / "s2" / "classes.txt").exists()
    # window [0, 1] with --sharpest: frame 1 has no valid pose, so frame 0 stays
    s = convert_scannet(scene, tmp_path / "s2", stride=2, sharpest=True, size=(32, 24), gt=False, verbose=False)
    assert s["frames_kept"] == 2
    # the paper's default 640x480 on one frame; re-running into our own output is allowed and cleans old frames
    dst = tmp_path / "s2"
    s = convert_scannet(scene, dst, stride=3, verbose=False)
    meta = json.loads((dst / "transforms.json").read_text())
    assert len(meta["frames"]) == 1 and (meta["w"], meta["h"]) == (640, 480)
    assert meta["fl_x"] == pytest.approx(50 * 16) and meta["fl_y"] == pytest.approx(45 * 16)
    assert cv2.imread(str(dst / "images" / "000000.jpg")).shape == (480, 640, 3)
    assert not (dst / "images" / "000002.jpg").exists()
    assert cv2.imread(str(dst / "gt" / "semantic" / "000000.png"), cv2.IMREAD_UNCHANGED).shape == (480, 640)


def test_scannet_label_options_and_errors(scannet, tmp_path):
    scene, _, _ = scannet
    # ScanNet200 mechanism: the benchmark constants file (parsed, not executed); ids are the TSV's id column
    consts = tmp_path / "scannet200_constants.py"
    consts.write_text("import os\nVALID_CLASS_IDS_200 = (\n1, 2, 5)\nCLASS_LABELS_200 = (\n'wall', 'chair', 'table')\n"
                      "SCANNET_COLOR_MAP_200 = {0: (0., 0., 0.)}\n")
    dst = tmp_path / "s200"
    s = convert_scannet(scene, dst, size=(32, 24), label_set="scannet200", class_list=consts, verbose=False)
    assert (dst / "classes.txt").read_text().splitlines() == ["unlabeled", "wall", "chair", "table"]
    assert [c.get("benchmark_id") for c in json.loads((dst / "gt" / "classes.json").read_text())] == [None, 1, 2, 5]
    labels = np.loadtxt(dst / "gt" / "points_labels.txt", dtype=np.int64)
    np.testing.assert_array_equal(labels, [1001, 1001, 2002, 2002, 0, 0, 2002, 0])
    assert set(np.unique(cv2.imread(str(dst / "gt" / "semantic" / "000000.png"), cv2.IMREAD_UNCHANGED))) == {0, 1, 2}
    assert s["label_set"] == "scannet200" and s["classes"] == 3

    with pytest.raises(DatasetError, match="class-list"):
        convert_scannet(scene, tmp_path / "x", label_set="scannet200", verbose=False)
    (tmp_path / "scannetv2-labels.combined.tsv").rename(tmp_path / "labels.tsv")
    with pytest.raises(DatasetError, match="label-map"):
        convert_scannet(scene, tmp_path / "x", size=(32, 24), verbose=False)
    s = convert_scannet(scene, tmp_path / "x", size=(32, 24), label_map=tmp_path / "labels.tsv", verbose=False)
    assert s["gt_vertices"] == 8
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(FileExistsError):
        convert_scannet(scene, foreign, size=(32, 24), gt=False, verbose=False)
    assert (foreign / "notes.txt").read_text() == "mine"


def test_ply_reader_ascii_binary_big_endian(tmp_path):
    p = tmp_path / "a.ply"
    p.write_text("ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\n"
                 "property uchar red\nproperty uchar green\nproperty uchar blue\nproperty uchar alpha\n"
                 "element face 1\nproperty list uchar int vertex_indices\nend_header\n"
                 "0.5 1 2 10 20 30 255\n-1 0 3.25 1 2 3 255\n3 0 1 1\n")
    v = read_ply_vertices(p)
    np.testing.assert_allclose(v["z"], [2, 3.25])
    np.testing.assert_array_equal(v["green"], [20, 2])
    assert v["red"].dtype == np.uint8
    xyz = np.array([[1, 2, 3], [4, 5, 6.5]], np.float32)
    write_ply_points(tmp_path / "b.ply", xyz, np.array([[1, 2, 3], [4, 5, 6]]))
    v = read_ply_vertices(tmp_path / "b.ply")
    np.testing.assert_allclose(np.stack([v["x"], v["y"], v["z"]], 1), xyz)
    d = np.array([(1.5, -2.0)], dtype=[("x", ">f8"), ("y", ">f8")])
    (tmp_path / "c.ply").write_bytes(b"ply\nformat binary_big_endian 1.0\nelement vertex 1\nproperty double x\n"
                                     b"property double y\nend_header\n" + d.tobytes())
    v = read_ply_vertices(tmp_path / "c.ply")
    assert v["x"][0] == 1.5 and v["y"][0] == -2.0


def _traj_row(m):
    return " ".join(f"{x:.9f}" for x in m.reshape(-1))


def test_replica_nice_slam(tmp_path):
    src = tmp_path / "Replica" / "room0"
    (src / "results").mkdir(parents=True)
    poses = [_pose(_rot([0, 1, 0], 20 * i), [0.1 * i, 0, 0]) for i in range(3)]
    for i in range(3):
        cv2.imwrite(str(src / "results" / f"frame{i:06d}.jpg"), _img(60, 34, i))
        cv2.imwrite(str(src / "results" / f"depth{i:06d}.png"), np.full((34, 60), 1000, np.uint16))
    (src / "traj.txt").write_text("\n".join(_traj_row(m) for m in poses) + "\n")
    # the NICE-SLAM default camera (1200x680) does not match these 60x34 renders
    with pytest.raises(DatasetError, match="intrinsics"):
        convert_replica(src, tmp_path / "x", size=(32, 24), verbose=False)
    dst = tmp_path / "out"
    s = convert_replica(src, dst, size=(32, 24), width=60, height=34, fx=30.0, fy=30.0, cx=29.75, cy=16.75,
                        verbose=False)
    assert s["layout"] == "nice-slam" and s["frames_kept"] == 3
    meta = json.loads((dst / "transforms.json").read_text())
    assert [f["file_path"] for f in meta["frames"]] == [f"images/{i:06d}.jpg" for i in range(3)]
    for f, m in zip(meta["frames"], poses):
        np.testing.assert_allclose(f["transform_matrix"], m @ GL, atol=1e-8)
    assert meta["fl_x"] == pytest.approx(30 * 32 / 60) and meta["fl_y"] == pytest.approx(30 * 24 / 34)
    # --cx/--cy are in NICE-SLAM's pixel-index convention; transforms.json is nerfstudio's (+0.5 px)
    assert meta["cx"] == pytest.approx(30.25 * 32 / 60) and meta["cy"] == pytest.approx(17.25 * 24 / 34)
    assert not (dst / "classes.txt").exists()
    # depth renders: NICE-SLAM's png_depth_scale 6553.5 -> millimetres (1000 / 6553.5 m = 153 mm)
    assert cv2.imread(str(dst / "gt" / "depth" / "000001.png"), cv2.IMREAD_UNCHANGED)[0, 0] == 153
    # NICE-SLAM defaults when the renders are at 1200x680 (checked on the intrinsics only)
    k = ds.scale_intrinsics(600.0, 600.0, 599.5, 339.5, (1200, 680), (640, 480))
    assert k["fl_x"] == pytest.approx(320.0) and k["fl_y"] == pytest.approx(600 * 480 / 680)


def test_replica_semantic_nerf(tmp_path):
    scene = tmp_path / "room_0"
    seq = scene / "Sequence_1"
    for sub in ("rgb", "depth", "semantic_class", "semantic_instance"):
        (seq / sub).mkdir(parents=True)
    poses = [_pose(_rot([1, 0, 0], 7 * i), [0, 0.2 * i, 0]) for i in range(11)]
    (seq / "traj_w_c.txt").write_text("\n".join(_traj_row(m) for m in poses) + "\n")
    sem = np.zeros((24, 32), np.uint8)
    sem[:, 10:20], sem[:, 20:] = 3, 7
    inst = np.zeros((24, 32), np.uint16)
    inst[:, 10:20], inst[:, 20:] = 40, 41
    for i in (0, 1, 2, 10):
        cv2.imwrite(str(seq / "rgb" / f"rgb_{i}.png"), _img(32, 24, i))
        cv2.imwrite(str(seq / "semantic_class" / f"semantic_class_{i}.png"), sem)
        cv2.imwrite(str(seq / "semantic_instance" / f"semantic_instance_{i}.png"), inst)
        cv2.imwrite(str(seq / "depth" / f"depth_{i}.png"), np.full((24, 32), 2000 + i, np.uint16))  # mm
    info = tmp_path / "info_semantic.json"
    info.write_text(json.dumps({"classes": [{"id": 3, "name": "wall"}, {"id": 7, "name": "chair"},
                                            {"id": 9, "name": "lamp"}]}))
    dst = tmp_path / "out"
    s = convert_replica(scene, dst, size=(32, 24), semantic_info=info, verbose=False)
    assert s["layout"] == "semantic-nerf"
    meta = json.loads((dst / "transforms.json").read_text())
    # numeric order (rgb_10 after rgb_2), zero-padded so nerfstudio's name sort keeps it
    assert [f["file_path"] for f in meta["frames"]] == ["images/000000.png", "images/000001.png",
                                                         "images/000002.png", "images/000010.png"]
    np.testing.assert_allclose(meta["frames"][3]["transform_matrix"], poses[10] @ GL, atol=1e-8)
    # hfov 90 at 32x24: fx = fy = 16; Semantic-NeRF's centre (W-1)/2 = 15.5 (pixel-index convention) is 16 in
    # nerfstudio's (pixel i's centre at i + 0.5)
    assert (meta["fl_x"], meta["fl_y"], meta["cx"], meta["cy"]) == pytest.approx((16.0, 16.0, 16.0, 12.0))
    assert (dst / "classes.txt").read_text().splitlines() == ["unlabeled", "wall", "chair"]
    assert [c["stuff"] for c in json.loads((dst / "gt" / "classes.json").read_text())] == [False, True, False]
    assert [c.get("benchmark_id") for c in json.loads((dst / "gt" / "classes.json").read_text())] == [None, 3, 7]
    assert cv2.imread(str(dst / "gt" / "depth" / "000010.png"), cv2.IMREAD_UNCHANGED)[5, 5] == 2010
    assert s["gt_depth_frames"] == 4 and not (dst / "gt" / "depth" / "intrinsics.json").exists()
    out_sem = cv2.imread(str(dst / "gt" / "semantic" / "000010.png"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(out_sem[0, [0, 15, 25]], [0, 1, 2])
    out_inst = cv2.imread(str(dst / "gt" / "instance" / "000010.png"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(out_inst, inst)
    assert s["gt_2d_frames"] == 4
    # stride on the sequence order
    s = convert_replica(seq, tmp_path / "st", size=(32, 24), stride=2, verbose=False)
    assert [f["file_path"] for f in json.loads((tmp_path / "st" / "transforms.json").read_text())["frames"]] == \
        ["images/000000.png", "images/000002.png"]
    with pytest.raises(DatasetError, match="not a Replica"):
        convert_replica(tmp_path, tmp_path / "y", verbose=False)


def test_replica_principal_point_in_nerfstudio_convention(tmp_path):
    """Replica renderers centre their cameras at (W - 1) / 2 with pixel i's centre at i (NICE-SLAM's config:
    cx 599.5 for W 1200); nerfstudio casts rays through u + 0.5, so the centred camera must be written as
    cx = W / 2. Half a pixel off, every ray of the converted scene would miss its pixel by 0.5 px."""
    src = tmp_path / "room0"
    (src / "results").mkdir(parents=True)
    cv2.imwrite(str(src / "results" / "frame000000.jpg"), np.zeros((680, 1200, 3), np.uint8))
    (src / "traj.txt").write_text(_traj_row(np.eye(4)) + "\n")
    convert_replica(src, tmp_path / "nice", size=(640, 480), verbose=False)  # NICE-SLAM's default camera
    meta = json.loads((tmp_path / "nice" / "transforms.json").read_text())
    assert (meta["cx"], meta["cy"]) == pytest.approx((320.0, 240.0))  # (599.5 + 0.5) * 640 / 1200, 340 * 480 / 680

    seq = tmp_path / "office_0" / "Sequence_1"
    (seq / "rgb").mkdir(parents=True)
    cv2.imwrite(str(seq / "rgb" / "rgb_0.png"), _img(40, 30, 0))
    (seq / "traj_w_c.txt").write_text(_traj_row(np.eye(4)) + "\n")
    convert_replica(seq, tmp_path / "snerf", size=(40, 30), verbose=False)
    meta = json.loads((tmp_path / "snerf" / "transforms.json").read_text())
    assert (meta["cx"], meta["cy"]) == pytest.approx((20.0, 15.0))


def _write_scannetpp(root: Path):
    scene = root / "data" / "7b6477cb95"
    (scene / "dslr" / "nerfstudio").mkdir(parents=True)
    (scene / "dslr" / "resized_images").mkdir()
    (scene / "scans").mkdir()
    W, H = 36, 24
    poses = {n: _pose(_rot([0, 0, 1], 10 * i), [i, 0, 1]) for i, n in enumerate(
        ["DSC00001.JPG", "DSC00002.JPG", "DSC00003.JPG", "DSC00004.JPG"])}
    for i, n in enumerate(poses):
        cv2.imwrite(str(scene / "dslr" / "resized_images" / n), _img(W, H, i))
    fr = lambda n, **kw: {"file_path": n, "transform_matrix": poses[n].tolist(), "mask_path": n[:-4] + ".png", **kw}  # noqa
    meta = {"camera_model": "OPENCV_FISHEYE", "fl_x": 20.0, "fl_y": 20.5, "cx": 18.0, "cy": 12.0, "w": W, "h": H,
            "k1": 0.01, "k2": -0.002, "k3": 0.0, "k4": 0.0, "applied_transform": np.eye(4)[:3].tolist(),
            "frames": [fr("DSC00002.JPG", is_bad=False), fr("DSC00001.JPG", is_bad=False),
                       fr("DSC00003.JPG", is_bad=True)],
            "test_frames": [fr("DSC00004.JPG", is_bad=False)]}
    (scene / "dslr" / "nerfstudio" / "transforms.json").write_text(json.dumps(meta))
    # mesh with normals (ignored), segments + annotation
    n = 6
    v = np.zeros(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4"),
                           ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    v["x"] = np.arange(n)
    v["red"] = 200
    header = (f"ply\nformat binary_little_endian 1.0\nelement vertex {n}\nproperty float x\nproperty float y\n"
              "property float z\nproperty float nx\nproperty float ny\nproperty float nz\nproperty uchar red\n"
              "property uchar green\nproperty uchar blue\nelement face 0\nproperty list uchar int vertex_indices\n"
              "end_header\n")
    (scene / "scans" / "mesh_aligned_0.05.ply").write_bytes(header.encode() + v.tobytes())
    (scene / "scans" / "segments.json").write_text(json.dumps({"segIndices": [0, 0, 1, 2, 2, 3]}))
    (scene / "scans" / "segments_anno.json").write_text(json.dumps({"sceneId": "7b6477cb95", "segGroups": [
        {"id": 0, "objectId": 0, "label": "table", "segments": [0]},
        {"id": 1, "objectId": 1, "label": "wall", "segments": [1, 3]},
        {"id": 2, "objectId": 2, "label": "Office Chair", "segments": [2]}]}))
    return scene, poses, meta


def test_scannetpp_dslr(tmp_path):
    scene, poses, src_meta = _write_scannetpp(tmp_path)
    dst = tmp_path / "out"
    s = convert_scannetpp(scene, dst, size=(32, 24), verbose=False)
    meta = json.loads((dst / "transforms.json").read_text())
    assert [f["file_path"] for f in meta["frames"]] == ["images/DSC00001.jpg", "images/DSC00002.jpg",
                                                         "images/DSC00004.jpg"]
    assert s["dropped"] == [{"frame": "DSC00003", "reason": "flagged is_bad"}]
    for f, name in zip(meta["frames"], ["DSC00001.JPG", "DSC00002.JPG", "DSC00004.JPG"]):
        np.testing.assert_allclose(f["transform_matrix"], poses[name])  # nerfstudio poses kept as they are
    assert "applied_transform" not in meta
    assert meta["camera_model"] == "OPENCV" and meta["k1"] == 0.0 and s["undistorted"]
    assert (meta["w"], meta["h"]) == (32, 24)
    assert cv2.imread(str(dst / "images" / "DSC00001.jpg")).shape == (24, 32, 3)
    names = (dst / "classes.txt").read_text().splitlines()
    assert names == ["unlabeled", "Office Chair", "table", "wall"]
    labels = np.loadtxt(dst / "gt" / "points_labels.txt", dtype=np.int64)
    np.testing.assert_array_equal(labels, [2001, 2001, 3002, 1003, 1003, 3002])
    assert s["gt_vertices"] == 6 and s["gt_objects"] == 3

    # keep the fisheye model; a class list restricts the GT; the dslr/ folder itself is accepted as SRC
    classes = tmp_path / "top100_instance.txt"
    classes.write_text("table\noffice chair\n")
    s = convert_scannetpp(scene / "dslr", tmp_path / "fish", size=(32, 24), undistort=False,
                          include_test_frames=False, classes=classes, verbose=False)
    meta = json.loads((tmp_path / "fish" / "transforms.json").read_text())
    assert meta["camera_model"] == "OPENCV_FISHEYE" and meta["k1"] == pytest.approx(0.01)
    assert meta["fl_x"] == pytest.approx(20.0 * 32 / 36) and meta["cy"] == pytest.approx(12.0)
    assert len(meta["frames"]) == 2
    labels = np.loadtxt(tmp_path / "fish" / "gt" / "points_labels.txt", dtype=np.int64)
    np.testing.assert_array_equal(labels, [1001, 1001, 0, 2003, 2003, 0])  # wall not listed
