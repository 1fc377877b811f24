"""What phase 3 was told and what it learned, per GT thing of a finished run (prints a table).

    python benchmarks/phase3_targets.py --load-config RUN/config.yml [--gt SCENE/gt] [--max-pixels 5000]

Phase 3 trains the instance field on the corrected maps M̃ (``RUN/corrected_instances/``, written with
``--pipeline.save-corrected-maps True``; ``cues3d demo`` writes them). For every GT thing this benchmark counts, over
the training views, its pixels by their M̃ target and by the final render's instance ID:

- its *own* IDs: the M̃ IDs whose target pixels are mostly this thing (none: phase 2 gave it no instance of its own);
- the *other* ID: the M̃ ID other than its own that most of its remaining target pixels carry (a merged mask: the
  table's or the bed's instance on a cup or a book), named by the GT thing or stuff that ID is mostly;
- the pixels with no target (no mask there, or a mask phase 2 left unlabelled);
- the rendered pixels with an own ID and with the other ID, and the *recall*: the share of its own-ID target pixels
  rendered with that ID.

A small recall with a large "other" share is a thing that phase 2 kept and phase 3 gave to what it stands on (the
session-26 trace in the README). Things are listed smallest first; ``--max-pixels`` limits the table to things
under that many training-view pixels (0 = all things).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Dict, Iterable, List, Tuple

import numpy as np


def count_pairs(views: Iterable[Tuple[np.ndarray, np.ndarray, np.ndarray]], num_gt: int, num_ids: int):
    """Per (GT object, ID): target pixels, rendered pixels and target pixels rendered with that ID.

    Args:
        views: per training view (GT instance map, M̃ target map, rendered instance map), equal shapes.
        num_gt: one more than the largest GT object ID.
        num_ids: one more than the largest instance ID in targets and renders.
    """
    target = np.zeros((num_gt, num_ids), np.int64)
    rendered = np.zeros((num_gt, num_ids), np.int64)
    hit = np.zeros((num_gt, num_ids), np.int64)
    for gt, tgt, ren in views:
        g, t, r = (np.asarray(a, np.int64).ravel() for a in (gt, tgt, ren))
        np.add.at(target, (g, t), 1)
        np.add.at(rendered, (g, r), 1)
        same = t == r
        np.add.at(hit, (g[same], t[same]), 1)
    return target, rendered, hit


def target_rows(target: np.ndarray, rendered: np.ndarray, hit: np.ndarray, things: List[int],
                names: Dict[int, str], max_pixels: int = 0) -> List[Dict]:
    """One row per GT thing (smallest first) from :func:`count_pairs`'s counts (see the module docstring)."""
    owner = np.full(target.shape[1], -1, np.int64)  # each M̃ ID's GT object: the one most of its target pixels are
    used = target[:, 1:].sum(0) > 0
    owner[1:][used] = target[:, 1:].argmax(0)[used]
    rows = []
    for o in sorted(things, key=lambda o: (int(target[o].sum()), o)):
        pixels = int(target[o].sum())
        if pixels == 0 or (max_pixels and pixels >= max_pixels):
            continue
        own = [int(i) for i in np.flatnonzero(owner == o) if i > 0]
        others = target[o].copy()
        others[[0, *own]] = 0
        other = int(others.argmax()) if others.any() else 0
        own_target = int(target[o, own].sum())
        rows.append({
            "object": names.get(o, str(o)), "pixels": pixels, "own_ids": own, "target_own": own_target,
            "other_id": other, "other_owner": names.get(int(owner[other]), str(int(owner[other]))) if other else "",
            "target_other": int(target[o, other]) if other else 0, "target_none": int(target[o, 0]),
            "rendered_own": int(rendered[o, own].sum()), "rendered_other": int(rendered[o, other]) if other else 0,
            "recall": round(float(hit[o, own].sum()) / own_target, 3) if own_target else 0.0,
        })
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--load-config", type=Path, required=True, help="the run's config.yml")
    parser.add_argument("--gt", type=Path, default=None, help="the scene's gt/ folder (default: the run's --data/gt)")
    parser.add_argument("--max-pixels", type=int, default=0,
                        help="only things under this many training-view pixels (0 = all things)")
    args = parser.parse_args()

    import sys

    from cues3d_ns.io import label_io, layout
    from cues3d_ns.runs.evaluate import read_gt_classes, read_gt_instance_names, thing_class_ids
    from cues3d_ns.runs.render import render_frames
    from cues3d_ns.runs.session import load_pipeline

    run = args.load_config.parent
    maps_dir = run / layout.CORRECTED_MAPS_DIR
    if not any(maps_dir.glob("*.png")):
        sys.exit(f"{maps_dir}: no corrected maps (train with --pipeline.save-corrected-maps True)")
    config, pipeline, step = load_pipeline(args.load_config, test_mode="test")
    gt = args.gt or Path(config.pipeline.datamanager.data) / "gt"
    thing_classes = set(thing_class_ids(read_gt_classes(gt)))
    names = read_gt_instance_names(gt)

    views, thing_of = [], {}
    for fr in render_frames(pipeline, "train", 0.0, description="Rendering the training views"):
        h, w = fr.instance.shape
        gi_path = gt / layout.GT_INSTANCE_DIR / f"{fr.stem}.png"
        gs_path = gt / layout.GT_SEMANTIC_DIR / f"{fr.stem}.png"
        t_path = maps_dir / f"{fr.stem}.png"
        gi = label_io.fit_to_camera(label_io.read_label_map(gi_path, "GT instance map"), h, w, gi_path).astype(np.int64)
        gs = label_io.fit_to_camera(label_io.read_label_map(gs_path, "GT semantic map"), h, w, gs_path).astype(np.int64)
        tgt = label_io.fit_to_camera(label_io.read_label_map(t_path, "corrected map"), h, w, t_path).astype(np.int64)
        for o in np.unique(gi[gi > 0]):
            thing_of.setdefault(int(o), int(np.bincount(gs[gi == o]).argmax()) in thing_classes)
        views.append((gi, tgt, fr.instance.astype(np.int64)))
    num_gt = 1 + max(int(v[0].max(initial=0)) for v in views)
    num_ids = 1 + max(max(int(v[1].max(initial=0)), int(v[2].max(initial=0))) for v in views)
    counts = count_pairs(views, num_gt, num_ids)
    rows = target_rows(*counts, [o for o, thing in thing_of.items() if thing], names, args.max_pixels)

    print(f"step {step}, {len(views)} training views; pixels per GT thing, smallest first")
    print(f"{'GT thing':>14} | pixels | target: own / other (its owner) / none | rendered: own / other | recall")
    for r in rows:
        other = f"{r['target_other']} ({r['other_owner']})" if r["other_id"] else "0"
        print(f"{r['object']:>14} | {r['pixels']:6d} | {r['target_own']:6d} / {other:>20} / {r['target_none']:6d} | "
              f"{r['rendered_own']:6d} / {r['rendered_other']:6d} | {r['recall']:6.2f}")


if __name__ == "__main__":
    main()
