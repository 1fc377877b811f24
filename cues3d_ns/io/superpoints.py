"""Superpoint files: triangle meshes (PLY) and per-vertex superpoint ids (ScanNet's ``*.segs.json`` or one id per
line). The segmentation itself is :mod:`cues3d_ns.core.superpoints`.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional, Tuple

import numpy as np

from cues3d_ns.core.superpoints import SCANNET_KTHRESH, SCANNET_SEG_MIN_VERTS
from cues3d_ns.io import safe_io
from cues3d_ns.io.ply import _PLY_TYPES, parse_ply_header, read_ply_vertices


class SuperpointError(ValueError):
    """A mesh or superpoint file is missing or malformed; the message names the file and the problem."""


def read_mesh(path: Path) -> Tuple[np.ndarray, np.ndarray]:
    """(vertices (V, 3) float32, triangles (F, 3) int64) of a PLY mesh (ascii or binary, either endianness).

    Faces must be triangles (ScanNet's, ScanNet++'s and Replica's meshes are); a mesh without faces is an error,
    because superpoints need the mesh's edges.

    Args:
        path: the PLY mesh.

    Raises:
        SuperpointError: the file is missing or malformed, has no (triangle) faces, or has elements other than
            vertex before the faces.
    """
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
