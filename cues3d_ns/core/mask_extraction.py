"""Phase 2, first half: NeRF-rendered 3D masks (paper Sec. 3.3.1) and the ID correction M̃ (no nerfstudio imports).

Per training view n the model renders a depth map D_n and an instance map M̄_n (consistent IDs, rough masks);
the 2D masks M_n (accurate, inconsistent IDs) are each filled with the rendered ID they overlap most (M̂_n, paper
Eq. 4), and each mask's pixels are back-projected with D_n into the model's world frame. Masks are then grouped
by their M̂ ID for disambiguation.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Dict, List, Sequence, Tuple

import numpy as np

if TYPE_CHECKING:
    from cues3d_ns.core.nested_instances import PixelVoxels
    from cues3d_ns.core.view_votes import ViewSurface


def majority_rendered_ids(mask_map: np.ndarray, rendered_ids: np.ndarray, ignore_zero: bool = False,
                          empty: int = 0) -> np.ndarray:
    """For every mask t of ``mask_map`` (1..T), the rendered ID u with the largest overlap (paper Eq. 4).

    Args:
        mask_map: (H, W) int label map M of the segmenter's masks, 0 = no mask.
        rendered_ids: (H, W) int map of the same view with the IDs to vote for (the rendered M̄, or a ground-truth
            instance map).
        ignore_zero: the value 0 of ``rendered_ids`` never wins (used to find a mask's ground-truth object, where 0 is
            "unannotated").
        empty: the value of masks with no (counted) pixels.

    Returns:
        An int64 array ``out`` of length T + 1 with ``out[t] = argmax_u |[M̄ = u] ∩ [M = t]|`` (ties → smaller u);
        ``out[0] = 0``.
    """
    t = mask_map.ravel().astype(np.int64)
    u = rendered_ids.ravel().astype(np.int64)
    num_t = int(t.max(initial=0)) + 1
    num_u = int(u.max(initial=0)) + 1
    counts = np.bincount(t * num_u + u, minlength=num_t * num_u).reshape(num_t, num_u)
    if ignore_zero:
        counts[:, 0] = 0
    out = counts.argmax(axis=1)  # argmax returns the first maximum → the smaller ID on ties
    out[counts.sum(axis=1) == 0] = empty
    out[0] = 0
    return out


def mask_gt_objects(masks: "MaskSet", mask_maps: Sequence[np.ndarray], gt_maps: Sequence[np.ndarray]) -> np.ndarray:
    """The ground-truth object of every mask of ``masks`` (majority GT instance, -1 if it covers none).

    Used to score the grouping before/after disambiguation with ARI/NMI (paper Tab. 7); -1 masks form one
    cluster in :func:`cues3d_ns.core.grouping_metrics.grouping_scores`.

    Args:
        masks: the masks, each with its frame and its ID in that frame's label map.
        mask_maps: per training view, the (H, W) int mask label map (0 = no mask).
        gt_maps: per training view, the (H, W) int ground-truth instance map (0 = unannotated).

    Returns:
        (len(masks),) int64 ground-truth instance ID of each mask, -1 where it covers no annotated pixel.
    """
    lut = {}
    out = np.full(len(masks), -1, dtype=np.int64)
    for i, (frame, mask_id) in enumerate(zip(masks.frame, masks.mask_id)):
        if frame not in lut:
            lut[frame] = majority_rendered_ids(mask_maps[frame], gt_maps[frame], ignore_zero=True, empty=-1)
        out[i] = lut[frame][mask_id]
    return out


@dataclass
class MaskSet:
    """All 2D masks of the training views as 3D point sets, in frame order (the input of ``disambiguate``)."""

    points: List[np.ndarray] = field(default_factory=list)
    """(Q_l, 3) float32 points of each mask, in the model's frame."""
    group_ids: List[int] = field(default_factory=list)
    """Rendered (M̂) ID of each mask."""
    frame: List[int] = field(default_factory=list)
    """Training image index of each mask."""
    mask_id: List[int] = field(default_factory=list)
    """ID of the mask in that image's label map."""
    area: List[int] = field(default_factory=list)
    """Pixel count of the mask."""
    surfaces: Dict[int, "ViewSurface"] = field(default_factory=dict)
    """Per training image its coarse rendered surface (``core.view_votes``), for the views' vote; kept only
    when that vote is on."""
    pixel_voxels: Dict[int, "PixelVoxels"] = field(default_factory=dict)
    """Per training image the pixels that gave a point and their voxels (``core.nested_instances``), for carving
    nested instances out of phase 3's targets; kept only when that is on."""

    def __len__(self) -> int:
        return len(self.points)

    def add_frame(self, frame: int, mask_map: np.ndarray, rendered_ids: np.ndarray, points: np.ndarray,
                  valid: np.ndarray | None = None, voxel_size: float | None = None,
                  rendered: np.ndarray | None = None, cluster_cell: float = 0.0,
                  cluster_min_share: float = 0.5) -> None:
        """Add the masks of one view.

        Args:
            mask_map: (H, W) per-image mask IDs (0 = none).
            rendered_ids: (H, W) rendered instance argmax.
            points: (H, W, 3) back-projected surface point of every pixel.
            valid: optional (H, W) bool of pixels with a usable depth (e.g. enough opacity).
            voxel_size: if given, keep one point (the voxel mean) per occupied voxel per mask already here, which
                bounds memory for hundreds of 640x480 views. ``disambiguate`` voxelizes with the same grid, so the
                occupied voxels are identical; only its count-weighted means become unweighted means of these.
            rendered: optional (H, W) bool of the pixels that were rendered (:func:`phase2_pixels`); the others
                neither vote for a mask's rendered ID nor give points, but still count in its area.
            cluster_cell, cluster_min_share: when ``cluster_cell`` > 0, each mask keeps only the points of its
                :func:`dominant_clusters` (before the voxel down-sampling).
        """
        from cues3d_ns.core.disambiguation import voxel_downsample  # local: keep this module importable alone

        votes_from = mask_map if rendered is None else np.where(rendered, mask_map, 0)
        majority = majority_rendered_ids(votes_from, rendered_ids)
        majority = np.pad(majority, (0, max(0, int(mask_map.max(initial=0)) + 1 - len(majority))))
        flat_ids = mask_map.ravel().astype(np.int64)
        flat_pts = points.reshape(-1, 3).astype(np.float32)
        keep = flat_ids > 0
        if valid is not None:
            keep &= valid.ravel()
        if rendered is not None:
            keep &= rendered.ravel()
        order = np.argsort(flat_ids[keep], kind="stable")
        ids_sorted = flat_ids[keep][order]
        pts_sorted = flat_pts[keep][order]
        present, starts = np.unique(ids_sorted, return_index=True)
        ends = np.append(starts[1:], len(ids_sorted))
        areas = np.bincount(flat_ids, minlength=len(majority))
        for t, s, e in zip(present.tolist(), starts.tolist(), ends.tolist()):
            pts = pts_sorted[s:e]
            if cluster_cell > 0:
                pts = pts[dominant_clusters(pts, cluster_cell, cluster_min_share)]
            if voxel_size:
                pts = voxel_downsample(pts, voxel_size).astype(np.float32)
            self.points.append(pts)
            self.group_ids.append(int(majority[t]))
            self.frame.append(frame)
            self.mask_id.append(t)
            self.area.append(int(areas[t]))


