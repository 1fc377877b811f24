"""Phase-2 variants on one trained checkpoint: every training view rendered once, then each variant's 3D masks,
disambiguation and grouping scores (ARI/NMI against the scene's GT objects) on the same renders (prints a table).

    python benchmarks/phase2_variants.py --load-config RUN/config.yml [--gt-depth] [--gt GT] [--phase2-pixel-stride N]
        [--output variants.json] [--variants NAME_PART ...]

Phase 2 is deterministic given the renders, so each row equals what ``cues3d disambiguate --load-config
RUN/config.yml <the row's overrides>`` reports, without rendering the views once per variant. ``--gt-depth`` adds
every variant again with the 3D points back-projected from the scene's GT depth (``gt/depth/<stem>.png``, z in
millimetres, or ``.npy`` in metres) instead of the rendered depth: the ceiling of the grouping when the geometry is
perfect. It needs depth registered to the colour images, as ``cues3d synth`` writes; a separate depth camera
(``gt/depth/intrinsics.json``, ScanNet conversions) is refused before anything renders. The run's
checkpoint is the *latest* one in its folder: to score the phase-2 input of a finished run, point it at a copy of
the run holding only the checkpoint of the step before the switch.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

PAPER = dict(rejoin_within_groups=False, min_views_per_instance=1, mask_cluster_cell=0.0)
DEFAULT = dict(rejoin_within_groups=True, rejoin_min_matches=float("inf"), min_views_per_instance=2,
               unsupported_instances="drop", mask_cluster_cell=0.3)
# the whole of today's phase 2: DEFAULT's passes, then rejoin-same-class and unsupported-stuff (the "default + ..." rows)
TODAY = dict(DEFAULT, rejoin_same_class="stuff", unsupported_stuff="class")
VARIANTS = [
    ("paper: pairwise tree only", dict(PAPER)),
    ("tree + min-views 2", dict(PAPER, min_views_per_instance=2)),
    ("tree + rejoin", dict(PAPER, rejoin_within_groups=True, rejoin_min_matches=50)),
    ("tree + rejoin + min-views 2", dict(PAPER, rejoin_within_groups=True, rejoin_min_matches=50,
                                         min_views_per_instance=2)),
    ("+ dominant 3D clusters, rejoin with tau_n", dict(DEFAULT, rejoin_min_matches=50, unsupported_instances="join")),
    ("+ rejoin without tau_n", dict(DEFAULT, unsupported_instances="join")),
    ("default, min-views 3", dict(DEFAULT, min_views_per_instance=3)),
    ("default + depth gap <= tau_d", dict(DEFAULT, max_depth_gap=0.075)),
    ("default + depth gap <= 2 tau_d", dict(DEFAULT, max_depth_gap=0.15)),
    ("default + depth gap <= 2 tau_d, emptied masks kept", dict(DEFAULT, max_depth_gap=0.15, depth_gap_keeps_masks=True)),
    ("+ unsupported instances dropped", dict(DEFAULT)),
    ("default, tree tau_n 100", dict(DEFAULT, min_matches=100)),
    ("default, tree tau_n 200", dict(DEFAULT, min_matches=200)),
    ("default, tree without tau_n", dict(DEFAULT, min_matches=1 << 30)),
    ("+ rejoin same class: stuff", dict(DEFAULT, rejoin_same_class="stuff")),
    ("+ unsupported stuff to its class (default)", dict(TODAY)),
    ("default + separating views 2", dict(TODAY, separating_views=2)),
    ("default + separating views 3", dict(TODAY, separating_views=3)),
    ("default + separating views 5", dict(TODAY, separating_views=5)),
    ("default + separating views 10", dict(TODAY, separating_views=10)),
    ("default + separating views 20", dict(TODAY, separating_views=20)),
    ("default + separating views 2, rejoin votes", dict(TODAY, separating_views=2, views_vote="rejoin")),
    ("default + separating views 3, rejoin votes", dict(TODAY, separating_views=3, views_vote="rejoin")),
    ("default + separating views 1, tree votes", dict(TODAY, separating_views=1, views_vote="tree")),
    ("default + separating views 2, tree votes", dict(TODAY, separating_views=2, views_vote="tree")),
    ("default + separating views 3, tree votes", dict(TODAY, separating_views=3, views_vote="tree")),
    ("+ rejoin same class: all", dict(DEFAULT, rejoin_same_class="all")),
]
BASE = dict(min_matches=50, min_accumulation=0.5, max_depth_gap=0.0, depth_gap_keeps_masks=False, mask_erosion=0,
            phase2_downscale=1, skip_disambiguation=False,
            unsupported_instances="join", rejoin_same_class="off", separating_views=0, views_vote="off",
            unsupported_stuff="drop")


def gt_points(camera, gt: Path, stem: str, units_per_metre: float) -> np.ndarray:
    """(H, W, 3) points in the model frame from the GT z-depth (NaN where the GT has none).

    The depth must be registered to the colour image (``cues3d synth`` writes it so): ``main`` refuses a separate
    depth camera (``gt/depth/intrinsics.json``, as ScanNet conversions have) before anything renders."""
    from cues3d_ns.core.geometry import camera_intrinsics, ray_length_per_z
    from cues3d_ns.runs.evaluate import depth_file, read_depth

    path = depth_file(gt, stem)
    z = read_depth(path).astype(np.float64)
    h, w = int(camera.height), int(camera.width)
    if z.shape != (h, w):
        raise SystemExit(f"{path}: {z.shape[1]}x{z.shape[0]} depth for a {w}x{h} training view (--gt-depth compares "
                         "depth and colour pixel to pixel)")
    rays = camera.generate_rays(camera_indices=0, keep_shape=True)
    ray_per_z = ray_length_per_z(h, w, camera_intrinsics(camera))
    p = rays.origins.numpy() + rays.directions.numpy() * (z * ray_per_z * units_per_metre)[..., None]
    p[z <= 0] = np.nan
    return p.astype(np.float32)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--load-config", type=Path, required=True, help="the run's config.yml")
    parser.add_argument("--gt-depth", action="store_true", help="also every variant with GT-depth points")
    parser.add_argument("--gt", type=Path, default=None,
                        help="GT folder with instance/ and depth/ of the training views (default: the run's --data/gt)")
    parser.add_argument("--output", type=Path, default=None, help="also write the rows as JSON")
    parser.add_argument("--phase2-pixel-stride", type=int, default=None,
                        help="every variant with this stride (default: the run's config; runs saved before the "
                             "option existed read as 1, today's cues3d-tiny uses 2)")
    parser.add_argument("--save-dir", type=Path, default=None,
                        help="keep each variant's phase-2 files (summary, mask table, corrected maps) in DIR/<depth>_<n>")
    parser.add_argument("--variants", nargs="*", default=None,
                        help="only the variants whose name contains one of these strings (default: all)")
    args = parser.parse_args()
    variants = [v for v in VARIANTS if args.variants is None or any(k in v[0] for k in args.variants)]

    import torch

    from cues3d_ns.runs.session import load_pipeline

    config, pipeline, step = load_pipeline(args.load_config, test_mode="test")
    if args.phase2_pixel_stride is not None:
        pipeline.config.phase2_pixel_stride = args.phase2_pixel_stride
    maps, _ = pipeline.datamanager.read_instance_maps(max_ids=pipeline.model.config.num_instances - 1)
    scene = Path(config.pipeline.datamanager.data)
    gt = args.gt or scene / "gt"
    if args.gt is not None:
        pipeline.config.gt_instance_dir = args.gt / "instance"  # what run_phase2 scores the grouping against
    gt_dir = pipeline.config.gt_instance_dir or gt / "instance"
    if not Path(gt_dir).is_dir():
        raise SystemExit(f"{gt_dir}: no GT instance maps, nothing to score the grouping against")
    names = pipeline.datamanager.train_dataparser_outputs.image_filenames
    if args.gt_depth:
        from cues3d_ns.runs.evaluate import require_registered_depth

        require_registered_depth(gt, "--gt-depth")
    render = pipeline.model.render_depth_and_instances
    refine = pipeline.model.refined_train_camera
    cache, state = {}, {"gt": False, "view": None}

    def refined(cameras, index):  # phase 2 asks for each training view's refined camera, then renders it
        state["view"] = index
        return refine(cameras, index)

    def cached(camera, *a, **k):
        key = (state["view"], int(camera.width))
        if key not in cache:
            cache[key] = render(camera, *a, **k)
        out = dict(cache[key])
        if state["gt"]:
            out["points"] = torch.from_numpy(gt_points(camera, gt, Path(names[state["view"]]).stem,
                                                       pipeline.scene_scale()))
            out["accumulation"] = torch.ones_like(out["accumulation"])  # GT depth: every pixel is a surface
            out["expected_depth"] = out["depth"]
        return out

    pipeline.model.refined_train_camera = refined
    pipeline.model.render_depth_and_instances = cached
    rows = []
    scratch = tempfile.TemporaryDirectory()  # phase 2's files go here, never into the run
    for depth in ("rendered", "gt") if args.gt_depth else ("rendered",):
        state["gt"] = depth == "gt"
        for name, overrides in variants:
            for key, value in {**BASE, **overrides}.items():
                setattr(pipeline.config, key, value)
            t = time.time()
            out = Path(scratch.name) if args.save_dir is None else args.save_dir / f"{depth}_{VARIANTS.index((name, overrides))}"
            stats = pipeline.run_phase2(step=step, output_dir=out, apply=False, mask_maps=maps)
            g = stats.get("grouping")  # None when no mask kept a point (e.g. a barely trained run)
            nan = float("nan")
            rows.append(dict(depth=depth, variant=name, masks=stats["masks"],
                             masks_without_points=stats.get("masks_without_points", 0),
                             masks_unlabelled=stats.get("masks_unlabelled", 0),
                             groups=stats["groups"], instances=stats["instances_before_cap"],
                             ari_before=g["before"]["ari"] if g else nan, ari=g["after"]["ari"] if g else nan,
                             nmi=g["after"]["nmi"] if g else nan, gt_objects=g["after"]["num_true"] if g else 0,
                             merged_pairs=g["after"]["same_view_pairs"]["merged"] if g else 0,
                             split_pairs=g["after"]["same_view_pairs"]["split"] if g else 0,
                             seconds=round(time.time() - t, 1)))
    print(f"\nstep {step}, {len(cache)} views rendered once, phase-2 pixel stride "
          f"{pipeline.config.phase2_pixel_stride}; GT objects: {max(r['gt_objects'] for r in rows)}")
    # Same-view pairs (core.grouping_metrics.same_view_pairs): two objects in one instance / one object in two.
    print(f"{'depth':<9}| {'variant':<40}| masks | no points | unlabelled | groups -> instances | ARI before -> after | NMI  | "
          f"same-view pairs merged / split")
    for r in rows:
        print(f"{r['depth']:<9}| {r['variant']:<40}| {r['masks']:5d} | {r['masks_without_points']:9d} | {r['masks_unlabelled']:10d} | "
              f"{r['groups']:6d} -> {r['instances']:9d} | {100 * r['ari_before']:10.1f} -> {100 * r['ari']:5.1f} | "
              f"{100 * r['nmi']:.1f} | {r['merged_pairs']:6d} / {r['split_pairs']}")
    if args.output:
        args.output.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
