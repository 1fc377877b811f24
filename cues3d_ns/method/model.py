"""Cues3D model: Nerfacto + an instance field rendered with detached volume-rendering weights (paper Sec. 3.1).

The model is phase-agnostic: the pipeline puts the per-ray labels and the current phase into the batch
(``instance_labels``, ``instance_phase``) from its checkpointed state, and the model picks the phase-1 Hungarian
loss or the phase-3 cross-entropy from that. Outputs for the viewer / ``ns-render`` are float tensors only
(nerfstudio's renderers reject integer outputs): ``instance_rgb`` (fixed colour per ID), ``instance_overlay``
(instance colours over the RGB render), ``instance_accumulation``, ``instance_id`` (the argmax slot as a float, for
``raw-`` dumps), after semantic voting ``semantic_rgb`` / ``panoptic_rgb`` / ``semantic_id``, and, when asked for,
the raw ``instance_logits``.
"""

from __future__ import annotations

import contextlib
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Literal, Optional, Sequence, Tuple, Type
from unittest import mock

import torch
from torch import Tensor

from nerfstudio.cameras.cameras import Cameras
from nerfstudio.cameras.rays import RayBundle, RaySamples
from nerfstudio.engine.callbacks import TrainingCallback, TrainingCallbackAttributes, TrainingCallbackLocation
from nerfstudio.field_components.field_heads import FieldHeadNames
from nerfstudio.field_components.spatial_distortions import SceneContraction
from nerfstudio.model_components.losses import scale_gradients_by_distance_squared
from nerfstudio.model_components.renderers import DepthRenderer
from nerfstudio.models.nerfacto import NerfactoModel, NerfactoModelConfig

from cues3d_ns.core.losses import hungarian_instance_loss, instance_cross_entropy, logit_decay
from cues3d_ns.core.palette import instance_palette
from cues3d_ns.method.encodings import FastHashEncoding
from cues3d_ns.method.instance_field import InstanceField
from cues3d_ns.method.state import PHASE_HUNGARIAN, SemanticState
from cues3d_ns.method.viewer_controls import InstanceViewerControls


class InfNormContraction(SceneContraction):
    """Nerfacto's L-inf scene contraction with the norm taken as ``abs().amax()``.

    Same values as ``torch.linalg.norm(ord=inf)`` (the max of the absolute coordinates either way), which on CPU is
    ~20x slower in torch 2.x and was 12 % of a cues3d-tiny render (profiled). Gaussians and other orders go to
    nerfstudio's implementation. No parameters, so checkpoints are unchanged.
    """

    def forward(self, positions):
        if self.order != float("inf") or not isinstance(positions, Tensor):
            return super().forward(positions)
        mag = positions.abs().amax(dim=-1, keepdim=True)
        return torch.where(mag < 1, positions, (2 - (1 / mag)) * (positions / mag))


@contextlib.contextmanager
def nerfacto_fast_ops():
    """While active, Nerfacto's field and proposal networks are built with ``InfNormContraction`` and
    ``FastHashEncoding``: nerfstudio's own ops with the same values and gradients, faster without tinycudann."""
    with mock.patch("nerfstudio.models.nerfacto.SceneContraction", InfNormContraction), \
            mock.patch("nerfstudio.field_components.mlp.HashEncoding", FastHashEncoding), \
            mock.patch("nerfstudio.fields.density_fields.HashEncoding", FastHashEncoding):
        yield


