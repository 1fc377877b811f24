"""Random-number-generator state as checkpointed module state, so that a resumed run continues bit for bit as
the uninterrupted one would (no nerfstudio imports).

nerfstudio seeds Python's ``random``, numpy and torch once with ``--machine.seed`` when ``ns-train`` starts, and saves
no RNG state in its checkpoints: a run resumed at step k replays the random stream from the seed, so every ray
batch after the resume differs from the uninterrupted run. A checkpoint holds ``pipeline.state_dict()``; this
module, registered on the pipeline, puts the generators' states into it through ``get_extra_state`` (called when
nerfstudio saves) and restores them in ``set_extra_state`` (called when ``--load-dir`` loads). Checkpoints written
before this module existed simply have no entry (the pipeline's own state loads non-strictly) and resume with
nerfstudio's seeding, as before.
"""

from __future__ import annotations

import random
from typing import Callable, Dict, Optional

import numpy as np
import torch
from torch import nn


# torch.load(weights_only=True) accepts tensors and plain containers only, and unpickling anything else from a
# checkpoint would defeat that safety: every state is stored as tensors.
def _python_state() -> Dict[str, torch.Tensor]:
    version, internal, gauss = random.getstate()
    return {"version": torch.tensor(version), "internal": torch.tensor(internal, dtype=torch.int64),
            "gauss": torch.tensor([float("nan") if gauss is None else gauss], dtype=torch.float64)}


def _set_python_state(state: Dict[str, torch.Tensor]) -> None:
    gauss = float(state["gauss"][0])
    random.setstate((int(state["version"]), tuple(state["internal"].tolist()), None if np.isnan(gauss) else gauss))


def _numpy_state() -> Dict[str, torch.Tensor]:
    name, keys, pos, has_gauss, cached = np.random.get_state(legacy=True)
    assert name == "MT19937"
    return {"keys": torch.from_numpy(keys.astype(np.int64)), "pos": torch.tensor(pos),
            "has_gauss": torch.tensor(has_gauss), "cached": torch.tensor(cached, dtype=torch.float64)}


def _set_numpy_state(state: Dict[str, torch.Tensor]) -> None:
    np.random.set_state(("MT19937", state["keys"].numpy().astype(np.uint32), int(state["pos"]), int(state["has_gauss"]),
                         float(state["cached"])))


class RngState(nn.Module):
    """Saves and restores Python's, numpy's and torch's global RNGs plus any extra state the pipeline registers.

    ``register`` adds a ``(get, set)`` pair of callables returning / taking a dict of tensors (e.g. the
    datamanager's instance-batch generator, the proposal sampler's update counter).
    """

    def __init__(self) -> None:
        super().__init__()
        self._extra: Dict[str, tuple[Callable[[], Dict[str, torch.Tensor]], Callable[[Dict[str, torch.Tensor]], None]]] = {}
        self.restored: Optional[bool] = None
        """True once a checkpoint's RNG state was restored; None before any load."""

    def register(self, name: str, get: Callable[[], Dict[str, torch.Tensor]],
                 set_: Callable[[Dict[str, torch.Tensor]], None]) -> None:
        self._extra[name] = (get, set_)

    def get_extra_state(self) -> Dict[str, object]:
        state: Dict[str, object] = {"python": _python_state(), "numpy": _numpy_state(), "torch": torch.get_rng_state()}
        if torch.cuda.is_available() and torch.cuda.is_initialized():
            state["cuda"] = [s.cpu() for s in torch.cuda.get_rng_state_all()]
        state["extra"] = {name: get() for name, (get, _) in self._extra.items()}
        return state

    def set_extra_state(self, state: Dict[str, torch.Tensor]) -> None:
        if not state:
            return
        _set_python_state(state["python"])
        _set_numpy_state(state["numpy"])
        torch.set_rng_state(state["torch"].cpu())
        cuda_states = state.get("cuda")
        if cuda_states and torch.cuda.is_available() and len(cuda_states) == torch.cuda.device_count():
            torch.cuda.set_rng_state_all(cuda_states)
        extra = state.get("extra", {})
        for name, (_, set_) in self._extra.items():
            if name in extra:
                set_(extra[name])
        self.restored = True
