"""``cues3d masks {import,sam}``: 2D instance masks into a scene's instances/."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Optional

from cues3d_ns.data.masks import DEFAULT_MIN_AREA_FRAC, import_masks, run_sam


@dataclass
class MasksImport:
    """Import saved 2D masks (CropFormer, SAM amg.py, or label PNGs) as DATA/instances/<stem>.png."""

    format: Literal["cropformer", "sam", "png"]
    """Source format: cropformer (<stem>.png id map or .npz pred_masks/pred_scores), sam (amg.py folders or coco_rle json), png (id or colour maps)."""
    src: Path
    """Folder with one output per image, named by the image stem."""
    data: Path
    """Scene folder (with transforms.json) to write instances/ into."""
    min_area_frac: float = DEFAULT_MIN_AREA_FRAC
    """Drop masks smaller than this fraction of the image (before and after overlap resolution)."""
    score_key: str = "predicted_iou"
    """SAM: the metadata/annotation field used as score (predicted_iou or stability_score)."""
    overwrite: bool = False
    """Replace existing DATA/instances/<stem>.png files."""
    allow_missing: bool = False
    """Write empty masks for images without a source file instead of stopping."""

    def main(self) -> None:
        import_masks(self.format, self.src, self.data, min_area_frac=self.min_area_frac, score_key=self.score_key,
                     overwrite=self.overwrite, allow_missing=self.allow_missing)


@dataclass
class MasksSam:
    """Run SAM's automatic mask generator (local checkpoint, no download) on every image and write DATA/instances/."""

    data: Path
    """Scene folder (with transforms.json)."""
    checkpoint: Path
    """Local SAM checkpoint (e.g. sam_vit_b_01ec64.pth)."""
    model_type: Literal["vit_b", "vit_l", "vit_h"] = "vit_b"
    """vit_b, vit_l or vit_h (must match the checkpoint)."""
    points_per_side: int = 32
    """Grid of point prompts per image side."""
    points_per_batch: int = 64
    """Prompts run at once (lower it if memory is short)."""
    pred_iou_thresh: float = 0.88
    """SAM's predicted-IoU filter."""
    stability_score_thresh: float = 0.95
    """SAM's stability-score filter."""
    device: Optional[str] = None
    """cpu or cuda (default: cuda when torch sees a GPU)."""
    min_area_frac: float = DEFAULT_MIN_AREA_FRAC
    """Drop masks smaller than this fraction of the image."""
    overwrite: bool = False
    """Replace existing DATA/instances/<stem>.png files (without it, a rerun resumes an unfinished run with the same settings)."""

    def main(self) -> None:
        run_sam(self.data, self.checkpoint, model_type=self.model_type, points_per_side=self.points_per_side,
                device=self.device, min_area_frac=self.min_area_frac, pred_iou_thresh=self.pred_iou_thresh,
                stability_score_thresh=self.stability_score_thresh, points_per_batch=self.points_per_batch,
                overwrite=self.overwrite)
