"""End to end on CPU: generated scene → ns-train cues3d-tiny through the phase switch → checkpoint → resume → ns-render.

Runs the real nerfstudio command-line tools in subprocesses, exactly as a user would (a few iterations only).
"""

import gzip
import json
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from benchmark_scripts import BENCHMARKS

from conftest import BIN, ENV
from conftest import run as shared_run

# 8 iterations: phase 1 for steps 0-4, phase 2 before step 5, phase 3 for 5-7; checkpoints every 4 steps.
TRAIN_ARGS = [
    "--machine.device-type", "cpu", "--vis", "tensorboard", "--max-num-iterations", "8",
    "--pipeline.phase-switch-step", "5", "--steps-per-save", "4", "--save-only-latest-checkpoint", "False",
    "--steps-per-eval-batch", "1000",
    "--steps-per-eval-image", "1000", "--pipeline.datamanager.train-num-rays-per-batch", "512",
    # After 5 steps almost nothing is opaque yet; keep every pixel so phase 2 has masks to group.
    "--pipeline.min-accumulation", "0.0",
]


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _stop(proc: subprocess.Popen) -> None:
    """End a background ns-train / ns-viewer (they serve the viewer until killed)."""
    proc.terminate()
    try:
        proc.wait(20)
    except subprocess.TimeoutExpired:
        proc.kill()


def run(cmd, timeout=600, check=True):
    return shared_run(cmd, timeout=timeout, check=check)


@pytest.fixture(scope="module")
def scene(tiny_scene):
    return tiny_scene


@pytest.fixture(scope="module")
def trained(scene, tmp_path_factory):
    runs = tmp_path_factory.mktemp("runs")
    proc = run([BIN / "ns-train", "cues3d-tiny", "--data", scene, "--output-dir", runs, "--timestamp", "first", *TRAIN_ARGS])
    run_dir = next(runs.rglob("first"))
    return run_dir, proc.stdout + proc.stderr


def _view_support_of_written_maps(run_dir):
    """Per instance id (U = 200) the fraction of the run's M̃ PNGs (``corrected_instances/``) that hold it: the
    support cues3d eval / export read from the checkpoint's label store, recomputed from the files."""
    from cues3d_ns.core.geometry import view_support

    maps = [cv2.imread(str(p), cv2.IMREAD_UNCHANGED) for p in sorted((run_dir / "corrected_instances").glob("*.png"))]
    return view_support(maps, 200)


def _checkpoint_steps(run_dir):
    return sorted(int(re.search(r"step-(\d+)", p.name).group(1)) for p in (run_dir / "nerfstudio_models").glob("*.ckpt"))


def test_training_runs_all_three_phases(trained):
    run_dir, log = trained
    assert "Cues3D phase 2 at step 5" in log
    assert _checkpoint_steps(run_dir)[-1] == 7
    summary = (run_dir / "phase2_summary.json").read_text()
    assert '"masks"' in summary
    import json

    stats = json.loads(summary)
    assert stats["masks"] > 0 and stats["instances"] > 0
    # M̃ written for inspection: one 16-bit PNG per training image, IDs within 1..U-1.
    pngs = sorted((run_dir / "corrected_instances").glob("*.png"))
    assert len(pngs) == 10  # 80 % of 12 frames at equal intervals: ceil(9.6) = 10 training frames
    m = cv2.imread(str(pngs[0]), cv2.IMREAD_UNCHANGED)
    assert m.dtype == np.uint16 and m.max() <= 199
    # Phase 2 as a picture: 4 training views, each rendered RGB | M̂ | M̃ side by side (plus 2 px between rows).
    views = cv2.imread(str(run_dir / "phase2_views.png"))
    assert views.shape == (4 * (48 + 2), 3 * 64, 3)
    # ... and in tensorboard with its scalars (grouping scores: the synth scene has GT)
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(run_dir)).Reload()
    assert {"Phase2/instances_before_cap", "Phase2/grouping_ari_after"} <= set(events.Tags()["scalars"])
    assert sum(t.startswith("Phase2/view_") for t in events.Tags()["images"]) == 4


def test_checkpoint_holds_phase_and_corrected_labels(trained):
    run_dir, _ = trained
    # torch >= 2.6 loads with weights_only=True; importing the plugin makes nerfstudio's numpy scalars loadable.
    import cues3d_ns  # noqa: F401

    state = torch.load(run_dir / "nerfstudio_models" / "step-000000007.ckpt", map_location="cpu")
    pipe = state["pipeline"]
    assert int(pipe["labels.phase"]) == 3
    assert int(pipe["labels.num_instances"]) > 0
    assert pipe["labels.labels"].dtype == torch.int16
    assert not any(k.startswith("datamanager._label_store") for k in pipe)  # saved once, by the pipeline
    early = torch.load(run_dir / "nerfstudio_models" / "step-000000004.ckpt", map_location="cpu")["pipeline"]
    assert int(early["labels.phase"]) == 1


def test_resume_after_switch_continues_phase3_and_stops_at_last_step(trained, scene, tmp_path):
    run_dir, _ = trained
    proc = run([BIN / "ns-train", "cues3d-tiny", "--data", scene, "--output-dir", tmp_path, "--timestamp", "resumed",
                *TRAIN_ARGS, "--max-num-iterations", "10", "--load-dir", run_dir / "nerfstudio_models"])
    log = proc.stdout + proc.stderr
    assert "phase 2 at step" not in log  # labels and phase came from the checkpoint
    resumed = next(tmp_path.rglob("resumed"))
    assert _checkpoint_steps(resumed)[-1] == 9  # not 7 + 10 (nerfstudio 1.1.5 overshoots)


