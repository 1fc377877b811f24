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
from dataclasses import dataclass, field
from pathlib import Path
from typing import List, Literal, Optional, Tuple, Union

import tyro
from typing_extensions import Annotated

from nerfstudio.utils.rich_utils import CONSOLE

from cues3d_ns import safe_io
from cues3d_ns.datasets import ConvertReplica, ConvertScanNet, ConvertScanNetpp
from cues3d_ns.batch import Batch
from cues3d_ns.eval_summary import EvalSummary
from cues3d_ns.mask_import import MasksImport, MasksSam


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
    """Random seed (scene layout noise, segmenter noise)."""
    layout: Literal["tabletop", "basic"] = "tabletop"
    """tabletop: the furniture room plus 16 small things (cups, books, toys, bottles) on it; basic: the furniture room alone (24 objects, the README's older figures)."""

    def main(self) -> None:
        from cues3d_ns.synth import generate_scene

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
    from cues3d_ns.config import cues3d_config, cues3d_tiny_config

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

    def main(self) -> None:
        from cues3d_ns.synth import generate_scene

        scene = self.output / "scene"
        t0 = time.perf_counter()
        generate_scene(scene, frames=self.frames, layout=self.layout)
        t_synth = time.perf_counter() - t0
        config = train_config(scene, self.output / "runs", max_num_iterations=self.max_num_iterations, device=self.device)
        t1 = time.perf_counter()
        run_dir = run_training(config)
        t_train = time.perf_counter() - t1
        report = {"scene": str(scene), "run": str(run_dir), "synth_seconds": round(t_synth, 1),
                  "train_seconds": round(t_train, 1), "iterations": config.max_num_iterations,
                  "seconds_per_iteration": round(t_train / config.max_num_iterations, 3)}
        # Export the labelled point cloud and evaluate (each training view is rendered once for both).
        from cues3d_ns.evaluation import evaluate_run
        from cues3d_ns.inference import enable_render_cache, load_pipeline

        t2 = time.perf_counter()
        _, pipeline, _ = load_pipeline(run_dir / "config.yml", test_mode="test")
        enable_render_cache(pipeline)
        export_points(Export(load_config=run_dir / "config.yml", output=run_dir / "labelled_points.ply"), pipeline)
        results = evaluate_run(Eval(load_config=run_dir / "config.yml", gt=scene / "gt"), pipeline)
        report.update({"export": str(run_dir / "labelled_points.ply"), "eval_seconds": round(time.perf_counter() - t2, 1),
                       "eval": {k: results.get(k) for k in ("2d", "2d_input_semantics", "3d", "grouping")}})
        summary = run_dir / "phase2_summary.json"
        if summary.exists():
            report["phase2"] = json.loads(summary.read_text())
        safe_io.write_json(run_dir / "demo_report.json", report)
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
    mask_erosion: Optional[int] = None
    """Override the erosion of 2D masks before back-projection (pixels)."""
    min_piece_fraction: Optional[float] = None
    """Override the smallest connected piece of a 2D mask kept for back-projection (fraction of the image)."""
    phase2_downscale: Optional[int] = None
    """Override the phase-2 render downscale factor."""
    rejoin_within_groups: Optional[bool] = None
    """Override the all-pairs pass over each group's instances after the tree."""
    min_views_per_instance: Optional[int] = None
    """Override the views an instance needs to stand alone (1 = off)."""

    def main(self) -> None:
        from cues3d_ns.inference import load_pipeline

        _, pipeline, step = load_pipeline(self.load_config, test_mode="test")
        # Every field but the two paths is an override of the pipeline config field of the same name.
        for f in dataclasses.fields(self):
            if f.name not in ("load_config", "output") and getattr(self, f.name) is not None:
                setattr(pipeline.config, f.name, getattr(self, f.name))
        # Phase 2 groups the user's original per-image masks, even when the checkpoint already holds M̃.
        maps, _ = pipeline.datamanager.read_instance_maps(max_ids=pipeline.model.config.num_instances - 1)
        out = self.output or self.load_config.parent / "disambiguate"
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
    rule: Optional[Literal["overlap", "iou"]] = None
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
        from cues3d_ns.inference import load_pipeline, run_dir_of, save_vote_result, update_checkpoint, vote_semantics

        config, pipeline, step = load_pipeline(self.load_config, test_mode="inference")
        if self.clip_checkpoint is not None:
            from cues3d_ns.inference import vote_with_clip

            result = vote_with_clip(pipeline, self.clip_model, self.clip_checkpoint, self.classes, self.stuff,
                                    self.clip_threshold, self.clip_config_file)
        else:
            result = vote_semantics(pipeline, self.semantics, self.classes, self.stuff, self.rule)
        if result is None:
            raise SystemExit("cues3d vote: no semantic maps / classes.txt found (pass --semantics and --classes, "
                             "or --clip-checkpoint)")
        run_dir = run_dir_of(self.load_config)
        save_vote_result(run_dir, result)
        # Put the votes into the loaded checkpoint too (atomically), so ns-viewer / ns-render show semantic_rgb.
        ckpt = update_checkpoint(config, self.load_config, step, {f"_model.semantics.{k}": v for k, v
                                                                  in pipeline.model.semantics.state_dict().items()})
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

        import cv2
        import numpy as np

        from cues3d_ns.inference import load_pipeline, run_dir_of
        from cues3d_ns.query import (compute_instance_embeddings, load_clip_cached, rank_with_embeddings,
                                     store_embeddings_in_checkpoint, training_images)

        if self.clip_checkpoint is None:
            raise SystemExit("cues3d query needs CLIP weights from a local file: --clip-checkpoint PATH "
                             "(e.g. open_clip's ViT-B-16 weights); nothing is downloaded")
        config, pipeline, step = load_pipeline(self.load_config, test_mode="inference")
        clip = load_clip_cached(self.clip_model, self.clip_checkpoint, str(pipeline.model.device), self.clip_config_file)
        emb = pipeline.model.semantics.instance_embeddings.cpu().numpy()
        if emb.size == 0:
            emb = compute_instance_embeddings(pipeline, clip)
            store_embeddings_in_checkpoint(config, self.load_config, step, emb)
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
        out = self.output or run_dir_of(self.load_config) / f"query_{re.sub(r'[^a-zA-Z0-9]+', '_', self.text).strip('_')}.png"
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

        from cues3d_ns.inference import load_pipeline, render_frames
        from cues3d_ns.palette import colorize_ids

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
class Export:
    """Labelled 3D points: the scene's fused surface (default) or a given cloud/mesh (--points), as PLY/NPZ or ScanNet format."""

    load_config: Path
    """The run's config.yml."""
    output: Path
    """OUT.ply or OUT.npz; with --format scannet, a folder for the benchmark layout."""
    points: Optional[Path] = None
    """Label these points (e.g. ScanNet *_vh_clean_2.ply) by projecting the training views' rendered labels with a depth test."""
    superpoints: Optional[Path] = None
    """With --points: per-vertex superpoints (ScanNet *.segs.json or one id per line); each takes the majority instance of its vertices."""
    classes: Optional[Path] = None
    """--format scannet: GT classes.json whose benchmark_id (NYU40 / ScanNet200 ids) is written as label id (default: SCENE/gt/classes.json)."""
    format: Literal["points", "scannet"] = "points"
    """points: one PLY/NPZ; scannet: <scene>.txt + pred_mask/ files of the ScanNet instance benchmark."""
    voxel_size: float = 0.02
    """Voxel size (metres) of the fused surface points."""
    depth_tolerance: float = 0.05
    """Visibility test for --points: a point takes a view's label only within this distance (metres) of its rendered depth."""
    scene_name: Optional[str] = None
    """Scene name for the ScanNet layout (default: the scene folder's name)."""
    min_accumulation: float = 0.5
    """Pixels with less rendered opacity carry no label (no surface there)."""
    crop_margin: float = 2.0
    """Fused points only: keep points within this many metres of the box spanned by the training cameras (drops
    floaters and far background; a room's surfaces lie within a few metres of the camera path). Negative = keep all."""
    color_by: Literal["rgb", "instance", "semantic"] = "rgb"
    """Vertex colours of the PLY: the scene's colour, or a fixed colour per instance / per class (for viewing)."""

    into_scene: bool = False
    """Allow --output inside a scene's gt/, instances/, semantics/ or images/ (replaces the files there)."""

    def main(self) -> None:
        if not self.into_scene:
            safe_io.refuse_scene_inputs(self.output, "--into-scene")
        export_points(self)


