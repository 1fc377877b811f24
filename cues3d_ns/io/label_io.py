"""Reading and validating the per-image 2D label maps users give us (no nerfstudio imports).

Layout (README "Data"): each frame of ``transforms.json`` may name ``instance_file_path`` /
``semantic_file_path``; otherwise ``instances/<image stem>.png`` and ``semantics/<image stem>.png`` next to the
images are used. Instance maps are single-channel 8/16-bit PNGs, 0 = no mask, IDs arbitrary per image.

Everything here fails *before training starts* with a :class:`LabelDataError` that names the file and what is
wrong, because an error from deep inside torch twenty minutes into a run is useless to a user. Files are only
ever read, never written.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Dict, Iterable, List, Optional, Sequence, Tuple

import cv2
import numpy as np

from cues3d_ns.io import layout

LOGGER = logging.getLogger(__name__)

# The keys and folders of the label maps (defined in layout, named here for the readers below and old imports).
INSTANCE_KEY, SEMANTIC_KEY = layout.INSTANCE_KEY, layout.SEMANTIC_KEY
INSTANCE_DIR, SEMANTIC_DIR = layout.INSTANCE_DIR, layout.SEMANTIC_DIR
CLASSES_FILE = layout.CLASSES_FILE


class LabelDataError(ValueError):
    """A user-supplied label map is missing or malformed. The message names the file and the problem."""


def _transforms_file(data: Path) -> Optional[Path]:
    if data.suffix == ".json" and data.is_file():
        return data
    candidate = data / layout.TRANSFORMS_FILE
    return candidate if candidate.is_file() else None


def data_root(data: Path) -> Path:
    """The scene folder, whether ``--data`` names the folder or its ``transforms.json``."""
    return data.parent if data.suffix == ".json" else data


def frame_label_paths(data: Path, key: str) -> Dict[str, Path]:
    """Map image *stem* → label path declared by ``transforms.json`` frames under ``key`` (empty if none)."""
    transforms = _transforms_file(data)
    if transforms is None:
        return {}
    try:
        meta = json.loads(transforms.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise LabelDataError(f"{transforms}: cannot parse ({err})") from err
    root = transforms.parent
    out: Dict[str, Path] = {}
    for frame in meta.get("frames", []):
        if key in frame and "file_path" in frame:
            out[Path(frame["file_path"]).stem] = root / frame[key]
    return out


def resolve_label_paths(
    data: Path, image_filenames: Sequence[Path], key: str = INSTANCE_KEY, folder: str = INSTANCE_DIR
) -> List[Path]:
    """The label file of every image: the frame's ``key`` if declared, else ``<scene>/<folder>/<stem>.png``.

    Matching is by image stem, which the layout already requires to be unique (``instances/<image stem>.png``).

    Args:
        data: the scene folder or its ``transforms.json``.
        image_filenames: the images, in dataset order.
        key: the ``transforms.json`` frame key that declares a label path (instance or semantic).
        folder: the scene's label folder used when a frame declares none.

    Returns:
        One label path per image, in the order of ``image_filenames`` (not checked for existence).

    Raises:
        LabelDataError: two images share a stem.
    """
    stems = [Path(p).stem for p in image_filenames]
    if len(set(stems)) != len(stems):
        dup = sorted({s for s in stems if stems.count(s) > 1})[:5]
        raise LabelDataError(f"image file names are not unique by stem ({', '.join(dup)}); label maps are matched by stem")
    declared = frame_label_paths(data, key)
    root = data_root(data)
    return [declared.get(stem, root / folder / f"{stem}.png") for stem in stems]


def has_labels(data: Path, image_filenames: Sequence[Path], key: str, folder: str) -> bool:
    """True when at least one image has a label file of this kind (used for the optional semantics)."""
    return any(p.is_file() for p in resolve_label_paths(data, image_filenames, key, folder))


def read_label_map(path: Path, what: str = "instance mask") -> np.ndarray:
    """Read one single-channel 8/16-bit label PNG as a 2D integer array, or raise :class:`LabelDataError`."""
    path = Path(path)
    if not path.is_file():
        raise LabelDataError(f"{path}: {what} file is missing")
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise LabelDataError(f"{path}: {what} file is unreadable (not an image, or corrupt)")
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[..., 0]
    if image.ndim != 2:
        channels = image.shape[2]
        raise LabelDataError(
            f"{path}: {what} has {channels} channels ({'RGB' if channels == 3 else 'RGBA' if channels == 4 else 'multi-channel'}); "
            "it must be a single-channel 8/16-bit label image with one integer ID per pixel (0 = none)"
        )
    if image.dtype not in (np.uint8, np.uint16):
        raise LabelDataError(f"{path}: {what} has pixel type {image.dtype}; expected 8- or 16-bit unsigned integers")
    return image


def fit_to_camera(label: np.ndarray, height: int, width: int, path: Path, what: str = "instance mask") -> np.ndarray:
    """Resize a label map to the camera resolution with nearest neighbour (never interpolating IDs).

    A map of the image's own size passes through; a map at another resolution with the same aspect ratio (the
    images were downscaled, or the segmenter ran at a lower resolution) is resized; anything else is an error.

    Args:
        label: (h, w) int label map.
        height: the camera's image height in pixels.
        width: the camera's image width in pixels.
        path: the label file, for the error message.
        what: what the map is, for the error message.

    Raises:
        LabelDataError: the aspect ratios differ by more than one pixel of rounding.
    """
    h, w = label.shape
    if (h, w) == (height, width):
        return label
    # Same aspect ratio up to one pixel of rounding at the camera resolution.
    if abs(h * width / w - height) > 1.0:
        raise LabelDataError(
            f"{path}: {what} is {w}x{h} but its image is {width}x{height} (different aspect ratio); "
            "label maps must be pixel-aligned with their images"
        )
    return cv2.resize(label, (width, height), interpolation=cv2.INTER_NEAREST)


def compact_instance_ids(label: np.ndarray, max_ids: int) -> Tuple[np.ndarray, int]:
    """Renumber a per-image instance map to 1..T (largest mask first), keeping at most ``max_ids`` masks.

    Ordering by area (ties: increasing original ID) makes the result independent of the arbitrary IDs the segmenter
    chose.

    Args:
        label: int instance map, 0 = no mask.
        max_ids: the most masks kept.

    Returns:
        The int16 compact map and the number of masks dropped (smallest first; their pixels become 0).
    """
    ids, inverse, counts = np.unique(label.ravel(), return_inverse=True, return_counts=True)
    is_mask = ids != 0
    mask_idx = np.nonzero(is_mask)[0]
    # Stable sort by decreasing area; ties keep increasing original ID, so results are deterministic.
    order = mask_idx[np.argsort(-counts[mask_idx], kind="stable")]
    new_ids = np.zeros(len(ids), dtype=np.int64)
    kept = order[:max_ids]
    new_ids[kept] = np.arange(1, len(kept) + 1)
    dropped = max(0, len(order) - max_ids)
    return new_ids[inverse].reshape(label.shape).astype(np.int16), dropped


def load_instance_maps(
    paths: Sequence[Path],
    sizes: Sequence[Tuple[int, int]],
    max_ids: int,
    progress: Iterable | None = None,
) -> Tuple[List[np.ndarray], Dict[str, int]]:
    """Read, validate, resize and compact the instance map of every training image.

    Args:
        paths: one label file per image.
        sizes: the (height, width) of each image's camera, as training sees it.
        max_ids: the most masks an image may keep (U - 1; slot 0 is "empty").
        progress: optional wrapper for the iteration (e.g. a rich progress ``track``).

    Returns:
        (list of int16 maps, stats with ``frames``, ``masks``, ``frames_truncated``, ``masks_dropped``).
    """
    maps: List[np.ndarray] = []
    stats = {"frames": 0, "masks": 0, "frames_truncated": 0, "masks_dropped": 0, "labelled_pixels": 0}
    items = list(zip(paths, sizes))
    iterator = progress(items) if progress is not None else items
    for path, (height, width) in iterator:
        raw = fit_to_camera(read_label_map(path), height, width, path)
        compact, dropped = compact_instance_ids(raw, max_ids)
        if dropped:
            if stats["frames_truncated"] == 0:  # say it once, not once per frame
                LOGGER.warning(
                    "%s has more than %d masks; keeping the %d largest (further frames like this are only counted)",
                    path, max_ids, max_ids,
                )
            stats["frames_truncated"] += 1
            stats["masks_dropped"] += dropped
        maps.append(compact)
        stats["frames"] += 1
        stats["masks"] += int(compact.max())
        stats["labelled_pixels"] += int((compact > 0).sum())
    return maps, stats


def read_class_names(path: Path) -> List[str]:
    """``classes.txt``: one name per line, line i is class i, line 0 is 'unlabeled'."""
    if not Path(path).is_file():
        raise LabelDataError(f"{path}: class list is missing")
    names = [line.strip() for line in Path(path).read_text().splitlines()]
    while names and not names[-1]:
        names.pop()
    if not names:
        raise LabelDataError(f"{path}: class list is empty")
    return names