def _assert_same_run(a: Path, b: Path) -> None:
    """Bit-identical phase-2 result and final checkpoint (every tensor of the pipeline: weights, label maps)."""
    import cues3d_ns  # noqa: F401

    masks_a, masks_b = np.load(a / "phase2_masks.npz"), np.load(b / "phase2_masks.npz")
    assert masks_a.files == masks_b.files
    for key in masks_a.files:
        assert np.array_equal(masks_a[key], masks_b[key]), key
    final = f"step-{_checkpoint_steps(a)[-1]:09d}.ckpt"
    state_a = torch.load(a / "nerfstudio_models" / final, map_location="cpu")["pipeline"]
    state_b = torch.load(b / "nerfstudio_models" / final, map_location="cpu")["pipeline"]
    assert torch.equal(state_a["labels.labels"], state_b["labels.labels"])
    differ = [k for k, v in state_a.items() if isinstance(v, torch.Tensor) and not torch.equal(v, state_b[k])]
    assert not differ, differ[:5]


def test_same_seed_gives_a_bit_identical_run(trained, scene, tmp_path):
    run_dir, _ = trained
    run([BIN / "ns-train", "cues3d-tiny", "--data", scene, "--output-dir", tmp_path, "--timestamp", "again", *TRAIN_ARGS])
    _assert_same_run(run_dir, next(tmp_path.rglob("again")))


def test_resume_before_switch_runs_phase2_and_matches_the_uninterrupted_run(trained, scene, tmp_path):
    run_dir, _ = trained
    only_early = tmp_path / "ckpt"
    only_early.mkdir()
    shutil.copy(run_dir / "nerfstudio_models" / "step-000000004.ckpt", only_early)
    proc = run([BIN / "ns-train", "cues3d-tiny", "--data", scene, "--output-dir", tmp_path, "--timestamp", "early",
                *TRAIN_ARGS, "--load-dir", only_early])
    assert "Cues3D phase 2 at step 5" in proc.stdout + proc.stderr
    # The RNG states came back from the checkpoint: the same batches, the same phase 2, the same weights.
    _assert_same_run(run_dir, next(tmp_path.rglob("early")))


def test_ns_render_dataset_instance_outputs(trained, tmp_path):
    run_dir, _ = trained
    out = tmp_path / "renders"
    run([BIN / "ns-render", "dataset", "--load-config", run_dir / "config.yml", "--output-path", out, "--split", "test",
         "--rendered-output-names", "instance_rgb", "raw-instance_id", "instance_accumulation"])
    rgb = sorted(out.rglob("instance_rgb/*"))
    raw = sorted(out.rglob("raw-instance_id/*"))
    assert len(rgb) == 2 and len(raw) == 2  # the 2 held-out frames
    image = cv2.imread(str(rgb[0]))
    assert image.shape[:2] == (48, 64)
    with gzip.open(raw[0], "rb") as f:  # ns-render writes raw-* outputs as .npy.gz
        ids = np.load(f)
    assert ids.shape[:2] == (48, 64) and np.allclose(ids, ids.round()) and ids.max() < 200


def test_bad_mask_fails_before_training_with_file_named(scene, tmp_path):
    broken = tmp_path / "broken"
    shutil.copytree(scene, broken)
    target = sorted((broken / "instances").glob("*.png"))[0]
    cv2.imwrite(str(target), np.zeros((48, 64, 3), np.uint8))  # RGB instead of a label map
    proc = run([BIN / "ns-train", "cues3d-tiny", "--data", broken, "--output-dir", tmp_path / "runs", *TRAIN_ARGS],
               check=False, timeout=300)
    assert proc.returncode != 0
    assert f"{target}: instance mask has 3 channels (RGB)" in proc.stderr
    assert "Traceback" not in proc.stderr
    assert not list((tmp_path / "runs").rglob("*.ckpt"))


# ---------------------------------------------------------------------- after training: semantics, outputs, eval
def test_semantic_voting_after_training_is_in_checkpoint(trained, scene):
    run_dir, log = trained
    import json

    table = json.loads((run_dir / "instance_classes.json").read_text())
    assert table and all({"instance", "class", "votes", "confidence"} <= set(row) for row in table)
    import cues3d_ns  # noqa: F401

    state = torch.load(run_dir / "nerfstudio_models" / "step-000000007.ckpt", map_location="cpu")["pipeline"]
    assert state["_model.semantics.class_colors"].shape[0] == len((scene / "classes.txt").read_text().splitlines())
    assert int((state["_model.semantics.instance_class"] > 0).sum()) > 0


def test_training_with_the_viewer_votes_before_serving(scene, tmp_path):
    """With --vis viewer nerfstudio keeps serving the viewer after the last step; voting must happen before
    that, so the viewer shows semantic_rgb and the final checkpoint holds the votes."""
    args = [a for a in TRAIN_ARGS]
    args[args.index("--vis") + 1] = "viewer+tensorboard"
    log_path = tmp_path / "train.log"
    with open(log_path, "w") as log:
        # as users run it: the process does not exit after training, it goes on serving the viewer
        proc = subprocess.Popen([str(a) for a in [BIN / "ns-train", "cues3d-tiny", "--data", scene, "--output-dir",
                                                  tmp_path / "runs", "--timestamp", "viewer", *args,
                                                  "--viewer.websocket-port", _free_port()]],
                                stdout=log, stderr=subprocess.STDOUT, env=ENV)
        try:
            deadline = time.time() + 600
            while "Training Finished" not in log_path.read_text() and proc.poll() is None and time.time() < deadline:
                time.sleep(1)
            assert proc.poll() is None, log_path.read_text()[-3000:]  # still serving the viewer
            text = log_path.read_text()
            assert "Training Finished" in text, text[-3000:]
            assert text.index("Semantic voting:") < text.index("Training Finished")
        finally:
            _stop(proc)
    run_dir = next((tmp_path / "runs").rglob("viewer"))
    assert (run_dir / "instance_classes.json").exists()
    import cues3d_ns  # noqa: F401

    state = torch.load(run_dir / "nerfstudio_models" / "step-000000007.ckpt", map_location="cpu")["pipeline"]
    assert int((state["_model.semantics.instance_class"] > 0).sum()) > 0


