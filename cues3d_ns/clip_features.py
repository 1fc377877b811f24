"""Old path of ``cues3d_ns.core.clip_features`` (saved runs' config.yml and old imports name it): the same module object."""

import sys

from cues3d_ns.core import clip_features as _module

sys.modules[__name__] = _module
