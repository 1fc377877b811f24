"""Using a trained run: per-frame label renders, fused labelled point clouds, projection onto given points.

Thin nerfstudio glue around the pure pieces (``semantics``, ``metrics``, ``palette``); everything returned is
numpy on the CPU. Coordinates: the model works in nerfstudio's normalised frame ``p_model = s · (R p + t)``
(``dataparser_transform`` = [R | t], ``dataparser_scale`` = s); everything written for users is in the input
data's frame and units (``to_input_frame``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Dict, Iterator, List, Literal, Optional, Sequence, Tuple

import numpy as np
import torch
from rich.markup import escape

from nerfstudio.utils.rich_utils import CONSOLE

from cues3d_ns import safe_io
from cues3d_ns.progress import progress_bar, track

VOTES_FILE = "semantic_votes.npz"


def load_pipeline(config_path: Path, test_mode: Literal["test", "val", "inference"] = "inference"):
    """Load a trained Cues3D run (``config.yml``) like ns-viewer / ns-render do. Returns (config, pipeline, step).

    The checkpoint is the one next to ``config.yml`` (``RUN/nerfstudio_models``) when it is there: nerfstudio's
    ``eval_setup`` reads ``output_dir/experiment/method/timestamp`` as recorded at training time (relative to
    the directory ns-train ran in), so a copied or moved run would be read from its old place while our
    commands (vote, query) write their results next to the config they were given.
    """
    from nerfstudio.utils.eval_utils import eval_setup

    run_dir = Path(config_path).parent
    recorded = {}

    def checkpoints_next_to_config(config):
        if (run_dir / config.relative_model_dir).is_dir():
            names = ("output_dir", "experiment_name", "method_name", "timestamp")
            recorded.update({n: getattr(config, n) for n in names})
            # get_base_dir() is f"{output_dir}/{experiment_name}/{method_name}/{timestamp}"; empty parts vanish
            config.output_dir, config.experiment_name, config.method_name, config.timestamp = run_dir, "", "", ""
            if config.load_step is None:  # a truncated latest checkpoint is skipped, not fatal (safe_io.py)
                latest = safe_io.latest_complete_checkpoint(
                    run_dir / config.relative_model_dir,
                    warn=lambda m: CONSOLE.print(f"[bold yellow]Warning:[/bold yellow] {escape(m)}", soft_wrap=True))
                if latest is not None:
                    config.load_step = safe_io.checkpoint_step(latest)
        return config

    config, pipeline, _, step = eval_setup(Path(config_path), test_mode=test_mode,
                                           update_config_callback=checkpoints_next_to_config)
    for name, value in recorded.items():  # the config as it was recorded, for anything that reads it later
        setattr(config, name, value)
    pipeline.eval()
    return config, pipeline, step


def run_dir_of(config_path: Path) -> Path:
    return Path(config_path).parent


def update_checkpoint(config, config_path: Path, step: int, pipeline_entries: Dict[str, torch.Tensor]) -> Path:
    """Put ``pipeline_entries`` into the checkpoint ``load_pipeline`` loaded (step ``step``), atomically.

    What our commands compute on a trained run (classes by ``cues3d vote``, instance features by ``cues3d query``)
    goes into its checkpoint so ns-viewer / ns-render see it; through ``safe_io.edit_checkpoint`` only, because
    nerfstudio keeps just this one checkpoint: a kill or a full disk mid-write must not take the run with it."""
    path = run_dir_of(config_path) / config.relative_model_dir / f"step-{step:09d}.ckpt"
    return safe_io.edit_checkpoint(path, {k: v.detach().cpu() for k, v in pipeline_entries.items()})


# ---------------------------------------------------------------------- frames
def split_dataset(pipeline, split: Literal["train", "test"]):
    """The dataset of a split: ``train`` = the training frames, ``test`` = nerfstudio's eval split (held out)."""
    dm = pipeline.datamanager
    if split == "train":
        return dm.train_dataset, dm.train_dataparser_outputs
    dataset = dm.eval_dataset
    return dataset, dataset._dataparser_outputs


