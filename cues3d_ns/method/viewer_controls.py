"""Cues3D controls in nerfstudio's viewer: click to select an instance, show only it, open-vocabulary query.

nerfstudio collects every ``ViewerElement`` / ``ViewerControl`` it finds on the pipeline's modules, so the
controls live on a parameter-free ``nn.Module`` attached to the model (nothing of it is in the checkpoint).
The selection changes the model's instance renders (``instance_rgb`` / ``instance_overlay`` / ``panoptic_rgb``):
the selected instances keep their colour and the rest are dimmed, or hidden with "show only selected".

The controls never name the model: the model hands in three callables, ``pick`` (a viewer click's ray → the
instance it hits), ``describe`` (an instance and its confidence → the label shown) and ``query`` (a text → ranked
instances).
"""

from __future__ import annotations

from typing import Callable, Dict, List, Optional, Sequence, Tuple

import torch
from torch import Tensor, nn

from nerfstudio.utils.rich_utils import CONSOLE
from nerfstudio.viewer.viewer_elements import ViewerButton, ViewerCheckbox, ViewerClick, ViewerControl, ViewerText

DIM = 0.2  # brightness of not-selected instances


def apply_selection(colors: Tensor, ids: Tensor, selected: Sequence[int], only_selected: bool) -> Tensor:
    """Dim (or hide) every pixel whose instance is not selected; no selection leaves colours as they are."""
    if not selected:
        return colors
    mask = torch.isin(ids, torch.tensor(list(selected), device=ids.device, dtype=ids.dtype))[..., None]
    return torch.where(mask, colors, torch.zeros_like(colors) if only_selected else colors * DIM)


class InstanceViewerControls(nn.Module):
    """Viewer GUI for a Cues3D model (see module docstring)."""

    def __init__(self, pick: Callable[[Sequence[float], Sequence[float]], Dict[str, float]],
                 describe: Callable[[int, float], str],
                 query: Optional[Callable[[str], List[Tuple[int, float]]]] = None) -> None:
        """Args:
            pick: ``(origin, direction)`` of a clicked ray → ``{"id", "confidence", "depth"}`` of the instance it hits.
            describe: ``(instance id, confidence)`` → the text shown for a selected instance.
            query: a text → ``[(instance id, score)]`` best first (the CLIP text box); None: no text queries.
        """
        super().__init__()
        # Plain callables (bound methods of the model), not submodules: the model owns this module, not the other way.
        self._pick = pick
        self._describe = describe
        self._query_fn = query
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
        return self._describe(instance_id, confidence)

    # ------------------------------------------------------------------ callbacks
    def on_click(self, click: ViewerClick) -> None:
        hit = self._pick(click.origin, click.direction)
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
