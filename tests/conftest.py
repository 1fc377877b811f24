"""Helpers shared by the test folders (core, io, data, method, runs, e2e): where this environment's commands are
(``BIN``), the subprocess runner (``run``) and one tiny synthetic scene for the whole session (``tiny_scene``).

The end-to-end tests import ``BIN``, ``ENV`` and ``run`` from here (``tests/`` is on pytest's pythonpath).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path
from typing import Dict, Optional, Sequence

import pytest

BIN = Path(sys.executable).parent
"""The folder of this environment's ``ns-train``, ``ns-render``, ``ns-viewer`` and ``cues3d``."""
ENV = {**os.environ, "PYTHONWARNINGS": "ignore", "COLUMNS": "200"}
"""The environment of the commands: no warnings in their output, wide enough for rich's tables."""


def run(cmd: Sequence, timeout: float = 600, check: bool = False,
        env: Optional[Dict[str, str]] = None) -> subprocess.CompletedProcess:
    """Run a command (any path-like parts), capturing its output as text.

    Args:
        cmd: The command and its arguments.
        timeout: Seconds before the command is killed (``subprocess.TimeoutExpired``).
        check: Raise an ``AssertionError`` with the end of its output when the command fails.
        env: The command's environment (default: :data:`ENV`).
    """
    proc = subprocess.run([str(c) for c in cmd], capture_output=True, text=True, env=env or ENV, timeout=timeout)
    if check and proc.returncode != 0:
        name = " ".join(Path(str(c)).name if i == 0 else str(c) for i, c in enumerate(cmd[:2]))
        raise AssertionError(f"{name} failed ({proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
    return proc


@pytest.fixture(scope="session")
def tiny_scene(tmp_path_factory) -> Path:
    """The demo room as 12 frames of 64x48 (``cues3d synth``), generated once per session. Tests must not write
    into it (copy it first)."""
    out = tmp_path_factory.mktemp("tiny_scene")
    run([BIN / "cues3d", "synth", "--output", out, "--frames", "12", "--width", "64", "--height", "48"], check=True)
    return out
