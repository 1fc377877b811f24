"""Multi-view semantic voting for the 3D instances (paper Sec. 3.5), plus things/stuff and panoptic maps.

After training, every training view n has a corrected instance map M̃_n with globally unique IDs 1..K (0 = none)
and, from a 2D open-vocabulary segmenter, a semantic map S_n with classes 1..C-1 (0 = none). Per view, every
instance u present in M̃_n votes **once** for the class it overlaps most,

    ĉ = argmax_c |{M̃_n == u} ∩ {S_n == c}|,      V_n(u, ĉ) = 1,

and the votes are summed over views, V = Σ_n V_n. Each instance takes the class with the most votes. A single vote
per view (rather than per pixel) is the point of the paper's scheme: a view in which an object is large cannot
outvote several views that see it correctly, and a class that is wrong in a minority of views loses.

Variant (``rule="iou"``, not in the paper, issue 17): the view's vote goes to the class of highest IoU with the
instance, |I ∩ S_c| / |I ∪ S_c|, instead of the largest overlap |I ∩ S_c|. The two agree whenever the instance
covers its class well; they differ for a small instance whose rendered or filled region spills onto the large
surface under it (a cup whose pixels are 40 % cup and 60 % table votes table by overlap, cup by IoU, because the
table's region in that view is far larger than the spill).

Conventions (shared with ``label_io`` and ``classes.txt``): class 0 is "none/unlabeled" and never receives votes;
instance 0 is "no instance" and never votes; ``V`` has shape (K+1, C), row/column 0 included so that indices are
IDs. Ties go to the smaller class ID, instances without votes get class 0.

Things and stuff (for panoptic output, ScanNet convention): "wall", "floor" and "ceiling" are stuff. All pixels of
one stuff class form a single segment whatever instance they belong to (the 3D field may split a wall into several
instances; panoptic quality must not penalise that); things keep their instance IDs.

Only numpy here: this module is used by training-time code, by ns-viewer/ns-render glue and by evaluation.
"""

from __future__ import annotations

import colorsys
from typing import Iterable, List, Literal, Optional, Sequence, Tuple, get_args

import numpy as np

from cues3d_ns.core.palette import colorize_ids

__all__ = [
    "DEFAULT_STUFF",
    "PANOPTIC_LABEL_DIVISOR",
    "VOTE_RULES",
    "VoteRule",
    "add_votes",
    "colorize_panoptic",
    "colorize_semantic",
    "instance_class_confidence",
    "instance_classes",
    "panoptic_map",
    "panoptic_segment_ids",
    "semantic_map",
    "semantic_palette",
    "stuff_class_ids",
    "view_votes",
    "voting_matrix",
]

#: Stuff classes in the ScanNet convention; every other class is a thing.
DEFAULT_STUFF: Tuple[str, ...] = ("wall", "floor", "ceiling")

#: ``segment id = class * PANOPTIC_LABEL_DIVISOR + instance`` (panopticapi / Cityscapes convention). Stuff segments
#: have instance 0, so a stuff class c gets the stable segment id ``c * 1000``.
PANOPTIC_LABEL_DIVISOR = 1000

# ---------------------------------------------------------------------------------------------------- voting
def _check_ids(array: np.ndarray, upper: int, what: str, view: int) -> None:
    """Out-of-range IDs are a data error (wrong class list / wrong K); say so instead of voting garbage."""
    if array.size == 0:
        return
    lo, hi = int(array.min()), int(array.max())
    if lo < 0 or hi > upper:
        raise ValueError(f"view {view}: {what} map has IDs in [{lo}, {hi}], expected 0..{upper}")


VoteRule = Literal["overlap", "iou"]
"""Per-view vote rules: ``overlap`` (paper: the class overlapping the instance most), ``iou`` (highest IoU)."""
VOTE_RULES: Tuple[str, ...] = get_args(VoteRule)


