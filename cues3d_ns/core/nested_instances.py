"""Phase-3 targets without the segmenter's merges: carve nested instances out of their support's masks (no nerfstudio).

Beyond the paper. A class-agnostic segmenter often draws one mask over a small thing and the surface it rests on
(a book on a shelf, a cup on a table) in some views and two masks in others. Disambiguation gives the merged mask
the support's global ID (its 3D points are mostly the support's), so phase 3's cross-entropy trains the thing's
pixels as the support in those views and as the thing in the others; where the merged views are many, the support
wins and the thing disappears from the final render (README, session 26: six small things lost this way on the
demo capture). The 3D points tell the two apart: the thing's surface is occupied, in views where it has a mask of
its own, by a *smaller* instance. So a mask pixel whose 3D point lies in a voxel that a strictly smaller instance
occupies in at least ``min_views`` of its own views is left out of phase 3's targets (label 0, which the
cross-entropy ignores): neither the support nor the thing is trained there from that view, and the views where
the thing has its own mask decide.

The voxels are finer than phase 2's (a small thing spans one or two voxels of 0.05 model units, 10 cm on the demo
capture) and a pixel tests its own voxel only: a 3x3x3 neighbourhood of slack for depth noise carved a third of the demo capture's
targets, most of them on the right instance (README, session 27). Off by default: over three resumed pairs the rendered
AP25 rose on one capture and fell on two (same README section).

A pixel is never *relabelled* to the smaller instance: a wrong carve then costs only training signal, never a
wrong target.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, List, Sequence, Tuple

import numpy as np

from cues3d_ns.core.mask_extraction import resize_labels

_BITS = 21
"""Bits per axis of a packed voxel key (three axes in one int64)."""
_OFFSET = 1 << (_BITS - 1)
"""Added to each voxel coordinate so that keys are non-negative; coordinates must lie within +-(_OFFSET - 2)."""


@dataclass
class PixelVoxels:
    """The pixels of one view that gave a 3D point in phase 2, and the voxel of each point."""

    shape: Tuple[int, int]
    """(H, W) of the map phase 2 rendered (after phase2-downscale)."""
    pixels: np.ndarray
    """(P,) int64 flat indices into that map."""
    voxels: np.ndarray
    """(P, 3) int32 voxel coordinates ``floor(point / voxel_size)``."""

    @classmethod
    def from_points(cls, points: np.ndarray, selected: np.ndarray, voxel_size: float) -> "PixelVoxels":
        """From a view's (H, W, 3) back-projected points and the (H, W) bool of pixels that gave a point."""
        if not voxel_size > 0:
            raise ValueError("voxel_size must be > 0")
        pts = points.reshape(-1, 3)
        flat = np.flatnonzero(selected.ravel())
        xyz = pts[flat]
        finite = np.isfinite(xyz).all(axis=1)
        flat, xyz = flat[finite], xyz[finite]
        coords = np.floor(xyz / voxel_size)
        if coords.size and np.abs(coords).max() > _OFFSET - 2:
            raise ValueError(f"points lie more than {_OFFSET - 2} voxels from the origin; the voxel size is too small "
                             "for this scene")
        return cls(tuple(int(s) for s in selected.shape), flat.astype(np.int64), coords.astype(np.int32))


def _pack(coords: np.ndarray) -> np.ndarray:
    """(N, 3) voxel coordinates → (N,) int64 keys (21 bits per axis)."""
    c = coords.astype(np.int64) + _OFFSET
    return (c[:, 0] << (2 * _BITS)) | (c[:, 1] << _BITS) | c[:, 2]


