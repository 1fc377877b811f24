"""Pure geometry on points and label arrays (numpy only): frames of reference, visibility in a pinhole view, voxel
and row majorities, per-instance scores.

Coordinates: the model works in nerfstudio's normalised frame ``p_model = s · (R p + t)`` (``dataparser_transform``
= [R | t], ``dataparser_scale`` = s); everything written for users is in the input data's frame and units.
"""

from __future__ import annotations

from typing import Iterable, Literal, Optional, Tuple

import numpy as np


def camera_intrinsics(camera) -> Tuple[float, float, float, float]:
    """(fx, fy, cx, cy) in pixels of one camera given as tensors or arrays ``fx``, ``fy``, ``cx``, ``cy`` (a nerfstudio
    ``Cameras`` of one camera; read by attribute, so this layer needs no nerfstudio)."""
    return tuple(float(getattr(camera, k).reshape(-1)[0]) for k in ("fx", "fy", "cx", "cy"))


def to_input_frame(points_model: np.ndarray, transform: np.ndarray, scale: float) -> np.ndarray:
    """Model frame → the input data's frame and units: ``p = Rᵀ (p_model / s − t)``."""
    r, t = transform[:3, :3], transform[:3, 3]
    return (points_model.astype(np.float64) / scale - t) @ r


def to_model_frame(points: np.ndarray, transform: np.ndarray, scale: float) -> np.ndarray:
    """Input frame → model frame: ``p_model = s · (R p + t)``."""
    r, t = transform[:3, :3], transform[:3, 3]
    return scale * (points.astype(np.float64) @ r.T + t)


def voxel_majority(points: np.ndarray, labels: np.ndarray, voxel_size: float, *extra: np.ndarray):
    """Voxel-downsample points, keeping per voxel the mean position, the majority label and mean extras."""
    keys = np.floor(points / voxel_size).astype(np.int64)
    _, vox = np.unique(keys, axis=0, return_inverse=True)
    vox = vox.ravel()
    nvox = int(vox.max()) + 1 if len(vox) else 0
    counts = np.bincount(vox, minlength=nvox).astype(np.float64)
    mean = np.stack([np.bincount(vox, weights=points[:, k], minlength=nvox) for k in range(3)], 1) / counts[:, None]
    lab_ids, lab_inv = np.unique(labels, return_inverse=True)
    pair = vox * len(lab_ids) + lab_inv.ravel()
    pc = np.bincount(pair, minlength=nvox * len(lab_ids)).reshape(nvox, len(lab_ids))
    majority = lab_ids[pc.argmax(1)]
    means = [np.stack([np.bincount(vox, weights=e.reshape(len(vox), -1)[:, k], minlength=nvox)
                       for k in range(e.reshape(len(vox), -1).shape[1])], 1) / counts[:, None] for e in extra]
    return mean, majority, means


def project_points(points: np.ndarray, c2w: np.ndarray, intrinsics: Tuple[float, float, float, float],
                   height: int, width: int) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Pinhole projection: (point index, row, column, distance along the ray) of the points inside the image.

    Args:
        points: (N, 3) points in the frame of ``c2w``.
        c2w: nerfstudio's (3, 4) camera-to-world (OpenGL: x right, y up, looking along -z).
        intrinsics: (fx, fy, cx, cy) in pixels.
        height, width: image size in pixels; a point is kept when it is in front of the camera and its pixel lies
            inside.
    """
    fx, fy, cx, cy = intrinsics
    r, t = c2w[:3, :3].astype(np.float64), c2w[:3, 3].astype(np.float64)
    local = (points.astype(np.float64) - t) @ r
    z = -local[:, 2]
    front = z > 1e-6
    safe_z = np.where(front, z, 1.0)
    u = fx * local[:, 0] / safe_z + cx
    v = -fy * local[:, 1] / safe_z + cy
    inside = front & (u >= 0) & (u < width) & (v >= 0) & (v < height)
    idx = np.nonzero(inside)[0]
    return idx, v[idx].astype(np.int64), u[idx].astype(np.int64), np.linalg.norm(local[idx], axis=1)


def visible_pixels(points: np.ndarray, c2w: np.ndarray, intrinsics: Tuple[float, float, float, float],
                   depth: np.ndarray, tolerance: float) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Which points a pinhole view sees, and at which pixel: (point index, row, column) arrays.

    A point is seen when it is in front of the camera, inside the image and within ``tolerance`` of the rendered
    depth; a point behind the rendered surface is occluded.

    Args:
        points: (N, 3) points in the frame of ``c2w``.
        c2w: nerfstudio's (3, 4) camera-to-world (OpenGL: x right, y up, looking along -z).
        intrinsics: (fx, fy, cx, cy) in pixels.
        depth: (H, W) rendered distance along each pixel's unit ray (not z-depth).
        tolerance: largest allowed difference between a point's distance and the rendered depth, same units.
    """
    idx, vi, ui, dist = project_points(points, c2w, intrinsics, *depth.shape)
    seen = np.abs(dist - depth[vi, ui]) < tolerance
    return idx[seen], vi[seen], ui[seen]


