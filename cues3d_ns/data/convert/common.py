"""What the dataset converters share (``scannet``, ``replica``, ``scannetpp`` beside this module): the layout
they write, label sets, camera helpers and writers.

Only numpy, OpenCV, json and rich are used here (no torch, no nerfstudio, no open3d), so converting a dataset
needs none of the training stack. ``docs/datasets.md`` has the commands from the raw downloads to a trained run.

Layout written (the project's input format, README "Data")::

    DST/transforms.json          nerfstudio format, "camera_model": "OPENCV", fl_x fl_y cx cy w h k1 k2 p1 p2,
                                 frames [{file_path, transform_matrix (camera-to-world, OpenGL/nerfstudio
                                 convention: camera looks along -z, +y up, +x right), instance_file_path?}]
    DST/images/<stem>.jpg|png    RGB, resized to ``size`` (default 640x480, the paper's protocol)
    DST/instances/<stem>.png     2D instance masks (written later by ``cues3d masks import``; a re-conversion
                                 lists the ones already there)
    DST/gt/instance/<stem>.png   GT 2D instance map, uint16, globally consistent IDs, 0 = none
    DST/gt/semantic/<stem>.png   GT class index (our ids, see classes.txt), uint8 (uint16 beyond 255 classes)
    DST/gt/classes.json          [{"id", "name", "stuff", "benchmark_id"?}], id 0 = "unlabeled"; benchmark_id is the
                                 class's id in the benchmark's label space (NYU40 / ScanNet200 / Replica ids)
    DST/gt/depth/<stem>.png      sensor depth (uint16 mm, 0 = invalid, at the sensor's resolution) for the
                                 sensor-depth 3D protocol; gt/depth/intrinsics.json when it is another camera
    DST/gt/points.ply            GT vertices (x y z red green blue, binary little-endian)
    DST/gt/points_labels.txt     one int per vertex: class_id * 1000 + instance (ScanNet benchmark encoding with
                                 OUR class ids), 0 = unannotated or not in the label set
    DST/gt/instances.json        per GT object: instance id, raw label, class id/name, vertex count
    DST/classes.txt              one class name per line, line 0 "unlabeled"

Frames are written in sequence order with zero-padded stems: nerfstudio sorts frames by file name before its
``eval_mode=fraction`` split (80 % train at equal intervals / 20 % test, paper Sec. 4.1), so the names must sort
like the sequence. The split itself is the training side's job; converters keep every selected frame.

Intrinsics follow the image resize: ``fx *= W_new / W_orig``, ``cx *= W_new / W_orig``, ``fy, cy *= H_new / H_orig``
(anisotropic when the aspect ratio changes, e.g. ScanNet's 1296x968 → 640x480).
"""

from __future__ import annotations

import ast
import csv
import json
import re
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import cv2
import numpy as np

from cues3d_ns.io import layout as scene_files
from cues3d_ns.io import safe_io
from cues3d_ns.io.ply import write_ply_points
from cues3d_ns.io.progress import track

__all__ = [
    "SCANNET20_IDS",
    "SCANNET20_NAMES",
    "LabelSet",
    "scannet_label_set",
    "read_scannet_tsv",
    "read_class_list",
    "opencv_to_opengl",
    "scale_intrinsics",
]

# ScanNet v2 20-class benchmark (NYU40 ids and names, as in the benchmark's scannet200_constants.py /
# util_3d.py VALID_CLASS_IDS / CLASS_LABELS).
SCANNET20_IDS: Tuple[int, ...] = (1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 14, 16, 24, 28, 33, 34, 36, 39)
SCANNET20_NAMES: Tuple[str, ...] = (
    "wall", "floor", "cabinet", "bed", "chair", "sofa", "table", "door", "window", "bookshelf", "picture",
    "counter", "desk", "curtain", "refrigerator", "shower curtain", "toilet", "sink", "bathtub", "otherfurniture",
)

