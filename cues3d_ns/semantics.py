"""Old path (old imports name it); the module was split: voting in cues3d_ns.core.semantics, the votes files in cues3d_ns.io.votes."""

from cues3d_ns.core.semantics import *  # noqa: F401,F403
from cues3d_ns.io.votes import *  # noqa: F401,F403
