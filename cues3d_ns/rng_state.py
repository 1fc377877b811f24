"""Old path of ``cues3d_ns.method.state`` (saved runs' config.yml and old imports name it): the same module object."""

import sys

from cues3d_ns.method import state as _module

sys.modules[__name__] = _module
