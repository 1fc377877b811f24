"""ScanNet's ``.sens`` stream: read back exactly, written identically, and converted like the SensReader export.

The fixture is tests/real_format_writers.py's raw ScanNet scene (a 12-frame ``cues3d synth`` room), whose
``scene0000_00.sens`` is written there field by field with ``struct`` in SensorData.py's order — not with
``cues3d_ns.data.sens`` — and holds the very JPEG bytes, depth and poses of the exported color/, depth/, pose/ folders.
"""

from __future__ import annotations

import json
import shutil
import struct
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from cues3d_ns.data.convert import DatasetError, convert_scannet
from cues3d_ns.data.sens import SensError, SensFile, SensHeader, write_sens

import real_format_writers as rfw  # tests/ is on pytest's pythonpath (pyproject.toml)

EXPORT = ("color", "depth", "pose", "intrinsic")


@pytest.fixture(scope="module")
def raw(tmp_path_factory):
    from cues3d_ns.data.synth import generate_scene

    out = tmp_path_factory.mktemp("synth")
    generate_scene(out, frames=12, width=64, height=48, progress=False, layout="basic")  # the classes rfw maps
    synth = rfw.load_synth(out)
    return synth, rfw.write_scannet(synth, tmp_path_factory.mktemp("raw"))


def _sens_only(raw_scene: Path, dst: Path) -> Path:
    """The scene as downloaded: .sens, label folders, scan files; no SensReader export."""
    shutil.copytree(raw_scene, dst, ignore=lambda d, names: [n for n in names if Path(d) == raw_scene and n in EXPORT])
    assert (dst / "scene0000_00.sens").is_file() and not (dst / "color").exists()
    return dst


def test_reads_the_stream_back_exactly(raw):
    synth, r = raw
    with SensFile(r.sens) as s:
        h = s.header
        assert (h.color_size, h.depth_size, h.depth_shift) == ((96, 60), (64, 48), 1000.0)
        assert (h.color_compression, h.depth_compression, h.sensor_name) == ("jpeg", "zlib_ushort", "StructureSensor")
        np.testing.assert_array_equal(h.intrinsic_color, r.K_color.astype(np.float32))
        np.testing.assert_array_equal(h.intrinsic_depth, r.K_depth.astype(np.float32))
        np.testing.assert_array_equal(h.extrinsic_color, np.eye(4, dtype=np.float32))
        assert len(s) == len(synth) == 12
        for i in range(len(s)):
            jpg = (r.scene / "color" / f"{i}.jpg").read_bytes()
            assert s.color_bytes(i) == jpg
            np.testing.assert_array_equal(s.color(i), cv2.imread(str(r.scene / "color" / f"{i}.jpg")))
            depth = s.depth(i)
            assert depth.dtype == np.uint16 and depth.shape == (48, 64)
            np.testing.assert_array_equal(depth, synth.gt_depth(i))
            assert s.timestamps(i) == (1000 * i, 1000 * i + 7)
            if i == r.lost:
                assert np.all(s.pose(i) == -np.inf)
            else:
                np.testing.assert_array_equal(s.pose(i), (synth.c2w[i] @ rfw.CV_GL).astype(np.float32))


def test_writer_reproduces_the_format_byte_for_byte(raw, tmp_path):
    _, r = raw
    with SensFile(r.sens) as s:
        header = SensHeader(s.header.intrinsic_color, s.header.intrinsic_depth, s.header.color_size,
                            s.header.depth_size)
        n = len(s)
        frames = [(s.pose(i), s.color_bytes(i), s.depth(i), s.timestamps(i)) for i in range(n)]
    out = write_sens(tmp_path / "x.sens", header, [f[0] for f in frames], [f[1] for f in frames],
                     [f[2] for f in frames], timestamps=[f[3] for f in frames])
    assert out.read_bytes() == r.sens.read_bytes()


