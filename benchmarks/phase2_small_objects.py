"""What phase 2 did with the masks of each small GT thing of a finished run (prints a table; issue 17).

    python benchmarks/phase2_small_objects.py --run RUN --scene SCENE [--max-area 500] [--output small.json]

Every 2D mask of ``RUN/phase2_masks.npz`` is assigned the GT object most of its pixels cover (``SCENE/gt/instance``);
for each GT thing whose mean pixel area over the training views that see it is under ``--max-area``, the table gives
its masks, the rendered groups (M̂) and the final instance IDs (M̃) they fell into, the share of its masks in its
main final ID, and the *owner share*: the fraction of that main ID's masks that are this object. An owner share
well under 1 means phase 2 (or phase 1's rendered group) put the thing into a neighbour's instance; a main share
under 1 means it was split. The masks are the run's own (``SCENE/instances`` renumbered as training reads them), so
nothing is rendered: it runs in seconds on the saved files.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Dict, List

import numpy as np

from cues3d_ns.core.mask_extraction import majority_rendered_ids
from cues3d_ns.io import layout
from cues3d_ns.io.label_io import compact_instance_ids, read_label_map


def small_object_rows(run: Path, scene: Path, max_area: float, max_ids: int = 199) -> List[Dict]:
    """One row per GT thing under ``max_area`` mean training-view pixels (see the module docstring).

    Args:
        run: the run folder (``phase2_masks.npz`` and ``corrected_instances/``, whose stems name the training views
            in the order of the npz's frame indices).
        scene: the scene folder (``instances/``, ``gt/instance/``, ``gt/semantic/``, ``gt/classes.json``, optional
            ``gt/instances.json`` for names).
        max_area: the mean pixel area under which a GT thing counts as small.
        max_ids: masks kept per image when the run read them (the model's U − 1).
    """
    z = np.load(run / layout.PHASE2_MASKS_FILE)
    stems = sorted(p.stem for p in (run / layout.CORRECTED_MAPS_DIR).glob("*.png"))
    if not stems:
        sys.exit(f"{run / layout.CORRECTED_MAPS_DIR}: no corrected maps (train with --pipeline.save-corrected-maps True)")
    gt_dir = scene / layout.GT_DIR
    classes = json.loads((gt_dir / layout.GT_CLASSES_FILE).read_text())
    stuff = {int(c["id"]) for c in classes if c.get("stuff")}
    names_file = gt_dir / layout.GT_INSTANCES_FILE
    names = {int(o["id"]): o["name"] for o in json.loads(names_file.read_text())} if names_file.is_file() else {}

    frame, mask_id = z["frame"].astype(np.int64), z["mask_id"].astype(np.int64)
    owner = np.full(len(frame), -1, dtype=np.int64)
    area: Dict[int, List[int]] = {}
    obj_class: Dict[int, int] = {}
    for f in np.unique(frame):
        masks = compact_instance_ids(read_label_map(scene / layout.INSTANCE_DIR / f"{stems[f]}.png"), max_ids)[0]
        gt = read_label_map(gt_dir / layout.GT_INSTANCE_DIR / f"{stems[f]}.png", "GT instance map").astype(np.int64)
        sem = read_label_map(gt_dir / layout.GT_SEMANTIC_DIR / f"{stems[f]}.png", "GT semantic map").astype(np.int64)
        for o, n in zip(*np.unique(gt[gt > 0], return_counts=True)):
            area.setdefault(int(o), []).append(int(n))
            obj_class.setdefault(int(o), int(np.bincount(sem[gt == o]).argmax()))
        # each mask's GT object: the one most of its pixels cover (0 = unannotated counts; ties → smaller ID)
        here = np.flatnonzero(frame == f)
        owner[here] = majority_rendered_ids(masks, gt, empty=-1)[mask_id[here]]
    rows = []
    for o in sorted(area):
        mean_area = float(np.mean(area[o]))
        if obj_class[o] in stuff or mean_area >= max_area:
            continue
        sel = owner == o
        row = {"object": names.get(o, f"object {o}"), "id": o, "mean_area": round(mean_area, 1), "masks": int(sel.sum())}
        labelled = sel & (z["new_id"] > 0)  # ID 0: phase 2 left the mask without a label (too few views)
        row["unlabelled"] = int(sel.sum() - labelled.sum())
        if labelled.any():
            ids, counts = np.unique(z["new_id"][labelled], return_counts=True)
            main = ids[counts.argmax()]
            row.update(groups=int(len(np.unique(z["group_id"][sel]))), final_ids=int(len(ids)),
                       main_share=round(float(counts.max() / sel.sum()), 3),
                       owner_share=round(float((owner[z["new_id"] == main] == o).mean()), 3))
        rows.append(row)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", type=Path, required=True, help="the run folder")
    ap.add_argument("--scene", type=Path, required=True, help="the scene folder the run was trained on")
    ap.add_argument("--max-area", type=float, default=500.0, help="small = mean training-view area under this (px)")
    ap.add_argument("--output", type=Path, default=None, help="also write the rows as JSON")
    args = ap.parse_args()
    rows = small_object_rows(args.run, args.scene, args.max_area)
    print("| GT thing | mean px | masks | rendered groups | final IDs | main-ID share | owner share |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['object']} | {r['mean_area']} | {r['masks']} | {r.get('groups', '—')} | {r.get('final_ids', '—')} | "
              f"{r.get('main_share', '—')} | {r.get('owner_share', '—')} |")
    owned = [r for r in rows if r.get("owner_share", 0) >= 0.5]
    print(f"{len(owned)} of {len(rows)} small things own their main instance (owner share >= 0.5)")
    if args.output:
        args.output.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
