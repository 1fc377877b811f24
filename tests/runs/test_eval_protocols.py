"""The 3D protocols of `cues3d eval` (sensor-depth back-projection, fill, superpoint rows), per-class AP, PQ void
handling, and evaluation from label maps alone (perfect predictions on a synth scene)."""

import json
import math
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from cues3d_ns.io.label_io import LabelDataError
from cues3d_ns.runs import evaluate as ev

CLASSES = [{"id": 0, "name": "unlabeled", "stuff": False}, {"id": 1, "name": "wall", "stuff": True},
           {"id": 5, "name": "chair", "stuff": False}, {"id": 6, "name": "table", "stuff": False}]


# ------------------------------------------------------------------ back-projection
def test_backprojection_uses_depth_intrinsics_pixel_centres_and_pose():
    # Camera at (1, 2, 3), identity rotation (looks along -z). 2x2 depth at 4 m, f = 2, principal point (1, 1):
    # pixel (row 0, col 0) centre is (0.5, 0.5) -> x = (0.5 - 1) / 2 * 4 = -1, y_cv = -1 -> y_gl = +1.
    c2w = np.eye(4)
    c2w[:3, 3] = [1, 2, 3]
    depth = np.full((2, 2), 4.0, np.float32)
    depth[1, 1] = 0.0  # invalid
    inst = np.array([[7, 8, 9, 10], [11, 12, 13, 14], [15, 16, 17, 18], [19, 20, 21, 22]])  # colour camera: 4x4
    fr = ev.SensorFrame("f", inst, depth, c2w, (4.0, 4.0, 2.0, 2.0), (2.0, 2.0, 1.0, 1.0))
    world, labels, conf = ev.backproject_labels(fr)
    np.testing.assert_allclose(world[0], [1 - 1, 2 + 1, 3 - 4])
    assert len(world) == 3
    # the colour camera sees depth pixel (0, 0) at u = 4 * (-1 / 4) + 2 = 1 -> (row 1, col 1) of its 4x4 map
    assert labels.tolist() == [12, 14, 20] and conf.tolist() == [1, 1, 1]


def test_votes_argmax_radius_and_confidence():
    # Two vertices; depth pixels land exactly on them (camera at the origin looking down -z, f = 1, 1 px images).
    points = np.array([[0.0, 0.0, -1.0], [0.0, 0.0, -3.0], [5.0, 5.0, 5.0]])

    def frame(z, label, conf=None):
        return ev.SensorFrame("f", np.array([[label]]), np.array([[z]], np.float32), np.eye(4), (1, 1, 0.5, 0.5),
                              (1, 1, 0.5, 0.5), None if conf is None else np.array([[conf]], np.float32))

    frames = [frame(1.0, 4), frame(1.0, 4), frame(1.0, 2), frame(3.02, 0), frame(3.0, 0), frame(3.0, 6), frame(2.0, 9)]
    res = ev.sensor_depth_labels(points, frames, match_radius=0.05, fill=False)
    # vertex 0: 4 wins 2:1 (share 2/3); vertex 1: label 0 wins 2:1 (0 votes too) -> unlabelled; the pixel at 2 m
    # is 1 m from both: no vote; vertex 2 is never reached
    assert res["instance"].tolist() == [4, 0, 0] and res["votes"].tolist() == [3, 3, 0]
    assert res["confidence"][0] == pytest.approx(2 / 3) and res["projected"].tolist() == [True, False, False]
    # with rendered confidences the score is their mean over the winning votes
    res = ev.sensor_depth_labels(points, [frame(1.0, 4, 0.9), frame(1.0, 4, 0.5), frame(1.0, 2, 1.0)], fill=False)
    assert res["confidence"][0] == pytest.approx(0.7)
    # the winner's vote share is kept beside the probability (0 where the vertex is not labelled by the votes)
    assert res["share"][0] == pytest.approx(2 / 3) and res["share"][1:].tolist() == [0.0, 0.0]
    # ties go to the smaller label, as np.argmax
    res = ev.sensor_depth_labels(points, [frame(1.0, 9), frame(1.0, 3)], fill=False)
    assert res["instance"][0] == 3