def ray_length_per_z(height: int, width: int, intrinsics: Tuple[float, float, float, float]) -> np.ndarray:
    """(H, W) length of each pixel-centre ray per unit of camera z: distance along the ray = z × this.

    nerfstudio renders depth as the distance along each pixel's unit ray; sensor depth maps are camera z.
    """
    fx, fy, cx, cy = intrinsics
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    return np.sqrt(((u - cx) / fx) ** 2 + ((v - cy) / fy) ** 2 + 1.0)


class LabelVotes:
    """Per point, how often each label was seen over pinhole views, and the summed confidence of those sightings.

    The rendered 3D protocol's projection (``cues3d_ns.runs.render.project_labels``): each view votes, at the pixel
    where a point is visible (:func:`visible_pixels`), for the label it shows there; label 0 casts no vote. A point
    takes its majority label.

    Args:
        num_points: the number of points voted on.
        num_labels: labels are 0..num_labels-1.

    Raises:
        MemoryError: points × labels exceed the vote table's limit (downsample the points first).
    """

    MAX_CELLS = 400_000_000

    def __init__(self, num_points: int, num_labels: int) -> None:
        if num_points * num_labels > self.MAX_CELLS:
            raise MemoryError("too many points to vote on at once; downsample the point cloud first")
        self.votes = np.zeros((num_points, num_labels), dtype=np.uint16)
        self.confidence_sum = np.zeros((num_points, num_labels), dtype=np.float32)
        self.views = np.zeros(num_points, dtype=np.int32)

    def add_view(self, points: np.ndarray, c2w: np.ndarray, intrinsics: Tuple[float, float, float, float],
                 depth: np.ndarray, labels: np.ndarray, confidence: np.ndarray, tolerance: float) -> None:
        """One view's votes: (H, W) ``depth`` (distance along the ray), ``labels`` and ``confidence`` maps."""
        idx, vi, ui = visible_pixels(points, c2w, intrinsics, depth, tolerance)
        lab = labels[vi, ui].astype(np.int64)
        ok = lab > 0
        np.add.at(self.votes, (idx[ok], lab[ok]), 1)
        np.add.at(self.confidence_sum, (idx[ok], lab[ok]), confidence[vi, ui][ok])
        self.views[idx[ok]] += 1  # a point projects to one pixel per view: no repeated index

    def result(self) -> dict:
        """Per point ``instance`` (majority label, 0 = no vote), ``confidence`` (mean confidence of its winning
        label's votes), ``share`` (the winning label's share of the point's votes, 0 = no vote) and ``views`` (how
        many views voted for it)."""
        n = len(self.votes)
        best = self.votes.argmax(1)
        nvotes = self.votes[np.arange(n), best].astype(np.float32)
        label = np.where(nvotes > 0, best, 0).astype(np.int32)
        conf = np.where(nvotes > 0, self.confidence_sum[np.arange(n), best] / np.maximum(nvotes, 1), 0.0)
        share = np.where(nvotes > 0, nvotes / np.maximum(self.views, 1), 0.0)
        return {"instance": label, "confidence": conf.astype(np.float32), "share": share.astype(np.float32),
                "views": self.views.copy()}


InstanceScore = Literal["view-support", "probability"]
"""How ``cues3d eval`` / ``cues3d export`` score an instance for 3D AP (:func:`instance_scores`)."""


def view_support(label_maps: Iterable[np.ndarray], num_ids: int) -> np.ndarray:
    """Per instance id ``0..num_ids-1`` the fraction of the label maps (one per training view) that hold it.

    Phase 2 gives an instance one ID in every view one of its masks was drawn in, so this counts the views whose
    masks stand behind the instance; a floater or a fragment that one or two masks left behind holds few.

    Args:
        label_maps: the corrected instance maps M̃, one (H, W) integer map per training view, 0 = none.
        num_ids: the length of the result (ids at or above it are ignored).

    Returns:
        (num_ids,) float64 in [0, 1]; id 0 (no instance) is 0.
    """
    count = np.zeros(num_ids, np.float64)
    n = 0
    for m in label_maps:
        ids = np.unique(np.asarray(m))
        ids = ids[(ids > 0) & (ids < num_ids)].astype(np.int64)
        count[ids] += 1
        n += 1
    return count / max(n, 1)


