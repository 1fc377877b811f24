"""A trained run, loaded once: config, pipeline, step, and what several commands in one process share.

:class:`RunSession` owns the render cache (each split rendered once, for ``cues3d demo``'s export + eval), the CLIP
models loaded so far, and the one checkpoint editor through which ``cues3d vote`` and ``cues3d query`` write into
the run's checkpoint.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Dict, Literal, Optional

import torch
from rich.markup import escape

from nerfstudio.utils.rich_utils import CONSOLE

from cues3d_ns.io import safe_io

TestMode = Literal["test", "val", "inference"]


def load_pipeline(config_path: Path, test_mode: TestMode = "inference"):
    """Load a trained Cues3D run (``config.yml``) like ns-viewer / ns-render do. Returns (config, pipeline, step).

    The checkpoint is the one next to ``config.yml`` (``RUN/nerfstudio_models``) when it is there: nerfstudio's
    ``eval_setup`` reads ``output_dir/experiment/method/timestamp`` as recorded at training time (relative to
    the directory ns-train ran in), so a copied or moved run would be read from its old place while our
    commands (vote, query) write their results next to the config they were given. There, without a ``load_step``,
    the newest complete checkpoint is loaded (a truncated latest one is skipped with a warning).

    Args:
        config_path: the run's ``config.yml``.
        test_mode: nerfstudio's ``eval_setup`` mode (``test``, ``val`` or ``inference``).
    """
    from nerfstudio.utils.eval_utils import eval_setup

    run_dir = Path(config_path).parent
    recorded = {}

    def checkpoints_next_to_config(config):
        if (run_dir / config.relative_model_dir).is_dir():
            names = ("output_dir", "experiment_name", "method_name", "timestamp")
            recorded.update({n: getattr(config, n) for n in names})
            # get_base_dir() is f"{output_dir}/{experiment_name}/{method_name}/{timestamp}"; empty parts vanish
            config.output_dir, config.experiment_name, config.method_name, config.timestamp = run_dir, "", "", ""
            if config.load_step is None:  # a truncated latest checkpoint is skipped, not fatal (io/safe_io.py)
                latest = safe_io.latest_complete_checkpoint(
                    run_dir / config.relative_model_dir,
                    warn=lambda m: CONSOLE.print(f"[bold yellow]Warning:[/bold yellow] {escape(m)}", soft_wrap=True))
                if latest is not None:
                    config.load_step = safe_io.checkpoint_step(latest)
        return config

    config, pipeline, _, step = eval_setup(Path(config_path), test_mode=test_mode,
                                           update_config_callback=checkpoints_next_to_config)
    for name, value in recorded.items():  # the config as it was recorded, for anything that reads it later
        setattr(config, name, value)
    pipeline.eval()
    return config, pipeline, step


def run_dir_of(config_path: Path) -> Path:
    """The run folder of a ``config.yml`` (where our commands write their results)."""
    return Path(config_path).parent


def instance_support(pipeline, instance_score: str):
    """What ``cues3d eval`` and ``cues3d export`` multiply each instance's mean probability by (``--instance-score``):
    the run's view support for ``view-support``, None (the probability alone) for ``probability`` and for a run that
    has not reached phase 2 (said once on the console).

    Args:
        pipeline: the loaded run's pipeline (its ``labels`` store holds the corrected maps M̃).
        instance_score: ``view-support`` or ``probability`` (:data:`cues3d_ns.core.geometry.InstanceScore`).

    Returns:
        (U,) float64 per instance id, or None.
    """
    if instance_score != "view-support":
        return None
    support = pipeline.labels.view_support(pipeline.model.config.num_instances)
    if support is None:
        CONSOLE.print("[yellow]The run has not reached phase 2 (no global instance IDs in its label maps): 3D "
                      "instances are scored by their mean rendered probability alone")
    return support


class RunSession:
    """One loaded run (see module docstring).

    Args:
        config_path: The run's ``config.yml``.
        test_mode: nerfstudio's ``eval_setup`` mode (``test`` loads the held-out split too).
        cache_renders: Keep rendered frames in memory (:attr:`render_cache`) so that several steps in this process
            render each view once. Only for small scenes: a 640x480 frame holds ~12 MB of renders.
    """

    def __init__(self, config_path: Path, test_mode: TestMode = "inference", cache_renders: bool = False) -> None:
        self.config_path = Path(config_path)
        self.config, self.pipeline, self.step = load_pipeline(self.config_path, test_mode=test_mode)
        self.render_cache: Optional[Dict[str, Any]] = {} if cache_renders else None
        self._clips: Dict[tuple, Any] = {}

    @property
    def run_dir(self) -> Path:
        return run_dir_of(self.config_path)

    def load_clip(self, model_name: str, checkpoint: Path, config_file: Optional[Path] = None):
        """CLIP on the model's device from a local weights file, loaded once per session."""
        from cues3d_ns.core.clip_features import load_clip

        device = str(self.pipeline.model.device)
        key = (model_name, str(checkpoint), device, str(config_file))
        if key not in self._clips:
            self._clips[key] = load_clip(model_name, checkpoint, device, config_file=config_file)
        return self._clips[key]

    def update_checkpoint(self, pipeline_entries: Dict[str, torch.Tensor]) -> Path:
        """Put ``pipeline_entries`` into the checkpoint this session loaded (step :attr:`step`), atomically.

        What our commands compute on a trained run (classes by ``cues3d vote``, instance features by ``cues3d
        query``) goes into its checkpoint so ns-viewer / ns-render see it; through ``safe_io.edit_checkpoint``
        only, because nerfstudio keeps just this one checkpoint: a kill or a full disk mid-write must not take the
        run with it.

        Args:
            pipeline_entries: pipeline state-dict key → tensor (stored detached, on the CPU).

        Returns:
            The checkpoint's path.
        """
        path = self.run_dir / self.config.relative_model_dir / f"step-{self.step:09d}.ckpt"
        return safe_io.edit_checkpoint(path, {k: v.detach().cpu() for k, v in pipeline_entries.items()})