def test_fill_takes_neighbour_majority_until_stable():
    # Points on a line 1 apart; radius 1.5 -> neighbours are i-1, i, i+1.
    x = np.arange(8, dtype=np.float64)
    pts = np.stack([x, 0 * x, 0 * x], 1)
    labels = np.array([5, 5, 0, 0, 0, 0, 7, 7])
    out, rounds = ev.fill_unlabelled(pts, labels, 1.5)
    # point 2 sees {5, 0, 0}: 0 wins (0 counts); points 3, 4 see only 0; point 5 {0, 0, 7}: nothing changes
    assert out.tolist() == labels.tolist() and rounds == 1
    pts = pts[:7]
    labels = np.array([5, 5, 5, 5, 0, 0, 5])
    out, rounds = ev.fill_unlabelled(pts, labels, 2.5)  # neighbours i-2..i+2
    # round 1 (all at once): point 4 sees {5, 5, 0, 0, 5} -> 5; point 5 sees {5, 0, 0, 5} -> tie, 0 (smaller)
    # round 2: point 5 sees {5, 5, 0, 5} -> 5
    assert out.tolist() == [5] * 7 and rounds == 2


# ------------------------------------------------------------------ rows, per-class AP, PQ void
def _toy_3d():
    # 300 points: chair 1 (0..99), chair 2 (100..199), table (200..299); prediction = GT, table called a chair
    gt = np.r_[np.full(100, 5001), np.full(100, 5002), np.full(100, 6003)]
    inst = np.r_[np.full(100, 1), np.full(100, 2), np.full(100, 3)]
    return gt, inst


def test_per_class_rows_have_class_names_and_numbers():
    gt, inst = _toy_3d()
    rows = ev.protocol_rows(gt, "sensor-depth", inst, np.full(300, 0.9), inst > 0, CLASSES, {1: 5, 2: 5, 3: 5},
                            superpoints=np.repeat(np.arange(30), 10), per_class=True, extra={"frames": 2})
    assert set(rows) == {"3d_sensor_depth", "3d_sensor_depth_superpoints"}
    row = rows["3d_sensor_depth"]
    assert row["protocol"] == "sensor-depth" and row["superpoints"] is False and row["frames"] == 2
    assert row["ap"] == pytest.approx(1.0)  # class-agnostic: all three match
    per = row["per_class"]
    assert set(per) == {"chair", "table"}
    # chair: 2 TPs + 1 FP (the table predicted as chair, on table points = not void for the chair class)
    # -> precision steps 1, 1, 2/3 at one score: AP = R (1 + P) / 2 = 1 * (1 + 2/3) / 2
    assert per["chair"]["ap"] == pytest.approx(5 / 6) and per["chair"]["class_id"] == 5
    assert per["table"]["ap"] == 0.0  # GT but no table prediction
    assert row["ap_class_mean"] == pytest.approx((5 / 6 + 0) / 2)
    assert rows["3d_sensor_depth_superpoints"]["superpoints"] is True
    # the authors' constant confidence: A, B, C found (score 0.9); D (300 points) split in halves of IoU 0.5 each
    # (score 0.2), two FPs at IoU > 0.5. Constant scores: AP = R (1 + P) / 2 = 3/4 (1 + 3/5) / 2 = 0.6 at 0.50-0.90;
    # real scores rank the FPs last, so every TP is found at precision 1.
    gt2 = np.r_[gt, np.full(300, 5004)]
    inst2 = np.r_[inst, np.full(150, 4), np.full(150, 5)]
    conf2 = np.r_[np.full(300, 0.9), np.full(300, 0.2)]
    args = (gt2, "sensor-depth", inst2, conf2, inst2 > 0, CLASSES, None, None, False, {})
    const = ev.protocol_rows(*args, constant_confidence=True)["3d_sensor_depth"]
    real = ev.protocol_rows(*args)["3d_sensor_depth"]
    assert const["ap"] == pytest.approx(0.6) and real["ap"] == pytest.approx(0.75)