@dataclass
class Eval:
    """The paper's metrics: 2D PQ^scene/mIoU/mAcc on held-out frames, 3D AP/AP50/AP25 on the GT points, grouping ARI/NMI."""

    gt: Path
    """GT folder: instance/<stem>.png, semantic/<stem>.png, classes.json (+ points.ply, points_labels.txt for 3D, depth/ for sensor-depth)."""
    load_config: Optional[Path] = None
    """The run's config.yml (or give --predictions instead)."""
    predictions: Optional[Path] = None
    """Score label maps instead of a run: DIR/instance/<stem>.png [+ DIR/semantic/<stem>.png] of the held-out frames (cues3d render-labels layout); 3D with --protocol sensor-depth."""
    data: Optional[Path] = None
    """With --predictions: the scene folder whose transforms.json has the frames' cameras (default: the parent of --gt)."""
    held_out_only: bool = False
    """With --predictions: score only the frames a run holds out (nerfstudio's 80/20 equal-interval split), e.g. --predictions SCENE/gt for the protocol's ceiling."""
    protocol: Tuple[Literal["rendered", "sensor-depth"], ...] = ("rendered",)
    """3D protocol(s): rendered = training views, rendered depth, 5 cm visibility, no fill; sensor-depth = the authors' (held-out frames, GT/depth, nearest vertex within 5 cm, 10 cm majority fill). Both may be given."""
    superpoints: Optional[Path] = None
    """Per-vertex superpoints of the evaluated points (ScanNet *_vh_clean_2.0.010000.segs.json, `cues3d superpoints` output, or one id per line): adds a '+superpoints' row per protocol (paper Tab. 4 'Cues3D + Superpoint')."""
    points: Optional[Path] = None
    """Point cloud for 3D evaluation (default: GT/points.ply)."""
    gt_labels: Optional[Path] = None
    """Per-vertex GT in the ScanNet encoding class*1000+instance (default: GT/points_labels.txt)."""
    output: Optional[Path] = None
    """JSON file for the results (default: RUN/eval.json, or DIR/eval.json with --predictions); the frame figure goes beside it."""
    per_class: bool = False
    """Also report per-class 3D AP (semantic instance segmentation), per protocol, in the JSON and as a table."""
    constant_confidence: bool = False
    """3D AP with confidence 1 for every instance, as the authors' eval/eval.py (AP becomes R*(1+P)/2); default: real scores."""
    pq_pred_void: Literal["class", "void"] = "class"
    """PQ^scene: predicted class 0 is a stuff class of its own (class, Panoptic Lifting's scorer) or no prediction (void)."""
    depth_tolerance: float = 0.05
    """rendered protocol: visibility test (metres) when projecting labels onto the points."""
    match_radius: float = 0.05
    """sensor-depth protocol: a back-projected pixel votes for the nearest vertex within this distance (metres)."""
    fill_radius: float = 0.1
    """sensor-depth protocol: unlabelled vertices take the majority label within this distance (metres)."""
    metres_per_unit: Optional[float] = None
    """Metres per unit of the poses and points (default: the run's setting; 1 with --predictions)."""
    min_accumulation: float = 0.5
    """rendered protocol: training-view pixels with less rendered opacity carry no label (their rendered depth is no surface)."""
    held_out_min_accumulation: float = 0.0
    """Held-out frames (2D metrics, sensor-depth protocol): pixels with less rendered opacity carry no label; 0 = every pixel labelled, as Panoptic Lifting's PQ^scene and the authors' cloud_pair.py score renders."""
    figure_frames: int = 12
    """Held-out frames shown in eval_frames.png (GT | rgb | instances | panoptic per row); 0 = no figure."""

    def main(self) -> None:
        from cues3d_ns.evaluation import evaluate_run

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
        from cues3d_ns.superpoints import read_mesh, segment_mesh, superpoint_stats, write_segs_json

        xyz, tri = read_mesh(self.mesh)
        seg = segment_mesh(xyz, tri, self.kthresh, self.seg_min_verts)
        write_segs_json(self.output, seg, self.mesh.stem, self.kthresh, self.seg_min_verts)
        stats = superpoint_stats(seg)
        CONSOLE.print(f"Wrote {stats['superpoints']} superpoints over {len(xyz)} vertices "
                      f"(median {stats['median_vertices']:.0f} vertices) to {self.output}")


