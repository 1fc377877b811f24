"""Where the rendered 3D protocol loses AP: the run's geometry or its labels (prints a table).

    python benchmarks/rendered_protocol.py --load-config RUN/config.yml [--gt SCENE/gt]

``cues3d eval --protocol rendered`` labels the GT points from the training views' rendered instance maps, a point
taking a view's vote where it lies within 5 cm of that view's *rendered* depth. This benchmark runs the same
projection (``cues3d_ns.core.geometry.LabelVotes``, the same refined training cameras, tolerance and scoring) with
either part swapped for the scene's ground truth:

- labels: the run's rendered instance IDs, or the GT instance maps of the training views (``gt/instance/``);
- depth: the run's rendered depth (pixels under ``--min-accumulation`` cast no vote, as in ``cues3d eval``), or
  the GT depth (``gt/depth/``, camera z in metres, turned into model units along each pixel's ray); with GT depth
  the run's labels are its argmax at every pixel (the low-opacity cut is the geometry's failure, not the labels').

The first row is the protocol itself (its AP equals ``cues3d eval``'s rendered row: the run's instances ranked by
the mean probability x the view support, as eval ranks them; GT labels score 1); GT labels + rendered depth is
the most the protocol can give with this geometry, run labels + GT depth what these labels would score with true
geometry. Needs a scene whose ``gt/`` has per-frame instance and depth maps of the training views, the depth
registered to the colour camera (``cues3d synth`` writes them); a separate depth camera (``gt/depth/intrinsics.json``,
as ScanNet's conversions have) is refused rather than compared pixel to pixel.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--load-config", type=Path, required=True, help="the run's config.yml")
    parser.add_argument("--gt", type=Path, default=None, help="the scene's gt/ folder (default: the run's --data/gt)")
    parser.add_argument("--depth-tolerance", type=float, default=0.05, help="visibility tolerance in metres")
    parser.add_argument("--min-accumulation", type=float, default=0.5,
                        help="rendered-depth rows: pixels with less opacity cast no vote")
    parser.add_argument("--per-object", action="store_true",
                        help="also, per GT thing, its best IoU with a predicted instance under each variant")
    args = parser.parse_args()

    import cv2

    from cues3d_ns.core.geometry import LabelVotes, camera_intrinsics, ray_length_per_z, to_model_frame
    from cues3d_ns.io import label_io, layout
    from cues3d_ns.io.ply import read_ply
    from cues3d_ns.runs.evaluate import (
        depth_file,
        protocol_rows,
        read_depth,
        read_gt_classes,
        read_gt_instance_names,
        require_registered_depth,
    )
    from cues3d_ns.runs.render import dataparser_frame, render_frames
    from cues3d_ns.runs.session import load_pipeline

    config, pipeline, step = load_pipeline(args.load_config, test_mode="test")
    gt = args.gt or Path(config.pipeline.datamanager.data) / "gt"
    require_registered_depth(gt, "this benchmark")
    v = read_ply(gt / layout.GT_POINTS_FILE)
    xyz = np.stack([v["x"], v["y"], v["z"]], 1).astype(np.float64)
    gt_labels = np.loadtxt(gt / layout.GT_POINT_LABELS_FILE, dtype=np.int64).reshape(-1)
    classes = read_gt_classes(gt)
    transform, scale = dataparser_frame(pipeline)
    points = to_model_frame(xyz, transform, scale)
    units = pipeline.scene_scale()  # model units per metre
    tol = args.depth_tolerance * units

    gt_ids = gt_labels[gt_labels > 0] % 1000
    num_labels = max(pipeline.model.config.num_instances, int(gt_ids.max(initial=0)) + 1)
    rows = {(lab, dep): LabelVotes(len(points), num_labels) for lab in ("run", "GT") for dep in ("rendered", "GT")}
    cameras = pipeline.datamanager.train_dataset.cameras
    for fr in render_frames(pipeline, "train", 0.0, description="Projecting (4 variants)"):
        h, w = fr.instance.shape
        gi_path = gt / layout.GT_INSTANCE_DIR / f"{fr.stem}.png"
        gt_inst = label_io.fit_to_camera(label_io.read_label_map(gi_path, "GT instance map"), h, w, gi_path)
        d_path = depth_file(gt, fr.stem)
        z = read_depth(d_path)
        if z.shape != (h, w):
            z = cv2.resize(z, (w, h), interpolation=cv2.INTER_NEAREST)
        cam = pipeline.model.refined_train_camera(cameras, fr.index)
        intrinsics = camera_intrinsics(cam)
        # GT z (metres) -> distance along the ray in model units; invalid depth (0) sees nothing
        gt_depth = np.where(z > 0, z * ray_length_per_z(h, w, intrinsics) * units, -1e9).astype(np.float32)
        surface = fr.accumulation >= args.min_accumulation
        c2w = cam.camera_to_worlds[0].cpu().numpy()
        labels = {"run": (fr.instance, fr.confidence), "GT": (gt_inst.astype(np.int64), np.ones((h, w), np.float32))}
        for (lab, dep), votes in rows.items():
            ids, conf = labels[lab]
            if dep == "rendered":
                votes.add_view(points, c2w, intrinsics, fr.depth, np.where(surface, ids, 0), conf, tol)
            else:
                votes.add_view(points, c2w, intrinsics, gt_depth, ids, conf, tol)

    print(f"step {step}, {len(points):,} GT points, {len(cameras)} training views, tolerance {args.depth_tolerance} m")
    print(f"{'labels':>7} | {'depth':>8} | points labelled | instances | {'AP':>5} | {'AP50':>5} | {'AP25':>5}")
    print("-" * 70)
    results = {key: votes.result() for key, votes in rows.items()}
    # the run's instances are ranked as cues3d eval ranks them (mean probability x view support); GT labels score 1
    support = {"run": pipeline.labels.view_support(num_labels), "GT": None}
    for (lab, dep), res in results.items():
        row = protocol_rows(gt_labels, "rendered", res["instance"], res["confidence"], res["instance"] > 0, classes,
                            None, None, False, {}, support=support[lab])["3d"]
        print(f"{lab:>7} | {dep:>8} | {row['points_labelled'] / len(points):15.1%} | {row['instances']:9d} | "
              f"{100 * row['ap']:5.1f} | {100 * row['ap50']:5.1f} | {100 * row['ap25']:5.1f}")
    if args.per_object:
        print_per_object(gt_labels, results, classes, read_gt_instance_names(gt))


def best_iou(gt_mask: np.ndarray, instance: np.ndarray) -> float:
    """IoU of ``gt_mask`` with the predicted instance (> 0) that overlaps it most."""
    inside = instance[gt_mask]
    inside = inside[inside > 0]
    if len(inside) == 0:
        return 0.0
    ids, counts = np.unique(inside, return_counts=True)
    sizes = np.bincount(instance[instance > 0], minlength=int(ids.max()) + 1)[ids]
    return float((counts / (gt_mask.sum() + sizes - counts)).max())


def print_per_object(gt_labels: np.ndarray, results: dict, classes: list, names: dict) -> None:
    """Per GT thing (smallest first): points and best IoU under each variant."""
    from cues3d_ns.runs.evaluate import thing_class_ids

    things = set(thing_class_ids(classes))
    ids = [int(g) for g in np.unique(gt_labels[gt_labels > 0]) if int(g) // 1000 in things]
    ids.sort(key=lambda g: int((gt_labels == g).sum()))
    keys = list(results)
    print()
    print(f"{'GT thing':>14} | points | " + " | ".join(f"{lab}+{dep}" for lab, dep in keys) + "  (best IoU, %)")
    for g in ids:
        mask = gt_labels == g
        cells = " | ".join(f"{100 * best_iou(mask, results[k]['instance']):{len(k[0]) + len(k[1]) + 1}.0f}"
                           for k in keys)
        print(f"{names.get(g % 1000, str(g)):>14} | {int(mask.sum()):6d} | {cells}")


if __name__ == "__main__":
    main()
