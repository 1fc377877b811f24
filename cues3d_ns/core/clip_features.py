"""CLIP on instance-mask crops: the paper's "Cues3D (CLIP)" semantic voting, and open-vocabulary instance queries.

Without 2D semantic maps, each 2D mask of a corrected instance map M̃_n is cropped from its image and classified
zero-shot with CLIP against one text prompt per class (``"a photo of a {name}."``, the standard CLIP zero-shot
template). Masks whose best similarity is below a threshold are dropped (paper Sec. 4.1: "we exclude masks with a
similarity lower than 0.7"); every kept mask casts one vote per view for its best class, exactly like
:func:`cues3d_ns.core.semantics.voting_matrix`, so the result is the same (K+1, C) voting matrix.

What "similarity" means (our choice, since the paper does not say): raw CLIP image/text cosines lie around
0.2-0.35 for matching pairs, so a 0.7 threshold on them would drop every mask. The threshold therefore applies to
CLIP's zero-shot *class probability*: the softmax over the class prompts of the cosines times CLIP's learned logit
scale (100 for the released models) — the score CLIP's zero-shot classifier reports. ``similarity="cosine"``
thresholds raw cosines instead (then pick a threshold around 0.2-0.3). Note that the softmax score depends on the
class list: a 0.7 probability is easier to reach among 20 ScanNet classes than among 200.

Open-vocabulary queries: the feature of a 3D instance is the mean of the L2-normalised CLIP image embeddings of its
masks over all views (:func:`instance_embeddings`); :func:`rank_instances` scores a text against it by cosine.

Weights are never downloaded: :func:`load_clip` needs a local checkpoint file (e.g. ``open_clip_pytorch_model.bin``
of ``laion/CLIP-ViT-B-32-laion2B-s34B-b79K`` for ``ViT-B-32``) and rejects model names that would fetch files from
the Hugging Face hub. The BPE vocabulary of CLIP's tokenizer ships inside the ``open_clip`` package.

``open_clip`` is imported lazily so that the crop helpers work without it.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, List, Literal, NamedTuple, Optional, Sequence, Tuple, Union

import numpy as np
import torch

from cues3d_ns.core.semantics import add_votes

__all__ = [
    "DEFAULT_MIN_AREA",
    "DEFAULT_TEMPLATE",
    "DEFAULT_THRESHOLD",
    "ClipModel",
    "ClipWeightsError",
    "MaskFeatures",
    "class_prompts",
    "clip_votes",
    "encode_crops",
    "encode_texts",
    "extract_mask_features",
    "instance_embeddings",
    "load_clip",
    "mask_crops",
    "rank_instances",
    "rank_with_embeddings",
    "score_masks",
    "similarity_scores",
    "votes_from_scores",
]

DEFAULT_TEMPLATE = "a photo of a {name}."
DEFAULT_THRESHOLD = 0.7
#: Masks smaller than this (pixels) are not shown to CLIP: at 640x480 they are mostly segmentation noise, and a
#: 10x10 crop upsampled to 224x224 carries no semantics.
DEFAULT_MIN_AREA = 100
#: CLIP's normalisation mean as uint8 RGB: after preprocessing the background becomes ~0, i.e. "no signal".
GREY = (122, 116, 104)

Similarity = Literal["softmax", "cosine"]
Background = Literal["grey", "blur", "keep"]


class ClipWeightsError(ValueError):
    """CLIP weights are missing or would have to be downloaded. The message says what to pass instead."""


class ClipModel(NamedTuple):
    """What :func:`load_clip` returns; unpacks as ``model, preprocess, tokenizer``."""

    model: torch.nn.Module
    preprocess: Callable[[Any], torch.Tensor]  # PIL image → (3, S, S) tensor (open_clip's eval transform)
    tokenizer: Callable[[Sequence[str]], torch.Tensor]

    @property
    def device(self) -> torch.device:
        return next(self.model.parameters()).device


def _import_open_clip():
    from cues3d_ns.core.extras import import_extra

    with warnings.catch_warnings():
        # timm 0.6.7 (pinned by nerfstudio) calls torch.jit.script at import, which newer torch flags as deprecated.
        warnings.filterwarnings("ignore", message=r".*torch\.jit\.script.*", category=FutureWarning)
        return import_extra("clip", "CLIP (cues3d vote --clip-checkpoint, cues3d query, the viewer's text box)")


def _offline_problem(open_clip, model_name: str) -> Optional[str]:
    """Why ``model_name`` cannot be built fully offline, or None."""
    if model_name.startswith("hf-hub:"):
        return "'hf-hub:' model names download from the Hugging Face hub"
    cfg = open_clip.get_model_config(model_name)
    if cfg is None:
        return (f"unknown open_clip model '{model_name}' (see open_clip.list_models(), or pass config_file= with "
                "a JSON model config)")
    text_cfg = cfg.get("text_cfg", {})
    if text_cfg.get("hf_model_name") or text_cfg.get("hf_tokenizer_name") or "siglip" in model_name.lower():
        return f"'{model_name}' uses a Hugging Face text tower/tokenizer, whose files would be downloaded"
    return None


def load_clip(
    model_name: str,
    checkpoint: Optional[Path],
    device: Union[str, torch.device] = "cpu",
    config_file: Optional[Path] = None,
) -> ClipModel:
    """Build an open_clip model from a *local* weights file, in eval mode. Never downloads anything.

    Args:
        model_name: an open_clip architecture name, e.g. ``"ViT-B-32"`` (``-quickgelu`` variants for OpenAI weights).
        checkpoint: local state-dict file (``.bin``/``.pt``/``.safetensors``) for that architecture.
        device: where the model lives.
        config_file: optional JSON model config (or folder of them) registered with open_clip first, for
            architectures open_clip does not ship; its file stem is the model name.
    """
    if checkpoint is None:
        raise ClipWeightsError(
            f"no CLIP weights given for '{model_name}': pass a local checkpoint file (for ViT-B-32, e.g. "
            "open_clip_pytorch_model.bin from laion/CLIP-ViT-B-32-laion2B-s34B-b79K); cues3d-ns never downloads weights"
        )
    checkpoint = Path(checkpoint).expanduser()
    if not checkpoint.is_file():
        raise ClipWeightsError(f"{checkpoint}: CLIP checkpoint file is missing")
    open_clip = _import_open_clip()
    if config_file is not None:
        open_clip.add_model_config(Path(config_file))
    problem = _offline_problem(open_clip, model_name)
    if problem:
        raise ClipWeightsError(f"cannot load CLIP model offline: {problem}")
    # An absolute path can never be mistaken for a pretrained *tag* (e.g. "openai"), which open_clip would download.
    model, _, preprocess = open_clip.create_model_and_transforms(
        model_name, pretrained=str(checkpoint.resolve()), device=device
    )
    model.eval()
    return ClipModel(model, preprocess, open_clip.get_tokenizer(model_name))


# ---------------------------------------------------------------------------------------------------- crops
def _instance_boxes(instance_map: np.ndarray, min_area: int) -> List[Tuple[int, int, int, int, int]]:
    """(id, y0, y1, x0, x1) bounding boxes (end-exclusive) of the instances with at least ``min_area`` pixels."""
    flat = instance_map.ravel().astype(np.int64, copy=False)
    if flat.size == 0 or flat.max() <= 0:
        return []
    counts = np.bincount(flat)
    ids = np.flatnonzero(counts >= max(min_area, 1))
    ids = ids[ids > 0]
    if len(ids) == 0:
        return []
    # One stable sort gives every instance's pixels contiguously, instead of one full-image scan per instance.
    order = np.argsort(flat, kind="stable")
    starts = np.concatenate([[0], np.cumsum(counts)])
    width = instance_map.shape[1]
    boxes = []
    for u in ids:
        pix = order[starts[u]:starts[u + 1]]
        ys, xs = pix // width, pix % width
        boxes.append((int(u), int(ys.min()), int(ys.max()) + 1, int(xs.min()), int(xs.max()) + 1))
    return boxes


def mask_crops(
    image: np.ndarray,
    instance_map: np.ndarray,
    min_area: int = DEFAULT_MIN_AREA,
    background: Background = "grey",
    margin: float = 0.0,
) -> List[Tuple[int, np.ndarray]]:
    """Square crops of every mask, in increasing instance ID: ``[(instance_id, (S, S, 3) uint8), ...]``.

    The crop is the mask's bounding box, grown on every side and clipped to the image. Pixels outside the mask are
    replaced so that CLIP classifies the object, not what surrounds it. The box is then padded to a square with the
    mean grey, centred, so CLIP's resize + centre-crop neither distorts nor cuts the object.

    Args:
        image: (H, W, 3) uint8 RGB image.
        instance_map: (H, W) int instance map of the same view, 0 = no instance.
        min_area: masks with fewer pixels are skipped.
        background: what replaces the pixels outside the mask: ``"grey"`` (default) CLIP's mean colour, ``"blur"`` a
            strong blur of the image (keeps some context), ``"keep"`` leaves them.
        margin: the box grows by ``margin`` × its longer side on every side (within the image).

    Raises:
        ValueError: the image is not (H, W, 3) uint8, the map's shape differs from the image's, or ``background`` is
            unknown.
    """
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"expected an (H, W, 3) uint8 RGB image, got {image.shape} {image.dtype}")
    inst = np.asarray(instance_map)
    if inst.shape != image.shape[:2]:
        raise ValueError(f"instance map {inst.shape} does not match image {image.shape[:2]}")
    h, w = inst.shape
    grey = np.asarray(GREY, np.uint8)
    out = []
    for u, y0, y1, x0, x1 in _instance_boxes(inst, min_area):
        grow = int(round(margin * max(y1 - y0, x1 - x0)))
        y0, y1, x0, x1 = max(0, y0 - grow), min(h, y1 + grow), max(0, x0 - grow), min(w, x1 + grow)
        crop = image[y0:y1, x0:x1].copy()
        inside = inst[y0:y1, x0:x1] == u
        if background == "grey":
            crop[~inside] = grey
        elif background == "blur":
            import cv2

            k = max(3, (max(crop.shape[:2]) // 4) | 1)  # odd kernel, ~quarter of the crop: context without detail
            crop = np.where(inside[..., None], crop, cv2.GaussianBlur(crop, (k, k), 0))
        elif background != "keep":
            raise ValueError(f"background must be 'grey', 'blur' or 'keep', not {background!r}")
        side = max(crop.shape[:2])
        square = np.empty((side, side, 3), np.uint8)
        square[:] = grey
        oy, ox = (side - crop.shape[0]) // 2, (side - crop.shape[1]) // 2
        square[oy:oy + crop.shape[0], ox:ox + crop.shape[1]] = crop
        out.append((u, square))
    return out


# ---------------------------------------------------------------------------------------------------- encoders
def _as_image(crop) -> np.ndarray:
    """Accept a crop or an ``(instance_id, crop)`` pair as returned by :func:`mask_crops`."""
    return crop[1] if isinstance(crop, tuple) else crop


@torch.inference_mode()
def encode_crops(model, preprocess, crops: Sequence, device=None, batch_size: int = 64) -> torch.Tensor:
    """(K, D) float32 L2-normalised CLIP image embeddings of the crops (arrays or ``(id, crop)`` pairs)."""
    from PIL import Image

    device = device if device is not None else next(model.parameters()).device
    chunks = []
    for start in range(0, len(crops), batch_size):
        batch = torch.stack([preprocess(Image.fromarray(_as_image(c))) for c in crops[start:start + batch_size]])
        chunks.append(model.encode_image(batch.to(device), normalize=True).float())
    if not chunks:
        return torch.zeros(0, _embed_dim(model), device=device)
    return torch.cat(chunks)


@torch.inference_mode()
def encode_texts(model, tokenizer, texts: Sequence[str], device=None) -> torch.Tensor:
    """(P, D) float32 L2-normalised CLIP text embeddings."""
    device = device if device is not None else next(model.parameters()).device
    return model.encode_text(tokenizer(list(texts)).to(device), normalize=True).float()


def _embed_dim(model) -> int:
    """The joint embedding size (open_clip towers record it as ``output_dim``)."""
    dim = getattr(getattr(model, "visual", None), "output_dim", None)
    if dim is None:  # pragma: no cover - towers without output_dim (e.g. some timm wrappers)
        dim = model.text_projection.shape[1]
    return int(dim)


def similarity_scores(model, image_emb: torch.Tensor, text_emb: torch.Tensor, similarity: Similarity = "softmax"):
    """(K, P) scores of normalised image vs. text embeddings: cosines, or their softmax over the P prompts with
    CLIP's logit scale (its zero-shot class probability; see the module docstring).

    Args:
        model: the CLIP model; only its ``logit_scale`` is used (for ``"softmax"``, clamped at 100 as in training).
        image_emb: (K, D) L2-normalised image embeddings.
        text_emb: (P, D) L2-normalised text embeddings.
        similarity: ``"softmax"`` (probability over the prompts) or ``"cosine"``.

    Raises:
        ValueError: ``similarity`` is neither ``"softmax"`` nor ``"cosine"``.
    """
    cos = image_emb @ text_emb.T
    if similarity == "cosine":
        return cos
    if similarity == "softmax":
        # CLIP training clamps the scale at 100; clamp here too so a checkpoint with a drifted value behaves alike.
        scale = model.logit_scale.detach().float().exp().clamp(max=100.0).to(cos.device)
        return torch.softmax(scale * cos, dim=-1)
    raise ValueError(f"similarity must be 'softmax' or 'cosine', not {similarity!r}")


def class_prompts(class_names: Sequence[str], template: str = DEFAULT_TEMPLATE, ignore_class: Optional[int] = 0):
    """(class IDs, prompts) for every class except ``ignore_class`` ("unlabeled" is never a CLIP answer)."""
    ids = [c for c in range(len(class_names)) if c != ignore_class]
    return np.asarray(ids, np.int64), [template.format(name=class_names[c]) for c in ids]


def score_masks(
    model, preprocess, tokenizer, crops: Sequence, prompts: Sequence[str], device=None,
    similarity: Similarity = "softmax", batch_size: int = 64,
) -> np.ndarray:
    """(K, P) float32 similarity of each crop to each prompt (``similarity``: see the module docstring)."""
    image_emb = encode_crops(model, preprocess, crops, device, batch_size)
    text_emb = encode_texts(model, tokenizer, prompts, device)
    with torch.inference_mode():
        return similarity_scores(model, image_emb, text_emb, similarity).cpu().numpy().astype(np.float32)


# ---------------------------------------------------------------------------------------------------- multi-view
@dataclass
class MaskFeatures:
    """CLIP embeddings of all (view, instance) masks; computed once, used for voting and for queries."""

    view: np.ndarray  # (M,) int64 view index n
    instance: np.ndarray  # (M,) int64 global instance ID u (each (n, u) at most once)
    embeddings: np.ndarray  # (M, D) float32, L2-normalised
    model_name: str = ""

    def __len__(self) -> int:
        return len(self.view)


def extract_mask_features(
    clip: ClipModel,
    images: Iterable[np.ndarray],
    instance_maps: Iterable[np.ndarray],
    min_area: int = DEFAULT_MIN_AREA,
    background: Background = "grey",
    margin: float = 0.0,
    batch_size: int = 64,
    progress: Optional[Callable[[Iterable], Iterable]] = None,
) -> MaskFeatures:
    """Crop (:func:`mask_crops`) and encode every mask of every view.

    Iterables are consumed lazily, so views can be rendered/loaded on the fly.

    Args:
        clip: the loaded CLIP model (:func:`load_clip`).
        images: per view, the (H, W, 3) uint8 RGB image.
        instance_maps: per view, the corrected instance map M̃_n, (H, W) int, 0 = none.
        min_area: masks with fewer pixels are not encoded.
        background: fill of the pixels outside the mask (see :func:`mask_crops`).
        margin: box growth as a fraction of its longer side (see :func:`mask_crops`).
        batch_size: crops per CLIP forward pass.
        progress: optional wrapper of the (image, map) iterable, e.g. a progress bar.

    Returns:
        One entry per kept (view, instance) mask: the view index n, the instance ID and the embedding; empty arrays
        (with the model's embedding width) when no view has a mask.
    """
    pairs = zip(images, instance_maps)
    views, insts, embs = [], [], []
    for n, (image, inst) in enumerate(progress(pairs) if progress is not None else pairs):
        crops = mask_crops(image, inst, min_area, background, margin)
        if not crops:
            continue
        views.append(np.full(len(crops), n, np.int64))
        insts.append(np.asarray([u for u, _ in crops], np.int64))
        embs.append(encode_crops(clip.model, clip.preprocess, crops, batch_size=batch_size).cpu().numpy())
    if not views:
        dim = _embed_dim(clip.model)
        return MaskFeatures(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, dim), np.float32))
    return MaskFeatures(np.concatenate(views), np.concatenate(insts), np.concatenate(embs).astype(np.float32))


def votes_from_scores(
    instance_ids: np.ndarray, scores: np.ndarray, class_ids: np.ndarray, num_instances: int, num_classes: int,
    threshold: float = DEFAULT_THRESHOLD,
) -> np.ndarray:
    """(K+1, C) int64 votes: each mask (row of ``scores``) votes for its best prompt's class if its score ≥ threshold.

    A mask is one (view, instance) pair, so this is one vote per instance per view, as in
    :func:`cues3d_ns.core.semantics.voting_matrix`. Ties go to the first prompt, i.e. the smaller class ID.

    Args:
        instance_ids: (M,) the instance of each mask.
        scores: (M, P) per mask, the score of each prompt (:func:`similarity_scores`).
        class_ids: (P,) the class ID of each prompt.
        num_instances: K, the largest instance ID.
        num_classes: C, the number of classes including class 0.
        threshold: a mask whose best score is below this casts no vote.
    """
    votes = np.zeros((num_instances + 1, num_classes), np.int64)
    if len(scores) == 0:
        return votes
    scores = np.asarray(scores)
    best = scores.argmax(axis=1)  # ties → the first prompt, i.e. the smaller class ID
    keep = scores[np.arange(len(scores)), best] >= threshold
    return add_votes(votes, np.asarray(instance_ids)[keep], np.asarray(class_ids)[best[keep]])


def clip_votes(
    images: Iterable[np.ndarray],
    instance_maps: Sequence[np.ndarray],
    class_names: Sequence[str],
    clip: ClipModel,
    num_instances: Optional[int] = None,
    threshold: float = DEFAULT_THRESHOLD,
    similarity: Similarity = "softmax",
    template: str = DEFAULT_TEMPLATE,
    min_area: int = DEFAULT_MIN_AREA,
    ignore_class: Optional[int] = 0,
    features: Optional[MaskFeatures] = None,
    **crop_kwargs,
) -> np.ndarray:
    """The "Cues3D (CLIP)" voting matrix, (K+1, C) int64 like :func:`cues3d_ns.core.semantics.voting_matrix`.

    Args:
        images, instance_maps: per view, the RGB image and its corrected instance map M̃_n.
        class_names: C names, index = class ID (``classes.txt``; class ``ignore_class`` is never prompted).
        clip: from :func:`load_clip`.
        num_instances: K (default: the largest ID seen).
        threshold: masks whose best score is below this cast no vote (paper: 0.7).
        similarity: ``"softmax"`` (default, CLIP zero-shot probability) or ``"cosine"``.
        template: prompt with a ``{name}`` field.
        min_area: masks with fewer pixels are ignored.
        features: precomputed :func:`extract_mask_features` output (then images/instance_maps are not read);
            pass it to reuse the same crops for :func:`instance_embeddings`.
        crop_kwargs: ``background`` / ``margin`` / ``batch_size`` for :func:`extract_mask_features`.
    """
    computed = features is None
    if computed:
        features = extract_mask_features(clip, images, instance_maps, min_area, **crop_kwargs)
    if num_instances is None:
        num_instances = int(features.instance.max(initial=0))
        if computed:  # masks below min_area are not in the features but still count towards K
            num_instances = max([num_instances] + [int(np.max(m, initial=0)) for m in instance_maps])
    class_ids, prompts = class_prompts(class_names, template, ignore_class)
    text_emb = encode_texts(clip.model, clip.tokenizer, prompts)
    image_emb = torch.from_numpy(features.embeddings).to(text_emb.device)
    with torch.inference_mode():
        scores = similarity_scores(clip.model, image_emb, text_emb, similarity).cpu().numpy()
    return votes_from_scores(features.instance, scores, class_ids, num_instances, len(class_names), threshold)


def instance_embeddings(features: MaskFeatures, num_instances: Optional[int] = None) -> np.ndarray:
    """(K+1, D) float32: per instance, the mean of the L2-normalised embeddings of its masks over all views.

    Rows of instance 0 and of instances with no mask are zero. The mean is not re-normalised (its norm says how
    consistent the views were); :func:`rank_instances` normalises.

    Args:
        features: the mask embeddings (:func:`extract_mask_features`).
        num_instances: K; None = the largest instance ID in ``features``.
    """
    k = int(num_instances if num_instances is not None else features.instance.max(initial=0))
    dim = features.embeddings.shape[1]
    sums = np.zeros((k + 1, dim), np.float64)
    np.add.at(sums, features.instance, features.embeddings)
    counts = np.bincount(features.instance, minlength=k + 1)[: k + 1]
    return (sums / np.maximum(counts, 1)[:, None]).astype(np.float32)


def rank_instances(
    text: str, clip: ClipModel, embeddings: np.ndarray, template: Optional[str] = DEFAULT_TEMPLATE
) -> np.ndarray:
    """(K+1,) float32 cosine similarity between a text query and every instance feature; index = instance ID.

    Instance 0 and instances without a feature score ``-inf`` so they sort last: ``np.argsort(-scores)`` is the
    ranking.

    Args:
        text: the query, e.g. ``"chair"``.
        clip: the loaded CLIP model (:func:`load_clip`).
        embeddings: (K+1, D) instance features (:func:`instance_embeddings`); need not be normalised.
        template: prompt with a ``{name}`` field the query is put into; None = use the text as is.
    """
    prompt = template.format(name=text) if template else text
    query = encode_texts(clip.model, clip.tokenizer, [prompt])[0].cpu().numpy().astype(np.float64)
    emb = np.asarray(embeddings, np.float64)
    norms = np.linalg.norm(emb, axis=1)
    scores = np.full(len(emb), -np.inf)
    ok = norms > 1e-12
    ok[0] = False
    scores[ok] = emb[ok] @ query / norms[ok]
    return scores.astype(np.float32)


def rank_with_embeddings(text: str, clip, embeddings: np.ndarray, top_k: int = 5) -> List[Tuple[int, float]]:
    """The ``top_k`` instances most similar to ``text`` as [(instance id, score)], best first (finite scores only)."""
    scores = rank_instances(text, clip, embeddings)
    order = [int(i) for i in np.argsort(-scores, kind="stable") if np.isfinite(scores[i])]
    return [(i, float(scores[i])) for i in order[:top_k]]
