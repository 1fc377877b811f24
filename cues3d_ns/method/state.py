"""The pipeline's and the model's checkpointed state (no nerfstudio imports): the label maps and the training phase
(``LabelStore``), the per-instance classes (``SemanticState``) and the RNG states (``RngState``).

The phase constants are defined here, and ``LabelStore.start_cross_entropy_phase`` is the only code that changes
the phase.

**Label maps.** Why state of their own, owned by the pipeline: the label maps *change during training* (phase 2
rewrites the per-image mask IDs into global instance IDs) and a resumed run must continue with the rewritten maps
and in the right phase, without re-running phase 2. nerfstudio saves ``pipeline.state_dict()`` in every
checkpoint, so the maps live in buffers of a module registered on the pipeline. The datamanager only holds a
reference to look up the labels of each ray batch (keeping them only on the datamanager would lose them on
resume). Maps of all images are stored flattened in one int16 buffer with per-image offsets, so images of
different resolutions (COLMAP captures) work and the checkpoint stays compact (U <= 32767).

**Semantics.** Per-instance classes as checkpointed model state, so ns-viewer / ns-render show semantics without the 2D maps.

Multi-view voting (paper Sec. 3.5) runs after training; its result — one class per global instance, the class
names, their colours and which are stuff — is stored in buffers of this module on the model, i.e. in the
checkpoint. Buffers are sized by the class list, so loading resizes them (like ``LabelStore``).

**RNG state.** Random-number-generator state as checkpointed module state, so that a resumed run continues bit for bit as
the uninterrupted one would (no nerfstudio imports).

nerfstudio seeds Python's ``random``, numpy and torch once with ``--machine.seed`` when ``ns-train`` starts, and saves
no RNG state in its checkpoints: a run resumed at step k replays the random stream from the seed, so every ray
batch after the resume differs from the uninterrupted run. A checkpoint holds ``pipeline.state_dict()``; this
module, registered on the pipeline, puts the generators' states into it through ``get_extra_state`` (called when
nerfstudio saves) and restores them in ``set_extra_state`` (called when ``--load-dir`` loads). Checkpoints written
before this module existed simply have no entry (the pipeline's own state loads non-strictly) and resume with
nerfstudio's seeding, as before.
"""

from __future__ import annotations

import random
from typing import Callable, Dict, List, Optional, Sequence

import numpy as np
import torch
from torch import Tensor, nn

from cues3d_ns.core.geometry import view_support

PHASE_HUNGARIAN = 1
"""Phase 1: per-image mask IDs, Hungarian-matched to the instance slots."""
PHASE_CROSS_ENTROPY = 3
"""Phase 3: global instance IDs (phase 2 has run), cross-entropy."""


def resize_buffers_for_load(module: nn.Module, state_dict, prefix: str, names: Sequence[str]) -> None:
    """Give data-sized buffers the checkpoint's shapes before loading, instead of failing with a size mismatch
    (a module built without the data, e.g. for ns-viewer, starts with empty buffers).

    Args:
        module: the module whose buffers are replaced (by empty tensors of the checkpoint's shape, on their device).
        state_dict: the state dict being loaded.
        prefix: the module's key prefix in ``state_dict``.
        names: the buffer attribute names to resize.
    """
    for name in names:
        key = prefix + name
        if key in state_dict and state_dict[key].shape != getattr(module, name).shape:
            setattr(module, name, torch.empty_like(state_dict[key], device=getattr(module, name).device))