def test_disambiguate_cli_on_a_copied_run_reads_the_copy(trained, tmp_path):
    """`cues3d disambiguate` re-runs phase 2 on a checkpoint; on a copied run it reads the copy's checkpoints
    (nerfstudio would read the place recorded at training time), here one that only has step 4."""
    import json

    run_dir, _ = trained
    copy = tmp_path / "moved"
    shutil.copytree(run_dir, copy)
    (copy / "nerfstudio_models" / "step-000000007.ckpt").unlink()
    out = tmp_path / "p2"
    run([BIN / "cues3d", "disambiguate", "--load-config", copy / "config.yml", "--output", out])
    summary = json.loads((out / "phase2_summary.json").read_text())
    assert summary["step"] == 4
    assert summary["masks"] > 0 and 0 < summary["instances"] <= 199
    assert len(list((out / "corrected_instances").glob("*.png"))) == 10  # the 10 training frames
    assert (run_dir / "nerfstudio_models" / "step-000000007.ckpt").exists()  # the original is left as it was


def test_depth_error_benchmark_prints_its_table(trained):
    """The README's `python benchmarks/depth_error.py --load-config RUN/config.yml --every 5 --per-class` on the
    tiny run: one row per 5th training view and a pooled row whose fraction lies between the views' fractions."""
    run_dir, _ = trained
    script = BENCHMARKS / "depth_error.py"
    proc = run([sys.executable, script, "--load-config", run_dir / "config.yml", "--every", "5", "--per-class"])
    rows = [line for line in proc.stdout.splitlines() if re.match(r"\s*frame_\d+ \|", line)]
    assert len(rows) == 2  # views 0 and 5 of the 10 training frames
    pooled = [line for line in proc.stdout.splitlines() if line.strip().startswith("all pixels |")]
    assert len(pooled) == 1
    within = [float(r.split("|")[5].strip(" %")) for r in rows]
    assert min(within) - 1 <= float(pooled[0].split("|")[5].strip(" %")) <= max(within) + 1  # a pixel-weighted mean
    after_pooled = proc.stdout.split(pooled[0], 1)[1]
    assert re.search(r"^\s+wall \|.*\| [12] views$", after_pooled, re.M)  # pooled per-class lines, with their views
    gt_median = float(rows[0].split("|")[1])
    assert 0.5 < gt_median < 10.0  # metres: the generated room, not model units
    assert all(0.0 <= float(r.split("|")[-1]) <= 1.0 for r in rows)  # accumulation
    assert all(float(r.split("|")[-2]) >= float(r.split("|")[3]) for r in rows)  # 90th percentile ≥ median
    assert re.search(r"^\s+wall \|", proc.stdout, re.M)  # per-class lines (the room always shows a wall)


def test_logit_scale_benchmark_prints_its_table(trained):
    """The README's `python benchmarks/logit_scale.py --load-config RUN/config.yml --every 5` on the tiny run: one
    row per 5th training view and a pooled row; the top-2 gap's median is at most its 90th percentile, and the
    largest |logit| bounds both."""
    run_dir, _ = trained
    script = BENCHMARKS / "logit_scale.py"
    proc = run([sys.executable, script, "--load-config", run_dir / "config.yml", "--every", "5"])
    rows = [line.split("|") for line in proc.stdout.splitlines() if re.match(r"\s*(frame_\d+|all pixels) \|", line)]
    assert len(rows) == 3  # views 0 and 5 of the 10 training frames, then all pixels
    for row in rows:
        pixels, largest, median, p90 = int(row[1]), float(row[2]), float(row[3]), float(row[4])
        assert pixels > 0 and 0.0 <= median <= p90 <= 2 * largest + 0.1
        assert 0.0 <= float(row[5].strip(" %")) <= 100.0
    assert int(rows[2][1]) == int(rows[0][1]) + int(rows[1][1])


def test_pose_drift_benchmark_reads_the_checkpoints_camera_optimizer(trained):
    """The README's `python benchmarks/pose_drift.py --load-config RUN/config.yml` on the tiny run: one row per
    quantity over the 10 training cameras, and its mean rotation is that of the last checkpoint's pose_adjustment."""
    run_dir, _ = trained
    proc = run([sys.executable, BENCHMARKS / "pose_drift.py", "--load-config", run_dir / "config.yml"])
    assert "camera optimizer SO3xR3, step 7, 10 training cameras" in proc.stdout
    rows = {line.split("|")[0].strip(): [float(x) for x in line.split("|")[1:]] for line in proc.stdout.splitlines()
            if "|" in line and line.split("|")[1].strip().replace(".", "").isdigit()}
    assert set(rows) == {"rotation (deg)", "rotation x focal (px)", "translation (cm)",
                         "rotation less the common part (deg)", "common rotation (deg)"}
    for name, values in rows.items():
        assert all(v >= 0 for v in values)
        if len(values) == 4:
            mean, median, p90, largest = values
            assert median <= p90 <= largest + 1e-3 and mean <= largest + 1e-3
    ckpt = torch.load(run_dir / "nerfstudio_models" / "step-000000007.ckpt", map_location="cpu", weights_only=False)
    adjustment = next(v for k, v in ckpt["pipeline"].items() if k.endswith("camera_optimizer.pose_adjustment"))
    angle = np.degrees(adjustment[:, 3:].norm(dim=1).numpy())
    assert rows["rotation (deg)"][0] == pytest.approx(angle.mean(), abs=6e-4)  # printed to 3 decimals
    assert rows["rotation (deg)"][3] == pytest.approx(angle.max(), abs=6e-4)


