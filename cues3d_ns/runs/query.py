"""Open-vocabulary 3D object query (paper "Open-Vocabulary 3D Object Query"): text → ranked instances.

Each instance gets a multi-view feature: the mean CLIP image embedding of its masks in the corrected maps M̃ of
all training views. A text query is ranked by cosine similarity to those features. Features are stored on the
model (``SemanticState.instance_embeddings``, i.e. in the checkpoint) so the viewer's text box only needs CLIP's
text tower. CLIP weights always come from a local file: nothing is downloaded; the session keeps the CLIP model loaded.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from rich.progress import track

from nerfstudio.utils.rich_utils import CONSOLE

from cues3d_ns.core.clip_features import extract_mask_features, instance_embeddings
from cues3d_ns.runs.render import training_images
from cues3d_ns.runs.session import RunSession


def compute_instance_embeddings(pipeline, clip, min_area: int = 100) -> np.ndarray:
    """(U, D) multi-view CLIP features of the run's instances from the training views and M̃."""
    maps = pipeline.labels.all_maps()
    features = extract_mask_features(clip, training_images(pipeline), maps, min_area=min_area,
                                     progress=lambda it: track(it, total=len(maps), description="CLIP mask features",
                                                               console=CONSOLE, transient=True))
    return instance_embeddings(features, pipeline.model.config.num_instances - 1)


def store_embeddings_in_checkpoint(session: RunSession, embeddings: np.ndarray) -> Path:
    """The instance features into the session's checkpoint, atomically (:meth:`RunSession.update_checkpoint`), so
    the viewer's text box finds them without recomputing.

    Args:
        session: the loaded run.
        embeddings: (K+1, D) per-instance features (stored as float32).

    Returns:
        The checkpoint's path.
    """
    return session.update_checkpoint({
        "_model.semantics.instance_embeddings": torch.from_numpy(np.asarray(embeddings, np.float32))})
