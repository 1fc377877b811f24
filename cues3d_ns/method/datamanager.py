"""Cues3D datamanager: nerfstudio's VanillaDataManager + instance label maps + a per-image instance batch.

Why VanillaDataManager and not Nerfacto's default ParallelDataManager: the parallel one samples rays in worker
processes, which never see label maps rewritten at run time (phase 2).

Phase 1 draws two batches per step, as the authors' datamanager does: nerfstudio's usual batch of rays from *all*
training images for the radiance field (RGB, proposal, distortion and camera-pose losses), and a second batch of
``instance_rays_per_batch`` labelled pixels (mask != 0) from *one* image for the Hungarian loss, which matches
slots to that image's own mask IDs (paper Sec. 3.2). Training Nerfacto on one view per step (what a single
per-image batch would do) costs geometry, and phase 2 back-projects with that geometry. Phase 3 uses the
all-image batch alone: its labels M̃ are globally consistent.
"""

from __future__ import annotations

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

from cues3d_ns.io import label_io
from cues3d_ns.method.state import PHASE_HUNGARIAN, LabelStore

INSTANCE_RAY_BUNDLE = "instance_ray_bundle"
"""Batch key of the phase-1 per-image instance rays (a RayBundle; rendered by the pipeline)."""
INSTANCE_INDICES = "instance_indices"
"""Batch key of their (camera, y, x) pixel indices."""


