"""Optional extras: the packages only some commands need, and the one-line message when one is missing.

``pyproject.toml`` declares them: ``[clip]`` (open_clip_torch: ``cues3d vote --clip-checkpoint``, ``cues3d query``,
the viewer's text box) and ``[sam]`` (segment-anything: ``cues3d masks sam``). The pip line names the exact pinned
package, so it works for a source checkout and an installed wheel alike.
"""

from __future__ import annotations

import importlib
from types import ModuleType

__all__ = ["EXTRAS", "MissingExtraError", "import_extra"]

# extra -> (module imported, pip requirement as pinned in pyproject.toml)
EXTRAS = {
    "clip": ("open_clip", "open_clip_torch==2.32.0"),
    "sam": ("segment_anything", "segment-anything==1.0"),
}


class MissingExtraError(ImportError):
    """An optional package is not installed; the message is one line with the pip command (``cues3d`` prints only
    that line)."""


def import_extra(extra: str, what: str) -> ModuleType:
    """``import`` the module of ``extra``, or raise :class:`MissingExtraError` saying ``what`` needs it."""
    module, requirement = EXTRAS[extra]
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as err:
        if (err.name or "").split(".")[0] != module:  # installed, but one of *its* imports is broken: say that
            raise
        raise MissingExtraError(f"{what} needs the optional [{extra}] extra: pip install '{requirement}' "
                                f"(or pip install -e '.[{extra}]' in a source checkout)") from err