def nested_pixels(labels: Sequence[np.ndarray], voxels: Sequence[np.ndarray], min_views: int) -> List[np.ndarray]:
    """Which pixels lie on a strictly smaller instance.

    An instance's size is the number of distinct voxels its pixels occupy over all views. A voxel is *owned* by an
    instance when pixels of that instance fall in it in at least ``min_views`` distinct views. A pixel of instance I
    is nested when its voxel is owned by an instance smaller than I.

    Args:
        labels: per view, (P_v,) int instance ID of each pixel (0 = no instance: never nested, owns nothing).
        voxels: per view, (P_v, 3) int voxel coordinates of each pixel's point.
        min_views: the views an instance needs in a voxel to own it (>= 1).

    Returns:
        Per view, (P_v,) bool.
    """
    if min_views < 1:
        raise ValueError("min_views must be >= 1")
    if len(labels) != len(voxels):
        raise ValueError("labels and voxels need one entry per view")
    counts = [len(lab) for lab in labels]
    for lab, vox in zip(labels, voxels):
        if len(lab) != len(vox):
            raise ValueError("each view needs one voxel per labelled pixel")
    if sum(counts) == 0:
        return [np.zeros(0, dtype=bool) for _ in labels]
    lab = np.concatenate([np.asarray(v, dtype=np.int64).ravel() for v in labels])
    key = np.concatenate([_pack(np.asarray(v).reshape(-1, 3)) for v in voxels])
    view = np.repeat(np.arange(len(labels), dtype=np.int64), counts)
    on = lab > 0
    inst, inst_inv = np.unique(lab[on], return_inverse=True)
    # distinct (instance, voxel) pairs and the distinct views of each: ownership, and each instance's size
    triples = np.unique(np.stack([inst_inv, key[on], view[on]], axis=1), axis=0)
    pk, pviews = np.unique(triples[:, :2], axis=0, return_counts=True)
    size = np.bincount(pk[:, 0], minlength=len(inst)).astype(np.float64)
    owned = pk[pviews >= min_views]
    if len(owned) == 0:
        return [np.zeros(n, dtype=bool) for n in counts]
    # smallest owner of each owned voxel
    owner_keys, owner_size = owned[:, 1], size[owned[:, 0]]
    order = np.lexsort((owner_size, owner_keys))
    owner_keys, owner_size = owner_keys[order], owner_size[order]
    first = np.concatenate(([True], owner_keys[1:] != owner_keys[:-1]))
    voxel_keys, smallest_owner = owner_keys[first], owner_size[first]
    # each labelled pixel: is the smallest owner of its voxel smaller than its own instance?
    at = np.minimum(np.searchsorted(voxel_keys, key[on]), len(voxel_keys) - 1)
    nested_on = (voxel_keys[at] == key[on]) & (smallest_owner[at] < size[inst_inv])
    nested = np.zeros(len(lab), dtype=bool)
    nested[on] = nested_on
    return np.split(nested, np.cumsum(counts)[:-1])


def carve_nested_instances(maps: Sequence[np.ndarray], pixel_voxels: Dict[int, PixelVoxels], min_views: int,
                           fill_radius: float) -> Tuple[List[np.ndarray], Dict[str, int]]:
    """Set to 0 the pixels of the corrected maps M̃ that lie on a strictly smaller instance (``nested_pixels``).

    Phase 2 gives points only for some pixels (a stride grid of large masks, pixels of usable depth, possibly at a
    reduced resolution), so the decision is made at those pixels, spread to each unrendered pixel of the same
    instance from its nearest decided pixel within ``fill_radius`` (pixels of the rendered map), and brought to the
    maps' resolution by nearest neighbour, only where the label there is the one decided on.

    Args:
        maps: per training view, the (H, W) corrected map M̃ (global IDs, 0 = none).
        pixel_voxels: per view index, the pixels that gave a point in phase 2 and their voxels; views without an
            entry are left as they are.
        min_views: see ``nested_pixels``.
        fill_radius: how far (in pixels of the rendered map) a decided pixel's verdict reaches undecided ones.

    Returns:
        The carved maps (new arrays; the inputs are not modified) and stats: ``carved_pixels`` (set to 0) and
        ``labelled_pixels`` (non-zero before carving), both at the maps' resolution, and ``carved_views``.
    """
    from scipy.ndimage import distance_transform_edt

    views = sorted(i for i in pixel_voxels if 0 <= i < len(maps))
    small = {i: resize_labels(maps[i], *pixel_voxels[i].shape).astype(np.int64) for i in views}
    labels = [small[i].ravel()[pixel_voxels[i].pixels] for i in views]
    verdicts = nested_pixels(labels, [pixel_voxels[i].voxels for i in views], min_views)
    out = [np.array(m, copy=True) for m in maps]
    carved_pixels, carved_views = 0, 0
    for i, verdict in zip(views, verdicts):
        if not verdict.any():
            continue
        pv = pixel_voxels[i]
        lab = small[i]
        decided = np.zeros(pv.shape, dtype=bool)
        decided.ravel()[pv.pixels] = True
        carve = np.zeros(pv.shape, dtype=bool)
        carve.ravel()[pv.pixels[verdict]] = True
        dist, (rows, cols) = distance_transform_edt(~decided, return_indices=True)
        near_carve = carve[rows, cols] & (lab[rows, cols] == lab) & (dist <= fill_radius) & (lab > 0)
        carve = np.where(decided, carve, near_carve)
        full = out[i]
        height, width = full.shape
        carve_full = resize_labels(carve.astype(np.uint8), height, width).astype(bool)
        carve_full &= (resize_labels(lab, height, width) == full) & (full > 0)
        carved_pixels += int(carve_full.sum())
        carved_views += 1
        full[carve_full] = 0
    labelled = int(sum(np.count_nonzero(m) for m in maps))
    return out, {"carved_pixels": carved_pixels, "labelled_pixels": labelled, "carved_views": carved_views}