TSV_NAME = "scannetv2-labels.combined.tsv"
CONVERT_KEY = "cues3d_convert"  # marks a transforms.json written by these converters (safe to overwrite)
_IMAGE_EXTS = (".jpg", ".jpeg", ".png", ".JPG", ".JPEG", ".PNG")


class DatasetError(ValueError):
    """The source folder is not in the expected layout; the message names the file and the problem."""


# ----------------------------------------------------------------------------------------------------------------
# Camera helpers
# ----------------------------------------------------------------------------------------------------------------
_CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])


def opencv_to_opengl(c2w_cv: np.ndarray) -> np.ndarray:
    """Camera-to-world from OpenCV (x right, y down, z forward) to OpenGL/nerfstudio (x right, y up, z back)."""
    return np.asarray(c2w_cv, dtype=np.float64) @ _CV_TO_GL


def scale_intrinsics(fx: float, fy: float, cx: float, cy: float, orig_wh: Tuple[int, int],
                     new_wh: Tuple[int, int]) -> Dict[str, float]:
    """Intrinsics of an image resized from ``orig_wh`` to ``new_wh`` (x and y scaled independently)."""
    sx = new_wh[0] / float(orig_wh[0])
    sy = new_wh[1] / float(orig_wh[1])
    return {"fl_x": fx * sx, "fl_y": fy * sy, "cx": cx * sx, "cy": cy * sy, "w": int(new_wh[0]), "h": int(new_wh[1])}


# ----------------------------------------------------------------------------------------------------------------
# PLY (numpy only)
# ----------------------------------------------------------------------------------------------------------------


def _vertex_xyz_rgb(v: Dict[str, np.ndarray]) -> Tuple[np.ndarray, Optional[np.ndarray]]:
    xyz = np.stack([v["x"], v["y"], v["z"]], axis=1).astype(np.float32)
    if all(k in v for k in ("red", "green", "blue")):
        rgb = np.stack([v["red"], v["green"], v["blue"]], axis=1)
        if rgb.dtype.kind == "f":  # some writers store colours as floats in [0, 1]
            rgb = np.clip(np.rint(rgb * 255.0), 0, 255)
        return xyz, rgb.astype(np.uint8)
    return xyz, None


# ----------------------------------------------------------------------------------------------------------------
# Label sets
# ----------------------------------------------------------------------------------------------------------------
@dataclass
class LabelSet:
    """Our classes: ``names[0] == "unlabeled"``, class ``i`` is ``names[i]`` (contiguous 1..C).

    ``source_ids[i - 1]`` is class i's id in the source id space ``key`` ("nyu40id" or "id" of the ScanNet TSV;
    None for label sets matched by name).
    """

    name: str
    names: List[str]
    source_ids: Optional[List[int]] = None
    key: Optional[str] = None

    @property
    def stuff(self) -> List[bool]:
        return [False] + [n in scene_files.STUFF_CLASSES for n in self.names[1:]]

    def class_of_source_id(self) -> Dict[int, int]:
        assert self.source_ids is not None
        return {sid: i + 1 for i, sid in enumerate(self.source_ids)}

    def class_of_name(self) -> Dict[str, int]:
        return {n.lower(): i for i, n in enumerate(self.names) if i > 0}


def read_scannet_tsv(path: Path) -> List[Dict[str, str]]:
    """Rows of ``scannetv2-labels.combined.tsv`` as dicts keyed by the header (id, raw_category, category, count,
    nyu40id, nyu40class, ...), columns found by name so their order does not matter.

    Args:
        path: the ``.tsv`` label map.

    Raises:
        DatasetError: the file is missing, or lacks the columns ``id`` and ``raw_category``.
    """
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: label map (scannetv2-labels.combined.tsv) not found")
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f, delimiter="\t"))
    if not rows or "raw_category" not in rows[0] or "id" not in rows[0]:
        raise DatasetError(f"{path}: not a ScanNet label map (needs the columns id, raw_category, nyu40id)")
    return rows


