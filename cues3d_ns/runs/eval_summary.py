"""``cues3d eval-summary``: many ``cues3d eval`` results as the paper's per-scene tables (appendix style).

Input: ``eval.json`` files, run folders holding one, their ``config.yml``, or any folder (every ``eval.json`` below
it, e.g. a ``cues3d batch`` output). Output: one row per scene, the **mean over scenes** (what the paper's tables
report), and, for 3D AP, the value **pooled over scenes the way the ScanNet benchmark does** wherever the eval
JSONs carry what pooling needs; printed, and written as Markdown + CSV.

Generic over the eval JSON: every numeric leaf of every section (``2d``, ``3d``, protocol-named rows such as
``3d_sensor-depth``, nested dicts) becomes a column named by its dotted path (``3d.ap50``,
``3d.sensor-depth.ap``), so rows that ``cues3d eval`` gains later appear without changes here. Top-level scalars
(``step``, ``config``, ``gt``) are metadata, not metrics. Entries under a ``per_class`` / ``classes`` key are
one table with a row per class (mean over the scenes that have the class); their per-scene values are in the CSV.

Pooling (ScanNet benchmark, ``evaluate_semantic_instance.py``): true/false positives of all scenes enter one
precision-recall curve per threshold, so the dataset AP is *not* the mean of per-scene APs (a scene with two
objects weighs as much as one with forty in the mean, not in the pool). Pooling needs each scene's GT/prediction
overlaps, not just its AP: a section that holds an ``ap_matches`` entry (:func:`ap_matches`, the compact output of
the benchmark's ``assign_instances_for_scan``) gets a "pooled" row for its ``ap``/``ap50``/``ap25``. Sections
without it say that their AP columns are means of per-scene values.

No nerfstudio here (numpy, csv, rich): tested fast and alone.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from cues3d_ns.core import metrics
from cues3d_ns.io import layout, safe_io

EVAL_JSON = layout.EVAL_FILE
"""File name of a run's ``cues3d eval`` results (in the run folder, next to config.yml)."""
SUMMARY_MD, SUMMARY_CSV = layout.SUMMARY_MD, layout.SUMMARY_CSV
AP_MATCHES_KEY = "ap_matches"
"""Key of a 3D section's per-scene GT/prediction overlaps (:func:`ap_matches`), which pooling over scenes needs."""
AP_KEYS = ("ap", "ap50", "ap25")
GROUP_KEYS = ("per_class", "classes")
"""Dicts under these keys hold one entry per class: shown as one table with a row per class."""
MEAN_ROW = "mean"
POOLED_ROW = "pooled"


class SummaryError(ValueError):
    """An input to eval-summary is missing or malformed; the message names the file."""


# ------------------------------------------------------------------------------------------------ pooling AP
def ap_matches(gt_labels, pred_masks, pred_scores, valid_class_ids: Sequence[int], pred_classes=None,
               class_agnostic: bool = True, min_region_size: int = 100) -> Dict:
    """What pooling 3D AP over scenes needs from one scene, JSON-serialisable (store it as ``AP_MATCHES_KEY``).

    The benchmark's ``assign_instances_for_scan`` result reduced to numbers: per label, the evaluated GT instances
    ``[instance_id, vert_count]`` (ascending id) and the predictions in file order
    ``[pred_id, vert_count, confidence, void_intersection, [[gt_index, intersection], ...]]``. A few kB per scene.

    Args:
        gt_labels: (P,) GT per point, ``class_id * 1000 + instance``; 0 = unannotated.
        pred_masks: K masks over the same P points ((K, P) array or list of (P,) arrays, non-zero = inside), in
            file order.
        pred_scores: (K,) confidences.
        valid_class_ids: the evaluated classes (0 is dropped).
        pred_classes: (K,) class ids, needed only for ``class_agnostic=False``.
        class_agnostic: all GT instances and predictions get one label.
        min_region_size: predictions and GT with fewer points are skipped (benchmark: 100).
    """
    gt2pred, pred2gt = metrics._assign_instances_for_scan(
        gt_labels, pred_masks, pred_scores, pred_classes,
        np.asarray(sorted({int(c) for c in valid_class_ids} - {0}), dtype=np.int64), class_agnostic, min_region_size)
    labels = {}
    for label, gts in gt2pred.items():
        index = {id(g): i for i, g in enumerate(gts)}
        labels[str(label)] = {
            "gt": [[g["instance_id"], g["vert_count"]] for g in gts],
            "pred": [[p["pred_id"], p["vert_count"], p["confidence"], p["void_intersection"],
                      [[index[id(g)], n] for g, n in p["matched_gt"]]] for p in pred2gt[label]],
        }
    return {"min_region_size": int(min_region_size), "labels": labels}


