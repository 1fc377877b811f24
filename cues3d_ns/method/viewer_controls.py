"""Cues3D controls in nerfstudio's viewer: click to select an instance, show only it, open-vocabulary query.

nerfstudio collects every ``ViewerElement`` / ``ViewerControl`` it finds on the pipeline's modules, so the
controls live on a parameter-free ``nn.Module`` attached to the model (nothing of it is in the checkpoint).
The selection changes the model's instance renders (``instance_rgb`` / ``instance_overlay`` / ``panoptic_rgb``):
the selected instances keep their colour and the rest are dimmed, or hidden with "show only selected".
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Callable, Dict, List, Optional, Sequence, Tuple

import torch
from torch import Tensor, nn

from nerfstudio.cameras.rays import RayBundle
from nerfstudio.utils.rich_utils import CONSOLE
from nerfstudio.viewer.viewer_elements import ViewerButton, ViewerCheckbox, ViewerClick, ViewerControl, ViewerText

if TYPE_CHECKING:  # pragma: no cover
    from cues3d_ns.method.model import Cues3DModel

DIM = 0.2  # brightness of not-selected instances


@torch.no_grad()
def instance_at_ray(model: "Cues3DModel", origin: Sequence[float], direction: Sequence[float]) -> Dict[str, float]:
    """Render one ray and return the instance it hits: ``{"id", "confidence", "depth"}``."""
    device = model.device
    d = torch.tensor([direction], dtype=torch.float32, device=device)
    d = d / d.norm(dim=-1, keepdim=True)
    bundle = RayBundle(
        origins=torch.tensor([origin], dtype=torch.float32, device=device),
        directions=d,
        pixel_area=torch.full((1, 1), 1e-6, device=device),
        camera_indices=torch.zeros((1, 1), dtype=torch.long, device=device),
    )
    was_training = model.training
    model.eval()
    try:
        out = model(bundle)
    finally:
        model.train(was_training)
    acc = float(out["accumulation"].reshape(-1)[0])
    return {
        "id": int(out["instance_id"].reshape(-1)[0]),
        "confidence": float(out["instance_accumulation"].reshape(-1)[0]) / max(acc, 1e-6),
        "depth": float(out["depth"].reshape(-1)[0]),
    }


def apply_selection(colors: Tensor, ids: Tensor, selected: Sequence[int], only_selected: bool) -> Tensor:
    """Dim (or hide) every pixel whose instance is not selected; no selection leaves colours as they are."""
    if not selected:
        return colors
    mask = torch.isin(ids, torch.tensor(list(selected), device=ids.device, dtype=ids.dtype))[..., None]
    return torch.where(mask, colors, torch.zeros_like(colors) if only_selected else colors * DIM)


class InstanceViewerControls(nn.Module):
    """Viewer GUI for a Cues3D model (see module docstring)."""

    def __init__(self, model: "Cues3DModel", query_fn: Optional[Callable[[str], List[Tuple[int, float]]]] = None) -> None:
        super().__init__()
        # A plain reference (not a submodule): the model owns this module, not the other way round.
        object.__setattr__(self, "_model", model)
        self._query_fn = query_fn
        self.selected: List[int] = []
        self.viewer_control = ViewerControl()
        self.select_button = ViewerButton("Select instance (then click the scene)", cb_hook=self._arm_click)
        self.clear_button = ViewerButton("Clear selection", cb_hook=lambda _: self.set_selection([]))
        self.selected_text = ViewerText("Selected", "none", disabled=True, hint="ID, class and confidence")
        self.only_selected = ViewerCheckbox("Show only selected", False, cb_hook=lambda _: self._rerender())
        self.query_text = ViewerText("Text query (CLIP)", "", cb_hook=self._on_query,
                                     hint="e.g. 'a wooden chair'; needs --pipeline.model.clip-checkpoint")

    # ------------------------------------------------------------------ state used by the renders
    def highlight(self, colors: Tensor, ids: Tensor) -> Tensor:
        return apply_selection(colors, ids, self.selected, bool(self.only_selected.value))

    def set_selection(self, ids: Sequence[int], text: Optional[str] = None) -> None:
        self.selected = [int(i) for i in ids if int(i) > 0]
        self.selected_text.value = text if text is not None else (", ".join(map(str, self.selected)) or "none")
        self._rerender()

    def describe(self, instance_id: int, confidence: float) -> str:
        sem = self._model.semantics
        label = ""
        if sem.has_classes:
            names = sem.class_names
            cls = int(sem.instance_class[instance_id])
            label = f" {names[cls] if cls < len(names) else cls}"
        return f"#{instance_id}{label} (p={confidence:.2f})"

    # ------------------------------------------------------------------ callbacks
    def on_click(self, click: ViewerClick) -> None:
        hit = instance_at_ray(self._model, click.origin, click.direction)
        CONSOLE.print(f"Viewer click → instance {hit['id']} (p={hit['confidence']:.2f})")
        self.set_selection([hit["id"]], self.describe(hit["id"], hit["confidence"]))
        try:
            self.viewer_control.unregister_pointer_cb()
        except Exception:  # noqa: BLE001 - no viewer connected (tests) or already unregistered
            pass

    def _arm_click(self, _button) -> None:
        self.viewer_control.register_pointer_cb("click", self.on_click)

    def _on_query(self, element) -> None:
        text = str(element.value).strip()
        if not text:
            self.set_selection([])
            return
        if self._query_fn is None:
            self.selected_text.value = "no CLIP weights: set --pipeline.model.clip-checkpoint"
            return
        try:
            ranked = self._query_fn(text)[:3]
        except RuntimeError as err:  # no weights / no features: say so in the GUI instead of a traceback
            self.selected_text.value = str(err)
            return
        self.set_selection([i for i, _ in ranked], "; ".join(f"#{i} {s:.2f}" for i, s in ranked) or "no match")

    def _rerender(self) -> None:
        viewer = getattr(self.viewer_control, "viewer", None)
        trigger = getattr(viewer, "_trigger_rerender", None)
        if callable(trigger):
            trigger()
