"""Dataset converters: ScanNet v2 / ScanNet200, Replica and ScanNet++ → the cues3d scene layout.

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
import math
import re
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, Iterable, List, Literal, Optional, Sequence, Tuple

import cv2
import numpy as np

from cues3d_ns.io import safe_io
from cues3d_ns.io.progress import track
from cues3d_ns.data.sens import SensError, SensFile

__all__ = [
    "SCANNET20_IDS",
    "SCANNET20_NAMES",
    "STUFF_NAMES",
    "LabelSet",
    "scannet_label_set",
    "read_scannet_tsv",
    "read_class_list",
    "read_ply_vertices",
    "write_ply_points",
    "opencv_to_opengl",
    "scale_intrinsics",
    "convert_scannet",
    "convert_replica",
    "convert_scannetpp",
    "ConvertScanNet",
    "ConvertReplica",
    "ConvertScanNetpp",
]

# ScanNet v2 20-class benchmark (NYU40 ids and names, as in the benchmark's scannet200_constants.py /
# util_3d.py VALID_CLASS_IDS / CLASS_LABELS).
SCANNET20_IDS: Tuple[int, ...] = (1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 14, 16, 24, 28, 33, 34, 36, 39)
SCANNET20_NAMES: Tuple[str, ...] = (
    "wall", "floor", "cabinet", "bed", "chair", "sofa", "table", "door", "window", "bookshelf", "picture",
    "counter", "desk", "curtain", "refrigerator", "shower curtain", "toilet", "sink", "bathtub", "otherfurniture",
)
# Classes treated as "stuff" (panoptic evaluation), by name, in every label set.
STUFF_NAMES = frozenset({"wall", "floor", "ceiling"})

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
_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2", "ushort": "u2",
    "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4", "float": "f4", "float32": "f4",
    "double": "f8", "float64": "f8",
}


def parse_ply_header(path: Path, data: bytes) -> Tuple[str, List[Tuple[str, int, List[Tuple]]], int]:
    """(format, elements, offset of the body) of a PLY file's bytes.

    Each element is ``(name, count, properties)``; a scalar property is ``(name, type)``, a list property
    ``("list", count type, item type, name)``. Raises :class:`DatasetError` naming ``path`` for a file that is not a
    PLY, an unknown property type or an unsupported format.
    """
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise DatasetError(f"{path}: not a PLY file")
    header = data[:end].decode("ascii", errors="replace").splitlines()
    fmt = None
    elements: List[Tuple[str, int, List[Tuple]]] = []
    for line in header:
        tok = line.split()
        if not tok:
            continue
        if tok[0] == "format":
            fmt = tok[1]
        elif tok[0] == "element":
            elements.append((tok[1], int(tok[2]), []))
        elif tok[0] == "property" and elements:
            if tok[1] == "list":
                elements[-1][2].append(("list", tok[2], tok[3], tok[4]))
            else:
                if tok[1] not in _PLY_TYPES:
                    raise DatasetError(f"{path}: unknown PLY property type {tok[1]!r}")
                elements[-1][2].append((tok[2], tok[1]))
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise DatasetError(f"{path}: unsupported PLY format {fmt!r}")
    return fmt, elements, data.find(b"\n", end) + 1


def read_ply_vertices(path: Path) -> Dict[str, np.ndarray]:
    """The vertex element of a PLY file (ascii, binary little- or big-endian) as ``{property: array}``.

    Faces and other elements after the vertices are ignored. Elements *before* the vertex element are skipped
    when they have only scalar properties (binary) or by line count (ascii).
    """
    path = Path(path)
    data = path.read_bytes()
    fmt, elements, body_start = parse_ply_header(path, data)
    names = [e[0] for e in elements]
    if "vertex" not in names:
        raise DatasetError(f"{path}: no vertex element")
    endian = "<" if fmt == "binary_little_endian" else ">"

    if fmt == "ascii":
        lines = data[body_start:].decode("ascii", errors="replace").splitlines()
        pos = 0
        for name, count, props in elements:
            if name != "vertex":
                pos += count
                continue
            if any(p[0] == "list" for p in props):
                raise DatasetError(f"{path}: list properties in the vertex element are not supported")
            rows = [ln.split() for ln in lines[pos:pos + count]]
            if len(rows) != count or any(len(r) < len(props) for r in rows):
                raise DatasetError(f"{path}: truncated ascii vertex data")
            table = np.array([r[: len(props)] for r in rows], dtype=np.float64).reshape(count, len(props))
            return {p[0]: table[:, i].astype(_PLY_TYPES[p[1]]) for i, p in enumerate(props)}

    offset = body_start
    for name, count, props in elements:
        if any(p[0] == "list" for p in props):
            if name == "vertex":
                raise DatasetError(f"{path}: list properties in the vertex element are not supported")
            raise DatasetError(f"{path}: element {name!r} with list properties comes before the vertices")
        dtype = np.dtype([(p[0], endian + _PLY_TYPES[p[1]]) for p in props])
        if name == "vertex":
            if len(data) < offset + count * dtype.itemsize:
                raise DatasetError(f"{path}: truncated binary vertex data")
            v = np.frombuffer(data, dtype=dtype, count=count, offset=offset)
            return {p[0]: v[p[0]].astype(dtype[p[0]].newbyteorder("=")) for p in props}
        offset += count * dtype.itemsize
    raise AssertionError("unreachable")


def write_ply_points(path: Path, xyz: np.ndarray, rgb: Optional[np.ndarray] = None) -> None:
    """Binary little-endian PLY of points: float x, y, z; uchar red, green, blue (grey when ``rgb`` is None)."""
    from cues3d_ns.io.export import write_ply

    xyz = np.asarray(xyz, dtype=np.float32).reshape(-1, 3)
    rgb = np.full((len(xyz), 3), 128, dtype=np.uint8) if rgb is None else np.asarray(rgb).reshape(-1, 3).astype(np.uint8)
    write_ply(path, {"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2], "red": rgb[:, 0], "green": rgb[:, 1], "blue": rgb[:, 2]})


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
        return [False] + [n in STUFF_NAMES for n in self.names[1:]]

    def class_of_source_id(self) -> Dict[int, int]:
        assert self.source_ids is not None
        return {sid: i + 1 for i, sid in enumerate(self.source_ids)}

    def class_of_name(self) -> Dict[str, int]:
        return {n.lower(): i for i, n in enumerate(self.names) if i > 0}


def read_scannet_tsv(path: Path) -> List[Dict[str, str]]:
    """Rows of ``scannetv2-labels.combined.tsv`` as dicts keyed by the header (id, raw_category, category, count,
    nyu40id, nyu40class, ...), columns found by name so their order does not matter."""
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
    """The ScanNet label set: "scannet20" (embedded) or "scannet200" (needs ``class_list``, e.g. the benchmark's
    ``BenchmarkScripts/ScanNet200/scannet200_constants.py``; the 200-class table is not embedded here)."""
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
        meta_path = dst / "transforms.json"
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
    safe_io.write_text(dst / "classes.txt", "\n".join(names) + "\n")
    (dst / "gt").mkdir(parents=True, exist_ok=True)
    rows = [{"id": i, "name": n, "stuff": bool(s)} for i, (n, s) in enumerate(zip(names, stuff))]
    if benchmark_ids is not None:
        for row, bid in zip(rows, benchmark_ids):
            if bid is not None:
                row["benchmark_id"] = int(bid)
    safe_io.write_text(dst / "gt" / "classes.json", json.dumps(rows, indent=2))


def _write_sensor_depth(dst: Path, stem: str, src, scale_to_mm: float = 1.0) -> None:
    """GT sensor depth for the sensor-depth 3D protocol: ``gt/depth/<stem>.png``, uint16 millimetres, 0 = invalid,
    at the sensor's own resolution (no resize; cues3d eval scales the intrinsics). ``src``: a depth PNG, or the
    depth array itself (a ``.sens`` frame)."""
    out = dst / "gt" / "depth" / f"{stem}.png"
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
    (dst / "gt" / "depth").mkdir(parents=True, exist_ok=True)
    safe_io.write_text(dst / "gt" / "depth" / "intrinsics.json", json.dumps(
        {"fl_x": float(K[0, 0]), "fl_y": float(K[1, 1]), "cx": float(K[0, 2]), "cy": float(K[1, 2]),
         "w": int(size[0]), "h": int(size[1])}, indent=2))


def _write_gt_points(dst: Path, xyz: np.ndarray, rgb: Optional[np.ndarray], labels: np.ndarray,
                     objects: List[Dict[str, Any]]) -> None:
    write_ply_points(dst / "gt" / "points.ply", xyz, rgb)
    safe_io.write_text(dst / "gt" / "points_labels.txt", "\n".join(map(str, labels.astype(np.int64).tolist())) + "\n")
    safe_io.write_text(dst / "gt" / "instances.json", json.dumps(objects, indent=2))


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
    inst = dst / "instances" / f"{stem}.png"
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
# ScanNet v2 / ScanNet200
# ----------------------------------------------------------------------------------------------------------------
def _find_tsv(candidates: Iterable[Path]) -> Optional[Path]:
    for d in candidates:
        p = Path(d) / TSV_NAME
        if p.is_file():
            return p
    return None


def _read_matrix(path: Path) -> np.ndarray:
    try:
        m = np.loadtxt(path, dtype=np.float64)
    except ValueError as err:
        raise DatasetError(f"{path}: not a 4x4 matrix ({err})") from err
    if m.size != 16:
        raise DatasetError(f"{path}: expected a 4x4 matrix, got {m.size} numbers")
    return m.reshape(4, 4)


@dataclass(frozen=True)
class _SensFrame:
    """Frame ``index`` of a .sens stream, named like SensReader's export (``color/<index>.jpg``)."""

    index: int

    @property
    def stem(self) -> str:
        return str(self.index)