def _matches_from_json(data: Mapping, where: str):
    """Rebuild ``(gt2pred, pred2gt)`` for :func:`metrics._evaluate_matches` (GT matches in prediction file order)."""
    try:
        gt2pred, pred2gt = {}, {}
        for label, entry in data["labels"].items():
            gts = [{"instance_id": int(i), "vert_count": int(n), "matched_pred": []} for i, n in entry["gt"]]
            preds = []
            for pred_id, n, conf, void, inter in entry["pred"]:
                p = {"pred_id": int(pred_id), "vert_count": int(n), "confidence": float(conf),
                     "void_intersection": int(void), "matched_gt": []}
                for gi, k in inter:
                    p["matched_gt"].append((gts[int(gi)], int(k)))
                    gts[int(gi)]["matched_pred"].append((p, int(k)))
                preds.append(p)
            gt2pred[label], pred2gt[label] = gts, preds
        return gt2pred, pred2gt, int(data["min_region_size"])
    except (KeyError, TypeError, ValueError, IndexError) as err:
        raise SummaryError(f"{where}: malformed {AP_MATCHES_KEY} ({type(err).__name__}: {err})") from err


def pooled_ap(scene_matches: Sequence[Mapping], where: str = AP_MATCHES_KEY) -> Dict[str, float]:
    """AP / AP50 / AP25 of several scenes pooled as the ScanNet benchmark pools them (``evaluate_matches``)."""
    scenes, sizes, labels = [], set(), []
    for data in scene_matches:
        gt2pred, pred2gt, size = _matches_from_json(data, where)
        scenes.append((gt2pred, pred2gt))
        sizes.add(size)
        labels += [lab for lab in gt2pred if lab not in labels]
    if len(sizes) != 1:
        raise SummaryError(f"{where}: scenes were matched with different min_region_size {sorted(sizes)}; cannot pool")
    for gt2pred, pred2gt in scenes:  # a label absent from a scene has no GT and no prediction there
        for lab in labels:
            gt2pred.setdefault(lab, [])
            pred2gt.setdefault(lab, [])
    overlaps = metrics.SCANNET_OVERLAPS
    ap = metrics._evaluate_matches(scenes, labels, overlaps, sizes.pop())
    o25 = np.isclose(overlaps, 0.25)
    return {"ap": metrics._nanmean(ap[:, ~o25]), "ap50": metrics._nanmean(ap[:, np.isclose(overlaps, 0.5)]),
            "ap25": metrics._nanmean(ap[:, o25])}


# ------------------------------------------------------------------------------------------------ reading
def find_eval_files(inputs: Sequence[Path]) -> List[Path]:
    """Each input as eval.json paths: the file itself, RUN/eval.json, CONFIG's folder/eval.json, or all below a folder."""
    found: List[Path] = []
    for raw in inputs:
        path = Path(raw)
        if path.is_file() and path.suffix == ".json":
            found.append(path)
        elif path.is_file() and path.suffix in (".yml", ".yaml"):
            if not (path.parent / EVAL_JSON).is_file():
                raise SummaryError(f"{path}: no {EVAL_JSON} next to this config (run `cues3d eval` first)")
            found.append(path.parent / EVAL_JSON)
        elif path.is_dir():
            below = [path / EVAL_JSON] if (path / EVAL_JSON).is_file() else sorted(path.rglob(EVAL_JSON))
            if not below:
                raise SummaryError(f"{path}: no {EVAL_JSON} in this folder or below it")
            found.extend(below)
        else:
            raise SummaryError(f"{path}: not found (give eval.json files, run folders, config.yml files or folders)")
    unique = list(dict.fromkeys(p.resolve() for p in found))
    return unique


