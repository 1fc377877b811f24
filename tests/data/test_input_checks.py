"""Every bad input is refused before the first training step, in one line naming the file or frame.

The pure checks are tested alone with hand-made inputs; then each case on a tiny generated scene: through the real
``ns-train cues3d-tiny`` for one case of each stage (raw cameras before nerfstudio parses them, the label maps
after, the checkpoint at resume; asserting one line, no traceback, no step), and through the same pipeline
constructor in-process for the others (nerfstudio's import alone takes ~10 s per subprocess on 2 cores).
"""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from cues3d_ns.data import input_checks
from cues3d_ns.io.label_io import LabelDataError
from cues3d_ns.method.state import LabelStore

BIN = Path(sys.executable).parent
ENV = {**os.environ, "PYTHONWARNINGS": "ignore", "COLUMNS": "200"}
FIRST_TRAIN_STEM = "frame_00000"  # nerfstudio's equal-interval split always trains on the first frame


# ---------------------------------------------------------------------------------------------------- pure checks
def _transforms(tmp_path, **changes):
    meta = {"fl_x": 50.0, "fl_y": 50.0, "cx": 32.0, "cy": 24.0, "w": 64, "h": 48,
            "frames": [{"file_path": f"images/f{i}.png", "transform_matrix": np.eye(4).tolist()} for i in range(3)]}
    for key, value in changes.items():
        if key == "frame1":
            meta["frames"][1].update(value)
        else:
            meta[key] = value
    path = tmp_path / "transforms.json"
    path.write_text(json.dumps(meta))  # json writes NaN / Infinity literals, and nerfstudio would read them
    return path


def test_transforms_cameras_finite_and_positive(tmp_path):
    input_checks.check_transforms_cameras(_transforms(tmp_path))
    pose = np.eye(4)
    pose[0, 3] = np.nan
    with pytest.raises(LabelDataError, match=r"transforms\.json: frame 1 \(images/f1\.png\) transform_matrix is not "
                                             r"finite \(\[0\]\[3\]=nan\)"):
        input_checks.check_transforms_cameras(_transforms(tmp_path, frame1={"transform_matrix": pose.tolist()}))
    with pytest.raises(LabelDataError, match=r"transforms\.json: fl_x is inf, expected a finite number"):
        input_checks.check_transforms_cameras(_transforms(tmp_path, fl_x=float("inf")))
    with pytest.raises(LabelDataError, match=r"frame 1 \(images/f1\.png\) fl_y is -3\.0, expected > 0"):
        input_checks.check_transforms_cameras(_transforms(tmp_path, frame1={"fl_y": -3.0}))
    with pytest.raises(LabelDataError, match=r"frame 1 .* degenerate rotation"):
        input_checks.check_transforms_cameras(_transforms(tmp_path, frame1={"transform_matrix": np.zeros((4, 4)).tolist()}))


def test_parsed_cameras_name_the_frame():
    c2w = np.tile(np.eye(4)[:3], (2, 1, 1))
    ones = np.ones(2)
    input_checks.check_camera_arrays(c2w, ones, ones, ones, ones, ["a.png", "b.png"], "scene")
    c2w[1, 2, 3] = np.inf
    with pytest.raises(LabelDataError, match=r"scene: camera pose of frame 1 \(b\.png\) is not finite"):
        input_checks.check_camera_arrays(c2w, ones, ones, ones, ones, ["a.png", "b.png"], "scene")


def test_mask_coverage_numbers():
    with pytest.raises(LabelDataError, match=r"instances: the instance masks of all 4 training frames are empty"):
        input_checks.check_mask_coverage(0, 10_000, 4, "instances")
    # 50 of 10,000 pixels = 0.50 % < 1 %: a warning, not an error
    assert "only 0.50 % of the training pixels" in input_checks.check_mask_coverage(50, 10_000, 4, "instances")
    assert input_checks.check_mask_coverage(100, 10_000, 4, "instances") is None  # exactly 1 %


def test_scene_extent_warns_outside_room_scale():
    cams = np.array([[0, 0, 0], [3, 4, 0]], float)  # diagonal 5 units
    assert input_checks.check_scene_extent(cams, 1.0, 0.05, 0.075) is None  # 5 m
    assert "span 0.05 m" in input_checks.check_scene_extent(cams, 0.01, 0.05, 0.075)  # centimetre units as metres
    assert "span 5e+03 m" in input_checks.check_scene_extent(cams, 1000.0, 0.05, 0.075)
    assert "--pipeline.metres-per-unit" in input_checks.check_scene_extent(cams[:1], 1.0, 0.05, 0.075)  # one camera