def test_rendered_protocol_benchmark_swaps_labels_and_depth_for_gt(trained, scene, tmp_path):
    """The README's `python benchmarks/rendered_protocol.py --load-config RUN/config.yml --per-object` on the tiny
    run: the four label/depth rows in order, AP <= AP50 <= AP25, a per-object table, and its first row is
    `cues3d eval --protocol rendered` (same projection, same instance score)."""
    run_dir, _ = trained
    script = BENCHMARKS / "rendered_protocol.py"
    proc = run([sys.executable, script, "--load-config", run_dir / "config.yml", "--per-object"])
    rows = [[c.strip() for c in line.split("|")] for line in proc.stdout.splitlines()
            if re.match(r"\s*(run|GT) \|\s*(rendered|GT) \|", line)]
    assert [r[:2] for r in rows] == [["run", "rendered"], ["run", "GT"], ["GT", "rendered"], ["GT", "GT"]]
    for r in rows:
        ap, ap50, ap25 = (float(x) for x in r[4:7])
        assert 0.0 <= ap <= ap50 <= ap25 <= 100.0
        assert 0.0 <= float(r[2].rstrip("%")) <= 100.0
    out = tmp_path / "eval.json"
    run([BIN / "cues3d", "eval", "--load-config", run_dir / "config.yml", "--gt", scene / "gt", "--protocol", "rendered",
         "--figure-frames", "0", "--output", out])
    row = json.loads(out.read_text())["3d"]
    assert [float(x) for x in rows[0][4:7]] == pytest.approx([round(100 * row[k], 1) for k in ("ap", "ap50", "ap25")],
                                                              abs=0.051)
    header = next(line for line in proc.stdout.splitlines() if line.strip().startswith("GT thing |"))
    objects = proc.stdout.split(header, 1)[1].strip().splitlines()
    assert objects and all(len(line.split("|")) == 6 for line in objects)


def test_phase3_targets_benchmark_counts_every_thing_pixel(trained, scene):
    """The README's `python benchmarks/phase3_targets.py --load-config RUN/config.yml` on the tiny run: one row per
    GT thing, smallest first; its own / other / no-target pixels never exceed its pixels and the recall is a share."""
    run_dir, _ = trained
    script = BENCHMARKS / "phase3_targets.py"
    proc = run([sys.executable, script, "--load-config", run_dir / "config.yml"])
    header = next(line for line in proc.stdout.splitlines() if line.strip().startswith("GT thing |"))
    lines = [line.split("|") for line in proc.stdout.split(header, 1)[1].strip().splitlines()]
    assert lines and all(len(cells) == 5 for cells in lines)
    pixels = [int(cells[1]) for cells in lines]
    assert pixels == sorted(pixels) and pixels[0] > 0
    for cells in lines:
        own, other, none = (int(re.match(r"\s*(\d+)", c).group(1)) for c in cells[2].split("/"))
        rendered_own, rendered_other = (int(c) for c in cells[3].split("/"))
        assert own + other + none <= int(cells[1]) and rendered_own + rendered_other <= int(cells[1])
        assert 0.0 <= float(cells[4]) <= 1.0


def test_phase3_targets_benchmark_names_a_gt_class_missing_from_the_class_list(trained, scene, tmp_path):
    """A GT semantic map holding a class the GT class list does not have: the file and the class are named."""
    run_dir, _ = trained
    gt = tmp_path / "gt"
    shutil.copytree(Path(scene) / "gt", gt)
    classes = json.loads((gt / "classes.json").read_text())
    top = max(int(cv2.imread(str(p), cv2.IMREAD_UNCHANGED).max()) for p in (gt / "semantic").glob("*.png"))
    (gt / "classes.json").write_text(json.dumps([c for c in classes if int(c["id"]) < top]))
    proc = run([sys.executable, BENCHMARKS / "phase3_targets.py", "--load-config", run_dir / "config.yml", "--gt", gt],
               check=False)
    assert proc.returncode != 0 and "Traceback" not in proc.stderr
    assert re.search(rf"semantic/\S+\.png: GT class {top} is not in \S*classes\.json", proc.stderr), proc.stderr


