"""Superpoints: ScanNet's mesh over-segmentation and pooling labels over it (numpy only; the files are in
``cues3d_ns.io.superpoints``).

The paper's best 3D row, "Cues3D + Superpoint" (Tab. 4), lets every superpoint of the evaluated mesh take the
majority instance of its vertices. ScanNet ships its superpoints as ``<scene>_vh_clean_2.0.010000.segs.json``
(``segIndices``: one segment id per mesh vertex), produced by ScanNet's ``Segmentator``: Felzenszwalb and
Huttenlocher's graph segmentation on the mesh edges, weighted by the difference of the vertex normals.
:func:`segment_mesh` is that algorithm with the same weights and defaults (``kThresh = 0.01``, ``segMinVerts = 20``)
so a mesh without a ``segs.json`` (the demo room, a ScanNet++ or Replica mesh) gets the same kind of superpoints:

* vertex normals: the running mean of the unit normals of the faces using the vertex (not re-normalised);
* edge weight ``w = 1 - n_a · n_b``, squared when the edge is convex (``n_b · (p_b - p_a) > 0``), so convex
  creases split less than concave ones;
* edges sorted by weight, merged when ``w <= threshold`` of both components, ``threshold = w + k / size``;
* then every edge (in that sorted order) whose components are both separate and one is smaller than
  ``segMinVerts`` joins them;
* a segment's id is its root vertex index, as in ScanNet's files (ids are not contiguous).

Where ties in the edge weights occur the C++ ``std::sort`` (not stable) may visit equal-weight edges in another
order than our stable sort; segments can then differ at ties only.
"""

from __future__ import annotations

from typing import Dict, Optional

import numpy as np

from cues3d_ns.core.geometry import row_majority

__all__ = [
    "SCANNET_KTHRESH",
    "SCANNET_SEG_MIN_VERTS",
    "edge_weights",
    "pool_labels",
    "segment_mesh",
    "superpoint_stats",
    "vertex_normals",
]

SCANNET_KTHRESH = 0.01  # Segmentator's default kThresh (the "0.010000" in *_vh_clean_2.0.010000.segs.json)
SCANNET_SEG_MIN_VERTS = 20  # Segmentator's default segMinVerts


# ---------------------------------------------------------------------------------------------------- mesh I/O