@dataclass
class FrameRender:
    """Rendered labels of one frame (H, W arrays)."""

    index: int
    stem: str
    instance: np.ndarray  # int32 global instance ID (0 = none: low opacity)
    confidence: np.ndarray  # float32 probability of that instance
    depth: np.ndarray  # float32, model units along the ray
    accumulation: np.ndarray
    points: np.ndarray  # (H, W, 3) surface points in the model frame
    rgb: np.ndarray  # (H, W, 3) float32 rendered colour


def enable_render_cache(pipeline) -> None:
    """Keep rendered frames in memory so several commands in one process (``cues3d demo``) render each view
    once. Only for small scenes: a 640x480 frame holds ~12 MB of renders."""
    pipeline._cues3d_render_cache = {}


@torch.no_grad()
def render_frames(pipeline, split: Literal["train", "test"] = "test", min_accumulation: float = 0.5,
                  description: str = "Rendering") -> Iterator[FrameRender]:
    """Render instance labels, depth and colour for every frame of a split, one frame at a time, chunked.

    Training frames use the camera optimizer's refined poses (what the model was trained with); held-out frames
    use their given poses, as nerfstudio's own evaluation does.
    """
    cache = getattr(pipeline, "_cues3d_render_cache", None)
    if cache is not None:
        if split not in cache:
            cache[split] = list(_render_frames(pipeline, split, description))
        for fr in cache[split]:
            inst = fr.instance.copy()
            inst[fr.accumulation < min_accumulation] = 0
            yield FrameRender(fr.index, fr.stem, inst, fr.confidence, fr.depth, fr.accumulation, fr.points, fr.rgb)
        return
    for fr in _render_frames(pipeline, split, description):
        fr.instance[fr.accumulation < min_accumulation] = 0
        yield fr


def _render_frames(pipeline, split, description) -> Iterator[FrameRender]:
    model = pipeline.model
    dataset, outputs = split_dataset(pipeline, split)
    cameras = dataset.cameras
    stems = [Path(p).stem for p in outputs.image_filenames]
    with progress_bar() as progress:
        task = progress.add_task(f"{description} {split} frames", total=len(cameras))
        for i in range(len(cameras)):
            camera = model.refined_train_camera(cameras, i) if split == "train" else cameras[i : i + 1]
            out = model.render_depth_and_instances(camera)
            acc = out["accumulation"].numpy()
            inst = out["instance_id"].numpy().astype(np.int32)
            yield FrameRender(i, stems[i], inst, out["instance_confidence"].numpy(), out["depth"].numpy(), acc,
                              out["points"].numpy(), out["rgb"].numpy())
            progress.advance(task)


# ---------------------------------------------------------------------- frames of reference
def dataparser_frame(pipeline) -> Tuple[np.ndarray, float]:
    outputs = pipeline.datamanager.train_dataparser_outputs
    return outputs.dataparser_transform.cpu().numpy().astype(np.float64), float(outputs.dataparser_scale)


def to_input_frame(points_model: np.ndarray, transform: np.ndarray, scale: float) -> np.ndarray:
    """Model frame → the input data's frame and units: ``p = Rᵀ (p_model / s − t)``."""
    r, t = transform[:3, :3], transform[:3, 3]
    return (points_model.astype(np.float64) / scale - t) @ r


def to_model_frame(points: np.ndarray, transform: np.ndarray, scale: float) -> np.ndarray:
    """Input frame → model frame: ``p_model = s · (R p + t)``."""
    r, t = transform[:3, :3], transform[:3, 3]
    return scale * (points.astype(np.float64) @ r.T + t)