def test_instance_scores_benchmark_matches_cues3d_eval(trained, scene, tmp_path):
    """The README's `python benchmarks/instance_scores.py --load-config RUN/config.yml --gt SCENE/gt` on the tiny run:
    one row per score, AP <= AP50 <= AP25, and its `views x prob` row is what `cues3d eval --protocol sensor-depth`
    reports by default (the same projection and score), `prob` is eval's --instance-score probability and `constant`
    its --constant-confidence; eval.json and the export name / carry the score."""
    import json

    run_dir, _ = trained
    script = BENCHMARKS / "instance_scores.py"
    proc = run([sys.executable, script, "--load-config", run_dir / "config.yml", "--gt", scene / "gt"])
    rows = {r[2]: [float(x) for x in r[3:6]] for r in
            ([c.strip() for c in line.split("|")] for line in proc.stdout.splitlines()) if len(r) == 6 and r[1] == "sensor-depth"}
    assert list(rows) == ["views x prob", "prob", "views + prob", "share", "share x prob", "stuff last",
                          "stuff-weighted", "constant"]
    assert all(0.0 <= ap <= ap50 <= ap25 <= 100.0 for ap, ap50, ap25 in rows.values())
    for flag, name, score in (([], "views x prob", "view-support"), (["--instance-score", "probability"], "prob", "probability"),
                              (["--constant-confidence"], "constant", "constant")):
        out = tmp_path / score / "eval.json"  # own folder: the prediction arrays go beside it
        run([BIN / "cues3d", "eval", "--load-config", run_dir / "config.yml", "--gt", scene / "gt", "--protocol",
             "sensor-depth", "--figure-frames", "0", "--output", out, *flag])
        result = json.loads(out.read_text())
        assert result["instance_score"] == score
        row = result["3d_sensor_depth"]
        assert rows[name] == pytest.approx([round(100 * row[k], 1) for k in ("ap", "ap50", "ap25")], abs=0.051)
    # the default eval's saved scores are the mean probability x the view support of the corrected maps
    sup = _view_support_of_written_maps(run_dir)
    arrays = {score: np.load(json.loads((tmp_path / score / "eval.json").read_text())["3d_sensor_depth"]["predictions_file"])
              for score in ("view-support", "probability")}
    with_support, alone = arrays["view-support"], arrays["probability"]
    assert with_support["instance_ids"].tolist() == alone["instance_ids"].tolist()
    assert np.allclose(with_support["instance_scores"], alone["instance_scores"] * sup[alone["instance_ids"]], atol=1e-6)


@pytest.mark.parametrize("script, args", [("rendered_protocol.py", []),
                                          ("phase2_variants.py", ["--gt-depth", "--variants", "paper"])])
def test_benchmarks_refuse_gt_depth_from_another_camera(trained, scene, tmp_path, script, args):
    """rendered_protocol.py and phase2_variants.py --gt-depth compare GT depth and the colour views pixel to pixel:
    depth from a separate depth camera (ScanNet's gt/depth/intrinsics.json) would give wrong GT-depth rows, so each
    stops with one line naming the folder instead."""
    run_dir, _ = trained
    gt = tmp_path / "gt"
    shutil.copytree(scene / "gt", gt)
    (gt / "depth" / "intrinsics.json").write_text(json.dumps({"fl_x": 50, "fl_y": 50, "cx": 32, "cy": 24, "w": 64,
                                                              "h": 48}))
    path = BENCHMARKS / script
    proc = run([sys.executable, path, "--load-config", run_dir / "config.yml", "--gt", gt, *args], check=False)
    assert proc.returncode != 0
    assert f"{gt / 'depth'}: depth from a separate camera" in proc.stderr


def test_phase2_variants_benchmark_renders_once_and_scores_every_variant(trained, tmp_path):
    """The README's `python benchmarks/phase2_variants.py --load-config RUN/config.yml --gt-depth` on the tiny run:
    one row per variant and depth source, the paper row without the passes, and nothing written into the run."""
    run_dir, _ = trained
    before = sorted(p.name for p in run_dir.iterdir())
    script = BENCHMARKS / "phase2_variants.py"
    out = tmp_path / "variants.json"
    proc = run([sys.executable, script, "--load-config", run_dir / "config.yml", "--gt-depth", "--phase2-pixel-stride",
                "2", "--output", out])
    rows = json.loads(out.read_text())
    assert len(rows) == 54 and {r["depth"] for r in rows} == {"rendered", "gt"}
    assert "10 views rendered once, phase-2 pixel stride 2;" in proc.stdout
    assert "same-view pairs merged / split" in proc.stdout
    assert all(isinstance(r["merged_pairs"], int) and r["merged_pairs"] >= 0 and r["split_pairs"] >= 0 for r in rows)
    by = {(r["depth"], r["variant"]): r for r in rows}
    paper = by[("rendered", "paper: pairwise tree only")]
    passes = by[("rendered", "tree + rejoin + min-views 2")]
    assert passes["instances"] <= paper["instances"]  # both passes only ever join (same points)
    assert ("rendered", "+ rejoin without tau_n") in by and ("rendered", "+ unsupported instances dropped") in by
    assert ("gt", "+ dominant 3D clusters, rejoin with tau_n") in by
    assert ("rendered", "default, tree without tau_n") in by
    assert ("gt", "default + separating views 2, tree votes") in by
    # the last pass only ever joins (same points, same masks): never more instances than without it
    for depth in ("rendered", "gt"):
        for mode in ("stuff", "all"):
            assert by[(depth, f"+ rejoin same class: {mode}")]["instances"] <= by[(depth, "+ unsupported instances dropped")]["instances"]
    # unsupported stuff adopted by its class: only masks `drop` leaves unlabelled change, into kept instances
    for depth in ("rendered", "gt"):
        adopt = by[(depth, "+ unsupported stuff to its class (default)")]
        dropped = by[(depth, "+ rejoin same class: stuff")]
        assert adopt["masks_unlabelled"] <= dropped["masks_unlabelled"] and adopt["instances"] == dropped["instances"]
    # keeping the masks the depth-gap test empties: exactly the masks of the opacity test alone keep points
    for depth in ("rendered", "gt"):
        kept = by[(depth, "default + depth gap <= 2 tau_d, emptied masks kept")]["masks"]
        assert kept == by[(depth, "+ unsupported instances dropped")]["masks"]
        assert kept >= by[(depth, "default + depth gap <= 2 tau_d")]["masks"]
    # NaN: no mask kept a point under that variant (a 7-step run's depth is no surface yet)
    assert all(r["ari"] != r["ari"] or -1 <= r["ari"] <= 1 for r in rows)
    assert sorted(p.name for p in run_dir.iterdir()) == before