def sample_labelled_pixels(label_map: torch.Tensor, num: int, generator: torch.Generator,
                           mode: Literal["pixels", "masks", "mixed"] = "pixels") -> Optional[torch.Tensor]:
    """(num, 2) (y, x) pixels with a label != 0 from one (H, W) map, or None if it has none.

    Args:
        label_map: (H, W) int label map of one image, 0 = no mask.
        num: the number of pixels to draw (with replacement).
        generator: the torch random generator the draws use.
        mode: ``pixels``: uniform over labelled pixels (the authors' sampler), so masks get rays in proportion to
            their area. ``masks``: first a mask uniformly, then a pixel inside it, so a 30-pixel mask gets as many
            rays as the wall (the Hungarian cost is per mask, not per pixel). ``mixed``: half the rays each way, so
            small masks are seen every step and large ones keep rays in proportion to their area.
    """
    flat = label_map.reshape(-1).long()
    idx = torch.nonzero(flat > 0, as_tuple=False)[:, 0]
    if idx.numel() == 0:
        return None
    # mixed: the per-pixel half is drawn first, then the per-mask half (one scan of the map for both).
    per_pixel = {"pixels": num, "masks": 0, "mixed": num // 2}[mode]
    picks = [idx[torch.randint(0, idx.numel(), (per_pixel,), generator=generator)]] if per_pixel else []
    per_mask = num - per_pixel
    if per_mask:
        labels = flat[idx]
        order = torch.argsort(labels, stable=True)
        by_mask, labels = idx[order], labels[order]
        ids, counts = torch.unique_consecutive(labels, return_counts=True)
        starts = torch.cumsum(counts, 0) - counts
        which = torch.randint(0, ids.numel(), (per_mask,), generator=generator)
        offset = (torch.rand(per_mask, generator=generator) * counts[which]).long().clamp(max=counts[which] - 1)
        picks.append(by_mask[starts[which] + offset])
    pick = torch.cat(picks) if picks else idx[:0]
    width = label_map.shape[-1]
    return torch.stack([pick // width, pick % width], dim=-1)


@dataclass
class PerImagePixelSamplerConfig(PixelSamplerConfig):
    """nerfstudio's pixel sampler. Kept under this name so that the ``config.yml`` of runs trained before phase 1 got
    its own instance batch still loads (those runs drew every ray of a phase-1 step from one image)."""

    _target: Type = field(default_factory=lambda: PixelSampler)


PerImagePixelSampler = PixelSampler
"""Old runs' ``config.yml`` name this class as their sampler's target (see :class:`PerImagePixelSamplerConfig`)."""


@dataclass
class Cues3DDataManagerConfig(VanillaDataManagerConfig):
    """Datamanager for Cues3D: images + per-image instance masks."""

    _target: Type = field(default_factory=lambda: Cues3DDataManager)
    dataparser: AnnotatedDataParserUnion = field(
        default_factory=lambda: NerfstudioDataParserConfig(eval_mode="fraction", train_split_fraction=0.8)
    )
    """Dataparser (nerfstudio-data by default; colmap etc. work too); the default holds out 20 % of frames at equal intervals for evaluation (paper 4.1)."""
    instance_rays_per_batch: int = 4096
    """Phase 1: labelled pixels drawn from one image per step for the Hungarian loss (authors: as many as RGB rays)."""
    # Beyond the authors' sampler (README "Small objects"): with 'pixels' a 30-pixel mask gets ~1 of 512 rays, so the
    # Hungarian term (a cost per mask) barely sees it; 'masks' alone starves the large masks.
    instance_sampling: Literal["pixels", "masks", "mixed"] = "mixed"
    """Phase 1: draw the instance rays uniformly over labelled pixels (pixels, the authors'), uniformly over masks then pixels (masks), or half each (mixed)."""
    instance_key: str = label_io.INSTANCE_KEY
    """transforms.json frame key naming a frame's instance mask file."""
    instance_dir: str = label_io.INSTANCE_DIR
    """Folder (in the scene) of instance masks named <image stem>.png, used when a frame names none."""


class Cues3DDataManager(VanillaDataManager):
    """VanillaDataManager whose ray batches carry ``instance_labels`` and ``instance_phase``, and in phase 1 a
    second, per-image batch of labelled rays."""

    config: Cues3DDataManagerConfig

    def __init__(self, config: Cues3DDataManagerConfig, device: Union[torch.device, str] = "cpu",
                 test_mode: Literal["test", "val", "inference"] = "val", world_size: int = 1, local_rank: int = 0,
                 **kwargs) -> None:
        super().__init__(config, device=device, test_mode=test_mode, world_size=world_size, local_rank=local_rank, **kwargs)
        self._label_store: Optional[LabelStore] = None
        # Own generator for the instance batch, seeded from the global torch RNG (which nerfstudio seeds with
        # --machine.seed before building the pipeline), so a run is a function of its seed; its state goes into
        # the checkpoint with the other RNG states (see Cues3DPipeline's RNG state module).
        self.instance_generator = torch.Generator().manual_seed(int(torch.randint(0, 2**62, (1,)).item()))
        self._instance_order: List[int] = []
        self._labelled_images: Optional[List[int]] = None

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
        self._labelled_images = None

    # ------------------------------------------------------------------ batches
    def _next_instance_image(self) -> Optional[int]:
        """Training images in a fresh random order each pass (every image gets its turn), skipping unlabelled ones."""
        store = self._label_store
        if self._labelled_images is None:
            self._labelled_images = [i for i in range(len(store)) if bool((store.get_map(i) != 0).any())]
        if not self._labelled_images:
            return None
        if not self._instance_order:
            perm = torch.randperm(len(self._labelled_images), generator=self.instance_generator).tolist()
            self._instance_order = [self._labelled_images[j] for j in perm]
        return self._instance_order.pop()

    def instance_batch(self) -> Optional[Tuple[RayBundle, torch.Tensor, torch.Tensor]]:
        """Phase 1: ``instance_rays_per_batch`` labelled rays of one training image → (rays, indices, labels)."""
        store = self._label_store
        image = self._next_instance_image()
        if image is None:
            return None
        label_map = store.get_map(image)
        yx = sample_labelled_pixels(label_map.cpu(), self.config.instance_rays_per_batch, self.instance_generator,
                                    self.config.instance_sampling)
        indices = torch.cat([torch.full((len(yx), 1), image, dtype=torch.long), yx], dim=-1)
        ray_bundle = self.train_ray_generator(indices.to(self.train_ray_generator.image_coords.device))
        return ray_bundle, indices, store.lookup(indices).to(self.device)

    def next_train(self, step: int) -> Tuple[RayBundle, Dict]:
        store = self._label_store
        # The phase comes from the checkpointed store, not the step number, so a resume samples correctly.
        phase = int(store.phase) if store is not None else PHASE_HUNGARIAN
        ray_bundle, batch = super().next_train(step)
        if store is None or store.is_empty:
            return ray_bundle, batch
        batch["instance_phase"] = phase
        if phase == PHASE_HUNGARIAN:
            drawn = self.instance_batch()
            if drawn is not None:
                batch[INSTANCE_RAY_BUNDLE], batch[INSTANCE_INDICES], batch["instance_labels"] = drawn
        else:
            batch["instance_labels"] = store.lookup(batch["indices"]).to(self.device)
        return ray_bundle, batch

    # ------------------------------------------------------------------ reproducibility
    def rng_state(self) -> Dict[str, torch.Tensor]:
        """The instance batch's random state (generator + the rest of the current pass over images), as tensors."""
        return {"generator": self.instance_generator.get_state(),
                "order": torch.tensor(self._instance_order, dtype=torch.int64)}

    def set_rng_state(self, state: Dict[str, torch.Tensor]) -> None:
        self.instance_generator.set_state(state["generator"])
        self._instance_order = state["order"].tolist()
