"""``cues3d export``: a trained run's labels on 3D points (the fused surface, or given points / a mesh) as PLY/NPZ
or the ScanNet benchmark layout."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Literal, Optional

import numpy as np

from cues3d_ns.core.geometry import InstanceScore, instance_scores, to_input_frame, to_model_frame
from cues3d_ns.core.palette import colorize_ids
from cues3d_ns.core.superpoints import pool_labels
from cues3d_ns.io import export as ex
from cues3d_ns.io import layout
from cues3d_ns.io.ply import read_ply
from cues3d_ns.io.superpoints import read_superpoints

if TYPE_CHECKING:  # the rendering modules (torch, nerfstudio) load only when a run is exported
    from cues3d_ns.runs.session import RunSession


@dataclass
class ExportSettings:
    """What ``cues3d export`` writes (plain settings; the command is ``cues3d_ns.cli.main.Export``)."""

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
    instance_score: InstanceScore = "view-support"
    """Each instance's confidence (ScanNet layout, PLY/NPZ instance_scores): its mean rendered probability x the fraction of training views whose corrected label map holds it (view-support, as cues3d eval), or the probability alone."""


def export_points(cmd: ExportSettings, session: Optional[RunSession] = None) -> None:
    """Label points with a trained run and write them (``cmd.format``: PLY/NPZ points or the ScanNet layout).

    Args:
        cmd: What to export and how.
        session: A run already loaded (with its render cache) instead of loading ``cmd.load_config``.
    """
    from nerfstudio.utils.rich_utils import CONSOLE

    from cues3d_ns.runs.render import dataparser_frame, fused_surface_points, project_labels
    from cues3d_ns.runs.session import RunSession, instance_support

    if session is None:
        session = RunSession(cmd.load_config, test_mode="inference")
    pipeline, cache = session.pipeline, session.render_cache
    transform, scale = dataparser_frame(pipeline)
    if cmd.points is not None:
        vertices = read_ply(cmd.points)
        xyz = np.stack([vertices["x"], vertices["y"], vertices["z"]], 1).astype(np.float64)
        rgb = (np.stack([vertices[c] for c in ("red", "green", "blue")], 1) if "red" in vertices
               else np.zeros((len(xyz), 3), np.uint8))
        res = project_labels(pipeline, to_model_frame(xyz, transform, scale), cmd.depth_tolerance, cmd.min_accumulation,
                             cache=cache)
        instance, confidence = res["instance"], res["confidence"]
        if cmd.superpoints is not None:
            # scores stay those of the projected vertices (the view support is applied once, below); the superpoints
            # only complete the masks
            ids0, scores0 = instance_scores(instance, confidence)
            instance = pool_labels(instance, read_superpoints(cmd.superpoints, len(xyz))).astype(np.int32)
            lut = np.zeros(int(max(ids0.max(initial=0), instance.max(initial=0))) + 1, np.float32)
            lut[ids0] = scores0
            confidence = lut[instance]
    elif cmd.superpoints is not None:
        raise SystemExit("cues3d export: --superpoints needs --points (superpoints are defined on that point cloud)")
    else:
        fused = fused_surface_points(pipeline, cmd.voxel_size, cmd.min_accumulation, cache=cache)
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
    # The same score as cues3d eval's, so a ScanNet-layout export ranks its instances as eval's AP did.
    support = instance_support(pipeline, getattr(cmd, "instance_score", "view-support"))
    ids, scores = instance_scores(instance, confidence, support=support)
    if cmd.format == "scannet":
        scene = cmd.scene_name or Path(pipeline.datamanager.config.dataparser.data).resolve().name
        data_root = Path(pipeline.datamanager.config.dataparser.data)
        data_root = data_root.parent if data_root.suffix == ".json" else data_root
        label_ids, note = ex.benchmark_label_ids(inst_class[ids], cmd.classes or data_root / layout.GT_DIR / layout.GT_CLASSES_FILE,
                                                 sem_state.class_names or None)
        if note:
            CONSOLE.print(f"[yellow]{note}")
        path = ex.write_scannet_predictions(cmd.output, scene, instance, ids, scores, label_ids)
        CONSOLE.print(f"Wrote {len(ids)} instance masks over {len(xyz)} points: {path}")
        return
    if cmd.color_by == "instance":
        rgb = colorize_ids(instance, pipeline.model.config.num_instances)
    elif cmd.color_by == "semantic" and sem_state.has_classes:
        rgb = (sem_state.class_colors.cpu().numpy()[semantic] * 255).astype(np.uint8)
    ex.write_labelled_points(cmd.output, xyz, rgb, instance, semantic, ids, scores, inst_class[ids],
                             sem_state.class_names or None)
    CONSOLE.print(f"Wrote {len(xyz)} points, {len(ids)} instances: {cmd.output}")