def view_votes(
    instance_map: np.ndarray,
    sem_map: np.ndarray,
    num_instances: int,
    num_classes: int,
    ignore_class: Optional[int] = 0,
    view: int = 0,
    rule: str = "overlap",
) -> Tuple[np.ndarray, np.ndarray]:
    """The votes of one view as (instance IDs, their class): one entry per instance that casts a vote.

    An instance votes for the class it overlaps most in this view (``rule="overlap"``, the paper's), or of highest
    IoU with it (``rule="iou"``); ties → smaller class ID. Pixels of ``ignore_class`` do not count (neither in
    the overlaps nor in the IoU's union), so an instance seen only over ignored pixels casts no vote.

    Args:
        instance_map: the view's corrected instance map M̃_n (IDs 0..num_instances, 0 = none).
        sem_map: the view's 2D semantic map S_n (classes 0..num_classes-1), same shape as ``instance_map``.
        num_instances: K, the largest instance ID.
        num_classes: C, the number of classes including class 0.
        ignore_class: the class whose pixels never count (None: every class counts).
        view: the view's index, only for error messages.
        rule: ``overlap`` (paper) or ``iou``.

    Returns:
        (voters, classes): the sorted IDs of the instances that vote and, aligned, the class each votes for.

    Raises:
        ValueError: unknown ``rule``, maps of different shapes, or IDs outside 0..num_instances / 0..num_classes-1.
    """
    if rule not in VOTE_RULES:
        raise ValueError(f"vote rule {rule!r}: expected one of {', '.join(VOTE_RULES)}")
    inst = np.asarray(instance_map)
    sem = np.asarray(sem_map)
    if inst.shape != sem.shape:
        raise ValueError(f"view {view}: instance map {inst.shape} and semantic map {sem.shape} differ in shape")
    inst = inst.ravel().astype(np.int64, copy=False)
    sem = sem.ravel().astype(np.int64, copy=False)
    _check_ids(inst, num_instances, "instance", view)
    _check_ids(sem, num_classes - 1, "semantic", view)
    keep = inst > 0
    if ignore_class is not None:
        keep &= sem != ignore_class
    # Joint histogram of (instance, class) over this view's pixels: one bincount instead of a loop over instances.
    overlap = np.bincount(inst[keep] * num_classes + sem[keep], minlength=(num_instances + 1) * num_classes)
    overlap = overlap.reshape(num_instances + 1, num_classes)
    voters = np.flatnonzero(overlap.any(axis=1))
    score = overlap[voters]
    if rule == "iou":
        # Union over the counted pixels of this view: instance area + class area − overlap (> 0 where overlap > 0).
        union = score.sum(axis=1, keepdims=True) + overlap.sum(axis=0, keepdims=True) - score
        score = score / np.maximum(union, 1)
    return voters, score.argmax(axis=1)  # argmax takes the first maximum: ties → smaller class ID


def add_votes(votes: np.ndarray, instance_ids: np.ndarray, class_ids: np.ndarray) -> np.ndarray:
    """``votes[u, c] += 1`` for every (u, c) pair, repeated pairs counted (in place; returns ``votes``)."""
    np.add.at(votes, (np.asarray(instance_ids, np.int64), np.asarray(class_ids, np.int64)), 1)
    return votes


def voting_matrix(
    instance_maps: Sequence[np.ndarray],
    semantic_maps: Sequence[np.ndarray],
    num_instances: int,
    num_classes: int,
    ignore_class: Optional[int] = 0,
    rule: str = "overlap",
) -> np.ndarray:
    """V = Σ_n V_n, shape (num_instances+1, num_classes) int64 (paper Sec. 3.5; see the module docstring).

    Args:
        instance_maps: per view, the corrected instance map M̃_n (IDs 0..num_instances, 0 = none).
        semantic_maps: per view, the 2D semantic map S_n (classes 0..num_classes-1), same shape as M̃_n.
        num_instances: K, the largest instance ID.
        num_classes: C, the number of classes including class 0.
        ignore_class: the "none" class whose pixels never count (None: every class counts).
        rule: the per-view vote, ``overlap`` (paper) or ``iou`` (see the module docstring).
    """
    if len(instance_maps) != len(semantic_maps):
        raise ValueError(f"{len(instance_maps)} instance maps but {len(semantic_maps)} semantic maps")
    votes = np.zeros((num_instances + 1, num_classes), dtype=np.int64)
    for n, (inst, sem) in enumerate(zip(instance_maps, semantic_maps)):
        voters, winners = view_votes(inst, sem, num_instances, num_classes, ignore_class, view=n, rule=rule)
        votes[voters, winners] += 1  # voters are unique within a view: plain fancy-index increment is exact
    return votes