def export_points(cmd: Export, pipeline=None) -> None:
    import numpy as np

    from cues3d_ns import export as ex
    from cues3d_ns.inference import (dataparser_frame, fused_surface_points, instance_scores, load_pipeline,
                                     project_labels, to_input_frame, to_model_frame)

    if pipeline is None:
        _, pipeline, _ = load_pipeline(cmd.load_config, test_mode="inference")
    transform, scale = dataparser_frame(pipeline)
    if cmd.points is not None:
        vertices = ex.read_ply(cmd.points)
        xyz = np.stack([vertices["x"], vertices["y"], vertices["z"]], 1).astype(np.float64)
        rgb = (np.stack([vertices[c] for c in ("red", "green", "blue")], 1) if "red" in vertices
               else np.zeros((len(xyz), 3), np.uint8))
        res = project_labels(pipeline, to_model_frame(xyz, transform, scale), cmd.depth_tolerance, cmd.min_accumulation)
        instance, confidence = res["instance"], res["confidence"]
        if cmd.superpoints is not None:
            from cues3d_ns.superpoints import pool_labels, read_superpoints

            # scores stay those of the projected vertices; the superpoints only complete the masks
            ids0, scores0 = instance_scores(instance, confidence)
            instance = pool_labels(instance, read_superpoints(cmd.superpoints, len(xyz))).astype(np.int32)
            lut = np.zeros(int(max(ids0.max(initial=0), instance.max(initial=0))) + 1, np.float32)
            lut[ids0] = scores0
            confidence = lut[instance]
    elif cmd.superpoints is not None:
        raise SystemExit("cues3d export: --superpoints needs --points (superpoints are defined on that point cloud)")
    else:
        fused = fused_surface_points(pipeline, cmd.voxel_size, cmd.min_accumulation)
        xyz = to_input_frame(fused["points"], transform, scale)
        rgb, instance, confidence = fused["rgb"], fused["instance"], fused["confidence"]
        if cmd.crop_margin >= 0:
            centres = pipeline.datamanager.train_dataset.cameras.camera_to_worlds[:, :3, 3].cpu().numpy()
            centres = to_input_frame(centres, transform, scale)
            m = cmd.crop_margin * pipeline.config.metres_per_unit ** -1
            keep = np.all((xyz >= centres.min(0) - m) & (xyz <= centres.max(0) + m), axis=1)
            CONSOLE.print(f"Cropped to the camera box ± {cmd.crop_margin} m: kept {keep.sum()} of {len(xyz)} points")
            xyz, rgb, instance, confidence = xyz[keep], rgb[keep], instance[keep], confidence[keep]
    sem_state = pipeline.model.semantics
    inst_class = sem_state.instance_class.cpu().numpy() if sem_state.has_classes else np.zeros(pipeline.model.config.num_instances, np.int64)
    semantic = inst_class[instance]
    ids, scores = instance_scores(instance, confidence)
    if cmd.format == "scannet":
        scene = cmd.scene_name or Path(pipeline.datamanager.config.dataparser.data).resolve().name
        data_root = Path(pipeline.datamanager.config.dataparser.data)
        data_root = data_root.parent if data_root.suffix == ".json" else data_root
        label_ids, note = ex.benchmark_label_ids(inst_class[ids], cmd.classes or data_root / "gt" / "classes.json",
                                                 sem_state.class_names or None)
        if note:
            CONSOLE.print(f"[yellow]{note}")
        path = ex.write_scannet_predictions(cmd.output, scene, instance, ids, scores, label_ids)
        CONSOLE.print(f"Wrote {len(ids)} instance masks over {len(xyz)} points: {path}")
        return
    if cmd.color_by == "instance":
        from cues3d_ns.palette import colorize_ids

        rgb = colorize_ids(instance, pipeline.model.config.num_instances)
    elif cmd.color_by == "semantic" and sem_state.has_classes:
        rgb = (sem_state.class_colors.cpu().numpy()[semantic] * 255).astype(np.uint8)
    ex.write_labelled_points(cmd.output, xyz, rgb, instance, semantic, ids, scores, inst_class[ids],
                             sem_state.class_names or None)
    CONSOLE.print(f"Wrote {len(xyz)} points, {len(ids)} instances: {cmd.output}")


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
    from cues3d_ns.datasets import DatasetError
    from cues3d_ns.extras import MissingExtraError
    from cues3d_ns.sens import SensError

    tyro.extras.set_accent_color("bright_yellow")
    command = tyro.cli(Commands, description="cues3d: the Cues3D tools around `ns-train cues3d` — data conversion, "
                                             "masks, phase 2, voting, queries, export, evaluation, batches.")
    try:
        command.main()
    except (MissingExtraError, DatasetError, SensError) as err:  # a missing extra or a bad dataset: one line
        raise SystemExit(f"cues3d: {err}") from None


if __name__ == "__main__":
    entrypoint()