def _int_or_zero(text: Optional[str]) -> int:
    try:
        return int(float(text)) if text not in (None, "") else 0
    except ValueError:
        return 0


def read_class_list(path: Path) -> Tuple[List[int], List[str]]:
    """(ids, names) of a label set, from one of:

    * the ScanNet benchmark's ``scannet200_constants.py`` (``VALID_CLASS_IDS_200`` / ``CLASS_LABELS_200``; the file
      is parsed, never executed);
    * a JSON list ``[{"id": 1, "name": "wall"}, ...]`` or ``{"ids": [...], "names": [...]}``;
    * a text file of ``<id> <name>`` (or tab/comma separated) lines.

    Args:
        path: the class list; the format is chosen by its suffix (``.py``, ``.json``, anything else = text).

    Raises:
        DatasetError: the file does not parse as its format, is empty, has unequal numbers of ids and names, or
            uses id 0 (reserved for "unlabeled").
    """
    path = Path(path)
    text = path.read_text()
    if path.suffix == ".py":
        values = {}
        for node in ast.parse(text).body:
            if isinstance(node, ast.Assign) and len(node.targets) == 1 and isinstance(node.targets[0], ast.Name):
                if node.targets[0].id in ("VALID_CLASS_IDS_200", "CLASS_LABELS_200"):
                    values[node.targets[0].id] = ast.literal_eval(node.value)
        if len(values) != 2:
            raise DatasetError(f"{path}: needs VALID_CLASS_IDS_200 and CLASS_LABELS_200")
        ids, names = list(values["VALID_CLASS_IDS_200"]), list(values["CLASS_LABELS_200"])
    elif path.suffix == ".json":
        obj = json.loads(text)
        if isinstance(obj, dict):
            ids, names = list(obj["ids"]), list(obj["names"])
        else:
            ids, names = [int(o["id"]) for o in obj], [str(o["name"]) for o in obj]
    else:
        ids, names = [], []
        for line in text.splitlines():
            line = line.strip()
            if not line or line.startswith("#"):
                continue
            parts = re.split(r"[\t,]|\s+", line, maxsplit=1)
            if len(parts) != 2:
                raise DatasetError(f"{path}: expected '<id> <name>' lines, got {line!r}")
            ids.append(int(parts[0]))
            names.append(parts[1].strip())
    if len(ids) != len(names) or not ids:
        raise DatasetError(f"{path}: {len(ids)} ids but {len(names)} names")
    if 0 in ids:
        raise DatasetError(f"{path}: id 0 is reserved for 'unlabeled'")
    return [int(i) for i in ids], [str(n) for n in names]


def scannet_label_set(label_set: str, class_list: Optional[Path] = None) -> LabelSet:
    """The ScanNet label set: "scannet20" (embedded) or "scannet200".

    Args:
        label_set: "scannet20" or "scannet200".
        class_list: a class list (:func:`read_class_list`), e.g. the benchmark's
            ``BenchmarkScripts/ScanNet200/scannet200_constants.py``; needed for "scannet200" (the 200-class table is
            not embedded here), optional for "scannet20" (replaces the embedded classes).

    Raises:
        DatasetError: unknown ``label_set``, or "scannet200" without ``class_list``.
    """
    if label_set == "scannet20":
        if class_list is not None:
            ids, names = read_class_list(class_list)
            return LabelSet("scannet20", ["unlabeled", *names], ids, "nyu40id")
        return LabelSet("scannet20", ["unlabeled", *SCANNET20_NAMES], list(SCANNET20_IDS), "nyu40id")
    if label_set == "scannet200":
        if class_list is None:
            raise DatasetError(
                "label set scannet200 needs --class-list: the ScanNet benchmark's "
                "BenchmarkScripts/ScanNet200/scannet200_constants.py (or a '<id> <name>' list); "
                "the 200-class table is not embedded in cues3d"
            )
        ids, names = read_class_list(class_list)
        return LabelSet("scannet200", ["unlabeled", *names], ids, "id")
    raise DatasetError(f"unknown label set {label_set!r} (scannet20 or scannet200)")


