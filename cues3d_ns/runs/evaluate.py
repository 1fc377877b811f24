"""``cues3d eval``: the paper's metrics on a trained run, or on per-frame label maps of any method.

2D (test split, paper Tab. 5/6): PQ^scene, mIoU, mAcc of the rendered panoptic/semantic maps against GT maps.
3D (paper Tab. 4): class-agnostic AP / AP50 / AP25 (ScanNet benchmark rules, :mod:`cues3d_ns.core.metrics`) of 2D labels
carried onto the GT point cloud, under one or both of two protocols, each optionally followed by superpoint pooling:

* ``sensor-depth`` -- the authors' protocol (``eval/cloud_pair.py`` of GitHub ``mRobotit/Cues3D``): the label maps
  of the *held-out* frames are back-projected with the *sensor* depth (``GT/depth/<stem>.png``, uint16 mm, or
  ``.npy`` float metres; 0 = invalid) through the depth camera's own intrinsics (``GT/depth/intrinsics.json`` when
  it differs from the colour camera, as ScanNet's does); each depth pixel votes, with the label the colour camera
  sees there, for the nearest GT vertex within 5 cm; each vertex takes its argmax (label 0 votes too); vertices
  left at 0 take the majority of their 10 cm neighbours (themselves and 0 included), repeated until the number of
  unlabelled vertices stops changing. Deviation: our fill updates all unlabelled vertices at once per round (the
  authors update them one by one in vertex order, which makes the result depend on that order).
* ``rendered`` -- stricter and independent of sensor depth: the *training* views' rendered labels are projected
  onto every vertex that is within 5 cm of the radiance field's own rendered depth (occlusion test), majority per
  vertex, no fill (:func:`cues3d_ns.runs.render.project_labels`).
* ``+superpoints`` (paper Tab. 4 "Cues3D + Superpoint"): every superpoint (ScanNet's ``segs.json`` or
  ``cues3d superpoints``) takes the majority instance of its labelled vertices (:mod:`cues3d_ns.core.superpoints`).

Confidences: AP needs a real score per instance. From a run it is the mean rendered probability of the instance's
votes; from label maps alone it is the mean vote share of its vertices. (The authors' ``eval/eval.py`` gives
every instance confidence 1, which makes AP equal to R·(1 + P)/2; ``--constant-confidence`` does that too.)

Grouping (paper Tab. 7): ARI / NMI of the phase-2 mask grouping before and after disambiguation (from the run's
``phase2_summary.json``).

Small objects (issue 17): ``"2d_per_class"`` sets, per GT class of the held-out frames, the IoU of the predicted
(voted, rendered) semantic maps beside the IoU of the 2D semantic maps the run was trained with (``semantics/``,
the same frames and pixels) and the class's GT pixel count; ``"2d_instance_recall"`` is the fraction of GT thing
instances matched by a predicted instance at IoU > 0.5 (pixels pooled over the held-out frames, as PQ^scene
matches), by the GT instance's mean pixel area over the held-out frames it appears in (<100, 100-500, 500-2000,
>=2000 px, and <500 / >=500), with one entry per GT instance in its ``"instances"`` list.

JSON written (flat rows a multi-scene summary can pool): ``"2d"``, ``"2d_input_semantics"``, ``"2d_per_class"``,
``"2d_instance_recall"``, ``"grouping"`` and one section per 3D protocol, named by :func:`section_name` --
``"3d"`` (rendered), ``"3d_superpoints"``, ``"3d_sensor_depth"``, ``"3d_sensor_depth_superpoints"`` -- each with
``"protocol"`` and ``"superpoints"`` fields and numbers only otherwise (``"per_class"``, with ``--per-class``, is the
nested table of a 3D row: class name -> AP; ``2d_per_class`` has one too, class name -> IoU; the recall row's
``"instances"`` is a list, which ``cues3d eval-summary`` leaves out). NaN (a metric without data) is written as
``null``.

This module imports no nerfstudio at module level: the protocols are tested from label maps alone.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Dict, Iterable, List, Literal, Optional, Sequence, Tuple

import cv2
import numpy as np

from cues3d_ns.core import metrics
from cues3d_ns.core.geometry import InstanceScore, instance_scores, row_majority, to_input_frame, to_model_frame
from cues3d_ns.io import label_io, layout, safe_io

if TYPE_CHECKING:  # the rendering modules (torch, nerfstudio) load only when a run is evaluated
    from cues3d_ns.runs.session import RunSession

PROTOCOLS = ("rendered", "sensor-depth")
DEPTH_DIR = layout.GT_DEPTH_DIR
DEPTH_INTRINSICS_FILE = layout.GT_DEPTH_INTRINSICS_FILE
DEPTH_PNG_SCALE = 1000.0  # depth PNG units per metre (ScanNet's SensReader and most RGB-D sensors: millimetres)
CLASSES_FILE = layout.GT_CLASSES_FILE
FIGURE_FILE = layout.EVAL_FIGURE_FILE
# cues3d's configs hold out frames with nerfstudio's eval_mode="fraction", train_split_fraction=0.8 (paper Sec. 4.1)
TRAIN_SPLIT_FRACTION = 0.8


def held_out_stems(stems: Sequence[str], train_fraction: float = TRAIN_SPLIT_FRACTION) -> List[str]:
    """The frames nerfstudio's ``eval_mode="fraction"`` split holds out: names sorted, ``ceil(n * fraction)``
    training frames at equal intervals (``linspace(0, n - 1, ..., dtype=int)``), the rest for evaluation.

    Args:
        stems: the image stems of all frames (any order).
        train_fraction: nerfstudio's ``train_split_fraction``.

    Returns:
        The held-out stems, sorted.
    """
    stems = sorted(stems)
    n = len(stems)
    train = np.linspace(0, n - 1, math.ceil(n * train_fraction), dtype=int)
    return [stems[i] for i in np.setdiff1d(np.arange(n), train)]


def section_name(protocol: str, superpoints: bool) -> str:
    """JSON key of a 3D row: ``3d`` (rendered, the key older eval.json files have), ``3d_sensor_depth``, ``+_superpoints``."""
    base = "3d" if protocol == "rendered" else "3d_" + protocol.replace("-", "_")
    return base + ("_superpoints" if superpoints else "")


# ---------------------------------------------------------------------------------------------------- GT files
def read_gt_classes(gt: Path) -> List[Dict]:
    path = Path(gt) / CLASSES_FILE
    if not path.is_file():
        raise label_io.LabelDataError(f"{path}: GT class list is missing (list of {{id, name, stuff}})")
    try:
        classes = json.loads(path.read_text())
    except ValueError as err:
        raise label_io.LabelDataError(f"{path}: not valid JSON ({err})") from err
    if not isinstance(classes, list) or not all(isinstance(c, dict) and "id" in c and "name" in c for c in classes):
        raise label_io.LabelDataError(f"{path}: expected a list of {{id, name, stuff}} objects")
    return classes


def class_names(classes: List[Dict]) -> Dict[int, str]:
    return {int(c["id"]): str(c["name"]) for c in classes}


def thing_class_ids(classes: List[Dict]) -> List[int]:
    """The GT thing classes (not 0, not ``stuff``), in the class list's order: what instance metrics evaluate."""
    return [int(c["id"]) for c in classes if int(c["id"]) != 0 and not c.get("stuff")]


