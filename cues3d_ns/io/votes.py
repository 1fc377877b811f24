"""The semantic voting result of a run on disk: ``<path>.npz`` (arrays) + ``<path>.json`` (names, stuff, classes).

The voting itself is :mod:`cues3d_ns.core.semantics`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, List, Optional, Sequence, Tuple

import numpy as np

from cues3d_ns.core.semantics import instance_class_confidence, instance_classes
from cues3d_ns.io import safe_io
from cues3d_ns.io.label_io import read_class_names

load_class_names = read_class_names  # ``classes.txt``, line i is class i, line 0 'unlabeled'


@dataclass
class SemanticVotes:
    """The voting result of a run: what ns-viewer / ns-render / export need without the 2D maps."""

    votes: np.ndarray  # (K+1, C) int64
    class_names: List[str]  # C names, index = class ID
    stuff_ids: List[int]
    source: str = ""  # how the votes were made, e.g. "semantic-maps" or "clip:ViT-B-32"
    embeddings: Optional[np.ndarray] = None  # optional (K+1, D) float32 per-instance features (open-vocab queries)

    @property
    def instance_classes(self) -> np.ndarray:
        return instance_classes(self.votes)

    @property
    def confidence(self) -> np.ndarray:
        return instance_class_confidence(self.votes)


def _pair(path: Path) -> Tuple[Path, Path]:
    """``x``, ``x.npz`` or ``x.json`` → (``x.npz``, ``x.json``)."""
    path = Path(path)
    stem = path.with_suffix("") if path.suffix in (".npz", ".json") else path
    return stem.with_name(stem.name + ".npz"), stem.with_name(stem.name + ".json")


def save_votes(
    path: Path,
    votes: np.ndarray,
    class_names: Sequence[str],
    stuff_ids: Iterable[int],
    source: str = "",
    embeddings: Optional[np.ndarray] = None,
) -> Tuple[Path, Path]:
    """Write ``<path>.npz`` (arrays) and ``<path>.json`` (names, stuff, per-instance classes for humans).

    The .npz holds plain arrays only (loads with ``allow_pickle=False``): ``votes``, ``instance_classes``,
    ``confidence`` and, if given, ``embeddings``.

    Args:
        path: the output path, with or without the ``.npz``/``.json`` suffix.
        votes: (K+1, C) int vote matrix V.
        class_names: the C class names, index = class ID.
        stuff_ids: the stuff class IDs.
        source: a note on where the votes came from, stored in the .json.
        embeddings: optional (K+1, D) per-instance features, stored as float32.

    Returns:
        The two paths written, (npz, json).

    Raises:
        ValueError: ``votes`` is not 2D with one column per class name.
    """
    votes = np.asarray(votes, dtype=np.int64)
    if votes.ndim != 2 or votes.shape[1] != len(class_names):
        raise ValueError(f"votes of shape {votes.shape} do not match {len(class_names)} class names")
    stuff = sorted(set(int(s) for s in stuff_ids))
    npz_path, json_path = _pair(path)
    npz_path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {"votes": votes, "instance_classes": instance_classes(votes),
              "confidence": instance_class_confidence(votes)}
    if embeddings is not None:
        arrays["embeddings"] = np.asarray(embeddings, dtype=np.float32)
    safe_io.save_npz(npz_path, what="semantic votes", **arrays)
    meta = {
        "format": "cues3d-semantic-votes",
        "version": 1,
        "num_instances": int(votes.shape[0] - 1),
        "class_names": list(class_names),
        "stuff_ids": stuff,
        "source": source,
        "instance_classes": {str(u): int(c) for u, c in enumerate(instance_classes(votes)) if u > 0 and c > 0},
    }
    safe_io.write_json(json_path, meta, what="semantic votes", indent=1)
    return npz_path, json_path


def load_votes(path: Path) -> SemanticVotes:
    """Read what :func:`save_votes` wrote (``path`` with or without suffix)."""
    npz_path, json_path = _pair(path)
    for p in (npz_path, json_path):
        if not p.is_file():
            raise FileNotFoundError(f"{p}: semantic votes file is missing (run the semantic voting step first)")
    meta = json.loads(json_path.read_text())
    with np.load(npz_path, allow_pickle=False) as data:
        votes = data["votes"].astype(np.int64)
        embeddings = data["embeddings"] if "embeddings" in data.files else None
    if votes.shape[1] != len(meta["class_names"]):
        raise ValueError(f"{npz_path}: {votes.shape[1]} vote columns but {len(meta['class_names'])} class names")
    return SemanticVotes(votes=votes, class_names=list(meta["class_names"]), stuff_ids=list(meta["stuff_ids"]),
                         source=meta.get("source", ""), embeddings=embeddings)
