"""Everything about the input that can be checked before the first training step, is (no nerfstudio imports).

A run is 30k steps; an input that is wrong from the start must stop it *now*, with one line naming the file or
frame and the problem (:class:`~cues3d_ns.io.label_io.LabelDataError`, printed without a traceback), not after the
last step or never. ``Cues3DPipeline`` calls these at construction (ns-train's setup):

- ``check_transforms_cameras`` — the raw ``transforms.json``: every frame's ``transform_matrix`` a finite 4x4,
  intrinsics (``fl_x``, ``fl_y``, ``cx``, ``cy``, ``w``, ``h``, global or per frame) finite and focal lengths / sizes
  positive. Done on the file, before nerfstudio's parser: one NaN pose poisons its pose centring (the mean of all
  camera positions), so afterwards every camera is NaN and the offending frame can no longer be named.
- ``check_camera_arrays`` — the same on the parsed cameras (covers the other dataparsers, e.g. COLMAP).
- ``check_mask_coverage`` — at least one mask pixel in the training set (else phase 1 has nothing to learn and
  phase 2 finds 0 instances); a warning when fewer than 1 % of the pixels are labelled.
- ``check_semantics`` — when the scene has 2D semantic maps and ``classes.txt`` (the post-training vote will use
  them): a map for every training frame, single channel 8/16-bit, at the image's aspect ratio, class ids <
  number of classes; ``classes.txt`` line 0 is ``unlabeled``. These were only read after the last step before,
  where an error cost the voting (and, before the trainer caught it, the final checkpoint).
- ``check_scene_extent`` — the metric size of the camera path against the 3D-mask thresholds (voxel 5 cm, τ_d
  7.5 cm): a warning when the units are probably not metres (COLMAP's arbitrary scale, millimetres).

The check that a resumed label store matches the training cameras is in ``cues3d_ns.method.state.LabelStore`` (it happens while
the checkpoint loads).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from cues3d_ns.io import label_io
from cues3d_ns.io.label_io import LabelDataError

MIN_LABELLED_FRACTION = 0.01
"""Below this fraction of labelled training pixels, warn (phase 1 sees very few labelled rays)."""
UNLABELED_CLASS = "unlabeled"
"""Required name of class 0 in classes.txt (class 0 = no class, never voted for)."""
PLAUSIBLE_EXTENT_M = (0.5, 200.0)
"""Camera-path extent in metres that the default 3D-mask thresholds are meant for (a desk to a building floor)."""

_INTRINSICS = ("fl_x", "fl_y", "cx", "cy", "w", "h")
_POSITIVE = ("fl_x", "fl_y", "w", "h")


# ---------------------------------------------------------------------------------------------------- cameras
def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def check_transforms_cameras(transforms: Path) -> None:
    """Finite poses and intrinsics in a nerfstudio ``transforms.json`` (see the module docstring)."""
    transforms = Path(transforms)
    try:
        # json accepts NaN / Infinity literals, which is exactly what must be caught here.
        meta = json.loads(transforms.read_text())
    except (OSError, ValueError) as err:
        raise LabelDataError(f"{transforms}: cannot parse ({err})") from None
    frames = meta.get("frames")
    if not isinstance(frames, list) or not frames:
        raise LabelDataError(f"{transforms}: no frames")
    for key in _INTRINSICS:
        if key in meta:
            _check_intrinsic(transforms, "", key, meta[key])
    for i, frame in enumerate(frames):
        name = f"frame {i} ({frame.get('file_path', '?')})" if isinstance(frame, dict) else f"frame {i}"
        if not isinstance(frame, dict):
            raise LabelDataError(f"{transforms}: {name} is not an object")
        for key in _INTRINSICS:
            if key in frame:
                _check_intrinsic(transforms, name + " ", key, frame[key])
            elif key in ("fl_x", "fl_y") and key not in meta:
                raise LabelDataError(f"{transforms}: {name} has no {key} (neither per frame nor for all frames)")
        if "transform_matrix" not in frame:
            raise LabelDataError(f"{transforms}: {name} has no transform_matrix")
        try:
            pose = np.asarray(frame["transform_matrix"], dtype=np.float64)
        except (TypeError, ValueError):
            raise LabelDataError(f"{transforms}: {name} transform_matrix is not a 4x4 matrix of numbers") from None
        if pose.shape not in ((4, 4), (3, 4)):
            raise LabelDataError(f"{transforms}: {name} transform_matrix has shape {pose.shape}, expected 4x4")
        if not np.all(np.isfinite(pose)):
            raise LabelDataError(f"{transforms}: {name} transform_matrix is not finite ({_bad_entries(pose)}); "
                                 "one such pose would corrupt nerfstudio's centring of every camera")
        if abs(np.linalg.det(pose[:3, :3])) < 1e-6:
            raise LabelDataError(f"{transforms}: {name} transform_matrix has a degenerate rotation (determinant 0)")


def _check_intrinsic(transforms: Path, where: str, key: str, value: Any) -> None:
    if not _is_number(value) or not math.isfinite(value):
        raise LabelDataError(f"{transforms}: {where}{key} is {value!r}, expected a finite number")
    if key in _POSITIVE and value <= 0:
        raise LabelDataError(f"{transforms}: {where}{key} is {value!r}, expected > 0")


def _bad_entries(matrix: np.ndarray) -> str:
    rows, cols = np.nonzero(~np.isfinite(matrix))
    cells = [f"[{r}][{c}]={matrix[r, c]}" for r, c in zip(rows.tolist(), cols.tolist())]
    return ", ".join(cells[:4]) + (" ..." if len(cells) > 4 else "")


def check_camera_arrays(camera_to_worlds: np.ndarray, fx: np.ndarray, fy: np.ndarray, cx: np.ndarray,
                        cy: np.ndarray, names: Sequence[str], source: str) -> None:
    """Finite (N, 3, 4) poses and finite, positive focal lengths of parsed cameras; the first bad frame named."""
    c2w = np.asarray(camera_to_worlds, dtype=np.float64).reshape(len(names), 3, 4)
    intr = {k: np.asarray(v, dtype=np.float64).reshape(-1) for k, v in (("fx", fx), ("fy", fy), ("cx", cx), ("cy", cy))}
    for i, name in enumerate(names):
        if not np.all(np.isfinite(c2w[i])):
            raise LabelDataError(f"{source}: camera pose of frame {i} ({name}) is not finite after parsing "
                                 f"({_bad_entries(c2w[i])})")
        for k, v in intr.items():
            value = v[i if len(v) > 1 else 0]
            if not math.isfinite(value) or (k in ("fx", "fy") and value <= 0):
                raise LabelDataError(f"{source}: frame {i} ({name}) has {k} = {value}, expected a finite"
                                     + (" positive" if k in ("fx", "fy") else "") + " number")


def check_scene_extent(camera_positions: np.ndarray, metres_per_unit: float, voxel_size: float,
                       match_distance: float) -> Optional[str]:
    """A warning (or None) when the camera path's extent in metres is implausible for the 3D-mask thresholds.

    The extent is the diagonal of the cameras' bounding box. The scene around the cameras is larger, but a room
    capture moves its camera by metres.

    Args:
        camera_positions: (N, 3) camera centres in the input's units (nerfstudio's rescaling undone).
        metres_per_unit: metres per input unit (``--pipeline.metres-per-unit``).
        voxel_size: phase 2's voxel size in metres, quoted in the warning.
        match_distance: phase 2's match distance in metres, quoted in the warning.
    """
    pos = np.asarray(camera_positions, dtype=np.float64).reshape(-1, 3)
    extent = float(np.linalg.norm(pos.max(0) - pos.min(0))) * metres_per_unit if len(pos) else 0.0
    low, high = PLAUSIBLE_EXTENT_M
    if low <= extent <= high:
        return None
    return (f"the training cameras span {extent:.3g} m (input units × --pipeline.metres-per-unit {metres_per_unit:g}); "
            f"phase 2's thresholds (voxel {voxel_size:g} m, match distance {match_distance:g} m) assume a scene of "
            f"{low:g}–{high:g} m. If the poses are not in metres (COLMAP's scale is arbitrary), set "
            "--pipeline.metres-per-unit")


# ---------------------------------------------------------------------------------------------------- masks
def check_mask_coverage(labelled_pixels: int, total_pixels: int, frames: int, where: str) -> Optional[str]:
    """Refuse a training set without a single mask pixel; return a warning below 1 % labelled (else None)."""
    if total_pixels <= 0 or frames <= 0:
        raise LabelDataError(f"{where}: no training frames")
    if labelled_pixels <= 0:
        raise LabelDataError(f"{where}: the instance masks of all {frames} training frames are empty (every pixel "
                             "0 = no mask); Cues3D needs 2D masks to learn instances from")
    fraction = labelled_pixels / total_pixels
    if fraction < MIN_LABELLED_FRACTION:
        return (f"{where}: only {100 * fraction:.2f} % of the training pixels are covered by a mask "
                f"({labelled_pixels} of {total_pixels}); phase 1 will see few labelled rays")
    return None


# ---------------------------------------------------------------------------------------------------- semantics
def semantic_inputs(data: Path, image_filenames: Sequence[Path]) -> Tuple[List[Path], Path]:
    """The semantic map of every training image and the class list, where the post-training vote looks for them."""
    paths = label_io.resolve_label_paths(data, image_filenames, label_io.SEMANTIC_KEY, label_io.SEMANTIC_DIR)
    return paths, label_io.data_root(Path(data)) / label_io.CLASSES_FILE


def check_class_names(classes_file: Path) -> List[str]:
    names = label_io.read_class_names(classes_file)
    if names[0].strip().lower() != UNLABELED_CLASS:
        raise LabelDataError(f"{classes_file}: line 0 is {names[0]!r}; it must be {UNLABELED_CLASS!r} "
                             "(class 0 = no class; line i names class i)")
    return names


def check_semantics(data: Path, image_filenames: Sequence[Path], sizes: Sequence[Tuple[int, int]]) -> Optional[Dict]:
    """Validate the scene's semantic maps + classes.txt for every training frame (see the module docstring).

    Args:
        data: the scene folder or its ``transforms.json``.
        image_filenames: the training images.
        sizes: (height, width) of each training image, in the same order.

    Returns:
        None when the scene has no semantic maps (nothing will be voted with them), else a summary
        ``{"frames", "classes", "classes_file", "warning"}``; ``warning`` is set when maps exist but ``classes.txt``
        does not (the vote is then skipped, which a user should know before training, not after).

    Raises:
        LabelDataError: some training frames lack a semantic map while others have one, a map has a class index
            beyond ``classes.txt``, or a map or ``classes.txt`` is invalid.
    """
    paths, classes_file = semantic_inputs(data, image_filenames)
    present = [p for p in paths if p.is_file()]
    if not present:
        return None
    if not classes_file.is_file():
        return {"frames": len(present), "classes": 0, "classes_file": str(classes_file),
                "warning": f"{classes_file}: missing, so the {len(present)} semantic maps in "
                           f"{present[0].parent} will not be voted with after training (one class name per line, "
                           "line 0 'unlabeled')"}
    names = check_class_names(classes_file)
    missing = [p for p in paths if not p.is_file()]
    if missing:
        more = f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""
        raise LabelDataError(f"{missing[0]}: semantic map file is missing{more}; {len(present)} other training frames "
                             f"have one and {classes_file} exists, so every training frame needs one")
    for path, (height, width) in zip(paths, sizes):
        sem = label_io.fit_to_camera(label_io.read_label_map(path, "semantic map"), height, width, path, "semantic map")
        top = int(sem.max(initial=0))
        if top >= len(names):
            raise LabelDataError(f"{path}: semantic map has class index {top} but {classes_file} lists only "
                                 f"{len(names)} classes (0..{len(names) - 1})")
    return {"frames": len(paths), "classes": len(names), "classes_file": str(classes_file), "warning": None}


# ---------------------------------------------------------------------------------------------------- the pipeline's calls
def check_before_parsing(datamanager_config: Any) -> None:
    """Checks of the raw input that must run before nerfstudio's dataparser (the transforms.json cameras)."""
    data = getattr(datamanager_config, "data", None) or getattr(datamanager_config.dataparser, "data", None)
    if data is None or type(datamanager_config.dataparser).__name__ != "NerfstudioDataParserConfig":
        return  # other dataparsers (COLMAP, ...) are checked on their parsed cameras
    transforms = label_io._transforms_file(Path(data))
    if transforms is not None:
        check_transforms_cameras(transforms)


