"""Replica (NICE-SLAM and Semantic-NeRF renderings) → the cues3d scene layout (``cues3d convert replica``)."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

import numpy as np

from cues3d_ns.data.convert.common import (
    DatasetError,
    _apply_lut,
    _frame_entry,
    _image_size,
    _list_images,
    _masks_per_frame,
    _prepare_dst,
    _print_summary,
    _read_label,
    _resize_label,
    _select,
    _stem_index,
    _transforms,
    _write_classes,
    _write_label,
    _write_rgb,
    _write_sensor_depth,
    opencv_to_opengl,
    read_class_list,
    scale_intrinsics,
)
from cues3d_ns.io import layout as scene_files
from cues3d_ns.io import safe_io
from cues3d_ns.io.progress import track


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

    Args:
        src: the sequence folder (either layout).
        dst: the output scene folder; a non-empty one is only reused if it is an earlier converter output (or with
            ``overwrite``).
        stride: keep one frame per window of ``stride`` frames.
        size: (width, height) of the written images and label maps.
        width: width of the rendering the intrinsics refer to (default: the layout's camera / the images' size);
            must equal the images' width.
        height: height of the rendering, likewise.
        fx: focal length in pixels (default: the layout's, see above).
        fy: focal length in pixels (default: the layout's).
        cx: principal point in the renderers' convention (default: the layout's).
        cy: principal point in the renderers' convention (default: the layout's).
        hfov: horizontal field of view in degrees for the Semantic-NeRF layout.
        semantic_info: Replica's ``info_semantic.json`` for the class names.
        sharpest: take the sharpest valid frame of each window instead of the first.
        overwrite: reuse a non-empty ``dst`` that is not a converter output.
        jpeg_quality: quality of re-encoded JPEG images.
        verbose: show progress bars and print the summary.

    Returns:
        The summary dict (frames written and dropped, image size, intrinsics, classes, warnings, ...).

    Raises:
        DatasetError: no images, images whose size differs from the intrinsics', or an unusable ``dst``.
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
        stuff = [False] + [n in scene_files.STUFF_CLASSES for n in names[1:]]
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
            _write_label(dst / scene_files.GT_DIR / scene_files.GT_SEMANTIC_DIR / f"{stem}.png", sem, np.uint8 if len(names) <= 256 else np.uint16)
            wrote = True
        if has_inst and inst_path(i).is_file():
            _write_label(dst / scene_files.GT_DIR / scene_files.GT_INSTANCE_DIR / f"{stem}.png",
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
    safe_io.replace_user_file(dst / scene_files.TRANSFORMS_FILE, json.dumps(_transforms(intr, frames, extra=extra), indent=2))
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