def _semantic_scene(tmp_path, classes="unlabeled\nwall\nchair\n", values=(0, 1, 2)):
    (tmp_path / "semantics").mkdir(exist_ok=True)
    names = [Path(f"images/f{i}.png") for i in range(len(values))]
    for name, v in zip(names, values):
        cv2.imwrite(str(tmp_path / "semantics" / f"{name.stem}.png"), np.full((6, 8), v, np.uint8))
    if classes is not None:
        (tmp_path / "classes.txt").write_text(classes)
    return names, [(6, 8)] * len(values)


def test_semantics_checked_for_every_training_frame(tmp_path):
    names, sizes = _semantic_scene(tmp_path)
    assert input_checks.check_semantics(tmp_path, names, sizes)["classes"] == 3
    cv2.imwrite(str(tmp_path / "semantics" / "f2.png"), np.full((6, 8), 3, np.uint8))
    with pytest.raises(LabelDataError, match=r"f2\.png: semantic map has class index 3 but .*classes\.txt lists only "
                                             r"3 classes \(0\.\.2\)"):
        input_checks.check_semantics(tmp_path, names, sizes)
    (tmp_path / "semantics" / "f2.png").unlink()
    with pytest.raises(LabelDataError, match=r"semantics/f2\.png: semantic map file is missing; 2 other training frames"):
        input_checks.check_semantics(tmp_path, names, sizes)
    (tmp_path / "classes.txt").write_text("wall\nchair\n")
    with pytest.raises(LabelDataError, match=r"classes\.txt: line 0 is 'wall'; it must be 'unlabeled'"):
        input_checks.check_semantics(tmp_path, names, sizes)


def test_semantics_without_classes_is_a_warning_and_none_is_nothing(tmp_path):
    names, sizes = _semantic_scene(tmp_path, classes=None)
    assert "classes.txt: missing, so the 3 semantic maps" in input_checks.check_semantics(tmp_path, names, sizes)["warning"]
    assert input_checks.check_semantics(tmp_path / "elsewhere", names, sizes) is None


def test_phase2_losses_hand_counted():
    maps = [np.array([[1, 1, 2], [0, 3, 3]]), np.array([[1, 0], [0, 0]]), np.zeros((2, 2), int)]
    # frame 0 has masks 1, 2, 3 of which 1 and 3 got points; frame 1's only mask got none; frame 2 has no mask
    losses = input_checks.phase2_losses(maps, [0, 0], {"instances_dropped": 4, "masks_unlabelled": 3},
                                        {"frames_truncated": 1, "masks_dropped": 7})
    assert losses == {"instances_dropped": 4, "masks_without_points": 2, "masks_unlabelled": 3,
                      "frames_without_points": 1, "frames_capped": 1, "masks_dropped_at_read": 7}
    line = input_checks.describe_phase2_losses(losses, 199)
    assert line.startswith("Phase 2 lost: 4 instances beyond U − 1 = 199") and "7 smallest dropped" in line
    assert "3 masks of instances seen in too few views" in line
    assert input_checks.describe_phase2_losses(dict.fromkeys(losses, 0), 199) is None


def test_label_store_refuses_a_checkpoint_for_other_cameras():
    store = LabelStore()
    store.set_maps([np.zeros((4, 6), np.int16), np.zeros((4, 6), np.int16)])
    other = LabelStore()
    other.set_maps([np.zeros((4, 6), np.int16)] * 3)
    with pytest.raises(LabelDataError, match="label maps are for 3 training frames, but the data has 2"):
        store.load_state_dict(other.state_dict())
    other.set_maps([np.zeros((4, 6), np.int16), np.zeros((2, 3), np.int16)])
    with pytest.raises(LabelDataError, match="label map of training frame 1 is 3x2 but its camera is 6x4"):
        store.load_state_dict(other.state_dict())
    viewer = LabelStore()  # built without data (ns-viewer): takes any checkpoint
    viewer.load_state_dict(other.state_dict())
    assert len(viewer) == 2