def _open_scannet_sens(src: Path) -> Optional[SensFile]:
    """None when ``src`` has the SensReader export (color/ and pose/), else the scene's opened ``.sens``."""
    if (src / "color").is_dir() and (src / "pose").is_dir():
        return None
    cands = [src / f"{src.name}.sens"] + sorted(src.glob("*.sens"))
    path = next((p for p in cands if p.is_file()), None)
    if path is None:
        missing = [str(src / s) for s in ("color", "pose") if not (src / s).is_dir()]
        raise DatasetError(f"{', '.join(missing)}: missing, and no {src.name}.sens in {src} (expected the raw "
                           "scene with its .sens, or the SensReader export: color/, pose/, intrinsic/)")
    try:
        return SensFile(path)
    except SensError as err:
        raise DatasetError(str(err)) from err


def _write_sens_rgb(sens: SensFile, i: int, dst: Path, size: Tuple[int, int], jpeg_quality: int) -> None:
    """A .sens colour frame → ``dst``: its JPEG bytes as they are at the same size (like _write_rgb's copy), else
    decode → INTER_AREA resize → encode."""
    try:
        if sens.header.color_compression == "jpeg" and tuple(sens.header.color_size) == tuple(size):
            safe_io.write_bytes(dst, sens.color_bytes(i), "image")
            return
        img = sens.color(i)
    except SensError as err:
        raise DatasetError(str(err)) from err
    if (img.shape[1], img.shape[0]) != tuple(size):
        img = cv2.resize(img, tuple(size), interpolation=cv2.INTER_AREA)
    _imwrite(dst, img, jpeg_quality)


