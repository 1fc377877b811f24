"""ScanNet v2 / ScanNet200 → the cues3d scene layout (``cues3d convert scannet``): the .sens stream or a
SensReader export, the 2D label zips and the scan mesh with its aggregation and segments."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, Iterable, List, Optional, Tuple

import cv2
import numpy as np

from cues3d_ns.data.convert.common import (
    TSV_NAME,
    DatasetError,
    LabelSet,
    _apply_lut,
    _frame_entry,
    _image_size,
    _imwrite,
    _list_images,
    _masks_per_frame,
    _prepare_dst,
    _print_summary,
    _read_label,
    _resize_label,
    _scannet_lookups,
    _select,
    _stem_index,
    _transforms,
    _vertex_labels_from_groups,
    _vertex_xyz_rgb,
    _write_classes,
    _write_depth_intrinsics,
    _write_gt_points,
    _write_label,
    _write_rgb,
    _write_sensor_depth,
    opencv_to_opengl,
    read_scannet_tsv,
    scale_intrinsics,
    scannet_label_set,
)
from cues3d_ns.data.sens import SensError, SensFile
from cues3d_ns.io import layout as scene_files
from cues3d_ns.io import safe_io
from cues3d_ns.io.ply import read_ply_vertices
from cues3d_ns.io.progress import track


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

    Without color/ and pose/ in ``src`` the scene's ``<scene>.sens`` is read directly (:mod:`cues3d_ns.data.sens`:
    colour JPEGs, depth, poses and both cameras' intrinsics, frame ``i`` being what SensReader would export as
    ``<i>``), so the SensReader export step is optional. Frames whose pose is missing or not finite (ScanNet marks
    lost tracking with ``-inf``) are dropped and reported.

    Args:
        src: the scene folder, holding ``color/<i>.jpg``, ``pose/<i>.txt`` (camera-to-world, OpenCV),
            ``intrinsic/intrinsic_color.txt`` (+ ``intrinsic_depth.txt``, ``depth/<i>.png``) and optionally
            ``label-filt/<i>.png`` / ``instance-filt/<i>.png``; or, instead of that export, the scene's ``.sens``.
        dst: the output scene folder; a non-empty one is only reused if it is an earlier converter output (or with
            ``overwrite``).
        stride: keep one frame per window of ``stride`` frames.
        size: (width, height) of the written images and label maps.
        label_set: "scannet20" or "scannet200" (:func:`cues3d_ns.data.convert.common.scannet_label_set`).
        label_map: ``scannetv2-labels.combined.tsv`` (default: looked up in ``src``, its parent and grandparent, and
            ``scan_dir``); class GT needs it.
        class_list: the label set's class list (needed for scannet200).
        scan_dir: where the scan files (``<scene>_vh_clean_2.ply``, ``<scene>.aggregation.json``,
            ``<scene>_vh_clean_2.0.010000.segs.json``) are looked up (default ``src``).
        gt: write the 2D and 3D ground truth (False: images and poses only).
        sharpest: take the sharpest valid frame of each window instead of the first.
        overwrite: reuse a non-empty ``dst`` that is not a converter output.
        jpeg_quality: quality of re-encoded JPEG images.
        verbose: show progress bars and print the summary.

    Returns:
        The summary dict (frames written and dropped, image size, intrinsics, label set, GT counts, warnings, ...).

    Raises:
        DatasetError: missing inputs (images, poses, intrinsics, the label map with ``gt``), inconsistent scan files,
            or an unusable ``dst``.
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
                _write_label(dst / scene_files.GT_DIR / scene_files.GT_SEMANTIC_DIR / f"{stem}.png", sem,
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
                _write_label(dst / scene_files.GT_DIR / scene_files.GT_INSTANCE_DIR / f"{stem}.png", ins)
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
        first = next((dst / scene_files.GT_DIR / scene_files.GT_DEPTH_DIR).glob("*.png"))
        _write_depth_intrinsics(dst, _read_matrix(depth_intr), _image_size(first))
    elif gt_depth:
        warnings.append(f"no {depth_intr}: gt/depth is read with the colour intrinsics")

    extra = {"dataset": "scannet", "src": str(src), "stride": stride, "sharpest": sharpest,
             "label_set": labels.name if labels else None, "original_size": list(orig_wh),
             "sens": str(sens.path) if sens is not None else None}
    if sens is not None:
        sens.close()
    safe_io.replace_user_file(dst / scene_files.TRANSFORMS_FILE, json.dumps(_transforms(intr, frames, extra=extra), indent=2))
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