class LabelStore(nn.Module):
    """Per-image integer label maps + the training phase, saved with the pipeline."""

    def __init__(self) -> None:
        super().__init__()
        self.register_buffer("labels", torch.zeros(0, dtype=torch.int16))
        self.register_buffer("offsets", torch.zeros(1, dtype=torch.int64))
        self.register_buffer("heights", torch.zeros(0, dtype=torch.int64))
        self.register_buffer("widths", torch.zeros(0, dtype=torch.int64))
        self.register_buffer("phase", torch.tensor(PHASE_HUNGARIAN, dtype=torch.int64))
        """1 = Hungarian phase on per-image IDs; 3 = cross-entropy on global IDs (phase 2 has run)."""
        self.register_buffer("num_instances", torch.tensor(0, dtype=torch.int64))
        """Global instance count after phase 2 (0 before)."""

    # ------------------------------------------------------------------ contents
    def __len__(self) -> int:
        return int(self.heights.numel())

    @property
    def is_empty(self) -> bool:
        return self.labels.numel() == 0

    def set_maps(self, maps: Sequence[np.ndarray]) -> None:
        """Replace all maps (list of (H_i, W_i) integer arrays, one per training image)."""
        if any(int(np.max(m, initial=0)) > np.iinfo(np.int16).max for m in maps):
            raise ValueError("label IDs must fit in int16")
        sizes = [m.size for m in maps]
        device = self.labels.device
        self.labels = torch.from_numpy(np.concatenate([m.ravel() for m in maps]).astype(np.int16)).to(device)
        self.offsets = torch.from_numpy(np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)).to(device)
        self.heights = torch.tensor([m.shape[0] for m in maps], dtype=torch.int64, device=device)
        self.widths = torch.tensor([m.shape[1] for m in maps], dtype=torch.int64, device=device)

    def start_cross_entropy_phase(self, maps: Sequence[np.ndarray], num_instances: int) -> None:
        """Phase 2's result: the corrected maps M̃ with global IDs, and phase 3 from now on (also after a resume).

        Args:
            maps: One (H_i, W_i) integer map per training image, global instance IDs (0 = none).
            num_instances: The number of global instances in ``maps``.
        """
        self.set_maps(maps)
        self.phase.fill_(PHASE_CROSS_ENTROPY)
        self.num_instances.fill_(int(num_instances))

    def get_map(self, index: int) -> Tensor:
        """The (H, W) int16 map of training image ``index``."""
        start, end = int(self.offsets[index]), int(self.offsets[index + 1])
        return self.labels[start:end].view(int(self.heights[index]), int(self.widths[index]))

    def all_maps(self) -> List[np.ndarray]:
        return [self.get_map(i).cpu().numpy() for i in range(len(self))]

    def view_support(self, num_ids: int) -> Optional[np.ndarray]:
        """Per global instance id the fraction of training views whose corrected map holds it
        (:func:`~cues3d_ns.core.geometry.view_support`); None before phase 2, when the maps hold per-image mask IDs
        that mean nothing across views."""
        if int(self.phase) != PHASE_CROSS_ENTROPY or self.is_empty:
            return None
        return view_support(self.all_maps(), num_ids)

    def lookup(self, indices: Tensor) -> Tensor:
        """Labels of rays given nerfstudio's ``batch["indices"]`` = (camera index, y, x) rows → (R,) int64."""
        idx = indices.to(self.labels.device).long()
        cam, y, x = idx[:, 0], idx[:, 1], idx[:, 2]
        flat = self.offsets[cam] + y * self.widths[cam] + x
        return self.labels[flat].long()

    # ------------------------------------------------------------------ checkpoints
    def _load_from_state_dict(self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs):
        self.check_matches(state_dict, prefix)
        # Buffers are sized by the data; ns-viewer builds the store without reading any mask.
        resize_buffers_for_load(self, state_dict, prefix, ("labels", "offsets", "heights", "widths"))
        super()._load_from_state_dict(state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs)

    def check_matches(self, state_dict, prefix: str = "") -> None:
        """Refuse a checkpoint whose label maps do not fit the training cameras this store was filled for.

        A resume replaces the maps read from the data by the checkpoint's; with another scene, another split or
        resized images, ray lookups would index the wrong pixels (or out of range) for the rest of training. An
        empty store (ns-viewer, built without reading masks) accepts any checkpoint.

        Args:
            state_dict: the state dict being loaded.
            prefix: the store's key prefix in ``state_dict``.

        Raises:
            LabelDataError: the checkpoint has another number of frames or another map size for some frame.
        """
        from cues3d_ns.io.label_io import LabelDataError

        keys = (prefix + "heights", prefix + "widths")
        if self.is_empty or not all(k in state_dict for k in keys):
            return
        heights, widths = (state_dict[k].cpu().long() for k in keys)
        if heights.numel() != len(self):
            raise LabelDataError(f"the checkpoint's label maps are for {heights.numel()} training frames, but the "
                                 f"data has {len(self)} training frames; resume only with the data it was trained on")
        bad = torch.nonzero((heights != self.heights.cpu()) | (widths != self.widths.cpu())).view(-1)
        if bad.numel():
            i = int(bad[0])
            raise LabelDataError(f"the checkpoint's label map of training frame {i} is {int(widths[i])}x{int(heights[i])} "
                                 f"but its camera is {int(self.widths[i])}x{int(self.heights[i])}"
                                 f"{f' ({bad.numel()} frames differ)' if bad.numel() > 1 else ''}; "
                                 "resume only with the data (and downscale) it was trained on")