def convert_scannet(
    src: Path,
    dst: Path,
    stride: int = 1,
    size: Tuple[int, int] = (640, 480),
    label_set: str = "scannet20",
    label_map: Optional[Path] = None,
    class_list: Optional[Path] = None,
    scan_dir: Optional[Path] = None,
    gt: bool = True,
    sharpest: bool = False,
    overwrite: bool = False,
    jpeg_quality: int = 95,
    verbose: bool = True,
) -> Dict[str, Any]:
    """Convert one ScanNet scene (SensReader export + label zips + scan files) to the cues3d layout.

    ``src`` holds ``color/<i>.jpg``, ``pose/<i>.txt`` (camera-to-world, OpenCV), ``intrinsic/intrinsic_color.txt``
    (+ ``intrinsic_depth.txt``, ``depth/<i>.png``) and optionally ``label-filt/<i>.png`` / ``instance-filt/<i>.png``.
    Without color/ and pose/ the scene's ``<scene>.sens`` is read directly (:mod:`cues3d_ns.data.sens`: colour JPEGs,
    depth, poses and both cameras' intrinsics, frame ``i`` being what SensReader would export as ``<i>``), so the
    SensReader export step is optional. The scan files (``<scene>_vh_clean_2.ply``,
    ``<scene>.aggregation.json``, ``<scene>_vh_clean_2.0.010000.segs.json``) are looked up in ``scan_dir``
    (default ``src``). ``label_map`` is ``scannetv2-labels.combined.tsv`` (default: looked up in ``src``, its
    parent and grandparent, and ``scan_dir``); class GT needs it. Frames whose pose is missing or not finite
    (ScanNet marks lost tracking with ``-inf``) are dropped and reported. Returns the summary dict.
    """
    src, dst = Path(src), Path(dst)
    scan_dir = Path(scan_dir) if scan_dir is not None else src
    size = (int(size[0]), int(size[1]))
    sens = _open_scannet_sens(src)
    if sens is None:
        intr_path = src / "intrinsic" / "intrinsic_color.txt"
        if not intr_path.is_file():
            raise DatasetError(f"{intr_path}: missing")
        K = _read_matrix(intr_path)
        images = _list_images(src / "color", "*.jpg") or _list_images(src / "color")
        if not images:
            raise DatasetError(f"{src / 'color'}: no images")
        orig_wh = _image_size(images[0])
    else:  # frame i of the stream stands for SensReader's color/<i>.jpg
        K = sens.header.intrinsic_color.astype(np.float64)
        images = [_SensFrame(i) for i in range(len(sens))]
        if not images:
            raise DatasetError(f"{sens.path}: no frames")
        orig_wh = tuple(sens.header.color_size)
    warnings: List[str] = []

    labels: Optional[LabelSet] = None
    raw_to_class: Dict[str, int] = {}
    id_lut: Optional[np.ndarray] = None
    if gt:
        labels = scannet_label_set(label_set, class_list)
        tsv = Path(label_map) if label_map is not None else _find_tsv([src, src.parent, src.parent.parent, scan_dir])
        if tsv is None:
            raise DatasetError(
                f"no {TSV_NAME} next to {src} (or its parents): pass --label-map PATH "
                "(download-scannet.py --label_map fetches it), or --no-gt to convert images and poses only"
            )
        raw_to_class, id_lut = _scannet_lookups(read_scannet_tsv(tsv), labels)

    poses: Dict[str, Optional[np.ndarray]] = {}

    def valid(img: Path) -> Optional[str]:
        if sens is not None:
            m = sens.pose(img.index)
            return None if np.all(np.isfinite(m)) else "invalid pose (-inf/nan)"
        p = src / "pose" / f"{img.stem}.txt"
        if not p.is_file():
            return "pose file missing"
        if img.stem not in poses:
            try:
                poses[img.stem] = _read_matrix(p)
            except DatasetError:
                poses[img.stem] = None
        m = poses[img.stem]
        if m is None:
            return "pose file unreadable"
        if not np.all(np.isfinite(m)):
            return "invalid pose (-inf/nan)"
        return None

    selected, dropped = _select(images, stride, valid, sharpest, lambda p: p if sens is None else sens.color(p.index),
                                verbose)
    _prepare_dst(dst, overwrite)

    # 3D GT first: it gives the object → class table that also filters the 2D instance maps.
    obj_class: Optional[Dict[int, int]] = None
    gt_vertices = gt_objects = None
    if gt and labels is not None:
        scene = src.name
        plys = [scan_dir / f"{scene}_vh_clean_2.ply"] + sorted(scan_dir.glob("*_vh_clean_2.ply"))
        ply = next((p for p in plys if p.is_file()), None)
        if ply is not None:
            scene = ply.name[: -len("_vh_clean_2.ply")]
            agg = scan_dir / f"{scene}.aggregation.json"
            segs = scan_dir / f"{scene}_vh_clean_2.0.010000.segs.json"
            if agg.is_file() and segs.is_file():
                v = read_ply_vertices(ply)
                xyz, rgb = _vertex_xyz_rgb(v)
                seg_indices = np.asarray(json.loads(segs.read_text())["segIndices"], dtype=np.int64)
                if len(seg_indices) != len(xyz):
                    raise DatasetError(f"{segs}: {len(seg_indices)} segment indices for {len(xyz)} vertices in {ply}")
                groups = json.loads(agg.read_text())["segGroups"]
                vlabels, objects = _vertex_labels_from_groups(
                    seg_indices, groups, lambda lab: raw_to_class.get(lab, 0))
                for o in objects:
                    o["class"] = labels.names[o["class_id"]]
                _write_gt_points(dst, xyz, rgb, vlabels, objects)
                obj_class = {o["instance"]: o["class_id"] for o in objects}
                gt_vertices, gt_objects = int(len(xyz)), int(sum(o["class_id"] > 0 for o in objects))
                unmapped = sorted({o["label"] for o in objects if o["class_id"] == 0 and o["label"] not in raw_to_class})
                if unmapped:
                    warnings.append(f"{len(unmapped)} raw labels not in the label map: {', '.join(unmapped[:5])}")
            else:
                warnings.append(f"no {agg.name} / {segs.name} in {scan_dir}: no 3D GT written")
        else:
            warnings.append(f"no *_vh_clean_2.ply in {scan_dir}: no 3D GT written")

    intr = scale_intrinsics(K[0, 0], K[1, 1], K[0, 2], K[1, 2], orig_wh, size)
    frames, gt2d, gt_depth = [], 0, 0
    for img in track(selected, f"Converting ScanNet frames{' (.sens)' if sens else ''}", enabled=verbose):
        idx = _stem_index(img.stem)[0]
        stem = f"{idx:06d}" if idx >= 0 else img.stem
        rel = f"images/{stem}.jpg"
        if sens is None:
            _write_rgb(img, dst / rel, size, jpeg_quality)
            frames.append(_frame_entry(dst, rel, opencv_to_opengl(poses[img.stem])))
        else:
            _write_sens_rgb(sens, img.index, dst / rel, size, jpeg_quality)
            frames.append(_frame_entry(dst, rel, opencv_to_opengl(sens.pose(img.index).astype(np.float64))))
        if gt and id_lut is not None:
            lab_p, ins_p = src / "label-filt" / f"{img.stem}.png", src / "instance-filt" / f"{img.stem}.png"
            sem = None
            if lab_p.is_file():
                sem = _resize_label(_apply_lut(_read_label(lab_p), id_lut).astype(np.uint16), size)
                _write_label(dst / "gt" / "semantic" / f"{stem}.png", sem,
                             np.uint8 if len(labels.names) <= 256 else np.uint16)
            if ins_p.is_file():
                ins = _resize_label(_read_label(ins_p).astype(np.uint16), size)
                if obj_class is not None:  # objects outside the label set are "none", as in the 3D GT
                    lut = np.zeros(max(int(ins.max()), max(obj_class, default=0)) + 1, dtype=bool)
                    for inst, cls in obj_class.items():
                        lut[inst] = cls > 0
                    ins = np.where(lut[ins], ins, 0)
                elif sem is not None:
                    ins = np.where(sem > 0, ins, 0)
                _write_label(dst / "gt" / "instance" / f"{stem}.png", ins)
            gt2d += int(lab_p.is_file() or ins_p.is_file())
        depth_p = src / "depth" / f"{img.stem}.png"
        if gt and sens is not None:  # raw value / depth_shift = metres; ScanNet's shift 1000 is mm already
            _write_sensor_depth(dst, stem, sens.depth(img.index), 1000.0 / sens.header.depth_shift)
            gt_depth += 1
        elif gt and depth_p.is_file():  # SensReader: uint16 mm at the depth camera's resolution
            _write_sensor_depth(dst, stem, depth_p)
            gt_depth += 1
    if not frames:
        raise DatasetError(f"{src}: no frame with a valid pose")
    depth_intr = src / "intrinsic" / "intrinsic_depth.txt"
    if gt_depth and sens is not None:
        _write_depth_intrinsics(dst, sens.header.intrinsic_depth.astype(np.float64), sens.header.depth_size)
    elif gt_depth and depth_intr.is_file():
        first = next((dst / "gt" / "depth").glob("*.png"))
        _write_depth_intrinsics(dst, _read_matrix(depth_intr), _image_size(first))
    elif gt_depth:
        warnings.append(f"no {depth_intr}: gt/depth is read with the colour intrinsics")

    extra = {"dataset": "scannet", "src": str(src), "stride": stride, "sharpest": sharpest,
             "label_set": labels.name if labels else None, "original_size": list(orig_wh),
             "sens": str(sens.path) if sens is not None else None}
    if sens is not None:
        sens.close()
    safe_io.replace_user_file(dst / "transforms.json", json.dumps(_transforms(intr, frames, extra=extra), indent=2))
    if labels is not None:
        _write_classes(dst, labels.names, labels.stuff, [None] + list(labels.source_ids or []))

    summary = {
        "dataset": "scannet", "src": str(src), "dst": str(dst), "layout": "sens" if sens else "export",
        "frames_total": len(images),
        "frames_selected": len(selected) + len(dropped), "frames_kept": len(frames), "frames_dropped": len(dropped),
        "dropped": [{"frame": p.stem, "reason": r} for p, r in dropped], "image_size": list(size),
        "original_size": list(orig_wh), "intrinsics": intr, "label_set": labels.name if labels else None,
        "classes": len(labels.names) - 1 if labels else 0, "gt_2d_frames": gt2d, "gt_depth_frames": gt_depth,
        "gt_vertices": gt_vertices,
        "gt_objects": gt_objects, "masks_per_frame": _masks_per_frame(dst, frames), "warnings": warnings,
    }
    _print_summary(f"ScanNet → {dst}", summary, verbose)
    return summary