class ConditionalMedianDepthRenderer(DepthRenderer):
    """Depth where a ray's accumulated weight reaches half of *its own* accumulation: the median of where the ray
    ends, given that it ends within its samples.

    Nerfacto's median is where the accumulated weight reaches 0.5, and a ray that never gets there (a floor seen at
    a grazing angle, a textureless ceiling) is given its last sample's distance - up to the far plane - although the
    density it does have sits on the surface: with the ``last_sample`` background the rest of its colour comes from
    that last sample, not from weight. Here that ray's depth is where its own density is. A ray that reaches 0.5
    ends no later than with Nerfacto's median; a ray with no weight at all still gets the last sample. With
    ``keep_median`` a ray that reaches 0.5 keeps Nerfacto's median exactly, and only the others change. No
    parameters, so checkpoints of either readout load with the other.
    """

    def __init__(self, keep_median: bool = False) -> None:
        super().__init__(method="median")
        self.keep_median = keep_median

    def forward(self, weights, ray_samples, ray_indices=None, num_rays=None):
        if ray_indices is not None:  # packed samples (not Nerfacto's path): nerfstudio's median
            return super().forward(weights, ray_samples, ray_indices, num_rays)
        steps = (ray_samples.frustums.starts + ray_samples.frustums.ends) / 2
        cumulative = torch.cumsum(weights[..., 0], dim=-1)  # [..., num_samples]
        total = cumulative[..., -1:]
        # the split: half the ray's own accumulation; with keep_median, 0.5 (Nerfacto's) wherever it is reached
        half = 0.5 * total.clamp_min(1e-10)
        if self.keep_median:
            half = torch.where(total >= 0.5, torch.full_like(half, 0.5), half)
        index = torch.searchsorted(cumulative.contiguous(), half.contiguous(), side="left")
        index = index.clamp(0, steps.shape[-2] - 1)
        return torch.gather(steps[..., 0], dim=-1, index=index)  # [..., 1]


class _LazyLPIPS:
    """LPIPS built on first use, and NaN (with one warning) when its weights can't be had.

    Nerfacto builds torchmetrics' LPIPS in ``populate_modules``, which downloads AlexNet weights: with no network
    the model could not even be constructed for ns-viewer or ns-render. Only ns-eval / eval images need it.
    """

    def __init__(self) -> None:
        self._metric = None
        self._failed = False

    def __call__(self, a: Tensor, b: Tensor) -> Tensor:
        if self._metric is None and not self._failed:
            try:
                from torchmetrics.image.lpip import LearnedPerceptualImagePatchSimilarity

                self._metric = LearnedPerceptualImagePatchSimilarity(normalize=True).to(a.device)
            except Exception as err:  # noqa: BLE001 - offline machines raise URLError/OSError/RuntimeError
                self._failed = True
                warnings.warn(f"LPIPS unavailable ({type(err).__name__}: {err}); reporting NaN for lpips")
        if self._metric is None:
            return torch.tensor(float("nan"))
        return self._metric.to(a.device)(a, b)


