"""Per-image class-agnostic 2D masks → ``DATA/instances/<image stem>.png`` (uint16, 0 = no mask, IDs 1..T).

Sources (``docs/datasets.md`` has the commands that produce them):

* ``cropformer`` — one file per image, named by the image stem, in ``SRC``:
    - ``<stem>.png``: an 8/16-bit id map (what CropFormer's ``demo_cropformer`` / MaskClustering's
      ``mask_predict.py`` write: masks painted in ascending score order, 0 = none), or
    - ``<stem>.npz`` with ``pred_masks`` (N, H, W) bool/uint8 and ``pred_scores`` (N,) (also accepted: ``scores``;
      ``masks`` for the masks), or the same keys in a ``<stem>.pt`` / ``<stem>.pth`` torch dict.
* ``sam`` — segment-anything's ``scripts/amg.py`` output, per image either
    - a folder ``<stem>/`` with ``metadata.csv`` (id, area, bbox_x0, bbox_y0, bbox_w, bbox_h, point_input_x,
      point_input_y, predicted_iou, stability_score, crop_box_x0, crop_box_y0, crop_box_w, crop_box_h) and
      ``<id>.png`` binary masks (``--output-mode binary_mask``), or
    - ``<stem>.json``: a list of annotations with ``segmentation`` = COCO RLE ``{"size": [h, w], "counts": ...}``
      (compressed string: ``amg.py --convert-to-rle``, i.e. ``output_mode="coco_rle"``; or the uncompressed list
      of run lengths of ``output_mode="uncompressed_rle"``) and ``predicted_iou``.
  The score of a SAM mask is its ``predicted_iou`` (``score_key`` picks another column, e.g. stability_score).
* ``png`` — any folder of label PNGs ``<stem>.png``: 8/16-bit id maps, or RGB(A) colour-coded maps, where every
  distinct colour is one mask and black (0, 0, 0) is "no mask" (alpha is ignored).

Overlaps are resolved by score: masks are painted in ascending score order, so the highest score wins every
contested pixel (without scores: in descending area order, so smaller masks stay visible on top of the larger
ones they lie on). Masks are dropped when their own area, or the area still visible after painting, is below
``min_area_frac`` of the image (default 0.1 %: 307 px at 640x480, close to MaskClustering's 400-pixel rule for
CropFormer masks — fragments that small carry a handful of rays and back-project to too few points for phase 2's
5 cm voxels and τ_n = 50 matches). IDs are then renumbered 1..T: by descending score, or by descending area when
the source has no scores. Masks at another resolution than their image are resized with nearest neighbour (they
must cover the image's field of view).

``DATA/transforms.json`` frames get ``"instance_file_path": "instances/<stem>.png"``. The file is rewritten only
when a frame changes; the previous version is first copied to ``transforms.json.bak`` (an existing ``.bak`` is
kept, so it always holds the user's original). Images and the source masks are never modified.

Each frame's mask is written (atomically) as soon as it exists, under a progress bar. ``cues3d masks sam`` records
its settings in ``instances/.cues3d_masks_run.json`` while it runs, so a run that stopped (crash, Ctrl-C, lost node)
resumes where it stopped when started again with the same settings: the frames already written are kept, the
others are segmented; the record is removed when every frame is done and transforms.json points at them.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import cv2
import numpy as np

from cues3d_ns.io import layout, safe_io
from cues3d_ns.io.label_io import INSTANCE_DIR, INSTANCE_KEY, LabelDataError
from cues3d_ns.io.progress import track

__all__ = [
    "DEFAULT_MIN_AREA_FRAC",
    "MaskImportError",
    "rle_decode",
    "rle_encode",
    "rle_counts_from_string",
    "rle_counts_to_string",
    "paint_masks",
    "compact_label_map",
    "import_masks",
    "generate_masks",
    "run_sam",
]

DEFAULT_MIN_AREA_FRAC = 0.001
RUN_STATE_NAME = layout.MASKS_RUN_STATE
_CROPFORMER_EXTS = (".npz", ".pt", ".pth", ".png")


class MaskImportError(LabelDataError):
    """Mask files missing or malformed; the message names the file and the problem."""


# ----------------------------------------------------------------------------------------------------------------
# COCO RLE (no pycocotools needed)
# ----------------------------------------------------------------------------------------------------------------
def rle_counts_from_string(s: str | bytes) -> List[int]:
    """Decode COCO's compressed RLE string (pycocotools ``rleFrString``): 5 bits per character (offset 48), a
    continuation bit 0x20, sign extension from bit 0x10 of the last character, and counts[i] stored as a delta to
    counts[i - 2] for i > 2.

    Args:
        s: the compressed ``counts`` string (ASCII ``str`` or ``bytes``).

    Returns:
        The run lengths.

    Raises:
        MaskImportError: the string ends inside a count.
    """
    if isinstance(s, bytes):
        s = s.decode("ascii")
    counts: List[int] = []
    p, n = 0, len(s)
    while p < n:
        x, k, more = 0, 0, True
        while more:
            if p >= n:
                raise MaskImportError("truncated COCO RLE string")
            c = ord(s[p]) - 48
            x |= (c & 0x1F) << (5 * k)
            more = bool(c & 0x20)
            p += 1
            k += 1
            if not more and (c & 0x10):
                x |= -1 << (5 * k)
        if len(counts) > 2:
            x += counts[-2]
        counts.append(x)
    return counts


def rle_counts_to_string(counts: Sequence[int]) -> str:
    """Encode run lengths as COCO's compressed RLE string (inverse of :func:`rle_counts_from_string`)."""
    out = []
    counts = [int(c) for c in counts]
    for i, c in enumerate(counts):
        x = c - counts[i - 2] if i > 2 else c
        more = True
        while more:
            ch = x & 0x1F
            x >>= 5
            more = (x != -1) if (ch & 0x10) else (x != 0)
            if more:
                ch |= 0x20
            out.append(chr(ch + 48))
    return "".join(out)


