"""Cues3D datamanager: nerfstudio's VanillaDataManager + instance label maps + per-image ray batches.

Why VanillaDataManager and not Nerfacto's default ParallelDataManager: the parallel one samples rays in worker
processes, which never see label maps rewritten at run time (phase 2), and phase 1 needs every ray of a step to
come from a single image (paper Sec. 3.2) -- the Hungarian matching is per image.
"""

from __future__ import annotations

import random
from dataclasses import dataclass, field
from typing import Dict, List, Literal, Optional, Tuple, Type, Union

import numpy as np
import torch
from rich.progress import track

from nerfstudio.cameras.rays import RayBundle
from nerfstudio.configs.dataparser_configs import AnnotatedDataParserUnion
from nerfstudio.data.datamanagers.base_datamanager import VanillaDataManager, VanillaDataManagerConfig
from nerfstudio.data.dataparsers.nerfstudio_dataparser import NerfstudioDataParserConfig
from nerfstudio.data.pixel_samplers import PixelSampler, PixelSamplerConfig
from nerfstudio.utils.rich_utils import CONSOLE

from cues3d_ns import label_io
from cues3d_ns.label_store import LabelStore


@dataclass
class PerImagePixelSamplerConfig(PixelSamplerConfig):
    """Pixel sampler that can draw all rays of a batch from one image."""

    _target: Type = field(default_factory=lambda: PerImagePixelSampler)


class PerImagePixelSampler(PixelSampler):
    """Samples the whole batch from one uniformly chosen image while ``per_image`` is set (phase 1),
    and uniformly over all images otherwise (phase 3, like nerfstudio's default)."""

    config: PerImagePixelSamplerConfig

    def __init__(self, config: PerImagePixelSamplerConfig, **kwargs) -> None:
        super().__init__(config, **kwargs)
        self.per_image = True

    def sample(self, image_batch: Dict):
        if not self.per_image:
            return super().sample(image_batch)
        num_images = len(image_batch["image"])
        i = random.randrange(num_images)
        one = {}
        for key, value in image_batch.items():
            if isinstance(value, list):
                one[key] = value[i : i + 1]
            elif isinstance(value, torch.Tensor) and value.shape[:1] == (num_images,):
                one[key] = value[i : i + 1]
            else:
                one[key] = value
        return super().sample(one)


@dataclass
class Cues3DDataManagerConfig(VanillaDataManagerConfig):
    """Datamanager for Cues3D: images + per-image instance masks."""

    _target: Type = field(default_factory=lambda: Cues3DDataManager)
    dataparser: AnnotatedDataParserUnion = field(
        default_factory=lambda: NerfstudioDataParserConfig(eval_mode="fraction", train_split_fraction=0.8)
    )
    """Dataparser (nerfstudio-data by default; colmap etc. work too); the default holds out 20 % of frames at equal intervals for evaluation (paper 4.1)."""
    pixel_sampler: PerImagePixelSamplerConfig = field(default_factory=PerImagePixelSamplerConfig)
    """Pixel sampler (per-image in phase 1, all images in phase 3)."""
    instance_key: str = label_io.INSTANCE_KEY
    """transforms.json frame key naming a frame's instance mask file."""
    instance_dir: str = label_io.INSTANCE_DIR
    """Folder (in the scene) of instance masks named <image stem>.png, used when a frame names none."""


class Cues3DDataManager(VanillaDataManager):
    """VanillaDataManager whose ray batches carry ``instance_labels`` and ``instance_phase``."""

    config: Cues3DDataManagerConfig

    def __init__(self, config: Cues3DDataManagerConfig, device: Union[torch.device, str] = "cpu",
                 test_mode: Literal["test", "val", "inference"] = "val", world_size: int = 1, local_rank: int = 0,
                 **kwargs) -> None:
        super().__init__(config, device=device, test_mode=test_mode, world_size=world_size, local_rank=local_rank, **kwargs)
        self._label_store: Optional[LabelStore] = None

    # ------------------------------------------------------------------ labels
    def train_image_sizes(self) -> List[Tuple[int, int]]:
        cams = self.train_dataset.cameras
        return [(int(h), int(w)) for h, w in zip(cams.height.view(-1).tolist(), cams.width.view(-1).tolist())]

    def instance_mask_paths(self):
        return label_io.resolve_label_paths(
            self.config.dataparser.data, self.train_dataparser_outputs.image_filenames,
            key=self.config.instance_key, folder=self.config.instance_dir,
        )

    def read_instance_maps(self, max_ids: int) -> Tuple[List[np.ndarray], Dict[str, int]]:
        """Validate and load the training images' instance masks (raises ``LabelDataError`` on bad input)."""
        paths = self.instance_mask_paths()
        # Fail on a missing file before spending minutes reading the others.
        missing = [p for p in paths if not p.is_file()]
        if missing:
            more = f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""
            raise label_io.LabelDataError(f"{missing[0]}: instance mask file is missing{more}")
        maps, stats = label_io.load_instance_maps(
            paths, self.train_image_sizes(), max_ids,
            progress=lambda items: track(items, description="Reading instance masks", console=CONSOLE, transient=True),
        )
        CONSOLE.print(
            f"Instance masks: {stats['frames']} training frames, {stats['masks']} masks "
            f"({stats['masks'] / max(stats['frames'], 1):.1f} per frame)"
            + (f", {stats['frames_truncated']} frames capped at {max_ids} masks" if stats["frames_truncated"] else "")
        )
        return maps, stats

    def attach_label_store(self, store: LabelStore) -> None:
        # A plain reference, not a registered submodule: the pipeline owns (and checkpoints) the store once.
        object.__setattr__(self, "_label_store", store)

    # ------------------------------------------------------------------ batches
    def next_train(self, step: int) -> Tuple[RayBundle, Dict]:
        store = self._label_store
        phase = int(store.phase) if store is not None else 1
        if isinstance(self.train_pixel_sampler, PerImagePixelSampler):
            # Decided from the checkpointed phase, not the step number, so a resume samples correctly.
            self.train_pixel_sampler.per_image = phase == 1
        ray_bundle, batch = super().next_train(step)
        if store is not None and not store.is_empty:
            batch["instance_labels"] = store.lookup(batch["indices"]).to(self.device)
            batch["instance_phase"] = phase
        return ray_bundle, batch
