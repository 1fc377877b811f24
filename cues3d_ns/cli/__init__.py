"""The ``cues3d`` command (tyro): each command parses its arguments, calls one function and prints.

``cues3d_ns.cli:entrypoint`` is the console script; the command classes are importable from here."""

from cues3d_ns.cli.main import *  # noqa: F401,F403
from cues3d_ns.cli.main import entrypoint  # noqa: F401