# ----------------------------------------------------------------------------------------------------------------
# Replica (NICE-SLAM and Semantic-NeRF renderings)
# ----------------------------------------------------------------------------------------------------------------
def _detect_replica(src: Path) -> Tuple[str, Path]:
    if (src / "results").is_dir() and (src / "traj.txt").is_file():
        return "nice-slam", src
    for cand in (src, src / "Sequence_1", src / "Sequence_2"):
        if (cand / "rgb").is_dir() and (cand / "traj_w_c.txt").is_file():
            return "semantic-nerf", cand
    raise DatasetError(
        f"{src}: not a Replica sequence (expected NICE-SLAM's results/frame*.jpg + traj.txt, or Semantic-NeRF's "
        "rgb/rgb_*.png + traj_w_c.txt, possibly under Sequence_1/)"
    )


def _read_traj(path: Path) -> np.ndarray:
    rows = np.loadtxt(path, dtype=np.float64, ndmin=2)
    if rows.shape[1] != 16:
        raise DatasetError(f"{path}: expected 16 numbers per line (row-major 4x4 camera-to-world), got {rows.shape[1]}")
    return rows.reshape(-1, 4, 4)


def _replica_class_names(info: Optional[Path]) -> Dict[int, str]:
    """id → name from Replica's ``info_semantic.json`` ("classes": [{"id", "name"}]) or a '<id> <name>' list."""
    if info is None:
        return {}
    info = Path(info)
    if info.suffix == ".json":
        obj = json.loads(info.read_text())
        classes = obj["classes"] if isinstance(obj, dict) else obj
        return {int(c["id"]): str(c["name"]) for c in classes}
    ids, names = read_class_list(info)
    return dict(zip(ids, names))