def rle_decode(rle: Dict[str, Any]) -> np.ndarray:
    """A COCO RLE ``{"size": [h, w], "counts": str | bytes | list}`` → (h, w) bool mask.

    Run lengths alternate background/foreground starting with background, over the pixels in column-major
    (Fortran) order — both for the compressed string and for the uncompressed list SAM writes.

    Args:
        rle: the RLE dict; ``counts`` is the compressed string or the list of run lengths.

    Raises:
        MaskImportError: a negative run length, or run lengths that do not sum to h × w.
    """
    h, w = (int(v) for v in rle["size"])
    counts = rle["counts"]
    if isinstance(counts, (str, bytes)):
        counts = rle_counts_from_string(counts)
    runs = np.asarray(counts, dtype=np.int64)
    if runs.size and runs.min() < 0:
        raise MaskImportError("negative run length in RLE")
    if int(runs.sum()) != h * w:
        raise MaskImportError(f"RLE run lengths sum to {int(runs.sum())}, expected {h}x{w} = {h * w}")
    values = (np.arange(len(runs)) % 2).astype(bool)
    return np.repeat(values, runs).reshape(w, h).T


def rle_encode(mask: np.ndarray, compressed: bool = True) -> Dict[str, Any]:
    """(h, w) mask → COCO RLE (compressed string counts, or the uncompressed list)."""
    mask = np.asarray(mask, dtype=bool)
    h, w = mask.shape
    flat = mask.T.ravel()
    change = np.flatnonzero(flat[1:] != flat[:-1]) + 1
    bounds = np.concatenate([[0], change, [flat.size]])
    runs = np.diff(bounds).tolist()
    if flat.size and flat[0]:
        runs = [0] + runs
    return {"size": [h, w], "counts": rle_counts_to_string(runs) if compressed else runs}