def test_pq_counts_predicted_void_as_panoptic_lifting_does():
    # GT wall 980 + chair 20; prediction: wall on 989 pixels, class 0 on 11 chair pixels (1.1 %: kept).
    gs = np.r_[np.full(980, 1), np.full(20, 5)]
    gi = np.r_[np.zeros(980, int), np.ones(20, int)]
    ps = np.r_[np.full(989, 1), np.zeros(11, int)]
    z = np.zeros(1000, int)
    row = ev.score_2d([ps], [z], [gs], [gi], CLASSES)  # default: Panoptic Lifting's pred_void_is_class
    assert row["pq"] == pytest.approx((980 / 989 + 0 + 0) / 3) and row["pq_pred_void_is_class"] is True
    row = ev.score_2d([ps], [z], [gs], [gi], CLASSES, pred_void_is_class=False)
    assert row["pq"] == pytest.approx((980 / 989 + 0) / 2)


# ------------------------------------------------------------------ files
def test_depth_formats_and_missing_depth(tmp_path):
    gt = tmp_path / "gt"
    (gt / "depth").mkdir(parents=True)
    cv2.imwrite(str(gt / "depth" / "a.png"), np.array([[0, 1500]], np.uint16))
    np.save(gt / "depth" / "b.npy", np.array([[np.nan, 1.5]], np.float32))
    assert ev.read_depth(ev.depth_file(gt, "a")).tolist() == [[0.0, 1.5]]
    assert ev.read_depth(ev.depth_file(gt, "b")).tolist() == [[0.0, 1.5]]
    with pytest.raises(LabelDataError, match=r"depth/c\.png: sensor depth of held-out frame c is missing"):
        ev.depth_file(gt, "c")
    cv2.imwrite(str(gt / "depth" / "d.png"), np.zeros((2, 2, 3), np.uint8))
    with pytest.raises(LabelDataError, match="uint16 millimetres"):
        ev.read_depth(gt / "depth" / "d.png")


# ------------------------------------------------------------------ perfect predictions on a synth scene
def _held_out(scene: Path):
    frames = sorted(json.loads((scene / "transforms.json").read_text())["frames"], key=lambda f: f["file_path"])
    n = len(frames)
    train = np.linspace(0, n - 1, math.ceil(n * 0.8), dtype=int)  # nerfstudio's eval_mode=fraction, 0.8
    return [Path(frames[i]["file_path"]).stem for i in np.setdiff1d(np.arange(n), train)]


@pytest.fixture(scope="module")
def synth_scene(tmp_path_factory):
    from cues3d_ns.data.synth import generate_scene

    scene = tmp_path_factory.mktemp("synth") / "scene"
    generate_scene(scene, frames=20, width=80, height=60, progress=False)
    return scene


def _perfect_maps(scene: Path, out: Path) -> Path:
    for sub in ("instance", "semantic"):
        (out / sub).mkdir(parents=True, exist_ok=True)
        for stem in _held_out(scene):
            shutil.copyfile(scene / "gt" / sub / f"{stem}.png", out / sub / f"{stem}.png")
    return out


def _eval(**kw):
    from cues3d_ns.cli import Eval

    return ev.evaluate_run(Eval(**kw))


