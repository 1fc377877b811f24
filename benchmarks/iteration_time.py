"""Time per training iteration: cues3d-tiny (phase 1 and phase 3) vs plain Nerfacto with the same sampling.

    python benchmarks/iteration_time.py [--scene DIR] [--steps 30] [--warmup 5] [--device cpu] [--keep-freed-memory off]

Builds the four trainers in this process on the same generated scene (``cues3d synth`` at 160x120 unless --scene
is given), runs ``Trainer.train_iteration`` (forward + backward + optimizer step; no eval, no logging) of each in
turn, step by step, and prints a table. The Nerfacto baseline uses cues3d-tiny's exact Nerfacto settings (rays, samples, hash grids) and the same
VanillaDataManager, so the difference is the instance head and its loss. Also times phase-2 rendering per view.
Every row runs under the same allocator setting (``--keep-freed-memory``; on CPU cues3d runs keep freed memory).
"""

from __future__ import annotations

import argparse
import contextlib
import statistics
import tempfile
import time
from pathlib import Path
from unittest import mock

import torch


def _nerfacto_like(config):
    """The same TrainerConfig with Nerfacto's model/pipeline/datamanager (and no instance optimizer)."""
    from nerfstudio.data.datamanagers.base_datamanager import VanillaDataManagerConfig
    from nerfstudio.models.nerfacto import NerfactoModelConfig
    from nerfstudio.pipelines.base_pipeline import VanillaPipelineConfig

    from cues3d_ns.method.model import Cues3DModelConfig

    m = config.pipeline.model
    nerfacto_fields = {k: v for k, v in vars(m).items() if k in NerfactoModelConfig.__dataclass_fields__ and k != "_target"}
    dm = config.pipeline.datamanager
    config.pipeline = VanillaPipelineConfig(
        datamanager=VanillaDataManagerConfig(
            data=dm.data, dataparser=dm.dataparser, train_num_rays_per_batch=dm.train_num_rays_per_batch,
            eval_num_rays_per_batch=dm.eval_num_rays_per_batch,
        ),
        model=NerfactoModelConfig(**nerfacto_fields),
    )
    config.optimizers = {k: v for k, v in config.optimizers.items() if k != "instance_field"}
    assert not isinstance(config.pipeline.model, Cues3DModelConfig)
    return config


def _build_trainer(config, phase: int | None = None, fast_ops: bool = False):
    """A set-up nerfstudio Trainer (``phase``: the cues3d phase to time; ``fast_ops``: Nerfacto with cues3d's ops)."""
    # Nerfacto would download AlexNet for LPIPS at construction; the benchmark never evaluates.
    no_lpips = mock.patch("torchmetrics.image.lpip.LearnedPerceptualImagePatchSimilarity", lambda **_: None)
    # fast_ops: build Nerfacto with cues3d's (same-valued, faster) contraction and hash encoding, as Cues3DModel does
    from cues3d_ns.method.model import nerfacto_fast_ops

    with no_lpips, (nerfacto_fast_ops() if fast_ops else contextlib.nullcontext()):
        trainer = config.setup(local_rank=0, world_size=1)
        trainer.setup()
    if phase is not None:
        trainer.pipeline.labels.phase.fill_(phase)
    return trainer