def load_eval(path: Path) -> Dict:
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise SummaryError(f"{path}: cannot read as JSON ({err})") from err
    if not isinstance(data, dict):
        raise SummaryError(f"{path}: expected a JSON object (cues3d eval's output), got {type(data).__name__}")
    return data


def scene_name(path: Path, results: Mapping) -> str:
    """The scene folder's name (the parent of the GT folder ``cues3d eval`` was given), else the run folder's."""
    gt = results.get("gt")
    if isinstance(gt, str) and gt:
        return Path(gt).resolve().parent.name if Path(gt).name == "gt" else Path(gt).name
    return Path(path).parent.name


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


Path_ = Tuple[str, ...]  # a value's keys from the top of eval.json (kept apart: keys may hold dots, e.g. "0.5")


def _leaves(results: Mapping) -> Dict[Path_, float]:
    """Every numeric leaf under the sections (dict-valued top-level keys), ``ap_matches`` left out."""
    out: Dict[Path_, float] = {}

    def walk(node: Mapping, prefix: Path_) -> None:
        for key, value in node.items():
            if key == AP_MATCHES_KEY:
                continue
            if isinstance(value, Mapping):
                walk(value, prefix + (str(key),))
            elif _is_number(value):
                out[prefix + (str(key),)] = value

    for section, value in results.items():
        if isinstance(value, Mapping):
            walk(value, (str(section),))
    return out


def _name(path: Path_) -> str:
    return ".".join(path)


def flatten(results: Mapping) -> Dict[str, float]:
    """Every numeric leaf under the sections, by dotted path (``3d.ap50``); metadata, text and ``ap_matches`` left out."""
    return {_name(k): v for k, v in _leaves(results).items()}


def _find_matches(results: Mapping) -> Dict[Path_, Mapping]:
    """Key path of every dict holding ``ap_matches`` → the matches."""
    out: Dict[Path_, Mapping] = {}

    def walk(node: Mapping, prefix: Path_) -> None:
        for key, value in node.items():
            if key == AP_MATCHES_KEY and isinstance(value, Mapping):
                out[prefix] = value
            elif isinstance(value, Mapping):
                walk(value, prefix + (str(key),))

    walk(results, ())
    return out


def _get(results: Mapping, path: Path_) -> Any:
    node: Any = results
    for key in path:
        if not isinstance(node, Mapping) or key not in node:
            return None
        node = node[key]
    return node


# ------------------------------------------------------------------------------------------------ the summary
@dataclass
class Table:
    """One table of the summary: row labels × columns (leaf names below ``path``)."""

    path: str
    columns: List[str]
    rows: List[Tuple[str, Dict[str, Optional[float]]]]
    ints: set
    note: str = ""
    row_kind: str = "scene"


@dataclass
class Summary:
    scenes: List[str]
    files: List[Path]
    values: List[Dict[str, float]]  # per scene, by dotted name
    mean: Dict[str, float]
    count: Dict[str, int]
    pooled: Dict[str, float]
    tables: List[Table]
    notes: List[str]


def _group_split(path: Path_) -> Optional[Tuple[Path_, str, Path_]]:
    """(``3d``, ``per_class``, ``chair``, ``ap``) → ((``3d``, ``per_class``), ``chair``, (``ap``,)); None outside a class group."""
    for i, part in enumerate(path[:-2]):
        if part in GROUP_KEYS:
            return path[: i + 1], path[i + 1], path[i + 2:]
    return None