def test_perfect_maps_score_on_the_projected_vertices(synth_scene, tmp_path):
    """GT instance maps as the held-out renders: AP >= 0.90 on the vertices the projection labels. This checks
    poses, intrinsics, depth units (mm) and pixel centres end to end; the fill and superpoints rows come along."""
    from cues3d_ns.core.superpoints import segment_mesh
    from cues3d_ns.io.superpoints import read_mesh, write_segs_json

    preds = _perfect_maps(synth_scene, tmp_path / "preds")
    xyz, tri = read_mesh(synth_scene / "gt" / "mesh.ply")
    write_segs_json(tmp_path / "segs.json", segment_mesh(xyz, tri), "synth")
    res = _eval(gt=synth_scene / "gt", predictions=preds, protocol=("sensor-depth",), superpoints=tmp_path / "segs.json",
                per_class=True, output=tmp_path / "eval.json")
    row = res["3d_sensor_depth"]
    assert row["frames"] == 4 and row["protocol"] == "sensor-depth"
    assert res["instance_score"] == "vote share"  # label maps carry no rendered probability and no training views
    assert row["ap_subset"] >= 0.90, row
    assert 0.05 < row["points_projected"] / row["points"] < 0.5  # 4 views of 80x60 px: ~10 % of the vertices
    assert row["points_labelled"] == row["points_projected"] + row["points_filled"]
    sp = res["3d_sensor_depth_superpoints"]
    assert sp["points_labelled"] > row["points_labelled"] and sp["ap"] >= row["ap"]
    assert "chair" in row["per_class"] and 0.0 <= row["per_class"]["chair"]["ap"] <= 1.0
    assert res["2d"]["pq"] == pytest.approx(1.0) and res["2d"]["miou"] == pytest.approx(1.0)
    saved = json.loads((tmp_path / "eval.json").read_text())
    assert saved["3d_sensor_depth"]["ap_subset"] == pytest.approx(row["ap_subset"])
    # each 3D row keeps its per-vertex predictions, so a multi-scene summary can pool AP as the benchmark does
    from cues3d_ns.core.metrics import scannet_instance_ap_scenes

    z = np.load(row["predictions_file"])
    scene = {"gt_labels": z["gt_labels"], "pred_masks": [z["instance"] == i for i in z["instance_ids"]],
             "pred_scores": z["instance_scores"]}
    assert scannet_instance_ap_scenes([scene], valid_class_ids=z["valid_class_ids"])["ap"] == pytest.approx(row["ap"])
    from cues3d_ns.runs.eval_summary import pooled_ap

    assert pooled_ap([saved["3d_sensor_depth"]["ap_matches"]])["ap"] == pytest.approx(row["ap"])
    fig = cv2.imread(res["figure"])
    assert fig is not None and fig.shape[0] >= 4 * 100  # a row per held-out frame, 4 tiles wide
    # the rendered protocol needs a run
    with pytest.raises(LabelDataError, match="needs a trained run"):
        _eval(gt=synth_scene / "gt", predictions=preds, protocol=("rendered",))


def _vote_agreement(scene: Path, gt: Path, max_median_distance: float = 0.02) -> float:
    """Fraction of the back-projected pixels (perfect maps) that land on a GT vertex of their own instance."""
    from scipy.spatial import cKDTree

    from cues3d_ns.io.ply import ply_points

    xyz = ply_points(scene / "gt" / "points.ply")
    inst = np.loadtxt(scene / "gt" / "points_labels.txt", dtype=np.int64) % 1000
    frames = ev._frames_from_maps(scene / "gt" / "instance", scene, _held_out(scene))
    tree = cKDTree(xyz)
    agree, dists = [], []
    for sf in ev.sensor_frames(frames, gt, 1.0):
        world, labels, _ = ev.backproject_labels(sf)
        d, idx = tree.query(world)
        dists.append(d)
        agree.append(inst[idx[d < 0.05]] == labels[d < 0.05])
    assert np.median(np.concatenate(dists)) < max_median_distance  # ~1.5 cm: half the 3 cm sample spacing
    return float(np.concatenate(agree).mean())


def test_votes_agree_with_the_gt_vertex_labels(synth_scene):
    """Almost every back-projected pixel lands on a GT vertex of its own instance (a half-pixel or unit error
    would move votes across object borders and off the surfaces)."""
    assert _vote_agreement(synth_scene, synth_scene / "gt") > 0.99  # measured 0.995


