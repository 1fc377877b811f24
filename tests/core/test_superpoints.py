"""ScanNet's Segmentator (Felzenszwalb-Huttenlocher on mesh normals), superpoint files and pooling."""

import json

import numpy as np
import pytest

from cues3d_ns.core import superpoints as sp
from cues3d_ns.io import superpoints as sp_io


def grid(nu: int, nv: int, fold_at=None, step: float = 0.1, convex: bool = False):
    """A connected triangle grid in the z = 0 plane; rows beyond ``fold_at`` bend up 90 degrees (a crease)."""
    pts = []
    for i in range(nv):
        for j in range(nu):
            if fold_at is None or i <= fold_at:
                pts.append((j * step, i * step, 0.0))
            else:
                h = (i - fold_at) * step
                pts.append((j * step, fold_at * step, -h if convex else h))
    tri = []
    for i in range(nv - 1):
        for j in range(nu - 1):
            a, b, c, d = i * nu + j, i * nu + j + 1, (i + 1) * nu + j, (i + 1) * nu + j + 1
            tri += [(a, b, c), (b, d, c)]  # counter-clockwise seen from +z: normals +z
    return np.asarray(pts, np.float32), np.asarray(tri, np.int64)


def test_edge_weight_formula_hand_computed():
    # Two triangles folded by 90 degrees along the edge (0, 1): vertex normals are means of unit face normals.
    xyz = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], np.float32)
    tri = np.array([[0, 1, 2], [0, 3, 1]])  # normals +z and +y
    n = sp.vertex_normals(xyz, tri)
    np.testing.assert_allclose(n[0], [0, 0.5, 0.5], atol=1e-7)  # not re-normalised (as the C++)
    np.testing.assert_allclose(n[2], [0, 0, 1], atol=1e-7)
    a, b, w = sp.edge_weights(xyz, tri)
    assert list(zip(a.tolist(), b.tolist())) == [(0, 1), (0, 2), (2, 1), (0, 3), (0, 1), (1, 3)]
    # every pair of vertex normals here has dot 0.5 -> w = 1 - 0.5; no edge is convex (n_b . (p_b - p_a) <= 0)
    np.testing.assert_allclose(w, [0.5] * 6, atol=1e-6)
    # Folded the other way (p3 below the plane): edge 3 -> 1 has n_1 . unit(p_1 - p_3) = 0.354 > 0, a convex
    # crease, so its weight is squared: 0.5 ** 2.
    xyz[3] = [0, 0, -1]
    a, b, w = sp.edge_weights(xyz, np.array([[0, 1, 2], [0, 1, 3]]))
    assert (a[5], b[5]) == (3, 1)
    np.testing.assert_allclose(w, [0.5, 0.5, 0.5, 0.5, 0.5, 0.25], atol=1e-6)


def test_flat_grid_is_one_segment_and_a_crease_splits_it():
    xyz, tri = grid(10, 10)
    assert len(np.unique(sp.segment_mesh(xyz, tri))) == 1
    for convex in (False, True):
        xyz, tri = grid(10, 20, fold_at=9, convex=convex)
        seg = sp.segment_mesh(xyz, tri)
        assert len(np.unique(seg)) == 2, convex
        rows = np.repeat(np.arange(20), 10)
        assert len(np.unique(seg[rows < 9])) == 1 and len(np.unique(seg[rows > 10])) == 1
        assert seg[rows == 0][0] != seg[rows == 19][0]
        # ids are root vertex indices, as in ScanNet's files
        assert set(np.unique(seg)) <= set(range(len(xyz)))


def test_small_segments_merge_into_a_neighbour():
    # Only one row (10 vertices < segMinVerts 20) bends up: it joins the flat part.
    xyz, tri = grid(10, 11, fold_at=9)
    assert len(np.unique(sp.segment_mesh(xyz, tri))) == 1
    # without the merge pass: the flat part, the bent row and each of the 10 crease vertices (their normals
    # average both faces, so every edge to them is heavy) stay apart
    assert len(np.unique(sp.segment_mesh(xyz, tri, seg_min_verts=1))) == 12
    # a larger kThresh lets the crease merge too
    xyz, tri = grid(10, 20, fold_at=9)
    assert len(np.unique(sp.segment_mesh(xyz, tri, kthresh=100.0))) == 1


