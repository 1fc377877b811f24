"""Old path of ``cues3d_ns.method.pipeline`` (saved runs' config.yml and old imports name it): the same module object."""

import sys

from cues3d_ns.method import pipeline as _module

sys.modules[__name__] = _module