def test_phase2_keeps_view_surfaces_on_which_each_mask_lies(trained):
    """With --pipeline.separating-views 2 --pipeline.views-vote rejoin phase 2 keeps every training view's
    coarse surface, in the frame and camera convention of the masks' points: seen from its own view, a mask's own
    3D points lie on its own mask there (what the vote asks of the *other* views)."""
    import numpy as np

    from cues3d_ns.core.geometry import visible_pixels
    from cues3d_ns.runs.session import load_pipeline

    run_dir, _ = trained
    _, pipeline, _ = load_pipeline(run_dir / "config.yml", test_mode="test")
    pipeline.config.separating_views, pipeline.config.views_vote = 2, "rejoin"
    maps, _ = pipeline.datamanager.read_instance_maps(max_ids=pipeline.model.config.num_instances - 1)
    masks, _ = pipeline.extract_masks(maps)
    assert sorted(masks.surfaces) == list(range(len(maps)))
    tol = pipeline.config.match_distance * pipeline.threshold_scale()
    on_own, seen = 0, 0
    for pts, frame, mid in zip(masks.points, masks.frame, masks.mask_id):
        s = masks.surfaces[frame]
        _, rows, cols = visible_pixels(pts, s.c2w, s.intrinsics, s.distance, tol)
        on_own += int(np.count_nonzero(s.mask_id[rows, cols] == mid))
        seen += int(np.count_nonzero(np.isfinite(pts).all(axis=1)))
    assert seen and on_own >= 0.8 * seen, (on_own, seen)


def test_phase2_carves_nested_instances_only_to_unlabelled(trained, tmp_path):
    """--pipeline.carve-nested-instances True on the tiny run's phase 2: the same instances and IDs, M̃ pixels
    only ever set to 0 (never relabelled), as many as the summary counts, and every view's points kept."""
    from cues3d_ns.core.mask_extraction import resize_labels
    from cues3d_ns.io import layout
    from cues3d_ns.runs.session import load_pipeline

    run_dir, _ = trained
    _, pipeline, _ = load_pipeline(run_dir / "config.yml", test_mode="test")
    maps, _ = pipeline.datamanager.read_instance_maps(max_ids=pipeline.model.config.num_instances - 1)
    pipeline.config.carve_nested_instances = True
    masks, _ = pipeline.extract_masks(maps)  # the carve's input: every view's point pixels and their voxels
    assert sorted(masks.pixel_voxels) == list(range(len(maps)))
    assert sum(len(pv.pixels) for pv in masks.pixel_voxels.values()) > 0
    for i, pv in masks.pixel_voxels.items():  # points come from mask pixels only
        assert (resize_labels(maps[i], *pv.shape).ravel()[pv.pixels] > 0).all() and len(pv.voxels) == len(pv.pixels)
    written = {}
    for carve in (False, True):
        pipeline.config.carve_nested_instances = carve
        out = tmp_path / str(carve)
        stats = pipeline.run_phase2(output_dir=out, apply=False, mask_maps=maps)
        written[carve] = ([cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
                           for p in sorted((out / layout.CORRECTED_MAPS_DIR).glob("*.png"))], stats)
    (plain, plain_stats), (carved, carved_stats) = written[False], written[True]
    assert "carved" not in plain_stats and plain_stats["instances"] == carved_stats["instances"]
    assert len(plain) == len(carved) == len(maps)
    changed = sum(int(np.count_nonzero(a != b)) for a, b in zip(plain, carved))
    assert all(((a == b) | (b == 0)).all() for a, b in zip(plain, carved))
    assert changed == carved_stats["carved"]["carved_pixels"]
    assert carved_stats["carved"]["labelled_pixels"] == sum(int(np.count_nonzero(a)) for a in plain)
    assert json.loads((tmp_path / "True" / layout.PHASE2_SUMMARY_FILE).read_text())["carved"] == carved_stats["carved"]


def test_ns_render_semantic_and_panoptic(trained, tmp_path):
    run_dir, _ = trained
    out = tmp_path / "renders"
    run([BIN / "ns-render", "dataset", "--load-config", run_dir / "config.yml", "--output-path", out, "--split", "test",
         "--rendered-output-names", "semantic_rgb", "panoptic_rgb", "instance_overlay"])
    for name in ("semantic_rgb", "panoptic_rgb", "instance_overlay"):
        assert len(list(out.rglob(f"{name}/*.jpg"))) == 2, name  # ns-render writes JPEG by default


def test_ns_render_side_by_side_instance_video(trained, tmp_path):
    """The README's video command: ns-render puts rgb | instance_rgb side by side in one mp4 (needs ffmpeg)."""
    if shutil.which("ffmpeg") is None:
        pytest.skip("no ffmpeg on PATH (mediapy writes videos with it): `apt-get install ffmpeg` (run.sh does)")
    run_dir, _ = trained
    video = tmp_path / "side_by_side.mp4"
    run([BIN / "ns-render", "interpolate", "--load-config", run_dir / "config.yml", "--output-path", video,
         "--rendered-output-names", "rgb", "instance_rgb", "--interpolation-steps", "4", "--frame-rate", "8"])
    cap = cv2.VideoCapture(str(video))
    frames = []
    ok, frame = cap.read()
    while ok:
        frames.append(frame)
        ok, frame = cap.read()
    assert len(frames) >= 4
    assert frames[0].shape[:2] == (48, 128)  # two 64x48 renders next to each other


