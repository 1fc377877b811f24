"""Old path (old imports name it); the module was split: writers in cues3d_ns.io.export, PLY in cues3d_ns.io.ply."""

from cues3d_ns.io.export import *  # noqa: F401,F403
from cues3d_ns.io.ply import *  # noqa: F401,F403