def read_depth(path: Path) -> np.ndarray:
    """Sensor depth in metres (float32, 0 = invalid) from a uint16 millimetre PNG or a float-metre ``.npy``."""
    path = Path(path)
    if path.suffix == ".npy":
        try:
            d = np.load(path).astype(np.float32)
        except (OSError, ValueError) as err:
            raise label_io.LabelDataError(f"{path}: unreadable depth array ({err})") from err
    else:
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise label_io.LabelDataError(f"{path}: depth image is unreadable")
        if img.ndim != 2 or img.dtype != np.uint16:
            raise label_io.LabelDataError(f"{path}: depth PNG must be single-channel uint16 millimetres, got "
                                          f"{img.dtype} with shape {img.shape}")
        d = img.astype(np.float32) / DEPTH_PNG_SCALE
    if d.ndim != 2:
        raise label_io.LabelDataError(f"{path}: depth must be an H x W array, got shape {d.shape}")
    return np.where(np.isfinite(d) & (d > 0), d, 0.0).astype(np.float32)


def depth_file(gt: Path, stem: str) -> Path:
    """``GT/depth/<stem>.png`` or ``.npy``; a one-line error naming the file when neither exists."""
    folder = Path(gt) / DEPTH_DIR
    for ext in (".png", ".npy"):
        if (folder / f"{stem}{ext}").is_file():
            return folder / f"{stem}{ext}"
    raise label_io.LabelDataError(
        f"{folder / (stem + '.png')}: sensor depth of held-out frame {stem} is missing (the sensor-depth protocol "
        "back-projects it; `cues3d convert` and `cues3d synth` write GT/depth/, or use --protocol rendered)")


def read_depth_intrinsics(gt: Path) -> Optional[Dict[str, float]]:
    path = Path(gt) / DEPTH_DIR / DEPTH_INTRINSICS_FILE
    if not path.is_file():
        return None
    try:
        k = json.loads(path.read_text())
        return {key: float(k[key]) for key in ("fl_x", "fl_y", "cx", "cy", "w", "h")}
    except (ValueError, KeyError, TypeError) as err:
        raise label_io.LabelDataError(f"{path}: expected fl_x, fl_y, cx, cy, w, h of the depth camera ({err})") from err


def require_registered_depth(gt: Path, why: str) -> None:
    """Stop with one line naming ``gt/depth`` when its depth comes from a separate camera (``intrinsics.json``, as
    ScanNet conversions have): ``why`` says what compares depth and colour pixel to pixel."""
    if read_depth_intrinsics(gt) is not None:
        raise SystemExit(f"{Path(gt) / DEPTH_DIR}: depth from a separate camera ({DEPTH_INTRINSICS_FILE}); {why} "
                         "compares depth and colour pixel to pixel, so it needs depth registered to the colour images "
                         "(as `cues3d synth` writes)")


def intrinsics_at(k: Dict[str, float], width: int, height: int) -> Tuple[float, float, float, float]:
    """(fx, fy, cx, cy) of intrinsics ``k`` (with its own ``w``/``h``) for an image of ``width`` x ``height``."""
    sx, sy = width / float(k["w"]), height / float(k["h"])
    return k["fl_x"] * sx, k["fl_y"] * sy, k["cx"] * sx, k["cy"] * sy


# ---------------------------------------------------------------------------------------------------- sensor depth
@dataclass
class SensorFrame:
    """One held-out frame for the sensor-depth protocol, all in the GT point cloud's frame and units."""

    stem: str
    instance: np.ndarray  # (H, W) int predicted instance id, 0 = none
    depth: np.ndarray  # (Hd, Wd) float z-depth in point-cloud units, 0 = invalid
    c2w: np.ndarray  # (3, 4) or (4, 4) camera-to-world, OpenGL/nerfstudio axes (looks along -z)
    color_intrinsics: Tuple[float, float, float, float]  # fx fy cx cy of `instance`, pixel i's centre at i + 0.5
    depth_intrinsics: Tuple[float, float, float, float]  # fx fy cx cy of `depth`, same pixel convention
    confidence: Optional[np.ndarray] = None  # (H, W) probability of the predicted id (None: votes weigh 1)


