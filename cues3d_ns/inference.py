"""Old path (old imports name it); the module was split: session, rendering and voting in cues3d_ns.runs, pure geometry in cues3d_ns.core.geometry."""

from cues3d_ns.core.geometry import *  # noqa: F401,F403
from cues3d_ns.runs.render import *  # noqa: F401,F403
from cues3d_ns.runs.session import *  # noqa: F401,F403
from cues3d_ns.runs.voting import *  # noqa: F401,F403