def test_render_labels_export_and_eval(trained, scene, tmp_path):
    run_dir, _ = trained
    cfg = run_dir / "config.yml"
    labels = tmp_path / "labels"
    run([BIN / "cues3d", "render-labels", "--load-config", cfg, "--split", "test", "--output", labels])
    inst = sorted((labels / "instance").glob("*.png"))
    assert len(inst) == 2
    m = cv2.imread(str(inst[0]), cv2.IMREAD_UNCHANGED)
    assert m.dtype == np.uint16 and m.shape == (48, 64)
    assert len(list((labels / "semantic").glob("*.png"))) == 2 and len(list((labels / "instance_color").glob("*.png"))) == 2

    from cues3d_ns.io.ply import read_ply

    fused = tmp_path / "fused.ply"
    # --crop-margin -1: an 8-step model's surfaces are mostly floaters outside the camera box.
    run([BIN / "cues3d", "export", "--load-config", cfg, "--output", fused, "--voxel-size", "0.1", "--color-by", "instance",
         "--crop-margin", "-1", "--min-accumulation", "0.0"])
    v = read_ply(fused)
    assert {"x", "y", "z", "red", "instance", "semantic"} <= set(v) and len(v["x"]) > 100
    assert np.isfinite(np.stack([v["x"], v["y"], v["z"]], 1)).all()  # frame round trip: tests/io/test_export.py
    from cues3d_ns.core.palette import colorize_ids

    assert np.array_equal(np.stack([v["red"], v["green"], v["blue"]], 1), colorize_ids(v["instance"], 200))

    projected = tmp_path / "gt_points.npz"
    # An 8-step model has no reliable surface yet: accept every rendered pixel (occlusion is tested in test_export.py).
    loose = ["--min-accumulation", "0.0", "--depth-tolerance", "1000"]
    run([BIN / "cues3d", "export", "--load-config", cfg, "--output", projected, "--points", scene / "gt" / "points.ply", *loose])
    z = np.load(projected)
    assert len(z["instance"]) == len(read_ply(scene / "gt" / "points.ply")["x"])
    assert len(z["instance_ids"]) == len(z["instance_scores"]) > 0
    assert ((z["instance_scores"] >= 0) & (z["instance_scores"] <= 1)).all()
    # the scores are cues3d eval's: mean probability x view support (--instance-score probability: the first alone)
    alone = tmp_path / "gt_points_prob.npz"
    run([BIN / "cues3d", "export", "--load-config", cfg, "--output", alone, "--points", scene / "gt" / "points.ply", *loose,
         "--instance-score", "probability"])
    za = np.load(alone)
    sup = _view_support_of_written_maps(run_dir)
    assert z["instance_ids"].tolist() == za["instance_ids"].tolist()
    assert np.allclose(z["instance_scores"], za["instance_scores"] * sup[za["instance_ids"]], atol=1e-6)

    bench = tmp_path / "scannet"
    run([BIN / "cues3d", "export", "--load-config", cfg, "--output", bench, "--points", scene / "gt" / "points.ply",
         "--format", "scannet", "--scene-name", "synth0", *loose])
    assert (bench / "synth0.txt").read_text().startswith("pred_mask/synth0_000.txt")

    out_json = tmp_path / "eval.json"
    proc = run([BIN / "cues3d", "eval", "--load-config", cfg, "--gt", scene / "gt", "--output", out_json, *loose])
    import json

    res = json.loads(out_json.read_text())
    for key in ("ap", "ap50", "ap25"):
        assert 0.0 <= res["3d"][key] <= 1.0
    for key in ("pq", "miou", "macc"):
        assert 0.0 <= res["2d"][key] <= 1.0
    assert {"ari_before", "ari_after", "nmi_before", "nmi_after"} <= set(res["grouping"])
    assert 0.0 <= res["2d_input_semantics"]["miou"] <= 1.0  # the noisy single-view input maps, same frames
    assert "Cues3D evaluation" in proc.stdout


