"""The ``cues3d`` command: everything that is not an ``ns-*`` command (tyro subcommands).

    cues3d synth --output DIR            generate the demo scene (CPU-sized ScanNet stand-in with ground truth)
    cues3d demo [--output DIR]           synth + train cues3d-tiny + print what was measured
    cues3d disambiguate --load-config RUN/config.yml
                                         re-run phase 2 on a trained checkpoint, write M̃ and a summary
    cues3d vote --load-config RUN/config.yml      multi-view semantic voting from 2D semantic maps (or CLIP: [clip])
    cues3d query --load-config RUN/config.yml --text "a chair" --clip-checkpoint CKPT
                                         rank the run's 3D instances by a text query (the [clip] extra)
    cues3d render-labels --load-config RUN/config.yml --split test --output DIR
    cues3d export --load-config RUN/config.yml --output OUT.ply [--points SCAN.ply] [--format scannet]
    cues3d eval --load-config RUN/config.yml --gt SCENE/gt [--protocol rendered sensor-depth] [--superpoints SEGS]
    cues3d superpoints MESH.ply --output segs.json   ScanNet's mesh over-segmentation (for --superpoints)
    cues3d convert {scannet,replica,scannetpp} ...    public datasets → the cues3d layout
    cues3d masks {import,sam} ...                     CropFormer/SAM/PNG masks → instances/ (sam: the [sam] extra)
    cues3d eval-summary RUN_OR_EVAL_JSON...            per-scene rows + mean over scenes → summary.md/.csv
    cues3d batch --scenes LIST --output DIR [-- ns-train args]   many scenes as Ray tasks (docs/batch.md)
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import List, Literal, Optional, Union

import tyro
from typing_extensions import Annotated

from nerfstudio.utils.rich_utils import CONSOLE

from cues3d_ns.cli.batch import Batch
from cues3d_ns.cli.convert import ConvertReplica, ConvertScanNet, ConvertScanNetpp
from cues3d_ns.cli.eval_summary import EvalSummary
from cues3d_ns.cli.masks import MasksImport, MasksSam
from cues3d_ns.core.semantics import VoteRule
from cues3d_ns.io import layout, safe_io
from cues3d_ns.runs.evaluate import EvalSettings, evaluate_run
from cues3d_ns.runs.export import ExportSettings, export_points


@dataclass
class Synth:
    """Generate the built-in demo scene: a textured room with look-alike furniture and small things, GT and simulated 2D segmenter output."""

    output: Path
    """Folder to write the scene into (nerfstudio transforms.json layout)."""
    frames: int = 100
    """Number of frames along the camera loop."""
    width: int = 160
    """Image width in pixels."""
    height: int = 120
    """Image height in pixels."""
    seed: int = 0
    """Random seed of the simulated segmenter and semantic noise and of the GT point samples; the room, its textures and the cameras are the same for every seed (so the images are too)."""
    layout: Literal["tabletop", "basic"] = "tabletop"
    """tabletop: the furniture room plus 16 small things (cups, books, toys, bottles) on it; basic: the furniture room alone (24 objects, the README's older figures)."""

    def main(self) -> None:
        from cues3d_ns.data.synth import generate_scene

        summary = generate_scene(self.output, frames=self.frames, width=self.width, height=self.height, seed=self.seed,
                                 layout=self.layout)
        CONSOLE.print(f"Wrote scene to {self.output}")
        CONSOLE.print_json(json.dumps(summary, default=str))


def _device() -> str:
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


def train_config(data: Path, output_dir: Path, method: str = "cues3d-tiny", max_num_iterations: Optional[int] = None,
                 device: Optional[str] = None, vis: str = "tensorboard"):
    """A ready-to-run TrainerConfig for ``method`` on ``data`` (what ``ns-train METHOD --data DATA`` builds)."""
    from cues3d_ns.method.config import cues3d_config, cues3d_tiny_config

    config = cues3d_tiny_config() if method == "cues3d-tiny" else cues3d_config()
    config.pipeline.datamanager.data = data
    config.output_dir = output_dir
    config.vis = vis
    config.machine.device_type = device or _device()
    if max_num_iterations is not None:
        config.pipeline.phase_switch_step = round(config.pipeline.phase_switch_step * max_num_iterations / config.max_num_iterations)
        config.max_num_iterations = max_num_iterations
    return config


def run_training(config) -> Path:
    """Train like ns-train does (seeded, config saved) and return the run directory."""
    from nerfstudio.scripts.train import main as ns_train_main

    ns_train_main(config)
    return config.get_base_dir()


@dataclass
class Demo:
    """Generate the demo scene, train cues3d-tiny on it (all three phases) and print what was measured."""

    output: Path = Path("cues3d-demo")
    """Folder for the generated scene (OUTPUT/scene) and the training run (OUTPUT/runs)."""
    frames: int = 100
    """Frames of the generated scene."""
    max_num_iterations: Optional[int] = None
    """Override cues3d-tiny's iteration count (the phase switch scales with it)."""
    device: Optional[str] = None
    """cpu or cuda (default: cuda when available)."""
    layout: Literal["tabletop", "basic"] = "tabletop"
    """Scene layout, as cues3d synth --layout (basic: the 24-object room the README's older demo figures are from)."""
    seed: int = 0
    """Seed of the generated scene, as cues3d synth --seed (same room and cameras, other segmenter noise)."""

    def main(self) -> None:
        from cues3d_ns.data.synth import generate_scene

        scene = self.output / "scene"
        t0 = time.perf_counter()
        generate_scene(scene, frames=self.frames, layout=self.layout, seed=self.seed)
        t_synth = time.perf_counter() - t0
        config = train_config(scene, self.output / "runs", max_num_iterations=self.max_num_iterations, device=self.device)
        t1 = time.perf_counter()
        run_dir = run_training(config)
        t_train = time.perf_counter() - t1
        report = {"scene": str(scene), "layout": self.layout, "seed": self.seed, "run": str(run_dir), "synth_seconds": round(t_synth, 1),
                  "train_seconds": round(t_train, 1), "iterations": config.max_num_iterations,
                  "seconds_per_iteration": round(t_train / config.max_num_iterations, 3)}
        # Export the labelled point cloud and evaluate (each training view is rendered once for both).
        from cues3d_ns.runs.session import RunSession

        t2 = time.perf_counter()
        session = RunSession(run_dir / "config.yml", test_mode="test", cache_renders=True)
        export_points(ExportSettings(load_config=run_dir / "config.yml", output=run_dir / layout.LABELLED_POINTS_FILE),
                      session)
        results = evaluate_run(EvalSettings(load_config=run_dir / "config.yml", gt=scene / layout.GT_DIR), session)
        report.update({"export": str(run_dir / layout.LABELLED_POINTS_FILE), "eval_seconds": round(time.perf_counter() - t2, 1),
                       "total_seconds": round(time.perf_counter() - t0, 1),
                       "eval": {k: results.get(k) for k in ("2d", "2d_input_semantics", "3d", "grouping")}})
        summary = run_dir / layout.PHASE2_SUMMARY_FILE
        if summary.exists():
            report["phase2"] = json.loads(summary.read_text())
        safe_io.write_json(run_dir / layout.DEMO_REPORT_FILE, report)
        CONSOLE.rule("Cues3D demo")
        CONSOLE.print_json(json.dumps(report))


@dataclass
class Disambiguate:
    """Re-run phase 2 (3D mask extraction + disambiguation) on a trained checkpoint; write M̃ and a summary."""

    load_config: Path
    """The run's config.yml."""
    output: Optional[Path] = None
    """Output folder (default: RUN/disambiguate)."""
    skip_disambiguation: Optional[bool] = None
    """Override the run's setting (True: only the rendered-ID maps M̂)."""
    threshold_units: Optional[Literal["model", "metres"]] = None
    """Override the units of voxel-size and match-distance (model = nerfstudio's scene units, as the paper)."""
    voxel_size: Optional[float] = None
    """Override the voxel size (threshold-units)."""
    match_distance: Optional[float] = None
    """Override tau_d (threshold-units)."""
    min_matches: Optional[int] = None
    """Override tau_n (points)."""
    min_accumulation: Optional[float] = None
    """Override the opacity a pixel needs to become a 3D point."""
    max_depth_gap: Optional[float] = None
    """Override the largest median-vs-expected depth gap of a pixel that becomes a 3D point (0 = off)."""
    depth_gap_keeps_masks: Optional[bool] = None
    """Override whether a mask the depth-gap test would empty keeps its opacity-test pixels."""
    mask_erosion: Optional[int] = None
    """Override the erosion of 2D masks before back-projection (pixels)."""
    min_piece_fraction: Optional[float] = None
    """Override the smallest connected piece of a 2D mask kept for back-projection (fraction of the image)."""
    mask_cluster_cell: Optional[float] = None
    """Override the cell (threshold-units) of the per-mask 3D clusters (0 = keep every point)."""
    mask_cluster_min_share: Optional[float] = None
    """Override the share of the largest cluster a mask's 3D cluster needs to be kept."""
    phase2_downscale: Optional[int] = None
    """Override the phase-2 render downscale factor."""
    phase2_pixel_stride: Optional[int] = None
    """Override the phase-2 pixel stride of large masks (1 = every mask pixel)."""
    phase2_full_mask_fraction: Optional[float] = None
    """Override the mask size (fraction of the image) under which phase 2 renders every pixel of a mask."""
    rejoin_within_groups: Optional[bool] = None
    """Override the all-pairs pass over each group's instances after the tree."""
    rejoin_min_matches: Optional[float] = None
    """Override the matched-point count that also joins two instances in that pass (inf = only the half-overlap rule)."""
    min_views_per_instance: Optional[int] = None
    """Override the views an instance needs to stand alone (1 = off)."""
    unsupported_instances: Optional[Literal["join", "drop"]] = None
    """Override what becomes of an instance seen in too few views: join its group's best-supported one, or drop its labels."""
    rejoin_same_class: Optional[Literal["off", "stuff", "all"]] = None
    """Override the last pass over instances of one semantic class across rendered groups (stuff: wall, floor, ceiling)."""
    unsupported_stuff: Optional[Literal["drop", "class"]] = None
    """Override what becomes of a dropped instance of a stuff class: dropped too, or the best-supported instance of its class."""

    def main(self) -> None:
        from cues3d_ns.runs.session import load_pipeline

        _, pipeline, step = load_pipeline(self.load_config, test_mode="test")
        # Every field but the two paths is an override of the pipeline config field of the same name.
        for f in dataclasses.fields(self):
            if f.name not in ("load_config", "output") and getattr(self, f.name) is not None:
                setattr(pipeline.config, f.name, getattr(self, f.name))
        # Phase 2 groups the user's original per-image masks, even when the checkpoint already holds M̃.
        maps, _ = pipeline.datamanager.read_instance_maps(max_ids=pipeline.model.config.num_instances - 1)
        out = self.output or self.load_config.parent / layout.DISAMBIGUATE_DIR
        stats = pipeline.run_phase2(step=step, output_dir=out, apply=False, mask_maps=maps)
        CONSOLE.print(f"Wrote {out}")
        CONSOLE.print_json(json.dumps(stats))


@dataclass
class Vote:
    """Multi-view semantic voting (paper Sec. 3.5): one class per instance from 2D open-vocabulary semantic maps."""

    load_config: Path
    """The run's config.yml."""
    semantics: Optional[Path] = None
    """Folder of per-image class maps <image stem>.png (default: the scene's semantic_file_path / semantics/)."""
    classes: Optional[Path] = None
    """Class list, one name per line, line 0 'unlabeled' (default: the scene's classes.txt)."""
    stuff: Optional[List[str]] = None
    """Class names treated as stuff (default: wall floor ceiling, the ScanNet convention)."""
    rule: Optional[VoteRule] = None
    """Per-view vote: the class overlapping the instance most (overlap, paper) or of highest IoU (iou); default: the run's --pipeline.vote-rule."""
    clip_checkpoint: Optional[Path] = None
    """'Cues3D (CLIP)': vote with CLIP mask scores instead of semantic maps, from this local weights file."""
    clip_model: str = "ViT-B-16"
    """open_clip model name of --clip-checkpoint."""
    clip_config_file: Optional[Path] = None
    """Optional open_clip model-config JSON for a custom architecture."""
    clip_threshold: float = 0.7
    """Masks whose best class probability (softmax over the class prompts) is below this cast no vote (paper: 0.7)."""

    def main(self) -> None:
        from cues3d_ns.runs.session import RunSession
        from cues3d_ns.runs.voting import save_vote_result, vote_semantics, vote_with_clip

        session = RunSession(self.load_config, test_mode="inference")
        pipeline = session.pipeline
        if self.clip_checkpoint is not None:
            clip = session.load_clip(self.clip_model, self.clip_checkpoint, self.clip_config_file)
            result = vote_with_clip(pipeline, clip, self.classes, self.stuff, self.clip_threshold)
        else:
            result = vote_semantics(pipeline, self.semantics, self.classes, self.stuff, self.rule)
        if result is None:
            raise SystemExit("cues3d vote: no semantic maps / classes.txt found (pass --semantics and --classes, "
                             "or --clip-checkpoint)")
        run_dir = session.run_dir
        save_vote_result(run_dir, result)
        # Put the votes into the loaded checkpoint too (atomically), so ns-viewer / ns-render show semantic_rgb.
        ckpt = session.update_checkpoint({f"_model.semantics.{k}": v
                                          for k, v in pipeline.model.semantics.state_dict().items()})
        labelled = int((result["instance_class"][1:] > 0).sum())
        CONSOLE.print(f"Labelled {labelled} instances; wrote {run_dir / 'instance_classes.json'} and updated {ckpt.name}")


@dataclass
class Query:
    """Open-vocabulary 3D object query: rank the run's instances by similarity to a text (needs local CLIP weights)."""

    load_config: Path
    """The run's config.yml."""
    text: str
    """What to look for, e.g. 'a blue chair'."""
    clip_checkpoint: Optional[Path] = None
    """Local CLIP weights file (required; nothing is downloaded)."""
    clip_model: str = "ViT-B-16"
    """open_clip model name of --clip-checkpoint."""
    clip_config_file: Optional[Path] = None
    """Optional open_clip model-config JSON for a custom architecture."""
    top_k: int = 5
    """How many instances to print."""
    output: Optional[Path] = None
    """Image of the best views with the hits highlighted (default: RUN/query_<text>.png)."""

    def main(self) -> None:
        import re

        import numpy as np

        from cues3d_ns.core.clip_features import rank_with_embeddings
        from cues3d_ns.runs.query import compute_instance_embeddings, store_embeddings_in_checkpoint
        from cues3d_ns.runs.render import training_images
        from cues3d_ns.runs.session import RunSession

        if self.clip_checkpoint is None:
            raise SystemExit("cues3d query needs CLIP weights from a local file: --clip-checkpoint PATH "
                             "(e.g. open_clip's ViT-B-16 weights); nothing is downloaded")
        session = RunSession(self.load_config, test_mode="inference")
        pipeline = session.pipeline
        clip = session.load_clip(self.clip_model, self.clip_checkpoint, self.clip_config_file)
        emb = pipeline.model.semantics.instance_embeddings.cpu().numpy()
        if emb.size == 0:
            emb = compute_instance_embeddings(pipeline, clip)
            store_embeddings_in_checkpoint(session, emb)
        ranked = rank_with_embeddings(self.text, clip, emb, self.top_k)
        sem = pipeline.model.semantics
        names = sem.class_names
        for rank, (iid, score) in enumerate(ranked, 1):
            cls = int(sem.instance_class[iid]) if sem.has_classes else 0
            CONSOLE.print(f"{rank}. instance {iid:3d}  score {score:.3f}  {names[cls] if cls and cls < len(names) else ''}")
        if not ranked:
            CONSOLE.print("No instance has a CLIP feature.")
            return
        # Best views: the training views where the top hit covers the most pixels, hit highlighted.
        maps = pipeline.labels.all_maps()
        best = ranked[0][0]
        order = np.argsort([-(m == best).sum() for m in maps])[:3]
        images = list(training_images(pipeline))
        tiles = []
        for i in order:
            img = images[i].astype(np.float32)
            hit = np.isin(maps[i], [iid for iid, _ in ranked[:1]])
            img[~hit] *= 0.3
            img[hit] = 0.5 * img[hit] + 0.5 * np.array([255, 40, 40])
            tiles.append(img.astype(np.uint8))
        out = self.output or session.run_dir / f"query_{re.sub(r'[^a-zA-Z0-9]+', '_', self.text).strip('_')}.png"
        safe_io.write_image(out, np.concatenate(tiles, axis=1)[..., ::-1], what="query image")
        CONSOLE.print(f"Wrote {out}")


@dataclass
class RenderLabels:
    """Per-frame label maps of a split: DIR/instance/<stem>.png (uint16 global ID), DIR/semantic/<stem>.png, previews."""

    load_config: Path
    """The run's config.yml."""
    output: Path
    """Output folder."""
    split: Literal["train", "test"] = "test"
    """train = the training frames; test = nerfstudio's held-out eval split (the paper's 20 %)."""
    min_accumulation: float = 0.0
    """Pixels with less rendered opacity get ID 0 (0 = every pixel labelled, as cues3d eval scores held-out renders)."""
    into_scene: bool = False
    """Allow --output inside a scene's gt/, instances/, semantics/ or images/ (replaces the files there)."""

    def main(self) -> None:
        import numpy as np

        from cues3d_ns.core.palette import colorize_ids
        from cues3d_ns.runs.render import render_frames
        from cues3d_ns.runs.session import load_pipeline

        if not self.into_scene:
            safe_io.refuse_scene_inputs(self.output, "--into-scene")
        _, pipeline, _ = load_pipeline(self.load_config, test_mode="test")
        sem_state = pipeline.model.semantics
        classes = sem_state.instance_class.cpu().numpy() if sem_state.has_classes else None
        colors = (sem_state.class_colors.cpu().numpy() * 255).astype(np.uint8) if classes is not None else None
        for sub in ("instance", "instance_color") + (("semantic", "semantic_color") if classes is not None else ()):
            (self.output / sub).mkdir(parents=True, exist_ok=True)
        count = 0
        for fr in render_frames(pipeline, self.split, self.min_accumulation):
            safe_io.write_image(self.output / "instance" / f"{fr.stem}.png", fr.instance.astype(np.uint16))
            preview = colorize_ids(fr.instance, pipeline.model.config.num_instances)
            safe_io.write_image(self.output / "instance_color" / f"{fr.stem}.png", preview[..., ::-1])
            if classes is not None:
                sem = classes[fr.instance]
                safe_io.write_image(self.output / "semantic" / f"{fr.stem}.png", sem.astype(np.uint16))
                safe_io.write_image(self.output / "semantic_color" / f"{fr.stem}.png", colors[sem][..., ::-1])
            count += 1
        CONSOLE.print(f"Wrote {count} {self.split} frames to {self.output}")


@dataclass
class Export(ExportSettings):
    """Labelled 3D points: the scene's fused surface (default) or a given cloud/mesh (--points), as PLY/NPZ or ScanNet format."""

    into_scene: bool = False
    """Allow --output inside a scene's gt/, instances/, semantics/ or images/ (replaces the files there)."""

    def main(self) -> None:
        if not self.into_scene:
            safe_io.refuse_scene_inputs(self.output, "--into-scene")
        export_points(self)


@dataclass
class Eval(EvalSettings):
    """The paper's metrics: 2D PQ^scene/mIoU/mAcc on held-out frames, 3D AP/AP50/AP25 on the GT points, grouping ARI/NMI."""

    def main(self) -> None:
        evaluate_run(self)


@dataclass
class Superpoints:
    """Superpoints of a triangle mesh with ScanNet's Segmentator algorithm (Felzenszwalb-Huttenlocher on normals)."""

    mesh: tyro.conf.Positional[Path]
    """Triangle mesh PLY (e.g. SCENE/gt/mesh.ply, whose vertices are the evaluated points)."""
    output: Path
    """segs.json to write (ScanNet layout: params, sceneId, segIndices)."""
    kthresh: float = 0.01
    """Segmentator's kThresh (ScanNet's default 0.01; larger = larger segments)."""
    seg_min_verts: int = 20
    """Segments smaller than this are merged into a neighbour (ScanNet's default 20)."""

    def main(self) -> None:
        from cues3d_ns.core.superpoints import segment_mesh, superpoint_stats
        from cues3d_ns.io.superpoints import read_mesh, write_segs_json

        xyz, tri = read_mesh(self.mesh)
        seg = segment_mesh(xyz, tri, self.kthresh, self.seg_min_verts)
        write_segs_json(self.output, seg, self.mesh.stem, self.kthresh, self.seg_min_verts)
        stats = superpoint_stats(seg)
        CONSOLE.print(f"Wrote {stats['superpoints']} superpoints over {len(xyz)} vertices "
                      f"(median {stats['median_vertices']:.0f} vertices) to {self.output}")


@dataclass
class Convert:
    """Convert a public dataset scene (ScanNet v2/200, Replica, ScanNet++) to the cues3d layout."""

    dataset: tyro.conf.OmitSubcommandPrefixes[Union[
        Annotated[ConvertScanNet, tyro.conf.subcommand("scannet")],
        Annotated[ConvertReplica, tyro.conf.subcommand("replica")],
        Annotated[ConvertScanNetpp, tyro.conf.subcommand("scannetpp")],
    ]]

    def main(self) -> None:
        self.dataset.main()


@dataclass
class Masks:
    """Write per-image 2D instance masks into a scene's instances/ (import CropFormer/SAM/PNG output, or run SAM)."""

    command: tyro.conf.OmitSubcommandPrefixes[Union[
        Annotated[MasksImport, tyro.conf.subcommand("import")],
        Annotated[MasksSam, tyro.conf.subcommand("sam")],
    ]]

    def main(self) -> None:
        self.command.main()


Commands = Union[
    Annotated[Synth, tyro.conf.subcommand("synth")],
    Annotated[Demo, tyro.conf.subcommand("demo")],
    Annotated[Disambiguate, tyro.conf.subcommand("disambiguate")],
    Annotated[Vote, tyro.conf.subcommand("vote")],
    Annotated[Query, tyro.conf.subcommand("query")],
    Annotated[RenderLabels, tyro.conf.subcommand("render-labels")],
    Annotated[Export, tyro.conf.subcommand("export")],
    Annotated[Eval, tyro.conf.subcommand("eval")],
    Annotated[Superpoints, tyro.conf.subcommand("superpoints")],
    Annotated[EvalSummary, tyro.conf.subcommand("eval-summary")],
    Annotated[Batch, tyro.conf.subcommand("batch")],
    Annotated[Convert, tyro.conf.subcommand("convert")],
    Annotated[Masks, tyro.conf.subcommand("masks")],
]


def entrypoint() -> None:
    """Console script ``cues3d``."""
    from cues3d_ns.core.extras import MissingExtraError
    from cues3d_ns.data.convert.common import DatasetError
    from cues3d_ns.data.sens import SensError
    from cues3d_ns.io.ply import PlyError

    tyro.extras.set_accent_color("bright_yellow")
    command = tyro.cli(Commands, description="cues3d: the Cues3D tools around `ns-train cues3d` — data conversion, "
                                             "masks, phase 2, voting, queries, export, evaluation, batches.")
    try:
        command.main()
    except (MissingExtraError, DatasetError, PlyError, SensError) as err:  # a missing extra or a bad dataset: one line
        raise SystemExit(f"cues3d: {err}") from None


if __name__ == "__main__":
    entrypoint()