# ---------------------------------------------------------------------- point sets
def voxel_majority(points: np.ndarray, labels: np.ndarray, voxel_size: float, *extra: np.ndarray):
    """Voxel-downsample points, keeping per voxel the mean position, the majority label and mean extras."""
    keys = np.floor(points / voxel_size).astype(np.int64)
    _, vox = np.unique(keys, axis=0, return_inverse=True)
    vox = vox.ravel()
    nvox = int(vox.max()) + 1 if len(vox) else 0
    counts = np.bincount(vox, minlength=nvox).astype(np.float64)
    mean = np.stack([np.bincount(vox, weights=points[:, k], minlength=nvox) for k in range(3)], 1) / counts[:, None]
    lab_ids, lab_inv = np.unique(labels, return_inverse=True)
    pair = vox * len(lab_ids) + lab_inv.ravel()
    pc = np.bincount(pair, minlength=nvox * len(lab_ids)).reshape(nvox, len(lab_ids))
    majority = lab_ids[pc.argmax(1)]
    means = [np.stack([np.bincount(vox, weights=e.reshape(len(vox), -1)[:, k], minlength=nvox)
                       for k in range(e.reshape(len(vox), -1).shape[1])], 1) / counts[:, None] for e in extra]
    return mean, majority, means


def fused_surface_points(pipeline, voxel_size_m: float = 0.02, min_accumulation: float = 0.5) -> Dict[str, np.ndarray]:
    """The scene's own surface points from rendered depth of the training views, fused and voxel-downsampled.

    Returns model-frame ``points``, ``rgb`` (0..1), ``instance`` (majority per voxel), ``confidence``.
    """
    voxel = voxel_size_m * pipeline.scene_scale()
    chunks: List[Tuple[np.ndarray, ...]] = []
    for fr in render_frames(pipeline, "train", min_accumulation, description="Fusing"):
        keep = fr.accumulation >= min_accumulation
        # Downsample per frame already, so memory stays bounded for hundreds of 640x480 views.
        p, lab, (rgb, conf) = voxel_majority(fr.points[keep], fr.instance[keep], voxel, fr.rgb[keep],
                                             fr.confidence[keep][:, None])
        chunks.append((p, lab, rgb, conf[:, 0]))
    pts = np.concatenate([c[0] for c in chunks])
    lab = np.concatenate([c[1] for c in chunks])
    rgb = np.concatenate([c[2] for c in chunks])
    conf = np.concatenate([c[3] for c in chunks])
    pts, lab, (rgb, conf) = voxel_majority(pts, lab, voxel, rgb, conf[:, None])
    return {"points": pts, "rgb": np.clip(rgb, 0, 1), "instance": lab.astype(np.int32), "confidence": conf[:, 0]}


@torch.no_grad()
def project_labels(pipeline, points_model: np.ndarray, depth_tolerance_m: float = 0.05,
                   min_accumulation: float = 0.5) -> Dict[str, np.ndarray]:
    """Label given points (model frame) from the rendered labels of the training views (paper's 2D→3D protocol).

    Each training view votes for the label it renders at a point's pixel when the point is *visible* there: in
    front of the camera, inside the image, and within ``depth_tolerance_m`` of the rendered depth (an occluded
    point is farther than the rendered surface and takes no vote). A point gets its majority label; points no view
    sees get 0. Also returns per point the mean rendered confidence of its winning label.
    """
    tol = depth_tolerance_m * pipeline.scene_scale()
    num = len(points_model)
    u_max = pipeline.model.config.num_instances
    votes = np.zeros((num, u_max), dtype=np.uint16) if num * u_max <= 400_000_000 else None
    if votes is None:
        raise MemoryError("too many points to vote on at once; downsample the point cloud first")
    conf_sum = np.zeros((num, u_max), dtype=np.float32)
    cameras = pipeline.datamanager.train_dataset.cameras
    for fr in render_frames(pipeline, "train", min_accumulation, description="Projecting onto points"):
        cam = pipeline.model.refined_train_camera(cameras, fr.index)
        intrinsics = tuple(float(v) for v in (cam.fx[0], cam.fy[0], cam.cx[0], cam.cy[0]))
        idx, vi, ui = visible_pixels(points_model, cam.camera_to_worlds[0].cpu().numpy(), intrinsics, fr.depth, tol)
        lab = fr.instance[vi, ui]
        ok = lab > 0
        np.add.at(votes, (idx[ok], lab[ok]), 1)
        np.add.at(conf_sum, (idx[ok], lab[ok]), fr.confidence[vi, ui][ok])
    best = votes.argmax(1)
    nvotes = votes[np.arange(num), best].astype(np.float32)
    label = np.where(nvotes > 0, best, 0).astype(np.int32)
    conf = np.where(nvotes > 0, conf_sum[np.arange(num), best] / np.maximum(nvotes, 1), 0.0).astype(np.float32)
    return {"instance": label, "confidence": conf, "views": (votes > 0).sum(1).astype(np.int32)}