def summarize(files: Sequence[Path], names: Optional[Sequence[str]] = None) -> Summary:
    """Per-scene values, the mean over scenes (of the scenes that have each value) and the pooled 3D AP."""
    files = [Path(f) for f in files]
    if not files:
        raise SummaryError("no eval.json given")
    results = [load_eval(f) for f in files]
    scenes = list(names) if names is not None else [scene_name(f, r) for f, r in zip(files, results)]
    if len(set(scenes)) != len(scenes) and len(files) > 1:
        # e.g. two runs of one scene (an ablation): tell them apart by their run folders below the common one
        common = Path(os.path.commonpath([str(f.parent.resolve()) for f in files]))
        rel = [f.resolve().relative_to(common) for f in files]
        scenes = [str(r.parent if r.name == EVAL_JSON and str(r.parent) != "." else r) for r in rel]
    leaves = [_leaves(r) for r in results]
    paths: List[Path_] = []
    for v in leaves:
        paths += [k for k in v if k not in paths]
    ints = {p for p in paths if all(isinstance(v[p], int) for v in leaves if p in v)}
    mean, count = {}, {}
    for p in paths:
        xs = [float(v[p]) for v in leaves if p in v and math.isfinite(float(v[p]))]
        count[p] = len(xs)
        mean[p] = float(np.mean(xs)) if xs else math.nan

    # Pooling: a dict's AP is pooled only when every scene that reports it carries its matches.
    notes: List[str] = []
    pooled: Dict[Path_, float] = {}
    matches = [_find_matches(r) for r in results]
    ap_parents = list(dict.fromkeys(p[:-1] for p in paths if p[-1] in AP_KEYS))
    unpooled: List[str] = []
    for parent in ap_parents:
        having = [i for i, v in enumerate(leaves) if any(parent + (k,) in v for k in AP_KEYS)]
        if having and all(parent in matches[i] for i in having):
            ap = pooled_ap([matches[i][parent] for i in having], where=f"{_name(parent)}.{AP_MATCHES_KEY}")
            pooled.update({parent + (k,): v for k, v in ap.items() if parent + (k,) in paths})
        else:
            g = _group_split(parent + ("x",))  # a class group is named once, not once per class
            shown = f"{_name(g[0])} (each class)" if g else _name(parent)
            unpooled += [shown] if shown not in unpooled else []
    if pooled:
        notes.append("pooled: AP over all scenes' predictions at once, as the ScanNet benchmark computes a dataset's "
                     "AP (not the mean of per-scene APs)")
    if unpooled:
        notes.append(f"{', '.join(unpooled)}: AP is the mean of per-scene values (the eval JSONs carry no "
                     f"{AP_MATCHES_KEY}, which pooling as the ScanNet benchmark does needs)")

    # Tables: one per dict holding numeric leaves (per-scene rows + mean [+ pooled]); a class group as one table.
    tables: List[Table] = []
    by_parent: Dict[Path_, List[str]] = {}
    groups: Dict[Path_, Dict[str, List[Path_]]] = {}
    for p in paths:
        g = _group_split(p)
        if g is not None:
            entry_leaves = groups.setdefault(g[0], {}).setdefault(g[1], [])
            entry_leaves += [g[2]] if g[2] not in entry_leaves else []
        else:
            by_parent.setdefault(p[:-1], []).append(p[-1])
    n = len(files)
    for parent, cols in by_parent.items():
        rows = [(scene, {c: v.get(parent + (c,)) for c in cols}) for scene, v in zip(scenes, leaves)]
        rows.append((MEAN_ROW, {c: mean[parent + (c,)] for c in cols}))
        if any(parent + (c,) in pooled for c in cols):
            rows.append((POOLED_ROW, {c: pooled.get(parent + (c,)) for c in cols}))
        by_count: Dict[int, List[str]] = {}
        for c in cols:
            if 0 < count[parent + (c,)] < n:
                by_count.setdefault(count[parent + (c,)], []).append(c)
        note = "; ".join(f"{', '.join(cs)}: mean over the {k} of {n} scenes that have it" for k, cs in by_count.items())
        tables.append(Table(_name(parent), cols, rows, {c for c in cols if parent + (c,) in ints}, note))
    for group, entries in groups.items():
        cols: List[Path_] = []
        for ls in entries.values():
            cols += [c for c in ls if c not in cols]
        rows = []
        for entry, ls in entries.items():
            cells = {_name(c): mean.get(group + (entry,) + c) for c in cols}
            cells.update({_name(c): pooled[group + (entry,) + c] for c in cols if group + (entry,) + c in pooled})
            cells["scenes"] = max(count.get(group + (entry,) + c, 0) for c in ls)
            # entries keyed by class id often carry the class name: show it
            seen = {n for n in (_get(r, group + (entry, "name")) for r in results) if isinstance(n, str)}
            label = f"{entry} {seen.pop()}" if len(seen) == 1 and entry not in seen else entry
            rows.append((label, cells))
        what = ("AP pooled over scenes, other values the mean over the scenes that have the class"
                if any(k[: len(group)] == group for k in pooled) else "mean over the scenes that have the class")
        group_ints = {_name(c) for c in cols
                      if all(group + (e,) + c in ints for e in entries if group + (e,) + c in paths)}
        tables.append(Table(_name(group), [_name(c) for c in cols] + ["scenes"], rows, group_ints | {"scenes"},
                            f"one row per class, {what}", row_kind="class"))
    return Summary(scenes, files, [_by_name(v) for v in leaves], _by_name(mean), _by_name(count), _by_name(pooled),
                   tables, notes)