def mask_classes(
    mask_maps: Sequence[np.ndarray],
    semantic_maps: Sequence[np.ndarray],
    frames: Sequence[int],
    mask_ids: Sequence[int],
    num_classes: int,
    ignore_class: Optional[int] = 0,
) -> np.ndarray:
    """The class each 2D mask overlaps most in its own view's semantic map (the paper's per-view vote, for masks).

    Args:
        mask_maps: per view, the 2D mask map M_n (0 = no mask).
        semantic_maps: per view, the 2D semantic map S_n (classes 0..num_classes-1), same shape as M_n.
        frames, mask_ids: per mask, its view and its ID in that view's map.
        num_classes: C, the number of classes including class 0.
        ignore_class: the class whose pixels never count (None: every class counts).

    Returns:
        ``(L,)`` int64 class per mask; ties → smaller class ID; 0 for a mask with no counted pixel.
    """
    frames = np.asarray(frames, dtype=np.int64).reshape(-1)
    mask_ids = np.asarray(mask_ids, dtype=np.int64).reshape(-1)
    if frames.shape != mask_ids.shape:
        raise ValueError(f"{frames.shape[0]} frames but {mask_ids.shape[0]} mask IDs")
    out = np.zeros(frames.shape[0], dtype=np.int64)
    for n in np.unique(frames).tolist():
        rows = np.flatnonzero(frames == n)
        mask_map = np.asarray(mask_maps[n])
        upper = max(int(mask_map.max(initial=0)), int(mask_ids[rows].max()))
        voters, winners = view_votes(mask_map, semantic_maps[n], upper, num_classes, ignore_class, view=n)
        lut = np.zeros(upper + 1, dtype=np.int64)  # a mask that casts no vote keeps class 0
        lut[voters] = winners
        out[rows] = lut[mask_ids[rows]]
    return out


def instance_classes(votes: np.ndarray) -> np.ndarray:
    """Majority class of each instance, shape (K+1,) int64; ties → smaller class ID; no votes → 0."""
    votes = np.asarray(votes)
    winner = votes.argmax(axis=1)
    return np.where(votes.sum(axis=1) > 0, winner, 0).astype(np.int64)


def instance_class_confidence(votes: np.ndarray) -> np.ndarray:
    """Fraction of an instance's votes that went to its winning class, in [0, 1] (0 when it has no votes)."""
    votes = np.asarray(votes, dtype=np.float64)
    total = votes.sum(axis=1)
    best = votes.max(axis=1) if votes.shape[1] else np.zeros(len(votes))
    return np.where(total > 0, best / np.maximum(total, 1.0), 0.0).astype(np.float32)


# ---------------------------------------------------------------------------------------------------- things/stuff
def stuff_class_ids(class_names: Sequence[str], stuff_names: Iterable[str] = DEFAULT_STUFF) -> List[int]:
    """IDs of the classes whose name is a stuff name (case/whitespace-insensitive); absent names are skipped.

    Class 0 ("unlabeled") is never stuff.

    Args:
        class_names: the class list, index = class ID.
        stuff_names: the names that count as stuff (default: wall, floor, ceiling).
    """
    wanted = {s.strip().lower() for s in stuff_names}
    return [i for i, name in enumerate(class_names) if i > 0 and name.strip().lower() in wanted]


def semantic_map(instance_map: np.ndarray, inst_classes: np.ndarray) -> np.ndarray:
    """Per-pixel class map from an instance map and the per-instance classes (a lookup; 0 stays 0)."""
    inst = np.asarray(instance_map).astype(np.int64, copy=False)
    table = np.asarray(inst_classes, dtype=np.int64)
    if inst.size and (inst.min() < 0 or inst.max() >= len(table)):
        raise ValueError(f"instance map has IDs in [{inst.min()}, {inst.max()}] but only {len(table)} classes given")
    return table[inst]