def convert_replica(
    src: Path,
    dst: Path,
    stride: int = 1,
    size: Tuple[int, int] = (640, 480),
    width: Optional[int] = None,
    height: Optional[int] = None,
    fx: Optional[float] = None,
    fy: Optional[float] = None,
    cx: Optional[float] = None,
    cy: Optional[float] = None,
    hfov: float = 90.0,
    semantic_info: Optional[Path] = None,
    sharpest: bool = False,
    overwrite: bool = False,
    jpeg_quality: int = 95,
    verbose: bool = True,
) -> Dict[str, Any]:
    """Convert a Replica sequence in either common rendering layout (detected automatically):

    * NICE-SLAM / iMAP: ``results/frame%06d.jpg`` (+ ``depth%06d.png``), ``traj.txt`` (one row-major 4x4
      camera-to-world per line, OpenCV axes). Intrinsics from the flags, default NICE-SLAM's Replica camera
      (W=1200, H=680, fx=fy=600, cx=599.5, cy=339.5). No GT labels.
    * Semantic-NeRF: ``[Sequence_1/]rgb/rgb_%d.png``, ``traj_w_c.txt`` (same format),
      ``semantic_class/semantic_class_%d.png``, ``semantic_instance/semantic_instance_%d.png`` (640x480).
      Intrinsics from ``hfov`` (90°): fx = fy = W / 2 / tan(hfov / 2), cx = (W - 1) / 2, cy = (H - 1) / 2,
      unless given. The class ids in the PNGs are renumbered to 1..C in increasing source-id order; names come from
      ``semantic_info`` (Replica's ``info_semantic.json``) or are ``class_<id>``.

    ``cx``/``cy`` (given or default) are in the renderers' pixel-index convention (pixel i's centre at i); the
    transforms.json gets ``cx + 0.5``, ``cy + 0.5`` (nerfstudio's convention, pixel i's centre at i + 0.5), so a
    centred camera has its principal point at exactly W / 2, H / 2.
    """
    src, dst = Path(src), Path(dst)
    size = (int(size[0]), int(size[1]))
    layout, root = _detect_replica(src)
    warnings: List[str] = []
    if layout == "nice-slam":
        images = _list_images(root / "results", "frame*")
        traj = _read_traj(root / "traj.txt")
        W, H = width or 1200, height or 680
        K = (fx if fx is not None else 600.0, fy if fy is not None else 600.0,
             cx if cx is not None else 599.5, cy if cy is not None else 339.5)
    else:
        images = _list_images(root / "rgb", "rgb_*")
        traj = _read_traj(root / "traj_w_c.txt")
        if not images:
            raise DatasetError(f"{root / 'rgb'}: no rgb_*.png images")
        W0, H0 = _image_size(images[0])
        W, H = width or W0, height or H0
        f = W / 2.0 / math.tan(math.radians(hfov) / 2.0)
        K = (fx if fx is not None else f, fy if fy is not None else f,
             cx if cx is not None else (W - 1) / 2.0, cy if cy is not None else (H - 1) / 2.0)
    if not images:
        raise DatasetError(f"{root}: no images")
    # Both renderers (and their configs, e.g. NICE-SLAM's cx: 599.5 for W = 1200) put pixel i's centre at
    # coordinate i, so a centred principal point is (W - 1) / 2. nerfstudio, like COLMAP, puts pixel i's centre at
    # i + 0.5 (rays through u + 0.5): shift by half a pixel, or every ray is off by 0.5 px.
    K = (K[0], K[1], K[2] + 0.5, K[3] + 0.5)
    actual = _image_size(images[0])
    if actual != (W, H):
        raise DatasetError(f"{images[0]}: image is {actual[0]}x{actual[1]} but the intrinsics are for {W}x{H}; "
                           "pass --width/--height/--fx/--fy/--cx/--cy for this rendering")

    def valid(img: Path) -> Optional[str]:
        i = _stem_index(img.stem)[0]
        if i < 0 or i >= len(traj):
            return f"no trajectory row (index {i}, {len(traj)} rows)"
        if not np.all(np.isfinite(traj[i])):
            return "invalid pose (-inf/nan)"
        return None

    selected, dropped = _select(images, stride, valid, sharpest, lambda p: p, verbose)
    if len(images) != len(traj):
        warnings.append(f"{len(images)} images but {len(traj)} trajectory rows")
    _prepare_dst(dst, overwrite)

    class_dir, inst_dir = root / "semantic_class", root / "semantic_instance"
    has_sem = layout == "semantic-nerf" and class_dir.is_dir()
    has_inst = layout == "semantic-nerf" and inst_dir.is_dir()
    sem_path = lambda i: class_dir / f"semantic_class_{i}.png"  # noqa: E731
    inst_path = lambda i: inst_dir / f"semantic_instance_{i}.png"  # noqa: E731

    names, stuff, lut = None, None, None
    if has_sem:  # first pass: which source classes occur in the kept frames
        present = set()
        for img in track(selected, "Replica classes in the frames", enabled=verbose):
            p = sem_path(_stem_index(img.stem)[0])
            if p.is_file():
                present.update(np.unique(_read_label(p)).tolist())
        present.discard(0)
        src_ids = sorted(int(x) for x in present)
        id_names = _replica_class_names(semantic_info)
        names = ["unlabeled"] + [id_names.get(i, f"class_{i}") for i in src_ids]
        stuff = [False] + [n in STUFF_NAMES for n in names[1:]]
        lut = np.zeros(max(src_ids + [0]) + 1, dtype=np.int64)
        lut[src_ids] = np.arange(1, len(src_ids) + 1)

    ext = ".jpg" if layout == "nice-slam" else ".png"
    intr = scale_intrinsics(K[0], K[1], K[2], K[3], (W, H), size)
    frames, gt2d, gt_depth = [], 0, 0
    for img in track(selected, "Converting Replica frames", enabled=verbose):
        i = _stem_index(img.stem)[0]
        stem = f"{i:06d}"
        rel = f"images/{stem}{ext}"
        _write_rgb(img, dst / rel, size, jpeg_quality)
        frames.append(_frame_entry(dst, rel, opencv_to_opengl(traj[i])))
        wrote = False
        if has_sem and sem_path(i).is_file():
            sem = _resize_label(_apply_lut(_read_label(sem_path(i)), lut).astype(np.uint16), size)
            _write_label(dst / "gt" / "semantic" / f"{stem}.png", sem, np.uint8 if len(names) <= 256 else np.uint16)
            wrote = True
        if has_inst and inst_path(i).is_file():
            _write_label(dst / "gt" / "instance" / f"{stem}.png",
                         _resize_label(_read_label(inst_path(i)).astype(np.uint16), size))
            wrote = True
        gt2d += int(wrote)
        # Depth renders (same camera as the colour): Semantic-NeRF's depth/depth_<i>.png are uint16 mm; NICE-SLAM's
        # results/depth<i>.png use png_depth_scale 6553.5 (its Replica config), rescaled to mm here.
        depth_p = (root / "depth" / f"depth_{i}.png" if layout == "semantic-nerf"
                   else root / "results" / f"depth{i:06d}.png")
        if depth_p.is_file():
            _write_sensor_depth(dst, stem, depth_p, 1.0 if layout == "semantic-nerf" else 1000.0 / 6553.5)
            gt_depth += 1
    if not frames:
        raise DatasetError(f"{src}: no frame with a valid pose")
    extra = {"dataset": "replica", "layout": layout, "src": str(src), "stride": stride, "sharpest": sharpest,
             "original_size": [W, H]}
    safe_io.replace_user_file(dst / "transforms.json", json.dumps(_transforms(intr, frames, extra=extra), indent=2))
    if names is not None:
        _write_classes(dst, names, stuff, [None] + src_ids)
    summary = {
        "dataset": "replica", "layout": layout, "src": str(src), "dst": str(dst), "frames_total": len(images),
        "frames_selected": len(selected) + len(dropped), "frames_kept": len(frames), "frames_dropped": len(dropped),
        "dropped": [{"frame": p.stem, "reason": r} for p, r in dropped], "image_size": list(size),
        "original_size": [W, H], "intrinsics": intr, "classes": len(names) - 1 if names else 0,
        "gt_2d_frames": gt2d, "gt_depth_frames": gt_depth, "masks_per_frame": _masks_per_frame(dst, frames),
        "warnings": warnings,
    }
    _print_summary(f"Replica ({layout}) → {dst}", summary, verbose)
    return summary


