"""nerfstudio's Trainer with resume stopping at the configured last iteration.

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
        # Post-training steps of the method (multi-view semantic voting); what they add to the model is saved
        # into the final checkpoint, so ns-viewer / ns-render can show it.
        if not self.stop_training and hasattr(self.pipeline, "after_training") and self.pipeline.after_training(self.base_dir):
            self.save_checkpoint(self.step)