# ----------------------------------------------------------------------------------------------------------------
# Painting
# ----------------------------------------------------------------------------------------------------------------
def paint_masks(masks: np.ndarray, scores: Optional[np.ndarray] = None,
                min_area_frac: float = DEFAULT_MIN_AREA_FRAC) -> Tuple[np.ndarray, Dict[str, int]]:
    """Binary masks (N, H, W) → one uint16 id map (H, W) with IDs 1..T (see the module docstring for the rules).

    Args:
        masks: (N, H, W) bool (or 0/1) masks of one image.
        scores: optional (N,) score per mask; None = order by area.
        min_area_frac: masks whose own or still-visible area is below this fraction of the image are dropped.

    Returns:
        (map, stats with ``input``, ``dropped_small``, ``dropped_covered``, ``kept``).

    Raises:
        MaskImportError: ``masks`` is not 3D, ``scores`` has another length, or more than 65535 masks are kept.
    """
    masks = np.asarray(masks)
    if masks.ndim != 3:
        raise MaskImportError(f"expected masks of shape (N, H, W), got {masks.shape}")
    n, h, w = masks.shape
    masks = masks.astype(bool, copy=False)
    min_px = float(min_area_frac) * h * w
    areas = masks.reshape(n, -1).sum(axis=1) if n else np.zeros(0, dtype=np.int64)
    has_scores = scores is not None
    if has_scores:
        scores = np.asarray(scores, dtype=np.float64).reshape(-1)
        if len(scores) != n:
            raise MaskImportError(f"{n} masks but {len(scores)} scores")
    big = np.flatnonzero((areas >= min_px) & (areas > 0))
    if has_scores:
        paint_order = big[np.argsort(scores[big], kind="stable")]  # ascending: the highest score is painted last
    else:
        paint_order = big[np.argsort(-areas[big], kind="stable")]  # large first: small masks stay on top
    canvas = np.zeros((h, w), dtype=np.int64)  # 1 + mask index
    for i in paint_order:
        canvas[masks[i]] = i + 1
    visible = np.bincount(canvas.ravel(), minlength=n + 1)[1:]
    survivors = [i for i in paint_order if visible[i] >= max(min_px, 1)]
    if has_scores:
        ranked = sorted(survivors, key=lambda i: (-scores[i], i))
    else:
        ranked = sorted(survivors, key=lambda i: (-visible[i], i))
    if len(ranked) > 65535:
        raise MaskImportError(f"{len(ranked)} masks do not fit a 16-bit map")
    lut = np.zeros(n + 1, dtype=np.uint16)
    lut[np.asarray(ranked, dtype=np.int64) + 1] = np.arange(1, len(ranked) + 1, dtype=np.uint16)
    stats = {"input": int(n), "dropped_small": int(n - len(big)), "dropped_covered": int(len(big) - len(survivors)),
             "kept": int(len(ranked))}
    return lut[canvas], stats


def compact_label_map(label: np.ndarray, min_area_frac: float = DEFAULT_MIN_AREA_FRAC) -> Tuple[np.ndarray, Dict[str, int]]:
    """An id map (any integer IDs, 0 = none) → uint16 IDs 1..T by descending area, dropping masks smaller than
    ``min_area_frac`` of the image.

    Args:
        label: (H, W) int id map, 0 = no mask.
        min_area_frac: masks below this fraction of the image's pixels are dropped.

    Returns:
        (map, stats with ``input``, ``dropped_small``, ``dropped_covered`` (always 0), ``kept``), as
        :func:`paint_masks`.

    Raises:
        MaskImportError: more than 65535 masks are kept.
    """
    ids, inverse, counts = np.unique(np.asarray(label).ravel(), return_inverse=True, return_counts=True)
    min_px = float(min_area_frac) * label.size
    is_mask = ids != 0
    keep = np.flatnonzero(is_mask & (counts >= max(min_px, 1)))
    order = keep[np.argsort(-counts[keep], kind="stable")]
    if len(order) > 65535:
        raise MaskImportError(f"{len(order)} masks do not fit a 16-bit map")
    new = np.zeros(len(ids), dtype=np.uint16)
    new[order] = np.arange(1, len(order) + 1, dtype=np.uint16)
    n_masks = int(is_mask.sum())
    return new[inverse].reshape(label.shape), {"input": n_masks, "dropped_small": n_masks - len(order),
                                               "dropped_covered": 0, "kept": int(len(order))}


def _colour_to_ids(img: np.ndarray) -> np.ndarray:
    rgb = img[..., :3].astype(np.int64)
    code = (rgb[..., 0] << 16) | (rgb[..., 1] << 8) | rgb[..., 2]
    _, inverse = np.unique(code.ravel(), return_inverse=True)
    ids = inverse.reshape(code.shape) + 1
    ids[code == 0] = 0
    return ids


