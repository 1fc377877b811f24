"""How far the camera optimizer moved a run's training poses (prints a table).

    python benchmarks/pose_drift.py --load-config RUN/config.yml

Nerfacto's camera optimizer (``SO3xR3``, on in both presets) learns a pose correction per training camera; the
training rays, phase 2's renders and the rendered 3D protocol use the corrected poses, but ``ns-eval`` renders
the held-out views at the poses they were given (nerfstudio does not optimize eval cameras: nerfstudio issue
#2469). A field fitted to training poses that drifted is misregistered on every held-out view, and its held-out
PSNR drops along every edge of every class, whatever the field's colour is worth; ``benchmarks/depth_error.py``
also renders the training views at their given poses. On a generated scene the poses are exact, so every degree
here is drift; on a real capture part of it is a correction. Read it beside any held-out PSNR comparison: a
setting that moves the poses more is scored down for it (README, "The colour cost of a forced-opaque start").

Rows: the rotation angle (degrees, and times the focal length: roughly how far the image centre moves, in pixels,
for a rotation about an axis across the view), the translation (centimetres), the part common to all cameras (the
mean correction: a drift of the whole rig, which the field can follow) and what is left per camera.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Dict

import numpy as np


def drift_summary(adjustment: np.ndarray, focal_px: float, metres_per_unit: float) -> Dict[str, np.ndarray]:
    """Per-camera drift of a camera optimizer's ``pose_adjustment`` (N x 6: translation, then so(3) axis-angle).

    Returns per-camera arrays ``rotation_deg``, ``rotation_px`` (angle x focal length), ``translation_cm``, and the
    common part / per-camera residual of the rotation (``common_rotation_deg``: the mean axis-angle's angle, one
    value; ``residual_rotation_deg``: each camera's angle after subtracting that mean).
    """
    adjustment = np.asarray(adjustment, dtype=np.float64)
    if adjustment.ndim != 2 or adjustment.shape[1] != 6:
        raise ValueError(f"pose adjustment must be N x 6 (translation, axis-angle), got {adjustment.shape}")
    translation, rotation = adjustment[:, :3], adjustment[:, 3:]
    angle = np.linalg.norm(rotation, axis=1)
    common = rotation.mean(axis=0)
    return {
        "rotation_deg": np.degrees(angle),
        "rotation_px": angle * focal_px,
        "translation_cm": np.linalg.norm(translation, axis=1) * metres_per_unit * 100.0,
        "common_rotation_deg": np.degrees(np.linalg.norm(common)),
        "residual_rotation_deg": np.degrees(np.linalg.norm(rotation - common, axis=1)),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--load-config", type=Path, required=True, help="the run's config.yml")
    args = parser.parse_args()

    from cues3d_ns.runs.session import load_pipeline

    config, pipeline, step = load_pipeline(args.load_config, test_mode="inference")
    optimizer = pipeline.model.camera_optimizer
    mode = optimizer.config.mode
    if mode == "off":
        print(f"{args.load_config}: camera optimizer off - the training poses are the given ones")
        return
    cameras = pipeline.datamanager.train_dataset.cameras
    stats = drift_summary(optimizer.pose_adjustment.detach().cpu().numpy(), float(cameras.fx.mean()),
                          1.0 / pipeline.scene_scale())
    print(f"camera optimizer {mode}, step {step}, {len(stats['rotation_deg'])} training cameras, "
          f"focal {float(cameras.fx.mean()):.1f} px")
    print(f"{'':>36} | {'mean':>7} | {'median':>7} | {'90th pct':>8} | {'max':>7}")
    print("-" * 79)
    for name, key in (("rotation (deg)", "rotation_deg"), ("rotation x focal (px)", "rotation_px"),
                      ("translation (cm)", "translation_cm"), ("rotation less the common part (deg)",
                                                               "residual_rotation_deg")):
        v = stats[key]
        print(f"{name:>36} | {v.mean():7.3f} | {np.median(v):7.3f} | {np.quantile(v, 0.9):8.3f} | {v.max():7.3f}")
    print(f"{'common rotation (deg)':>36} | {float(stats['common_rotation_deg']):7.3f}")


if __name__ == "__main__":
    main()