def _by_name(d: Mapping[Path_, Any]) -> Dict[str, Any]:
    return {_name(k): v for k, v in d.items()}


def _fmt(value: Optional[float], is_int: bool) -> str:
    if value is None:
        return ""
    if isinstance(value, float) and not math.isfinite(value):
        return "–"
    if is_int:
        return str(int(value)) if float(value).is_integer() else f"{value:.1f}"
    return f"{100 * value:.1f}"


def to_markdown(summary: Summary, title: str = "Cues3D evaluation summary") -> str:
    lines = [f"# {title}", "",
             f"{len(summary.scenes)} scenes. Scores in % (AP, PQ, mIoU, mAcc, ARI, NMI, as `cues3d eval` prints "
             "them); counts as numbers. `mean` is the mean over scenes, as the paper's tables report.", ""]
    lines += [f"- {n}" for n in summary.notes] + ([""] if summary.notes else [])
    for t in summary.tables:
        lines += [f"## {t.path}", ""]
        if t.note:
            lines += [f"({t.note})", ""]
        head = [t.row_kind] + t.columns
        lines.append("| " + " | ".join(head) + " |")
        lines.append("|" + "|".join(["---"] + ["---:"] * len(t.columns)) + "|")
        for label, cells in t.rows:
            shown = f"**{label}**" if label in (MEAN_ROW, POOLED_ROW) else label
            lines.append("| " + " | ".join([shown] + [_fmt(cells.get(c), c in t.ints) for c in t.columns]) + " |")
        lines.append("")
    return "\n".join(lines)


def _csv_value(v: Optional[float]) -> str:
    if v is None:
        return ""
    return f"{v:.10g}" if isinstance(v, float) else str(v)


def to_csv(summary: Summary) -> str:
    """One row per scene, then ``mean`` and (if any) ``pooled``; every flattened metric a column, raw values (fractions)."""
    columns: List[str] = []
    for v in summary.values:
        columns += [k for k in v if k not in columns]
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(["scene", "eval_json"] + columns)
    for scene, path, v in zip(summary.scenes, summary.files, summary.values):
        writer.writerow([scene, str(path)] + [_csv_value(v.get(c)) for c in columns])
    writer.writerow([MEAN_ROW, ""] + [_csv_value(summary.mean[c]) for c in columns])
    if summary.pooled:
        writer.writerow([POOLED_ROW, ""] + [_csv_value(summary.pooled.get(c)) for c in columns])
    return buf.getvalue()


def print_summary(summary: Summary, console=None) -> None:
    from rich.console import Console
    from rich.table import Table as RichTable

    console = console or Console()
    for t in summary.tables:
        table = RichTable(title=t.path)
        table.add_column(t.row_kind)
        for c in t.columns:
            table.add_column(c, justify="right")
        for label, cells in t.rows:
            style = "bold" if label in (MEAN_ROW, POOLED_ROW) else None
            table.add_row(label, *[_fmt(cells.get(c), c in t.ints) for c in t.columns], style=style)
        console.print(table)
        if t.note:
            console.print(f"[dim]({t.note})")
    for n in summary.notes:
        console.print(f"[dim]{n}")
    console.print("(scores in %)")


def write_summary(files: Sequence[Path], output: Path, names: Optional[Sequence[str]] = None,
                  title: str = "Cues3D evaluation summary", console=None) -> Summary:
    """Summarize, print, and write OUTPUT/summary.md + summary.csv (OUTPUT may also name the .md file)."""
    summary = summarize(files, names)
    output = Path(output)
    md = output if output.suffix == ".md" else output / SUMMARY_MD
    md.parent.mkdir(parents=True, exist_ok=True)
    safe_io.write_text(md, to_markdown(summary, title), what="summary")
    safe_io.write_text(md.with_suffix(".csv"), to_csv(summary), what="summary")
    print_summary(summary, console)
    return summary


