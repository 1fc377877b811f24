"""ScanNet++ (DSLR or iPhone, with the nerfstudio transforms shipped with the dataset) → the cues3d scene layout
(``cues3d convert scannetpp``)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

import cv2
import numpy as np

from cues3d_ns.data.convert.common import (
    DatasetError,
    _frame_entry,
    _image_size,
    _masks_per_frame,
    _prepare_dst,
    _print_summary,
    _select,
    _transforms,
    _vertex_labels_from_groups,
    _vertex_xyz_rgb,
    _write_classes,
    _write_gt_points,
    _write_rgb,
    scale_intrinsics,
)
from cues3d_ns.io import layout as scene_files
from cues3d_ns.io import safe_io
from cues3d_ns.io.ply import read_ply_vertices
from cues3d_ns.io.progress import track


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
    the mesh's; kept under ``cues3d_convert`` for reference). Frames flagged ``is_bad`` are dropped and reported.
    OPENCV (iPhone) distortion parameters are kept.

    GT: ``scans/mesh_aligned_0.05.ply`` vertices with ``scans/segments.json`` + ``scans/segments_anno.json``
    (segGroups as in ScanNet); without them no 3D GT is written (a warning says so).

    Args:
        src: the scene folder, or its ``dslr/`` or ``iphone/`` folder.
        dst: the output scene folder; a non-empty one is only reused if it is an earlier converter output (or with
            ``overwrite``).
        device: "dslr" or "iphone", the capture to convert when ``src`` is the scene folder.
        transforms: the ``transforms.json`` to use (default ``<device>/nerfstudio/transforms.json``; a relative path
            that does not exist is taken relative to the device folder).
        stride: keep one frame per window of ``stride`` frames.
        size: (width, height) of the written images.
        undistort: OPENCV_FISHEYE (DSLR) images are undistorted to a pinhole camera with OpenCV's fisheye model and
            ``balance=0`` — the official ``dslr/undistort.py`` rule; False keeps the fisheye model and its k1..k4
            (nerfstudio supports it).
        include_test_frames: also convert ``test_frames`` (the NVS hold-out images that exist on disk).
        classes: a class list (one name per line, e.g. the benchmark's
            ``metadata/semantic_benchmark/top100_instance.txt``); objects whose raw label is not in it
            (case-insensitive exact match) are unannotated. None: the classes are the scene's own raw labels, sorted.
        gt: write the 3D ground truth.
        overwrite: reuse a non-empty ``dst`` that is not a converter output.
        jpeg_quality: quality of re-encoded JPEG images.
        verbose: show progress bars and print the summary.

    Returns:
        The summary dict (frames written and dropped, image size, undistortion, classes, GT counts, warnings, ...).

    Raises:
        DatasetError: ``src`` is not a ScanNet++ scene, ``transforms`` is missing, images disagree with it, the GT
            files are inconsistent, or ``dst`` is unusable.
    """
    src, dst = Path(src), Path(dst)
    size = (int(size[0]), int(size[1]))
    scene_root, device_dir = _scannetpp_paths(src, device)
    tpath = Path(transforms) if transforms is not None else device_dir / "nerfstudio" / scene_files.TRANSFORMS_FILE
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
        _write_classes(dst, names, [False] + [n in scene_files.STUFF_CLASSES for n in names[1:]])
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
    safe_io.replace_user_file(dst / scene_files.TRANSFORMS_FILE, json.dumps(_transforms(intr, frames, model, distortion, extra), indent=2))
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
