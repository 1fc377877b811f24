"""Keep freed memory inside a CPU process (glibc's malloc), so the large tensors of each step reuse resident pages.

Every chunk of a render and every training step allocates and frees tensors of megabytes: the proposal networks'
hash-grid corners alone are 8 × samples × levels × 2 floats (84 MB for a 4,096-ray chunk of cues3d-tiny), the
instance MLP's activations 32 MB. glibc gives a block above its mmap threshold a mapping of its own and unmaps it on
free, and gives the top of the heap back to the OS above its trim threshold; the next allocation of that size then
faults in fresh zeroed pages, one 4 KiB page at a time. In a profile of a cues3d-tiny render (trained demo run,
160×120 view) that page faulting, booked on the first op to write each new output (``aten::fill_`` inside
``index_select``, the bias ``copy_`` of ``addmm``, ``relu``), was about a third of the render.

Raising both thresholds (``mallopt(M_MMAP_THRESHOLD)``, ``mallopt(M_TRIM_THRESHOLD)``) makes freed blocks stay in the
process's heap for the next step: the same values, a render ~1.5× faster (README "Speed"). The cost is that the
process keeps its peak heap until it exits instead of shrinking between steps. Setting only the trim threshold
would be much worse than either (glibc then stops adapting its mmap threshold and maps every block above 128 KiB:
a render 2.3× slower), so this sets both or neither.

Process-wide like ``torch.use_deterministic_algorithms``; glibc only (elsewhere, and when the user set glibc's own
``MALLOC_*_`` variables or ``GLIBC_TUNABLES``, it leaves malloc alone). Imports nothing above the standard library.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys

# glibc's mallopt parameters (malloc.h).
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
# Blocks up to 1 GiB come from the heap; the heap's top is never given back (mallopt takes an int).
MMAP_THRESHOLD_BYTES = 1 << 30
TRIM_THRESHOLD_BYTES = (1 << 31) - 1
_USER_SETTINGS = ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_", "MALLOC_TOP_PAD_", "GLIBC_TUNABLES")

_state = {"done": None}


def wanted(setting: str, device_type: str) -> bool:
    """Whether ``--pipeline.keep-freed-memory`` (``auto`` / ``on`` / ``off``) asks for it on this device type."""
    return setting == "on" or (setting == "auto" and device_type == "cpu")


def keep_freed_memory() -> str:
    """Raise glibc's mmap and trim thresholds for this process, once; returns what was done (for the log).

    Returns:
        ``"kept"`` when both thresholds were set (now or by an earlier call), otherwise why not.
    """
    if _state["done"] is not None:
        return _state["done"]
    user = [name for name in _USER_SETTINGS if name in os.environ]
    if user:
        result = f"left to the user's {user[0]}"
    elif not sys.platform.startswith("linux"):
        result = "not glibc"
    else:
        result = _set_thresholds()
    _state["done"] = result
    return result


def _set_thresholds() -> str:
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
        gnu_get_libc_version = libc.gnu_get_libc_version  # absent from musl and other C libraries
    except (OSError, AttributeError):
        return "not glibc"
    del gnu_get_libc_version
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt.restype = ctypes.c_int
    # mmap threshold first: setting the trim threshold alone would stop glibc adapting the mmap threshold.
    if not mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES):
        return "glibc refused the mmap threshold"
    if not mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES):
        return "glibc refused the trim threshold"
    return "kept"