def _interleaved_times(trainers: list, steps: int, warmup: int) -> list[list[float]]:
    """Seconds per ``train_iteration`` of each trainer, the trainers taking turns step by step.

    Round-robin, with the first trainer rotating each round, so that a machine whose speed drifts during the run
    (shared cores, CPU credits, thermal limits) slows every row alike instead of the rows timed last.
    """
    times: list[list[float]] = [[] for _ in trainers]
    for step in range(warmup + steps):
        for k in range(len(trainers)):
            i = (k + step) % len(trainers)
            t0 = time.perf_counter()
            trainers[i].pipeline.train()
            trainers[i].train_iteration(step)
            if step >= warmup:
                times[i].append(time.perf_counter() - t0)
    return times


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scene", type=Path, default=None)
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--render-views", type=int, default=3)
    parser.add_argument("--keep-freed-memory", choices=("auto", "on", "off"), default="auto",
                        help="glibc keeps freed memory (cues3d_ns/method/cpu_memory.py) for every row alike; auto = on for CPU, as cues3d runs do")
    args = parser.parse_args()
    from cues3d_ns.method import cpu_memory

    keep = cpu_memory.wanted(args.keep_freed_memory, torch.device(args.device).type)
    if keep:  # before the Nerfacto rows too: a cues3d pipeline would switch it on process-wide at its first build
        print("keep_freed_memory:", cpu_memory.keep_freed_memory())

    from cues3d_ns.cli import train_config
    from cues3d_ns.data.synth import generate_scene

    tmp = Path(tempfile.mkdtemp(prefix="cues3d-bench-"))
    scene = args.scene or tmp / "scene"
    if args.scene is None:
        generate_scene(scene, frames=100, width=160, height=120, progress=False)
    torch.manual_seed(0)

    def tiny():
        config = train_config(scene, tmp / "runs", method="cues3d-tiny", device=args.device)
        config.pipeline.keep_freed_memory = "on" if keep else "off"
        return config

    names = ["nerfacto, cues3d-tiny sampling", "  the same, cues3d's contraction + hash",
             "cues3d-tiny phase 1 (Hungarian)", "cues3d-tiny phase 3 (cross-entropy)"]
    trainers = [_build_trainer(_nerfacto_like(tiny())), _build_trainer(_nerfacto_like(tiny()), fast_ops=True),
                _build_trainer(tiny(), phase=1), _build_trainer(tiny(), phase=3)]
    rows = list(zip(names, _interleaved_times(trainers, args.steps, args.warmup)))
    t_base, t_fast = rows[0][1], rows[1][1]
    trainer = trainers[2]

    base, fast = statistics.median(t_base), statistics.median(t_fast)
    print(f"\ndevice={args.device} threads={torch.get_num_threads()} steps={args.steps} (after {args.warmup} warm-up) "
          f"rays/step={tiny().pipeline.datamanager.train_num_rays_per_batch}")
    print(f"{'configuration':40s} {'median ms/step':>15s} {'mean ms/step':>13s} {'vs nerfacto':>12s} "
          f"{'vs same fast ops':>20s}")
    for name, t in rows:
        med = statistics.median(t)
        print(f"{name:40s} {med * 1e3:15.1f} {statistics.mean(t) * 1e3:13.1f} {med / base - 1:+11.0%} "
              f"{med / fast - 1:+19.0%}")

    pipeline = trainer.pipeline
    cams = pipeline.datamanager.train_dataset.cameras
    render_times = []
    for i in range(args.render_views):
        t0 = time.perf_counter()
        pipeline.model.render_depth_and_instances(pipeline.model.refined_train_camera(cams, i))
        render_times.append(time.perf_counter() - t0)
    px = int(cams.height[0]) * int(cams.width[0])
    per_view = statistics.median(render_times)
    print(f"{'phase-2 render (depth + instance) per view':40s} {per_view * 1e3:15.1f} ms  "
          f"({px / per_view:,.0f} rays/s, {len(cams)} views → {per_view * len(cams):.0f} s)")
    # What phase 2 renders with the preset's pixel stride: the mask pixels of a grid, small masks whole.
    from cues3d_ns.core.mask_extraction import phase2_pixels

    maps, _ = pipeline.datamanager.read_instance_maps(max_ids=pipeline.model.config.num_instances - 1)
    config = pipeline.config
    subset_times, rays = [], []
    for i in range(args.render_views):
        pixels = phase2_pixels(maps[i], config.phase2_pixel_stride, round(config.phase2_full_mask_fraction * maps[i].size))
        t0 = time.perf_counter()
        pipeline.model.render_depth_and_instances(pipeline.model.refined_train_camera(cams, i), pixels=pixels)
        subset_times.append(time.perf_counter() - t0)
        rays.append(int(pixels.sum()))
    per_view = statistics.median(subset_times)
    print(f"{f'  pixel subset (stride {config.phase2_pixel_stride})':40s} {per_view * 1e3:15.1f} ms  "
          f"({statistics.mean(rays) / px:.0%} of the pixels, {len(cams)} views → {per_view * len(cams):.0f} s)")


if __name__ == "__main__":
    main()
