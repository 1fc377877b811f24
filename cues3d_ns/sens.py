"""Old path of ``cues3d_ns.data.sens`` (saved runs' config.yml and old imports name it): the same module object."""

import sys

from cues3d_ns.data import sens as _module

sys.modules[__name__] = _module