def corrected_maps(
    mask_maps: Sequence[np.ndarray],
    masks: MaskSet,
    new_ids: np.ndarray,
    max_instances: int,
    numbering: str = "area",
) -> Tuple[List[np.ndarray], dict]:
    """Rewrite the per-image maps into M̃ with globally unique IDs in 1..``max_instances``.

    Only the ``max_instances`` largest instances (total pixel area over all views, ties by ID) are kept (the others'
    pixels become 0, i.e. unlabeled), because the field has only U - 1 non-empty slots. Masks that were not in
    ``masks`` (no valid pixel) and masks whose new ID is 0 also become 0. The kept instances are numbered

    - ``area``: 1..K by decreasing area;
    - ``rendered``: each by the instance-field slot its masks rendered (``masks.group_ids``, M̂) where it can: one
      instance per slot, chosen by a linear assignment that maximises the pixel area whose ID stays what the field
      renders; an instance left without one of its slots (a rendered group split in two, or an ID already taken)
      gets the lowest free ID, larger instances first. The partition is the same as with ``area``; phase 3 then
      starts from a field that already renders most of M̃, instead of one whose every ID changed meaning.

    Args:
        mask_maps: per training view, the (H, W) int mask label map (0 = no mask).
        masks: the masks that have 3D points, with frame, mask ID and pixel area.
        new_ids: (len(masks),) the ID of each mask after disambiguation; masks with equal IDs are one instance.
        max_instances: the most instances kept, and the largest ID given.
        numbering: ``area`` or ``rendered`` (above).

    Returns:
        The corrected int16 maps, one per view, and a stats dict with ``instances`` (kept), ``instances_before_cap``,
        ``instances_dropped`` and ``masks_unlabelled`` (masks of new ID 0).
    """
    new_ids = np.asarray(new_ids, dtype=np.int64)
    areas = np.asarray(masks.area, dtype=np.int64)
    labelled = new_ids > 0  # ID 0: a mask phase 2 left without a label (e.g. absorb_unsupported's "drop")
    unique_ids, inverse = np.unique(new_ids[labelled], return_inverse=True)
    total_area = np.bincount(inverse, weights=areas[labelled], minlength=len(unique_ids))
    order = np.lexsort((unique_ids, -total_area))  # largest first, ties by ID: deterministic
    rank = np.empty(len(unique_ids), dtype=np.int64)
    rank[order] = np.arange(1, len(unique_ids) + 1)
    global_ids = np.zeros(len(new_ids), dtype=np.int64)
    global_ids[labelled] = rank[inverse]
    global_ids[global_ids > max_instances] = 0
    if numbering == "rendered":
        global_ids = rendered_slot_ids(global_ids, np.asarray(masks.group_ids, dtype=np.int64), areas, max_instances)
    elif numbering != "area":
        raise ValueError(f"numbering must be 'area' or 'rendered', got {numbering!r}")

    lut_by_frame = {}
    for frame, mask_id, gid in zip(masks.frame, masks.mask_id, global_ids.tolist()):
        lut_by_frame.setdefault(frame, {})[mask_id] = gid
    out = []
    for n, m in enumerate(mask_maps):
        lut = np.zeros(int(m.max(initial=0)) + 1, dtype=np.int16)
        for mask_id, gid in lut_by_frame.get(n, {}).items():
            lut[mask_id] = gid
        out.append(lut[m.astype(np.int64)])
    stats = {
        "instances": int(min(len(unique_ids), max_instances)),
        "instances_before_cap": int(len(unique_ids)),
        "instances_dropped": int(max(0, len(unique_ids) - max_instances)),
        "masks_unlabelled": int(np.count_nonzero(~labelled)),
    }
    return out, stats


