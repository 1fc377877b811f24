"""``cues3d batch``: many scenes, one Ray task each (``cues3d_ns.runs.batch``)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Optional, Tuple

import tyro

from cues3d_ns.runs.batch import BatchError, run_batch


@dataclass
class Batch:
    """Train and evaluate many scenes, one Ray task per scene (local machine or Ray cluster); per-scene tables at the end."""

    scenes: Path
    """Scene list: one prepared scene folder per line, or DATASET:SRC masks=FORMAT:FOLDER lines (docs/batch.md)."""
    output: Path
    """Output folder: DIR/<scene>/ per scene, DIR/summary.md|.csv, DIR/batch.json. On a cluster: shared storage."""
    ns_train_args: tyro.conf.Positional[Tuple[str, ...]] = ()
    """Extra ns-train arguments for every scene, after `--` (e.g. -- --max-num-iterations 3000)."""
    method: Literal["cues3d", "cues3d-tiny"] = "cues3d"
    """ns-train method."""
    address: str = "local"
    """Ray: 'local' starts one on this machine for this command; 'auto' joins this node's cluster; 'ray://HEAD:10001' connects to one."""
    gpus_per_scene: float = 1.0
    """GPUs each scene's task asks Ray for (0 = train on CPU; 0.5 = two scenes share a GPU)."""
    cpus_per_scene: float = 1.0
    """CPU cores each scene's task asks Ray for (also its torch threads)."""
    max_retries: int = 0
    """Retries of a scene after a failure a retry may fix (crash, lost node); bad input is not retried."""
    eval_args: str = ""
    """Extra arguments for cues3d eval, one quoted string (e.g. --eval-args='--per-class')."""
    local_cpus: Optional[int] = None
    """--address local only: CPUs the local Ray instance offers (default: all of this machine's)."""
    object_store_mb: int = 100
    """--address local only: Ray object store size in MiB (the tasks pass only small results)."""

    def main(self) -> None:
        from nerfstudio.utils.rich_utils import CONSOLE

        try:
            code = run_batch(self, CONSOLE)
        except BatchError as err:
            raise SystemExit(f"cues3d batch: {err}") from None
        except KeyboardInterrupt:  # before the tasks were submitted: nothing is running
            raise SystemExit(130) from None
        if code:
            raise SystemExit(code)
