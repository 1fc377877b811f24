"""``cues3d batch`` on a local Ray instance, on CPU: three generated scenes (``cues3d synth`` seeds 0-2), two at once
(``--cpus-per-scene 1`` on 2 cores), one with a bad mask file; then a second invocation, and Ctrl-C.

Every command is the real one in a subprocess, as a user runs it (ns-train runs inside the Ray tasks).
"""

from __future__ import annotations

import csv
import json
import signal
import subprocess
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from cues3d_ns.runs.batch import BatchError, parse_scene_list

import real_format_writers as rfw  # tests/ is on pytest's pythonpath (pyproject.toml)
from conftest import BIN
from conftest import ENV as SHARED_ENV
from conftest import run as shared_run

ENV = {**SHARED_ENV, "OMP_NUM_THREADS": "1"}
# A couple of dozen cues3d-tiny steps through the phase switch (like tests/e2e/test_integration.py's 8-step runs).
TRAIN_ARGS = ["--max-num-iterations", "24", "--pipeline.phase-switch-step", "12", "--steps-per-save", "1000",
              "--steps-per-eval-batch", "1000", "--steps-per-eval-image", "1000",
              "--pipeline.datamanager.train-num-rays-per-batch", "256", "--pipeline.min-accumulation", "0.0"]
# An untrained model has no reliable surface: score every rendered pixel (as the other end-to-end tests do).
EVAL_ARGS = "--eval-args=--min-accumulation 0.0 --depth-tolerance 1000"


def batch_cmd(scenes: Path, out: Path, train_args=TRAIN_ARGS):
    return [BIN / "cues3d", "batch", "--scenes", scenes, "--output", out, "--method", "cues3d-tiny",
            "--gpus-per-scene", "0", "--cpus-per-scene", "1", EVAL_ARGS, "--", *train_args]


def run(cmd, timeout=600):
    return shared_run(cmd, timeout=timeout, env=ENV)


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    root = tmp_path_factory.mktemp("scenes")
    for seed in range(3):
        proc = run([BIN / "cues3d", "synth", "--output", root / f"room{seed}", "--frames", "12", "--width", "64",
                    "--height", "48", "--seed", seed, "--layout", "basic"])  # rfw maps its classes
        assert proc.returncode == 0, proc.stderr[-2000:]
    bad = sorted((root / "room2" / "instances").glob("*.png"))[3]
    cv2.imwrite(str(bad), np.zeros((48, 64, 3), np.uint8))  # RGB instead of a label map
    # room1 as a raw ScanNet download + CropFormer outputs: the batch converts it and imports the masks itself
    synth = rfw.load_synth(root / "room1")
    raw = rfw.write_scannet(synth, root / "raw1", scene_id="scene0001_00")
    rng = np.random.default_rng(0)
    for i in range(len(synth)):
        if i != raw.lost:  # the frame with an invalid pose, which the converter drops
            rfw.write_cropformer_npz(root / "cropformer1", f"{i:06d}", synth.sim_instance(i), rng)
    lst = root / "scenes.txt"
    lst.write_text("# three generated rooms\nroom0\n"
                   f"scannet:{raw.scene.relative_to(root)} masks=cropformer:cropformer1 name=room1 "
                   "convert='--width 64 --height 48'\n"
                   "room2   # its mask frame 3 is RGB\n")
    return root, lst, bad


@pytest.fixture(scope="module")
def first(scenes, tmp_path_factory):
    root, lst, bad = scenes
    out = tmp_path_factory.mktemp("batch")
    t0 = time.time()
    proc = run(batch_cmd(lst, out))
    return out, proc, time.time() - t0


def _eval(out: Path, scene: str) -> Path:
    return out / scene / "cues3d-tiny" / "run" / "eval.json"