def rendered_slot_ids(ranked: np.ndarray, slots: np.ndarray, areas: np.ndarray, max_id: int) -> np.ndarray:
    """Renumber instances 1..K (``ranked``, per mask; 0 = none) so that each keeps a rendered slot where it can.

    Args:
        ranked: (M,) per mask its instance, numbered 1..K by decreasing area (0: no instance).
        slots: (M,) per mask the slot it rendered in (M̂; <= 0 or > ``max_id``: none).
        areas: (M,) pixel area of each mask.
        max_id: the largest ID to give (K <= max_id).

    Returns:
        (M,) the new ID of each mask: per instance a distinct ID in 1..max_id (0 stays 0).
    """
    from scipy.optimize import linear_sum_assignment

    k = int(ranked.max(initial=0))
    if k == 0:
        return ranked.copy()
    ok = (ranked > 0) & (slots > 0) & (slots <= max_id)
    overlap = np.zeros((k, max_id), dtype=np.float64)
    np.add.at(overlap, (ranked[ok] - 1, slots[ok] - 1), areas[ok])
    rows, cols = linear_sum_assignment(overlap, maximize=True)
    new_id = np.zeros(k + 1, dtype=np.int64)
    kept = overlap[rows, cols] > 0  # an assignment to a slot none of its masks rendered keeps nothing
    new_id[rows[kept] + 1] = cols[kept] + 1
    free = np.setdiff1d(np.arange(1, max_id + 1), new_id[1:])
    rest = np.flatnonzero(new_id[1:] == 0) + 1  # in rank order: larger instances take the lower free IDs
    new_id[rest] = free[: len(rest)]
    return new_id[ranked]


# ---------------------------------------------------------------------------------------------- pixel filters
# Which pixels of a 2D mask become 3D points (phase 2). Each filter only removes points: the 2D label maps that
# are rewritten into M̃ keep every pixel of every mask.