def _scannet_lookups(rows: List[Dict[str, str]], labels: LabelSet) -> Tuple[Dict[str, int], np.ndarray]:
    """(raw_category → our class, LUT TSV id → our class) for a ScanNet label set."""
    to_class = labels.class_of_source_id()
    raw_to_class: Dict[str, int] = {}
    max_id = max([_int_or_zero(r.get("id")) for r in rows] + [0])
    lut = np.zeros(max(max_id, 0) + 1, dtype=np.int64)
    for r in rows:
        sid = _int_or_zero(r.get(labels.key))
        cls = to_class.get(sid, 0)
        raw = r.get("raw_category", "")
        if raw not in raw_to_class:  # first row wins for duplicated raw categories
            raw_to_class[raw] = cls
        tid = _int_or_zero(r.get("id"))
        if tid > 0:
            lut[tid] = cls
    return raw_to_class, lut


def _apply_lut(values: np.ndarray, lut: np.ndarray) -> np.ndarray:
    v = values.astype(np.int64)
    out = np.zeros(v.shape, dtype=np.int64)
    ok = (v >= 0) & (v < len(lut))
    out[ok] = lut[v[ok]]
    return out


# ----------------------------------------------------------------------------------------------------------------
# Writers
# ----------------------------------------------------------------------------------------------------------------
def _prepare_dst(dst: Path, overwrite: bool) -> None:
    """Create DST. A non-empty DST is only reused if it is an earlier output of these converters (or with
    ``overwrite``); then its old frame files are removed so a run with fewer frames leaves no leftovers.
    ``instances/`` (imported masks) is never touched."""
    dst = Path(dst)
    if dst.exists() and any(dst.iterdir()):
        meta_path = dst / scene_files.TRANSFORMS_FILE
        previous = None
        if meta_path.is_file():
            try:
                previous = json.loads(meta_path.read_text())
            except (OSError, ValueError):
                previous = None
        ours = isinstance(previous, dict) and CONVERT_KEY in previous
        if not ours and not overwrite:
            raise FileExistsError(f"{dst} is not empty and is not a cues3d convert output; refusing to write "
                                  "(pass --overwrite to write into it anyway)")
        for sub in ("images", "gt/instance", "gt/semantic", "gt/depth"):
            d = dst / sub
            if ours and d.is_dir():
                for f in d.iterdir():
                    if f.is_file() and f.suffix.lower() in (".jpg", ".jpeg", ".png"):
                        f.unlink()
    for sub in ("images", "gt"):
        (dst / sub).mkdir(parents=True, exist_ok=True)


def _imread(path: Path, flags: int = cv2.IMREAD_COLOR) -> np.ndarray:
    img = cv2.imread(str(path), flags)
    if img is None:
        raise DatasetError(f"{path}: unreadable image")
    return img


def _imwrite(path: Path, img: np.ndarray, jpeg_quality: int = 95) -> None:
    params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)] if path.suffix.lower() in (".jpg", ".jpeg") else []
    safe_io.write_image(path, img, params)  # atomic, cv2's False return raises


def _image_size(path: Path) -> Tuple[int, int]:
    """(width, height) of an image (header only when Pillow is there)."""
    try:
        from PIL import Image

        with Image.open(path) as im:
            return int(im.size[0]), int(im.size[1])
    except ImportError:  # pragma: no cover - Pillow comes with nerfstudio
        img = _imread(path, cv2.IMREAD_UNCHANGED)
        return int(img.shape[1]), int(img.shape[0])
    except OSError as err:
        raise DatasetError(f"{path}: unreadable image ({err})") from err