def test_two_finish_one_fails_with_its_file_named(scenes, first):
    _, _, bad = scenes
    out, proc, _ = first
    log = proc.stdout + proc.stderr
    assert proc.returncode == 1, log[-4000:]  # a scene failed
    assert "Traceback" not in log
    gts = {"room0": scenes[0] / "room0" / "gt", "room1": out / "room1" / "data" / "gt"}  # room1: converted here
    for scene, gt in gts.items():
        results = json.loads(_eval(out, scene).read_text())
        assert results["gt"] == str(gt)
        assert (out / scene / "cues3d-tiny" / "run" / "config.yml").is_file()
    log1 = (out / "room1" / "batch.log").read_text()
    assert "cues3d convert scannet" in log1 and "cues3d masks import --format cropformer" in log1
    assert len(list((out / "room1" / "data" / "instances").glob("*.png"))) == 11  # 12 frames, 1 invalid pose
    assert set(json.loads((out / "room1" / "done.json").read_text())["seconds"]) >= {"converting", "training"}
    assert not _eval(out, "room2").exists()
    # the failure: reported with the bad file and the log, which holds the same line
    assert f"{bad}: instance mask has 3 channels (RGB)" in " ".join(log.split())
    assert f"log: {out / 'room2' / 'batch.log'}" in log
    assert f"{bad}: instance mask has 3 channels (RGB)" in (out / "room2" / "batch.log").read_text()
    state = {s["scene"]: s for s in json.loads((out / "batch.json").read_text())["scenes"]}
    assert [state[s]["state"] for s in ("room0", "room1", "room2")] == ["done", "done", "failed"]
    assert str(bad) in state["room2"]["error"] and state["room2"]["where"].endswith("scenes.txt:4")


def test_two_scenes_ran_at_once_and_reported_progress(first):
    out, _, _ = first
    state = {s["scene"]: s for s in json.loads((out / "batch.json").read_text())["scenes"]}
    a, b = state["room0"], state["room1"]
    # 2 cores, 1 CPU per scene: room0 and room1 started together, each before the other had finished
    assert a["started"] < b["finished"] and b["started"] < a["finished"]
    # the tasks fed the table: nerfstudio's step lines (steps 0, 10, 20) and the iteration count from config.yml
    assert (a["step"], a["total"]) == (20, 24) and (b["step"], b["total"]) == (20, 24)
    assert a["phase"] == "phase 3"  # saw the phase switch at 12, then step 20 after it
    done = json.loads((out / "room0" / "done.json").read_text())
    assert set(done["seconds"]) >= {"training", "evaluating", "total"}


def test_summary_rows_are_the_scenes_and_their_mean(first):
    out, proc, _ = first
    rows = list(csv.DictReader((out / "summary.csv").read_text().splitlines()))
    assert [r["scene"] for r in rows] == ["room0", "room1", "mean", "pooled"]  # eval.json carries ap_matches
    e0, e1 = (json.loads(_eval(out, s).read_text()) for s in ("room0", "room1"))
    for section, key in (("3d", "ap25"), ("3d", "ap50"), ("3d", "points_seen"), ("2d", "frames")):
        col = f"{section}.{key}"
        assert float(rows[0][col]) == pytest.approx(e0[section][key], abs=1e-9)
        assert float(rows[2][col]) == pytest.approx((e0[section][key] + e1[section][key]) / 2, abs=1e-9)
    # room1 (converted, no 2D semantic maps, so no votes) has no semantic scores: their mean is room0's alone
    for section, key in (("3d", "miou"), ("2d", "pq"), ("2d_input_semantics", "miou")):
        assert key in e0[section] and key not in e1.get(section, {})
        assert rows[1][f"{section}.{key}"] == "" and float(rows[2][f"{section}.{key}"]) == pytest.approx(e0[section][key])
    # pooled AP = the ScanNet benchmark port run on both scenes' per-vertex predictions at once
    from cues3d_ns.core import metrics

    scans = []
    for e in (e0, e1):
        arr = np.load(e["3d"]["predictions_file"])
        scans.append({"gt_labels": arr["gt_labels"], "pred_masks": [arr["instance"] == i for i in arr["instance_ids"]],
                      "pred_scores": arr["instance_scores"]})
    ref = metrics.scannet_instance_ap_scenes(scans, valid_class_ids=arr["valid_class_ids"])
    for key in ("ap", "ap50", "ap25"):
        assert float(rows[3][f"3d.{key}"]) == pytest.approx(ref[key], abs=1e-9)
    md = (out / "summary.md").read_text()
    assert "| room0 |" in md and "| **mean** |" in md and "| **pooled** |" in md and "room2" not in md
    assert "pq, sq, rq, pq_things, pq_stuff, miou, macc: mean over the 1 of 2 scenes that have it" in md
    assert "Wrote" in proc.stdout and "summary.md" in proc.stdout


