"""Old path of ``cues3d_ns.method.rng_state`` (saved runs' config.yml and old imports name it): the same module object."""

import sys

from cues3d_ns.method import rng_state as _module

sys.modules[__name__] = _module
