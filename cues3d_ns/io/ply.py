"""PLY files with plain numpy: one reader (ascii, binary little/big endian; vertices, faces skipped) and one writer
(binary little-endian, scalar vertex properties), so nothing needs open3d; the files open in open3d, MeshLab and
CloudCompare.
"""

from __future__ import annotations

from pathlib import Path
from typing import Dict, List, Optional, Tuple

import numpy as np

from cues3d_ns.io import safe_io


class PlyError(ValueError):
    """A PLY file is malformed or of an unsupported kind; the message names the file and the problem."""


_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2", "ushort": "u2",
    "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4", "float": "f4", "float32": "f4",
    "double": "f8", "float64": "f8",
}


def parse_ply_header(path: Path, data: bytes) -> Tuple[str, List[Tuple[str, int, List[Tuple]]], int]:
    """(format, elements, offset of the body) of a PLY file's bytes.

    Args:
        path: the file, for error messages only.
        data: the file's bytes.

    Returns:
        The format (``ascii``, ``binary_little_endian`` or ``binary_big_endian``), the elements in file order, each
        ``(name, count, properties)`` with a scalar property as ``(name, type)`` and a list property as
        ``("list", count type, item type, name)``, and the byte offset where the body starts.

    Raises:
        PlyError: naming ``path``, for a file that is not a PLY, an unknown property type or an unsupported format.
    """
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise PlyError(f"{path}: not a PLY file")
    header = data[:end].decode("ascii", errors="replace").splitlines()
    fmt = None
    elements: List[Tuple[str, int, List[Tuple]]] = []
    for line in header:
        tok = line.split()
        if not tok:
            continue
        if tok[0] == "format":
            fmt = tok[1]
        elif tok[0] == "element":
            elements.append((tok[1], int(tok[2]), []))
        elif tok[0] == "property" and elements:
            if tok[1] == "list":
                elements[-1][2].append(("list", tok[2], tok[3], tok[4]))
            else:
                if tok[1] not in _PLY_TYPES:
                    raise PlyError(f"{path}: unknown PLY property type {tok[1]!r}")
                elements[-1][2].append((tok[2], tok[1]))
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise PlyError(f"{path}: unsupported PLY format {fmt!r}")
    return fmt, elements, data.find(b"\n", end) + 1


def read_ply_vertices(path: Path) -> Dict[str, np.ndarray]:
    """The vertex element of a PLY file (ascii, binary little- or big-endian) as ``{property: array}``.

    Faces and other elements after the vertices are ignored. Elements *before* the vertex element are skipped
    when they have only scalar properties (binary) or by line count (ascii).

    Args:
        path: the PLY file.

    Raises:
        PlyError: naming ``path``, for a malformed or truncated file, no vertex element, or list properties in (or,
            binary, before) the vertex element.
    """
    path = Path(path)
    data = path.read_bytes()
    fmt, elements, body_start = parse_ply_header(path, data)
    names = [e[0] for e in elements]
    if "vertex" not in names:
        raise PlyError(f"{path}: no vertex element")
    endian = "<" if fmt == "binary_little_endian" else ">"

    if fmt == "ascii":
        lines = data[body_start:].decode("ascii", errors="replace").splitlines()
        pos = 0
        for name, count, props in elements:
            if name != "vertex":
                pos += count
                continue
            if any(p[0] == "list" for p in props):
                raise PlyError(f"{path}: list properties in the vertex element are not supported")
            rows = [ln.split() for ln in lines[pos:pos + count]]
            if len(rows) != count or any(len(r) < len(props) for r in rows):
                raise PlyError(f"{path}: truncated ascii vertex data")
            table = np.array([r[: len(props)] for r in rows], dtype=np.float64).reshape(count, len(props))
            return {p[0]: table[:, i].astype(_PLY_TYPES[p[1]]) for i, p in enumerate(props)}

    offset = body_start
    for name, count, props in elements:
        if any(p[0] == "list" for p in props):
            if name == "vertex":
                raise PlyError(f"{path}: list properties in the vertex element are not supported")
            raise PlyError(f"{path}: element {name!r} with list properties comes before the vertices")
        dtype = np.dtype([(p[0], endian + _PLY_TYPES[p[1]]) for p in props])
        if name == "vertex":
            if len(data) < offset + count * dtype.itemsize:
                raise PlyError(f"{path}: truncated binary vertex data")
            v = np.frombuffer(data, dtype=dtype, count=count, offset=offset)
            return {p[0]: v[p[0]].astype(dtype[p[0]].newbyteorder("=")) for p in props}
        offset += count * dtype.itemsize
    raise AssertionError("unreachable")


def write_ply_points(path: Path, xyz: np.ndarray, rgb: Optional[np.ndarray] = None) -> None:
    """Binary little-endian PLY of points: float x, y, z; uchar red, green, blue (grey when ``rgb`` is None)."""
    xyz = np.asarray(xyz, dtype=np.float32).reshape(-1, 3)
    rgb = np.full((len(xyz), 3), 128, dtype=np.uint8) if rgb is None else np.asarray(rgb).reshape(-1, 3).astype(np.uint8)
    write_ply(path, {"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2], "red": rgb[:, 0], "green": rgb[:, 1], "blue": rgb[:, 2]})


_NUMPY_TO_PLY = {"i1": "char", "u1": "uchar", "i2": "short", "u2": "ushort", "i4": "int", "u4": "uint", "f4": "float",
                 "f8": "double"}


def write_ply(path: Path, properties: Dict[str, np.ndarray]) -> None:
    """Write a vertex-only binary PLY; ``properties`` maps names (x, y, z, red, …) to (N,) arrays, in order."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    n = len(next(iter(properties.values())))
    dtype = []
    for name, values in properties.items():
        values = np.asarray(values)
        if len(values) != n:
            raise ValueError(f"property {name} has {len(values)} values, expected {n}")
        dtype.append((name, values.dtype.newbyteorder("<").str))
    data = np.empty(n, dtype=dtype)
    for name, values in properties.items():
        data[name] = values
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {n}"]
    header += [f"property {_NUMPY_TO_PLY[np.dtype(t).str[1:]]} {name}" for name, t in dtype]
    header.append("end_header")
    with safe_io.atomic_open(path, "wb", what="PLY file") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        f.write(data.tobytes())


def read_ply(path: Path) -> Dict[str, np.ndarray]:
    """Vertex properties of a PLY file (ascii or binary little/big endian) as a dict of arrays; faces ignored.

    One reader for the whole package: it is :func:`read_ply_vertices`.

    Args:
        path: the PLY file.

    Raises:
        PlyError: naming the file, on malformed input.
    """
    return read_ply_vertices(path)


def ply_points(path: Path) -> np.ndarray:
    v = read_ply(path)
    return np.stack([v["x"], v["y"], v["z"]], axis=1).astype(np.float64)
