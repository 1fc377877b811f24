"""Rendering a trained run: per-frame label renders, fused labelled point clouds, projection onto given points.

Thin nerfstudio glue around the pure pieces (``cues3d_ns.core.geometry``, ``semantics``, ``palette``); everything
returned is numpy on the CPU, in the model frame (``cues3d_ns.core.geometry.to_input_frame`` gives the input data's
frame). Every function that renders takes an optional ``cache`` (``RunSession.render_cache``): one dict per session
in which each split is rendered once.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Dict, Iterator, List, Literal, Optional, Tuple

import numpy as np
import torch

from cues3d_ns.core.geometry import LabelVotes, camera_intrinsics, voxel_majority
from cues3d_ns.io.progress import progress_bar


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


@torch.no_grad()
def render_frames(pipeline, split: Literal["train", "test"] = "test", min_accumulation: float = 0.5,
                  description: str = "Rendering", cache: Optional[Dict] = None) -> Iterator[FrameRender]:
    """Render instance labels, depth and colour for every frame of a split, one frame at a time, chunked.

    Training frames use the camera optimizer's refined poses (what the model was trained with); held-out frames
    use their given poses, as nerfstudio's own evaluation does.

    Args:
        pipeline: The trained pipeline.
        split: ``train`` or ``test`` (held out).
        min_accumulation: Pixels with less rendered opacity get instance 0.
        description: Progress bar text.
        cache: A session's render cache (a dict, filled here): each split is rendered once per cache.
    """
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


def dataparser_frame(pipeline) -> Tuple[np.ndarray, float]:
    outputs = pipeline.datamanager.train_dataparser_outputs
    return outputs.dataparser_transform.cpu().numpy().astype(np.float64), float(outputs.dataparser_scale)


def fused_surface_points(pipeline, voxel_size_m: float = 0.02, min_accumulation: float = 0.5,
                         cache: Optional[Dict] = None) -> Dict[str, np.ndarray]:
    """The scene's own surface points from rendered depth of the training views, fused and voxel-downsampled.

    Args:
        pipeline: the trained pipeline.
        voxel_size_m: voxel edge in metres (converted to model units with the scene scale).
        min_accumulation: pixels with less rendered opacity give no point.
        cache: a session's render cache (see :func:`render_frames`).

    Returns:
        Model-frame ``points``, ``rgb`` (0..1), ``instance`` (majority per voxel), ``confidence``.
    """
    voxel = voxel_size_m * pipeline.scene_scale()
    chunks: List[Tuple[np.ndarray, ...]] = []
    for fr in render_frames(pipeline, "train", min_accumulation, description="Fusing", cache=cache):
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
                   min_accumulation: float = 0.5, cache: Optional[Dict] = None) -> Dict[str, np.ndarray]:
    """Label given points (model frame) from the rendered labels of the training views (paper's 2D→3D protocol).

    Each training view votes for the label it renders at a point's pixel when the point is *visible* there: in
    front of the camera, inside the image, and within ``depth_tolerance_m`` of the rendered depth (an occluded
    point is farther than the rendered surface and takes no vote). A point gets its majority label; points no view
    sees get 0.

    Args:
        pipeline: the trained pipeline.
        points_model: (N, 3) points in the model frame.
        depth_tolerance_m: visibility tolerance in metres (converted to model units with the scene scale).
        min_accumulation: pixels with less rendered opacity render instance 0, which casts no vote.
        cache: a session's render cache (see :func:`render_frames`).

    Returns:
        Per point ``instance`` (majority label), ``confidence`` (mean rendered confidence of its winning label) and
        ``views`` (how many views voted for it).

    Raises:
        MemoryError: points × instance slots exceed the vote table's limit (downsample the points first).
    """
    tol = depth_tolerance_m * pipeline.scene_scale()
    votes = LabelVotes(len(points_model), pipeline.model.config.num_instances)
    cameras = pipeline.datamanager.train_dataset.cameras
    for fr in render_frames(pipeline, "train", min_accumulation, description="Projecting onto points", cache=cache):
        cam = pipeline.model.refined_train_camera(cameras, fr.index)
        votes.add_view(points_model, cam.camera_to_worlds[0].cpu().numpy(), camera_intrinsics(cam), fr.depth,
                       fr.instance, fr.confidence, tol)
    return votes.result()


def training_images(pipeline):
    """The training views as (H, W, 3) uint8 RGB at the cameras' resolution, loaded one at a time."""
    import cv2

    dataset = pipeline.datamanager.train_dataset
    cams = dataset.cameras
    for i in range(len(dataset)):
        image = dataset.get_numpy_image(i)[..., :3]
        h, w = int(cams.height[i]), int(cams.width[i])
        if image.shape[:2] != (h, w):
            image = cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA)
        yield image
