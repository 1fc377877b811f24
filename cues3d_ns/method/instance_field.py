"""The Cues3D instance field: its own hash grid + MLP with U output logits (paper Sec. 3.1, "similar to LERF").

It is separate from Nerfacto's density/colour field on purpose: the instance head must not share features with
geometry, because the instance loss is computed with detached rendering weights and must never move density.
nerfstudio's ``HashEncoding``/``MLP`` use tinycudann when it is installed and fall back to pure torch otherwise,
so the plugin runs on CPU and never requires CUDA.
"""

from __future__ import annotations

from typing import Literal, Optional

import torch
from torch import Tensor, nn

from nerfstudio.field_components.mlp import MLP
from nerfstudio.field_components.spatial_distortions import SpatialDistortion

from cues3d_ns.method.encodings import FastHashEncoding


class InstanceField(nn.Module):
    """Maps 3D positions to ``num_instances`` instance logits (slot 0 = "empty")."""

    def __init__(
        self,
        num_instances: int = 200,
        num_layers: int = 5,
        layer_width: int = 256,
        num_levels: int = 16,
        min_res: int = 16,
        max_res: int = 1024,
        log2_hashmap_size: int = 19,
        features_per_level: int = 2,
        spatial_distortion: Optional[SpatialDistortion] = None,
        aabb: Optional[Tensor] = None,
        implementation: Literal["tcnn", "torch"] = "tcnn",
    ) -> None:
        super().__init__()
        self.num_instances = num_instances
        self.spatial_distortion = spatial_distortion
        if spatial_distortion is None and aabb is None:
            raise ValueError("InstanceField needs a spatial distortion or a scene box to map positions into its grid")
        # Not persistent: derived from the scene box, and checkpoints written before it existed must still load.
        self.register_buffer("aabb", torch.as_tensor(aabb if aabb is not None else torch.zeros(2, 3)).float(),
                             persistent=False)
        self.encoding = FastHashEncoding(
            num_levels=num_levels,
            min_res=min_res,
            max_res=max_res,
            log2_hashmap_size=log2_hashmap_size,
            features_per_level=features_per_level,
            implementation=implementation,
        )
        # nerfstudio's MLP counts the output layer: num_layers=5 is 4 hidden layers of `layer_width` (paper 4.1).
        self.mlp = MLP(
            in_dim=self.encoding.get_out_dim(),
            num_layers=num_layers,
            layer_width=layer_width,
            out_dim=num_instances,
            activation=nn.ReLU(),
            out_activation=None,
            implementation=implementation,
        )

    def forward(self, positions: Tensor) -> Tensor:
        """Instance logits for world positions of shape (..., 3)."""
        if self.spatial_distortion is not None:
            # Same contraction as Nerfacto's field: unbounded scenes map into [-2, 2], then [0, 1] for the grid.
            positions = (self.spatial_distortion(positions) + 2.0) / 4.0
        else:
            # Bounded scenes (Nerfacto's disable_scene_contraction): the scene box maps onto [0, 1], as its field does.
            positions = (positions - self.aabb[0]) / (self.aabb[1] - self.aabb[0])
        shape = positions.shape[:-1]
        logits = self.mlp(self.encoding(positions.reshape(-1, 3)))
        # tcnn returns half precision; the losses and the softmax want float32.
        return logits.float().reshape(*shape, self.num_instances)