class SemanticState(nn.Module):
    """``instance_class[u]`` = class of global instance u (0 = unlabeled); class colours, stuff flags, names."""

    def __init__(self, num_instances: int) -> None:
        super().__init__()
        self.register_buffer("instance_class", torch.zeros(num_instances, dtype=torch.int64))
        self.register_buffer("instance_score", torch.zeros(num_instances, dtype=torch.float32))
        self.register_buffer("class_colors", torch.zeros(0, 3, dtype=torch.float32))
        self.register_buffer("class_is_stuff", torch.zeros(0, dtype=torch.bool))
        self.register_buffer("class_names_utf8", torch.zeros(0, dtype=torch.uint8))
        # Per-instance multi-view CLIP features (K+1, D) for open-vocabulary queries; empty until computed.
        self.register_buffer("instance_embeddings", torch.zeros(0, 0, dtype=torch.float32))

    @property
    def has_classes(self) -> bool:
        return self.class_colors.shape[0] > 0

    @property
    def class_names(self) -> List[str]:
        if self.class_names_utf8.numel() == 0:
            return []
        return bytes(self.class_names_utf8.cpu().numpy().tobytes()).decode("utf-8").split("\n")

    def set(self, instance_class: np.ndarray, instance_score: np.ndarray, class_names: Sequence[str],
            class_colors: np.ndarray, stuff_ids: Sequence[int]) -> None:
        device = self.instance_class.device
        n = self.instance_class.shape[0]
        ic = np.zeros(n, np.int64)
        ic[: min(n, len(instance_class))] = np.asarray(instance_class, np.int64)[:n]
        sc = np.zeros(n, np.float32)
        sc[: min(n, len(instance_score))] = np.asarray(instance_score, np.float32)[:n]
        self.instance_class = torch.from_numpy(ic).to(device)
        self.instance_score = torch.from_numpy(sc).to(device)
        self.class_colors = torch.as_tensor(np.asarray(class_colors, np.float32), device=device)
        stuff = np.zeros(len(class_names), bool)
        stuff[list(stuff_ids)] = True
        self.class_is_stuff = torch.from_numpy(stuff).to(device)
        self.class_names_utf8 = torch.tensor(list("\n".join(class_names).encode("utf-8")), dtype=torch.uint8, device=device)

    def outputs(self, ids: Tensor, instance_colors: Tensor) -> dict:
        """Float renders from per-pixel instance IDs: ``semantic_rgb``, ``panoptic_rgb``, ``semantic_id``."""
        cls = self.instance_class.to(ids.device)[ids]
        colors = self.class_colors.to(ids.device)
        semantic_rgb = colors[cls.clamp(max=colors.shape[0] - 1)]
        stuff = self.class_is_stuff.to(ids.device)[cls.clamp(max=colors.shape[0] - 1)]
        # Things keep their instance colour; all pixels of a stuff class are one segment in its class colour;
        # instances without a class are void (black), as in semantics.panoptic_map.
        panoptic_rgb = torch.where(stuff[..., None], semantic_rgb, instance_colors.to(ids.device)[ids])
        panoptic_rgb = torch.where((cls == 0)[..., None], torch.zeros_like(panoptic_rgb), panoptic_rgb)
        return {"semantic_rgb": semantic_rgb, "panoptic_rgb": panoptic_rgb, "semantic_id": cls[..., None].float()}

    def _load_from_state_dict(self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs):
        resize_buffers_for_load(self, state_dict, prefix,
                                ("class_colors", "class_is_stuff", "class_names_utf8", "instance_embeddings"))
        super()._load_from_state_dict(state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs)


