"""nerfstudio's Trainer with resume stopping at the configured last iteration, and the method's post-training step.

nerfstudio 1.1.5 runs ``max_num_iterations`` *more* steps after loading a checkpoint (its loop is
``range(start, start + max_num_iterations)``), so a run resumed at step 25k of a 30k schedule would train to 55k and
the phase schedule would be meaningless. Here ``max_num_iterations`` is the index of the end of training, as users
expect from ns-train.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Type

from nerfstudio.engine.trainer import Trainer, TrainerConfig
from nerfstudio.utils.rich_utils import CONSOLE


@dataclass
class Cues3DTrainerConfig(TrainerConfig):
    """Trainer config for Cues3D (resume-safe iteration count)."""

    _target: Type = field(default_factory=lambda: Cues3DTrainer)


class Cues3DTrainer(Trainer):
    """Trainer whose resumed runs stop at ``max_num_iterations`` overall."""

    config: Cues3DTrainerConfig

    def train(self) -> None:
        total = self.config.max_num_iterations
        remaining = total - self._start_step
        if remaining <= 0:
            CONSOLE.print(f"[bold yellow]Checkpoint is already at step {self._start_step - 1} of {total}; nothing to train.")
            return
        self.config.max_num_iterations = remaining
        try:
            super().train()
        finally:
            self.config.max_num_iterations = total

    def _after_train(self) -> None:
        # Post-training steps of the method (multi-view semantic voting) run here, before nerfstudio saves the
        # final checkpoint (so what they add is in it, for ns-viewer / ns-render) and before, with --vis viewer,
        # it keeps the process alive serving the viewer: after super().train() would be never for viewer runs.
        if not self.stop_training and hasattr(self.pipeline, "after_training"):
            with self.train_lock:  # the viewer renders under this lock; voting changes what it shows
                self.pipeline.after_training(self.base_dir)
        super()._after_train()