def test_depth_camera_with_its_own_intrinsics(synth_scene, tmp_path):
    """ScanNet-style: depth at another resolution than the colour frames, with gt/depth/intrinsics.json."""
    from cues3d_ns.data.synth import build_scene, intrinsics, render_frame

    gt = tmp_path / "gt"
    shutil.copytree(synth_scene / "gt", gt)
    shutil.rmtree(gt / "depth")
    (gt / "depth").mkdir()
    meta = json.loads((synth_scene / "transforms.json").read_text())
    poses = {Path(f["file_path"]).stem: np.asarray(f["transform_matrix"]) for f in meta["frames"]}
    K2 = intrinsics(120, 120, hfov_deg=70.0)  # another camera: square image, other focal length
    scene = build_scene()
    for stem in _held_out(synth_scene):
        depth = render_frame(scene, poses[stem], 120, 120, K2)[3]
        cv2.imwrite(str(gt / "depth" / f"{stem}.png"), np.rint(depth * 1000).astype(np.uint16))
    preds = _perfect_maps(synth_scene, tmp_path / "preds")
    with pytest.raises(LabelDataError, match="intrinsics.json"):  # another aspect ratio and no intrinsics
        _eval(gt=gt, predictions=preds, data=synth_scene, protocol=("sensor-depth",), output=tmp_path / "e.json")
    (gt / "depth" / "intrinsics.json").write_text(json.dumps(K2))
    # 97 % of the votes land on their own instance (99.5 % with the colour camera's depth, see above): the rest are
    # depth pixels next to object borders that fall into a colour pixel of the neighbouring object -- inherent
    # to a second camera at 80x60; a wrong depth camera model would scatter votes across objects.
    assert _vote_agreement(synth_scene, gt) > 0.95
    res = _eval(gt=gt, predictions=preds, data=synth_scene, protocol=("sensor-depth",), output=tmp_path / "e.json")
    assert res["3d_sensor_depth"]["ap_subset"] >= 0.75  # measured 0.81: the border votes cost the small objects


@pytest.mark.parametrize("opacity", [1.0, 0.3])
def test_run_path_converts_cameras_back_to_the_input_frame(synth_scene, tmp_path, opacity):
    """`cues3d eval --load-config` renders the held-out cameras in nerfstudio's normalised frame
    (p_model = s (R p + t)); the sensor-depth protocol must undo that to meet the GT points. A stand-in model that
    renders the GT maps through cameras in a rotated, shifted, scaled frame must score like the maps themselves.
    Held-out renders are scored whole by default (Panoptic Lifting, the authors' cloud_pair.py), so the same
    holds at opacity 0.3; ``held_out_min_accumulation`` 0.5 then leaves every pixel unlabelled."""
    from types import SimpleNamespace

    import torch

    from nerfstudio.cameras.cameras import Cameras

    meta = json.loads((synth_scene / "transforms.json").read_text())
    frames = {Path(f["file_path"]).stem: f for f in meta["frames"]}
    stems = _held_out(synth_scene)
    a = 0.7
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]) @ \
        np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]])
    t, s = np.array([0.3, -1.2, 2.0]), 0.37
    c2w = []
    for stem in stems:
        m = np.asarray(frames[stem]["transform_matrix"])
        c2w.append(np.concatenate([R @ m[:3, :3], (s * (R @ m[:3, 3] + t))[:, None]], 1))
    cams = Cameras(camera_to_worlds=torch.tensor(np.stack(c2w), dtype=torch.float32), fx=meta["fl_x"], fy=meta["fl_y"],
                   cx=meta["cx"], cy=meta["cy"], width=meta["w"], height=meta["h"])

    class StandIn:
        config = SimpleNamespace(num_instances=64)
        semantics = SimpleNamespace(has_classes=False)
        step = 0

        def render_depth_and_instances(self, camera):
            k = int(np.argmin([np.abs(camera.camera_to_worlds[0].numpy() - c).max() for c in c2w]))
            inst = cv2.imread(str(synth_scene / "gt" / "instance" / f"{stems[k]}.png"), cv2.IMREAD_UNCHANGED)
            h, w = inst.shape
            z = torch.zeros(h, w)
            return {"instance_id": torch.from_numpy(inst.astype(np.int32)), "instance_confidence": z + 0.8,
                    "accumulation": z + opacity, "depth": z, "points": torch.zeros(h, w, 3), "rgb": torch.zeros(h, w, 3)}

    outputs = SimpleNamespace(image_filenames=[synth_scene / "images" / f"{st}.png" for st in stems])
    from cues3d_ns.method.state import LabelStore

    pipeline = SimpleNamespace(
        model=StandIn(), config=SimpleNamespace(metres_per_unit=1.0),
        labels=LabelStore(),  # empty, as before phase 2: no view support, so instances are scored by probability
        datamanager=SimpleNamespace(eval_dataset=SimpleNamespace(cameras=cams, _dataparser_outputs=outputs),
                                    train_dataparser_outputs=SimpleNamespace(
                                        dataparser_transform=torch.tensor(np.concatenate([R, t[:, None]], 1)),
                                        dataparser_scale=s),
                                    config=SimpleNamespace(dataparser=SimpleNamespace(data=synth_scene))))
    from cues3d_ns.cli import Eval

    session = SimpleNamespace(pipeline=pipeline, render_cache=None)  # what evaluate_run needs of a RunSession
    res = ev.evaluate_run(Eval(gt=synth_scene / "gt", load_config=tmp_path / "config.yml", protocol=("sensor-depth",),
                               output=tmp_path / "eval.json"), session)
    row = res["3d_sensor_depth"]
    assert row["frames"] == len(stems) and row["ap_subset"] >= 0.90, row
    assert res["instance_score"] == "probability"
    # same vertices as from the maps on disk (the confidences differ: rendered 0.8 vs vote share)
    maps = _eval(gt=synth_scene / "gt", predictions=_perfect_maps(synth_scene, tmp_path / "p"), protocol=("sensor-depth",),
                 output=tmp_path / "maps.json")["3d_sensor_depth"]
    assert (row["points_projected"], row["points_filled"]) == (maps["points_projected"], maps["points_filled"])
    if opacity < 0.5:
        cut = ev.evaluate_run(Eval(gt=synth_scene / "gt", load_config=tmp_path / "config.yml", protocol=("sensor-depth",),
                                   output=tmp_path / "cut.json", held_out_min_accumulation=0.5), session)
        assert cut["3d_sensor_depth"]["points_projected"] == 0


