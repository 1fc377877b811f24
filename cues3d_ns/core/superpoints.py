"""Superpoints: ScanNet's mesh over-segmentation, and reading/writing/pooling it (numpy only, no nerfstudio).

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

import json
from pathlib import Path
from typing import Dict, Optional, Tuple

import numpy as np

from cues3d_ns.io import safe_io

__all__ = [
    "SCANNET_KTHRESH",
    "SCANNET_SEG_MIN_VERTS",
    "SuperpointError",
    "edge_weights",
    "pool_labels",
    "read_mesh",
    "read_superpoints",
    "segment_mesh",
    "vertex_normals",
    "write_segs_json",
]

SCANNET_KTHRESH = 0.01  # Segmentator's default kThresh (the "0.010000" in *_vh_clean_2.0.010000.segs.json)
SCANNET_SEG_MIN_VERTS = 20  # Segmentator's default segMinVerts


class SuperpointError(ValueError):
    """A mesh or superpoint file is missing or malformed; the message names the file and the problem."""


# ---------------------------------------------------------------------------------------------------- mesh I/O
def read_mesh(path: Path) -> Tuple[np.ndarray, np.ndarray]:
    """(vertices (V, 3) float32, triangles (F, 3) int64) of a PLY mesh (ascii or binary, either endianness).

    Faces must be triangles (ScanNet's, ScanNet++'s and Replica's meshes are); a mesh without faces is an error,
    because superpoints need the mesh's edges.
    """
    from cues3d_ns.data.convert.common import _PLY_TYPES, parse_ply_header, read_ply_vertices

    path = Path(path)
    if not path.is_file():
        raise SuperpointError(f"{path}: mesh file is missing")
    try:
        v = read_ply_vertices(path)
    except ValueError as err:
        raise SuperpointError(str(err)) from err
    xyz = np.stack([v["x"], v["y"], v["z"]], axis=1).astype(np.float32)
    data = path.read_bytes()
    fmt, elements, body = parse_ply_header(path, data)  # read_ply_vertices raised already if this would
    names = [e[0] for e in elements]
    if "face" not in names:
        raise SuperpointError(f"{path}: the PLY has no faces; superpoints need a triangle mesh")
    if names.index("face") < names.index("vertex") or any(n not in ("vertex", "face") for n in names[: names.index("face")]):
        raise SuperpointError(f"{path}: elements other than vertex come before the faces; not supported")
    _, nface, fprops = elements[names.index("face")]
    if nface == 0:
        raise SuperpointError(f"{path}: the mesh has 0 faces")
    lists = [p for p in fprops if p[0] == "list"]
    if len(lists) != 1 or fprops[0][0] != "list" or fprops[0][-1] not in ("vertex_indices", "vertex_index"):
        raise SuperpointError(f"{path}: the face element must start with a 'vertex_indices' list")
    if fmt == "ascii":
        lines = data[body:].decode("ascii", errors="replace").splitlines()
        nvert_lines = elements[names.index("vertex")][1]
        rows = [ln.split() for ln in lines[nvert_lines:nvert_lines + nface]]
        if len(rows) != nface or any(len(r) < 4 or r[0] != "3" for r in rows):
            raise SuperpointError(f"{path}: faces must be triangles ('3 a b c' lines)")
        tri = np.array([r[1:4] for r in rows], dtype=np.int64)
    else:
        endian = "<" if fmt == "binary_little_endian" else ">"
        vprops = elements[names.index("vertex")][2]
        vsize = np.dtype([(f"p{i}", endian + _PLY_TYPES[p[1]]) for i, p in enumerate(vprops)]).itemsize
        offset = body + vsize * len(xyz)
        count_t, index_t = _PLY_TYPES[fprops[0][1]], _PLY_TYPES[fprops[0][2]]
        extra = [(f"e{i}", endian + _PLY_TYPES[p[1]]) for i, p in enumerate(fprops[1:])]
        # Fast path: every face is a triangle, so each face record has the same size.
        rec = np.dtype([("n", endian + count_t), ("idx", endian + index_t, (3,))] + extra)
        if len(data) < offset + rec.itemsize * nface:
            raise SuperpointError(f"{path}: truncated face data")
        faces = np.frombuffer(data, dtype=rec, count=nface, offset=offset)
        if not np.all(faces["n"] == 3):
            raise SuperpointError(f"{path}: faces must be triangles (found a face with {int(faces['n'][faces['n'] != 3][0])} vertices)")
        tri = faces["idx"].astype(np.int64)
    if tri.size and (tri.min() < 0 or tri.max() >= len(xyz)):
        raise SuperpointError(f"{path}: a face refers to vertex {int(tri.max())} but the mesh has {len(xyz)} vertices")
    return xyz, tri


def write_mesh(path: Path, xyz: np.ndarray, triangles: np.ndarray, rgb: Optional[np.ndarray] = None) -> None:
    """Binary little-endian triangle mesh PLY: float x y z, [uchar red green blue], faces as uchar/int lists."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    xyz = np.asarray(xyz, dtype=np.float32).reshape(-1, 3)
    tri = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    vdtype = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")] + ([("red", "u1"), ("green", "u1"), ("blue", "u1")] if rgb is not None else [])
    vert = np.empty(len(xyz), dtype=vdtype)
    vert["x"], vert["y"], vert["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    if rgb is not None:
        rgb = np.asarray(rgb).reshape(-1, 3).astype(np.uint8)
        vert["red"], vert["green"], vert["blue"] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    faces = np.empty(len(tri), dtype=[("n", "u1"), ("idx", "<i4", (3,))])
    faces["n"], faces["idx"] = 3, tri
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(xyz)}",
              "property float x", "property float y", "property float z"]
    if rgb is not None:
        header += ["property uchar red", "property uchar green", "property uchar blue"]
    header += [f"element face {len(tri)}", "property list uchar int vertex_indices", "end_header"]
    with open(path, "wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        f.write(vert.tobytes())
        f.write(faces.tobytes())


# ---------------------------------------------------------------------------------------------------- segmentation
def vertex_normals(xyz: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Segmentator's vertex normals: the mean of the unit normals of the faces using each vertex (float32).

    The C++ blends face normals in one by one (``lerp(n, face_n, 1 / (count + 1))``), which is the running mean;
    it is not re-normalised. A degenerate face has a NaN normal there, and so do its vertices; we keep that (such
    vertices then only join segments in the small-segment pass), as the C++ does.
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
def write_segs_json(path: Path, seg_indices: np.ndarray, scene_id: str, kthresh: float = SCANNET_KTHRESH,
                    seg_min_verts: int = SCANNET_SEG_MIN_VERTS) -> None:
    """ScanNet's ``*.segs.json`` layout: ``{"params": {"kThresh", "segMinVerts"}, "sceneId", "segIndices"}``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    safe_io.write_text(path, json.dumps({"params": {"kThresh": kthresh, "segMinVerts": int(seg_min_verts)},
                                         "sceneId": scene_id,
                                         "segIndices": [int(s) for s in np.asarray(seg_indices).tolist()]},
                                        separators=(",", ":")), what="superpoints")


def read_superpoints(path: Path, num_points: Optional[int] = None) -> np.ndarray:
    """Per-vertex superpoint ids from ScanNet's ``*.segs.json`` (``segIndices``) or a text file of one int per line."""
    path = Path(path)
    if not path.is_file():
        raise SuperpointError(f"{path}: superpoint file is missing")
    if path.suffix == ".json":
        try:
            obj = json.loads(path.read_text())
        except (OSError, ValueError) as err:
            raise SuperpointError(f"{path}: not valid JSON ({err})") from err
        if not isinstance(obj, dict) or "segIndices" not in obj:
            raise SuperpointError(f"{path}: no 'segIndices' list (expected ScanNet's *.segs.json layout)")
        seg = np.asarray(obj["segIndices"])
    else:
        try:
            seg = np.loadtxt(path, dtype=np.float64, ndmin=1)
        except ValueError as err:
            raise SuperpointError(f"{path}: expected one integer superpoint id per line ({err})") from err
    if seg.ndim != 1 or (seg.size and (not np.all(np.isfinite(seg)) or not np.all(seg == np.round(seg)))):
        raise SuperpointError(f"{path}: superpoint ids must be one integer per vertex")
    seg = seg.astype(np.int64)
    if num_points is not None and len(seg) != num_points:
        raise SuperpointError(f"{path}: {len(seg)} superpoint ids for {num_points} evaluated points")
    return seg


def pool_labels(labels: np.ndarray, superpoints: np.ndarray) -> np.ndarray:
    """Every superpoint takes the majority label of its labelled vertices (label > 0; ties: the smaller label).

    Unlabelled vertices (0) do not vote, so a superpoint that is partly seen is filled by what was seen; a superpoint
    with no labelled vertex stays 0.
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
    from cues3d_ns.runs.evaluate import row_majority

    winner, _, _, _ = row_majority(seg[lab], labels[lab], int(seg.max()) + 1)
    return np.maximum(winner, 0)[seg]


def superpoint_stats(superpoints: np.ndarray) -> Dict[str, float]:
    """Count and size summary of a superpoint labelling (for the CLI printout)."""
    _, counts = np.unique(np.asarray(superpoints), return_counts=True)
    return {"superpoints": int(len(counts)), "median_vertices": float(np.median(counts)) if len(counts) else 0.0,
            "max_vertices": int(counts.max()) if len(counts) else 0}
