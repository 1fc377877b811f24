"""Nothing lost: ns-train and cues3d vote killed with SIGKILL at the worst moments leave a run that resumes (or
loads), and the resumed run finishes with the same phase-2 result as an uninterrupted one.

The real commands in subprocesses on CPU, on a 6-frame 48x36 generated room, 8 iterations (phase 2 before step
5, checkpoints at steps 4 and 7). Phase 2 is deterministic given a checkpoint (eval-mode renders) and training
from scratch is deterministic on CPU with nerfstudio's fixed seed, so "the same phase-2 result" is checked
exactly: ``phase2_masks.npz`` (frame, mask, rendered group and new global ID of every mask) of the resumed run
equals that of the uninterrupted run, whose step-4 checkpoint holds the same tensors.

Two ways to die:
- during phase 2: the test sends SIGKILL from outside once ns-train prints the phase-2 header (phase 2 renders
  every training view, seconds);
- during a checkpoint save: ns-train / cues3d vote run through a launcher that wraps ``torch.save`` to write half
  of the file and then SIGKILL its own process -- deterministically inside the write, which is where a kill, a
  crash or a full disk costs a run whose checkpoints are written in place.
"""

import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

import cues3d_ns  # noqa: F401  (registers numpy scalars for torch.load(weights_only=True))
from cues3d_ns.io import safe_io

from conftest import BIN
from conftest import ENV as SHARED_ENV
from conftest import run as shared_run

# One thread: bit-identical CPU training in every process (and the cores stay free for others).
ENV = {**SHARED_ENV, "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1"}


def _train_args():
    args = ["--machine.device-type", "cpu", "--vis", "tensorboard", "--max-num-iterations", "8",
            "--pipeline.phase-switch-step", "5", "--steps-per-save", "4", "--steps-per-eval-batch", "1000",
            "--steps-per-eval-image", "1000", "--pipeline.min-accumulation", "0.0",
            "--pipeline.datamanager.train-num-rays-per-batch", "256"]
    from dataclasses import fields

    from cues3d_ns.method.datamanager import Cues3DDataManagerConfig

    if "instance_rays_per_batch" in {f.name for f in fields(Cues3DDataManagerConfig)}:  # phase-1 instance batch
        args += ["--pipeline.datamanager.instance-rays-per-batch", "256"]
    return args


# Launcher: the real entry point, with torch.save wrapped to die half-way through writing the given step.
KILLING_LAUNCHER = '''
import os, signal, sys
import torch

kill_step = int(os.environ["KILL_DURING_SAVE_OF_STEP"])
real_save = torch.save


def dying_save(obj, f, *args, **kwargs):
    if isinstance(obj, dict) and obj.get("step") == kill_step and isinstance(f, (str, os.PathLike)):
        real_save(obj, f, *args, **kwargs)
        with open(f, "r+b") as fh:
            fh.truncate(os.path.getsize(f) // 2)
        print(f"KILLED WHILE WRITING {f}", flush=True)
        os.kill(os.getpid(), signal.SIGKILL)
    return real_save(obj, f, *args, **kwargs)


torch.save = dying_save
command, sys.argv = sys.argv[1], sys.argv[1:]
if command == "ns-train":
    from nerfstudio.scripts.train import entrypoint
else:
    from cues3d_ns.cli import entrypoint
entrypoint()
'''


def run(cmd, env=None, timeout=600):
    return shared_run(cmd, timeout=timeout, env=env or ENV)


def ns_train(scene, runs, timestamp, *extra):
    return [BIN / "ns-train", "cues3d-tiny", "--data", scene, "--output-dir", runs, "--timestamp", timestamp,
            *_train_args(), *extra]


def killing(cmd, step, tmp_path):
    """``cmd`` (ns-train ... or cues3d ...) through the launcher that dies while writing the checkpoint of ``step``."""
    launcher = tmp_path / "killing_launcher.py"
    launcher.write_text(KILLING_LAUNCHER)
    name = "ns-train" if Path(cmd[0]).name == "ns-train" else "cues3d"
    return run([sys.executable, launcher, name, *cmd[1:]], env={**ENV, "KILL_DURING_SAVE_OF_STEP": str(step)})


def run_dir(runs: Path, timestamp: str) -> Path:
    return next(p for p in runs.rglob(timestamp) if p.is_dir())


