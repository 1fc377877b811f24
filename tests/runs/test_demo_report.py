"""``cues3d demo`` wiring, with its four heavy stages stubbed: the seed and layout reach the scene generator, the
preset is trained on that scene, export and eval share one RunSession, and the report holds every stage's time."""

from __future__ import annotations

import json
from pathlib import Path
from unittest import mock

from cues3d_ns.cli import main as cli_main
from cues3d_ns.io import layout


def test_demo_passes_seed_and_writes_report(tmp_path: Path):
    calls = {}
    run_dir = tmp_path / "runs" / "scene" / "cues3d-tiny" / "t"

    def fake_generate(scene, frames, layout, seed):
        calls["generate"] = (scene, frames, layout, seed)

    def fake_train(config):
        calls["train"] = (config.pipeline.datamanager.data, config.max_num_iterations, config.pipeline.phase_switch_step)
        run_dir.mkdir(parents=True)
        (run_dir / layout.PHASE2_SUMMARY_FILE).write_text(json.dumps({"instances": 7}))
        return run_dir

    sessions = []

    class FakeSession:
        def __init__(self, config_path, test_mode, cache_renders):
            sessions.append((config_path, test_mode, cache_renders))

    def fake_export(settings, session):
        calls["export"] = (settings.load_config, settings.output, session)

    def fake_eval(settings, session):
        calls["eval"] = (settings.load_config, settings.gt, session)
        return {"2d": {"pq": 0.5}, "3d": {"ap50": 0.25}, "grouping": None}

    with mock.patch("cues3d_ns.data.synth.generate_scene", fake_generate), \
            mock.patch.object(cli_main, "run_training", fake_train), \
            mock.patch("cues3d_ns.runs.session.RunSession", FakeSession), \
            mock.patch.object(cli_main, "export_points", fake_export), \
            mock.patch.object(cli_main, "evaluate_run", fake_eval):
        cli_main.Demo(output=tmp_path, frames=12, max_num_iterations=30, device="cpu", layout="basic", seed=1).main()

    scene = tmp_path / "scene"
    assert calls["generate"] == (scene, 12, "basic", 1)
    assert calls["train"] == (scene, 30, 20)  # the phase switch scales with the iterations (2/3)
    assert sessions == [(run_dir / "config.yml", "test", True)]
    assert calls["export"][2] is calls["eval"][2]  # one session: each view rendered once for both
    assert calls["eval"][1] == scene / layout.GT_DIR
    report = json.loads((run_dir / layout.DEMO_REPORT_FILE).read_text())
    assert (report["seed"], report["layout"], report["iterations"]) == (1, "basic", 30)
    assert report["phase2"] == {"instances": 7}
    assert report["eval"]["3d"] == {"ap50": 0.25}
    for key in ("synth_seconds", "train_seconds", "eval_seconds", "total_seconds"):
        assert report[key] >= 0
    assert report["total_seconds"] >= report["train_seconds"] + report["eval_seconds"] - 0.2