# ------------------------------------------------------------------ small objects: per-class 2D table, recall by size
def test_per_class_and_recall_rows_hand_made():
    """The two issue-17 rows on two tiny frames (numbers as in test_metrics.py, through eval's row builders)."""
    gt_sem = [np.array([[5, 5, 5, 6], [6, 1, 1, 0]])]
    gt_inst = [np.array([[7, 7, 7, 8], [8, 1, 1, 0]])]
    voted = [np.array([[5, 5, 6, 6], [6, 1, 1, 1]])]
    inp = [np.array([[5, 6, 6, 6], [1, 1, 1, 0]])]
    row = ev.score_2d_per_class(voted, gt_sem, CLASSES, inp)
    # chair (3 px): voted TP 2, predicted 2 -> 2/3; input TP 1, predicted 1 -> 1/3
    # table (2 px): voted TP 2, predicted 3 -> 2/3; input TP 1, predicted 3 -> 1/4
    # wall (2 px): voted TP 2, predicted 2 (the pixel on GT 0 is not evaluated) -> 1; input TP 2, predicted 3 -> 2/3
    assert list(row["per_class"]) == ["wall", "chair", "table"] and row["frames"] == 1
    pc = row["per_class"]
    assert [pc[n]["gt_pixels"] for n in pc] == [2, 3, 2]
    assert [pc[n]["iou"] for n in pc] == pytest.approx([1.0, 2 / 3, 2 / 3])
    assert [pc[n]["iou_input"] for n in pc] == pytest.approx([2 / 3, 1 / 3, 1 / 4])
    assert row["miou"] == pytest.approx(7 / 9) and row["miou_input"] == pytest.approx((2 / 3 + 1 / 3 + 1 / 4) / 3)
    # recall: chair 7 (3 px) and table 8 (2 px) are the GT things; prediction 20 covers chair 7's first two pixels,
    # 21 its third pixel and table 8 -> IoU(7, 20) = 2/3 matched; IoU(8, 21) = 2/3 matched only with 21 alone
    pred = [np.array([[20, 20, 21, 21], [21, 3, 3, 3]])]
    rec = ev.score_instance_recall(pred, gt_inst, gt_sem, CLASSES, {7: "chair_1"})
    # 21 has 3 px: 1 on chair 7, 2 on table 8 -> IoU(8, 21) = 2 / (2 + 3 - 2) = 2/3; IoU(7, 20) = 2 / 3
    assert (rec["things"], rec["matched"], rec["recall"]) == (2, 2, 1.0)
    assert (rec["things_lt100"], rec["matched_lt100"], rec["recall_lt100"], rec["things_ge2000"]) == (2, 2, 1.0, 0)
    assert math.isnan(rec["recall_ge500"]) and rec["things_lt500"] == 2
    assert [(d["name"], d["class"], d["mean_area"], d["matched"]) for d in rec["instances"]] == [
        ("chair_1", "chair", 3.0, True), ("8", "table", 2.0, True)]


