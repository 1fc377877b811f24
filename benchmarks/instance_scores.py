"""Which per-instance confidence ranks a run's 3D instances best for AP (prints a table).

    python benchmarks/instance_scores.py --load-config RUN/config.yml [RUN2/config.yml ...] --gt SCENE/gt
        [--protocol sensor-depth rendered]

3D AP integrates precision over recall in the order of the instances' scores, so the score matters as much as the
masks. ``cues3d eval`` scores an instance by the mean rendered probability of its points times its view support,
the fraction of training views whose corrected label map holds it (``views x prob``, the default since session 22;
``--instance-score probability`` gives ``prob``). This prints, for the same projection of the same renders
(``cues3d eval``'s code; the ``views x prob`` and ``prob`` rows equal its AP with either setting), the AP with the
scores one could use:

- ``views x prob``: the default (above);
- ``prob``: the mean rendered probability alone (the default until session 22);
- ``views + prob``: the number of training views holding the instance, ``prob`` breaking ties;
- ``share``: the mean, over the instance's points, of the winning label's share of the point's votes (how
  consistently the views agree on the point);
- ``share x prob``: both, per point;
- ``stuff last``: ``prob``, but 0 for an instance whose voted class is stuff (wall / floor / ceiling by default;
  needs a run that voted classes);
- ``stuff-weighted``: ``prob`` x the share of the instance's class votes that went to thing classes
  (``RUN/semantic_votes.npz``);
- ``constant``: every instance 1, as the authors' ``eval/eval.py``. Not a ranking: with one score the ScanNet
  rule gives AP = R·(1 + P)/2, halfway between a random order (about P·R) and a perfect one (R).

Points a projection labels only by the sensor-depth protocol's neighbour fill do not score their instance, as in
``cues3d eval``. With several runs the last rows are the means over the runs (README Results, sessions 21 and 22).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Dict, List, Tuple

import numpy as np

SCORES = ("views x prob", "prob", "views + prob", "share", "share x prob", "stuff last", "stuff-weighted", "constant")


def run_scores(config: Path, gt: Path, protocols: List[str]) -> Dict[str, Dict[str, Tuple[float, float, float]]]:
    """protocol -> score name -> (AP, AP50, AP25) for one run."""
    from cues3d_ns.core import metrics
    from cues3d_ns.core.geometry import instance_scores, to_model_frame
    from cues3d_ns.io import layout
    from cues3d_ns.io.ply import read_ply
    from cues3d_ns.io.votes import load_votes
    from cues3d_ns.runs import evaluate as ev
    from cues3d_ns.runs.render import dataparser_frame, project_labels
    from cues3d_ns.runs.session import RunSession

    session = RunSession(config, test_mode="test", cache_renders=True)
    pipeline = session.pipeline
    v = read_ply(gt / layout.GT_POINTS_FILE)
    xyz = np.stack([v["x"], v["y"], v["z"]], 1).astype(np.float64)
    gt_labels = np.loadtxt(gt / layout.GT_POINT_LABELS_FILE, dtype=np.int64).reshape(-1)
    things = sorted(ev.thing_class_ids(ev.read_gt_classes(gt)))  # as cues3d eval's score_3d
    units_per_metre = 1.0 / float(pipeline.config.metres_per_unit)
    defaults = ev.EvalSettings(gt=gt)  # cues3d eval's radii, tolerance and opacity cuts, so `prob` is its AP

    # Per instance id: 1 for a thing, 0 for stuff (hard), and the thing share of its class votes (soft).
    sem = pipeline.model.semantics
    n_slots = pipeline.model.config.num_instances
    hard = soft = None
    if sem.has_classes:
        hard = (~sem.class_is_stuff.cpu().numpy()[sem.instance_class.cpu().numpy()]).astype(np.float64)
        votes_file = session.run_dir / layout.VOTES_FILE
        if votes_file.is_file():
            sv = load_votes(votes_file)
            stuff = np.zeros(sv.votes.shape[1], bool)
            stuff[list(sv.stuff_ids)] = True
            stuff[0] = True  # 'unlabeled' votes count for neither side
            named = sv.votes[:, 1:].sum(1).astype(np.float64)
            soft = np.ones(n_slots)
            k = min(n_slots, len(named))
            soft[:k] = np.where(named[:k] > 0, sv.votes[:k][:, ~stuff].sum(1) / np.maximum(named[:k], 1), 1.0)

    support = pipeline.labels.view_support(n_slots)  # None for a run stopped before phase 2
    out = {}
    for protocol in protocols:
        if protocol == "sensor-depth":
            frames = ev.held_out_frames(pipeline, defaults.held_out_min_accumulation, None, [], session.render_cache)
            res = ev.sensor_depth_labels(xyz, ev.sensor_frames(frames, gt, units_per_metre),
                                         defaults.match_radius * units_per_metre, defaults.fill_radius * units_per_metre)
            scored = res["projected"]
        else:
            transform, scale = dataparser_frame(pipeline)
            res = project_labels(pipeline, to_model_frame(xyz, transform, scale), defaults.depth_tolerance,
                                 defaults.min_accumulation, cache=session.render_cache)
            scored = res["instance"] > 0
        instance = np.asarray(res["instance"], np.int64)
        ids, prob = instance_scores(instance, res["confidence"], scored)
        _, share = instance_scores(instance, res["share"], scored)
        _, both = instance_scores(instance, np.asarray(res["share"]) * np.asarray(res["confidence"]), scored)
        per = {"prob": prob, "share": share, "share x prob": both, "constant": np.ones_like(prob)}
        if support is not None:
            per["views x prob"] = prob * support[ids]
            per["views + prob"] = np.rint(support[ids] * len(pipeline.labels)) + prob
        if hard is not None:
            per["stuff last"] = prob * hard[ids]
        if soft is not None:
            per["stuff-weighted"] = prob * soft[ids]
        masks = [instance == i for i in ids]
        out[protocol] = {}
        for name in SCORES:
            if name in per:
                ap = metrics.scannet_instance_ap(gt_labels, masks, per[name], valid_class_ids=things)
                out[protocol][name] = (ap["ap"], ap["ap50"], ap["ap25"])
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--load-config", type=Path, nargs="+", required=True, help="one or more runs' config.yml")
    parser.add_argument("--gt", type=Path, nargs="+", required=True,
                        help="the scene's gt/ folder: one for all runs, or one per run")
    parser.add_argument("--protocol", nargs="+", default=["sensor-depth"], choices=["sensor-depth", "rendered"],
                        help="3D protocol(s), as cues3d eval's (rendered renders every training view: slower)")
    args = parser.parse_args()
    if len(args.gt) not in (1, len(args.load_config)):
        parser.error("give one --gt for all runs or one per run")
    gts = args.gt * len(args.load_config) if len(args.gt) == 1 else args.gt

    results = [run_scores(c, g, args.protocol) for c, g in zip(args.load_config, gts)]
    print(f"{'run':>40} | {'protocol':>12} | {'score':>14} |    AP |  AP50 |  AP25")
    print("-" * 98)
    for config, res in zip(args.load_config, results):
        for protocol, rows in res.items():
            for name, (ap, ap50, ap25) in rows.items():
                print(f"{'/'.join(config.parts[-4:-1])[-40:]:>40} | {protocol:>12} | {name:>14} | {100 * ap:5.1f} | "
                      f"{100 * ap50:5.1f} | {100 * ap25:5.1f}")
    if len(results) > 1:
        for protocol in args.protocol:
            for name in SCORES:
                vals = [r[protocol][name] for r in results if name in r[protocol]]
                if len(vals) == len(results):
                    m = 100 * np.mean(vals, 0)
                    print(f"{'mean of ' + str(len(results)) + ' runs':>40} | {protocol:>12} | {name:>14} | "
                          f"{m[0]:5.1f} | {m[1]:5.1f} | {m[2]:5.1f}")


if __name__ == "__main__":
    main()
