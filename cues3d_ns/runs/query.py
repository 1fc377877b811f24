"""Open-vocabulary 3D object query (paper "Open-Vocabulary 3D Object Query"): text → ranked instances.

Each instance gets a multi-view feature: the mean CLIP image embedding of its masks in the corrected maps M̃ of
all training views. A text query is ranked by cosine similarity to those features. Features are stored on the
model (``SemanticState.instance_embeddings``, i.e. in the checkpoint) so the viewer's text box only needs CLIP's
text tower. CLIP weights always come from a local file: nothing is downloaded.
"""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional, Tuple

import numpy as np
import torch

_CLIP_CACHE: dict = {}


def load_clip_cached(model_name: str, checkpoint: Path, device: str, config_file: Optional[Path] = None):
    from cues3d_ns.core.clip_features import load_clip

    key = (model_name, str(checkpoint), str(device), str(config_file))
    if key not in _CLIP_CACHE:
        _CLIP_CACHE[key] = load_clip(model_name, checkpoint, device, config_file=config_file)
    return _CLIP_CACHE[key]


def training_images(pipeline):
    """The training views as (H, W, 3) uint8 RGB at the cameras' resolution, loaded one at a time."""
    import cv2

    dataset = pipeline.datamanager.train_dataset
    cams = dataset.cameras
    for i in range(len(dataset)):
        image = dataset.get_numpy_image(i)[..., :3]
        h, w = int(cams.height[i]), int(cams.width[i])
        if image.shape[:2] != (h, w):
            image = cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA)
        yield image


def compute_instance_embeddings(pipeline, clip, min_area: int = 100) -> np.ndarray:
    """(U, D) multi-view CLIP features of the run's instances from the training views and M̃."""
    from rich.progress import track

    from cues3d_ns.core.clip_features import extract_mask_features, instance_embeddings
    from nerfstudio.utils.rich_utils import CONSOLE

    maps = pipeline.labels.all_maps()
    features = extract_mask_features(clip, training_images(pipeline), maps, min_area=min_area,
                                     progress=lambda it: track(it, total=len(maps), description="CLIP mask features",
                                                               console=CONSOLE, transient=True))
    return instance_embeddings(features, pipeline.model.config.num_instances - 1)


def rank_with_embeddings(text: str, clip, embeddings: np.ndarray, top_k: int = 5) -> List[Tuple[int, float]]:
    from cues3d_ns.core.clip_features import rank_instances

    scores = rank_instances(text, clip, embeddings)
    order = [int(i) for i in np.argsort(-scores, kind="stable") if np.isfinite(scores[i])]
    return [(i, float(scores[i])) for i in order[:top_k]]


def rank_instances_for_model(model, text: str, top_k: int = 5) -> List[Tuple[int, float]]:
    """What the viewer's text box calls: needs ``clip_checkpoint`` in the model config and stored embeddings."""
    cfg = model.config
    if cfg.clip_checkpoint is None:
        raise RuntimeError("no CLIP weights configured: --pipeline.model.clip-checkpoint PATH")
    emb = model.semantics.instance_embeddings
    if emb.numel() == 0:
        raise RuntimeError("no instance features yet: run `cues3d query --load-config RUN/config.yml ...` once")
    clip = load_clip_cached(cfg.clip_model, cfg.clip_checkpoint, str(model.device), cfg.clip_config_file)
    return rank_with_embeddings(text, clip, emb.cpu().numpy(), top_k)


def store_embeddings_in_checkpoint(config, config_path: Path, step: int, embeddings: np.ndarray) -> Path:
    """The instance features into the checkpoint ``load_pipeline`` loaded, atomically (``inference.update_checkpoint``),
    so the viewer's text box finds them without recomputing."""
    from cues3d_ns.runs.session import update_checkpoint

    return update_checkpoint(config, config_path, step, {
        "_model.semantics.instance_embeddings": torch.from_numpy(np.asarray(embeddings, np.float32))})
