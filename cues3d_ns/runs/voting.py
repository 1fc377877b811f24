"""Voting on a trained run: from 2D semantic maps (:mod:`cues3d_ns.method.voting`, which training runs itself) or,
'Cues3D (CLIP)', from CLIP scores of the corrected masks."""

from __future__ import annotations

from pathlib import Path
from typing import Dict, Optional, Sequence

import torch

from cues3d_ns.core import semantics
from cues3d_ns.core.clip_features import clip_votes, extract_mask_features, instance_embeddings
from cues3d_ns.io import label_io, layout
from cues3d_ns.io.progress import track
from cues3d_ns.method.voting import save_vote_result, vote_semantics  # noqa: F401 - what `cues3d vote` calls
from cues3d_ns.runs.render import training_images


def vote_with_clip(pipeline, clip, classes_file: Optional[Path] = None, stuff_names: Optional[Sequence[str]] = None,
                   threshold: float = 0.7) -> Dict:
    """'Cues3D (CLIP)' (paper Tab. 4-6): each mask of M̃ in each training view is scored against the class prompts
    with CLIP; masks below ``threshold`` are dropped and the rest vote like semantic maps. Also stores the
    per-instance multi-view CLIP features for open-vocabulary queries.

    Args:
        pipeline: The trained pipeline (phase 3).
        clip: A loaded CLIP model (``RunSession.load_clip``).
        classes_file: Class list (default: the scene's classes.txt).
        stuff_names: Class names that are stuff (default: ``layout.STUFF_CLASSES``).
        threshold: Masks whose best class probability is below this cast no vote.
    """
    root = label_io.data_root(Path(pipeline.datamanager.config.dataparser.data))
    names = label_io.read_class_names(Path(classes_file) if classes_file else root / layout.CLASSES_FILE)
    maps = pipeline.labels.all_maps()
    features = extract_mask_features(clip, training_images(pipeline), maps,
                                     progress=lambda views: track(views, "CLIP on the masks of each view", len(maps)))
    num = pipeline.model.config.num_instances - 1
    votes = clip_votes(None, maps, names, clip, num_instances=num, threshold=threshold, features=features)
    inst_class = semantics.instance_classes(votes)
    inst_score = semantics.instance_class_confidence(votes)
    stuff = semantics.stuff_class_ids(names, stuff_names) if stuff_names is not None else semantics.stuff_class_ids(names)
    pipeline.model.semantics.set(inst_class, inst_score, names, semantics.semantic_palette(len(names)), stuff)
    pipeline.model.semantics.instance_embeddings = torch.from_numpy(instance_embeddings(features, num))
    return {"votes": votes, "instance_class": inst_class, "instance_score": inst_score, "class_names": names,
            "stuff_ids": list(stuff)}
