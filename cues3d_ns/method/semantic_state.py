"""Per-instance classes as checkpointed model state, so ns-viewer / ns-render show semantics without the 2D maps.

Multi-view voting (paper Sec. 3.5) runs after training; its result — one class per global instance, the class
names, their colours and which are stuff — is stored in buffers of this module on the model, i.e. in the
checkpoint. Buffers are sized by the class list, so loading resizes them (like ``LabelStore``).
"""

from __future__ import annotations

from typing import List, Sequence

import numpy as np
import torch
from torch import Tensor, nn

from cues3d_ns.method.state import resize_buffers_for_load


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