def test_small_object_rows_on_the_synth_scene(synth_scene, tmp_path, capsys):
    """Perfect maps of the default (tabletop) scene: every class at IoU 1 beside the simulated input maps' IoU, every
    GT thing recalled; then one small thing painted as the table under it: its class loses IoU, its recall is 0."""
    preds = _perfect_maps(synth_scene, tmp_path / "preds")
    res = _eval(gt=synth_scene / "gt", predictions=preds, protocol=("sensor-depth",), figure_frames=0,
                output=tmp_path / "eval.json")
    pc = res["2d_per_class"]
    assert pc["frames"] == 4 and pc["miou"] == pytest.approx(1.0)
    assert sum(r["gt_pixels"] for r in pc["per_class"].values()) == 4 * 80 * 60  # the room is closed: no GT void
    assert all(r["iou"] == pytest.approx(1.0) for r in pc["per_class"].values())
    assert 0.3 < pc["miou_input"] < 0.95  # the simulated segmenter's maps of the same frames (its class confusions)
    assert pc["miou"] == pytest.approx(res["2d"]["miou"])
    small = [n for n in ("cup", "book", "toy", "bottle") if n in pc["per_class"]]
    assert len(small) >= 3
    rec = res["2d_instance_recall"]
    assert rec["recall"] == 1.0 and rec["things"] == rec["matched"] >= 20
    assert rec["things_lt100"] + rec["things_100_500"] + rec["things_500_2000"] + rec["things_ge2000"] == rec["things"]
    assert rec["things_lt500"] + rec["things_ge500"] == rec["things"] and rec["things_lt100"] >= 5
    out = capsys.readouterr().out
    assert "Per-class 2D IoU" in out and "Instance recall by mean pixel area" in out

    # the largest cup of the held-out frames becomes part of the table it stands on, in every held-out frame
    inst = json.loads((synth_scene / "gt" / "instances.json").read_text())
    cls = {o["id"]: o["class_id"] for o in inst}
    table = next(o for o in inst if o["name"] == "table_1")
    cups = [d for d in rec["instances"] if d["class"] == "cup" and d["name"] in ("cup_1", "cup_2")]
    cup = max(cups, key=lambda d: d["mean_area"])
    for stem in _held_out(synth_scene):
        for sub, value in (("instance", table["id"]), ("semantic", table["class_id"])):
            path = preds / sub / f"{stem}.png"
            img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
            gi = cv2.imread(str(synth_scene / "gt" / "instance" / f"{stem}.png"), cv2.IMREAD_UNCHANGED)
            img[gi == cup["id"]] = value
            cv2.imwrite(str(path), img)
    res = _eval(gt=synth_scene / "gt", predictions=preds, protocol=("sensor-depth",), figure_frames=0,
                output=tmp_path / "eval2.json")
    rec2 = res["2d_instance_recall"]
    assert rec2["matched"] == rec["matched"] - 1
    lost = {d["name"]: d for d in rec2["instances"]}[cup["name"]]
    assert not lost["matched"] and lost["iou"] < 0.1  # its best overlap is now the table's prediction
    bucket = "lt100" if cup["mean_area"] < 100 else "100_500"
    assert rec2[f"matched_{bucket}"] == rec[f"matched_{bucket}"] - 1
    pc2 = res["2d_per_class"]["per_class"]
    cup_pixels = pc2["cup"]["gt_pixels"]
    assert pc2["cup"]["iou"] < 1.0 and pc2["table"]["iou"] < 1.0 and pc2["chair"]["iou"] == pytest.approx(1.0)
    assert pc2["cup"]["iou_input"] == pytest.approx(pc["per_class"]["cup"]["iou_input"])  # the input is unchanged
    assert cls[cup["id"]] == pc2["cup"]["class_id"] and cup_pixels == pc["per_class"]["cup"]["gt_pixels"]
    saved = json.loads((tmp_path / "eval2.json").read_text())
    assert saved["2d_instance_recall"]["recall_lt500"] is not None and "instances" in saved["2d_instance_recall"]
