"""Method registrations: ``cues3d`` (the paper's settings) and ``cues3d-tiny`` (CPU-sized, same method).

Both are found by nerfstudio through the ``nerfstudio.method_configs`` entry points in ``pyproject.toml``.
"""

from __future__ import annotations

from nerfstudio.cameras.camera_optimizers import CameraOptimizerConfig
from nerfstudio.configs.base_config import ViewerConfig
from nerfstudio.data.dataparsers.nerfstudio_dataparser import NerfstudioDataParserConfig
from nerfstudio.engine.optimizers import AdamOptimizerConfig
from nerfstudio.engine.schedulers import ExponentialDecaySchedulerConfig
from nerfstudio.plugins.types import MethodSpecification

from cues3d_ns.method.datamanager import Cues3DDataManagerConfig
from cues3d_ns.method.model import Cues3DModelConfig
from cues3d_ns.method.pipeline import Cues3DPipelineConfig
from cues3d_ns.method.trainer import Cues3DTrainerConfig


def _optimizers(max_steps: int, camera_steps: int) -> dict:
    """Nerfacto's optimizers + one for the instance field (same Adam settings as Nerfacto's fields).

    The paper names Nerfacto; the authors' released config instead uses LERF's (fields RAdam 1e-2 -> 1e-3 over 30k,
    proposal nets Adam 1e-2 without decay, camera optimizer Adam 6e-4 with weight decay 1e-2, instance field RAdam
    1e-2 -> 1e-3 over 4k). Kept Nerfacto's: the difference has not been measured on a GPU run of the paper preset."""
    fields = lambda: {  # noqa: E731 - a fresh config object per group
        "optimizer": AdamOptimizerConfig(lr=1e-2, eps=1e-15),
        "scheduler": ExponentialDecaySchedulerConfig(lr_final=1e-4, max_steps=max_steps),
    }
    return {
        "proposal_networks": fields(),
        "fields": fields(),
        "instance_field": fields(),
        "camera_opt": {
            "optimizer": AdamOptimizerConfig(lr=1e-3, eps=1e-15),
            "scheduler": ExponentialDecaySchedulerConfig(lr_final=1e-4, max_steps=camera_steps),
        },
    }


def cues3d_config() -> Cues3DTrainerConfig:
    """The paper's settings (Sec. 4.1): Nerfacto defaults, 30k iterations, phase switch at 20k, U = 200,
    instance MLP of 4 hidden layers x 256 on its own hash grid, voxel 0.05 / tau_d 0.075 in nerfstudio's scene units
    (Sec. 3.3.1), tau_n 50."""
    return Cues3DTrainerConfig(
        method_name="cues3d",
        steps_per_eval_batch=500,
        steps_per_save=2000,
        max_num_iterations=30000,
        mixed_precision=True,
        pipeline=Cues3DPipelineConfig(
            datamanager=Cues3DDataManagerConfig(
                dataparser=NerfstudioDataParserConfig(eval_mode="fraction", train_split_fraction=0.8),
                train_num_rays_per_batch=4096,
                eval_num_rays_per_batch=4096,
                instance_rays_per_batch=4096,
            ),
            model=Cues3DModelConfig(
                eval_num_rays_per_chunk=1 << 14,
                average_init_density=0.01,
                camera_optimizer=CameraOptimizerConfig(mode="SO3xR3"),
            ),
            phase_switch_step=20000,
        ),
        optimizers=_optimizers(max_steps=200000, camera_steps=5000),
        viewer=ViewerConfig(num_rays_per_chunk=1 << 14),
        vis="viewer",
    )


def cues3d_tiny_config() -> Cues3DTrainerConfig:
    """The same method sized for 2 CPU cores: the whole pipeline on a 160x120, ~100-image scene in ~15-20 min.

    Fewer rays, samples and hash levels and fewer iterations; the phase proportions (2/3 Hungarian, 1/3
    cross-entropy) and every Cues3D threshold are the paper's. Measured figures are in the README.
    """
    max_steps = 1500
    return Cues3DTrainerConfig(
        method_name="cues3d-tiny",
        steps_per_eval_batch=250,
        steps_per_eval_image=500,
        steps_per_eval_all_images=1_000_000,
        steps_per_save=500,
        max_num_iterations=max_steps,
        mixed_precision=False,
        pipeline=Cues3DPipelineConfig(
            datamanager=Cues3DDataManagerConfig(
                dataparser=NerfstudioDataParserConfig(eval_mode="fraction", train_split_fraction=0.8),
                train_num_rays_per_batch=1024,
                eval_num_rays_per_batch=1024,
                # Half the RGB batch (the authors use as many): ~13 masks per 160x120 view still get ~40 rays each.
                instance_rays_per_batch=512,
            ),
            model=Cues3DModelConfig(
                eval_num_rays_per_chunk=1 << 12,
                average_init_density=0.01,
                camera_optimizer=CameraOptimizerConfig(mode="SO3xR3"),
                num_levels=8,
                max_res=512,
                log2_hashmap_size=17,
                hidden_dim=32,
                hidden_dim_color=32,
                num_proposal_samples_per_ray=(64, 32),
                num_nerf_samples_per_ray=24,
                proposal_net_args_list=[
                    {"hidden_dim": 16, "log2_hashmap_size": 15, "num_levels": 5, "max_res": 128, "use_linear": False},
                    {"hidden_dim": 16, "log2_hashmap_size": 15, "num_levels": 5, "max_res": 256, "use_linear": False},
                ],
                instance_num_levels=8,
                instance_max_res=256,
                instance_log2_hashmap_size=16,
                instance_samples_per_ray=8,
            ),
            phase_switch_step=max_steps * 2 // 3,
            # One pixel in 2x2 of each large mask: the same 5 cm voxels at a quarter of the rays, small masks whole
            # (tabletop room: phase 2 in 100 s instead of 413 s, same grouping; README "Phase 2 on a pixel subset").
            phase2_pixel_stride=2,
        ),
        optimizers=_optimizers(max_steps=max_steps * 4, camera_steps=max_steps),
        viewer=ViewerConfig(num_rays_per_chunk=1 << 12),
        vis="tensorboard",
    )


cues3d_method = MethodSpecification(
    config=cues3d_config(),
    description="Cues3D: consistent, globally unique 3D instances from posed RGB + inconsistent 2D masks (paper settings).",
)

cues3d_tiny_method = MethodSpecification(
    config=cues3d_tiny_config(),
    description="Cues3D sized for CPU (2 cores, 160x120 scenes): same three phases, fewer rays/samples/iterations.",
)