def panoptic_map(
    instance_map: np.ndarray, inst_classes: np.ndarray, stuff_ids: Iterable[int]
) -> Tuple[np.ndarray, np.ndarray]:
    """(class map, panoptic instance map) — the representation PQ evaluation and rendering use.

    * things: ``pan_inst`` = the global instance ID (each instance its own segment);
    * stuff: ``pan_inst`` = 0, so all pixels of one stuff class are a single segment ``(class, 0)`` no matter how
      many 3D instances they came from (two wall instances → one "wall" segment);
    * pixels of no instance, or of an instance that got no class: class 0 and ``pan_inst`` 0 (void).

    :func:`panoptic_segment_ids` folds the pair into one segment-ID map if a single channel is needed.

    Args:
        instance_map: int instance map (0 = none).
        inst_classes: (K+1,) class of each instance ID (:func:`instance_classes`).
        stuff_ids: the stuff class IDs (:func:`stuff_class_ids`).

    Raises:
        ValueError: ``instance_map`` has IDs outside ``inst_classes``.
    """
    sem = semantic_map(instance_map, inst_classes)
    inst = np.asarray(instance_map).astype(np.int64, copy=False)
    stuff = np.asarray(sorted(set(int(s) for s in stuff_ids)), dtype=np.int64)
    is_thing = (sem > 0) & ~np.isin(sem, stuff)
    pan_inst = np.where(is_thing, inst, 0)
    return sem, pan_inst


def panoptic_segment_ids(
    sem: np.ndarray, pan_inst: np.ndarray, label_divisor: int = PANOPTIC_LABEL_DIVISOR
) -> np.ndarray:
    """One int64 segment ID per pixel: ``class * label_divisor + instance`` (stuff: ``class * label_divisor``).

    Args:
        sem: int class map.
        pan_inst: panoptic instance map of the same shape (:func:`panoptic_map`; 0 for stuff and void).
        label_divisor: the multiplier of the class.

    Raises:
        ValueError: an instance ID is ≥ ``label_divisor``, so the class could not be recovered
            (``id // label_divisor``).
    """
    pan_inst = np.asarray(pan_inst, dtype=np.int64)
    if pan_inst.size and pan_inst.max() >= label_divisor:
        raise ValueError(f"instance ID {pan_inst.max()} does not fit under label_divisor={label_divisor}")
    return np.asarray(sem, dtype=np.int64) * label_divisor + pan_inst


# ---------------------------------------------------------------------------------------------------- colours
def semantic_palette(num_classes: int) -> np.ndarray:
    """(num_classes, 3) float32 RGB in [0, 1], deterministic; class 0 ("unlabeled") is black.

    Hues step by the golden ratio like :func:`cues3d_ns.core.palette.instance_palette`, but from another start and with
    a softer saturation, so a class colour is rarely mistaken for an instance colour in panoptic renders.

    Args:
        num_classes: C, the number of classes including class 0.
    """
    colors = np.zeros((max(num_classes, 0), 3), dtype=np.float32)
    for c in range(1, num_classes):
        hue = (0.13 + c * 0.618033988749895) % 1.0
        sat = 0.35 + 0.3 * ((c * 5) % 3) / 2.0
        val = 0.8 + 0.2 * ((c * 2) % 3) / 2.0
        colors[c] = colorsys.hsv_to_rgb(hue, sat, val)
    return colors


def colorize_semantic(sem: np.ndarray, num_classes: Optional[int] = None) -> np.ndarray:
    """uint8 RGB image of a class map with :func:`semantic_palette` (classes beyond the palette become black)."""
    sem = np.asarray(sem).astype(np.int64, copy=False)
    n = int(num_classes if num_classes is not None else sem.max(initial=0) + 1)
    palette = (semantic_palette(n) * 255).round().astype(np.uint8)
    return palette[np.where((sem >= 0) & (sem < n), sem, 0)]


def colorize_panoptic(
    sem: np.ndarray, pan_inst: np.ndarray, num_classes: Optional[int] = None, num_instances: Optional[int] = None
) -> np.ndarray:
    """uint8 RGB of a panoptic pair: things in their instance colour (same as instance renders), stuff and void in
    their class colour (void = black).

    Args:
        sem: int class map.
        pan_inst: panoptic instance map of the same shape (:func:`panoptic_map`; > 0 = thing).
        num_classes: size of the class palette; None = the largest class in ``sem`` + 1.
        num_instances: K, the largest instance ID; the instance palette then has K+1 colours (None: from ``pan_inst``).
    """
    stuff_rgb = colorize_semantic(sem, num_classes)
    pan_inst = np.asarray(pan_inst)
    thing_rgb = colorize_ids(pan_inst, None if num_instances is None else num_instances + 1)
    return np.where((pan_inst > 0)[..., None], thing_rgb, stuff_rgb)