# ----------------------------------------------------------------------------------------------------------------
# ScanNet++ (DSLR or iPhone, nerfstudio transforms shipped with the dataset)
# ----------------------------------------------------------------------------------------------------------------
def _scannetpp_paths(src: Path, device: str) -> Tuple[Path, Path]:
    """(scene root, device dir) for ``src`` = the scene folder, or its dslr/ or iphone/ folder."""
    if src.name in ("dslr", "iphone") and (src / "nerfstudio").is_dir():
        return src.parent, src
    if (src / device).is_dir():
        return src, src / device
    raise DatasetError(f"{src}: not a ScanNet++ scene (expected {device}/nerfstudio/transforms.json)")


def _resolve_image(device_dir: Path, transforms_dir: Path, file_path: str, undistorted: bool) -> Optional[Path]:
    names = ["undistorted_images", "resized_images", "rgb", "images"] if undistorted else \
        ["resized_images", "rgb", "images", "undistorted_images"]
    cands = [transforms_dir / file_path, device_dir / file_path] + [device_dir / n / file_path for n in names]
    return next((c for c in cands if c.is_file()), None)


def convert_scannetpp(
    src: Path,
    dst: Path,
    device: str = "dslr",
    transforms: Optional[Path] = None,
    stride: int = 1,
    size: Tuple[int, int] = (640, 480),
    undistort: bool = True,
    include_test_frames: bool = True,
    classes: Optional[Path] = None,
    gt: bool = True,
    overwrite: bool = False,
    jpeg_quality: int = 95,
    verbose: bool = True,
) -> Dict[str, Any]:
    """Convert a ScanNet++ scene's DSLR (or iPhone) capture using the nerfstudio ``transforms.json`` it ships.

    Poses are kept as given (nerfstudio/OpenGL convention, in the coordinates of the aligned scan, so the GT mesh
    lines up); ``applied_transform`` / ``applied_scale`` are *not* copied (they would re-map the frame away from
    the mesh's; kept under ``cues3d_convert`` for reference). Frames flagged ``is_bad`` are dropped and reported;
    ``test_frames`` are included with ``include_test_frames`` (the NVS hold-out images that exist on disk).
    OPENCV_FISHEYE (DSLR) images are undistorted to a pinhole camera with OpenCV's fisheye model and
    ``balance=0`` — the official ``dslr/undistort.py`` rule — unless ``undistort=False``, which keeps the fisheye
    model and its k1..k4 (nerfstudio supports it). OPENCV (iPhone) distortion parameters are kept.

    GT: ``scans/mesh_aligned_0.05.ply`` vertices with ``scans/segments.json`` + ``scans/segments_anno.json``
    (segGroups as in ScanNet). ``classes`` is a class list (one name per line, e.g. the benchmark's
    ``metadata/semantic_benchmark/top100_instance.txt``); objects whose raw label is not in it (case-insensitive
    exact match) are unannotated. Without it the classes are the scene's own raw labels, sorted.
    """
    src, dst = Path(src), Path(dst)
    size = (int(size[0]), int(size[1]))
    scene_root, device_dir = _scannetpp_paths(src, device)
    tpath = Path(transforms) if transforms is not None else device_dir / "nerfstudio" / "transforms.json"
    if not tpath.is_file() and not tpath.is_absolute():
        tpath = device_dir / tpath
    if not tpath.is_file():
        raise DatasetError(f"{tpath}: missing")
    meta = json.loads(tpath.read_text())
    undistorted_input = "undistorted" in tpath.name
    raw_frames = [dict(f, _split="train") for f in meta.get("frames", [])]
    if include_test_frames:
        raw_frames += [dict(f, _split="test") for f in meta.get("test_frames", [])]
    raw_frames.sort(key=lambda f: str(f["file_path"]))
    warnings: List[str] = []

    model = str(meta.get("camera_model", "OPENCV"))
    missing_keys = [k for k in ("w", "h", "fl_x", "fl_y", "cx", "cy") if k not in meta]
    if missing_keys:
        raise DatasetError(f"{tpath}: no global {', '.join(missing_keys)} (per-frame intrinsics are not supported)")
    W0, H0 = int(meta["w"]), int(meta["h"])
    fx, fy, cx, cy = (float(meta[k]) for k in ("fl_x", "fl_y", "cx", "cy"))
    remap = None
    distortion: Dict[str, float]
    if model == "OPENCV_FISHEYE":
        D = np.array([float(meta.get(k, 0.0)) for k in ("k1", "k2", "k3", "k4")])
        if undistort:
            Kmat = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float64)
            newK = cv2.fisheye.estimateNewCameraMatrixForUndistortRectify(Kmat, D, (W0, H0), np.eye(3), balance=0.0)
            m1, m2 = cv2.fisheye.initUndistortRectifyMap(Kmat, D, np.eye(3), newK, (W0, H0), cv2.CV_32FC1)
            remap = (m1, m2)
            fx, fy, cx, cy = float(newK[0, 0]), float(newK[1, 1]), float(newK[0, 2]), float(newK[1, 2])
            model, distortion = "OPENCV", {"k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0}
        else:
            distortion = {k: float(v) for k, v in zip(("k1", "k2", "k3", "k4"), D)}
    elif model in ("OPENCV", "PINHOLE", "SIMPLE_PINHOLE"):
        distortion = {k: float(meta.get(k, 0.0)) for k in ("k1", "k2", "p1", "p2")}
        model = "OPENCV"
    else:
        raise DatasetError(f"{tpath}: camera model {model!r} is not supported (OPENCV, OPENCV_FISHEYE, PINHOLE)")

    resolved: Dict[int, Path] = {}

    def valid(i: int) -> Optional[str]:
        fr = raw_frames[i]
        if fr.get("is_bad", False):
            return "flagged is_bad"
        p = _resolve_image(device_dir, tpath.parent, str(fr["file_path"]), undistorted_input)
        if p is None:
            return "image missing"
        m = np.asarray(fr.get("transform_matrix"), dtype=np.float64)
        if m.shape != (4, 4) or not np.all(np.isfinite(m)):
            return "invalid pose"
        resolved[i] = p
        return None

    sel_idx, dropped_idx = _select(list(range(len(raw_frames))), stride, valid, False, None, verbose)
    if not sel_idx:
        raise DatasetError(f"{tpath}: no usable frame")
    first = _image_size(resolved[sel_idx[0]])
    if first != (W0, H0):
        raise DatasetError(f"{resolved[sel_idx[0]]}: image is {first[0]}x{first[1]}, transforms say {W0}x{H0}")
    _prepare_dst(dst, overwrite)

    frames = []
    for i in track(sel_idx, f"Converting ScanNet++ {device_dir.name} frames", enabled=verbose):
        fr, img = raw_frames[i], resolved[i]
        ext = ".png" if img.suffix.lower() == ".png" else ".jpg"
        rel = f"images/{Path(fr['file_path']).stem}{ext}"
        _write_rgb(img, dst / rel, size, jpeg_quality, remap)
        frames.append(_frame_entry(dst, rel, np.asarray(fr["transform_matrix"], dtype=np.float64)))
    stems = [Path(f["file_path"]).stem for f in frames]
    if len(set(stems)) != len(stems):
        raise DatasetError(f"{tpath}: image names are not unique by stem")

    names: Optional[List[str]] = None
    gt_vertices = gt_objects = None
    scans = scene_root / "scans"
    mesh, segs, anno = scans / "mesh_aligned_0.05.ply", scans / "segments.json", scans / "segments_anno.json"
    if gt and mesh.is_file() and segs.is_file() and anno.is_file():
        groups = json.loads(anno.read_text())["segGroups"]
        if classes is not None:
            names = ["unlabeled"] + [ln.strip() for ln in Path(classes).read_text().splitlines() if ln.strip()]
        else:
            names = ["unlabeled"] + sorted({str(g.get("label", "")) for g in groups if g.get("label")})
        by_name = {n.lower(): i for i, n in enumerate(names) if i > 0}
        v = read_ply_vertices(mesh)
        xyz, rgb = _vertex_xyz_rgb(v)
        seg_indices = np.asarray(json.loads(segs.read_text())["segIndices"], dtype=np.int64)
        if len(seg_indices) != len(xyz):
            raise DatasetError(f"{segs}: {len(seg_indices)} segment indices for {len(xyz)} vertices in {mesh}")
        vlabels, objects = _vertex_labels_from_groups(seg_indices, groups, lambda lab: by_name.get(lab.lower(), 0))
        for o in objects:
            o["class"] = names[o["class_id"]]
        _write_gt_points(dst, xyz, rgb, vlabels, objects)
        _write_classes(dst, names, [False] + [n in STUFF_NAMES for n in names[1:]])
        gt_vertices, gt_objects = int(len(xyz)), int(sum(o["class_id"] > 0 for o in objects))
    elif gt:
        warnings.append(f"no {mesh.name} + {segs.name} + {anno.name} in {scans}: no 3D GT written")

    intr = scale_intrinsics(fx, fy, cx, cy, (W0, H0), size)
    extra = {"dataset": "scannetpp", "device": device_dir.name, "src": str(src), "transforms": str(tpath),
             "stride": stride, "undistorted": remap is not None, "original_size": [W0, H0],
             "splits": {Path(raw_frames[i]["file_path"]).stem: raw_frames[i]["_split"] for i in sel_idx}}
    for key in ("applied_transform", "applied_scale"):
        if key in meta:
            extra[f"source_{key}"] = meta[key]
    safe_io.replace_user_file(dst / "transforms.json", json.dumps(_transforms(intr, frames, model, distortion, extra), indent=2))
    summary = {
        "dataset": "scannetpp", "layout": device_dir.name, "src": str(src), "dst": str(dst),
        "frames_total": len(raw_frames), "frames_selected": len(sel_idx) + len(dropped_idx),
        "frames_kept": len(frames), "frames_dropped": len(dropped_idx),
        "dropped": [{"frame": Path(raw_frames[i]["file_path"]).stem, "reason": r} for i, r in dropped_idx],
        "image_size": list(size), "original_size": [W0, H0], "intrinsics": intr, "camera_model": model,
        "undistorted": remap is not None, "classes": len(names) - 1 if names else 0, "gt_vertices": gt_vertices,
        "gt_objects": gt_objects, "masks_per_frame": _masks_per_frame(dst, frames), "warnings": warnings,
    }
    _print_summary(f"ScanNet++ ({device_dir.name}) → {dst}", summary, verbose)
    return summary


# ----------------------------------------------------------------------------------------------------------------
# CLI commands (tyro turns each field docstring into --help; wired by cues3d_ns.cli)
# ----------------------------------------------------------------------------------------------------------------
def _size(width: int, height: int) -> Tuple[int, int]:
    return (int(width), int(height))


@dataclass
class ConvertScanNet:
    """Convert a ScanNet v2 / ScanNet200 scene (its .sens or SensReader export + label zips + scan files) to the cues3d layout."""

    src: Path
    """Scene folder scans/<scene>/ with <scene>.sens (read directly) or its SensReader export color/, pose/, intrinsic/ [depth/]; optionally label-filt/, instance-filt/."""
    dst: Path
    """Output scene folder (transforms.json, images/, gt/, classes.txt)."""
    stride: int = 1
    """Keep one frame in every STRIDE frames (ScanNet runs at 30 fps; 10 is a common choice, see docs/datasets.md)."""
    sharpest: bool = False
    """Keep the sharpest frame (variance of the Laplacian) of each STRIDE window instead of the first."""
    width: int = 640
    """Output image width (the paper scales every image to 640x480)."""
    height: int = 480
    """Output image height."""
    label_set: Literal["scannet20", "scannet200"] = "scannet20"
    """Class set of the GT: scannet20 (embedded) or scannet200 (needs --class-list)."""
    label_map: Optional[Path] = None
    """scannetv2-labels.combined.tsv (default: looked up next to the scene and two folders up)."""
    class_list: Optional[Path] = None
    """For scannet200: the benchmark's scannet200_constants.py, or an '<id> <name>' list in the TSV's id space."""
    scan_dir: Optional[Path] = None
    """Folder with <scene>_vh_clean_2.ply, <scene>.aggregation.json, <scene>_vh_clean_2.0.010000.segs.json (default: SRC)."""
    gt: bool = True
    """Write GT (2D maps, labelled vertices, classes); --no-gt converts images and poses only."""
    overwrite: bool = False
    """Write into a non-empty DST that is not an earlier cues3d convert output."""

    def main(self) -> None:
        convert_scannet(self.src, self.dst, stride=self.stride, size=_size(self.width, self.height),
                        label_set=self.label_set, label_map=self.label_map, class_list=self.class_list,
                        scan_dir=self.scan_dir, gt=self.gt, sharpest=self.sharpest, overwrite=self.overwrite)


@dataclass
class ConvertReplica:
    """Convert a Replica sequence (NICE-SLAM results/ + traj.txt, or Semantic-NeRF Sequence_N/) to the cues3d layout."""

    src: Path
    """Sequence folder: NICE-SLAM's Replica/<scene>/ or Semantic-NeRF's <scene>/[Sequence_1/]."""
    dst: Path
    """Output scene folder."""
    stride: int = 1
    """Keep one frame in every STRIDE frames."""
    sharpest: bool = False
    """Keep the sharpest frame of each STRIDE window instead of the first."""
    width: int = 640
    """Output image width."""
    height: int = 480
    """Output image height."""
    source_width: Optional[int] = None
    """Width the intrinsics refer to (default: 1200 for NICE-SLAM, the image width for Semantic-NeRF)."""
    source_height: Optional[int] = None
    """Height the intrinsics refer to (default: 680 for NICE-SLAM, the image height for Semantic-NeRF)."""
    fx: Optional[float] = None
    """Focal length x in source pixels (default: 600 NICE-SLAM; from --hfov for Semantic-NeRF)."""
    fy: Optional[float] = None
    """Focal length y in source pixels (default: as fx)."""
    cx: Optional[float] = None
    """Principal point x, pixel i's centre at i as in the renderers' configs (default: 599.5 NICE-SLAM; (W-1)/2 Semantic-NeRF); written +0.5 (nerfstudio convention)."""
    cy: Optional[float] = None
    """Principal point y, same convention (default: 339.5 NICE-SLAM; (H-1)/2 Semantic-NeRF); written +0.5."""
    hfov: float = 90.0
    """Horizontal field of view in degrees of the Semantic-NeRF renderings."""
    semantic_info: Optional[Path] = None
    """Replica's info_semantic.json (class names for Semantic-NeRF's semantic_class ids)."""
    overwrite: bool = False
    """Write into a non-empty DST that is not an earlier cues3d convert output."""

    def main(self) -> None:
        convert_replica(self.src, self.dst, stride=self.stride, size=_size(self.width, self.height),
                        width=self.source_width, height=self.source_height, fx=self.fx, fy=self.fy, cx=self.cx,
                        cy=self.cy, hfov=self.hfov, semantic_info=self.semantic_info, sharpest=self.sharpest,
                        overwrite=self.overwrite)


@dataclass
class ConvertScanNetpp:
    """Convert a ScanNet++ scene (DSLR or iPhone nerfstudio transforms + scans/ annotations) to the cues3d layout."""

    src: Path
    """Scene folder data/<scene_id>/ (with dslr/, iphone/, scans/), or its dslr/ or iphone/ folder."""
    dst: Path
    """Output scene folder."""
    device: Literal["dslr", "iphone"] = "dslr"
    """dslr or iphone."""
    transforms: Optional[Path] = None
    """transforms file (default DEVICE/nerfstudio/transforms.json; e.g. nerfstudio/transforms_undistorted.json)."""
    stride: int = 1
    """Keep one frame in every STRIDE frames."""
    width: int = 640
    """Output image width."""
    height: int = 480
    """Output image height."""
    undistort: bool = True
    """Undistort OPENCV_FISHEYE (DSLR) images to pinhole (official balance=0 rule); --no-undistort keeps the fisheye model."""
    include_test_frames: bool = True
    """Also convert the transforms' test_frames (those whose images exist)."""
    classes: Optional[Path] = None
    """Class list, one name per line (e.g. metadata/semantic_benchmark/top100_instance.txt); default: the scene's labels."""
    gt: bool = True
    """Write the labelled GT vertices from scans/."""
    overwrite: bool = False
    """Write into a non-empty DST that is not an earlier cues3d convert output."""

    def main(self) -> None:
        convert_scannetpp(self.src, self.dst, device=self.device, transforms=self.transforms, stride=self.stride,
                          size=_size(self.width, self.height), undistort=self.undistort,
                          include_test_frames=self.include_test_frames, classes=self.classes, gt=self.gt,
                          overwrite=self.overwrite)