def check_training_inputs(pipeline: Any, mask_stats: Dict[str, int]) -> List[str]:
    """Every check that needs the parsed training set (cameras, masks, semantics, scale); returns warnings.

    The scale check runs only when the pipeline's thresholds are in metres.

    Args:
        pipeline: a ``Cues3DPipeline`` (duck-typed, so this module imports no nerfstudio).
        mask_stats: what ``label_io.load_instance_maps`` counted while reading the training masks
            (``labelled_pixels`` is used).

    Returns:
        The warnings, possibly none; errors are raised by the checks.
    """
    dm = pipeline.datamanager
    outputs = dm.train_dataparser_outputs
    data = Path(dm.config.dataparser.data)
    names = [str(p) for p in outputs.image_filenames]
    cams = dm.train_dataset.cameras
    check_camera_arrays(cams.camera_to_worlds.cpu().numpy(), cams.fx.cpu().numpy(), cams.fy.cpu().numpy(),
                        cams.cx.cpu().numpy(), cams.cy.cpu().numpy(), names, str(data))
    warnings: List[str] = []
    sizes = dm.train_image_sizes()
    mask_paths = dm.instance_mask_paths()
    folders = {p.parent for p in mask_paths}
    where = f"{next(iter(folders))}" if len(folders) == 1 else f"the instance masks of {data}"
    warning = check_mask_coverage(int(mask_stats.get("labelled_pixels", 0)), sum(h * w for h, w in sizes),
                                  len(sizes), where)
    if warning:
        warnings.append(warning)
    semantics = check_semantics(data, outputs.image_filenames, sizes)
    if semantics and semantics["warning"]:
        warnings.append(semantics["warning"])
    cfg = pipeline.config
    if getattr(cfg, "threshold_units", "metres") == "metres":
        # Thresholds in metres: meaningful only if the poses' units are known. In model units they are relative to
        # nerfstudio's normalised scene (poses scaled to the unit cube) and hold at any capture scale.
        positions = cams.camera_to_worlds[:, :3, 3].cpu().numpy() / float(outputs.dataparser_scale)
        warning = check_scene_extent(positions, cfg.metres_per_unit, cfg.voxel_size, cfg.match_distance)
        if warning:
            warnings.append(warning)
    return warnings


