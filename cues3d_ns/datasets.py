"""Old path (old imports name it); the module was split: cues3d_ns.data.convert (common, scannet, replica,
scannetpp), PLY in cues3d_ns.io.ply, the commands in cues3d_ns.cli.convert."""

from cues3d_ns.cli.convert import *  # noqa: F401,F403
from cues3d_ns.data.convert.common import *  # noqa: F401,F403
from cues3d_ns.data.convert.replica import *  # noqa: F401,F403
from cues3d_ns.data.convert.scannet import *  # noqa: F401,F403
from cues3d_ns.data.convert.scannetpp import *  # noqa: F401,F403
from cues3d_ns.io.ply import *  # noqa: F401,F403