def visible_pixels(points: np.ndarray, c2w: np.ndarray, intrinsics: Tuple[float, float, float, float],
                   depth: np.ndarray, tolerance: float) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Which points a pinhole view sees, and at which pixel: (point index, row, column) arrays.

    ``c2w`` is nerfstudio's (3, 4) camera-to-world (OpenGL: x right, y up, looking along -z); ``depth`` the
    rendered distance along each pixel's unit ray. A point is seen when it is in front of the camera, inside the
    image and within ``tolerance`` of the rendered depth; a point behind the rendered surface is occluded.
    """
    fx, fy, cx, cy = intrinsics
    r, t = c2w[:3, :3].astype(np.float64), c2w[:3, 3].astype(np.float64)
    local = (points.astype(np.float64) - t) @ r
    z = -local[:, 2]
    front = z > 1e-6
    safe_z = np.where(front, z, 1.0)
    u = fx * local[:, 0] / safe_z + cx
    v = -fy * local[:, 1] / safe_z + cy
    h, w = depth.shape
    inside = front & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    idx = np.nonzero(inside)[0]
    ui, vi = u[idx].astype(np.int64), v[idx].astype(np.int64)
    dist = np.linalg.norm(local[idx], axis=1)
    seen = np.abs(dist - depth[vi, ui]) < tolerance
    return idx[seen], vi[seen], ui[seen]


def instance_scores(instance: np.ndarray, confidence: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Per instance a confidence in [0, 1]: the mean rendered probability over its points (AP needs real scores)."""
    ids = np.unique(instance[instance > 0])
    if len(ids) == 0:
        return ids, np.zeros(0, np.float32)
    sums = np.bincount(instance, weights=confidence, minlength=int(ids.max()) + 1)
    counts = np.bincount(instance, minlength=int(ids.max()) + 1)
    return ids, (sums[ids] / np.maximum(counts[ids], 1)).astype(np.float32)


# ---------------------------------------------------------------------- semantics
def vote_semantics(pipeline, semantics_dir: Optional[Path] = None, classes_file: Optional[Path] = None,
                   stuff_names: Optional[Sequence[str]] = None, rule: Optional[str] = None) -> Optional[Dict]:
    """Multi-view semantic voting (paper Sec. 3.5) over the training views; stores the result on the model.

    Uses the corrected maps M̃ of phase 3 and the user's 2D semantic maps (any open-vocabulary segmenter; per
    frame ``semantic_file_path`` or ``semantics/<stem>.png``) with ``classes.txt``. ``rule``: the per-view vote
    (``overlap`` / ``iou``; default: the run's ``--pipeline.vote-rule``, older runs: the paper's overlap). Returns
    None when the scene has no semantic maps (nothing to vote with).
    """
    from cues3d_ns import label_io, semantics

    dm = pipeline.datamanager
    data = Path(dm.config.dataparser.data)
    root = label_io.data_root(data)
    filenames = dm.train_dataparser_outputs.image_filenames
    if semantics_dir is not None:
        paths = [Path(semantics_dir) / f"{Path(p).stem}.png" for p in filenames]
    else:
        paths = label_io.resolve_label_paths(data, filenames, label_io.SEMANTIC_KEY, label_io.SEMANTIC_DIR)
    classes_file = Path(classes_file) if classes_file is not None else root / "classes.txt"
    if not any(p.is_file() for p in paths) or not classes_file.is_file():
        return None
    if int(pipeline.labels.phase) != 3:
        raise RuntimeError("semantic voting needs the corrected instance maps of phase 3; train past the phase switch")
    names = label_io.read_class_names(classes_file)
    instance_maps = pipeline.labels.all_maps()
    semantic_maps = []
    for path, m in zip(paths, instance_maps):
        sem = label_io.fit_to_camera(label_io.read_label_map(path, "semantic map"), *m.shape, path, "semantic map")
        if int(sem.max(initial=0)) >= len(names):
            raise label_io.LabelDataError(
                f"{path}: semantic map has class index {int(sem.max())} but {classes_file} lists only {len(names)} classes (0..{len(names) - 1})"
            )
        semantic_maps.append(sem)
    num_slots = pipeline.model.config.num_instances
    if rule is None:
        rule = getattr(pipeline.config, "vote_rule", "overlap")
    votes = semantics.voting_matrix(instance_maps, semantic_maps, num_instances=num_slots - 1, num_classes=len(names),
                                    rule=rule)
    inst_class = semantics.instance_classes(votes)
    inst_score = semantics.instance_class_confidence(votes)
    stuff = semantics.stuff_class_ids(names, stuff_names) if stuff_names is not None else semantics.stuff_class_ids(names)
    colors = semantics.semantic_palette(len(names))
    pipeline.model.semantics.set(inst_class, inst_score, names, colors, stuff)
    return {"votes": votes, "instance_class": inst_class, "instance_score": inst_score, "class_names": names,
            "stuff_ids": list(stuff), "rule": rule}