# ---------------------------------------------------------------------------------------------------- what phase 2 loses
PHASE2_LOSS_KEYS = ("instances_dropped", "masks_without_points", "masks_unlabelled", "frames_without_points",
                    "frames_capped", "masks_dropped_at_read")
"""Phase-2 counts that lose information; printed on the console and logged as Phase2/<key> scalars."""


def phase2_losses(mask_maps: Sequence[np.ndarray], mask_frames: Sequence[int], corrected_stats: Dict[str, int],
                  read_stats: Dict[str, int]) -> Dict[str, int]:
    """Count what phase 2 could not keep (pure).

    - ``instances_dropped``: instances beyond U − 1 after disambiguation (their pixels become unlabelled);
    - ``masks_without_points``: 2D masks with no valid pixel (opacity / depth tests), absent from M̃;
    - ``masks_unlabelled``: masks phase 2 left without a label (new ID 0: instances seen in too few views);
    - ``frames_without_points``: training frames with masks of which none has a valid pixel;
    - ``frames_capped`` / ``masks_dropped_at_read``: frames with more than U − 1 masks and the masks dropped
      from them when the masks were read.

    Args:
        mask_maps: per training frame, the (H, W) int mask label map (0 = no mask).
        mask_frames: the frame of every mask that became 3D points.
        corrected_stats: the stats of :func:`cues3d_ns.core.mask_extraction.corrected_maps` (``instances_dropped``,
            ``masks_unlabelled``).
        read_stats: what reading the masks counted (``frames_truncated``, ``masks_dropped``).
    """
    frames_with_points = set(int(f) for f in mask_frames)
    masks_in_maps = 0
    frames_without = 0
    for n, m in enumerate(mask_maps):
        count = int(np.count_nonzero(np.bincount(np.asarray(m).ravel().astype(np.int64))[1:]))
        masks_in_maps += count
        frames_without += int(count > 0 and n not in frames_with_points)
    return {
        "instances_dropped": int(corrected_stats.get("instances_dropped", 0)),
        "masks_without_points": int(max(0, masks_in_maps - len(mask_frames))),
        "masks_unlabelled": int(corrected_stats.get("masks_unlabelled", 0)),
        "frames_without_points": int(frames_without),
        "frames_capped": int(read_stats.get("frames_truncated", 0)),
        "masks_dropped_at_read": int(read_stats.get("masks_dropped", 0)),
    }


def describe_phase2_losses(losses: Dict[str, int], max_ids: int) -> Optional[str]:
    """One console line for the non-zero counts of :func:`phase2_losses` (None when nothing was lost)."""
    parts = []
    if losses["instances_dropped"]:
        parts.append(f"{losses['instances_dropped']} instances beyond U − 1 = {max_ids} (the smallest; their pixels "
                     "are unlabelled in phase 3)")
    if losses["masks_without_points"]:
        parts.append(f"{losses['masks_without_points']} masks without a valid rendered pixel (not in M̃)")
    if losses["masks_unlabelled"]:
        parts.append(f"{losses['masks_unlabelled']} masks of instances seen in too few views (unlabelled in phase 3)")
    if losses["frames_without_points"]:
        parts.append(f"{losses['frames_without_points']} frames without any valid pixel")
    if losses["frames_capped"]:
        parts.append(f"{losses['frames_capped']} frames had more than {max_ids} masks ({losses['masks_dropped_at_read']} "
                     "smallest dropped when read)")
    return "Phase 2 lost: " + "; ".join(parts) if parts else None
