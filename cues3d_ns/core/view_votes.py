"""Which views keep two instances apart and which views put them in one mask (phase 2, beyond the paper).

A segmenter that splits a table into two masks in a few views and a cup standing on that table look the same to
the tree's 3D test: both pieces lie within ``tau_d`` of each other.  The views tell them apart.  A view where both
instances have their own masks *separates* them.  A view where only one of them has a mask *joins* them when the
other one's 3D points, seen from that view, lie on that mask's rendered surface: the segmenter drew one mask over
both there.  A split table is joined by every view that drew it whole; a cup is joined by no view, because wherever
it is seen it has its own mask, and where it has none it is out of the frame or hidden (its points do not lie on
any rendered surface of that view, so the view has no say).  A view where only one of them has a mask also
separates them when the other's points lie on a mask of that view which is the other seen from there: the tree
compares a cup mask of one view with the table mask of another long before it holds the cup's masks of both.
Two instances are kept apart when more views separate than join them (:func:`kept_apart`).

Each training view is kept coarsely (:class:`ViewSurface`: per cell of a few pixels the nearest rendered mask
pixel's distance and mask ID) so that hundreds of 640x480 views stay small.  Pure numpy, no nerfstudio.
"""

from __future__ import annotations

import math
from typing import Callable, Dict, Iterable, Mapping, NamedTuple, Optional, Sequence, Set, Tuple

import numpy as np
from scipy.spatial import cKDTree

from cues3d_ns.core.geometry import project_points, visible_pixels

__all__ = ["ViewSurface", "kept_apart", "masks_by_view", "points_surface", "surface_cell", "view_evidence",
           "view_surface"]

MAX_SURFACE_SIDE = 160
"""Longest side of a :class:`ViewSurface` grid (cells of several pixels above it)."""
MIN_VISIBLE_POINTS = 3
"""A view has a say on a pair only when at least this many of the other instance's points lie on its surface."""
MAX_VOTE_POINTS = 20000
"""Points of one instance projected per view (an evenly spaced subset above it)."""


class ViewSurface(NamedTuple):
    """What one training view rendered inside its masks, on a grid of ``cell`` x ``cell`` pixel cells."""

    c2w: np.ndarray
    """(3, 4) nerfstudio camera-to-world (OpenGL: x right, y up, looking along -z), frame of the points."""
    intrinsics: Tuple[float, float, float, float]
    """(fx, fy, cx, cy) of the cell grid (the view's, divided by the cell size)."""
    distance: np.ndarray
    """(h, w) float32 distance along the ray of the nearest usable mask pixel of each cell; NaN: none."""
    mask_id: np.ndarray
    """(h, w) int32 mask ID of that pixel (0 where ``distance`` is NaN)."""


def surface_cell(height: int, width: int, stride: int = 1) -> int:
    """Cell size (px) of a view's :class:`ViewSurface`: at least the phase-2 pixel stride (one rendered pixel per
    cell of a large mask) and large enough that the grid's longest side is at most ``MAX_SURFACE_SIDE``."""
    return max(1, int(stride), math.ceil(max(height, width) / MAX_SURFACE_SIDE))


def _nearest_per_cell(keys: np.ndarray, dist: np.ndarray, ids: np.ndarray, height: int,
                      width: int) -> Tuple[np.ndarray, np.ndarray]:
    """Z-buffer: per cell of an (height, width) grid the distance and ID of its nearest entry (NaN / 0: none)."""
    order = np.lexsort((dist, keys))  # per cell, nearest first
    first = order[np.unique(keys[order], return_index=True)[1]]
    distance = np.full(height * width, np.nan, dtype=np.float32)
    mask_id = np.zeros(height * width, dtype=np.int32)
    distance[keys[first]] = dist[first]
    mask_id[keys[first]] = ids[first]
    return distance.reshape(height, width), mask_id.reshape(height, width)