def drop_small_pieces(mask_map: np.ndarray, min_pixels: int) -> np.ndarray:
    """``mask_map`` with every 8-connected piece of a mask smaller than ``min_pixels`` set to 0.

    A segmenter's mask often has specks far from its body (another object seen through a gap, a reflection);
    back-projected they land elsewhere in 3D and spoil the mask's overlap with its other views. The authors drop
    pieces under 50 pixels (at 640x480) before back-projection.

    Args:
        mask_map: (H, W) int label map, 0 = no mask; not modified (a copy is returned).
        min_pixels: pieces with fewer pixels are dropped; <= 1 keeps everything.
    """
    import cv2

    out = mask_map.copy()
    if min_pixels <= 1:
        return out
    for t in np.unique(mask_map):
        if t == 0:
            continue
        binary = (mask_map == t).astype(np.uint8)
        count, pieces, stats, _ = cv2.connectedComponentsWithStats(binary, connectivity=8)
        small = np.flatnonzero(stats[1:, cv2.CC_STAT_AREA] < min_pixels) + 1
        if len(small):
            out[np.isin(pieces, small)] = 0
    return out


def erode_masks(mask_map: np.ndarray, pixels: int) -> np.ndarray:
    """``mask_map`` with each mask shrunk by ``pixels``.

    A pixel keeps its ID only if every pixel within ``pixels`` (Chebyshev distance) has the same ID; the others become
    0. Mask boundaries are where the depth of a pixel most often belongs to the object behind.

    Args:
        mask_map: (H, W) int label map, 0 = no mask (IDs must fit in uint16); not modified.
        pixels: erosion radius in pixels; <= 0 returns a copy unchanged.
    """
    import cv2

    if pixels <= 0:
        return mask_map.copy()
    kernel = np.ones((2 * pixels + 1, 2 * pixels + 1), np.uint8)
    m = mask_map.astype(np.uint16)
    same = (cv2.erode(m, kernel) == m) & (cv2.dilate(m, kernel) == m)
    return np.where(same, mask_map, 0).astype(mask_map.dtype)


def usable_depth(accumulation: np.ndarray, depth: np.ndarray, expected_depth: np.ndarray, min_accumulation: float,
                 max_depth_gap: float = 0.0) -> np.ndarray:
    """(H, W) bool mask of the pixels whose rendered depth is a surface.

    Median and expected depth disagree where a ray's weight is split between a surface and a floater or the
    background, so neither depth is the surface.

    Args:
        accumulation: (H, W) rendered opacity.
        depth: (H, W) rendered median depth.
        expected_depth: (H, W) rendered expected depth, same units as ``depth``.
        min_accumulation: pixels need opacity ≥ this.
        max_depth_gap: when > 0, pixels also need ``|depth - expected_depth|`` ≤ this (depth units); 0 = no check.
    """
    keep = accumulation >= min_accumulation
    if max_depth_gap > 0:
        keep &= np.abs(depth - expected_depth) <= max_depth_gap
    return keep


