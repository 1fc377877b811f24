"""Writing labelled 3D output: PLY (``cues3d_ns.io.ply``), NPZ and the ScanNet benchmark prediction layout."""

from __future__ import annotations

from pathlib import Path
from typing import Optional, Sequence, Tuple

import numpy as np

from cues3d_ns.io import safe_io
from cues3d_ns.io.ply import write_ply


def write_labelled_points(path: Path, xyz: np.ndarray, rgb: np.ndarray, instance: np.ndarray,
                          semantic: Optional[np.ndarray] = None, instance_ids: Optional[np.ndarray] = None,
                          instance_scores: Optional[np.ndarray] = None,
                          instance_semantic: Optional[np.ndarray] = None, class_names: Optional[Sequence[str]] = None) -> None:
    """Labelled points as ``.ply`` (x y z red green blue instance semantic) or ``.npz`` (arrays + per-instance)."""
    path = Path(path)
    semantic = np.zeros(len(xyz), np.int32) if semantic is None else semantic
    rgb8 = np.clip(np.asarray(rgb) * (255.0 if np.asarray(rgb).dtype.kind == "f" else 1.0), 0, 255).round().astype(np.uint8)
    if path.suffix == ".ply":
        write_ply(path, {"x": xyz[:, 0].astype(np.float32), "y": xyz[:, 1].astype(np.float32),
                         "z": xyz[:, 2].astype(np.float32), "red": rgb8[:, 0], "green": rgb8[:, 1], "blue": rgb8[:, 2],
                         "instance": instance.astype(np.int32), "semantic": semantic.astype(np.int32)})
    elif path.suffix == ".npz":
        safe_io.save_npz(
            path, points=xyz.astype(np.float32), colors=rgb8, instance=instance.astype(np.int32),
            semantic=semantic.astype(np.int32),
            instance_ids=np.asarray([] if instance_ids is None else instance_ids, np.int32),
            instance_scores=np.asarray([] if instance_scores is None else instance_scores, np.float32),
            instance_semantic=np.asarray([] if instance_semantic is None else instance_semantic, np.int32),
            class_names=np.asarray(list(class_names or []), dtype=str),
        )
    else:
        raise ValueError(f"{path}: output must end in .ply or .npz")


def write_scannet_predictions(folder: Path, scene: str, instance: np.ndarray, instance_ids: np.ndarray,
                              instance_scores: np.ndarray, instance_labels: np.ndarray) -> Path:
    """The ScanNet instance benchmark's prediction layout for one scene.

    ``folder/<scene>.txt`` has one line per instance, ``pred_mask/<scene>_<k>.txt <label id> <confidence>``, and
    each ``pred_mask`` file has one 0/1 per vertex (in the order of the evaluated point cloud).

    Args:
        folder: the output folder (created if missing).
        scene: the scene name used in the file names.
        instance: (P,) instance ID per vertex of the evaluated point cloud.
        instance_ids: the instances to write, one mask file each, in this order.
        instance_scores: the confidence of each of ``instance_ids``.
        instance_labels: the benchmark label id of each of ``instance_ids`` (:func:`benchmark_label_ids`).

    Returns:
        The path of ``<scene>.txt``.
    """
    folder = Path(folder)
    (folder / "pred_mask").mkdir(parents=True, exist_ok=True)
    lines = []
    for k, (iid, score, label) in enumerate(zip(instance_ids, instance_scores, instance_labels)):
        rel = f"pred_mask/{scene}_{k:03d}.txt"
        safe_io.save_text_array(folder / rel, (instance == iid).astype(np.uint8), fmt="%d")
        lines.append(f"{rel} {int(label)} {float(score):.6f}")
    summary = folder / f"{scene}.txt"
    safe_io.write_text(summary, "\n".join(lines) + ("\n" if lines else ""))
    return summary


BENCHMARK_ID_KEY = "benchmark_id"  # gt/classes.json: the class's id in the benchmark's own label space


def benchmark_label_ids(class_ids: np.ndarray, classes_json: Path,
                        class_names: Optional[Sequence[str]] = None) -> Tuple[np.ndarray, Optional[str]]:
    """Our class ids -> the benchmark's label ids (NYU40 ids for ScanNet v2, the ScanNet200 ids), as the official
    ScanNet evaluator expects in ``<scene>.txt``.

    Our id 0 ("unlabeled") and classes without a benchmark id map to 0, which the evaluator skips.

    Args:
        class_ids: the run's class ids to map.
        classes_json: the scene's ``classes.json`` (entries with ``id``, ``name`` and ``benchmark_id``).
        class_names: the run's class list; when given, each name must match ``classes.json``'s for that id.

    Returns:
        (ids, note): ``note`` says why ids were left as they are (no classes.json, or no ``benchmark_id`` in it);
        None when they were mapped.

    Raises:
        ValueError: ``classes.json`` is malformed, or a class name disagrees with the run's.
    """
    class_ids = np.asarray(class_ids, dtype=np.int64)
    path = Path(classes_json)
    if not path.is_file():
        return class_ids, f"{path} not found: label ids written as the run's own class indices"
    import json

    try:
        classes = json.loads(path.read_text())
        table = {int(c["id"]): c for c in classes}
    except (ValueError, KeyError, TypeError) as err:
        raise ValueError(f"{path}: expected a list of {{id, name, stuff, benchmark_id}} objects ({err})") from err
    if not any(BENCHMARK_ID_KEY in c for c in classes):
        return class_ids, f"{path} has no {BENCHMARK_ID_KEY}: label ids written as the run's own class indices"
    if class_names is not None:
        for i, name in enumerate(class_names):
            if i in table and i > 0 and str(table[i]["name"]).lower() != str(name).lower():
                raise ValueError(f"{path}: class {i} is {table[i]['name']!r} but the run's class {i} is {name!r}; "
                                 "the run was trained with another class list")
    lut = {i: int(c.get(BENCHMARK_ID_KEY) or 0) for i, c in table.items()}
    return np.asarray([lut.get(int(c), 0) if c > 0 else 0 for c in class_ids], dtype=np.int64), None