def view_surface(c2w: np.ndarray, intrinsics: Sequence[float], points: np.ndarray, mask_map: np.ndarray,
                 valid: np.ndarray, cell: int) -> ViewSurface:
    """Coarse surface of one view from its back-projected mask pixels.

    Args:
        c2w: (3, 4) camera-to-world of the view.
        intrinsics: (fx, fy, cx, cy) in pixels of ``points``' grid.
        points: (H, W, 3) back-projected surface point per pixel (same frame as ``c2w``).
        mask_map: (H, W) mask IDs (0 = no mask).
        valid: (H, W) bool, pixels whose point is usable (rendered, inside a mask, enough opacity).
        cell: cell size in pixels (:func:`surface_cell`).
    """
    height, width = mask_map.shape
    if points.shape[:2] != (height, width) or valid.shape != (height, width):
        raise ValueError(f"points {points.shape[:2]}, valid {valid.shape} and mask map {mask_map.shape} differ")
    h, w = math.ceil(height / cell), math.ceil(width / cell)
    c2w = np.asarray(c2w, dtype=np.float64)[:3, :4]
    rows, cols = np.nonzero(valid & (mask_map > 0))
    dist = np.linalg.norm(points[rows, cols].astype(np.float64) - c2w[:, 3], axis=1)
    ok = np.isfinite(dist)
    rows, cols, dist = rows[ok], cols[ok], dist[ok]
    distance, ids = _nearest_per_cell((rows // cell) * w + cols // cell, dist, mask_map[rows, cols], h, w)
    fx, fy, cx, cy = (float(v) for v in intrinsics)
    return ViewSurface(c2w=c2w, intrinsics=(fx / cell, fy / cell, cx / cell, cy / cell), distance=distance,
                       mask_id=ids)


def points_surface(c2w: np.ndarray, intrinsics: Sequence[float], points: np.ndarray, mask_ids: np.ndarray,
                   height: int, width: int) -> ViewSurface:
    """The :class:`ViewSurface` a view of labelled 3D points draws: per pixel the nearest point inside the image.

    For views that were never rendered (a benchmark's synthetic masks): each cell is one pixel of ``intrinsics``.

    Args:
        c2w: (3, 4) camera-to-world of the view.
        intrinsics: (fx, fy, cx, cy) in pixels.
        points: (N, 3) points, same frame as ``c2w``.
        mask_ids: (N,) mask ID of each point (> 0).
        height, width: image size in pixels.
    """
    c2w = np.asarray(c2w, dtype=np.float64)[:3, :4]
    fx, fy, cx, cy = (float(v) for v in intrinsics)
    idx, rows, cols, dist = project_points(points, c2w, (fx, fy, cx, cy), height, width)
    distance, ids = _nearest_per_cell(rows * width + cols, dist, np.asarray(mask_ids)[idx], height, width)
    return ViewSurface(c2w=c2w, intrinsics=(fx, fy, cx, cy), distance=distance, mask_id=ids)


def _subset(points: np.ndarray) -> np.ndarray:
    points = points[np.isfinite(points).all(axis=1)]
    if points.shape[0] > MAX_VOTE_POINTS:
        points = points[np.linspace(0, points.shape[0] - 1, MAX_VOTE_POINTS).round().astype(np.int64)]
    return points


def view_evidence(points_a: np.ndarray, masks_a: Mapping[int, Set[int]], points_b: np.ndarray,
                  masks_b: Mapping[int, Set[int]], surfaces: Mapping[int, ViewSurface], tolerance: float,
                  min_share: float = 0.5,
                  mask_points: Optional[Callable[[int, int], Optional[np.ndarray]]] = None) -> Tuple[int, int]:
    """``(separating, joining)``: how many views drew the two instances apart and how many drew them as one mask.

    A view where both have masks separates them.  In a view where only ``a`` has masks, ``b``'s points are looked
    at from that view: the view has a say when at least ``MIN_VISIBLE_POINTS`` of them lie on its rendered surface
    (within ``tolerance`` of the distance rendered at their cell); it *joins* the pair when at least ``min_share`` of
    those lie on one of ``a``'s masks there.  With ``mask_points`` it also *separates* the pair when at least
    ``min_share`` lie on one other mask of that view which is ``b`` seen from there -- at least ``min_share`` of that
    mask's own points lie within ``tolerance`` of ``b``'s (``b``'s own mask of a view that ``b`` does not hold yet:
    the cup of view 3 meets the table of view 7 alone, and view 7 drew the cup apart).  A larger mask that ``b`` is
    only part of (another piece of a floor the segmenter cut differently in each view) has no say.  The same with
    ``a`` and ``b`` exchanged.  Views without a surface only count when both have masks.

    Args:
        points_a, points_b: (N, 3) points of each instance (all its masks), frame of the surfaces.
        masks_a, masks_b: per view (frame index) the mask IDs of each instance there.
        surfaces: per view its :class:`ViewSurface`.
        tolerance: distance along the ray within which a point lies on a surface (``tau_d``).
        mask_points: ``(view, mask ID) -> (M, 3)`` points of any mask (None: unknown), for the separating test.
    """
    separating = len(set(masks_a) & set(masks_b))
    joining = 0
    for host, guest_points, guest in ((masks_a, points_b, masks_b), (masks_b, points_a, masks_a)):
        guest_points = _subset(np.asarray(guest_points).reshape(-1, 3))
        guest_tree = None
        for view, ids in host.items():
            if view in guest or view not in surfaces or not guest_points.shape[0]:
                continue
            s = surfaces[view]
            _, rows, cols = visible_pixels(guest_points, s.c2w, s.intrinsics, s.distance, tolerance)
            n = rows.shape[0]
            if n < MIN_VISIBLE_POINTS:
                continue
            under = s.mask_id[rows, cols]
            on_host = np.isin(under, np.fromiter(ids, dtype=np.int64))
            if np.count_nonzero(on_host) >= min_share * n:
                joining += 1
                continue
            if mask_points is None:
                continue
            other, count = np.unique(under[~on_host & (under > 0)], return_counts=True)
            if not other.shape[0] or count.max() < min_share * n:
                continue
            theirs = mask_points(view, int(other[count.argmax()]))
            if theirs is None or not theirs.shape[0]:
                continue
            if guest_tree is None:
                guest_tree = cKDTree(guest_points)
            dist, _ = guest_tree.query(theirs, k=1, distance_upper_bound=tolerance)
            if np.count_nonzero(dist < tolerance) >= min_share * theirs.shape[0]:
                separating += 1
    return separating, joining


def kept_apart(evidence: Tuple[int, int], min_separating: int) -> bool:
    """The vote: apart when at least ``min_separating`` views separate the pair and more views separate than join."""
    separating, joining = evidence
    return separating >= max(1, min_separating) and separating > joining


def masks_by_view(frames: Iterable[int], mask_ids: Iterable[int]) -> Dict[int, Set[int]]:
    """Per view the set of mask IDs, from parallel per-mask sequences."""
    out: Dict[int, Set[int]] = {}
    for f, m in zip(frames, mask_ids):
        out.setdefault(int(f), set()).add(int(m))
    return out
