"""Fixed, deterministic colours for instance IDs (so the same ID has the same colour in every view and video)."""

from __future__ import annotations

import colorsys

import numpy as np


def instance_palette(num_ids: int) -> np.ndarray:
    """(num_ids, 3) float32 RGB in [0, 1]; ID 0 ("no instance") is black.

    Hues step by the golden ratio so neighbouring IDs get clearly different colours; saturation and value cycle
    a little so that more than a dozen IDs stay distinguishable.

    Args:
        num_ids: the number of IDs, 0 included (K+1 for instances 1..K).
    """
    colors = np.zeros((num_ids, 3), dtype=np.float32)
    for i in range(1, num_ids):
        hue = (i * 0.618033988749895) % 1.0
        sat = 0.55 + 0.45 * ((i * 7) % 5) / 4.0
        val = 0.65 + 0.35 * ((i * 3) % 4) / 3.0
        colors[i] = colorsys.hsv_to_rgb(hue, sat, val)
    return colors


def colorize_ids(ids: np.ndarray, num_ids: int | None = None) -> np.ndarray:
    """Map an integer ID map to uint8 RGB with :func:`instance_palette` (IDs beyond the palette wrap around)."""
    ids = np.asarray(ids).astype(np.int64)
    n = int(num_ids or max(int(ids.max(initial=0)) + 1, 2))
    palette = (instance_palette(n) * 255).round().astype(np.uint8)
    wrapped = np.where(ids > 0, (ids - 1) % (n - 1) + 1, 0)
    return palette[wrapped]