def test_mesh_files_roundtrip_and_errors(tmp_path):
    xyz, tri = grid(4, 3)
    sp_io.write_mesh(tmp_path / "m.ply", xyz, tri, np.full((len(xyz), 3), 7, np.uint8))
    x2, t2 = sp_io.read_mesh(tmp_path / "m.ply")
    np.testing.assert_allclose(x2, xyz)
    np.testing.assert_array_equal(t2, tri)
    (tmp_path / "a.ply").write_text(
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
        "element face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n")
    x3, t3 = sp_io.read_mesh(tmp_path / "a.ply")
    assert t3.tolist() == [[0, 1, 2]] and x3.shape == (3, 3)
    from cues3d_ns.io.ply import write_ply

    write_ply(tmp_path / "pts.ply", {"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2]})
    with pytest.raises(sp_io.SuperpointError, match=r"pts\.ply: the PLY has no faces"):
        sp_io.read_mesh(tmp_path / "pts.ply")
    (tmp_path / "q.ply").write_text(
        "ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\n"
        "element face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n1 1 0\n4 0 1 3 2\n")
    with pytest.raises(sp_io.SuperpointError, match="triangles"):
        sp_io.read_mesh(tmp_path / "q.ply")


def test_segs_json_has_scannets_layout(tmp_path):
    # A ScanNet-format file as the dataset ships it (*_vh_clean_2.0.010000.segs.json; params are strings there).
    scannet = tmp_path / "scene0000_00_vh_clean_2.0.010000.segs.json"
    scannet.write_text(json.dumps({"params": {"kThresh": "0.0001", "segMinVerts": "20", "minPoints": "750",
                                              "maxPoints": "30000", "thinThresh": "0.05", "flatThresh": "0.001",
                                              "minLength": "0.02", "maxLength": "1"},
                                   "sceneId": "scene0000_00", "segIndices": [5, 5, 9, 9, 9, 12]}))
    assert sp_io.read_superpoints(scannet).tolist() == [5, 5, 9, 9, 9, 12]
    ours = tmp_path / "ours.segs.json"
    sp_io.write_segs_json(ours, np.array([3, 3, 7]), "synth0")
    mine, theirs = json.loads(ours.read_text()), json.loads(scannet.read_text())
    assert set(mine) == set(theirs) == {"params", "sceneId", "segIndices"}
    assert {"kThresh", "segMinVerts"} <= set(mine["params"])
    assert mine["sceneId"] == "synth0" and mine["segIndices"] == [3, 3, 7]
    assert sp_io.read_superpoints(ours, 3).tolist() == [3, 3, 7]
    (tmp_path / "ids.txt").write_text("1\n1\n2\n")
    assert sp_io.read_superpoints(tmp_path / "ids.txt").tolist() == [1, 1, 2]
    with pytest.raises(sp_io.SuperpointError, match=r"ids\.txt: 3 superpoint ids for 4 evaluated points"):
        sp_io.read_superpoints(tmp_path / "ids.txt", 4)
    (tmp_path / "bad.json").write_text("{}")
    with pytest.raises(sp_io.SuperpointError, match="segIndices"):
        sp_io.read_superpoints(tmp_path / "bad.json")


def test_pool_labels_takes_the_majority_of_labelled_vertices():
    labels = np.array([4, 4, 9, 0, 0, 0, 7, 0, 3, 5])
    seg = np.array([1, 1, 1, 1, 2, 2, 3, 3, 8, 8])
    # seg 1: 4 (x2) beats 9, the 0 does not vote; seg 2: nothing labelled -> 0; seg 3: only 7; seg 8: tie -> 3
    assert sp.pool_labels(labels, seg).tolist() == [4, 4, 4, 4, 0, 0, 7, 7, 3, 3]


def test_synth_mesh_shares_the_evaluated_vertices_and_its_superpoints_are_pure(tmp_path):
    from cues3d_ns.data.synth import generate_scene
    from cues3d_ns.io.ply import ply_points

    scene = tmp_path / "s"
    generate_scene(scene, frames=2, width=32, height=24, progress=False)
    xyz, tri = sp_io.read_mesh(scene / "gt" / "mesh.ply")
    np.testing.assert_array_equal(xyz, ply_points(scene / "gt" / "points.ply").astype(np.float32))
    assert len(tri) > len(xyz)  # ~2 triangles per vertex on the box faces
    from cues3d_ns.cli import Superpoints

    Superpoints(mesh=scene / "gt" / "mesh.ply", output=tmp_path / "segs.json").main()
    seg = sp_io.read_superpoints(tmp_path / "segs.json", len(xyz))
    inst = np.loadtxt(scene / "gt" / "points_labels.txt", dtype=np.int64) % 1000
    _, s = np.unique(seg, return_inverse=True)
    impure = sum(len(np.unique(inst[s == k])) > 1 for k in range(s.max() + 1))
    assert impure == 0 and 100 < s.max() + 1 < len(xyz) // 50  # box faces, not vertices