def spare_emptied_masks(mask_map: np.ndarray, kept: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    """(H, W) bool: ``kept``, plus the ``fallback`` pixels of every mask that ``kept`` leaves without a pixel.

    A pixel filter should remove unreliable points, not whole views of an object: a mask left without a point leaves
    M̃ and so loses its label in phase 3. On the tabletop room the median/expected depth-gap test empties mostly the
    ceiling's masks (its rendered depth lies metres behind in every view), and the ceiling's 2D IoU dropped with them.

    Args:
        mask_map: (H, W) int mask label map (0 = no mask).
        kept: (H, W) bool, the pixels the strict test keeps.
        fallback: (H, W) bool, the pixels a looser test keeps (e.g. opacity alone).
    """
    labels = np.asarray(mask_map).astype(np.int64)
    size = int(labels.max(initial=0)) + 1
    emptied = (np.bincount(labels[kept], minlength=size) == 0) & (np.bincount(labels[fallback], minlength=size) > 0)
    emptied[0] = False
    return kept | (fallback & emptied[labels])


def dominant_clusters(points: np.ndarray, cell: float, min_share: float = 0.5) -> np.ndarray:
    """(Q,) bool of the points of one mask that lie in its dominant 3D clusters.

    The points are binned into a grid of edge ``cell``; occupied cells that touch (26-neighbourhood) form one cluster.
    A cluster is kept when it holds at least ``min_share`` x the points of the mask's largest cluster. Why: around a
    small object the rendered depth of a mask's border pixels is often the wall or floor behind it, a metre or more
    away. Those points are fewer than the object's, but spread over many voxels, and the tree's half-overlap rule counts
    voxels: on the tabletop room a toy's views ended up in 6 instances because such tails outnumbered the toy's own 1-3
    voxels (0.05 scene units). The
    background tail is a separate cluster with fewer points than the object and is dropped; an object's own surface,
    sampled densely, stays one cluster (a cell a few voxels wide bridges the gaps of sparsely sampled far surfaces).

    Args:
        points: (Q, 3) points of one mask; non-finite points are never kept.
        cell: grid edge, same units as ``points``; <= 0 keeps every finite point.
        min_share: clusters with fewer points than this x the largest cluster's are dropped (0 keeps all, 1 keeps
            the largest and its ties).

    Returns:
        (Q,) bool.
    """
    from scipy.sparse import coo_matrix  # local: scipy only where the filter runs
    from scipy.sparse.csgraph import connected_components

    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    finite = np.isfinite(points).all(axis=1)
    if cell <= 0 or finite.sum() <= 1:
        return finite
    keys = np.floor(points[finite] / cell).astype(np.int64)
    # Rank-compress each axis with gaps > 1 shortened to 2: adjacency (|difference| <= 1 per axis) is unchanged and
    # packed keys stay small whatever the extent (a far floater would otherwise overflow the packing).
    for axis in range(3):
        values, inverse = np.unique(keys[:, axis], return_inverse=True)
        steps = np.minimum(np.diff(values), 2)
        keys[:, axis] = np.concatenate(([1], 1 + np.cumsum(steps)))[inverse.reshape(-1)]
    dims = keys.max(axis=0) + 2
    packed = (keys[:, 0] * dims[1] + keys[:, 1]) * dims[2] + keys[:, 2]
    cells, inverse, counts = np.unique(packed, return_inverse=True, return_counts=True)
    rows, cols = [], []
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            for dz in (-1, 0, 1):
                offset = (dx * dims[1] + dy) * dims[2] + dz
                if offset <= 0:  # each neighbour pair once
                    continue
                j = np.searchsorted(cells, cells + offset)
                j[j >= len(cells)] = 0
                hit = cells[j] == cells + offset
                rows.append(np.flatnonzero(hit))
                cols.append(j[hit])
    r, c = np.concatenate(rows), np.concatenate(cols)
    graph = coo_matrix((np.ones(len(r), dtype=np.int8), (r, c)), shape=(len(cells), len(cells)))
    _, cluster = connected_components(graph, directed=False)
    size = np.bincount(cluster, weights=counts)
    keep_cell = size[cluster] >= min_share * size.max()
    out = np.zeros(len(points), dtype=bool)
    out[np.flatnonzero(finite)] = keep_cell[inverse.reshape(-1)]
    return out


def phase2_pixels(mask_map: np.ndarray, stride: int, full_mask_area: int) -> np.ndarray:
    """(H, W) bool of the pixels phase 2 renders for one view: no pixel outside the masks, every pixel of a mask
    smaller than ``full_mask_area``, and one pixel per ``stride`` x ``stride`` cell of the others.

    Why: each mask becomes one point per occupied voxel (5 cm), and at the resolutions NeRFs train at a pixel covers
    a fraction of a voxel, so a regular subset of a large mask's pixels occupies nearly the same voxels at a
    fraction of the rays; small masks, whose few voxels would be lost, keep every pixel.

    Args:
        mask_map: (H, W) int mask label map (0 = no mask).
        stride: keep pixels with ``row % stride == col % stride == 0`` of the large masks (a large mask that
            holds no such pixel keeps every pixel); 1 = every mask pixel.
        full_mask_area: masks with fewer pixels than this keep every pixel.

    Returns:
        (H, W) bool; ``mask_map > 0`` where it is True.
    """
    labelled = mask_map > 0
    if stride <= 1:
        return labelled
    ids = mask_map.astype(np.int64)
    area = np.bincount(ids.ravel())
    small = area[ids] < full_mask_area
    rows, cols = np.indices(mask_map.shape)
    grid = (rows % stride == 0) & (cols % stride == 0)
    chosen = labelled & (small | grid)
    # A large but thin mask can miss every grid pixel: it keeps all of its pixels instead of vanishing.
    missed = np.bincount(ids[chosen], minlength=len(area))[ids] == 0
    return chosen | (labelled & missed)


def resize_labels(mask_map: np.ndarray, height: int, width: int) -> np.ndarray:
    """Nearest-neighbour resize of a label map (phase 2 at a reduced resolution)."""
    import cv2

    if mask_map.shape == (height, width):
        return mask_map
    return cv2.resize(mask_map.astype(np.uint16), (width, height), interpolation=cv2.INTER_NEAREST).astype(mask_map.dtype)