def _write_rgb(src: Path, dst: Path, size: Tuple[int, int], jpeg_quality: int,
               remap: Optional[Tuple[np.ndarray, np.ndarray]] = None) -> None:
    """Copy (same size and format, no remap) or decode → [undistort] → INTER_AREA resize → encode."""
    same_format = src.suffix.lower().replace("jpeg", "jpg") == dst.suffix.lower().replace("jpeg", "jpg")
    if remap is None and same_format and _image_size(src) == tuple(size):
        safe_io.atomic_write(dst, lambda tmp: shutil.copyfile(src, tmp), "image")
        return
    img = _imread(src)
    if remap is not None:
        img = cv2.remap(img, remap[0], remap[1], interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    if (img.shape[1], img.shape[0]) != tuple(size):
        img = cv2.resize(img, tuple(size), interpolation=cv2.INTER_AREA)
    _imwrite(dst, img, jpeg_quality)


def _resize_label(label: np.ndarray, size: Tuple[int, int]) -> np.ndarray:
    if (label.shape[1], label.shape[0]) == tuple(size):
        return label
    return cv2.resize(label, tuple(size), interpolation=cv2.INTER_NEAREST)


def _read_label(path: Path) -> np.ndarray:
    img = _imread(path, cv2.IMREAD_UNCHANGED)
    if img.ndim == 3:
        raise DatasetError(f"{path}: label image has {img.shape[2]} channels; expected a single-channel id map")
    return img


def _write_label(path: Path, label: np.ndarray, dtype=np.uint16) -> None:
    label = np.asarray(label)
    info = np.iinfo(dtype)
    if label.size and (label.min() < 0 or label.max() > info.max):
        raise DatasetError(f"{path}: label values out of range for {np.dtype(dtype).name}")
    _imwrite(path, label.astype(dtype))


def _write_classes(dst: Path, names: Sequence[str], stuff: Sequence[bool],
                   benchmark_ids: Optional[Sequence[Optional[int]]] = None) -> None:
    """classes.txt + gt/classes.json; ``benchmark_ids[i]`` is class i's id in the benchmark's label space (NYU40 for
    ScanNet v2, the ScanNet200 ids, Replica's class ids), kept so exports speak the official evaluator's ids."""
    safe_io.write_text(dst / scene_files.CLASSES_FILE, "\n".join(names) + "\n")
    (dst / scene_files.GT_DIR).mkdir(parents=True, exist_ok=True)
    rows = [{"id": i, "name": n, "stuff": bool(s)} for i, (n, s) in enumerate(zip(names, stuff))]
    if benchmark_ids is not None:
        for row, bid in zip(rows, benchmark_ids):
            if bid is not None:
                row["benchmark_id"] = int(bid)
    safe_io.write_text(dst / scene_files.GT_DIR / scene_files.GT_CLASSES_FILE, json.dumps(rows, indent=2))


def _write_sensor_depth(dst: Path, stem: str, src, scale_to_mm: float = 1.0) -> None:
    """GT sensor depth for the sensor-depth 3D protocol: ``gt/depth/<stem>.png``, uint16 millimetres, 0 = invalid,
    at the sensor's own resolution (no resize; cues3d eval scales the intrinsics). ``src``: a depth PNG, or the
    depth array itself (a ``.sens`` frame)."""
    out = dst / scene_files.GT_DIR / scene_files.GT_DEPTH_DIR / f"{stem}.png"
    out.parent.mkdir(parents=True, exist_ok=True)
    if scale_to_mm == 1.0 and isinstance(src, np.ndarray):
        _imwrite(out, src.astype(np.uint16))
        return
    if scale_to_mm == 1.0:
        safe_io.write_bytes(out, Path(src).read_bytes(), "depth image")
        return
    d = (src if isinstance(src, np.ndarray) else _read_label(src)).astype(np.float64) * scale_to_mm
    _imwrite(out, np.clip(np.rint(d), 0, 65535).astype(np.uint16))


def _write_depth_intrinsics(dst: Path, K: np.ndarray, size: Tuple[int, int]) -> None:
    """``gt/depth/intrinsics.json`` (fl_x fl_y cx cy w h) when the depth camera is not the colour camera (ScanNet)."""
    (dst / scene_files.GT_DIR / scene_files.GT_DEPTH_DIR).mkdir(parents=True, exist_ok=True)
    safe_io.write_text(dst / scene_files.GT_DIR / scene_files.GT_DEPTH_DIR / scene_files.GT_DEPTH_INTRINSICS_FILE, json.dumps(
        {"fl_x": float(K[0, 0]), "fl_y": float(K[1, 1]), "cx": float(K[0, 2]), "cy": float(K[1, 2]),
         "w": int(size[0]), "h": int(size[1])}, indent=2))


def _write_gt_points(dst: Path, xyz: np.ndarray, rgb: Optional[np.ndarray], labels: np.ndarray,
                     objects: List[Dict[str, Any]]) -> None:
    write_ply_points(dst / scene_files.GT_DIR / scene_files.GT_POINTS_FILE, xyz, rgb)
    safe_io.write_text(dst / scene_files.GT_DIR / scene_files.GT_POINT_LABELS_FILE, "\n".join(map(str, labels.astype(np.int64).tolist())) + "\n")
    safe_io.write_text(dst / scene_files.GT_DIR / scene_files.GT_INSTANCES_FILE, json.dumps(objects, indent=2))


def _vertex_labels_from_groups(seg_indices: np.ndarray, groups: List[Dict[str, Any]],
                               class_of_group) -> Tuple[np.ndarray, List[Dict[str, Any]]]:
    """ScanNet-style GT: per vertex ``class * 1000 + (objectId + 1)``; vertices of objects whose label is not in
    the label set get 0 (unannotated), like the benchmark's export. Later groups win on shared segments."""
    seg_indices = np.asarray(seg_indices, dtype=np.int64)
    if len(seg_indices) == 0:
        return np.zeros(0, dtype=np.int64), []
    max_seg = int(max(seg_indices.max(initial=0), max((max(g.get("segments") or [0]) for g in groups), default=0)))
    seg_label = np.zeros(max_seg + 1, dtype=np.int64)
    objects = []
    for g in groups:
        obj = int(g.get("objectId", g.get("id", 0)))
        inst = obj + 1
        if inst >= 1000:
            raise DatasetError(f"object id {obj} does not fit the class*1000+instance encoding")
        label = str(g.get("label", ""))
        cls = int(class_of_group(label))
        segs = np.asarray(g.get("segments") or [], dtype=np.int64)
        segs = segs[(segs >= 0) & (segs <= max_seg)]
        seg_label[segs] = cls * 1000 + inst if cls > 0 else 0
        objects.append({"instance": inst, "object_id": obj, "label": label, "class_id": cls})
    labels = np.where(seg_indices >= 0, seg_label[np.clip(seg_indices, 0, None)], 0)
    counts = np.bincount(labels % 1000, minlength=1000)
    for o in objects:
        o["vertices"] = int(counts[o["instance"]]) if o["class_id"] > 0 else 0
    return labels, objects


def _transforms(intr: Dict[str, float], frames: List[Dict[str, Any]], camera_model: str = "OPENCV",
                distortion: Optional[Dict[str, float]] = None, extra: Optional[Dict[str, Any]] = None) -> Dict:
    meta: Dict[str, Any] = {"camera_model": camera_model}
    meta.update({k: (int(v) if k in ("w", "h") else float(v)) for k, v in intr.items()})
    meta.update(distortion if distortion is not None else {"k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0})
    meta["frames"] = frames
    meta[CONVERT_KEY] = extra or {}
    return meta


def _frame_entry(dst: Path, image_rel: str, c2w_gl: np.ndarray) -> Dict[str, Any]:
    stem = Path(image_rel).stem
    entry = {"file_path": image_rel, "transform_matrix": np.asarray(c2w_gl, dtype=np.float64).tolist()}
    inst = dst / scene_files.INSTANCE_DIR / f"{stem}.png"
    if inst.is_file():
        entry["instance_file_path"] = f"instances/{stem}.png"
    return entry


def _masks_per_frame(dst: Path, frames: List[Dict[str, Any]]) -> Optional[float]:
    counts = []
    for fr in frames:
        if "instance_file_path" in fr:
            m = cv2.imread(str(dst / fr["instance_file_path"]), cv2.IMREAD_UNCHANGED)
            if m is not None:
                counts.append(int(len(np.unique(m[m > 0]))))
    return float(np.mean(counts)) if counts else None


def _sharpness(path) -> float:
    """Variance of the Laplacian of the (downscaled) grey image: higher = sharper (Panoptic Lifting's rule).
    ``path``: an image file, or a decoded BGR image (a ``.sens`` frame)."""
    img = cv2.cvtColor(path, cv2.COLOR_BGR2GRAY) if isinstance(path, np.ndarray) else _imread(path, cv2.IMREAD_GRAYSCALE)
    scale = 320.0 / max(img.shape)
    if scale < 1.0:
        img = cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    return float(cv2.Laplacian(img, cv2.CV_32F).var())


def _select(items: List[Any], stride: int, valid, sharpest: bool, image_of,
            verbose: bool = False) -> Tuple[List[Any], List[Tuple[Any, str]]]:
    """Pick one frame per window of ``stride`` frames: the first (dropped, and reported, if invalid) or, with
    ``sharpest``, the sharpest valid frame of the window. Returns (selected, [(item, reason) dropped])."""
    if stride < 1:
        raise DatasetError(f"stride must be >= 1, got {stride}")
    selected, dropped = [], []
    what = "Sharpness of frames (windows)" if sharpest and stride > 1 else "Checking poses (windows)"
    for start in track(range(0, len(items), stride), what, enabled=verbose):
        window = items[start:start + stride]
        if sharpest and stride > 1:
            ok = [(it, r) for it in window for r in [valid(it)] if r is None]
            if not ok:
                dropped.append((window[0], f"no valid frame in window ({valid(window[0])})"))
                continue
            selected.append(max((it for it, _ in ok), key=lambda it: _sharpness(image_of(it))))
        else:
            reason = valid(window[0])
            if reason is None:
                selected.append(window[0])
            else:
                dropped.append((window[0], reason))
    return selected, dropped


def _print_summary(title: str, summary: Dict[str, Any], verbose: bool) -> None:
    if not verbose:
        return
    try:
        from rich.console import Console
        from rich.table import Table
    except ImportError:  # pragma: no cover
        print(title, json.dumps(summary, default=str))
        return
    table = Table(title=title, show_header=False)
    for key in ("src", "dst", "layout", "frames_total", "frames_selected", "frames_kept", "frames_dropped",
                "image_size", "label_set", "classes", "gt_2d_frames", "gt_vertices", "gt_objects",
                "masks_per_frame"):
        if key in summary and summary[key] is not None:
            table.add_row(key, str(summary[key]))
    reasons: Dict[str, int] = {}
    for item in summary.get("dropped", []):
        reasons[item["reason"]] = reasons.get(item["reason"], 0) + 1
    for reason, n in reasons.items():
        table.add_row("dropped", f"{n} × {reason}")
    for w in summary.get("warnings", []):
        table.add_row("warning", w)
    Console().print(table)


def _stem_index(stem: str) -> Tuple[int, str]:
    m = re.search(r"(\d+)$", stem)
    return (int(m.group(1)) if m else -1, stem)


def _list_images(folder: Path, pattern: str = "*") -> List[Path]:
    return sorted([p for p in folder.glob(pattern) if p.suffix in _IMAGE_EXTS], key=lambda p: _stem_index(p.stem))




# ----------------------------------------------------------------------------------------------------------------
# Replica (NICE-SLAM and Semantic-NeRF renderings)
# ----------------------------------------------------------------------------------------------------------------


# ----------------------------------------------------------------------------------------------------------------
# ScanNet++ (DSLR or iPhone, nerfstudio transforms shipped with the dataset)
# ----------------------------------------------------------------------------------------------------------------
