"""The training label maps and the training phase, as checkpointed torch state (no nerfstudio imports).

Why a module of its own, owned by the pipeline: the label maps *change during training* (phase 2 rewrites the
per-image mask IDs into global instance IDs) and a resumed run must continue with the rewritten maps and in the
right phase, without re-running phase 2. nerfstudio saves ``pipeline.state_dict()`` in every checkpoint, so the
maps live in buffers of a module registered on the pipeline. The datamanager only holds a reference to look up
the labels of each ray batch (keeping them only on the datamanager would lose them on resume).

Maps of all images are stored flattened in one int16 buffer with per-image offsets, so images of different
resolutions (COLMAP captures) work and the checkpoint stays compact (U <= 32767).
"""

from __future__ import annotations

from typing import List, Sequence

import numpy as np
import torch
from torch import Tensor, nn


def resize_buffers_for_load(module: nn.Module, state_dict, prefix: str, names: Sequence[str]) -> None:
    """Give data-sized buffers the checkpoint's shapes before loading, instead of failing with a size mismatch
    (a module built without the data, e.g. for ns-viewer, starts with empty buffers)."""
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
        self.register_buffer("phase", torch.tensor(1, dtype=torch.int64))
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

    def get_map(self, index: int) -> Tensor:
        """The (H, W) int16 map of training image ``index``."""
        start, end = int(self.offsets[index]), int(self.offsets[index + 1])
        return self.labels[start:end].view(int(self.heights[index]), int(self.widths[index]))

    def all_maps(self) -> List[np.ndarray]:
        return [self.get_map(i).cpu().numpy() for i in range(len(self))]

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
        empty store (ns-viewer, built without reading masks) accepts any checkpoint."""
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
