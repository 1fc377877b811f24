"""Rendered depth of a trained run against the scene's GT depth maps, per training view (prints a table).

    python benchmarks/depth_error.py --load-config RUN/config.yml [--views 0 25 50 | --every 5] [--per-class]

Phase 2 back-projects masks with the rendered depth, so its error bounds what the 3D grouping can do. Needs
``<scene>/gt/depth/<image stem>.png`` (z-depth in millimetres, as ``cues3d synth`` writes). Depths are compared
as camera z in metres: nerfstudio renders distance along the unit ray, divided here by the ray's length per unit
z, and the model's units are converted with the dataparser scale (``Cues3DPipeline.scene_scale``).
The last row pools every valid pixel of the listed views. Compare settings on the pooled row of ``--every 5`` (16
of the demo's 80 training views) and over several ``--machine.seed``: on the tabletop room two seeds of the same
settings differ by 14-40 points on views 0 / 25 / 50 and by 26 points pooled (README, "Geometry").
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np
import torch


def _error_columns(err: np.ndarray) -> str:
    """The table's error columns (median, < 5 cm, < 10 cm, 90th percentile) of absolute errors in metres."""
    return (f"{np.median(err):18.2f} | {(err < 0.05).mean():5.0%} | {(err < 0.10).mean():6.0%} | "
            f"{np.quantile(err, 0.9):20.2f}")


def _class_line(name, share: float, err: np.ndarray, tail: str) -> str:
    return (f"{'':>4}{name:>8} | {share:5.0%} of the pixels | median |error| {np.median(err):6.2f} m | "
            f"<10 cm {(err < 0.10).mean():4.0%} | {tail}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--load-config", type=Path, required=True, help="the run's config.yml")
    parser.add_argument("--scene", type=Path, default=None, help="scene folder (default: the run's --data)")
    parser.add_argument("--views", type=int, nargs="+", default=[0, 25, 50], help="training-view indices")
    parser.add_argument("--every", type=int, default=0, help="use every N-th training view instead of --views")
    parser.add_argument("--per-class", action="store_true",
                        help="also one line per GT class of each view (needs <scene>/gt/semantic and gt/classes.json)")
    args = parser.parse_args()

    from cues3d_ns.core.geometry import camera_intrinsics, ray_length_per_z
    from cues3d_ns.runs.session import load_pipeline

    config, pipeline, _ = load_pipeline(args.load_config, test_mode="test")
    scene = args.scene or Path(config.pipeline.datamanager.data)
    dataset = pipeline.datamanager.train_dataset
    names = dataset._dataparser_outputs.image_filenames
    metres = 1.0 / pipeline.scene_scale()
    class_names = {}
    if args.per_class:
        import json

        class_names = {int(c["id"]): c["name"] for c in json.loads((scene / "gt" / "classes.json").read_text())}
    print(f"{'view':>12} | GT median z (m) | rendered median z (m) | median |error| (m) | <5 cm | <10 cm | "
          f"90th pct |error| (m) | accumulation")
    print("-" * 131)
    views = range(0, len(names), args.every) if args.every > 0 else args.views
    pooled_err, pooled_acc, pooled_class = [], [], {}
    for i in views:
        stem = Path(names[i]).stem
        gt_path = scene / "gt" / "depth" / f"{stem}.png"
        gt = cv2.imread(str(gt_path), cv2.IMREAD_UNCHANGED)
        if gt is None:
            raise SystemExit(f"{gt_path}: missing (this benchmark needs GT depth maps)")
        gt = gt.astype(np.float64) / 1000.0
        camera = dataset.cameras[i : i + 1]
        with torch.no_grad():
            out = pipeline.model.get_outputs_for_camera(camera)
        h, w = gt.shape
        z = out["depth"][..., 0].cpu().numpy() * metres / ray_length_per_z(h, w, camera_intrinsics(camera))
        valid = gt > 0
        signed = (z - gt)[valid]
        err = np.abs(signed)
        acc = float(out["accumulation"].mean())
        pooled_err.append(err)
        pooled_acc.append(out["accumulation"].reshape(-1).cpu().numpy())
        print(f"{stem:>12} | {np.median(gt[valid]):15.2f} | {np.median(z[valid]):21.2f} | {_error_columns(err)} | "
              f"{acc:12.2f}")
        if args.per_class:
            sem = cv2.imread(str(scene / "gt" / "semantic" / f"{stem}.png"), cv2.IMREAD_UNCHANGED)[valid]
            for c in np.unique(sem):
                here = sem == c
                pooled_class.setdefault(int(c), []).append(err[here])
                print(_class_line(class_names.get(int(c), c), here.mean(), err[here],
                                  f"signed median {np.median(signed[here]):+6.2f} m"))

    err = np.concatenate(pooled_err)
    print("-" * 131)
    print(f"{'all pixels':>12} | {'':15} | {'':21} | {_error_columns(err)} | {np.concatenate(pooled_acc).mean():12.2f}")
    for c, parts in sorted(pooled_class.items()):
        e = np.concatenate(parts)
        print(_class_line(class_names.get(c, c), len(e) / len(err), e, f"{len(parts)} views"))


if __name__ == "__main__":
    main()
