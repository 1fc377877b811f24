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


def add_pairs(counts: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """``counts`` with one added per (row, column) pair, grown to the largest row seen (columns are fixed)."""
    rows, cols = np.asarray(rows, np.int64).ravel(), np.asarray(cols, np.int64).ravel()
    height = max(len(counts), int(rows.max(initial=-1)) + 1)
    if height > len(counts):
        counts = np.concatenate([counts, np.zeros((height - len(counts), counts.shape[1]), counts.dtype)])
    np.add.at(counts, (rows, cols), 1)
    return counts


def count_pairs(views: Iterable[Tuple[np.ndarray, np.ndarray, np.ndarray]], num_ids: int):
    """Per (GT object, ID): target pixels, rendered pixels and target pixels rendered with that ID.

    The views are consumed one at a time (a generator keeps one view's maps in memory, not the run's).

    Args:
        views: per training view (GT instance map, M̃ target map, rendered instance map), equal shapes.
        num_ids: one more than the largest instance ID in targets and renders (the model's U).
    """
    target, rendered, hit = (np.zeros((0, num_ids), np.int64) for _ in range(3))
    for gt, tgt, ren in views:
        g, t, r = (np.asarray(a, np.int64).ravel() for a in (gt, tgt, ren))
        target = add_pairs(target, g, t)
        rendered = add_pairs(rendered, g, r)
        same = t == r
        hit = add_pairs(hit, g[same], t[same])
    rows = max(len(target), len(rendered), len(hit))
    return tuple(np.pad(a, ((0, rows - len(a)), (0, 0))) for a in (target, rendered, hit))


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
    classes = read_gt_classes(gt)
    thing_classes = set(thing_class_ids(classes))
    names = read_gt_instance_names(gt)

    num_ids = pipeline.model.config.num_instances
    semantic = np.zeros((0, 1 + max(int(c["id"]) for c in classes)), np.int64)  # GT object x GT class: pixels

    def views():
        nonlocal semantic
        for fr in render_frames(pipeline, "train", 0.0, description="Rendering the training views"):
            h, w = fr.instance.shape
            maps, paths = {}, {}
            for key, folder, what in (("gt", gt / layout.GT_INSTANCE_DIR, "GT instance map"),
                                      ("sem", gt / layout.GT_SEMANTIC_DIR, "GT semantic map"),
                                      ("target", maps_dir, "corrected map")):
                paths[key] = path = folder / f"{fr.stem}.png"
                maps[key] = label_io.fit_to_camera(label_io.read_label_map(path, what), h, w, path).astype(np.int64)
            if maps["sem"].max(initial=0) >= semantic.shape[1]:  # a named error, not an IndexError in add_pairs
                sys.exit(f"{paths['sem']}: GT class {int(maps['sem'].max())} is not in {gt / layout.GT_CLASSES_FILE}")
            semantic = add_pairs(semantic, maps["gt"], maps["sem"])
            yield maps["gt"], maps["target"], fr.instance

    counts = count_pairs(views(), num_ids)
    # a GT object is a thing when its majority class over all its pixels is one (ties: the smaller class)
    things = [o for o in range(1, len(semantic)) if semantic[o].any() and int(semantic[o].argmax()) in thing_classes]
    rows = target_rows(*counts, things, names, args.max_pixels)

    print(f"step {step}, {len(pipeline.datamanager.train_dataset)} training views; pixels per GT thing, smallest first")
    print(f"{'GT thing':>14} | pixels | target: own / other (its owner) / none | rendered: own / other | recall")
    for r in rows:
        other = f"{r['target_other']} ({r['other_owner']})" if r["other_id"] else "0"
        print(f"{r['object']:>14} | {r['pixels']:6d} | {r['target_own']:6d} / {other:>20} / {r['target_none']:6d} | "
              f"{r['rendered_own']:6d} / {r['rendered_other']:6d} | {r['recall']:6.2f}")


if __name__ == "__main__":
    main()