def nerfstudio_latest_step(models: Path) -> int:
    """How nerfstudio itself (ns-viewer, ns-render, eval_setup) picks the checkpoint: by parsing every name."""
    return sorted(int(x[x.find("-") + 1: x.find(".")]) for x in os.listdir(models))[-1]


def same_state(a, b) -> bool:
    if isinstance(a, torch.Tensor):  # bit-equal; NaN placeholders (e.g. in stored RNG states) equal themselves
        if not (isinstance(b, torch.Tensor) and a.shape == b.shape and a.dtype == b.dtype):
            return False
        return torch.equal(a, b) or (a.is_floating_point() and bool(torch.equal(a.isnan(), b.isnan()))
                                     and torch.equal(a.nan_to_num(0.0), b.nan_to_num(0.0)))
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(same_state(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return type(a) is type(b) and len(a) == len(b) and all(same_state(x, y) for x, y in zip(a, b))
    return a == b


def assert_same_phase2(a: Path, b: Path) -> None:
    with np.load(a / "phase2_masks.npz") as x, np.load(b / "phase2_masks.npz") as y:
        assert sorted(x.files) == sorted(y.files)
        assert len(x["frame"]) > 0
        for key in x.files:
            assert np.array_equal(x[key], y[key]), key


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    out = tmp_path_factory.mktemp("scene")
    proc = run([BIN / "cues3d", "synth", "--output", out, "--frames", "6", "--width", "48", "--height", "36"])
    assert proc.returncode == 0, proc.stderr[-2000:]
    return out


@pytest.fixture(scope="module")
def reference(scene, tmp_path_factory):
    """The uninterrupted run."""
    runs = tmp_path_factory.mktemp("reference")
    proc = run(ns_train(scene, runs, "uninterrupted", "--save-only-latest-checkpoint", "False"))
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return run_dir(runs, "uninterrupted")


def test_killed_during_phase2_resumes_to_the_same_result(scene, reference, tmp_path):
    runs = tmp_path / "runs"
    log_path = tmp_path / "killed.log"
    with open(log_path, "w") as log:
        proc = subprocess.Popen([str(c) for c in ns_train(scene, runs, "killed")], stdout=log,
                                stderr=subprocess.STDOUT, env=ENV)
        try:
            deadline = time.time() + 300
            while "Cues3D phase 2 at step 5" not in log_path.read_text() and proc.poll() is None:
                assert time.time() < deadline, log_path.read_text()[-3000:]
                time.sleep(0.05)
            time.sleep(0.1)  # inside phase 2's rendering of the training views
            assert proc.poll() is None, "ns-train finished phase 2 before it could be killed"
            proc.send_signal(signal.SIGKILL)
        finally:
            proc.wait(60)
    assert proc.returncode == -signal.SIGKILL
    killed = run_dir(runs, "killed")
    models = killed / "nerfstudio_models"
    assert [p.name for p in safe_io.checkpoint_paths(models)] == ["step-000000004.ckpt"]
    assert not (killed / "phase2_masks.npz").exists()
    # the checkpoint is the uninterrupted run's step 4, tensor for tensor
    got = torch.load(models / "step-000000004.ckpt", map_location="cpu")["pipeline"]
    want = torch.load(reference / "nerfstudio_models" / "step-000000004.ckpt", map_location="cpu")["pipeline"]
    assert same_state(got, want)

    # resume into the same run folder, as a user would after a crash
    proc = run(ns_train(scene, runs, "killed", "--load-dir", models))
    log = proc.stdout + proc.stderr
    assert proc.returncode == 0, log[-3000:]
    assert "Cues3D phase 2 at step 5" in log
    assert_same_phase2(killed, reference)
    assert nerfstudio_latest_step(models) == 7


def test_killed_during_checkpoint_save_resumes_past_a_truncated_checkpoint(scene, reference, tmp_path):
    runs = tmp_path / "runs"
    proc = killing(ns_train(scene, runs, "killed"), 7, tmp_path)  # dies while writing the final checkpoint
    assert proc.returncode == -signal.SIGKILL, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "KILLED WHILE WRITING" in proc.stdout
    killed = run_dir(runs, "killed")
    models = killed / "nerfstudio_models"
    # The previous checkpoint is intact and nothing half-written is where nerfstudio looks.
    assert os.listdir(models) == ["step-000000004.ckpt"]
    assert nerfstudio_latest_step(models) == 4
    assert safe_io.checkpoint_is_complete(models / "step-000000004.ckpt")
    half = safe_io.leftover_temporaries(killed)
    assert len(half) == 1 and half[0].name.startswith(".step-000000007")  # the half-written temporary

    # What nerfstudio's own in-place save would have left: a truncated step-7. The resume must skip it.
    truncated = models / "step-000000007.ckpt"
    shutil.copy(half[0], truncated)
    (killed / "phase2_masks.npz").unlink()  # written before the kill; the resumed run must write its own
    proc = run(ns_train(scene, runs, "killed", "--load-dir", models))
    log = proc.stdout + proc.stderr
    assert proc.returncode == 0, log[-3000:]
    assert re.search(rf"Warning:.*{re.escape(str(truncated))}: checkpoint does not load .*skipping it and using the "
                     "previous one", " ".join(log.split())), log[-3000:]
    assert "Cues3D phase 2 at step 5" in log  # resumed from step 4, before the switch
    assert_same_phase2(killed, reference)
    assert os.listdir(models) == ["step-000000007.ckpt"] and safe_io.checkpoint_is_complete(truncated)
    assert not safe_io.leftover_temporaries(killed)  # the next save cleaned up the killed one's temporary


def test_vote_killed_while_updating_the_checkpoint_leaves_a_loadable_run(reference, tmp_path):
    run_copy = tmp_path / "run"
    (run_copy / "nerfstudio_models").mkdir(parents=True)
    for name in ("config.yml", "dataparser_transforms.json"):
        shutil.copy(reference / name, run_copy / name)
    ckpt = run_copy / "nerfstudio_models" / "step-000000007.ckpt"
    shutil.copy(reference / "nerfstudio_models" / ckpt.name, ckpt)
    before = ckpt.read_bytes()
    truncated = ckpt.with_name("step-000000009.ckpt")  # a newer checkpoint cut short by an older writer
    truncated.write_bytes(before[: len(before) // 2])
    proc = killing([BIN / "cues3d", "vote", "--load-config", run_copy / "config.yml"], 7, tmp_path)
    assert proc.returncode == -signal.SIGKILL, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "KILLED WHILE WRITING" in proc.stdout
    assert f"{truncated}: checkpoint is truncated" in " ".join(proc.stdout.split())  # skipped, step 7 loaded
    assert ckpt.read_bytes() == before  # the checkpoint being edited is untouched...
    assert sorted(os.listdir(ckpt.parent)) == [ckpt.name, truncated.name]
    state = torch.load(ckpt, map_location="cpu")  # ...and loads
    assert state["step"] == 7 and int(state["pipeline"]["labels.phase"]) == 3
    # nerfstudio's loader takes the run as it is: vote again, uninterrupted, and it updates the checkpoint.
    state["pipeline"]["_model.semantics.instance_class"].zero_()
    torch.save(state, ckpt)
    proc = run([BIN / "cues3d", "vote", "--load-config", run_copy / "config.yml"])
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert f"updated {ckpt.name}" in proc.stdout
    voted = torch.load(ckpt, map_location="cpu")["pipeline"]
    assert int((voted["_model.semantics.instance_class"] > 0).sum()) > 0
    assert not safe_io.leftover_temporaries(run_copy)  # the killed vote's half-written temporary is gone


def test_voting_error_never_costs_the_final_checkpoint(monkeypatch, tmp_path, capsys):
    import threading

    from nerfstudio.engine.trainer import Trainer

    from cues3d_ns.method.trainer import Cues3DTrainer

    saved = []
    monkeypatch.setattr(Trainer, "_after_train", lambda self: saved.append(self.step))  # saves the final checkpoint

    class BrokenVoting:
        def after_training(self, run_dir):
            raise ValueError("semantics/frame_00003.png: something only voting noticed")

    trainer = object.__new__(Cues3DTrainer)  # only what _after_train uses
    trainer.stop_training, trainer.pipeline, trainer.train_lock = False, BrokenVoting(), threading.Lock()
    trainer.base_dir, trainer.step = tmp_path, 7
    trainer._after_train()
    assert saved == [7]
    out = " ".join(capsys.readouterr().out.split())
    assert "Semantic voting after training failed: ValueError: semantics/frame_00003.png" in out
    assert f"cues3d vote --load-config {tmp_path / 'config.yml'}" in out