def test_second_invocation_skips_the_finished_scenes(scenes, first):
    root, lst, bad = scenes
    out, _, _ = first
    before = {s: (_eval(out, s).stat().st_mtime_ns, (out / s / "batch.log").stat().st_size) for s in ("room0", "room1")}
    proc = run(batch_cmd(lst, out))
    log = proc.stdout + proc.stderr
    assert proc.returncode == 1, log[-3000:]  # room2 is still bad
    assert "3 scenes, 2 done before (skipped), 1 to run" in log
    for s in ("room0", "room1"):  # not run again: results and logs untouched
        assert (_eval(out, s).stat().st_mtime_ns, (out / s / "batch.log").stat().st_size) == before[s]
    assert f"{bad}: instance mask has 3 channels (RGB)" in " ".join(log.split())
    rows = list(csv.DictReader((out / "summary.csv").read_text().splitlines()))
    assert [r["scene"] for r in rows] == ["room0", "room1", "mean", "pooled"]


def _processes_reading(path: Path):
    """PIDs whose command line names PATH (to check that no ns-train is left running)."""
    pids = []
    for proc in Path("/proc").glob("[0-9]*"):
        try:
            if str(path) in (proc / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace"):
                pids.append(int(proc.name))
        except OSError:
            pass
    return pids


def test_ctrl_c_cancels_running_scenes_and_keeps_finished_runs(scenes, first, tmp_path):
    root, _, _ = scenes
    out, _, _ = first
    lst = tmp_path / "more.txt"
    lst.write_text(f"{root / 'room0'}\n{root / 'room1'}\n")  # room1 again, under a new output below: trains
    out2 = tmp_path / "out2"
    out2.mkdir()
    # room0 finished before (copied from the first batch) and must stay as it is
    import shutil

    shutil.copytree(out / "room0", out2 / "room0")
    kept = _eval(out2, "room0").read_bytes()
    args = [a if a != "24" else "5000" for a in TRAIN_ARGS]  # long enough to be interrupted
    # As in a terminal: a test runner started in the background (CI, `cmd &`) has SIGINT ignored, children inherit
    # that, and Python then installs no KeyboardInterrupt handler; the user's Ctrl-C reaches a normal process.
    proc = subprocess.Popen([str(c) for c in batch_cmd(lst, out2, args)], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, env=ENV,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        deadline = time.time() + 300
        while time.time() < deadline and proc.poll() is None:  # wait until room1's ns-train runs
            state = out2 / "batch.json"
            if state.is_file() and '"state": "training"' in state.read_text():
                break
            time.sleep(1)
        assert proc.poll() is None
        time.sleep(2)
        proc.send_signal(signal.SIGINT)
        text, _ = proc.communicate(timeout=90)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, text[-3000:]
    assert "Interrupted" in text and "room0" in text.split("finished runs kept")[1]
    assert _eval(out2, "room0").read_bytes() == kept
    state = {s["scene"]: s for s in json.loads((out2 / "batch.json").read_text())["scenes"]}
    assert state["room1"]["state"] == "cancelled" and state["room0"]["state"] == "skipped"
    time.sleep(2)
    assert not _processes_reading(out2 / "room1")  # ns-train of room1 is gone with its task


def test_scene_list_errors_name_the_line(tmp_path):
    scene = tmp_path / "s"
    scene.mkdir()
    (scene / "transforms.json").write_text("{}")
    cases = {
        "missing\n": "list.txt:1: " + str(tmp_path / "missing") + ": no transforms.json",
        "s\ns\n": "list.txt:2: scene name 's' is already used at",
        "s colour=red\n": "list.txt:1: unknown option 'colour=red'",
        "scannet:s\n": "list.txt:1: a scannet:SRC scene needs its 2D masks",
        "scannet:s masks=foo:s\n": "list.txt:1: masks=foo:s: expected FORMAT:FOLDER",
        "s masks=png:s\n": "list.txt:1: masks= applies to",
        "# nothing\n": "list.txt: no scenes in the list",
    }
    for text, message in cases.items():
        (tmp_path / "list.txt").write_text(text)
        with pytest.raises(BatchError, match=None) as err:
            parse_scene_list(tmp_path / "list.txt", tmp_path / "out")
        assert message in str(err.value), (text, str(err.value))
    (tmp_path / "list.txt").write_text("s name=a gt=elsewhere/gt\nscannet:s masks=cropformer:s convert='--stride 10'\n")
    a, b = parse_scene_list(tmp_path / "list.txt", tmp_path / "out")
    assert (a.name, a.data, a.gt) == ("a", scene, tmp_path / "elsewhere" / "gt")  # relative to the list's folder
    assert (b.name, b.dataset, b.src, b.data) == ("s", "scannet", scene, tmp_path / "out" / "s" / "data")
    assert b.convert_args == ["--stride", "10"] and b.masks_format == "cropformer"


def test_no_gpu_is_a_clear_error(scenes, tmp_path):
    _, lst, _ = scenes
    proc = run([BIN / "cues3d", "batch", "--scenes", lst, "--output", tmp_path / "o", "--method", "cues3d-tiny"])
    assert proc.returncode != 0 and "Traceback" not in proc.stderr
    assert "each scene asks for 1 GPU(s) and this machine has 0; pass --gpus-per-scene 0" in " ".join(proc.stderr.split())


def test_documented_commands_parse():
    """Every ``cues3d`` line of the bash blocks in docs/batch.md and README.md's "Many scenes" section parses with
    the real command line (flags exist, values have the right types)."""
    import re
    import shlex

    import tyro

    from cues3d_ns.cli import Commands

    repo = Path(__file__).resolve().parents[2]
    readme = (repo / "README.md").read_text()
    section = readme.split("\n## Many scenes\n", 1)[1].split("\n## ", 1)[0]
    commands = []
    for name, text in (("docs/batch.md", (repo / "docs" / "batch.md").read_text()), ("README.md", section)):
        for block in re.findall(r"```bash\n(.*?)```", text, flags=re.S):
            for line in block.replace("\\\n", " ").splitlines():
                words = shlex.split(line, comments=True)
                while words and re.match(r"[A-Z_]+=", words[0]):  # VAR=value before the command
                    words.pop(0)
                if words and words[0] == "cues3d":
                    commands.append((name, words))
    assert {" ".join(w[:2]) for _, w in commands} >= {"cues3d batch", "cues3d eval-summary"}
    assert any(n == "README.md" for n, _ in commands)
    for where, words in commands:
        try:
            tyro.cli(Commands, args=words[1:])
        except SystemExit as err:
            raise AssertionError(f"{where}: {' '.join(words)} does not parse") from err


def test_log_parsing():
    """What the tasks read from a command's output: the line naming the problem, and nerfstudio's step lines."""
    from cues3d_ns.runs.batch import _STEP_RE, _problem_line

    log = ("loading...\n\x1b[1mcues3d: bad input: /d/instances/a.png: instance mask has 3 channels (RGB)\x1b[0m\n"
           "────────\n")
    assert _problem_line(log) == "cues3d: bad input: /d/instances/a.png: instance mask has 3 channels (RGB)"
    tb = "Traceback (most recent call last):\n  File \"x.py\", line 1\ntorch.OutOfMemoryError: CUDA out of memory\n\n"
    assert _problem_line(tb + "[W] a warning after it\n") == "torch.OutOfMemoryError: CUDA out of memory"
    assert _problem_line("one\nlast words\n") == "last words"
    writer = ("Step (% Done)       Train Iter (time)\n---\n\r\x1b[3A\x1b[1K\r0 (0.00%)           10 s     \x1b[0m\n"
              "1230 (41.00%)       6 s, 926.197 ms      1 m, 36 s            80.16                 \x1b[0m\n")
    assert [int(s) for s, _ in _STEP_RE.findall(writer)] == [0, 1230]
