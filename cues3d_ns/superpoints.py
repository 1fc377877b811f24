"""Old path (old imports name it); the module was split: segmentation in cues3d_ns.core.superpoints, files in cues3d_ns.io.superpoints."""

from cues3d_ns.core.superpoints import *  # noqa: F401,F403
from cues3d_ns.io.superpoints import *  # noqa: F401,F403