# torch.load(weights_only=True) accepts tensors and plain containers only, and unpickling anything else from a
# checkpoint would defeat that safety: every state is stored as tensors.
def _python_state() -> Dict[str, torch.Tensor]:
    version, internal, gauss = random.getstate()
    return {"version": torch.tensor(version), "internal": torch.tensor(internal, dtype=torch.int64),
            "gauss": torch.tensor([float("nan") if gauss is None else gauss], dtype=torch.float64)}


def _set_python_state(state: Dict[str, torch.Tensor]) -> None:
    gauss = float(state["gauss"][0])
    random.setstate((int(state["version"]), tuple(state["internal"].tolist()), None if np.isnan(gauss) else gauss))


def _numpy_state() -> Dict[str, torch.Tensor]:
    name, keys, pos, has_gauss, cached = np.random.get_state(legacy=True)
    assert name == "MT19937"
    return {"keys": torch.from_numpy(keys.astype(np.int64)), "pos": torch.tensor(pos),
            "has_gauss": torch.tensor(has_gauss), "cached": torch.tensor(cached, dtype=torch.float64)}


def _set_numpy_state(state: Dict[str, torch.Tensor]) -> None:
    np.random.set_state(("MT19937", state["keys"].numpy().astype(np.uint32), int(state["pos"]), int(state["has_gauss"]),
                         float(state["cached"])))


class RngState(nn.Module):
    """Saves and restores Python's, numpy's and torch's global RNGs plus any extra state the pipeline registers.

    ``register`` adds a ``(get, set)`` pair of callables returning / taking a dict of tensors (e.g. the
    datamanager's instance-batch generator, the proposal sampler's update counter).
    """

    def __init__(self) -> None:
        super().__init__()
        self._extra: Dict[str, tuple[Callable[[], Dict[str, torch.Tensor]], Callable[[Dict[str, torch.Tensor]], None]]] = {}
        self.restored: Optional[bool] = None
        """True once a checkpoint's RNG state was restored; None before any load."""

    def register(self, name: str, get: Callable[[], Dict[str, torch.Tensor]],
                 set_: Callable[[Dict[str, torch.Tensor]], None]) -> None:
        self._extra[name] = (get, set_)

    def get_extra_state(self) -> Dict[str, object]:
        state: Dict[str, object] = {"python": _python_state(), "numpy": _numpy_state(), "torch": torch.get_rng_state()}
        if torch.cuda.is_available() and torch.cuda.is_initialized():
            state["cuda"] = [s.cpu() for s in torch.cuda.get_rng_state_all()]
        state["extra"] = {name: get() for name, (get, _) in self._extra.items()}
        return state

    def set_extra_state(self, state: Dict[str, torch.Tensor]) -> None:
        if not state:
            return
        _set_python_state(state["python"])
        _set_numpy_state(state["numpy"])
        torch.set_rng_state(state["torch"].cpu())
        cuda_states = state.get("cuda")
        if cuda_states and torch.cuda.is_available() and len(cuda_states) == torch.cuda.device_count():
            torch.cuda.set_rng_state_all(cuda_states)
        extra = state.get("extra", {})
        for name, (_, set_) in self._extra.items():
            if name in extra:
                set_(extra[name])
        self.restored = True