# ---------------------------------------------------------------------------------------------------- segmentation
def vertex_normals(xyz: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Segmentator's vertex normals: the mean of the unit normals of the faces using each vertex (float32).

    The C++ blends face normals in one by one (``lerp(n, face_n, 1 / (count + 1))``), which is the running mean;
    it is not re-normalised. A degenerate face has a NaN normal there, and so do its vertices; we keep that (such
    vertices then only join segments in the small-segment pass), as the C++ does. Vertices of no face get 0.

    Args:
        xyz: (V, 3) vertex positions.
        triangles: (F, 3) int vertex indices of each face.
    """
    p = np.asarray(xyz, dtype=np.float32)
    tri = np.asarray(triangles, dtype=np.int64)
    n = np.cross(p[tri[:, 1]] - p[tri[:, 0]], p[tri[:, 2]] - p[tri[:, 0]]).astype(np.float32)
    with np.errstate(invalid="ignore", divide="ignore"):
        n = n / np.linalg.norm(n, axis=1, keepdims=True)
    sums = np.zeros((len(p), 3), dtype=np.float64)
    for k in range(3):
        np.add.at(sums, tri[:, k], n)
    counts = np.bincount(tri.ravel(), minlength=len(p)).astype(np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = np.where(counts[:, None] > 0, sums / np.maximum(counts, 1)[:, None], 0.0)
    return out.astype(np.float32)


def edge_weights(xyz: np.ndarray, triangles: np.ndarray, normals: Optional[np.ndarray] = None):
    """The Segmentator's graph: three edges per face (a-b, a-c, c-b, duplicates kept) and their weights."""
    p = np.asarray(xyz, dtype=np.float32)
    tri = np.asarray(triangles, dtype=np.int64)
    nrm = vertex_normals(p, tri) if normals is None else np.asarray(normals, dtype=np.float32)
    a = np.stack([tri[:, 0], tri[:, 0], tri[:, 2]], 1).ravel()
    b = np.stack([tri[:, 1], tri[:, 2], tri[:, 1]], 1).ravel()
    d = p[b] - p[a]
    with np.errstate(invalid="ignore", divide="ignore"):
        d = d / np.linalg.norm(d, axis=1, keepdims=True)
        dot = np.sum(nrm[a] * nrm[b], axis=1, dtype=np.float32)
        dot2 = np.sum(nrm[b] * d, axis=1, dtype=np.float32)
    w = (1.0 - dot).astype(np.float32)
    w = np.where(dot2 > 0, w * w, w).astype(np.float32)
    return a, b, w


def segment_mesh(xyz: np.ndarray, triangles: np.ndarray, kthresh: float = SCANNET_KTHRESH,
                 seg_min_verts: int = SCANNET_SEG_MIN_VERTS) -> np.ndarray:
    """Per-vertex segment ids (root vertex index) of ScanNet's Segmentator on a triangle mesh."""
    a, b, w = edge_weights(xyz, triangles)
    # NaN weights (degenerate faces) never pass `w <= threshold` in C++; put them last and never join them there.
    nan = ~np.isfinite(w)
    w = np.where(nan, np.inf, w)
    order = np.argsort(w, kind="stable")
    a_l, b_l, w_l = a[order].tolist(), b[order].tolist(), w[order].astype(np.float64).tolist()
    n = len(xyz)
    parent = list(range(n))
    rank = [0] * n
    size = [1] * n
    c = float(np.float32(kthresh))
    threshold = [c] * n

    def find(x: int) -> int:
        root = x
        while parent[root] != root:
            root = parent[root]
        while parent[x] != root:  # full path compression; roots are the same as the C++'s
            parent[x], x = root, parent[x]
        return root

    def join(x: int, y: int) -> int:
        if rank[x] > rank[y]:
            parent[y] = x
            size[x] += size[y]
            return x
        parent[x] = y
        size[y] += size[x]
        if rank[x] == rank[y]:
            rank[y] += 1
        return y

    for ea, eb, ew in zip(a_l, b_l, w_l):
        ra, rb = find(ea), find(eb)
        if ra != rb and ew <= threshold[ra] and ew <= threshold[rb]:
            r = join(ra, rb)
            # float32 arithmetic as in the C++ (`pedge->w + (c / u->size(a))`)
            threshold[r] = float(np.float32(ew) + np.float32(c) / np.float32(size[r]))
    for ea, eb in zip(a_l, b_l):
        ra, rb = find(ea), find(eb)
        if ra != rb and (size[ra] < seg_min_verts or size[rb] < seg_min_verts):
            join(ra, rb)
    return np.fromiter((find(i) for i in range(n)), dtype=np.int64, count=n)


# ---------------------------------------------------------------------------------------------------- files


def pool_labels(labels: np.ndarray, superpoints: np.ndarray) -> np.ndarray:
    """Every superpoint takes the majority label of its labelled vertices (label > 0; ties: the smaller label).

    Unlabelled vertices (0) do not vote, so a superpoint that is partly seen is filled by what was seen; a superpoint
    with no labelled vertex stays 0.

    Args:
        labels: (V,) int label per vertex, 0 = unlabelled.
        superpoints: (V,) superpoint ID per vertex (any ints).

    Returns:
        (V,) int64 pooled label per vertex.

    Raises:
        ValueError: the two arrays differ in length.
    """
    labels = np.asarray(labels).reshape(-1).astype(np.int64)
    sp = np.asarray(superpoints).reshape(-1).astype(np.int64)
    if len(labels) != len(sp):
        raise ValueError(f"{len(labels)} labels but {len(sp)} superpoint ids")
    _, seg = np.unique(sp, return_inverse=True)
    seg = seg.reshape(-1)
    lab = labels > 0
    if not lab.any():
        return np.zeros_like(labels)
    winner, _, _, _ = row_majority(seg[lab], labels[lab], int(seg.max()) + 1)
    return np.maximum(winner, 0)[seg]


def superpoint_stats(superpoints: np.ndarray) -> Dict[str, float]:
    """Count and size summary of a superpoint labelling (for the CLI printout)."""
    _, counts = np.unique(np.asarray(superpoints), return_counts=True)
    return {"superpoints": int(len(counts)), "median_vertices": float(np.median(counts)) if len(counts) else 0.0,
            "max_vertices": int(counts.max()) if len(counts) else 0}