def test_hand_made_stream_layout_and_depth_shift(tmp_path):
    """Two 3x2 frames: the byte layout by hand, and depth_shift 4000 (raw / 4 = mm) through the converter."""
    K = np.array([[2.0, 0, 1.5, 0], [0, 2.0, 1.0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    header = SensHeader(K, K, (3, 2), (3, 2), depth_shift=4000.0, sensor_name="ab")
    depth = np.array([[0, 4, 8], [400, 4000, 65532]], np.uint16)
    colors = [np.full((2, 3, 3), 200, np.uint8), np.full((2, 3, 3), 50, np.uint8)]
    poses = [np.eye(4), np.full((4, 4), -np.inf)]
    scene = tmp_path / "scans" / "scene0001_00"
    path = write_sens(scene / "scene0001_00.sens", header, poses, colors, [depth, depth])
    data = path.read_bytes()
    assert struct.unpack_from("<IQ", data, 0) == (4, 2) and data[12:14] == b"ab"
    assert struct.unpack_from("<iiIIIIfQ", data, 14 + 256) == (2, 1, 3, 2, 3, 2, 4000.0, 2)
    first = 14 + 256 + 36
    assert struct.unpack_from("<16f", data, first) == tuple(np.eye(4).reshape(16))
    _, _, csize, dsize = struct.unpack_from("<4Q", data, first + 64)
    assert data[first + 96:first + 98] == b"\xff\xd8"  # a JPEG starts the payload
    second = first + 96 + csize + dsize  # frame 2 follows frame 1's payload directly
    assert struct.unpack_from("<16f", data, second)[0] == -np.inf
    _, _, csize2, dsize2 = struct.unpack_from("<4Q", data, second + 64)
    assert len(data) == second + 96 + csize2 + dsize2

    dst = tmp_path / "out"
    s = convert_scannet(scene, dst, size=(3, 2), gt=False, verbose=False)
    assert s["layout"] == "sens" and s["frames_kept"] == 1 and s["dropped"] == [{"frame": "1", "reason": "invalid pose (-inf/nan)"}]
    assert not (dst / "gt" / "depth").exists()  # --no-gt writes no depth either
    s = convert_scannet(scene, dst, size=(3, 2), gt=True, label_map=_tsv(tmp_path), verbose=False)
    out_depth = cv2.imread(str(dst / "gt" / "depth" / "000000.png"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(out_depth, [[0, 1, 2], [100, 1000, 16383]])  # round(raw / 4)
    assert (dst / "images" / "000000.jpg").read_bytes()[:2] == b"\xff\xd8"


def _tsv(folder: Path) -> Path:
    p = folder / "scannetv2-labels.combined.tsv"
    rows = [rfw.TSV_HEADER] + [list(map(str, r)) + [""] * (len(rfw.TSV_HEADER) - len(r)) for r in rfw.TSV_ROWS]
    p.write_text("".join("\t".join(r) + "\n" for r in rows))
    return p


def test_broken_streams_are_one_line_errors(raw, tmp_path):
    _, r = raw
    data = r.sens.read_bytes()
    cut = tmp_path / "cut.sens"
    cut.write_bytes(data[: len(data) - 10])
    with pytest.raises(SensError, match=r"cut\.sens: truncated \(frame 11 of 12"):
        SensFile(cut)
    bad = tmp_path / "v3.sens"
    bad.write_bytes(struct.pack("<I", 3) + data[4:])
    with pytest.raises(SensError, match=r"v3\.sens: not a ScanNet \.sens stream of version 4"):
        SensFile(bad)
    # the converter says what it looked for when there is neither an export nor a .sens
    empty = tmp_path / "scans" / "scene0002_00"
    empty.mkdir(parents=True)
    with pytest.raises(DatasetError, match=r"no scene0002_00\.sens in .*SensReader export"):
        convert_scannet(empty, tmp_path / "o", verbose=False)
    scene = tmp_path / "scans" / "scene0003_00"
    scene.mkdir(parents=True)
    shutil.copyfile(cut, scene / "scene0003_00.sens")
    with pytest.raises(DatasetError, match=r"scene0003_00\.sens: truncated"):
        convert_scannet(scene, tmp_path / "o", gt=False, verbose=False)


def _tree(dst: Path) -> dict:
    return {str(p.relative_to(dst)): p for p in sorted(dst.rglob("*")) if p.is_file()}


def test_converting_the_sens_matches_converting_the_export(raw, tmp_path):
    """`cues3d convert scannet --src scans/SCENE` on the raw scene (.sens only) gives what the SensReader export
    gives: same files, same images (same decoded JPEGs, resized alike), same GT and sensor depth; poses and
    intrinsics equal up to the float32 the stream stores them in."""
    _, r = raw
    sens_scene = _sens_only(r.scene, tmp_path / "scans" / "scene0000_00")
    shutil.copyfile(r.scene.parents[1] / "scannetv2-labels.combined.tsv", tmp_path / "scannetv2-labels.combined.tsv")
    a, b = tmp_path / "from_export", tmp_path / "from_sens"
    sa = convert_scannet(r.scene, a, size=(64, 48), verbose=False)
    proc = subprocess.run([str(Path(sys.executable).parent / "cues3d"), "convert", "scannet", "--src", str(sens_scene),
                           "--dst", str(b), "--width", "64", "--height", "48"], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "sens" in proc.stdout
    ta, tb = _tree(a), _tree(b)
    assert sorted(ta) == sorted(tb)
    assert sum(k.startswith("gt/depth/") for k in ta) == 12  # 11 frames + intrinsics.json
    for rel in ta:
        if rel.endswith((".jpg", ".txt", ".ply")) or rel.startswith(("gt/instance/", "gt/semantic/")):
            assert ta[rel].read_bytes() == tb[rel].read_bytes(), rel
        elif rel.startswith("gt/depth/") and rel.endswith(".png"):
            np.testing.assert_array_equal(cv2.imread(str(ta[rel]), cv2.IMREAD_UNCHANGED),
                                          cv2.imread(str(tb[rel]), cv2.IMREAD_UNCHANGED))
    ma, mb = (json.loads((d / "transforms.json").read_text()) for d in (a, b))
    assert [f["file_path"] for f in ma["frames"]] == [f["file_path"] for f in mb["frames"]]
    assert len(ma["frames"]) == 11  # the -inf frame is dropped in both
    for fa, fb in zip(ma["frames"], mb["frames"]):
        np.testing.assert_allclose(fa["transform_matrix"], fb["transform_matrix"], atol=1e-6)
    for k in ("fl_x", "fl_y", "cx", "cy"):
        assert mb[k] == pytest.approx(ma[k], rel=1e-6)
    da, db = (json.loads((d / "gt" / "depth" / "intrinsics.json").read_text()) for d in (a, b))
    assert db == pytest.approx(da, rel=1e-6) and (db["w"], db["h"]) == (64, 48)
    assert sa["layout"] == "export" and mb["cues3d_convert"]["sens"] == str(sens_scene / "scene0000_00.sens")


def test_stride_sharpest_and_same_size_copy_from_the_sens(raw, tmp_path):
    _, r = raw
    sens_scene = _sens_only(r.scene, tmp_path / "scene0000_00")
    a, b = tmp_path / "a", tmp_path / "b"
    sa = convert_scannet(r.scene, a, stride=3, sharpest=True, size=(64, 48), gt=False, verbose=False)
    sb = convert_scannet(sens_scene, b, stride=3, sharpest=True, size=(64, 48), gt=False, verbose=False)
    assert sorted(p.name for p in (a / "images").iterdir()) == sorted(p.name for p in (b / "images").iterdir())
    assert sa["frames_kept"] == sb["frames_kept"] == 4
    # at the stream's own size the stored JPEG is written as it is, like the export's file copy
    c = tmp_path / "c"
    convert_scannet(sens_scene, c, size=r.color_size, gt=False, verbose=False)
    assert (c / "images" / "000002.jpg").read_bytes() == (r.scene / "color" / "2.jpg").read_bytes()