def vote_with_clip(pipeline, clip_model: str, clip_checkpoint: Path, classes_file: Optional[Path] = None,
                   stuff_names: Optional[Sequence[str]] = None, threshold: float = 0.7,
                   clip_config_file: Optional[Path] = None) -> Dict:
    """'Cues3D (CLIP)' (paper Tab. 4-6): each mask of M̃ in each training view is scored against the class prompts
    with CLIP; masks below ``threshold`` are dropped and the rest vote like semantic maps. Also stores the
    per-instance multi-view CLIP features for open-vocabulary queries."""
    from cues3d_ns import label_io, semantics
    from cues3d_ns.clip_features import clip_votes, extract_mask_features, instance_embeddings
    from cues3d_ns.query import load_clip_cached, training_images

    root = label_io.data_root(Path(pipeline.datamanager.config.dataparser.data))
    names = label_io.read_class_names(Path(classes_file) if classes_file else root / "classes.txt")
    clip = load_clip_cached(clip_model, clip_checkpoint, str(pipeline.model.device), clip_config_file)
    maps = pipeline.labels.all_maps()
    features = extract_mask_features(clip, training_images(pipeline), maps,
                                     progress=lambda views: track(views, "CLIP on the masks of each view", len(maps)))
    num = pipeline.model.config.num_instances - 1
    votes = clip_votes(None, maps, names, clip, num_instances=num, threshold=threshold, features=features)
    inst_class = semantics.instance_classes(votes)
    inst_score = semantics.instance_class_confidence(votes)
    stuff = semantics.stuff_class_ids(names, stuff_names) if stuff_names is not None else semantics.stuff_class_ids(names)
    pipeline.model.semantics.set(inst_class, inst_score, names, semantics.semantic_palette(len(names)), stuff)
    pipeline.model.semantics.instance_embeddings = torch.from_numpy(instance_embeddings(features, num))
    return {"votes": votes, "instance_class": inst_class, "instance_score": inst_score, "class_names": names,
            "stuff_ids": list(stuff)}


def save_vote_result(run_dir: Path, result: Dict) -> Path:
    """``RUN/semantic_votes.npz`` (V, classes, stuff) + a readable ``RUN/instance_classes.json``."""
    from cues3d_ns import semantics

    path = Path(run_dir) / VOTES_FILE
    semantics.save_votes(path, result["votes"], result["class_names"], result["stuff_ids"])
    names = result["class_names"]
    table = [{"instance": int(u), "class": names[int(c)], "class_id": int(c), "votes": int(result["votes"][u].sum()),
              "confidence": round(float(result["instance_score"][u]), 3)}
             for u, c in enumerate(result["instance_class"]) if u > 0 and result["votes"][u].sum() > 0]
    safe_io.write_json(Path(run_dir) / "instance_classes.json", table, indent=1)
    return path
