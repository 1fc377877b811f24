"""Old path of ``cues3d_ns.io.label_io`` (saved runs' config.yml and old imports name it): the same module object."""

import sys

from cues3d_ns.io import label_io as _module

sys.modules[__name__] = _module
