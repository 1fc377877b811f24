"""Each real dataset format end to end, with the user's commands: raw download layout → ``cues3d convert`` →
2D masks from a segmenter front-end → ``cues3d masks import`` → ``ns-train cues3d-tiny`` (8 CPU steps through
the phase switch) → ``cues3d eval``.

The raw fixtures are a 12-frame ``cues3d synth`` room re-written in each dataset's on-disk format
(``tests/real_format_writers.py``): ScanNet v2 (the raw ``.sens`` stream, read without SensReader's export, label
zips, scan mesh + aggregation + segments, label TSV; tests/data/test_sens.py checks the export gives the same), Replica (Semantic-NeRF renderings + info_semantic.json) and ScanNet++ (fisheye DSLR with
its nerfstudio transforms.json, mesh_aligned_0.05.ply + segments + segments_anno). Because the room is known
exactly, the converted cameras must reproduce the synth cameras (OpenCV ↔ OpenGL round trip, intrinsics through
the resize, fisheye undistortion), and the converted GT must be the synth GT in the dataset's label set.
Each dataset gets a different mask front-end (CropFormer .npz, SAM amg.py folders, colour PNGs).

What each dataset's GT allows ``cues3d eval`` to score (as in the paper): ScanNet 2D and 3D, Replica 2D
(Semantic-NeRF ships 2D labels only), ScanNet++ 3D (labelled mesh only).
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from cues3d_ns.data.convert.common import SCANNET20_NAMES

import real_format_writers as rfw  # tests/ is on pytest's pythonpath (pyproject.toml)
from conftest import BIN
from conftest import run as shared_run

SIZE = ("--width", "64", "--height", "48")
FORMATS = ["scannet", "replica", "scannetpp"]
FRONT_END = {"scannet": "cropformer", "replica": "sam", "scannetpp": "png"}
MIN_AREA_PX = 0.001 * 64 * 48  # cues3d masks import's default --min-area-frac at 64x48


def run(cmd, timeout=600):
    proc = shared_run(cmd, timeout=timeout, check=True)
    return proc.stdout + proc.stderr


def _read(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert img is not None, path
    return img


def _meta(dst: Path) -> dict:
    return json.loads((dst / "transforms.json").read_text())


def _K(meta: dict) -> dict:
    return {k: meta[k] for k in ("fl_x", "fl_y", "cx", "cy", "w", "h")}


def _project(xyz: np.ndarray, c2w: np.ndarray, K: dict):
    """Pixel coordinates (pixel i's centre at i + 0.5) and depth of world points in a nerfstudio/OpenGL camera."""
    w2c = np.linalg.inv(c2w)
    p = xyz.astype(np.float64) @ w2c[:3, :3].T + w2c[:3, 3]
    z = -p[:, 2]  # the camera looks along -z
    with np.errstate(divide="ignore", invalid="ignore"):
        return K["cx"] + K["fl_x"] * p[:, 0] / z, K["cy"] - K["fl_y"] * p[:, 1] / z, z


def _drop_small(label: np.ndarray) -> np.ndarray:
    ids, counts = np.unique(label, return_counts=True)
    small = ids[(ids > 0) & (counts < MIN_AREA_PX)]
    return np.where(np.isin(label, small), 0, label)


def _assert_same_partition(got: np.ndarray, expected: np.ndarray, what: str) -> None:
    """Two label maps with the same masks, IDs renamed one-to-one (0 = no mask in both)."""
    assert np.array_equal(got == 0, expected == 0), what
    pairs = np.unique(np.stack([got[got > 0], expected[got > 0]]), axis=1)
    assert len(np.unique(pairs[0])) == len(np.unique(pairs[1])) == pairs.shape[1], what


# ----------------------------------------------------------------------------------------------------------------
# Stages (module-scoped, one instance per format)
# ----------------------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth")
    run([BIN / "cues3d", "synth", "--output", out, "--frames", "12", "--width", "64", "--height", "48",
         "--layout", "basic"])  # the classes real_format_writers maps to each dataset's labels
    return rfw.load_synth(out)


@pytest.fixture(scope="module", params=FORMATS)
def converted(request, synth, tmp_path_factory):
    """Raw dataset layout → ``cues3d convert``; returns (format, raw info, DST, synth frame of each DST frame,
    the names a segmenter maps onto, the converter's output)."""
    fmt = request.param
    root = tmp_path_factory.mktemp(f"raw_{fmt}")
    dst = tmp_path_factory.mktemp(f"data_{fmt}") / "scene"
    if fmt == "scannet":
        raw = rfw.write_scannet(synth, root, export=False)  # as downloaded: the .sens, no SensReader export
        log = run([BIN / "cues3d", "convert", "scannet", "--src", raw.scene, "--dst", dst, *SIZE])
        frames = [i for i in range(len(synth)) if i != raw.lost]
        name_of = rfw.SCANNET20_OF_SYNTH
    elif fmt == "replica":
        raw = rfw.write_replica_semantic_nerf(synth, root)
        log = run([BIN / "cues3d", "convert", "replica", "--src", raw.scene, "--dst", dst, *SIZE,
                   "--hfov", f"{raw.hfov:.12f}", "--semantic-info", raw.info])
        frames = list(range(len(synth)))
        name_of = {k: v[1] for k, v in rfw.REPLICA_CLASSES.items()}
    else:
        raw = rfw.write_scannetpp(synth, root)
        log = run([BIN / "cues3d", "convert", "scannetpp", "--src", raw.scene, "--dst", dst, *SIZE])
        frames = [i for i in range(len(synth)) if i != raw.is_bad]
        name_of = rfw.SCANNETPP_LABEL
    return {"fmt": fmt, "raw": raw, "dst": dst, "frames": frames, "name_of": name_of, "log": log}


@pytest.fixture(scope="module")
def masked(converted, synth, tmp_path_factory):
    """The segmenters' outputs for the converted images, in this format's front-end, → ``cues3d masks import``.
    Also the 2D semantic maps an open-vocabulary segmenter would give with DST/classes.txt as its class list."""
    fmt, dst = converted["fmt"], converted["dst"]
    meta = _meta(dst)
    K_dst = _K(meta)
    lut = rfw.class_lut(synth, (dst / "classes.txt").read_text().splitlines(), converted["name_of"])
    out = tmp_path_factory.mktemp(f"{FRONT_END[fmt]}_out")
    rng = np.random.default_rng(0)
    expected = {}
    (dst / "semantics").mkdir(exist_ok=True)
    for frame, i in zip(meta["frames"], converted["frames"]):
        stem = Path(frame["file_path"]).stem
        inst, sem = synth.sim_instance(i), lut[synth.sim_semantic(i)]
        if fmt == "scannetpp":  # the converted (undistorted, resized) camera differs from the synth one
            inst = rfw.reproject_pinhole(inst.astype(np.uint16), synth.K, K_dst, cv2.INTER_NEAREST).astype(np.int64)
            sem = rfw.reproject_pinhole(sem.astype(np.uint8), synth.K, K_dst, cv2.INTER_NEAREST)
        if fmt == "scannet":
            rfw.write_cropformer_npz(out, stem, inst, rng)
        elif fmt == "replica":
            rfw.write_sam_amg(out, stem, inst, rng)
        else:
            rfw.write_colour_png(out, stem, inst)
        cv2.imwrite(str(dst / "semantics" / f"{stem}.png"), sem.astype(np.uint8))
        expected[stem] = _drop_small(inst)
    log = run([BIN / "cues3d", "masks", "import", "--format", FRONT_END[fmt], "--src", out, "--data", dst])
    return {**converted, "expected_masks": expected, "import_log": log}


@pytest.fixture(scope="module")
def trained(masked, tmp_path_factory):
    runs = tmp_path_factory.mktemp(f"runs_{masked['fmt']}")
    log = run([BIN / "ns-train", "cues3d-tiny", "--data", masked["dst"], "--output-dir", runs, "--timestamp", "e2e",
               *rfw.TRAIN_ARGS])
    return {**masked, "run": next(runs.rglob("e2e")), "train_log": log}


@pytest.fixture(scope="module")
def evaluated(trained):
    out = trained["run"] / "eval.json"
    # ScanNet has sensor depth and 3D GT: both 3D protocols (the JSON names each row's protocol)
    both = ["--protocol", "rendered", "sensor-depth"] if trained["fmt"] == "scannet" else []
    log = run([BIN / "cues3d", "eval", "--load-config", trained["run"] / "config.yml", "--gt", trained["dst"] / "gt",
               *rfw.LOOSE_EVAL_ARGS, *both])
    return {**trained, "eval": json.loads(out.read_text()), "eval_log": log}


# ----------------------------------------------------------------------------------------------------------------
# Tests
# ----------------------------------------------------------------------------------------------------------------
def test_convert_round_trips_cameras(converted, synth):
    fmt, dst, frames = converted["fmt"], converted["dst"], converted["frames"]
    meta = _meta(dst)
    assert len(meta["frames"]) == len(frames) == len(synth) - (fmt != "replica")
    if fmt == "scannet":
        assert "dropped" in converted["log"] and "invalid pose (-inf/nan)" in converted["log"]
        assert [Path(f["file_path"]).name for f in meta["frames"]] == [f"{i:06d}.jpg" for i in frames]
    elif fmt == "replica":
        assert [Path(f["file_path"]).name for f in meta["frames"]] == [f"{i:06d}.png" for i in frames]
    else:
        assert "flagged is_bad" in converted["log"]
        assert [Path(f["file_path"]).name for f in meta["frames"]] == \
            [converted["raw"].names[i][:-4] + ".jpg" for i in frames]
        assert meta["cues3d_convert"]["splits"][converted["raw"].names[3][:-4]] == "test"
    # OpenCV camera-to-world (ScanNet, Replica) and nerfstudio's own (ScanNet++) all come back as the synth poses
    for f, i in zip(meta["frames"], frames):
        np.testing.assert_allclose(f["transform_matrix"], synth.c2w[i], atol=1e-6, err_msg=f"{fmt} frame {i}")
    K = _K(meta)
    assert (K["w"], K["h"]) == (64, 48) and meta["camera_model"] == "OPENCV"
    assert all(meta[k] == 0.0 for k in ("k1", "k2", "p1", "p2"))
    if fmt != "scannetpp":  # ScanNet's anisotropic 96x60 → 64x48 resize, Replica's hfov: the synth camera exactly
        rel = 1e-7 if fmt == "scannet" else 1e-9  # up to the float32 the .sens stores its intrinsics in
        for key in ("fl_x", "fl_y", "cx", "cy"):
            assert K[key] == pytest.approx(synth.K[key], rel=rel), key
    else:  # fisheye undistorted to a pinhole (balance 0 keeps only valid pixels: a narrower view), then resized
        assert K["fl_x"] > synth.K["fl_x"] and K["fl_y"] > synth.K["fl_y"]
        assert abs(K["cx"] - 32) < 1 and abs(K["cy"] - 24) < 1

    # Geometry, not just numbers: rendering the room with the converted camera gives the converted image.
    from cues3d_ns.data.synth import build_scene, render_frame

    scene = build_scene("basic")  # the fixture's layout
    shifts, errors = [], []
    for f in meta["frames"]:
        img = _read(dst / f["file_path"])[..., :3].astype(np.float32).mean(-1)
        ref = render_frame(scene, np.asarray(f["transform_matrix"]), 64, 48, K)[0].astype(np.float32).mean(-1)
        (dx, dy), _ = cv2.phaseCorrelate(ref, img, cv2.createHanningWindow((64, 48), cv2.CV_32F))
        shifts.append((dx, dy))
        errors.append(np.abs(img - ref).mean())
    mean_shift = np.abs(np.mean(shifts, axis=0))
    assert (mean_shift < 0.2).all(), f"{fmt}: converted images are offset by {mean_shift} px from their cameras"
    assert np.mean(errors) < 6.0, f"{fmt}: mean |converted - rendered| = {np.mean(errors):.1f} grey levels"


def test_convert_writes_gt_in_the_dataset_label_set(converted, synth):
    fmt, dst, frames = converted["fmt"], converted["dst"], converted["frames"]
    names = (dst / "classes.txt").read_text().splitlines()
    classes = json.loads((dst / "gt" / "classes.json").read_text())
    assert [c["name"] for c in classes] == names and names[0] == "unlabeled"
    assert {c["name"] for c in classes if c["stuff"]} == {"wall", "floor", "ceiling"} & set(names)
    lut = rfw.class_lut(synth, names, converted["name_of"])
    if fmt == "scannet":
        assert names[1:] == list(SCANNET20_NAMES)
        assert lut[synth.classes.index("ceiling")] == lut[synth.classes.index("box")] == 0  # outside the 20 classes
        assert names[lut[synth.classes.index("sofa")]] == "sofa"  # raw "couch" → NYU40 sofa
    elif fmt == "replica":
        assert "shelf" in names and "bike" not in names  # only the classes seen in the kept frames
    else:
        assert "office chair" in names and "table lamp" in names  # the scene's raw labels

    # 2D GT (ScanNet label-filt/instance-filt, Semantic-NeRF semantic_class/instance): the synth GT, relabelled
    if fmt == "scannetpp":
        assert not (dst / "gt" / "instance").exists()
    else:
        for f, i in zip(_meta(dst)["frames"], frames):
            stem = Path(f["file_path"]).stem
            sem = _read(dst / "gt" / "semantic" / f"{stem}.png")
            inst = _read(dst / "gt" / "instance" / f"{stem}.png")
            assert sem.shape == inst.shape == (48, 64) and inst.dtype == np.uint16
            np.testing.assert_array_equal(sem, lut[synth.gt_semantic(i)], err_msg=f"{fmt} semantic {stem}")
            gi = synth.gt_instance(i)
            want = np.where(lut[synth.gt_semantic(i)] > 0, gi, 0) if fmt == "scannet" else \
                np.where(gi > 0, gi + rfw.REPLICA_INSTANCE_OFFSET, 0)
            np.testing.assert_array_equal(inst, want, err_msg=f"{fmt} instance {stem}")

    # 3D GT (ScanNet mesh + aggregation + segs, ScanNet++ mesh + segments + anno): class * 1000 + objectId + 1
    if fmt == "replica":
        assert not (dst / "gt" / "points.ply").exists()
        return
    from cues3d_ns.io.ply import read_ply

    v = read_ply(dst / "gt" / "points.ply")
    np.testing.assert_allclose(np.stack([v["x"], v["y"], v["z"]], 1), synth.xyz)
    labels = np.loadtxt(dst / "gt" / "points_labels.txt", dtype=np.int64)
    cls = lut[synth.point_class]
    np.testing.assert_array_equal(labels, np.where(cls > 0, cls * 1000 + synth.point_instance, 0))
    objects = json.loads((dst / "gt" / "instances.json").read_text())
    assert len(objects) == len(synth.instance_class)

    # The 3D GT lines up with the converted cameras (what 3D evaluation relies on): labelled points visible in a
    # view project onto pixels of their own object.
    meta = _meta(dst)
    K = _K(meta)
    agree = []
    for f, i in zip(meta["frames"], frames):
        if fmt == "scannet":
            inst_map = _read(dst / "gt" / "instance" / f"{Path(f['file_path']).stem}.png").astype(np.int64)
            depth = synth.gt_depth(i)
        else:  # no 2D GT in ScanNet++: the synth GT seen through the converted camera
            inst_map = rfw.reproject_pinhole(synth.gt_instance(i).astype(np.uint16), synth.K, K, cv2.INTER_NEAREST)
            depth = rfw.reproject_pinhole(synth.gt_depth(i), synth.K, K, cv2.INTER_NEAREST)
        u, v, z = _project(synth.xyz, np.asarray(f["transform_matrix"]), K)
        ui, vi = np.floor(u).astype(int), np.floor(v).astype(int)
        ok = (z > 0) & (ui >= 0) & (ui < 64) & (vi >= 0) & (vi < 48) & (labels > 0)
        ok[ok] &= np.abs(depth[vi[ok], ui[ok]] / 1000.0 - z[ok]) < 0.03
        ok[ok] &= inst_map[vi[ok], ui[ok]] > 0
        assert ok.sum() > 1000, f"{fmt} frame {i}: only {ok.sum()} GT points visible"
        agree.append((inst_map[vi[ok], ui[ok]] == labels[ok] % 1000).mean())
    assert np.mean(agree) > 0.95, agree  # ~0.98: the misses are points on object borders


def test_masks_import_from_the_front_end(masked):
    dst = masked["dst"]
    meta = _meta(dst)
    assert (dst / "transforms.json.bak").is_file()
    for f in meta["frames"]:
        stem = Path(f["file_path"]).stem
        assert f["instance_file_path"] == f"instances/{stem}.png"
        got = _read(dst / f["instance_file_path"])
        assert got.dtype == np.uint16 and got.shape == (48, 64)
        assert np.array_equal(np.unique(got[got > 0]), np.arange(1, got.max() + 1))  # IDs 1..T
        # The segmenter's masks, every one (SAM's covered "whole" mask and sub-minimum-area bits aside)
        _assert_same_partition(got, masked["expected_masks"][stem], f"{masked['fmt']} {stem}")


def test_training_runs_all_three_phases(trained):
    run_dir, log = trained["run"], trained["train_log"]
    assert "Cues3D phase 2 at step 5" in log
    assert sorted(p.name for p in (run_dir / "nerfstudio_models").glob("*.ckpt"))[-1] == "step-000000007.ckpt"
    stats = json.loads((run_dir / "phase2_summary.json").read_text())
    assert stats["masks"] > 0 and stats["instances"] > 0
    assert len(list((run_dir / "corrected_instances").glob("*.png"))) == math.ceil(0.8 * len(trained["frames"]))
    assert re.search(r"Semantic voting: \d+ instances labelled", log)  # from DST/semantics + classes.txt
    assert (run_dir / "instance_classes.json").is_file()


def _in_unit_range(section: dict, keys) -> None:
    for k in keys:
        assert isinstance(section[k], float) and math.isfinite(section[k]) and 0.0 <= section[k] <= 1.0, (k, section[k])


def test_eval_scores_what_the_dataset_has_gt_for(evaluated, synth):
    fmt, res = evaluated["fmt"], evaluated["eval"]
    assert "Cues3D evaluation" in evaluated["eval_log"]
    if fmt in ("scannet", "replica"):
        n_test = len(evaluated["frames"]) - math.ceil(0.8 * len(evaluated["frames"]))
        assert res["2d"]["frames"] == n_test
        _in_unit_range(res["2d"], ("pq", "sq", "rq", "miou", "macc"))
        # The user's own semantic maps against the converted GT, same frames and classes: a wrong class mapping
        # anywhere between the dataset's labels, classes.txt and the maps would show here.
        _in_unit_range(res["2d_input_semantics"], ("miou", "macc"))
        assert res["2d_input_semantics"]["miou"] > 0.4
        _in_unit_range(res["grouping"], ("ari_before", "ari_after", "nmi_before", "nmi_after"))
    else:
        assert "skipped" in res["2d"]["note"] and "grouping" not in res
    if fmt in ("scannet", "scannetpp"):
        assert res["3d"]["points"] == len(synth.xyz) and 0 < res["3d"]["points_seen"] <= len(synth.xyz)
        _in_unit_range(res["3d"], ("ap", "ap50", "ap25", "miou", "macc"))
        assert res["3d"]["protocol"] == "rendered"
    if fmt == "scannet":
        sd = res["3d_sensor_depth"]
        assert sd["protocol"] == "sensor-depth" and 0 < sd["points_projected"] <= sd["points"] == len(synth.xyz)
        _in_unit_range(sd, ("ap", "ap50", "ap25", "ap_subset", "miou", "macc"))
        assert "3d sensor-depth ap" in evaluated["eval_log"] and "3d rendered ap" in evaluated["eval_log"]
    elif fmt == "scannetpp":
        assert "3d_sensor_depth" not in res  # only the rendered protocol was asked for (its DSLR has no depth)
    else:
        assert "3d" not in res  # Replica (Semantic-NeRF) has no 3D GT


def test_converted_sensor_depth_scores_perfect_maps(converted, synth, tmp_path):
    """No training: the converted GT instance maps of the held-out frames as the predictions, scored with
    ``cues3d eval --predictions --protocol sensor-depth`` through the converted sensor depth (ScanNet: its own
    depth camera, gt/depth/intrinsics.json). AP >= 0.9 on the vertices the projection labels."""
    import shutil

    fmt, dst = converted["fmt"], converted["dst"]
    if fmt == "scannetpp":
        assert not (dst / "gt" / "depth").exists()  # DSLR: no depth
        return
    stems = sorted(Path(f["file_path"]).stem for f in _meta(dst)["frames"])
    assert sorted(p.stem for p in (dst / "gt" / "depth").glob("*.png")) == stems
    assert _read(dst / "gt" / "depth" / f"{stems[0]}.png").dtype == np.uint16
    if fmt == "replica":
        assert not (dst / "gt" / "points.ply").exists()  # Semantic-NeRF ships no 3D GT to score against
        return
    depth_k = json.loads((dst / "gt" / "depth" / "intrinsics.json").read_text())
    assert (depth_k["w"], depth_k["h"]) == (64, 48) and depth_k["fl_x"] == pytest.approx(synth.K["fl_x"])
    classes = {c["name"]: c.get("benchmark_id") for c in json.loads((dst / "gt" / "classes.json").read_text())}
    assert classes["chair"] == 5 and classes["table"] == 7  # NYU40 ids, for `cues3d export --format scannet`
    n = len(stems)
    held_out = [stems[i] for i in np.setdiff1d(np.arange(n), np.linspace(0, n - 1, math.ceil(0.8 * n), dtype=int))]
    preds = tmp_path / "preds"
    for sub in ("instance", "semantic"):
        (preds / sub).mkdir(parents=True)
        for stem in held_out:
            shutil.copyfile(dst / "gt" / sub / f"{stem}.png", preds / sub / f"{stem}.png")
    out = tmp_path / "eval.json"
    log = run([BIN / "cues3d", "eval", "--predictions", preds, "--gt", dst / "gt", "--protocol", "sensor-depth",
               "--output", out])
    row = json.loads(out.read_text())["3d_sensor_depth"]
    assert "sensor-depth" in log and row["frames"] == len(held_out) and row["ap_subset"] >= 0.9, row


# ----------------------------------------------------------------------------------------------------------------
# The documented commands are real commands
# ----------------------------------------------------------------------------------------------------------------
def _documented_commands():
    """Every ``cues3d ...`` / ``ns-train ...`` line of the bash blocks in docs/datasets.md and in README.md's
    "Datasets" section (backslash continuations joined, comments dropped)."""
    import shlex

    repo = Path(__file__).resolve().parents[2]
    readme = (repo / "README.md").read_text()
    section = readme.split("\n## Datasets\n", 1)[1].split("\n## ", 1)[0]
    commands = []
    for name, text in (("docs/datasets.md", (repo / "docs" / "datasets.md").read_text()), ("README.md", section)):
        for block in re.findall(r"```bash\n(.*?)```", text, flags=re.S):
            for line in block.replace("\\\n", " ").splitlines():
                words = shlex.split(line, comments=True)
                if words and words[0] in ("cues3d", "ns-train"):
                    commands.append((name, words))
    return commands


def test_documented_commands_parse():
    """Each documented command parses with the real CLIs (flags exist, values have the right types)."""
    import tyro

    from nerfstudio.configs.method_configs import AnnotatedBaseConfigUnion

    from cues3d_ns.cli import Commands

    commands = _documented_commands()
    seen = {words[0] if words[0] == "ns-train" else " ".join(words[:2]) for _, words in commands}
    assert {"cues3d convert", "cues3d masks", "cues3d eval", "ns-train"} <= seen
    assert any(words[:3] == ["cues3d", "convert", fmt] for _, words in commands for fmt in FORMATS)
    for where, words in commands:
        try:
            if words[0] == "ns-train":
                config = tyro.cli(AnnotatedBaseConfigUnion, args=words[1:])
                assert config.method_name == words[1]
            else:
                tyro.cli(Commands, args=words[1:])
        except SystemExit as err:
            raise AssertionError(f"{where}: {' '.join(words)} does not parse") from err