@dataclass
class Cues3DModelConfig(NerfactoModelConfig):
    """Nerfacto plus the Cues3D instance field."""

    _target: Type = field(default_factory=lambda: Cues3DModel)
    num_instances: int = 200
    """U, the number of instance slots (slot 0 means 'no instance'; at most U-1 masks per image and instances per scene)."""
    instance_hidden_layers: int = 4
    """Hidden layers of the instance MLP (paper: 4)."""
    instance_layer_width: int = 256
    """Width of the instance MLP's hidden layers (paper: 256)."""
    instance_num_levels: int = 16
    """Levels of the instance field's own hash grid."""
    instance_base_res: int = 16
    """Coarsest resolution of the instance hash grid."""
    instance_max_res: int = 1024
    """Finest resolution of the instance hash grid."""
    instance_log2_hashmap_size: int = 19
    """log2 of the instance hash table size per level."""
    instance_features_per_level: int = 2
    """Features per level of the instance hash grid."""
    instance_samples_per_ray: int = 0
    """Evaluate the instance field only at the K samples of highest rendering weight per ray (0 = all samples, exact volume rendering)."""
    hungarian_loss_mult: float = 1.0
    """Weight of the phase-1 Hungarian instance loss."""
    unmatched_slot_mult: float = 1.0
    """Weight of the phase-1 term pushing unmatched slots to zero probability (DM-NeRF)."""
    cross_entropy_loss_mult: float = 1.0
    """Weight of the phase-3 instance cross-entropy."""
    # Beyond the paper (which has no such term; 0 gives its loss). Without a bound the logits grow with the field and
    # a ray whose softmax saturated on the wrong slot (p < 1e-8, DM-NeRF's epsilon) gets no Hungarian gradient at
    # all; 1e-3 keeps the top-2 gap near 10 nats. Chosen by a rule written before six paired runs (two generated
    # captures, five training seeds; README "The bound on the instance logits becomes the default"): mean PQ^scene
    # 66.9 -> 73.5, worst run 52.6 -> 66.6.
    instance_logit_decay: float = 1e-3
    """Weight of mean(z^2) over the rendered instance logits of every instance batch (both phases): bounds their scale; 0 = the paper's loss."""
    cross_entropy_balance: float = 0.0
    """Phase 3: weight each ray by (its ID's rays in the batch)^-b; 1 = every instance of the batch counts equally, 0 = plain mean (paper)."""
    # Beyond Nerfacto (README "Three geometry changes, and a depth readout", session 28): at the default
    # --pipeline.min-accumulation 0.5 every instance consumer drops the pixels this changes, so the instances are
    # Nerfacto's (the fused point cloud too); rendered depth maps, ns-render and the viewer lose the far-plane depths
    # (demo run: pixels within 10 cm of GT 59 -> 64 %, 90th percentile error 32.6 -> 1.0 m). 'conditional-median'
    # everywhere lowered the rendered AP25 (mean -2.6 over three resumed pairs).
    depth_method: Literal["median", "median-else-conditional", "conditional-median"] = "median-else-conditional"
    """Depth output: 'median' (Nerfacto's: where the accumulated weight reaches 0.5, else the last sample), 'conditional-median' (where it reaches half the ray's own accumulation) or 'median-else-conditional' (the first where the ray reaches 0.5, the second elsewhere)."""
    # Beyond Nerfacto, an option (README "Geometry across training seeds", session 29): at cues3d-tiny's budget two
    # training seeds in three let the radiance field settle early on a "skybox" (transparent rays that take their
    # colour from the last sample, walls rendered metres behind); random background forbids it. Only at the start,
    # it makes the depth seed-proof (seed 1 at step 999: within 10 cm 28 -> 56 %), yet 500 steps of it cost the
    # colour as much as a whole run of it (-2.9 dB) and the labels (rendered AP50 -10.5 over two seeds): 0 stays.
    # The colour cost is the camera optimizer's: a forced-opaque start turns the training cameras 2-3x more, and the
    # held-out views are rendered at their given poses; with --pipeline.model.camera-optimizer.mode off 150 steps
    # cost nothing (README "The colour cost of a forced-opaque start", session 30). Off is right only for exact poses.
    random_background_steps: int = 0
    """Train with Nerfacto's random background (every ray must end on a surface) for the first this-many steps, then with background-color; 0 = off (Nerfacto)."""
    output_instance_logits: bool = False
    """Also return the raw U-channel logits when rendering whole images (memory-heavy; training always uses them)."""
    clip_model: str = "ViT-B-16"
    """open_clip model name for text queries in the viewer (weights from --pipeline.model.clip-checkpoint)."""
    clip_checkpoint: Optional[Path] = None
    """Local CLIP weights file for the viewer's text query (never downloaded)."""
    clip_config_file: Optional[Path] = None
    """Optional open_clip model-config JSON for a custom CLIP architecture."""


