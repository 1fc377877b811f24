"""Cues3D pipeline: owns the checkpointed label maps and runs the phase switch (paper Sec. 3.3-3.4).

Phase 1 (steps < ``phase_switch_step``): the radiance field trains on rays from all images; the Hungarian loss on a
second batch of labelled rays from one image, against that image's own mask IDs.
Phase 2 (a training callback at ``phase_switch_step``): render depth + instance IDs of every training view, build
the 3D masks, disambiguate them into global instances, rewrite the label maps (M̃).
Phase 3 (the rest): cross-entropy on rays from all images against M̃.

The phase is part of the checkpoint (``LabelStore.phase``), so a run resumed after the switch continues phase 3
with the corrected maps and never re-runs phase 2.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Literal, NamedTuple, Optional, Tuple, Type

import cv2
import numpy as np
import torch
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from torch.cuda.amp.grad_scaler import GradScaler

from nerfstudio.engine.callbacks import TrainingCallback, TrainingCallbackAttributes, TrainingCallbackLocation
from nerfstudio.pipelines.base_pipeline import VanillaPipeline, VanillaPipelineConfig
from nerfstudio.utils import writer
from nerfstudio.utils.rich_utils import CONSOLE

from cues3d_ns.core.disambiguation import (
    absorb_unsupported,
    adopt_unsupported_stuff,
    disambiguate,
    rejoin_same_class,
    rejoin_within_groups,
)
from cues3d_ns.core.geometry import camera_intrinsics
from cues3d_ns.core.grouping_metrics import grouping_scores, same_view_pairs, unlabelled_as_singletons
from cues3d_ns.core.mask_extraction import (
    MaskSet,
    corrected_maps,
    drop_small_pieces,
    erode_masks,
    majority_rendered_ids,
    mask_gt_objects,
    phase2_pixels,
    resize_labels,
    spare_emptied_masks,
    usable_depth,
)
from cues3d_ns.core.nested_instances import PixelVoxels, carve_nested_instances
from cues3d_ns.core.palette import colorize_ids
from cues3d_ns.core.semantics import VoteRule, mask_classes, stuff_class_ids
from cues3d_ns.core.view_votes import surface_cell, view_surface
from cues3d_ns.data import input_checks
from cues3d_ns.io import layout, safe_io
from cues3d_ns.io.label_io import data_root, fit_to_camera, read_label_map
from cues3d_ns.method import cpu_memory
from cues3d_ns.method.datamanager import (
    INSTANCE_INDICES,
    INSTANCE_RAY_BUNDLE,
    Cues3DDataManager,
    Cues3DDataManagerConfig,
)
from cues3d_ns.method.model import Cues3DModel, Cues3DModelConfig
from cues3d_ns.method.state import PHASE_CROSS_ENTROPY, PHASE_HUNGARIAN, LabelStore, RngState
from cues3d_ns.method.voting import read_semantic_maps, save_vote_result, semantic_sources, vote_semantics

PHASE2_VIEWS_FILE = "phase2_views.png"
"""Run-folder image of a few training views: rendered RGB | rendered IDs M̂ | corrected IDs M̃."""


class MaskClasses(NamedTuple):
    """What phase 2's class-aware passes read from the scene's 2D semantic maps (``mask_semantic_classes``)."""

    per_mask: np.ndarray  # (L,) each mask's majority class (0 = none)
    compared: Optional[List[int]]  # the classes rejoin-same-class compares (None: every class)
    stuff: List[int]  # the stuff classes (wall, floor, ceiling) of classes.txt, for unsupported-stuff


@dataclass
class Cues3DPipelineConfig(VanillaPipelineConfig):
    """Cues3D pipeline: the three training phases."""

    _target: Type = field(default_factory=lambda: Cues3DPipeline)
    datamanager: Cues3DDataManagerConfig = field(default_factory=Cues3DDataManagerConfig)
    """Datamanager (images + instance masks)."""
    model: Cues3DModelConfig = field(default_factory=Cues3DModelConfig)
    """Model (Nerfacto + instance field)."""
    phase_switch_step: int = 20000
    """Step at which phase 2 runs and the loss switches from Hungarian matching to cross-entropy (paper: 20k of 30k)."""
    skip_disambiguation: bool = False
    """Ablation 'w/o instance disambiguation': phase 3 trains on the rendered-ID maps M̂ without split/merge."""
    threshold_units: Literal["model", "metres"] = "model"
    """Units of voxel-size and match-distance: 'model' = nerfstudio's auto-scaled scene units (what the paper and the authors' code use), 'metres' = metres of the captured scene."""
    voxel_size: float = 0.05
    """Voxel size of the 3D masks, in threshold-units (paper: 0.05)."""
    match_distance: float = 0.075
    """tau_d: nearest-neighbour match distance between 3D masks, in threshold-units (paper: 0.075)."""
    min_matches: int = 50
    """tau_n: matched-point count that joins two masks regardless of relative overlap (paper: 50)."""
    rejoin_within_groups: bool = True
    """After the pairwise tree, compare every two instances of one rendered group again (all their masks' points) with the tree's half-overlap rule (and rejoin-min-matches) until none joins: repairs objects whose views the tree split into labels it never compares again (beyond the paper; False = the paper's tree only)."""
    rejoin_min_matches: float = float("inf")
    """The rejoin pass also joins two instances when more than this many of their points match (the tree's tau_n rule); inf = only the half-overlap rule, because the contact strip of two large touching instances -- a bed on the floor -- grows with their size (beyond the paper)."""
    separating_views: int = 0
    """Two instances that both have their own mask in this many training views are never joined by the rejoin pass, and the tree never joins two masks of one view: the segmenter drew them apart there, while 3D overlap cannot tell a cup standing on a table from the table (every cup point lies within tau_d of it); an object the segmenter split in fewer views is rejoined. 0 = off (beyond the paper; README Results)."""
    views_vote: Literal["off", "rejoin", "tree"] = "off"
    """With separating-views K, let the views vote instead of counting: a view where both instances have masks separates them; a view where only one has masks joins them when the other's 3D points, seen from it, lie on that mask's rendered surface (the segmenter drew one mask over both there) and separates them when they lie on another mask. Two instances stay apart when K views separate them and more separate than join, so a table the segmenter split in a few views joins back while a cup on it stays apart. 'rejoin': the rejoin pass votes; 'tree': the tree votes too (at least one view separating, more than joining), where a cup of one view and a table of another meet alone; 'off': the count (beyond the paper; README Results)."""
    rejoin_same_class: Literal["off", "stuff", "all"] = "stuff"
    """Last, compare the instances of one semantic class across rendered groups with the rejoin pass's half-overlap rule (each instance's class: the majority of its masks' classes in the scene's 2D semantic maps; skipped without semantics/ + classes.txt): joins a surface the instance field split over two slots. 'stuff': wall, floor and ceiling only (grouping ARI +13.8 / +1.1 on two captures); 'all': every class, which also joined look-alike things; 'off': the passes before (beyond the paper; README Results)."""
    instance_numbering: Literal["area", "rendered"] = "area"
    """How M̃'s instances are numbered: 'rendered' = each keeps the instance-field slot its masks rendered in phase 1 where it can (one linear assignment on pixel area), so phase 3 starts from a field that already renders most of M̃; 'area' = 1..K by decreasing area (the default: over three resumed pairs 'rendered' gained PQ^scene but lost rendered 3D AP, README Results). The same instances either way."""
    min_views_per_instance: int = 2
    """An instance seen in fewer distinct training views (masks without a usable 3D point: none) has no multi-view evidence: unsupported-instances says what becomes of it (beyond the paper; 1 = off, every unmatched mask stays an instance)."""
    unsupported_instances: Literal["join", "drop"] = "drop"
    """What becomes of an instance seen in fewer than min-views-per-instance views: 'drop' its masks' labels (left out of phase 3's cross-entropy, like masks without a valid pixel: a mask of wrong depth then gives no pixel to another object of its group), or 'join' its group's best-supported instance (beyond the paper; measured under Results)."""
    unsupported_stuff: Literal["drop", "class"] = "class"
    """With unsupported-instances drop: 'class' gives a dropped instance whose masks' majority class in the scene's 2D semantic maps is stuff (wall, floor, ceiling) the best-supported instance of that class (its rendered group's first), so a textureless ceiling whose depth matches nothing keeps its pixels' class in phase 3 (the default since session 24: eleven resumed pairs, README Results); things are dropped as before; 'drop': every one is dropped, the rule before (skipped without semantics/ + classes.txt; beyond the paper)."""
    metres_per_unit: float = 1.0
    """Metres per unit of the input poses, for threshold-units metres (1 for ScanNet/ScanNet++/Replica; COLMAP's scale is arbitrary)."""
    min_accumulation: float = 0.5
    """Pixels whose rendered opacity is below this have no reliable depth and are left out of the 3D masks."""
    max_depth_gap: float = 0.0
    """Also leave out pixels whose median and expected rendered depth differ by more than this, in threshold-units (0 = off)."""
    depth_gap_keeps_masks: bool = False
    """With max-depth-gap: a mask the depth-gap test would leave without a point keeps the pixels the opacity test keeps, so the filter never takes a mask out of M̃ (beyond the paper)."""
    mask_erosion: int = 0
    """Shrink each 2D mask by this many pixels before back-projection (boundary pixels often carry the depth behind)."""
    min_piece_fraction: float = 50 / (640 * 480)
    """Drop connected pieces of a 2D mask smaller than this fraction of the image before back-projection (authors: 50 px at 640x480)."""
    mask_cluster_cell: float = 0.3
    """Each mask keeps only its dominant 3D clusters: its points are binned into cells of this edge (threshold-units), touching cells form a cluster, and clusters with fewer points than mask-cluster-min-share x the largest are dropped, i.e. the depth of the wall behind a small object's border (beyond the paper; 0 = off, every point)."""
    mask_cluster_min_share: float = 0.5
    """Clusters of a mask's 3D points holding fewer points than this x its largest cluster are dropped (mask-cluster-cell)."""
    phase2_downscale: int = 1
    """Render phase 2 at 1/N of the training resolution (N x N fewer rays; the 3D masks are voxelized at voxel-size anyway)."""
    phase2_pixel_stride: int = 1
    """Phase 2 renders one pixel per N x N cell of each 2D mask (masks under phase2-full-mask-fraction of the image: every pixel); 1 = every mask pixel. Pixels outside the masks are never rendered."""
    phase2_full_mask_fraction: float = 0.01
    """Masks smaller than this fraction of the image keep every pixel under phase2-pixel-stride (a small object's few voxels)."""
    carve_nested_instances: bool = False
    """Phase-3 targets: a mask pixel whose 3D point lies in a voxel (carve-voxel-size) that a strictly smaller instance occupies in carve-min-views of its own views becomes unlabelled, so a segmenter mask that merged a small thing with its support stops training the thing's pixels as the support (beyond the paper; off: over three resumed pairs the rendered AP25 rose on one capture and fell on two, README Results 'Carving nested instances out of phase 3's targets')."""
    carve_voxel_size: float = 0.0125
    """With carve-nested-instances: the voxel edge of that test, in threshold-units (a small thing is one or two voxels of voxel-size)."""
    carve_min_views: int = 2
    """With carve-nested-instances: the distinct training views in which an instance must occupy a voxel for that voxel to carve."""
    vote_rule: VoteRule = "overlap"
    """Semantic voting after training: each view's vote goes to the class overlapping the instance most ('overlap', paper Sec. 3.5) or of highest IoU with it ('iou': a small instance spilling onto the table under it still votes its own class)."""
    deterministic: Literal["auto", "on", "off"] = "auto"
    """torch's deterministic algorithms: 'auto' = on for CPU runs (same seed, bit-identical run; without it the hash grids' multi-threaded backward sums in varying order), off on CUDA (tinycudann's hash-grid backward uses atomics either way)."""
    keep_freed_memory: Literal["auto", "on", "off"] = "auto"
    """glibc's malloc keeps freed memory in the process (cpu_memory.py): 'auto' = on for CPU runs, where large per-step tensors otherwise fault in fresh pages each step (renders ~1.5x faster, same values); off on CUDA, whose tensors live in torch's caching allocator anyway."""
    save_corrected_maps: bool = True
    """Write the corrected maps M̃ as 16-bit PNGs into the run directory (for inspection)."""
    gt_instance_dir: Optional[Path] = None
    """GT instance maps <image stem>.png; when set (default: <scene>/gt/instance if it exists) phase 2 logs ARI/NMI of its mask grouping."""


class Cues3DPipeline(VanillaPipeline):
    """VanillaPipeline + label maps + the phase-2 callback."""

    config: Cues3DPipelineConfig
    datamanager: Cues3DDataManager
    _model: Cues3DModel

    def __init__(self, config: Cues3DPipelineConfig, device: str,
                 test_mode: Literal["test", "val", "inference"] = "val", world_size: int = 1, local_rank: int = 0,
                 grad_scaler: Optional[GradScaler] = None) -> None:
        if test_mode != "inference":  # raw cameras first: nerfstudio's pose centring spreads one NaN to all
            input_checks.check_before_parsing(config.datamanager)
        if config.deterministic == "on" or (config.deterministic == "auto" and torch.device(device).type == "cpu"):
            # Process-wide, like torch's own switch; warn_only: an op without a deterministic kernel warns, not fails.
            torch.use_deterministic_algorithms(True, warn_only=True)
        if cpu_memory.wanted(config.keep_freed_memory, torch.device(device).type):
            cpu_memory.keep_freed_memory()  # process-wide too; before the model allocates anything large
        super().__init__(config, device, test_mode=test_mode, world_size=world_size, local_rank=local_rank,
                         grad_scaler=grad_scaler)
        self.labels = LabelStore()
        self.mask_stats: Dict[str, int] = {}
        if test_mode != "inference":
            # Validate and read every training mask now, before the first step (errors name the file).
            maps, self.mask_stats = self.datamanager.read_instance_maps(max_ids=self.model.config.num_instances - 1)
            self.labels.set_maps(maps)
            # Everything else checkable before the first step (input_checks.py); errors are one line naming the file.
            for warning in input_checks.check_training_inputs(self, self.mask_stats):
                CONSOLE.print(f"[bold yellow]Warning:[/bold yellow] {escape(warning)}", soft_wrap=True)
        self.labels.to(device)
        self.datamanager.attach_label_store(self.labels)
        # RNG states into every checkpoint, so a resumed run continues bit for bit (see RngState in state.py).
        self.rng = RngState()
        self.rng.register("instance_batch", self.datamanager.rng_state, self.datamanager.set_rng_state)
        sampler = self.model.proposal_sampler
        self.rng.register("proposal_sampler",
                          lambda: {"steps_since_update": torch.tensor(sampler._steps_since_update)},
                          lambda d: setattr(sampler, "_steps_since_update", int(d["steps_since_update"])))
        self.run_dir: Optional[Path] = None

    @property
    def phase(self) -> int:
        return int(self.labels.phase)

    def get_train_loss_dict(self, step: int):
        """VanillaPipeline's step, plus the phase-1 instance batch: the all-image rays train the radiance field (and,
        in phase 3, the instance cross-entropy); the per-image rays only the Hungarian instance loss.

        Args:
            step: the training step, passed to the datamanager.

        Returns:
            (model_outputs, loss_dict, metrics_dict), as nerfstudio's pipeline.
        """
        ray_bundle, batch = self.datamanager.next_train(step)
        self.model.instance_head_on_train_batch = self.phase != PHASE_HUNGARIAN
        model_outputs = self._model(ray_bundle)
        instance_rays = batch.pop(INSTANCE_RAY_BUNDLE, None)
        batch.pop(INSTANCE_INDICES, None)
        if instance_rays is not None:
            model_outputs["instance_logits"] = self.model.render_instance_batch(instance_rays)
        metrics_dict = self.model.get_metrics_dict(model_outputs, batch)
        loss_dict = self.model.get_loss_dict(model_outputs, batch, metrics_dict)
        return model_outputs, loss_dict, metrics_dict

    def get_training_callbacks(self, training_callback_attributes: TrainingCallbackAttributes) -> List[TrainingCallback]:
        callbacks = super().get_training_callbacks(training_callback_attributes)
        trainer = training_callback_attributes.trainer
        if trainer is not None:
            self.run_dir = Path(trainer.base_dir)

        def switch_phase(step: int) -> None:
            if self.phase == PHASE_HUNGARIAN and step >= self.config.phase_switch_step:
                self.run_phase2(step=step)

        callbacks.append(TrainingCallback(where_to_run=[TrainingCallbackLocation.BEFORE_TRAIN_ITERATION],
                                          update_every_num_iters=1, func=switch_phase))
        return callbacks

    # ------------------------------------------------------------------ phase 2
    def scene_scale(self) -> float:
        """Model units per metre: nerfstudio rescales the poses by ``dataparser_scale``."""
        scale = float(self.datamanager.train_dataparser_outputs.dataparser_scale)
        return scale / self.config.metres_per_unit

    def threshold_scale(self) -> float:
        """Model units per threshold unit (``threshold_units``): 1 for 'model', the scene scale for 'metres'."""
        return 1.0 if self.config.threshold_units == "model" else self.scene_scale()

    PREVIEW_VIEWS = 4
    """Training views shown as rendered RGB | M̂ | M̃ in the logs and phase2_views.png."""

    def extract_masks(self, mask_maps: List[np.ndarray]) -> Tuple[MaskSet, Dict[int, Dict[str, np.ndarray]]]:
        """Render depth + instance IDs of every training view and back-project every 2D mask (paper Sec. 3.3.1).

        Args:
            mask_maps: per training view, the (H, W) 2D mask label map M_n (0 = no mask).

        Returns:
            The masks as 3D point sets, and, for a few evenly spaced views (by view index), the rendered RGB and M̂
            (each mask filled with its majority rendered ID) for the phase-2 preview images.
        """
        cameras = self.datamanager.train_dataset.cameras
        preview = set(np.linspace(0, len(cameras) - 1, min(self.PREVIEW_VIEWS, len(cameras))).round().astype(int).tolist())
        previews: Dict[int, Dict[str, np.ndarray]] = {}
        scale = self.threshold_scale()
        voxel = self.config.voxel_size * scale
        masks = MaskSet()
        columns = (TextColumn("[progress.description]{task.description}"), BarColumn(), MofNCompleteColumn(),
                   TimeElapsedColumn(), TimeRemainingColumn())
        with Progress(*columns, console=CONSOLE, transient=True) as progress:
            task = progress.add_task("Phase 2: rendering 3D masks", total=len(cameras))
            for i in range(len(cameras)):
                camera = self.model.refined_train_camera(cameras, i)
                if self.config.phase2_downscale > 1:
                    camera.rescale_output_resolution(1.0 / self.config.phase2_downscale)
                height, width = int(camera.height.reshape(-1)[0]), int(camera.width.reshape(-1)[0])
                mask_map = mask_maps[i]
                small_map = resize_labels(mask_map, height, width)
                # Only mask pixels become points, so only they are rendered (preview views: every pixel, for the RGB).
                pixels = None if i in preview else phase2_pixels(
                    small_map, self.config.phase2_pixel_stride, round(self.config.phase2_full_mask_fraction * small_map.size))
                rendered = {k: v.numpy() for k, v in self.model.render_depth_and_instances(camera, pixels=pixels).items()}
                # Which pixels become points: pieces and boundaries filtered at the input resolution, then the depth.
                points_from = drop_small_pieces(mask_map, round(self.config.min_piece_fraction * mask_map.size))
                points_from = erode_masks(points_from, self.config.mask_erosion)
                in_masks = resize_labels(points_from, height, width) > 0
                valid = in_masks & usable_depth(rendered["accumulation"], rendered["depth"], rendered["expected_depth"],
                                                self.config.min_accumulation, self.config.max_depth_gap * scale)
                if self.config.depth_gap_keeps_masks and self.config.max_depth_gap > 0:  # fallback: opacity alone
                    opaque = usable_depth(rendered["accumulation"], rendered["depth"], rendered["expected_depth"],
                                          self.config.min_accumulation)
                    valid = spare_emptied_masks(small_map, valid, in_masks & opaque)
                masks.add_frame(i, small_map, rendered["instance_id"], rendered["points"], valid=valid, voxel_size=voxel,
                                rendered=pixels, cluster_cell=self.config.mask_cluster_cell * scale,
                                cluster_min_share=self.config.mask_cluster_min_share)
                if self.config.carve_nested_instances:  # the same pixels as the masks' points (valid lies in masks)
                    gave_point = valid if pixels is None else valid & pixels
                    masks.pixel_voxels[i] = PixelVoxels.from_points(rendered["points"], gave_point,
                                                                    self.config.carve_voxel_size * scale)
                if self.config.separating_views > 0 and self.config.views_vote != "off":
                    # Kept coarsely (a few px per cell) and from the pixels that gave points: the vote asks which
                    # mask a point lies on, seen from this view.
                    cell = surface_cell(height, width, self.config.phase2_pixel_stride)
                    masks.surfaces[i] = view_surface(
                        camera.camera_to_worlds.reshape(3, 4).detach().cpu().numpy(),
                        camera_intrinsics(camera), rendered["points"],
                        small_map, valid if pixels is None else valid & pixels, cell)
                if i in preview:
                    lut = majority_rendered_ids(small_map, rendered["instance_id"])
                    lut = np.pad(lut, (0, max(0, int(mask_map.max(initial=0)) + 1 - len(lut))))
                    previews[i] = {"rgb": rendered["rgb"], "rendered_ids": lut[mask_map.astype(np.int64)]}
                progress.advance(task)
        return masks, previews

    def write_previews(self, previews: Dict[int, Dict[str, np.ndarray]], new_maps: List[np.ndarray], step: int,
                       out: Optional[Path]) -> None:
        """Rendered RGB | M̂ | M̃ per preview view, to the run's writer (tensorboard/wandb) and ``phase2_views.png``."""
        rows = []
        for i, view in sorted(previews.items()):
            height, width = new_maps[i].shape
            rgb = cv2.resize((np.clip(view["rgb"], 0, 1) * 255).astype(np.uint8), (width, height),
                             interpolation=cv2.INTER_LINEAR)
            row = np.concatenate([rgb, colorize_ids(view["rendered_ids"], self.model.config.num_instances),
                                  colorize_ids(new_maps[i], self.model.config.num_instances)], axis=1)
            writer.put_image(name=f"Phase2/view_{i:04d} rgb | rendered IDs | corrected", step=step,
                             image=torch.from_numpy(row.astype(np.float32) / 255.0))
            rows.append(row)
        if out is not None and rows:
            width = max(r.shape[1] for r in rows)
            grid = np.concatenate([np.pad(r, ((0, 2), (0, width - r.shape[1]), (0, 0))) for r in rows], axis=0)
            safe_io.write_image(Path(out) / PHASE2_VIEWS_FILE, cv2.cvtColor(grid, cv2.COLOR_RGB2BGR),
                                what="phase-2 preview")

    def disambiguate_masks(self, masks: MaskSet, mask_classes: Optional[MaskClasses] = None) -> np.ndarray:
        """Global instance ID per mask (or the rendered group ID itself for the ablation).

        Args:
            masks: the 3D masks.
            mask_classes: per mask semantic class, the classes rejoin-same-class compares and the stuff classes
                (``mask_semantic_classes``), for rejoin-same-class and unsupported-stuff; None = both off.
        """
        if self.config.skip_disambiguation:
            return np.asarray(masks.group_ids, dtype=np.int64)
        scale = self.threshold_scale()
        groups = np.asarray(masks.group_ids, dtype=np.int64)
        units = dict(voxel_size=self.config.voxel_size * scale, match_distance=self.config.match_distance * scale)
        # separating-views: the tree sees the views one comparison at a time, so it keeps every two masks of one view
        # apart; the rejoin pass sees whole instances and applies the count (an object split in few views rejoins).
        k = self.config.separating_views
        vote = self.config.views_vote
        ids = disambiguate(masks.points, groups, **units, min_matches=self.config.min_matches, frames=masks.frame,
                           separating_views=min(k, 1), mask_ids=masks.mask_id,
                           surfaces=masks.surfaces if vote == "tree" else None)
        if self.config.rejoin_within_groups:  # its own count rule: see rejoin_min_matches
            ids = rejoin_within_groups(masks.points, groups, ids, **units, min_matches=self.config.rejoin_min_matches,
                                       frames=masks.frame, separating_views=k, mask_ids=masks.mask_id,
                                       surfaces=masks.surfaces if vote != "off" else None)
        num_points = [len(p) for p in masks.points]
        before_drop = ids
        ids = absorb_unsupported(ids, groups, masks.frame, num_points, min_views=self.config.min_views_per_instance,
                                 unsupported=self.config.unsupported_instances)
        if mask_classes is not None and self.config.rejoin_same_class != "off":
            # after min-views: an instance it dropped has no label to give
            ids = rejoin_same_class(masks.points, ids, mask_classes.per_mask, **units,
                                    min_matches=self.config.rejoin_min_matches, classes=mask_classes.compared)
        if mask_classes is not None and self.config.unsupported_stuff == "class":
            # last: the stuff instance it adopts into is the one rejoin-same-class has made whole
            ids = adopt_unsupported_stuff(before_drop, ids, groups, masks.frame, num_points, mask_classes.per_mask,
                                          mask_classes.stuff)
        return ids

    def mask_semantic_classes(self, masks: MaskSet, mask_maps: List[np.ndarray], which: str = "all"
                              ) -> Optional[MaskClasses]:
        """Each mask's majority class in the scene's 2D semantic maps, the classes rejoin-same-class compares
        (``which``: 'stuff' or 'all') and the stuff classes, or None without semantics/ + classes.txt."""
        sources = semantic_sources(self)
        if sources is None:
            CONSOLE.print("rejoin-same-class / unsupported-stuff: the scene has no semantics/ + classes.txt; phase 2 "
                          "skips those passes.")
            return None
        semantic_maps, names = read_semantic_maps(sources, [m.shape for m in mask_maps])
        per_mask = mask_classes(mask_maps, semantic_maps, masks.frame, masks.mask_id, num_classes=len(names))
        stuff = stuff_class_ids(names)
        return MaskClasses(per_mask, stuff if which == "stuff" else None, stuff)

    @torch.no_grad()
    def run_phase2(self, step: int = 0, output_dir: Optional[Path] = None, apply: bool = True,
                   mask_maps: Optional[List[np.ndarray]] = None) -> Dict[str, float]:
        """Phase 2: 3D mask extraction + disambiguation + ID correction; switches to phase 3 when ``apply``.

        Args:
            step: the training step, for the logs and the preview images.
            output_dir: where the phase-2 summary, the mask table and (if configured) the corrected maps are written
                (default: the run folder; nothing is written without one).
            apply: switch the label store to the corrected maps and phase 3.
            mask_maps: the per-image 2D masks M_n (default: the store's maps, which are M_n during phase 1).

        Returns:
            The phase-2 stats (masks, groups, instances, timings, losses, grouping scores when GT exists).
        """
        CONSOLE.rule(f"Cues3D phase 2 at step {step}")
        old_maps = mask_maps if mask_maps is not None else self.labels.all_maps()
        t0 = time.perf_counter()
        masks, previews = self.extract_masks(old_maps)
        t1 = time.perf_counter()
        classes = None
        wants_classes = self.config.rejoin_same_class != "off" or self.config.unsupported_stuff == "class"
        if wants_classes and not self.config.skip_disambiguation:
            classes = self.mask_semantic_classes(masks, old_maps, self.config.rejoin_same_class)
        new_ids = self.disambiguate_masks(masks, classes)
        t2 = time.perf_counter()
        new_maps, cstats = corrected_maps(old_maps, masks, new_ids, max_instances=self.model.config.num_instances - 1,
                                          numbering=self.config.instance_numbering)
        carved = None
        if self.config.carve_nested_instances:
            # after the cap and the numbering: only the instances phase 3 trains carve, by their final IDs
            new_maps, carved = carve_nested_instances(
                new_maps, masks.pixel_voxels, self.config.carve_min_views,
                fill_radius=self.config.phase2_pixel_stride + self.config.mask_erosion)
            CONSOLE.print(f"Phase 2: carved {carved['carved_pixels']} of {carved['labelled_pixels']} labelled pixels "
                          f"({carved['carved_views']} views) lying on smaller instances out of phase 3's targets")
        stats = {
            "step": step,
            "masks": len(masks),
            "groups": int(len(set(masks.group_ids))),
            "instances": cstats["instances"],
            "instances_before_cap": cstats["instances_before_cap"],
            "instances_dropped": cstats["instances_dropped"],
            "skip_disambiguation": bool(self.config.skip_disambiguation),
            "extraction_seconds": round(t1 - t0, 2),
            "disambiguation_seconds": round(t2 - t1, 2),
        }
        if carved is not None:
            stats["carved"] = carved
        grouping = self.score_grouping(masks, old_maps, new_ids)
        if grouping is not None:
            stats["grouping"] = grouping
            CONSOLE.print(
                "Phase 2 grouping vs GT objects: ARI {:.3f} → {:.3f}, NMI {:.3f} → {:.3f} (before → after)".format(
                    grouping["before"]["ari"], grouping["after"]["ari"], grouping["before"]["nmi"], grouping["after"]["nmi"]
                )
            )
        if apply:
            self.labels.start_cross_entropy_phase(new_maps, cstats["instances"])
        CONSOLE.print(
            f"Phase 2: {stats['masks']} masks in {stats['groups']} rendered groups → {stats['instances']} instances "
            f"(extraction {stats['extraction_seconds']} s, disambiguation {stats['disambiguation_seconds']} s)"
        )
        for key in ("masks", "groups", "instances", "instances_before_cap", "extraction_seconds",
                    "disambiguation_seconds"):
            writer.put_scalar(name=f"Phase2/{key}", scalar=stats[key], step=step)
        if grouping is not None:
            for when in ("before", "after"):
                for metric in ("ari", "nmi"):
                    writer.put_scalar(name=f"Phase2/grouping_{metric}_{when}", scalar=grouping[when][metric], step=step)
        # What phase 2 could not keep goes to the console and the logs too, not only into the JSON.
        stats.update(input_checks.phase2_losses(old_maps, masks.frame, cstats, self.mask_stats))
        lost = input_checks.describe_phase2_losses(stats, self.model.config.num_instances - 1)
        if lost:
            CONSOLE.print(f"[bold yellow]{escape(lost)}", soft_wrap=True)
        for key in input_checks.PHASE2_LOSS_KEYS:
            writer.put_scalar(name=f"Phase2/{key}", scalar=stats[key], step=step)
        out = output_dir or self.run_dir
        if out is not None:
            out = Path(out)
            out.mkdir(parents=True, exist_ok=True)
            safe_io.write_json(out / layout.PHASE2_SUMMARY_FILE, stats)
            safe_io.save_npz(out / layout.PHASE2_MASKS_FILE, frame=np.asarray(masks.frame), mask_id=np.asarray(masks.mask_id),
                                group_id=np.asarray(masks.group_ids), new_id=np.asarray(new_ids), area=np.asarray(masks.area))
            if self.config.save_corrected_maps:
                self.write_label_pngs(new_maps, out / layout.CORRECTED_MAPS_DIR)
        self.write_previews(previews, new_maps, step, out)
        return stats

    def score_grouping(self, masks: MaskSet, mask_maps: List[np.ndarray], new_ids: np.ndarray) -> Optional[Dict]:
        """ARI/NMI of the masks' grouping against GT objects, before (rendered IDs, M̂) and after disambiguation."""
        gt_dir = self.config.gt_instance_dir
        if gt_dir is None:
            candidate = data_root(Path(self.datamanager.config.dataparser.data)) / layout.GT_DIR / layout.GT_INSTANCE_DIR
            gt_dir = candidate if candidate.is_dir() else None
        if gt_dir is None or len(masks) == 0:
            return None
        stems = [Path(p).stem for p in self.datamanager.train_dataparser_outputs.image_filenames]
        paths = [Path(gt_dir) / f"{stem}.png" for stem in stems]
        if not all(p.is_file() for p in paths):
            CONSOLE.print(f"[yellow]No complete GT instance maps in {gt_dir}; skipping the grouping scores.")
            return None
        gt_maps = [fit_to_camera(read_label_map(p, "GT instance map"), *m.shape, p, "GT instance map")
                   for p, m in zip(paths, mask_maps)]
        truth = mask_gt_objects(masks, mask_maps, gt_maps)
        frames, rendered = np.asarray(masks.frame), np.asarray(masks.group_ids)
        return {
            "gt_dir": str(gt_dir),
            "before": {**grouping_scores(rendered, truth), "same_view_pairs": same_view_pairs(frames, rendered, truth)},
            "after": {**grouping_scores(unlabelled_as_singletons(new_ids), truth),
                      "same_view_pairs": same_view_pairs(frames, new_ids, truth)},
        }

    def after_training(self, run_dir: Path) -> None:
        """Multi-view semantic voting when the scene has 2D semantic maps (the trainer saves the checkpoint after)."""
        if self.phase != PHASE_CROSS_ENTROPY:
            return
        result = vote_semantics(self)
        if result is None:
            CONSOLE.print("No semantics/ + classes.txt in the scene: skipping semantic voting.")
            return
        save_vote_result(Path(run_dir), result)
        labelled = int((result["instance_class"][1:] > 0).sum())
        CONSOLE.print(f"Semantic voting: {labelled} instances labelled with {len(result['class_names']) - 1} classes")

    def write_label_pngs(self, maps: List[np.ndarray], folder: Path) -> None:
        folder.mkdir(parents=True, exist_ok=True)
        for name, m in zip(self.datamanager.train_dataparser_outputs.image_filenames, maps):
            safe_io.write_image(folder / f"{Path(name).stem}.png", m.astype(np.uint16), what="corrected instance map")
