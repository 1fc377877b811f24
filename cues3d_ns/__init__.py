"""cues3d-ns: the Cues3D method (3D instance/panoptic segmentation from posed RGB) as a nerfstudio plugin.

Importing the package registers numpy's scalar and dtype classes as safe for ``torch.load``: torch >= 2.6 loads
with ``weights_only=True`` by default and rejects the numpy scalars nerfstudio puts into checkpoints, which would
break resume, ns-viewer, ns-render and ns-export. nerfstudio imports every registered plugin on each ns-* command,
so doing it here covers all of them.
"""

from __future__ import annotations

__version__ = "0.1.0"


def _register_numpy_safe_globals() -> None:
    try:
        import numpy as np
        import torch.serialization as serialization
    except ImportError:  # pragma: no cover - torch is a hard dependency, but keep the package importable
        return
    if not hasattr(serialization, "add_safe_globals"):
        return
    try:
        from numpy._core.multiarray import scalar  # numpy >= 2
    except ImportError:
        from numpy.core.multiarray import scalar  # numpy 1.x
    dtype_classes = [type(np.dtype(t)) for t in (np.float16, np.float32, np.float64, np.int8, np.int16, np.int32,
                                                 np.int64, np.uint8, np.uint16, np.uint32, np.uint64, np.bool_)]
    serialization.add_safe_globals([scalar, np.dtype, *dtype_classes])


def _install_data_error_hook() -> None:
    """Report bad user input (``LabelDataError``: a named file and its problem) without a traceback.

    Such errors are raised before training starts, from inside ns-train's call stack; a one-line message naming
    the file is what the user needs. Every other exception goes to the previous hook unchanged.
    """
    import sys

    previous = sys.excepthook

    def hook(exc_type, exc, tb):
        from cues3d_ns.io.label_io import LabelDataError

        if issubclass(exc_type, LabelDataError):
            sys.stderr.write(f"cues3d: bad input: {exc}\n")
            return
        previous(exc_type, exc, tb)

    sys.excepthook = hook


_register_numpy_safe_globals()
_install_data_error_hook()