class Cues3DModel(NerfactoModel):
    """Nerfacto with an instance head. See :class:`Cues3DModelConfig`."""

    config: Cues3DModelConfig

    def populate_modules(self) -> None:
        # Build Nerfacto without its eager, network-fetching LPIPS (ours is built on first use), and with the faster
        # forms of its own contraction and hash encoding for the field and the proposal networks.
        with mock.patch("torchmetrics.image.lpip.LearnedPerceptualImagePatchSimilarity", lambda **_: None), \
                nerfacto_fast_ops():
            super().populate_modules()
        self.lpips = _LazyLPIPS()
        # Every depth the method uses (phase 2's points, the export, the rendered 3D protocol, the viewer) is this
        # output, so the readout is chosen once here.
        if self.config.depth_method != "median":
            self.renderer_depth = ConditionalMedianDepthRenderer(keep_median=self.config.depth_method == "median-else-conditional")

        scene_contraction = None if self.config.disable_scene_contraction else InfNormContraction(order=float("inf"))
        self.instance_field = InstanceField(
            num_instances=self.config.num_instances,
            num_layers=self.config.instance_hidden_layers + 1,
            layer_width=self.config.instance_layer_width,
            num_levels=self.config.instance_num_levels,
            min_res=self.config.instance_base_res,
            max_res=self.config.instance_max_res,
            log2_hashmap_size=self.config.instance_log2_hashmap_size,
            features_per_level=self.config.instance_features_per_level,
            spatial_distortion=scene_contraction,
            aabb=self.scene_box.aabb,
            implementation=self.config.implementation,
        )
        # Not a parameter and not persistent: derived from num_instances, so old checkpoints stay loadable.
        self.register_buffer("instance_colors", torch.from_numpy(instance_palette(self.config.num_instances)), persistent=False)
        # Filled by multi-view semantic voting after training; empty (no semantic outputs) until then.
        self.semantics = SemanticState(self.config.num_instances)
        # Phase 3 trains the instance head on the all-image batch; the pipeline turns this off in phase 1.
        self.instance_head_on_train_batch = True
        # Viewer GUI (click-to-select, show-only-selected, text query); holds no parameters.
        self.viewer_controls = InstanceViewerControls(pick=self.instance_at_ray, describe=self.describe_instance,
                                                      query=self.query_instances)
        # CLIP for the viewer's text box, loaded on the first query (not a submodule: not in the checkpoint).
        object.__setattr__(self, "_clip_cache", {})

    def get_param_groups(self) -> Dict[str, List[torch.nn.Parameter]]:
        groups = super().get_param_groups()
        groups["instance_field"] = list(self.instance_field.parameters())
        return groups

    def get_training_callbacks(self, training_callback_attributes: TrainingCallbackAttributes) -> List[TrainingCallback]:
        callbacks = super().get_training_callbacks(training_callback_attributes)
        if self.config.random_background_steps > 0:
            callbacks.append(TrainingCallback(where_to_run=[TrainingCallbackLocation.BEFORE_TRAIN_ITERATION],
                                              update_every_num_iters=1, func=self.set_training_background))
        return callbacks

    def set_training_background(self, step: int) -> None:
        """Random background before ``random_background_steps``, ``background_color`` from then on.

        Set from the step on every iteration, so a run resumed on either side of the switch trains as an
        uninterrupted one would; outside training (eval, viewer, ns-render) the renderer keeps ``background_color``.
        """
        warm = step < self.config.random_background_steps
        self.renderer_rgb.background_color = "random" if warm else self.config.background_color

    # ------------------------------------------------------------------ rendering
    def _instance_positions(self, ray_samples: RaySamples) -> Tensor:
        positions = ray_samples.frustums.get_positions()
        # Detached: the instance loss must move neither density nor the refined camera poses.
        return positions.detach()

    def render_instance_logits(self, ray_samples: RaySamples, weights: Tensor) -> Tensor:
        """Volume-render the instance logits with detached weights: (num_rays, U)."""
        weights = weights.detach()
        positions = self._instance_positions(ray_samples)
        k = self.config.instance_samples_per_ray
        if 0 < k < weights.shape[-2]:
            # Samples with negligible weight contribute nothing to the rendered logits; skipping them is exact up to
            # the weight mass left out, and makes the instance MLP K/num_samples as expensive.
            top = torch.topk(weights[..., 0], k, dim=-1).indices
            weights = torch.gather(weights, -2, top[..., None])
            positions = torch.gather(positions, -2, top[..., None].expand(-1, -1, 3))
        logits = self.instance_field(positions)
        return torch.sum(weights * logits, dim=-2)

    def instance_outputs(self, logits: Tensor, accumulation: Tensor, rgb: Tensor) -> Dict[str, Tensor]:
        """Viewer-friendly float outputs from rendered logits (nerfstudio's viewer and ns-render reject integers)."""
        probs = torch.softmax(logits, dim=-1)
        confidence, ids = probs.max(dim=-1)
        instance_rgb = self.viewer_controls.highlight(self.instance_colors.to(ids.device)[ids], ids)
        out = {
            "instance_rgb": instance_rgb,
            "instance_overlay": 0.5 * rgb + 0.5 * instance_rgb,
            # Fraction of the ray's opacity assigned to its rendered instance (1 channel → colormapped).
            "instance_accumulation": (confidence[..., None] * accumulation).clamp(0.0, 1.0),
            "instance_id": ids[..., None].float(),
        }
        if self.semantics.has_classes:
            sem = self.semantics.outputs(ids, self.instance_colors)
            sem["panoptic_rgb"] = self.viewer_controls.highlight(sem["panoptic_rgb"], ids)
            out.update(sem)
        return out

    def query_instances(self, text: str, top_k: int = 5) -> List[Tuple[int, float]]:
        """Open-vocabulary instance query for the viewer: [(instance id, score)] best first.

        Needs ``clip_checkpoint`` in the model config and instance features stored by ``cues3d query``; the CLIP
        model is loaded on the first query and kept on this model.

        Args:
            text: the query, e.g. ``"chair"``.
            top_k: the most instances returned (only those with a feature).

        Raises:
            RuntimeError: no CLIP checkpoint is configured, or no instance features are stored yet.
        """
        from cues3d_ns.core.clip_features import load_clip, rank_with_embeddings

        cfg = self.config
        if cfg.clip_checkpoint is None:
            raise RuntimeError("no CLIP weights configured: --pipeline.model.clip-checkpoint PATH")
        emb = self.semantics.instance_embeddings
        if emb.numel() == 0:
            raise RuntimeError("no instance features yet: run `cues3d query --load-config RUN/config.yml ...` once")
        key = (cfg.clip_model, str(cfg.clip_checkpoint), str(self.device), str(cfg.clip_config_file))
        if key not in self._clip_cache:
            self._clip_cache[key] = load_clip(cfg.clip_model, cfg.clip_checkpoint, str(self.device),
                                              config_file=cfg.clip_config_file)
        return rank_with_embeddings(text, self._clip_cache[key], emb.cpu().numpy(), top_k)

    @torch.no_grad()
    def instance_at_ray(self, origin: Sequence[float], direction: Sequence[float]) -> Dict[str, float]:
        """Render one ray and return the instance it hits: ``{"id", "confidence", "depth"}``."""
        device = self.device
        d = torch.tensor([direction], dtype=torch.float32, device=device)
        d = d / d.norm(dim=-1, keepdim=True)
        bundle = RayBundle(
            origins=torch.tensor([origin], dtype=torch.float32, device=device),
            directions=d,
            pixel_area=torch.full((1, 1), 1e-6, device=device),
            camera_indices=torch.zeros((1, 1), dtype=torch.long, device=device),
        )
        was_training = self.training
        self.eval()
        try:
            out = self(bundle)
        finally:
            self.train(was_training)
        acc = float(out["accumulation"].reshape(-1)[0])
        return {
            "id": int(out["instance_id"].reshape(-1)[0]),
            "confidence": float(out["instance_accumulation"].reshape(-1)[0]) / max(acc, 1e-6),
            "depth": float(out["depth"].reshape(-1)[0]),
        }

    def describe_instance(self, instance_id: int, confidence: float) -> str:
        """The viewer's text for a selected instance: ``#id class (p=confidence)``."""
        sem = self.semantics
        label = ""
        if sem.has_classes:
            names = sem.class_names
            cls = int(sem.instance_class[instance_id])
            label = f" {names[cls] if cls < len(names) else cls}"
        return f"#{instance_id}{label} (p={confidence:.2f})"

    def get_outputs(self, ray_bundle: RayBundle):
        # Nerfacto.get_outputs, plus the instance head on the final samples (Nerfacto drops them in eval).
        if self.training:
            self.camera_optimizer.apply_to_raybundle(ray_bundle)
        ray_samples, weights_list, ray_samples_list = self.proposal_sampler(ray_bundle, density_fns=self.density_fns)
        field_outputs = self.field.forward(ray_samples, compute_normals=self.config.predict_normals)
        if self.config.use_gradient_scaling:
            field_outputs = scale_gradients_by_distance_squared(field_outputs, ray_samples)

        weights = ray_samples.get_weights(field_outputs[FieldHeadNames.DENSITY])
        weights_list.append(weights)
        ray_samples_list.append(ray_samples)

        rgb = self.renderer_rgb(rgb=field_outputs[FieldHeadNames.RGB], weights=weights)
        with torch.no_grad():
            depth = self.renderer_depth(weights=weights, ray_samples=ray_samples)
        expected_depth = self.renderer_expected_depth(weights=weights, ray_samples=ray_samples)
        accumulation = self.renderer_accumulation(weights=weights)

        outputs = {"rgb": rgb, "accumulation": accumulation, "depth": depth, "expected_depth": expected_depth}

        if self.config.predict_normals:
            normals = self.renderer_normals(normals=field_outputs[FieldHeadNames.NORMALS], weights=weights)
            pred_normals = self.renderer_normals(field_outputs[FieldHeadNames.PRED_NORMALS], weights=weights)
            outputs["normals"] = self.normals_shader(normals)
            outputs["pred_normals"] = self.normals_shader(pred_normals)
        if self.training:
            outputs["weights_list"] = weights_list
            outputs["ray_samples_list"] = ray_samples_list
        if self.training and self.config.predict_normals:
            from nerfstudio.model_components.losses import orientation_loss, pred_normal_loss

            outputs["rendered_orientation_loss"] = orientation_loss(
                weights.detach(), field_outputs[FieldHeadNames.NORMALS], ray_bundle.directions
            )
            outputs["rendered_pred_normal_loss"] = pred_normal_loss(
                weights.detach(),
                field_outputs[FieldHeadNames.NORMALS].detach(),
                field_outputs[FieldHeadNames.PRED_NORMALS],
            )
        for i in range(self.config.num_proposal_iterations):
            outputs[f"prop_depth_{i}"] = self.renderer_depth(weights=weights_list[i], ray_samples=ray_samples_list[i])

        if self.training:
            # Phase 1 renders the instance head on its own per-image batch (render_instance_batch), not here.
            if self.instance_head_on_train_batch:
                outputs["instance_logits"] = self.render_instance_logits(ray_samples, weights)
        else:
            instance_logits = self.render_instance_logits(ray_samples, weights)
            with torch.no_grad():
                outputs.update(self.instance_outputs(instance_logits, accumulation, rgb))
            if self.config.output_instance_logits:
                outputs["instance_logits"] = instance_logits
        return outputs

    def render_instance_batch(self, ray_bundle: RayBundle) -> Tensor:
        """Instance logits of the phase-1 per-image batch: (num_rays, U), gradients to the instance field only.

        The density/proposal part runs under ``no_grad``: the instance loss uses detached weights anyway, so this
        costs a forward pass of the density networks (no colour MLP, no backward). The proposal sampler's step counter
        is left as it was.

        Args:
            ray_bundle: the per-image batch's rays (the collider and, in training, the camera optimizer are applied
                here).
        """
        sampler = self.proposal_sampler
        # The proposal sampler keeps a step counter that decides when its networks get gradients; an extra pass
        # must not reset it (the radiance field's schedule stays what Nerfacto's would be).
        steps_since_update = sampler._steps_since_update
        with torch.no_grad():
            if self.collider is not None:  # what Model.forward does before get_outputs
                ray_bundle = self.collider(ray_bundle)
            if self.training:
                self.camera_optimizer.apply_to_raybundle(ray_bundle)
            ray_samples, _, _ = sampler(ray_bundle, density_fns=self.density_fns)
            density, _ = self.field.get_density(ray_samples)
            weights = ray_samples.get_weights(density)
        sampler._steps_since_update = steps_since_update
        return self.render_instance_logits(ray_samples, weights)

    @torch.no_grad()
    def render_depth_and_instances(self, camera: Cameras, num_rays_per_chunk: Optional[int] = None,
                                   pixels: Optional[Tensor] = None) -> Dict[str, Tensor]:
        """Depth (median and expected), accumulation, colour, argmax instance ID with its probability, and the 3D
        surface point of every pixel of one camera (for phase 2).

        Chunked so that the U-channel logits never exist for a whole image; results are returned on the CPU.

        Args:
            camera: one camera; it should carry the refined pose (see :meth:`refined_train_camera`).
            num_rays_per_chunk: rays per forward pass (default: the config's ``eval_num_rays_per_chunk``).
            pixels: optional (H, W) bool: render only these pixels (rays through their centres, as a full render's);
                the maps are 0 elsewhere.

        Returns:
            (H, W) maps ``depth`` (distance along the unit ray), ``expected_depth``, ``accumulation``,
            ``instance_confidence``, ``instance_id`` (int32), and (H, W, 3) ``rgb`` and ``points`` (model frame).
        """
        height, width = int(camera.height.reshape(-1)[0]), int(camera.width.reshape(-1)[0])
        if pixels is None:
            flat = camera.generate_rays(camera_indices=0, keep_shape=True).flatten()
        else:
            pixels = torch.as_tensor(pixels, dtype=torch.bool)
            if not pixels.any():  # a view without masks: nothing to render
                zeros = {k: torch.zeros(height, width) for k in ("depth", "expected_depth", "accumulation",
                                                                  "instance_confidence")}
                return {**zeros, "rgb": torch.zeros(height, width, 3), "points": torch.zeros(height, width, 3),
                        "instance_id": torch.zeros(height, width, dtype=torch.int32)}
            coords = torch.nonzero(pixels).float() + 0.5  # (y, x) of pixel centres, as Cameras.get_image_coords
            flat = camera.generate_rays(camera_indices=0, coords=coords)
        chunk = num_rays_per_chunk or self.config.eval_num_rays_per_chunk
        depths, expected, ids, points, accs, confs, rgbs = [], [], [], [], [], [], []
        was_training = self.training
        self.eval()
        try:
            for start in range(0, len(flat), chunk):
                rays = flat[start : start + chunk].to(self.device)
                out = self.forward(rays)  # forward() applies the near/far collider
                depth = out["depth"]
                depths.append(depth.cpu())
                expected.append(out["expected_depth"].cpu())
                accs.append(out["accumulation"].cpu())
                confs.append((out["instance_accumulation"] / out["accumulation"].clamp(min=1e-6)).clamp(0, 1).cpu())
                rgbs.append(out["rgb"].cpu())
                ids.append(out["instance_id"][..., 0].to(torch.int32).cpu())
                # nerfstudio depth is the distance along the unit ray direction.
                points.append((rays.origins + rays.directions * depth).cpu())
        finally:
            self.train(was_training)
        flat_maps = {"depth": depths, "expected_depth": expected, "accumulation": accs, "instance_confidence": confs,
                     "rgb": rgbs, "instance_id": ids, "points": points}
        maps = {}
        for name, parts in flat_maps.items():
            values = torch.cat(parts).reshape(len(flat), -1)
            if pixels is not None:  # scatter the rendered pixels into a full map, 0 elsewhere
                full = values.new_zeros((height * width, values.shape[1]))
                full[pixels.reshape(-1)] = values
                values = full
            image = values.view(height, width, -1)
            maps[name] = image.squeeze(-1) if image.shape[-1] == 1 else image
        return maps

    def refined_train_camera(self, cameras: Cameras, index: int) -> Cameras:
        """Training camera ``index`` with the camera optimizer's learned pose correction applied."""
        camera = cameras[index : index + 1]
        camera.metadata = {"cam_idx": index}
        c2w = self.camera_optimizer.apply_to_camera(camera.to(self.device))
        return Cameras(
            camera_to_worlds=c2w.detach().to(camera.device),
            fx=camera.fx,
            fy=camera.fy,
            cx=camera.cx,
            cy=camera.cy,
            width=camera.width,
            height=camera.height,
            distortion_params=camera.distortion_params,
            camera_type=camera.camera_type,
        )

    # ------------------------------------------------------------------ losses
    def get_metrics_dict(self, outputs, batch):
        metrics = super().get_metrics_dict(outputs, batch)
        labels = batch.get("instance_labels")
        if self.training and labels is not None and "instance_logits" in outputs:
            labels = labels.to(self.device)
            logits = outputs["instance_logits"]
            if batch.get("instance_phase", PHASE_HUNGARIAN) == PHASE_HUNGARIAN:
                terms = hungarian_instance_loss(logits, labels, unmatched_weight=self.config.unmatched_slot_mult)
                metrics["instance_hungarian"] = terms["loss"]
                metrics["instance_matched_ce"] = terms["matched_ce"].detach()
                metrics["instance_matched_siou"] = terms["matched_siou"].detach()
                metrics["instance_unmatched"] = terms["unmatched"].detach()
                metrics["instance_num_masks"] = terms["num_masks"]
            else:
                metrics["instance_ce"] = instance_cross_entropy(logits, labels, self.config.cross_entropy_balance)
                with torch.no_grad():
                    keep = labels > 0
                    acc = (logits.argmax(-1)[keep] == labels[keep]).float().mean() if keep.any() else torch.tensor(0.0)
                    metrics["instance_ray_accuracy"] = acc
            metrics["instance_logit_sq"] = logit_decay(logits)
        return metrics

    def get_loss_dict(self, outputs, batch, metrics_dict=None):
        loss_dict = super().get_loss_dict(outputs, batch, metrics_dict)
        if self.training and metrics_dict is not None:
            if "instance_hungarian" in metrics_dict:
                loss_dict["instance_hungarian_loss"] = self.config.hungarian_loss_mult * metrics_dict["instance_hungarian"]
            if "instance_ce" in metrics_dict:
                loss_dict["instance_ce_loss"] = self.config.cross_entropy_loss_mult * metrics_dict["instance_ce"]
            if "instance_logit_sq" in metrics_dict and self.config.instance_logit_decay > 0:
                loss_dict["instance_logit_decay_loss"] = self.config.instance_logit_decay * metrics_dict["instance_logit_sq"]
        return loss_dict

    def get_image_metrics_and_images(
        self, outputs: Dict[str, Tensor], batch: Dict[str, Tensor]
    ) -> Tuple[Dict[str, float], Dict[str, Tensor]]:
        metrics, images = super().get_image_metrics_and_images(outputs, batch)
        if "instance_rgb" in outputs:
            images["instance"] = torch.cat([batch["image"][..., :3].to(outputs["instance_rgb"].device), outputs["instance_rgb"]], dim=1)
        return metrics, images

