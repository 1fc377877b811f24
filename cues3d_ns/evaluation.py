"""``cues3d eval``: the paper's metrics on a trained run (glue around ``cues3d_ns.metrics``).

2D (test split, paper Tab. 5/6): PQ^scene, mIoU, mAcc of the rendered panoptic/semantic maps against GT maps.
3D (paper Tab. 4): class-agnostic AP / AP50 / AP25 (ScanNet benchmark rules) of the run's labels projected onto
the GT point cloud with a depth-visibility test, as the paper scores image-only methods; 3D mIoU/mAcc too.
Grouping (paper Tab. 7): ARI / NMI of the phase-2 mask grouping before and after disambiguation (from the run's
``phase2_summary.json``, computed at the switch when GT instance maps of the training views exist).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Dict, List

import numpy as np
from rich.table import Table

from nerfstudio.utils.rich_utils import CONSOLE

from cues3d_ns import label_io, metrics


def read_gt_classes(gt: Path) -> List[Dict]:
    path = gt / "classes.json"
    if not path.is_file():
        raise label_io.LabelDataError(f"{path}: GT class list is missing (list of {{id, name, stuff}})")
    return json.loads(path.read_text())


def evaluate_run(cmd, pipeline=None) -> Dict:
    from cues3d_ns.export import read_ply
    from cues3d_ns.inference import (dataparser_frame, instance_scores, load_pipeline, project_labels, render_frames,
                                     run_dir_of, to_model_frame)

    gt = Path(cmd.gt)
    classes = read_gt_classes(gt)
    num_classes = max(c["id"] for c in classes) + 1
    stuff_ids = {c["id"] for c in classes if c.get("stuff")}
    thing_ids = {c["id"] for c in classes if c["id"] != 0 and not c.get("stuff")}
    if pipeline is None:
        _, pipeline, step = load_pipeline(cmd.load_config, test_mode="test")
    else:
        step = int(pipeline.model.step) if hasattr(pipeline.model, "step") else -1
    sem_state = pipeline.model.semantics
    inst_class = sem_state.instance_class.cpu().numpy() if sem_state.has_classes else None
    results: Dict = {"step": step, "config": str(cmd.load_config), "gt": str(gt)}

    # ------------------------------------------------------------------ 2D on the test split
    pred_sem, pred_inst, gt_sem, gt_inst = [], [], [], []
    test_stems = [Path(p).stem for p in pipeline.datamanager.eval_dataset._dataparser_outputs.image_filenames]
    has_2d = (gt / "instance").is_dir() and all((gt / "instance" / f"{s}.png").is_file() for s in test_stems)
    for fr in (render_frames(pipeline, "test", cmd.min_accumulation, description="Evaluating") if has_2d else []):
        gi_path, gs_path = gt / "instance" / f"{fr.stem}.png", gt / "semantic" / f"{fr.stem}.png"
        h, w = fr.instance.shape
        gt_inst.append(label_io.fit_to_camera(label_io.read_label_map(gi_path, "GT instance map"), h, w, gi_path))
        gt_sem.append(label_io.fit_to_camera(label_io.read_label_map(gs_path, "GT semantic map"), h, w, gs_path))
        pred_inst.append(fr.instance)
        pred_sem.append(inst_class[fr.instance] if inst_class is not None else np.zeros_like(fr.instance))
    if not has_2d:
        results["2d"] = {"note": f"no GT 2D maps for the test frames in {gt / 'instance'}; 2D metrics skipped"}
    elif inst_class is not None:
        pq = metrics.panoptic_quality_scene(pred_sem, pred_inst, gt_sem, gt_inst, thing_classes=thing_ids)
        conf = sum(metrics.confusion_matrix(p.ravel(), g.ravel(), num_classes) for p, g in zip(pred_sem, gt_sem))
        results["2d"] = {"frames": len(pred_inst), **{k: pq[k] for k in ("pq", "sq", "rq", "pq_things", "pq_stuff") if k in pq},
                         **{k: v for k, v in metrics.semantic_scores(conf).items() if k in ("miou", "macc")}}
    else:
        results["2d"] = {"frames": len(pred_inst), "note": "no semantic votes in this run: PQ/mIoU need classes"}

    # The user's own 2D semantic maps of the same held-out frames, scored the same way: what multi-view voting
    # must beat (paper: voting across views avoids single-view inconsistency).
    if has_2d:
        data = Path(pipeline.datamanager.config.dataparser.data)
        sem_paths = label_io.resolve_label_paths(data, pipeline.datamanager.eval_dataset._dataparser_outputs.image_filenames,
                                                 label_io.SEMANTIC_KEY, label_io.SEMANTIC_DIR)
        if all(p.is_file() for p in sem_paths):
            conf_in = sum(metrics.confusion_matrix(
                label_io.fit_to_camera(label_io.read_label_map(p, "semantic map"), *g.shape, p).ravel().astype(np.int64),
                g.ravel().astype(np.int64), num_classes) for p, g in zip(sem_paths, gt_sem))
            results["2d_input_semantics"] = {k: v for k, v in metrics.semantic_scores(conf_in).items() if k in ("miou", "macc")}

    # ------------------------------------------------------------------ 3D on the GT point cloud
    points = cmd.points or gt / "points.ply"
    labels_path = cmd.gt_labels or gt / "points_labels.txt"
    if Path(points).is_file() and Path(labels_path).is_file():
        v = read_ply(points)
        xyz = np.stack([v["x"], v["y"], v["z"]], 1)
        gt_labels = np.loadtxt(labels_path, dtype=np.int64).reshape(-1)
        if len(gt_labels) != len(xyz):
            raise label_io.LabelDataError(f"{labels_path}: {len(gt_labels)} labels for {len(xyz)} points in {points}")
        transform, scale = dataparser_frame(pipeline)
        proj = project_labels(pipeline, to_model_frame(xyz, transform, scale), cmd.depth_tolerance, cmd.min_accumulation)
        ids, scores = instance_scores(proj["instance"], proj["confidence"])
        masks = [proj["instance"] == i for i in ids]
        ap = metrics.scannet_instance_ap(gt_labels, masks, scores, valid_class_ids=sorted(thing_ids))
        results["3d"] = {"points": int(len(xyz)), "points_seen": int((proj["views"] > 0).sum()),
                         "instances": int(len(ids)), "ap": ap["ap"], "ap50": ap["ap50"], "ap25": ap["ap25"]}
        if inst_class is not None:
            conf3 = metrics.confusion_matrix(inst_class[proj["instance"]], gt_labels // 1000, num_classes)
            results["3d"].update({f"{k}": v for k, v in metrics.semantic_scores(conf3).items() if k in ("miou", "macc")})
            if cmd.per_class:
                per = metrics.scannet_instance_ap(gt_labels, masks, scores, pred_classes=inst_class[ids],
                                                  valid_class_ids=sorted(thing_ids), class_agnostic=False)
                results["3d"]["per_class"] = per.get("per_class", {})

    # ------------------------------------------------------------------ grouping (phase 2)
    summary = run_dir_of(cmd.load_config) / "phase2_summary.json"
    if summary.is_file():
        grouping = json.loads(summary.read_text()).get("grouping")
        if grouping:
            results["grouping"] = {"ari_before": grouping["before"]["ari"], "ari_after": grouping["after"]["ari"],
                                   "nmi_before": grouping["before"]["nmi"], "nmi_after": grouping["after"]["nmi"]}

    out = Path(cmd.output) if cmd.output else run_dir_of(cmd.load_config) / "eval.json"
    out.write_text(json.dumps(results, indent=2, default=float))
    print_table(results)
    CONSOLE.print(f"Wrote {out}")
    return results


def print_table(results: Dict) -> None:
    table = Table(title="Cues3D evaluation")
    table.add_column("metric")
    table.add_column("value", justify="right")
    for section in ("2d", "2d_input_semantics", "3d", "grouping"):
        for key, value in results.get(section, {}).items():
            if isinstance(value, (int, float)) and not isinstance(value, bool):
                shown = f"{100 * value:.1f}" if isinstance(value, float) and key not in ("frames",) else str(value)
                table.add_row(f"{section} {key}", shown)
    CONSOLE.print(table)
    CONSOLE.print("(AP, PQ, mIoU, mAcc, ARI, NMI in %)")