# ---------------------------------------------------------------------------------------------------- through ns-train
@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    out = tmp_path_factory.mktemp("scene")
    proc = subprocess.run([str(BIN / "cues3d"), "synth", "--output", str(out), "--frames", "12", "--width", "64",
                           "--height", "48"], capture_output=True, text=True, env=ENV, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return out


@pytest.fixture
def broken(scene, tmp_path):
    copy = tmp_path / "scene"
    shutil.copytree(scene, copy)
    return copy


def refused_in_process(data: Path, tmp_path: Path) -> str:
    """Set the pipeline up as ns-train does (same config, same constructor) and return the refusal's message.

    Cheaper than a subprocess (nerfstudio is imported once); ``refused`` proves the same refusals print as one
    line without a traceback from the real command."""
    from cues3d_ns.cli import train_config

    config = train_config(data, tmp_path / "runs", device="cpu")
    with pytest.raises(LabelDataError) as info:
        config.pipeline.setup(device="cpu", test_mode="val")
    return str(info.value)


def refused(data: Path, tmp_path: Path, *extra) -> str:
    """Run ns-train on ``data``; assert it stops during setup, without a traceback; return its output."""
    runs = tmp_path / "runs"
    proc = subprocess.run([str(BIN / "ns-train"), "cues3d-tiny", "--data", str(data), "--output-dir", str(runs),
                           "--machine.device-type", "cpu", "--vis", "tensorboard", *map(str, extra)],
                          capture_output=True, text=True, env=ENV, timeout=300)
    out = proc.stdout + proc.stderr
    assert proc.returncode != 0, out[-3000:]
    assert "Traceback" not in out, out[-3000:]
    assert "Step (% Done)" not in out  # not a single step ran
    assert not list(runs.rglob("*.ckpt"))
    return proc.stderr


def test_missing_semantic_map_refused(broken, tmp_path):
    target = broken / "semantics" / f"{FIRST_TRAIN_STEM}.png"
    target.unlink()
    assert f"cues3d: bad input: {target}: semantic map file is missing" in refused(broken, tmp_path)


def test_rgb_semantic_map_refused(broken, tmp_path):
    target = broken / "semantics" / f"{FIRST_TRAIN_STEM}.png"
    cv2.imwrite(str(target), np.zeros((48, 64, 3), np.uint8))
    assert f"{target}: semantic map has 3 channels (RGB)" in refused_in_process(broken, tmp_path)


def test_semantic_class_id_beyond_the_class_list_refused(broken, tmp_path):
    target = broken / "semantics" / f"{FIRST_TRAIN_STEM}.png"
    num_classes = len((broken / "classes.txt").read_text().split())
    sem = cv2.imread(str(target), cv2.IMREAD_UNCHANGED)
    sem[0, 0] = num_classes  # one pixel, one id too many
    cv2.imwrite(str(target), sem)
    assert (f"{target}: semantic map has class index {num_classes} but {broken / 'classes.txt'} lists only "
            f"{num_classes} classes") in refused_in_process(broken, tmp_path)


def test_class_list_without_unlabeled_first_refused(broken, tmp_path):
    names = (broken / "classes.txt").read_text().splitlines()
    (broken / "classes.txt").write_text("\n".join(names[1:] + ["extra"]) + "\n")  # shifted by one: a classic
    err = refused_in_process(broken, tmp_path)
    assert f"{broken / 'classes.txt'}: line 0 is {names[1]!r}; it must be 'unlabeled'" in err


def test_non_finite_pose_refused_with_its_frame(broken, tmp_path):
    meta = json.loads((broken / "transforms.json").read_text())
    meta["frames"][3]["transform_matrix"][1][3] = float("nan")
    (broken / "transforms.json").write_text(json.dumps(meta, indent=2))
    err = refused(broken, tmp_path)
    assert (f"{broken / 'transforms.json'}: frame 3 ({meta['frames'][3]['file_path']}) transform_matrix is not "
            "finite ([1][3]=nan)") in err


def test_bad_intrinsics_refused(broken, tmp_path):
    meta = json.loads((broken / "transforms.json").read_text())
    meta["fl_y"] = 0.0
    (broken / "transforms.json").write_text(json.dumps(meta, indent=2))
    assert f"{broken / 'transforms.json'}: fl_y is 0.0, expected > 0" in refused_in_process(broken, tmp_path)


def test_all_empty_masks_refused(broken, tmp_path):
    for path in (broken / "instances").glob("*.png"):
        cv2.imwrite(str(path), np.zeros((48, 64), np.uint16))
    assert (f"{broken / 'instances'}: the instance masks of all 10 training frames are empty"
            in refused_in_process(broken, tmp_path))


def test_resume_with_a_label_store_for_other_cameras_refused(scene, tmp_path):
    # A checkpoint trained on another capture (8 frames at 32x24), resumed on this scene (10 frames at 64x48).
    store = LabelStore()
    store.set_maps([np.zeros((24, 32), np.int16)] * 8)
    ckpt_dir = tmp_path / "other_run" / "nerfstudio_models"
    ckpt_dir.mkdir(parents=True)
    ckpt = ckpt_dir / "step-000000005.ckpt"
    torch.save({"step": 5, "pipeline": {f"labels.{k}": v for k, v in store.state_dict().items()},
                "optimizers": {}, "schedulers": {}, "scalers": {}}, ckpt)
    err = refused(scene, tmp_path, "--load-dir", ckpt_dir)
    assert f"{ckpt}: the checkpoint's label maps are for 8 training frames, but the data has 10" in err