def instance_scores(instance: np.ndarray, confidence: np.ndarray, scored: Optional[np.ndarray] = None,
                    support: Optional[np.ndarray] = None) -> Tuple[np.ndarray, np.ndarray]:
    """Instance ids (> 0) and per instance a confidence in [0, 1]: the mean ``confidence`` (rendered probability)
    over its ``scored`` points (default: all), times ``support[id]`` when given.

    AP needs real scores (with one constant score the ScanNet rule gives R·(1 + P)/2). The mean probability alone
    was the score until session 22; times :func:`view_support` (the fraction of training views whose corrected map
    holds the instance) it ranks the instances better: 3D AP50 +8.3 (sensor-depth) and +10.6 (rendered protocol)
    over six runs, small things' AP unchanged (README Results, "The instance score ..., session 22"). Vote share,
    share × probability and stuff ranked last did not beat the probability (session 21).

    Args:
        instance: (P,) instance id per point, 0 = none.
        confidence: (P,) per point, e.g. the rendered probability of its label.
        scored: (P,) bool, the points that score their instance; None = all.
        support: per instance id a weight in [0, 1] (e.g. :func:`view_support`), indexed by id; None = 1.

    Returns:
        (ids, scores): the sorted ids > 0 present in ``instance`` and their scores (float64).
    """
    instance = np.asarray(instance, dtype=np.int64)
    ids = np.unique(instance[instance > 0])
    if len(ids) == 0:
        return ids, np.zeros(0, np.float64)
    sel = np.ones(len(instance), bool) if scored is None else np.asarray(scored, bool)
    m = int(ids.max()) + 1
    sums = np.bincount(instance[sel], weights=np.asarray(confidence, np.float64)[sel], minlength=m)
    counts = np.bincount(instance[sel], minlength=m)
    scores = sums[ids] / np.maximum(counts[ids], 1)
    if support is not None:
        support = np.asarray(support, np.float64).reshape(-1)
        if int(ids.max()) >= len(support):
            raise ValueError(f"instance id {int(ids.max())} has no support value (support covers ids < {len(support)})")
        scores = scores * support[ids]
    return ids, scores


def row_majority(rows: np.ndarray, labels: np.ndarray, num_rows: int, weights: Optional[np.ndarray] = None):
    """Per row (0..num_rows-1) the most frequent label among its (row, label) pairs, ties to the smaller label.

    1D keys only (numpy's ``unique(axis=0)`` is two orders of magnitude slower on millions of pairs).

    Args:
        rows: (P,) int row of each pair, in 0..num_rows-1.
        labels: (P,) int label of each pair.
        num_rows: the number of rows.
        weights: optional (P,) weight of each pair, summed for the winning label (``weight_sum``).

    Returns:
        (winner, count, weight_sum, total) per row: the winning label (-1 for rows without pairs), its pair count,
        the weight sum of its pairs (0 without ``weights``), and the row's number of pairs.
    """
    rows = np.asarray(rows, dtype=np.int64)
    labels = np.asarray(labels, dtype=np.int64)
    winner = np.full(num_rows, -1, dtype=np.int64)
    count = np.zeros(num_rows, dtype=np.int64)
    wsum = np.zeros(num_rows, dtype=np.float64)
    total = np.bincount(rows, minlength=num_rows)
    if len(rows) == 0:
        return winner, count, wsum, total
    lab_values, lab_c = np.unique(labels, return_inverse=True)
    lab_c = lab_c.reshape(-1)
    nl = len(lab_values)
    keys, inverse, counts = np.unique(rows * nl + lab_c, return_inverse=True, return_counts=True)
    ws = np.bincount(inverse.reshape(-1), weights=weights, minlength=len(keys)) if weights is not None else None
    k_row, k_lab = keys // nl, keys % nl
    # keys are sorted by (row, label): order by row, then count descending, then label ascending
    order = np.lexsort((k_lab, -counts, k_row))
    first = np.ones(len(order), dtype=bool)
    first[1:] = k_row[order[1:]] != k_row[order[:-1]]
    win = order[first]
    winner[k_row[win]] = lab_values[k_lab[win]]
    count[k_row[win]] = counts[win]
    if ws is not None:
        wsum[k_row[win]] = ws[win]
    return winner, count, wsum, total
