"""The ``cues3d`` command: everything that is not an ``ns-*`` command (tyro subcommands).

    cues3d synth --output DIR            generate the demo scene (CPU-sized ScanNet stand-in with ground truth)
    cues3d demo [--output DIR]           synth + train cues3d-tiny + print what was measured
    cues3d disambiguate --load-config RUN/config.yml
                                         re-run phase 2 on a trained checkpoint, write M̃ and a summary
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Union

import tyro
from typing_extensions import Annotated

from nerfstudio.utils.rich_utils import CONSOLE


@dataclass
class Synth:
    """Generate the built-in demo scene: a textured room with look-alike furniture, GT and simulated 2D segmenter output."""

    output: Path
    """Folder to write the scene into (nerfstudio transforms.json layout)."""
    frames: int = 100
    """Number of frames along the camera loop."""
    width: int = 160
    """Image width in pixels."""
    height: int = 120
    """Image height in pixels."""
    seed: int = 0
    """Random seed (scene layout noise, segmenter noise)."""

    def main(self) -> None:
        from cues3d_ns.synth import generate_scene

        summary = generate_scene(self.output, frames=self.frames, width=self.width, height=self.height, seed=self.seed)
        CONSOLE.print(f"Wrote scene to {self.output}")
        CONSOLE.print_json(json.dumps(summary, default=str))


def _device() -> str:
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


def train_config(data: Path, output_dir: Path, method: str = "cues3d-tiny", max_num_iterations: Optional[int] = None,
                 device: Optional[str] = None, vis: str = "tensorboard"):
    """A ready-to-run TrainerConfig for ``method`` on ``data`` (what ``ns-train METHOD --data DATA`` builds)."""
    from cues3d_ns.config import cues3d_config, cues3d_tiny_config

    config = cues3d_tiny_config() if method == "cues3d-tiny" else cues3d_config()
    config.pipeline.datamanager.data = data
    config.output_dir = output_dir
    config.vis = vis
    config.machine.device_type = device or _device()
    if max_num_iterations is not None:
        config.pipeline.phase_switch_step = round(config.pipeline.phase_switch_step * max_num_iterations / config.max_num_iterations)
        config.max_num_iterations = max_num_iterations
    return config


def run_training(config) -> Path:
    """Train like ns-train does (seeded, config saved) and return the run directory."""
    from nerfstudio.scripts.train import main as ns_train_main

    ns_train_main(config)
    return config.get_base_dir()


@dataclass
class Demo:
    """Generate the demo scene, train cues3d-tiny on it (all three phases) and print what was measured."""

    output: Path = Path("cues3d-demo")
    """Folder for the generated scene (OUTPUT/scene) and the training run (OUTPUT/runs)."""
    frames: int = 100
    """Frames of the generated scene."""
    max_num_iterations: Optional[int] = None
    """Override cues3d-tiny's iteration count (the phase switch scales with it)."""
    device: Optional[str] = None
    """cpu or cuda (default: cuda when available)."""

    def main(self) -> None:
        from cues3d_ns.synth import generate_scene

        scene = self.output / "scene"
        t0 = time.perf_counter()
        generate_scene(scene, frames=self.frames)
        t_synth = time.perf_counter() - t0
        config = train_config(scene, self.output / "runs", max_num_iterations=self.max_num_iterations, device=self.device)
        t1 = time.perf_counter()
        run_dir = run_training(config)
        t_train = time.perf_counter() - t1
        report = {"scene": str(scene), "run": str(run_dir), "synth_seconds": round(t_synth, 1),
                  "train_seconds": round(t_train, 1), "iterations": config.max_num_iterations,
                  "seconds_per_iteration": round(t_train / config.max_num_iterations, 3)}
        summary = run_dir / "phase2_summary.json"
        if summary.exists():
            report["phase2"] = json.loads(summary.read_text())
        grouping = run_dir / "grouping_scores.json"
        if grouping.exists():
            report["grouping"] = json.loads(grouping.read_text())
        (run_dir / "demo_report.json").write_text(json.dumps(report, indent=2))
        CONSOLE.rule("Cues3D demo")
        CONSOLE.print_json(json.dumps(report))


@dataclass
class Disambiguate:
    """Re-run phase 2 (3D mask extraction + disambiguation) on a trained checkpoint; write M̃ and a summary."""

    load_config: Path
    """The run's config.yml."""
    output: Optional[Path] = None
    """Output folder (default: RUN/disambiguate)."""
    skip_disambiguation: Optional[bool] = None
    """Override the run's setting (True: only the rendered-ID maps M̂)."""
    voxel_size: Optional[float] = None
    """Override the voxel size (metres)."""
    match_distance: Optional[float] = None
    """Override tau_d (metres)."""
    min_matches: Optional[int] = None
    """Override tau_n (points)."""

    def main(self) -> None:
        from nerfstudio.utils.eval_utils import eval_setup

        _, pipeline, _, step = eval_setup(self.load_config, test_mode="test")
        for name in ("skip_disambiguation", "voxel_size", "match_distance", "min_matches"):
            if getattr(self, name) is not None:
                setattr(pipeline.config, name, getattr(self, name))
        # Phase 2 groups the user's original per-image masks, even when the checkpoint already holds M̃.
        maps, _ = pipeline.datamanager.read_instance_maps(max_ids=pipeline.model.config.num_instances - 1)
        out = self.output or self.load_config.parent / "disambiguate"
        stats = pipeline.run_phase2(step=step, output_dir=out, apply=False, mask_maps=maps)
        CONSOLE.print(f"Wrote {out}")
        CONSOLE.print_json(json.dumps(stats))


Commands = Union[
    Annotated[Synth, tyro.conf.subcommand("synth")],
    Annotated[Demo, tyro.conf.subcommand("demo")],
    Annotated[Disambiguate, tyro.conf.subcommand("disambiguate")],
]


def entrypoint() -> None:
    """Console script ``cues3d``."""
    tyro.extras.set_accent_color("bright_yellow")
    tyro.cli(Commands).main()


if __name__ == "__main__":
    entrypoint()
