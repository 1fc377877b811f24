"""Multi-view semantic voting on a trained pipeline (paper Sec. 3.5), run by the pipeline after training and by
``cues3d vote``; the voting itself is :mod:`cues3d_ns.core.semantics`."""

from __future__ import annotations

from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from cues3d_ns.core import semantics
from cues3d_ns.io import label_io, layout, safe_io
from cues3d_ns.io.votes import save_votes
from cues3d_ns.method.state import PHASE_CROSS_ENTROPY


def vote_semantics(pipeline, semantics_dir: Optional[Path] = None, classes_file: Optional[Path] = None,
                   stuff_names: Optional[Sequence[str]] = None, rule: Optional[str] = None) -> Optional[Dict]:
    """Multi-view semantic voting (paper Sec. 3.5) over the training views; stores the result on the model.

    Uses the corrected maps M̃ of phase 3 and the user's 2D semantic maps (any open-vocabulary segmenter) with
    ``classes.txt``.

    Args:
        pipeline: a trained ``Cues3DPipeline`` in phase 3.
        semantics_dir: folder of ``<stem>.png`` semantic maps (default: per frame ``semantic_file_path`` or
            ``semantics/<stem>.png``).
        classes_file: the class list (default: the scene's ``classes.txt``).
        stuff_names: the stuff class names (default: wall, floor, ceiling).
        rule: the per-view vote (``overlap`` / ``iou``; default: the run's ``--pipeline.vote-rule``, older runs: the
            paper's overlap).

    Returns:
        None when the scene has no semantic maps or no class list (nothing to vote with), else ``votes``,
        ``instance_class``, ``instance_score``, ``class_names``, ``stuff_ids`` and ``rule``.

    Raises:
        RuntimeError: the pipeline is not in phase 3.
        LabelDataError: a semantic map has a class index beyond the class list (or is unreadable / misaligned).
    """
    sources = semantic_sources(pipeline, semantics_dir, classes_file)
    if sources is None:
        return None
    if int(pipeline.labels.phase) != PHASE_CROSS_ENTROPY:
        raise RuntimeError("semantic voting needs the corrected instance maps of phase 3; train past the phase switch")
    instance_maps = pipeline.labels.all_maps()
    semantic_maps, names = read_semantic_maps(sources, [m.shape for m in instance_maps])
    num_slots = pipeline.model.config.num_instances
    if rule is None:
        rule = getattr(pipeline.config, "vote_rule", "overlap")
    votes = semantics.voting_matrix(instance_maps, semantic_maps, num_instances=num_slots - 1, num_classes=len(names),
                                    rule=rule)
    inst_class = semantics.instance_classes(votes)
    inst_score = semantics.instance_class_confidence(votes)
    stuff = semantics.stuff_class_ids(names, stuff_names) if stuff_names is not None else semantics.stuff_class_ids(names)
    colors = semantics.semantic_palette(len(names))
    pipeline.model.semantics.set(inst_class, inst_score, names, colors, stuff)
    return {"votes": votes, "instance_class": inst_class, "instance_score": inst_score, "class_names": names,
            "stuff_ids": list(stuff), "rule": rule}


def semantic_sources(pipeline, semantics_dir: Optional[Path] = None, classes_file: Optional[Path] = None
                     ) -> Optional[Tuple[List[Path], Path]]:
    """Where the training views' 2D semantic maps and the class list are, or None when the scene has no maps or no list.

    Args:
        pipeline: a ``Cues3DPipeline`` (its datamanager names the scene and the training images).
        semantics_dir: folder of ``<stem>.png`` semantic maps (default: per frame ``semantic_file_path`` or
            ``semantics/<stem>.png``).
        classes_file: the class list (default: the scene's ``classes.txt``).

    Returns:
        ``(one map path per training view, the class list file)``, or None.
    """
    dm = pipeline.datamanager
    data = Path(dm.config.dataparser.data)
    filenames = dm.train_dataparser_outputs.image_filenames
    if semantics_dir is not None:
        paths = [Path(semantics_dir) / f"{Path(p).stem}.png" for p in filenames]
    else:
        paths = label_io.resolve_label_paths(data, filenames, label_io.SEMANTIC_KEY, label_io.SEMANTIC_DIR)
    classes_file = Path(classes_file) if classes_file is not None else label_io.data_root(data) / layout.CLASSES_FILE
    if not any(p.is_file() for p in paths) or not classes_file.is_file():
        return None
    return paths, classes_file


def read_semantic_maps(sources: Tuple[List[Path], Path], shapes: Sequence[Tuple[int, int]]
                       ) -> Tuple[List[np.ndarray], List[str]]:
    """The 2D semantic maps and class names of :func:`semantic_sources`, each map fitted to its view's shape.

    Args:
        sources: what :func:`semantic_sources` found.
        shapes: per training view, the (H, W) each map is fitted to (the instance maps' shapes).

    Returns:
        ``(maps, class_names)``.

    Raises:
        LabelDataError: a semantic map has a class index beyond the class list (or is unreadable / misaligned).
    """
    paths, classes_file = sources
    names = label_io.read_class_names(classes_file)
    maps = []
    for path, shape in zip(paths, shapes):
        sem = label_io.fit_to_camera(label_io.read_label_map(path, "semantic map"), *shape, path, "semantic map")
        if int(sem.max(initial=0)) >= len(names):
            raise label_io.LabelDataError(
                f"{path}: semantic map has class index {int(sem.max())} but {classes_file} lists only {len(names)} classes (0..{len(names) - 1})"
            )
        maps.append(sem)
    return maps, names


def save_vote_result(run_dir: Path, result: Dict) -> Path:
    """``RUN/semantic_votes.npz`` (V, classes, stuff) + a readable ``RUN/instance_classes.json``."""
    path = Path(run_dir) / layout.VOTES_FILE
    save_votes(path, result["votes"], result["class_names"], result["stuff_ids"])
    names = result["class_names"]
    table = [{"instance": int(u), "class": names[int(c)], "class_id": int(c), "votes": int(result["votes"][u].sum()),
              "confidence": round(float(result["instance_score"][u]), 3)}
             for u, c in enumerate(result["instance_class"]) if u > 0 and result["votes"][u].sum() > 0]
    safe_io.write_json(Path(run_dir) / layout.INSTANCE_CLASSES_FILE, table, indent=1)
    return path