def backproject_labels(frame: SensorFrame) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World points of the valid depth pixels and, per point, the label (and confidence) the colour camera sees there.

    Each depth pixel centre is lifted with the depth intrinsics, then projected with the colour intrinsics into
    the label map (the two cameras share the pose, as in ScanNet); points outside the label map are dropped.

    Args:
        frame: one held-out frame (predicted instance map, sensor depth, pose and both intrinsics).

    Returns:
        (points (N, 3) in the frame's world units, labels (N,) int64, confidences (N,); 1 where the frame carries no
        confidence).
    """
    d = frame.depth
    rows, cols = np.nonzero(d > 0)
    z = d[rows, cols].astype(np.float64)
    fx, fy, cx, cy = frame.depth_intrinsics
    x = (cols + 0.5 - cx) / fx * z  # OpenCV camera axes: x right, y down, z forward
    y = (rows + 0.5 - cy) / fy * z
    cfx, cfy, ccx, ccy = frame.color_intrinsics
    u = np.floor(cfx * x / z + ccx).astype(np.int64)
    v = np.floor(cfy * y / z + ccy).astype(np.int64)
    h, w = frame.instance.shape
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    x, y, z, u, v = x[inside], y[inside], z[inside], u[inside], v[inside]
    cam_gl = np.stack([x, -y, -z], axis=1)  # OpenGL axes
    c2w = np.asarray(frame.c2w, dtype=np.float64)
    world = cam_gl @ c2w[:3, :3].T + c2w[:3, 3]
    labels = frame.instance[v, u].astype(np.int64)
    conf = frame.confidence[v, u].astype(np.float64) if frame.confidence is not None else np.ones(len(labels))
    return world, labels, conf


def fill_unlabelled(points: np.ndarray, labels: np.ndarray, radius: float, tree=None) -> Tuple[np.ndarray, int]:
    """Label-0 points take the majority label of the points within ``radius`` (0 and themselves included; ties:
    the smaller label), repeated until the number of label-0 points stops changing.

    Args:
        points: (N, 3) point positions.
        labels: (N,) int labels, 0 = unlabelled; not modified.
        radius: neighbourhood radius, in the units of ``points``.
        tree: a ``scipy.spatial.cKDTree`` of ``points`` to reuse (None: built here).

    Returns:
        (labels, rounds): the filled labels and the number of rounds run.
    """
    from scipy.spatial import cKDTree

    labels = np.asarray(labels, dtype=np.int64).copy()
    zero = np.flatnonzero(labels == 0)
    if len(zero) == 0 or len(zero) == len(labels):
        return labels, 0
    tree = cKDTree(points) if tree is None else tree
    # Neighbour lists of the initially unlabelled points, once, as (row into `zero`, neighbour) pairs.
    rows, cols = [], []
    for s in range(0, len(zero), 20000):
        nb = tree.query_ball_point(points[zero[s:s + 20000]], radius)
        lens = np.fromiter((len(n) for n in nb), dtype=np.int64, count=len(nb))
        rows.append(np.repeat(np.arange(s, s + len(nb)), lens))
        cols.append(np.fromiter((i for n in nb for i in n), dtype=np.int64, count=int(lens.sum())))
    rows, cols = np.concatenate(rows), np.concatenate(cols)
    rounds, count = 0, len(zero)
    while True:
        rounds += 1
        keep = labels[zero[rows]] == 0
        rows, cols = rows[keep], cols[keep]
        if len(rows) == 0:
            break
        nb_labels = labels[cols]
        # Only rows with a labelled neighbour can change; the others would take 0 again.
        active = np.bincount(rows, weights=(nb_labels > 0), minlength=len(zero)) > 0
        sel = active[rows]
        winner, _, _, _ = row_majority(rows[sel], nb_labels[sel], len(zero))
        changed = active & (winner > 0)
        labels[zero[changed]] = winner[changed]  # all at once (see the module docstring)
        new_count = int((labels == 0).sum())
        if new_count == 0 or new_count == count:
            break
        count = new_count
    return labels, rounds


def sensor_depth_labels(points: np.ndarray, frames: Iterable[SensorFrame], match_radius: float = 0.05,
                        fill_radius: float = 0.1, fill: bool = True) -> Dict[str, np.ndarray]:
    """The authors' 2D->3D protocol: vertex labels from the held-out frames' label maps and sensor depth.

    Args:
        points: (N, 3) GT point cloud, in the same units as the frames' poses and depth (metres for ScanNet).
        frames: the held-out frames (:class:`SensorFrame`).
        match_radius: a back-projected pixel votes for its nearest vertex only within this distance.
        fill_radius: neighbourhood radius of :func:`fill_unlabelled`.
        fill: fill the vertices no pixel voted for.

    Returns:
        Per vertex ``instance`` (after the fill), ``projected`` (bool: labelled by the votes themselves),
        ``confidence`` (mean confidence of the winning votes; vote share when frames carry no confidence; 0 where
        filled), ``share`` (the winner's share of the vertex's votes; 0 where filled), ``votes`` (how many pixels
        voted for the vertex) and ``fill_rounds``.
    """
    from scipy.spatial import cKDTree

    points = np.asarray(points, dtype=np.float64)
    tree = cKDTree(points)
    vert, lab, conf = [], [], []
    weighted = False
    for fr in frames:
        weighted |= fr.confidence is not None
        world, labels, c = backproject_labels(fr)
        if len(world) == 0:
            continue
        dist, idx = tree.query(world, k=1, distance_upper_bound=match_radius)
        ok = np.isfinite(dist)  # `idx == len(points)` where nothing is within the radius
        vert.append(idx[ok])
        lab.append(labels[ok])
        conf.append(c[ok])
    n = len(points)
    instance = np.zeros(n, dtype=np.int64)
    confidence = np.zeros(n, dtype=np.float64)
    share = np.zeros(n, dtype=np.float64)
    votes = np.zeros(n, dtype=np.int64)
    if vert:
        vert, lab, conf = np.concatenate(vert), np.concatenate(lab), np.concatenate(conf)
        # argmax per vertex over its labels (np.argmax: ties to the smaller label, 0 included)
        winner, count, conf_sum, votes = row_majority(vert, lab, n, conf)
        voted = winner >= 0
        instance[voted] = winner[voted]
        share[voted] = count[voted] / np.maximum(votes[voted], 1)
        if weighted:  # mean rendered probability of the winning votes
            confidence[voted] = conf_sum[voted] / np.maximum(count[voted], 1)
        else:  # label maps alone: the vote share of the winner
            confidence[voted] = share[voted]
    projected = instance > 0
    confidence[~projected] = 0.0
    share[~projected] = 0.0
    rounds = 0
    if fill:
        instance, rounds = fill_unlabelled(points, instance, fill_radius, tree)
    return {"instance": instance, "projected": projected, "confidence": confidence, "share": share, "votes": votes,
            "fill_rounds": np.asarray(rounds)}


# ---------------------------------------------------------------------------------------------------- scoring
def _clean(value):
    """NaN -> None (JSON null), numpy scalars -> Python numbers."""
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    if isinstance(value, (np.floating, float)):
        return None if not math.isfinite(float(value)) else float(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    return value


def score_3d(gt_labels: np.ndarray, instance: np.ndarray, ids: np.ndarray, scores: np.ndarray,
             thing_ids: Sequence[int], num_classes: int, names: Dict[int, str],
             instance_class: Optional[Dict[int, int]] = None, per_class: bool = False,
             subset: Optional[np.ndarray] = None) -> Dict:
    """One flat 3D row: class-agnostic AP/AP50/AP25 (+ 3D mIoU/mAcc and per-class AP when classes are known).

    Args:
        gt_labels: (P,) GT per point, ``class_id * 1000 + instance`` (0 = unannotated).
        instance: (P,) predicted instance id per point, 0 = none.
        ids: the predicted instances (ids absent from ``instance`` are dropped).
        scores: the confidence of each of ``ids``.
        thing_ids: the evaluated (thing) classes.
        num_classes: the number of classes including class 0, for the 3D confusion matrix.
        names: class id -> name, for the per-class keys.
        instance_class: instance id -> class id; None = no semantic scores.
        per_class: also compute per-class AP (needs ``instance_class``).
        subset: (P,) bool; the AP is also computed on those points only (``ap_subset`` ...), e.g. the points the
            projection labels.
    """
    gt_labels = np.asarray(gt_labels, dtype=np.int64)
    instance = np.asarray(instance, dtype=np.int64)
    present = np.isin(ids, np.unique(instance))
    ids, scores = np.asarray(ids)[present], np.asarray(scores)[present]
    masks = [instance == i for i in ids]
    valid = sorted(int(c) for c in thing_ids)
    ap = metrics.scannet_instance_ap(gt_labels, masks, scores, valid_class_ids=valid)
    row = {"points": int(len(gt_labels)), "points_labelled": int((instance > 0).sum()), "instances": int(len(ids)),
           "ap": ap["ap"], "ap50": ap["ap50"], "ap25": ap["ap25"]}
    if subset is not None:
        sub = metrics.scannet_instance_ap(gt_labels[subset], [m[subset] for m in masks], scores, valid_class_ids=valid)
        row.update({"ap_subset": sub["ap"], "ap50_subset": sub["ap50"], "ap25_subset": sub["ap25"]})
    if instance_class is not None:
        lut = np.zeros(max(int(instance.max(initial=0)), max(instance_class, default=0)) + 1, dtype=np.int64)
        for i, c in instance_class.items():
            lut[int(i)] = int(c)
        conf3 = metrics.confusion_matrix(lut[instance], gt_labels // 1000, num_classes)
        sem = metrics.semantic_scores(conf3)
        row.update({"miou": sem["miou"], "macc": sem["macc"]})
        if per_class:
            per = metrics.scannet_instance_ap(gt_labels, masks, scores, pred_classes=lut[ids], valid_class_ids=valid,
                                              class_agnostic=False)
            row["per_class"] = {names.get(int(c), str(c)): {"class_id": int(c), "ap": v["ap"], "ap50": v["ap50"],
                                                            "ap25": v["ap25"]}
                                for c, v in per["classes"].items()}
            row["ap_class_mean"], row["ap50_class_mean"], row["ap25_class_mean"] = per["ap"], per["ap50"], per["ap25"]
    return row


def score_2d(pred_sem: List[np.ndarray], pred_inst: List[np.ndarray], gt_sem: List[np.ndarray],
             gt_inst: List[np.ndarray], classes: List[Dict], pred_void_is_class: bool = True) -> Dict:
    """PQ^scene (Panoptic Lifting), mIoU, mAcc over the pooled held-out frames.

    Args:
        pred_sem: per frame, the predicted class map.
        pred_inst: per frame, the predicted (panoptic) instance map, ids consistent across frames.
        gt_sem: per frame, the GT class map.
        gt_inst: per frame, the GT instance map.
        classes: the GT class list (``id``, ``name``, ``stuff``).
        pred_void_is_class: (default, as Panoptic Lifting's scorer) predicted class 0 is a stuff class of its own,
            so pixels a method leaves unlabelled count against it; False treats them as "no prediction" (void).
    """
    num_classes = max(int(c["id"]) for c in classes) + 1
    thing_ids = thing_class_ids(classes)
    pq = metrics.panoptic_quality_scene(pred_sem, pred_inst, gt_sem, gt_inst, thing_classes=thing_ids,
                                        pred_void_is_class=pred_void_is_class)
    conf = sum(metrics.confusion_matrix(p.ravel(), g.ravel(), num_classes) for p, g in zip(pred_sem, gt_sem))
    sem = metrics.semantic_scores(conf)
    return {"frames": len(pred_inst), **{k: pq[k] for k in ("pq", "sq", "rq", "pq_things", "pq_stuff")},
            "miou": sem["miou"], "macc": sem["macc"], "pq_pred_void_is_class": bool(pred_void_is_class)}


def score_2d_per_class(pred_sem: List[np.ndarray], gt_sem: List[np.ndarray], classes: List[Dict],
                       input_sem: Optional[List[np.ndarray]] = None) -> Dict:
    """Per GT class: IoU of the predicted semantic maps and (with ``input_sem``) of the input maps, and the class's GT
    pixel count (:func:`metrics.per_class_iou_table`).

    ``miou`` is the ``2d`` row's mIoU, ``miou_input`` the ``2d_input_semantics`` one.

    Args:
        pred_sem: per frame, the predicted class map.
        gt_sem: per frame, the GT class map.
        classes: the GT class list (``id``, ``name``, ``stuff``).
        input_sem: per frame, the 2D semantic maps the run was trained with (same frames); None = predicted only.
    """
    num_classes = max(int(c["id"]) for c in classes) + 1
    conf = sum(metrics.confusion_matrix(p.ravel(), g.ravel(), num_classes) for p, g in zip(pred_sem, gt_sem))
    conf_in = None
    if input_sem is not None:
        conf_in = sum(metrics.confusion_matrix(p.ravel(), g.ravel(), num_classes) for p, g in zip(input_sem, gt_sem))
    table = metrics.per_class_iou_table(conf, conf_in, class_names(classes))
    row = {"frames": len(pred_sem), "miou": table["miou"]}
    if conf_in is not None:
        row["miou_input"] = table["miou_input"]
    row["per_class"] = table["per_class"]
    return row


def score_instance_recall(pred_inst: List[np.ndarray], gt_inst: List[np.ndarray], gt_sem: List[np.ndarray],
                          classes: List[Dict], instance_names: Optional[Dict[int, str]] = None,
                          edges: Sequence[float] = metrics.RECALL_SIZE_EDGES, split: float = 500) -> Dict:
    """Instance recall by size (:func:`metrics.instance_recall_by_size`) as one flat row: ``recall``, then
    ``things_<bucket>`` / ``recall_<bucket>`` per size bucket (``lt100``, ``100_500``, ``500_2000``, ``ge2000``,
    ``lt500``, ``ge500``), and ``instances``: per GT thing its mean area, best IoU and whether it is matched.

    Args:
        pred_inst: per frame, the predicted instance map.
        gt_inst: per frame, the GT instance map (ids consistent across frames).
        gt_sem: per frame, the GT class map.
        classes: the GT class list (``id``, ``name``, ``stuff``); stuff instances are not counted.
        instance_names: GT instance id -> name for the ``instances`` list (default: the id).
        edges: size bucket edges in pixels.
        split: pixel size of the extra ``< split`` / ``>= split`` pair of buckets.
    """
    thing_ids = thing_class_ids(classes)
    names = class_names(classes)
    r = metrics.instance_recall_by_size(pred_inst, gt_inst, gt_sem, thing_ids, edges=edges, split=split)
    row = {k: r[k] for k in ("frames", "iou_threshold", "things", "matched", "recall")}
    for b in r["buckets"] + r["split"]:
        row[f"things_{b['key']}"] = b["things"]
        row[f"matched_{b['key']}"] = b["matched"]
        row[f"recall_{b['key']}"] = b["recall"]
    instance_names = instance_names or {}
    row["instances"] = []
    for d in r["instances"]:
        entry = {"id": d["id"], "name": instance_names.get(d["id"], str(d["id"])),
                 "class": names.get(d["class_id"], str(d["class_id"])), "frames": d["frames"],
                 "mean_area": round(d["mean_area"], 1), "iou": d["iou"], "matched": d["matched"]}
        row["instances"].append(entry)
    return row


def read_gt_instance_names(gt: Path) -> Dict[int, str]:
    """GT instance id -> name from ``GT/instances.json`` (synth: ``name``; converters: ``raw_label``); {} if absent."""
    try:
        objects = json.loads((Path(gt) / "instances.json").read_text())
        return {int(o["id"]): str(o.get("name") or o.get("raw_label") or o["id"]) for o in objects}
    except (OSError, ValueError, KeyError, TypeError):
        return {}


def majority_classes(instance_maps: Sequence[np.ndarray], semantic_maps: Sequence[np.ndarray]) -> Dict[int, int]:
    """Class of each instance id from per-frame semantic maps: the majority class over its pixels (ties: smaller)."""
    inst = np.concatenate([np.asarray(m).ravel() for m in instance_maps]).astype(np.int64)
    sem = np.concatenate([np.asarray(m).ravel() for m in semantic_maps]).astype(np.int64)
    keep = inst > 0
    if not keep.any():
        return {}
    ids, inst_c = np.unique(inst[keep], return_inverse=True)
    winner, _, _, _ = row_majority(inst_c.reshape(-1), sem[keep], len(ids))
    return {int(i): int(c) for i, c in zip(ids, winner)}


def protocol_rows(gt_labels: np.ndarray, protocol: str, instance: np.ndarray, confidence: np.ndarray,
                  scored: np.ndarray, classes: List[Dict], instance_class: Optional[Dict[int, int]],
                  superpoints: Optional[np.ndarray], per_class: bool, extra: Dict,
                  subset: Optional[np.ndarray] = None, arrays: Optional[Dict] = None,
                  constant_confidence: bool = False, support: Optional[np.ndarray] = None) -> Dict[str, Dict]:
    """The JSON rows of one protocol: without and (when superpoints are given) with superpoint pooling.

    Args:
        gt_labels: (P,) GT per point, ``class_id * 1000 + instance``.
        protocol: the 2D->3D protocol's name (``rendered`` or ``sensor-depth``), for the row keys.
        instance: (P,) predicted instance id per point, 0 = none.
        confidence: (P,) confidence per point; an instance's score is its mean over the ``scored`` points.
        scored: (P,) bool, the points that score their instance (None: all).
        classes: the GT class list (``id``, ``name``, ``stuff``).
        instance_class: instance id -> class id; None = no semantic scores.
        superpoints: (P,) superpoint id per point; None = no pooled row.
        per_class: also compute per-class AP.
        extra: entries copied into every row.
        subset: (P,) bool, points for the extra ``*_subset`` AP (see :func:`score_3d`).
        arrays: when given, receives per row what pooling AP over scenes needs (:func:`save_prediction_arrays`).
        constant_confidence: score every instance 1 (the authors' ``eval/eval.py``).
        support: per instance id the weight its mean confidence is multiplied by (:func:`instance_scores`; the run's
            view support); None = the mean confidence alone.

    Returns:
        Row key (:func:`section_name`) -> row.
    """
    from cues3d_ns.core.superpoints import pool_labels

    names = class_names(classes)
    num_classes = max(names) + 1
    thing_ids = thing_class_ids(classes)
    ids, scores = instance_scores(instance, confidence, scored, support)
    if constant_confidence:  # the authors' eval/eval.py: `conf = 1` for every instance
        scores = np.ones_like(scores)
    variants = [(False, instance)]
    if superpoints is not None:
        variants.append((True, pool_labels(instance, superpoints)))
    rows = {}
    for pooled, labels in variants:
        row = {"protocol": protocol, "superpoints": pooled, **extra}
        row.update(score_3d(gt_labels, labels, ids, scores, thing_ids, num_classes, names, instance_class,
                            per_class, subset))
        rows[section_name(protocol, pooled)] = row
        if arrays is not None:
            cls = np.asarray([(instance_class or {}).get(int(i), 0) for i in ids], dtype=np.int32)
            arrays[section_name(protocol, pooled)] = {"instance": labels.astype(np.int32), "instance_ids": ids.astype(np.int32),
                                                      "instance_scores": scores.astype(np.float32),
                                                      "instance_classes": cls, "gt_labels": gt_labels.astype(np.int64),
                                                      "valid_class_ids": np.asarray(thing_ids, np.int64)}
    return rows


PREDICTIONS_DIR = layout.EVAL_PREDICTIONS_DIR


def save_prediction_arrays(folder: Path, arrays: Dict[str, Dict]) -> Dict[str, str]:
    """Per 3D row an NPZ with the per-vertex predicted ``instance``, ``instance_ids`` / ``_scores`` / ``_classes``,
    the ``gt_labels`` and ``valid_class_ids`` -- what :func:`cues3d_ns.core.metrics.scannet_instance_ap_scenes` needs to
    pool AP over scenes the way the ScanNet benchmark does (not a mean of per-scene APs).

    Args:
        folder: the evaluation folder; the files go into its predictions subfolder as ``<section>.npz``.
        arrays: section -> arrays, as :func:`protocol_rows` fills them.

    Returns:
        Section -> path written.
    """
    out = {}
    for section, arr in arrays.items():
        path = Path(folder) / PREDICTIONS_DIR / f"{section}.npz"
        path.parent.mkdir(parents=True, exist_ok=True)
        safe_io.save_npz(path, what="3D predictions", **arr)
        out[section] = str(path)
    return out


# ---------------------------------------------------------------------------------------------------- figure
def frame_figure(rows: Sequence[Tuple[np.ndarray, ...]], tile_width: int = 240) -> np.ndarray:
    """One RGB image, a row per frame: GT instances | rgb | predicted instances | panoptic (class colour, instance
    borders dark).

    Args:
        rows: per frame, (gt_instance, rgb uint8, pred_instance, pred_semantic or None); a missing semantic map
            gives a black tile.
        tile_width: width of each tile in pixels (height from the prediction's aspect ratio).
    """
    from cues3d_ns.core.palette import colorize_ids
    from cues3d_ns.core.semantics import semantic_palette

    out = []
    for gt_inst, rgb, pred_inst, pred_sem in rows:
        h, w = pred_inst.shape
        th = max(1, round(tile_width * h / w))

        def fit(img, nearest=True):
            return cv2.resize(img, (tile_width, th), interpolation=cv2.INTER_NEAREST if nearest else cv2.INTER_AREA)

        n_ids = max(int(gt_inst.max(initial=0)), int(pred_inst.max(initial=0))) + 2
        tiles = [fit(colorize_ids(gt_inst, n_ids)), fit(np.asarray(rgb, np.uint8), False), fit(colorize_ids(pred_inst, n_ids))]
        if pred_sem is not None:
            pal = (semantic_palette(int(pred_sem.max(initial=0)) + 2) * 255).astype(np.uint8)
            pan = pal[pred_sem].copy()
            edge = np.zeros(pred_inst.shape, bool)
            edge[:, 1:] |= pred_inst[:, 1:] != pred_inst[:, :-1]
            edge[1:, :] |= pred_inst[1:, :] != pred_inst[:-1, :]
            pan[edge] = (pan[edge] * 0.25).astype(np.uint8)
            tiles.append(fit(pan))
        else:
            tiles.append(np.zeros((th, tile_width, 3), np.uint8))
        out.append(np.concatenate(tiles, axis=1))
    return np.concatenate(out, axis=0) if out else np.zeros((1, 4 * tile_width, 3), np.uint8)


def figure_indices(n: int, k: int) -> List[int]:
    if n <= k:
        return list(range(n))
    return sorted({int(round(i)) for i in np.linspace(0, n - 1, k)})


# ---------------------------------------------------------------------------------------------------- glue
@dataclass
class _Frame:
    """A held-out frame's predictions and camera (input frame), whichever way they were obtained."""

    stem: str
    instance: np.ndarray
    confidence: Optional[np.ndarray]
    semantic: Optional[np.ndarray]
    rgb: Optional[np.ndarray]  # uint8, only for the figure frames
    c2w: np.ndarray
    intrinsics: Tuple[float, float, float, float]


def _frames_from_maps(predictions: Path, data: Path, stems_wanted: Optional[Sequence[str]] = None,
                      held_out_only: bool = False) -> List[_Frame]:
    """Label maps on disk (``cues3d render-labels`` layout: DIR/instance/<stem>.png [+ DIR/semantic/<stem>.png],
    or the PNGs directly in DIR) with the cameras of the scene's ``transforms.json``."""
    predictions = Path(predictions)
    inst_dir = predictions / "instance" if (predictions / "instance").is_dir() else predictions
    sem_dir = predictions / "semantic"
    transforms = Path(data) / layout.TRANSFORMS_FILE if Path(data).is_dir() else Path(data)
    if not transforms.is_file():
        raise label_io.LabelDataError(f"{transforms}: missing (the scene's cameras are needed with --predictions)")
    meta = json.loads(transforms.read_text())
    frames_meta = {Path(f["file_path"]).stem: f for f in meta.get("frames", [])}
    stems = sorted(p.stem for p in inst_dir.glob("*.png")) if stems_wanted is None else list(stems_wanted)
    if held_out_only:
        held = set(held_out_stems(frames_meta))
        stems = [s for s in stems if s in held]
    if not stems:
        raise label_io.LabelDataError(f"{inst_dir}: no instance maps (<stem>.png)")
    out = []
    for stem in stems:
        if stem not in frames_meta:
            raise label_io.LabelDataError(f"{inst_dir / (stem + '.png')}: frame {stem} is not in {transforms}")
        f = frames_meta[stem]
        inst = label_io.read_label_map(inst_dir / f"{stem}.png", "predicted instance map").astype(np.int64)
        sem = (label_io.read_label_map(sem_dir / f"{stem}.png", "predicted semantic map").astype(np.int64)
               if (sem_dir / f"{stem}.png").is_file() else None)
        k = {key: float(f.get(key, meta.get(key, 0.0))) for key in ("fl_x", "fl_y", "cx", "cy", "w", "h")}
        if not k["fl_x"] or not k["w"]:
            raise label_io.LabelDataError(f"{transforms}: frame {stem} has no intrinsics (fl_x, fl_y, cx, cy, w, h)")
        k["fl_y"] = k["fl_y"] or k["fl_x"]
        h, w = inst.shape
        rgb_path = transforms.parent / f["file_path"]
        rgb = cv2.imread(str(rgb_path), cv2.IMREAD_COLOR)
        rgb = cv2.resize(rgb, (w, h))[..., ::-1] if rgb is not None else np.zeros((h, w, 3), np.uint8)
        out.append(_Frame(stem, inst, None, sem, rgb, np.asarray(f["transform_matrix"], dtype=np.float64),
                          intrinsics_at(k, w, h)))
    return out


def held_out_frames(pipeline, min_accumulation: float, inst_class: Optional[np.ndarray],
                    keep_rgb: Sequence[int], cache: Optional[Dict] = None) -> List[_Frame]:
    """The run's renders of its held-out frames (instance, confidence, voted class; RGB for ``keep_rgb``), with each
    camera in the input frame and units, as the 2D metrics and the sensor-depth protocol read them."""
    from cues3d_ns.runs.render import dataparser_frame, render_frames

    transform, scale = dataparser_frame(pipeline)
    cameras = pipeline.datamanager.eval_dataset.cameras
    out = []
    for k, fr in enumerate(render_frames(pipeline, "test", min_accumulation, description="Evaluating", cache=cache)):
        cam = cameras[fr.index:fr.index + 1]
        c2w_model = cam.camera_to_worlds[0].cpu().numpy().astype(np.float64)
        c2w = np.eye(4)
        c2w[:3, :3] = transform[:3, :3].T @ c2w_model[:3, :3]  # p_model = s (R p + t): rotation R^T, units / s
        c2w[:3, 3] = to_input_frame(c2w_model[None, :3, 3], transform, scale)[0]
        intr = tuple(float(v) for v in (cam.fx[0], cam.fy[0], cam.cx[0], cam.cy[0]))
        inst = fr.instance.astype(np.int64)
        sem = inst_class[inst] if inst_class is not None else None
        rgb = (np.clip(fr.rgb, 0, 1) * 255).astype(np.uint8) if k in keep_rgb else None
        out.append(_Frame(fr.stem, inst, fr.confidence.astype(np.float32), sem, rgb, c2w, intr))
    return out


def sensor_frames(frames: Sequence[_Frame], gt: Path, units_per_metre: float) -> Iterable[SensorFrame]:
    """Each held-out frame with its sensor depth (``GT/depth/``) and the depth camera's intrinsics, for
    :func:`sensor_depth_labels`."""
    dk = read_depth_intrinsics(gt)
    for fr in frames:
        depth = read_depth(depth_file(gt, fr.stem)) * units_per_metre
        dh, dw = depth.shape
        h, w = fr.instance.shape
        if dk is not None:
            d_intr = intrinsics_at(dk, dw, dh)
        else:  # the depth map is the colour camera's, possibly at another resolution
            if abs(dh * w / dw - h) > 1.0:
                raise label_io.LabelDataError(
                    f"{depth_file(gt, fr.stem)}: depth is {dw}x{dh}, the frame {w}x{h} (another aspect ratio) and there "
                    f"is no {Path(gt) / DEPTH_DIR / DEPTH_INTRINSICS_FILE} for the depth camera")
            fx, fy, cx, cy = fr.intrinsics
            d_intr = (fx * dw / w, fy * dh / h, cx * dw / w, cy * dh / h)
        yield SensorFrame(fr.stem, fr.instance, depth, fr.c2w, fr.intrinsics, d_intr, fr.confidence)


@dataclass
class EvalSettings:
    """What ``cues3d eval`` scores and how (plain settings; the command is ``cues3d_ns.cli.main.Eval``)."""

    gt: Path
    """GT folder: instance/<stem>.png, semantic/<stem>.png, classes.json (+ points.ply, points_labels.txt for 3D, depth/ for sensor-depth)."""
    load_config: Optional[Path] = None
    """The run's config.yml (or give --predictions instead)."""
    predictions: Optional[Path] = None
    """Score label maps instead of a run: DIR/instance/<stem>.png [+ DIR/semantic/<stem>.png] of the held-out frames (cues3d render-labels layout); 3D with --protocol sensor-depth."""
    data: Optional[Path] = None
    """With --predictions: the scene folder whose transforms.json has the frames' cameras (default: the parent of --gt)."""
    held_out_only: bool = False
    """With --predictions: score only the frames a run holds out (nerfstudio's 80/20 equal-interval split), e.g. --predictions SCENE/gt for the protocol's ceiling."""
    protocol: Tuple[Literal["rendered", "sensor-depth"], ...] = ("rendered",)
    """3D protocol(s): rendered = training views, rendered depth, 5 cm visibility, no fill; sensor-depth = the authors' (held-out frames, GT/depth, nearest vertex within 5 cm, 10 cm majority fill). Both may be given."""
    superpoints: Optional[Path] = None
    """Per-vertex superpoints of the evaluated points (ScanNet *_vh_clean_2.0.010000.segs.json, `cues3d superpoints` output, or one id per line): adds a '+superpoints' row per protocol (paper Tab. 4 'Cues3D + Superpoint')."""
    points: Optional[Path] = None
    """Point cloud for 3D evaluation (default: GT/points.ply)."""
    gt_labels: Optional[Path] = None
    """Per-vertex GT in the ScanNet encoding class*1000+instance (default: GT/points_labels.txt)."""
    output: Optional[Path] = None
    """JSON file for the results (default: RUN/eval.json, or DIR/eval.json with --predictions); the frame figure goes beside it."""
    per_class: bool = False
    """Also report per-class 3D AP (semantic instance segmentation), per protocol, in the JSON and as a table."""
    constant_confidence: bool = False
    """3D AP with confidence 1 for every instance, as the authors' eval/eval.py (AP becomes R*(1+P)/2); default: real scores."""
    instance_score: InstanceScore = "view-support"
    """3D AP confidence of an instance: its mean rendered probability x the fraction of training views whose corrected label map holds it (view-support), or the probability alone (probability, the score before session 22)."""
    pq_pred_void: Literal["class", "void"] = "class"
    """PQ^scene: predicted class 0 is a stuff class of its own (class, Panoptic Lifting's scorer) or no prediction (void)."""
    depth_tolerance: float = 0.05
    """rendered protocol: visibility test (metres) when projecting labels onto the points."""
    match_radius: float = 0.05
    """sensor-depth protocol: a back-projected pixel votes for the nearest vertex within this distance (metres)."""
    fill_radius: float = 0.1
    """sensor-depth protocol: unlabelled vertices take the majority label within this distance (metres)."""
    metres_per_unit: Optional[float] = None
    """Metres per unit of the poses and points (default: the run's setting; 1 with --predictions)."""
    min_accumulation: float = 0.5
    """rendered protocol: training-view pixels with less rendered opacity carry no label (their rendered depth is no surface)."""
    held_out_min_accumulation: float = 0.0
    """Held-out frames (2D metrics, sensor-depth protocol): pixels with less rendered opacity carry no label; 0 = every pixel labelled, as Panoptic Lifting's PQ^scene and the authors' cloud_pair.py score renders."""
    figure_frames: int = 12
    """Held-out frames shown in eval_frames.png (GT | rgb | instances | panoptic per row); 0 = no figure."""


def evaluate_run(cmd: EvalSettings, session: Optional[RunSession] = None) -> Dict:
    """Score a run (or label maps) against GT; returns the results dict and writes it (``eval.json``).

    Args:
        cmd: What to score and how.
        session: A run already loaded (with its render cache) instead of loading ``cmd.load_config``.
    """
    from nerfstudio.utils.rich_utils import CONSOLE

    from cues3d_ns.io.ply import read_ply
    from cues3d_ns.io.superpoints import read_superpoints
    from cues3d_ns.runs.render import dataparser_frame, project_labels
    from cues3d_ns.runs.session import RunSession, instance_support, run_dir_of

    gt = Path(cmd.gt)
    classes = read_gt_classes(gt)
    protocols = tuple(dict.fromkeys(getattr(cmd, "protocol", ("rendered",))))
    for p in protocols:
        if p not in PROTOCOLS:
            raise label_io.LabelDataError(f"unknown 3D protocol {p!r} (choose from {', '.join(PROTOCOLS)})")
    from_maps = getattr(cmd, "predictions", None) is not None
    if from_maps and "rendered" in protocols:
        raise label_io.LabelDataError("--protocol rendered needs a trained run (--load-config); label maps "
                                      "(--predictions) can be scored with --protocol sensor-depth")
    if not from_maps and cmd.load_config is None:
        raise label_io.LabelDataError("cues3d eval needs --load-config RUN/config.yml or --predictions DIR")
    figure_frames = int(getattr(cmd, "figure_frames", 12))

    inst_class = None
    support = None  # per instance id, the weight of its 3D AP score (the run's view support)
    if from_maps:
        data = Path(cmd.data) if getattr(cmd, "data", None) else gt.parent
        frames = _frames_from_maps(cmd.predictions, data, held_out_only=bool(getattr(cmd, "held_out_only", False)))
        results: Dict = {"predictions": str(cmd.predictions), "gt": str(gt)}
        units_per_metre = 1.0 / float(getattr(cmd, "metres_per_unit", None) or 1.0)
        if all(f.semantic is not None for f in frames):
            top = max(int(c["id"]) for c in classes)
            for f in frames:
                if int(f.semantic.max(initial=0)) > top:
                    raise label_io.LabelDataError(
                        f"{Path(cmd.predictions) / 'semantic' / (f.stem + '.png')}: class {int(f.semantic.max())} but "
                        f"{gt / CLASSES_FILE} lists class ids up to {top}")
            inst_class = majority_classes([f.instance for f in frames], [f.semantic for f in frames])
        out_dir = Path(cmd.output).parent if cmd.output else Path(cmd.predictions)
        if not cmd.output:  # e.g. --predictions SCENE/gt: never write results into the scene's ground truth
            safe_io.refuse_scene_inputs(out_dir / layout.EVAL_FILE, "--output elsewhere")
    else:
        if session is None:
            session = RunSession(cmd.load_config, test_mode="test")
            step = session.step
        else:  # as before sessions: a run loaded by the caller reports the model's step (-1: none recorded)
            step = int(session.pipeline.model.step) if hasattr(session.pipeline.model, "step") else -1
        pipeline, cache = session.pipeline, session.render_cache
        results = {"step": step, "config": str(cmd.load_config), "gt": str(gt)}
        sem_state = pipeline.model.semantics
        inst_class_arr = sem_state.instance_class.cpu().numpy() if sem_state.has_classes else None
        if inst_class_arr is not None:
            inst_class = {int(i): int(c) for i, c in enumerate(inst_class_arr)}
        support = instance_support(pipeline, getattr(cmd, "instance_score", "view-support"))
        mpu = getattr(cmd, "metres_per_unit", None) or float(getattr(pipeline.config, "metres_per_unit", 1.0))
        units_per_metre = 1.0 / float(mpu)
        test_stems = [Path(p).stem for p in pipeline.datamanager.eval_dataset._dataparser_outputs.image_filenames]
        has_2d_gt = all((gt / layout.GT_INSTANCE_DIR / f"{s}.png").is_file() for s in test_stems)
        need = has_2d_gt or "sensor-depth" in protocols
        keep_rgb = figure_indices(len(test_stems), figure_frames)
        # Held-out renders are scored whole (no opacity cut), as the reference protocols do: the argmax of the rendered
        # logits is the label wherever the field is semi-transparent (a 160x120 floor often renders at opacity < 0.5).
        frames = (held_out_frames(pipeline, cmd.held_out_min_accumulation, inst_class_arr, keep_rgb, cache)
                  if need else [])
        out_dir = Path(cmd.output).parent if cmd.output else run_dir_of(cmd.load_config)

    # ------------------------------------------------------------------ 2D on the held-out frames
    stems = [f.stem for f in frames]
    has_2d = bool(frames) and all((gt / layout.GT_INSTANCE_DIR / f"{s}.png").is_file() and (gt / layout.GT_SEMANTIC_DIR / f"{s}.png").is_file()
                                  for s in stems)
    gt_inst, gt_sem = [], []
    if has_2d:
        for fr in frames:
            gi, gs = gt / layout.GT_INSTANCE_DIR / f"{fr.stem}.png", gt / layout.GT_SEMANTIC_DIR / f"{fr.stem}.png"
            h, w = fr.instance.shape
            gt_inst.append(label_io.fit_to_camera(label_io.read_label_map(gi, "GT instance map"), h, w, gi).astype(np.int64))
            gt_sem.append(label_io.fit_to_camera(label_io.read_label_map(gs, "GT semantic map"), h, w, gs).astype(np.int64))
    pred_void_is_class = getattr(cmd, "pq_pred_void", "class") == "class"
    if not has_2d:
        results["2d"] = {"note": f"no GT 2D maps for the held-out frames in {gt / 'instance'}; 2D metrics skipped"}
    elif all(f.semantic is not None for f in frames):
        results["2d"] = score_2d([f.semantic for f in frames], [f.instance for f in frames], gt_sem, gt_inst, classes,
                                 pred_void_is_class)
    else:
        results["2d"] = {"frames": len(frames), "note": "no semantic predictions: PQ/mIoU need classes"}

    # The user's own 2D semantic maps of the same held-out frames, scored the same way: what multi-view voting
    # must beat (paper: voting across views avoids single-view inconsistency).
    input_sem = None
    if has_2d:
        if from_maps:  # the scene's own semantics/ (the input a run on it would be trained with), when it has them
            sem_paths = label_io.resolve_label_paths(data, [Path(f"{s}.png") for s in stems], label_io.SEMANTIC_KEY,
                                                     label_io.SEMANTIC_DIR)
        else:
            outputs = pipeline.datamanager.eval_dataset._dataparser_outputs
            sem_paths = label_io.resolve_label_paths(Path(pipeline.datamanager.config.dataparser.data),
                                                     outputs.image_filenames, label_io.SEMANTIC_KEY,
                                                     label_io.SEMANTIC_DIR)
        if len(sem_paths) == len(gt_sem) and all(p.is_file() for p in sem_paths):
            input_sem = [label_io.fit_to_camera(label_io.read_label_map(p, "semantic map"), *g.shape, p)
                         .astype(np.int64) for p, g in zip(sem_paths, gt_sem)]
            top = max(int(c["id"]) for c in classes)
            if from_maps and any(int(m.max(initial=0)) > top for m in input_sem):
                input_sem = None  # another label space than the GT's (not what a run on this GT trains with)
    if input_sem is not None and not from_maps:
        num_classes = max(int(c["id"]) for c in classes) + 1
        conf_in = sum(metrics.confusion_matrix(p.ravel(), g.ravel(), num_classes) for p, g in zip(input_sem, gt_sem))
        results["2d_input_semantics"] = {k: v for k, v in metrics.semantic_scores(conf_in).items()
                                         if k in ("miou", "macc")}
    # Small objects (issue 17): per class, voted vs input; instance recall by size.
    if has_2d and all(f.semantic is not None for f in frames):
        results["2d_per_class"] = score_2d_per_class([f.semantic for f in frames], gt_sem, classes, input_sem)
    if has_2d:
        results["2d_instance_recall"] = score_instance_recall([f.instance for f in frames], gt_inst, gt_sem, classes,
                                                              read_gt_instance_names(gt))

    # ------------------------------------------------------------------ 3D on the GT point cloud
    points = Path(cmd.points) if cmd.points else gt / layout.GT_POINTS_FILE
    labels_path = Path(cmd.gt_labels) if cmd.gt_labels else gt / layout.GT_POINT_LABELS_FILE
    if points.is_file() and labels_path.is_file():
        v = read_ply(points)
        xyz = np.stack([v["x"], v["y"], v["z"]], 1).astype(np.float64)
        gt_labels = np.loadtxt(labels_path, dtype=np.int64).reshape(-1)
        if len(gt_labels) != len(xyz):
            raise label_io.LabelDataError(f"{labels_path}: {len(gt_labels)} labels for {len(xyz)} points in {points}")
        sp = read_superpoints(cmd.superpoints, len(xyz)) if getattr(cmd, "superpoints", None) else None
        arrays: Dict[str, Dict] = {}
        constant = bool(getattr(cmd, "constant_confidence", False))
        # what ranks the instances for 3D AP; label maps (--predictions) carry no probability, their points' vote share
        results["instance_score"] = ("constant" if constant else "vote share" if from_maps
                                     else "view-support" if support is not None else "probability")
        if "rendered" in protocols:
            transform, scale = dataparser_frame(pipeline)
            proj = project_labels(pipeline, to_model_frame(xyz, transform, scale), cmd.depth_tolerance, cmd.min_accumulation,
                                  cache=cache)
            extra = {"points_seen": int((proj["views"] > 0).sum())}
            results.update(protocol_rows(gt_labels, "rendered", proj["instance"], proj["confidence"], proj["instance"] > 0,
                                         classes, inst_class, sp, cmd.per_class, extra, arrays=arrays,
                                         constant_confidence=constant, support=support))
        if "sensor-depth" in protocols:
            match_r = getattr(cmd, "match_radius", 0.05) * units_per_metre
            fill_r = getattr(cmd, "fill_radius", 0.1) * units_per_metre
            res = sensor_depth_labels(xyz, sensor_frames(frames, gt, units_per_metre), match_r, fill_r)
            proj = res["projected"]
            extra = {"frames": len(frames), "points_seen": int((res["votes"] > 0).sum()),
                     "points_projected": int(proj.sum()), "points_filled": int(((res["instance"] > 0) & ~proj).sum()),
                     "fill_rounds": int(res["fill_rounds"])}
            rows = protocol_rows(gt_labels, "sensor-depth", res["instance"], res["confidence"], proj, classes,
                                 inst_class, sp, cmd.per_class, extra, subset=proj, arrays=arrays,
                                 constant_confidence=constant, support=support)
            results.update(rows)
        from cues3d_ns.runs.eval_summary import AP_MATCHES_KEY, ap_matches

        for section, path in save_prediction_arrays(out_dir, arrays).items():
            results[section]["predictions_file"] = path
            # the compact GT/prediction overlaps `cues3d eval-summary` pools AP over scenes with
            arr = arrays[section]
            results[section][AP_MATCHES_KEY] = ap_matches(
                arr["gt_labels"], [arr["instance"] == i for i in arr["instance_ids"]], arr["instance_scores"],
                arr["valid_class_ids"])
    else:
        results["3d_note"] = f"no {points} + {labels_path}: 3D metrics skipped"

    # ------------------------------------------------------------------ grouping (phase 2)
    if not from_maps:

        summary = run_dir_of(cmd.load_config) / layout.PHASE2_SUMMARY_FILE
        if summary.is_file():
            grouping = json.loads(summary.read_text()).get("grouping")
            if grouping:
                results["grouping"] = {"ari_before": grouping["before"]["ari"], "ari_after": grouping["after"]["ari"],
                                       "nmi_before": grouping["before"]["nmi"], "nmi_after": grouping["after"]["nmi"]}

    # ------------------------------------------------------------------ figure + files
    if has_2d and figure_frames > 0:
        picks = figure_indices(len(frames), figure_frames)
        fig = frame_figure([(gt_inst[i], frames[i].rgb if frames[i].rgb is not None else np.zeros((*frames[i].instance.shape, 3), np.uint8),
                             frames[i].instance, frames[i].semantic) for i in picks])
        fig_path = out_dir / FIGURE_FILE
        fig_path.parent.mkdir(parents=True, exist_ok=True)
        safe_io.write_image(fig_path, np.ascontiguousarray(fig[..., ::-1]))
        results["figure"] = str(fig_path)

    results = _clean(results)
    out = Path(cmd.output) if cmd.output else out_dir / layout.EVAL_FILE
    out.parent.mkdir(parents=True, exist_ok=True)
    safe_io.write_text(out, json.dumps(results, indent=2), "evaluation results")
    print_table(results)
    CONSOLE.print(f"Wrote {out}" + (f" and {results['figure']} (per frame: GT | rgb | instances | panoptic)"
                                    if "figure" in results else ""))
    return results


def _row_label(section: str, row: Dict) -> str:
    if section.startswith("3d") and isinstance(row, dict) and "protocol" in row:
        return f"3d {row['protocol']}{' +superpoints' if row.get('superpoints') else ''}"
    return section


def print_table(results: Dict) -> None:
    from rich.table import Table

    from nerfstudio.utils.rich_utils import CONSOLE

    table = Table(title="Cues3D evaluation")
    table.add_column("metric")
    table.add_column("value", justify="right")
    counts = {"frames", "points", "points_seen", "points_labelled", "points_projected", "points_filled", "instances",
              "fill_rounds"}
    for section, row in results.items():
        if not isinstance(row, dict) or section in (PER_CLASS_2D, RECALL_2D):
            continue
        label = _row_label(section, row)
        for key, value in row.items():
            if isinstance(value, (int, float)) and not isinstance(value, bool):
                shown = str(int(value)) if key in counts else f"{100 * value:.1f}"
                table.add_row(f"{label} {key}", shown)
    CONSOLE.print(table)
    CONSOLE.print("(AP, PQ, mIoU, mAcc, ARI, NMI in %; *_subset: on the points the projection itself labels"
                  + (f"; 3D AP ranks instances by {results['instance_score']})" if "instance_score" in results else ")"))
    per = [(s, r) for s, r in results.items() if isinstance(r, dict) and isinstance(r.get("per_class"), dict)]
    if per:
        ptable = Table(title="Per-class 3D AP (%)")
        ptable.add_column("class")
        for section, row in per:
            for k in ("AP", "AP50", "AP25"):
                ptable.add_column(f"{_row_label(section, row)} {k}", justify="right")
        names = list(dict.fromkeys(n for _, r in per for n in r["per_class"]))
        for name in names:
            cells = []
            for _, row in per:
                v = row["per_class"].get(name, {})
                cells += ["-" if v.get(k) is None else f"{100 * v[k]:.1f}" for k in ("ap", "ap50", "ap25")]
            ptable.add_row(name, *cells)
        CONSOLE.print(ptable)
    print_small_object_tables(results)


PER_CLASS_2D = "2d_per_class"
RECALL_2D = "2d_instance_recall"


def _pct(v) -> str:
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{100 * v:.1f}"


def print_small_object_tables(results: Dict) -> None:
    """The per-class 2D table (voted vs input IoU, GT pixels) and the instance recall by size, when present."""
    from rich.table import Table

    from nerfstudio.utils.rich_utils import CONSOLE

    row = results.get(PER_CLASS_2D)
    if isinstance(row, dict) and isinstance(row.get("per_class"), dict):
        has_input = "miou_input" in row
        t = Table(title=f"Per-class 2D IoU (%), {row.get('frames', '?')} held-out frames")
        for col in ("class", "GT pixels", "IoU voted") + (("IoU input", "voted - input") if has_input else ()):
            t.add_column(col, justify="left" if col == "class" else "right")
        for name, r in row["per_class"].items():
            cells = [name, str(r["gt_pixels"]), _pct(r["iou"])]
            if has_input:
                cells += [_pct(r.get("iou_input")), _pct(r.get("iou_delta"))]
            t.add_row(*cells)
        miou, miou_in = row.get("miou"), row.get("miou_input")
        delta = miou - miou_in if miou is not None and miou_in is not None else None
        t.add_row("mean (mIoU)", "", _pct(miou), *((_pct(miou_in), _pct(delta)) if has_input else ()))
        CONSOLE.print(t)
    row = results.get(RECALL_2D)
    if isinstance(row, dict) and "things" in row:
        t = Table(title="Instance recall by mean pixel area",
                  caption=f"GT things matched at IoU > {row.get('iou_threshold', 0.5)}, {row.get('frames', '?')} "
                          "held-out frames pooled")
        for col in ("GT things", "count", "matched", "recall %"):
            t.add_column(col, justify="left" if col == "GT things" else "right")
        labels = {"lt100": "< 100 px", "100_500": "100-500 px", "500_2000": "500-2000 px", "ge2000": ">= 2000 px",
                  "lt500": "< 500 px", "ge500": ">= 500 px"}
        for key, shown in labels.items():
            if f"things_{key}" in row:
                t.add_row(shown, str(row[f"things_{key}"]), str(row[f"matched_{key}"]), _pct(row.get(f"recall_{key}")))
        t.add_row("all", str(row["things"]), str(row["matched"]), _pct(row.get("recall")))
        CONSOLE.print(t)