def test_clip_vote_and_query_with_random_weights(trained, tmp_path):
    """'Cues3D (CLIP)' voting and the text query through the CLI, with a tiny randomly initialised CLIP from a file."""
    import json

    open_clip = pytest.importorskip("open_clip")
    run_dir, _ = trained
    copy = tmp_path / "run"
    shutil.copytree(run_dir, copy)  # vote/query update the checkpoint; keep the shared fixture untouched
    cfg_file = tmp_path / "tiny-clip.json"
    cfg_file.write_text(json.dumps({
        "embed_dim": 32,
        "vision_cfg": {"image_size": 32, "layers": 1, "width": 32, "head_width": 16, "patch_size": 16},
        "text_cfg": {"context_length": 16, "vocab_size": 49408, "width": 32, "heads": 2, "layers": 1},
    }))
    open_clip.add_model_config(cfg_file)
    torch.manual_seed(0)
    ckpt = tmp_path / "tiny_clip.pt"
    torch.save(open_clip.create_model("tiny-clip").state_dict(), ckpt)
    clip_args = ["--clip-model", "tiny-clip", "--clip-config-file", cfg_file, "--clip-checkpoint", ckpt]
    proc = run([BIN / "cues3d", "vote", "--load-config", copy / "config.yml", *clip_args, "--clip-threshold", "0.0"])
    assert "Labelled" in proc.stdout
    proc = run([BIN / "cues3d", "query", "--load-config", copy / "config.yml", "--text", "a chair", *clip_args,
                "--output", tmp_path / "q.png"])
    assert re.search(r"1\. instance +\d+ +score", proc.stdout)
    assert cv2.imread(str(tmp_path / "q.png")) is not None
    missing = run([BIN / "cues3d", "query", "--load-config", copy / "config.yml", "--text", "a chair"], check=False)
    assert missing.returncode != 0 and "local file" in (missing.stdout + missing.stderr)

    # The viewer's text box: same ranking as the CLI (features stored in the checkpoint by `cues3d query`).
    from types import SimpleNamespace

    from cues3d_ns.runs.session import load_pipeline

    _, pipeline, _ = load_pipeline(copy / "config.yml", test_mode="inference")
    controls = pipeline.model.viewer_controls
    controls._on_query(SimpleNamespace(value="a chair"))
    assert controls.selected == [] and "clip-checkpoint" in controls.selected_text.value  # no weights configured
    cfg = pipeline.model.config
    cfg.clip_checkpoint, cfg.clip_model, cfg.clip_config_file = ckpt, "tiny-clip", cfg_file
    controls._on_query(SimpleNamespace(value="a chair"))
    cli_top = [int(m) for m in re.findall(r"^\d+\. instance +(\d+)", proc.stdout, flags=re.M)]
    assert controls.selected == [i for i in cli_top[:3] if i > 0] and controls.selected, controls.selected_text.value
    controls._on_query(SimpleNamespace(value=""))
    assert controls.selected == []


def test_viewer_outputs_and_click_selection(trained):
    """In-process, like ns-viewer: every output is a float image the viewer accepts (1 or 3 channels), and a
    click through a pixel selects the instance rendered at that pixel and highlights it."""
    from nerfstudio.viewer.viewer_elements import ViewerClick

    from cues3d_ns.runs.session import load_pipeline

    run_dir, _ = trained
    _, pipeline, _ = load_pipeline(run_dir / "config.yml", test_mode="inference")
    model = pipeline.model
    camera = pipeline.datamanager.train_dataset.cameras[0:1]
    outputs = model.get_outputs_for_camera(camera)
    assert "instance_logits" not in outputs  # 200 channels are not sent to the viewer by default
    for name in ("instance_rgb", "instance_overlay", "instance_accumulation", "instance_id", "semantic_rgb", "panoptic_rgb"):
        out = outputs[name]
        assert out.dtype == torch.float32 and out.shape[:2] == (48, 64) and out.shape[2] in (1, 3), name
    rays = camera.generate_rays(camera_indices=0, keep_shape=True)
    v, u = 20, 30
    expected = int(outputs["instance_id"][v, u, 0])
    click = ViewerClick(origin=tuple(rays.origins[v, u].tolist()), direction=tuple(rays.directions[v, u].tolist()),
                        screen_pos=(u / 64, v / 48))
    model.viewer_controls.on_click(click)
    assert model.viewer_controls.selected == ([expected] if expected > 0 else [])
    assert model.viewer_controls.selected_text.value.startswith(f"#{expected}")
    if expected > 0:
        highlighted = model.get_outputs_for_camera(camera)["instance_rgb"]
        ids = outputs["instance_id"][..., 0].long()
        others = ids != expected
        assert torch.allclose(highlighted[~others], outputs["instance_rgb"][~others])
        assert torch.allclose(highlighted[others], outputs["instance_rgb"][others] * 0.2)


def test_viewer_in_headless_browser(trained, tmp_path):
    """ns-viewer as a user starts it, opened in headless Chromium: the output dropdown offers the instance
    renders (not the 200 logits), instance_rgb can be chosen and is rendered, and the Cues3D "Select instance"
    control selects the instance under a real mouse click on the canvas."""
    import viser_browser as vb  # tests/ is on pytest's pythonpath (pyproject.toml)
    if vb.find_browser() is None:
        pytest.skip("no chromium/chrome on PATH: `apt-get install chromium` (bash run.sh test does) "
                    "or point CUES3D_BROWSER at a Chrome binary")
    run_dir, _ = trained
    port = _free_port()
    log = open(tmp_path / "viewer.log", "w")
    viewer = subprocess.Popen([str(BIN / "ns-viewer"), "--load-config", str(run_dir / "config.yml"),
                               "--viewer.websocket-port", str(port)], stdout=log, stderr=subprocess.STDOUT, env=ENV)
    try:
        with vb.HeadlessBrowser(1200, 800) as browser:
            vb.open_viewer(browser, f"http://127.0.0.1:{port}", timeout=300)
            options = vb.dropdown_options(browser)
            for name in ("rgb", "instance_rgb", "instance_overlay", "semantic_rgb", "panoptic_rgb"):
                assert name in options, options
            assert "instance_logits" not in options
            vb.click_button(browser, "Hide Train Cams")
            vb.choose_option(browser, "instance_rgb")
            vb.reset_scroll(browser)
            width, height = vb.wait_for_render(browser, min_width=128, timeout=300)
            assert height > 0
            assert vb.panel_text(browser, "Selected") == "none"
            selected = vb.select_instance_at(browser, 0.5, 0.5)
            assert re.match(r"#\d+", selected), selected
            shot = browser.screenshot(tmp_path / "viewer.png")
        img = cv2.imread(str(shot))
        assert img.shape[:2] == (800, 1200) and img.std() > 5  # a page, not a blank frame
        log.flush()
        assert "Viewer click → instance" in (tmp_path / "viewer.log").read_text()
    finally:
        _stop(viewer)
        log.close()
