"""Old path of ``cues3d_ns.core.mask_extraction`` (saved runs' config.yml and old imports name it): the same module object."""

import sys

from cues3d_ns.core import mask_extraction as _module

sys.modules[__name__] = _module
