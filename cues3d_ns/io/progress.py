"""Progress bars for the long loops over frames (converters, mask import, SAM, CLIP): description, bar, done/total,
elapsed time and ETA, on nerfstudio's console when nerfstudio is installed (so bars and its log lines share one
console) when nerfstudio is loaded, else on a plain rich console — the data layer never imports nerfstudio.

Bars are transient: once a loop finishes its bar disappears and the summary table printed after it stays.
"""

from __future__ import annotations

import sys
from typing import Iterable, Iterator, Optional, TypeVar

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

T = TypeVar("T")
_FALLBACK: Optional[Console] = None


def console() -> Console:
    """nerfstudio's ``CONSOLE`` when nerfstudio is loaded (every ``cues3d`` and ``ns-*`` command loads it), else one
    shared rich console: this layer never imports nerfstudio itself."""
    global _FALLBACK
    rich_utils = sys.modules.get("nerfstudio.utils.rich_utils")
    if rich_utils is not None:
        return rich_utils.CONSOLE
    if _FALLBACK is None:
        _FALLBACK = Console()
    return _FALLBACK


def progress_bar(transient: bool = True, disable: bool = False) -> Progress:
    """A rich ``Progress`` with counts and ETA; add tasks with ``add_task(description, total=N)``."""
    return Progress(TextColumn("[progress.description]{task.description}"), BarColumn(), MofNCompleteColumn(),
                    TimeElapsedColumn(), TimeRemainingColumn(), console=console(), transient=transient,
                    disable=disable)


def track(items: Iterable[T], description: str, total: Optional[int] = None, enabled: bool = True) -> Iterator[T]:
    """Iterate ``items`` with a progress bar (``total`` defaults to ``len(items)``); ``enabled=False`` shows none."""
    if total is None and hasattr(items, "__len__"):
        total = len(items)  # type: ignore[arg-type]
    with progress_bar(disable=not enabled) as progress:
        task = progress.add_task(description, total=total)
        for item in items:
            yield item
            progress.advance(task)
