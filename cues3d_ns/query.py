"""Old path (old imports name it); the module was split: cues3d_ns.runs.query, rank_with_embeddings in cues3d_ns.core.clip_features."""

from cues3d_ns.core.clip_features import *  # noqa: F401,F403
from cues3d_ns.runs.query import *  # noqa: F401,F403