def _read_id_png(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise MaskImportError(f"{path}: unreadable image")
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[..., 0]
    if img.ndim == 3:
        return _colour_to_ids(img)
    if img.dtype not in (np.uint8, np.uint16):
        raise MaskImportError(f"{path}: pixel type {img.dtype}; expected an 8/16-bit id map")
    return img


# ----------------------------------------------------------------------------------------------------------------
# Readers: each returns ("masks", (N,H,W) bool, scores or None) or ("ids", id map, None)
# ----------------------------------------------------------------------------------------------------------------
def _pick(d: Dict[str, Any], keys: Sequence[str]):
    for k in keys:
        if k in d:
            return d[k]
    return None


def _masks_from_dict(d: Dict[str, Any], path: Path):
    masks = _pick(d, ("pred_masks", "masks"))
    if masks is None:
        raise MaskImportError(f"{path}: no 'pred_masks' (or 'masks') array; keys are {sorted(d)}")
    scores = _pick(d, ("pred_scores", "scores"))
    masks = np.asarray(masks)
    if masks.ndim == 2:  # a single mask, or an id map saved as an array
        if masks.dtype == bool or masks.max(initial=0) <= 1:
            masks = masks[None]
        else:
            return "ids", masks, None
    return "masks", masks.astype(bool), (None if scores is None else np.asarray(scores, dtype=np.float64).reshape(-1))


def _read_cropformer(src: Path, stem: str):
    for ext in _CROPFORMER_EXTS:
        p = src / f"{stem}{ext}"
        if not p.is_file():
            continue
        if ext == ".png":
            return "ids", _read_id_png(p), None, p
        if ext == ".npz":
            with np.load(p, allow_pickle=False) as z:
                return (*_masks_from_dict({k: z[k] for k in z.files}, p), p)
        import torch  # only for .pt/.pth sources

        obj = torch.load(p, map_location="cpu", weights_only=True)
        if not isinstance(obj, dict):
            raise MaskImportError(f"{p}: expected a dict with pred_masks / pred_scores")
        obj = {k: (v.numpy() if hasattr(v, "numpy") else v) for k, v in obj.items()}
        return (*_masks_from_dict(obj, p), p)
    return None


def _decode_segmentation(seg: Any, path: Path) -> np.ndarray:
    if isinstance(seg, dict) and "counts" in seg:
        return rle_decode(seg)
    arr = np.asarray(seg)
    if arr.ndim == 2:
        return arr.astype(bool)
    raise MaskImportError(f"{path}: unsupported 'segmentation' (expected COCO RLE or a 2D binary list)")


def _read_sam(src: Path, stem: str, score_key: str = "predicted_iou"):
    folder = src / stem
    meta = folder / "metadata.csv"
    if meta.is_file():
        with open(meta, newline="") as f:
            rows = list(csv.DictReader(f))
        masks, scores = [], []
        for r in rows:
            p = folder / f"{int(float(r['id']))}.png"
            m = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
            if m is None:
                raise MaskImportError(f"{p}: missing or unreadable mask listed in {meta}")
            if score_key not in r:
                raise MaskImportError(f"{meta}: no column {score_key!r}")
            masks.append(m > 0)
            scores.append(float(r[score_key]))
        if not masks:
            shape = _first_png_shape(folder)
            return "masks", np.zeros((0, *shape), dtype=bool), np.zeros(0), meta
        return "masks", np.stack(masks), np.asarray(scores), meta
    js = src / f"{stem}.json"
    if js.is_file():
        anns = json.loads(js.read_text())
        if isinstance(anns, dict):
            anns = anns.get("annotations", anns.get("masks", []))
        masks = [_decode_segmentation(a["segmentation"], js) for a in anns]
        scores = [float(a.get(score_key, a.get("score", 1.0))) for a in anns]
        if not masks:
            return "masks", np.zeros((0, 1, 1), dtype=bool), np.zeros(0), js
        shapes = {m.shape for m in masks}
        if len(shapes) != 1:
            raise MaskImportError(f"{js}: masks of different sizes {sorted(shapes)}")
        return "masks", np.stack(masks), np.asarray(scores), js
    return None


def _first_png_shape(folder: Path) -> Tuple[int, int]:
    for p in sorted(folder.glob("*.png")):
        m = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if m is not None:
            return m.shape
    return (1, 1)


def _read_png(src: Path, stem: str):
    p = src / f"{stem}.png"
    if p.is_file():
        return "ids", _read_id_png(p), None, p
    return None


def _source_files(fmt: str, src: Path, stem: str) -> List[Path]:
    """The files that hold ``stem``'s masks in ``fmt`` (any one of them is enough)."""
    if fmt == "cropformer":
        return [src / f"{stem}{ext}" for ext in _CROPFORMER_EXTS]
    if fmt == "sam":
        return [src / stem / "metadata.csv", src / f"{stem}.json"]
    return [src / f"{stem}.png"]


# ----------------------------------------------------------------------------------------------------------------
# Scene frames and transforms.json
# ----------------------------------------------------------------------------------------------------------------
def _scene(data: Path) -> Tuple[Path, Path, Dict[str, Any]]:
    data = Path(data)
    tpath = data if data.suffix == ".json" else data / layout.TRANSFORMS_FILE
    if not tpath.is_file():
        raise MaskImportError(f"{tpath}: missing (DATA must be a scene folder with transforms.json)")
    try:
        meta = json.loads(tpath.read_text())
    except json.JSONDecodeError as err:
        raise MaskImportError(f"{tpath}: cannot parse ({err})") from err
    if not meta.get("frames"):
        raise MaskImportError(f"{tpath}: no frames")
    return tpath.parent, tpath, meta


def _frame_size(root: Path, meta: Dict[str, Any], frame: Dict[str, Any]) -> Tuple[int, int]:
    """(height, width) of a frame's image: from the image file (what training loads)."""
    path = root / frame["file_path"]
    try:
        from PIL import Image

        with Image.open(path) as im:
            return int(im.size[1]), int(im.size[0])
    except (ImportError, OSError):
        pass
    w, h = frame.get("w", meta.get("w")), frame.get("h", meta.get("h"))
    if w is None or h is None:
        raise MaskImportError(f"{path}: image unreadable and no w/h in transforms.json")
    return int(h), int(w)


def _stems(meta: Dict[str, Any]) -> List[str]:
    stems = [Path(f["file_path"]).stem for f in meta["frames"]]
    if len(set(stems)) != len(stems):
        dup = sorted({s for s in stems if stems.count(s) > 1})[:5]
        raise MaskImportError(f"image file names are not unique by stem ({', '.join(dup)}); masks are matched by stem")
    return stems


def _write_png(path: Path, label: np.ndarray) -> None:
    # Atomic, return value checked, and a symlink at ``path`` (e.g. to a source mask) is replaced, not written through.
    safe_io.write_image(path, label.astype(np.uint16), what="instance mask")


def _update_transforms(tpath: Path, meta: Dict[str, Any], written: Dict[str, str]) -> Dict[str, Any]:
    """Point the frames at their new masks; rewrite transforms.json only if something changed (backup first)."""
    changed = False
    for frame in meta["frames"]:
        stem = Path(frame["file_path"]).stem
        if stem in written and frame.get(INSTANCE_KEY) != written[stem]:
            frame[INSTANCE_KEY] = written[stem]
            changed = True
    backup = tpath.with_name(tpath.name + safe_io.BACKUP_SUFFIX)
    if changed:
        safe_io.replace_user_file(tpath, json.dumps(meta, indent=2), what="transforms.json")
    return {"transforms_rewritten": changed, "backup": str(backup) if backup.exists() else None}


Produce = Callable[[str, Tuple[int, int]], Optional[Tuple[np.ndarray, Dict[str, int]]]]


def _read_run_state(path: Path) -> Optional[Dict[str, Any]]:
    try:
        state = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return state if isinstance(state, dict) else None


def _write_all(data: Path, produce: Produce, overwrite: bool, allow_missing: bool, source: str, verbose: bool,
               src: Optional[Path] = None, has_source: Optional[Callable[[str], bool]] = None,
               run_state: Optional[Dict[str, Any]] = None) -> Dict[str, Any]:
    """Write ``produce(stem, (h, w))`` for every frame, each as soon as it exists, then point transforms.json at
    them. ``has_source`` (import): every frame's source is checked before anything is written. ``run_state``
    (resumable runs): the settings recorded while running; a rerun with the same settings keeps the frames done."""
    root, tpath, meta = _scene(data)
    stems = _stems(meta)
    out_dir = root / INSTANCE_DIR
    if src is not None and safe_io.is_within(src, out_dir):
        # Renumbering masks in place would read half-rewritten files; and the source is the user's input.
        raise MaskImportError(f"{src}: is the output folder {out_dir} (or inside it); import from another folder "
                              "(the source masks are never modified)")
    state_path = out_dir / RUN_STATE_NAME
    done: set = set()
    if run_state is not None and state_path.is_file() and not overwrite:
        previous = _read_run_state(state_path)
        if previous != run_state:
            changed = sorted(k for k in set(run_state) | set(previous or {})
                             if (previous or {}).get(k) != run_state.get(k))
            raise MaskImportError(f"{state_path}: an unfinished run with other settings ({', '.join(changed)}); "
                                  "rerun with its settings to resume it, or pass --overwrite to start again")
        done = {s for s in stems if (out_dir / f"{s}.png").is_file()}
    if not overwrite:
        existing = [s for s in stems if (out_dir / f"{s}.png").exists() and s not in done]
        if existing:
            raise MaskImportError(f"{out_dir}: {len(existing)} mask files exist already (e.g. {existing[0]}.png); "
                                  "pass --overwrite to replace them")
    missing: List[str] = [s for s in stems if not has_source(s)] if has_source is not None else []
    if missing and not allow_missing:
        raise MaskImportError(f"no {source} masks for {len(missing)} of {len(stems)} images "
                              f"(e.g. {', '.join(missing[:3])}); pass --allow-missing to write empty masks for them")
    if run_state is not None:
        safe_io.write_json(state_path, run_state, what="run record")
    totals = {"input": 0, "dropped_small": 0, "dropped_covered": 0, "kept": 0}
    per_frame: List[int] = []
    written: Dict[str, str] = {}
    skip = set(missing)
    verb = "resuming" if done else "writing"
    for frame, stem in track(list(zip(meta["frames"], stems)), f"{source} masks ({verb} {INSTANCE_DIR}/)",
                             enabled=verbose):
        out_path = out_dir / f"{stem}.png"
        if stem in done:
            per_frame.append(int(_read_id_png(out_path).max(initial=0)))
            written[stem] = f"{INSTANCE_DIR}/{stem}.png"
            continue
        hw = _frame_size(root, meta, frame)
        out = None if stem in skip else produce(stem, hw)
        if out is None:
            if stem not in skip and not allow_missing:  # vanished since the check above
                raise MaskImportError(f"no {source} masks for image {stem}")
            if stem not in skip:
                missing.append(stem)
            label = np.zeros(hw, dtype=np.uint16)
        else:
            label, stats = out
            if label.shape != hw:
                label = cv2.resize(label, (hw[1], hw[0]), interpolation=cv2.INTER_NEAREST)
            for k in totals:
                totals[k] += stats[k]
        _write_png(out_path, label)
        written[stem] = f"{INSTANCE_DIR}/{stem}.png"
        per_frame.append(int(label.max(initial=0)))
    info = _update_transforms(tpath, meta, written)
    if run_state is not None and state_path.exists():
        state_path.unlink()  # finished: a later run starts afresh (and needs --overwrite)
    summary = {
        "source": source, "data": str(root), "frames": len(stems), "frames_written": len(written),
        "frames_resumed": len(done), "frames_missing": len(missing), "missing": missing,
        "masks_in": totals["input"], "masks_dropped_small": totals["dropped_small"],
        "masks_dropped_covered": totals["dropped_covered"], "masks_kept": totals["kept"],
        "masks_per_frame": float(np.mean(per_frame)) if per_frame else 0.0, **info,
    }
    _print(summary, verbose)
    return summary


def _print(summary: Dict[str, Any], verbose: bool) -> None:
    if not verbose:
        return
    try:
        from rich.console import Console
        from rich.table import Table
    except ImportError:  # pragma: no cover
        print(json.dumps(summary, default=str))
        return
    table = Table(title=f"{summary['source']} masks → {summary['data']}/{INSTANCE_DIR}", show_header=False)
    for k, v in summary.items():
        if k not in ("missing", "source", "data"):
            table.add_row(k, f"{v:.2f}" if isinstance(v, float) else str(v))
    Console().print(table)


# ----------------------------------------------------------------------------------------------------------------
# Public API
# ----------------------------------------------------------------------------------------------------------------
def import_masks(fmt: str, src: Path, data: Path, min_area_frac: float = DEFAULT_MIN_AREA_FRAC,
                 score_key: str = "predicted_iou", overwrite: bool = False, allow_missing: bool = False,
                 verbose: bool = True) -> Dict[str, Any]:
    """Turn saved segmenter outputs in ``src`` into ``data/instances/<stem>.png`` and point ``data/transforms.json``
    at them.

    Args:
        fmt: the source format, "cropformer", "sam" or "png" (see the module docstring).
        src: the folder with the segmenter's outputs, one per image stem; not the output folder.
        data: the scene folder or its ``transforms.json``.
        min_area_frac: masks below this fraction of the image are dropped.
        score_key: the SAM column used as the mask score (e.g. ``stability_score``).
        overwrite: replace existing mask files in ``instances/``.
        allow_missing: write empty masks for images without a source file instead of failing.
        verbose: show a progress bar and print the summary.

    Returns:
        A summary dict (frames written / missing, masks in / dropped / kept, masks per frame, what changed in
        transforms.json).

    Raises:
        MaskImportError: ``src`` is not a folder or is inside the output folder, unknown ``fmt``, mask files exist
            without ``overwrite``, or images without masks without ``allow_missing``.
    """
    src = Path(src)
    if not src.is_dir():
        raise MaskImportError(f"{src}: not a folder")
    readers = {"cropformer": _read_cropformer, "png": _read_png,
               "sam": lambda s, stem: _read_sam(s, stem, score_key)}
    if fmt not in readers:
        raise MaskImportError(f"unknown mask format {fmt!r} (cropformer, sam or png)")
    reader = readers[fmt]

    def produce(stem: str, hw: Tuple[int, int]):
        got = reader(src, stem)
        if got is None:
            return None
        kind, arr, scores, path = got
        if kind == "ids":
            return compact_label_map(arr, min_area_frac)
        if arr.shape[0] == 0:
            return np.zeros(hw, dtype=np.uint16), {"input": 0, "dropped_small": 0, "dropped_covered": 0, "kept": 0}
        return paint_masks(arr, scores, min_area_frac)

    return _write_all(data, produce, overwrite, allow_missing, fmt, verbose, src=src,
                      has_source=lambda stem: any(p.is_file() for p in _source_files(fmt, src, stem)))


def default_device() -> str:
    """``cuda`` when torch sees a GPU, else ``cpu``."""
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


def generate_masks(data: Path, generate: Callable[[np.ndarray], List[Dict[str, Any]]], source: str,
                   settings: Dict[str, Any], min_area_frac: float = DEFAULT_MIN_AREA_FRAC, overwrite: bool = False,
                   verbose: bool = True) -> Dict[str, Any]:
    """Run an automatic mask generator on every image of ``data`` and write ``instances/`` (resumable).

    Args:
        data: the scene folder or its ``transforms.json``.
        generate: ``generate(rgb)`` takes an (H, W, 3) uint8 RGB image and returns SAM-style annotations
            (``segmentation``: (H, W) bool, ``predicted_iou``: the score).
        source: the generator's name, used in messages and the run record (e.g. ``sam-vit_b``).
        settings: JSON-serialisable settings that identify the run: a rerun with equal settings resumes an
            unfinished one, keeping the frames it wrote.
        min_area_frac: masks below this fraction of the image are dropped.
        overwrite: start again, replacing existing mask files (and an unfinished run of other settings).
        verbose: show a progress bar and print the summary.

    Returns:
        The summary dict of :func:`import_masks`.

    Raises:
        MaskImportError: an unreadable image, mask files exist without ``overwrite``, or an unfinished run with
            other settings.
    """
    root, _, meta = _scene(data)
    by_stem = {Path(f["file_path"]).stem: root / f["file_path"] for f in meta["frames"]}

    def produce(stem: str, hw: Tuple[int, int]):
        img = cv2.imread(str(by_stem[stem]), cv2.IMREAD_COLOR)
        if img is None:
            raise MaskImportError(f"{by_stem[stem]}: unreadable image")
        anns = generate(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
        if not anns:
            return np.zeros(img.shape[:2], dtype=np.uint16), {"input": 0, "dropped_small": 0,
                                                              "dropped_covered": 0, "kept": 0}
        masks = np.stack([np.asarray(a["segmentation"], bool) for a in anns])
        return paint_masks(masks, np.array([float(a["predicted_iou"]) for a in anns]), min_area_frac)

    state = {"source": source, "min_area_frac": float(min_area_frac), **settings}
    return _write_all(data, produce, overwrite, False, source, verbose, run_state=json.loads(json.dumps(state)))


def run_sam(data: Path, checkpoint: Path, model_type: str = "vit_b", points_per_side: int = 32,
            device: Optional[str] = None, min_area_frac: float = DEFAULT_MIN_AREA_FRAC, pred_iou_thresh: float = 0.88,
            stability_score_thresh: float = 0.95, points_per_batch: int = 64, overwrite: bool = False,
            verbose: bool = True) -> Dict[str, Any]:
    """Run segment-anything's automatic mask generator from a LOCAL checkpoint on every image of ``data`` and
    write ``instances/`` like :func:`import_masks` (score = predicted_iou). Nothing is downloaded.

    Resumable (:func:`generate_masks`); the settings that change the masks (checkpoint, ``points_per_side`` and the
    two thresholds) identify the run, the device and ``points_per_batch`` do not.

    Args:
        data: the scene folder or its ``transforms.json``.
        checkpoint: the official ``.pth`` state dict (``sam_vit_b_01ec64.pth``, ...), loaded on the CPU first
            (``weights_only``) and then moved to ``device``.
        model_type: a key of ``segment_anything.sam_model_registry`` (vit_b, vit_l, vit_h).
        points_per_side: SAM's prompt grid size per image side.
        device: the torch device (default: cuda when available).
        min_area_frac: masks below this fraction of the image are dropped.
        pred_iou_thresh: SAM's predicted-IoU filter.
        stability_score_thresh: SAM's stability-score filter.
        points_per_batch: prompts per forward pass (speed and memory only).
        overwrite: start again, replacing existing mask files.
        verbose: show a progress bar and print the summary.

    Returns:
        The summary dict of :func:`import_masks`.

    Raises:
        MaskImportError: the checkpoint file is missing or ``model_type`` unknown (and as :func:`generate_masks`).
    """
    import torch

    from cues3d_ns.core.extras import import_extra

    sa = import_extra("sam", "cues3d masks sam")
    checkpoint = Path(checkpoint)
    if not checkpoint.is_file():
        raise MaskImportError(f"{checkpoint}: SAM checkpoint not found (download it once, pass the local path)")
    if model_type not in sa.sam_model_registry:
        raise MaskImportError(f"unknown SAM model type {model_type!r} ({', '.join(sorted(sa.sam_model_registry))})")
    device = device or default_device()
    sam = sa.sam_model_registry[model_type](checkpoint=None)
    state = torch.load(checkpoint, map_location="cpu", weights_only=True)
    if isinstance(state, dict) and "model" in state and isinstance(state["model"], dict):
        state = state["model"]
    sam.load_state_dict(state)
    sam.to(device=device)
    sam.eval()
    generator = sa.SamAutomaticMaskGenerator(sam, points_per_side=points_per_side, points_per_batch=points_per_batch,
                                             pred_iou_thresh=pred_iou_thresh,
                                             stability_score_thresh=stability_score_thresh)
    # What changes the masks identifies the run (not the device or points_per_batch, which only change speed).
    settings = {"checkpoint": str(checkpoint.resolve()), "checkpoint_bytes": checkpoint.stat().st_size,
                "points_per_side": int(points_per_side), "pred_iou_thresh": float(pred_iou_thresh),
                "stability_score_thresh": float(stability_score_thresh)}
    if verbose:
        from cues3d_ns.io.progress import console

        console().print(f"SAM {model_type} on {device}")
    with torch.no_grad():
        return generate_masks(data, generator.generate, f"sam-{model_type}", settings, min_area_frac, overwrite,
                              verbose)
