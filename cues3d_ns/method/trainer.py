"""nerfstudio's Trainer made safe to kill: atomic checkpoints, resume past a truncated one, resume stopping at the
configured last iteration, and the method's post-training step that can never cost the final checkpoint.

- **Resume overshoot.** nerfstudio 1.1.5 runs ``max_num_iterations`` *more* steps after loading a checkpoint (its
  loop is ``range(start, start + max_num_iterations)``), so a run resumed at step 25k of a 30k schedule would train
  to 55k and the phase schedule would be meaningless. Here ``max_num_iterations`` is the index of the end of
  training, as users expect from ns-train.
- **Atomic checkpoints.** nerfstudio writes ``step-N.ckpt`` in place and, by default, then deletes every other
  checkpoint: a kill or a full disk during the write leaves one truncated file and nothing else, i.e. the run is
  lost. ``save_checkpoint`` writes through :mod:`cues3d_ns.io.safe_io` (temporary file, fsync, rename), so at every
  instant a complete checkpoint exists; older ones are deleted only after the new one is in place.
- **Truncated checkpoints.** ``--load-dir`` resumes from the newest checkpoint that *loads*: one that does not
  (truncated by an older non-atomic writer, or copied half) is skipped with a warning naming it. With an explicit
  ``--load-step`` that very checkpoint must load (the user asked for it), else one line says why.
- **Post-training voting** (``pipeline.after_training``) runs before the final save so its result is in the
  checkpoint; an error in it is reported in one line and the final checkpoint is saved regardless.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, Type

from rich.markup import escape

from nerfstudio.engine.trainer import Trainer, TrainerConfig
from nerfstudio.utils.decorators import check_main_thread
from nerfstudio.utils.rich_utils import CONSOLE

from cues3d_ns.io import safe_io
from cues3d_ns.io.label_io import LabelDataError


class CheckpointError(LabelDataError):
    """A checkpoint given to resume from does not exist or does not load (reported in one line, no traceback)."""


def _warn(message: str) -> None:
    CONSOLE.print(f"[bold yellow]Warning:[/bold yellow] {escape(message)}", soft_wrap=True)


@dataclass
class Cues3DTrainerConfig(TrainerConfig):
    """Trainer config for Cues3D (resume-safe iteration count, atomic checkpoints)."""

    _target: Type = field(default_factory=lambda: Cues3DTrainer)


class Cues3DTrainer(Trainer):
    """Trainer whose resumed runs stop at ``max_num_iterations`` overall and whose checkpoints survive a kill."""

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

    # ------------------------------------------------------------------ checkpoints
    @check_main_thread
    def save_checkpoint(self, step: int) -> None:
        """nerfstudio's checkpoint (same name and content), written atomically; old ones deleted only afterwards."""
        ckpt_path: Path = self.checkpoint_dir / f"step-{step:09d}.ckpt"
        pipeline = self.pipeline.module if hasattr(self.pipeline, "module") else self.pipeline  # type: ignore
        state = {
            "step": step,
            "pipeline": pipeline.state_dict(),
            "optimizers": {k: v.state_dict() for (k, v) in self.optimizers.optimizers.items()},
            "schedulers": {k: v.state_dict() for (k, v) in self.optimizers.schedulers.items()},
            "scalers": self.grad_scaler.state_dict(),
        }
        safe_io.save_torch(ckpt_path, state)
        # Temporary files of an earlier, killed save (never a finished checkpoint) go too.
        for leftover in safe_io.leftover_temporaries(self.checkpoint_dir.parent):
            if leftover.name.startswith(".step-"):
                leftover.unlink(missing_ok=True)
        if self.config.save_only_latest_checkpoint:
            for f in self.checkpoint_dir.glob("*.ckpt"):
                if f != ckpt_path:
                    f.unlink()

    def _load_checkpoint(self) -> None:
        """Resume like nerfstudio, but from the newest checkpoint that loads (see the module docstring)."""
        load_dir = self.config.load_dir
        if load_dir is None and self.config.load_checkpoint is None:
            CONSOLE.print("No Nerfstudio checkpoint to load, so training from scratch.")
            return
        if load_dir is not None and self.config.load_step is None:
            try:
                path, state = safe_io.latest_loadable_checkpoint(Path(load_dir), warn=_warn)
            except FileNotFoundError as err:
                raise CheckpointError(f"--load-dir {err.strerror or err}") from None
        else:
            path = (Path(load_dir) / f"step-{self.config.load_step:09d}.ckpt" if load_dir is not None
                    else Path(self.config.load_checkpoint))
            if not path.is_file():
                raise CheckpointError(f"{path}: checkpoint does not exist")
            try:
                state = safe_io.load_torch(path)
            except Exception as err:
                reason = (str(err).splitlines() or [type(err).__name__])[0]
                raise CheckpointError(f"{path}: checkpoint does not load ({reason[:160]})") from None
        self._restore(path, state)

    def _restore(self, path: Path, state: Dict[str, Any]) -> None:
        try:
            self.pipeline.load_pipeline(state["pipeline"], state["step"])
        except LabelDataError as err:  # the label store does not match the training cameras (LabelStore in state.py)
            raise CheckpointError(f"{path}: {err}") from None
        self._start_step = state["step"] + 1
        self.optimizers.load_optimizers(state["optimizers"])
        if "schedulers" in state and self.config.load_scheduler:
            self.optimizers.load_schedulers(state["schedulers"])
        self.grad_scaler.load_state_dict(state["scalers"])
        CONSOLE.print(f"Done loading Nerfstudio checkpoint from {path}")

    # ------------------------------------------------------------------ after the last step
    def _after_train(self) -> None:
        # Post-training steps of the method (multi-view semantic voting) run here, before nerfstudio saves the
        # final checkpoint (so what they add is in it, for ns-viewer / ns-render) and before, with --vis viewer,
        # it keeps the process alive serving the viewer: after super().train() would be never for viewer runs.
        if not self.stop_training and hasattr(self.pipeline, "after_training"):
            try:
                with self.train_lock:  # the viewer renders under this lock; voting changes what it shows
                    self.pipeline.after_training(self.base_dir)
            except Exception as err:  # never lose the trained run to a post-processing error
                reason = (str(err).splitlines() or [""])[0]
                CONSOLE.print(
                    f"[bold red]Semantic voting after training failed:[/bold red] {type(err).__name__}: {escape(reason)} — "
                    "saving the final checkpoint without it; fix the input and run `cues3d vote --load-config "
                    f"{self.base_dir / 'config.yml'}`", soft_wrap=True)
        super()._after_train()
