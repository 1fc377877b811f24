"""Tests of the synthetic ScanNet stand-in (cues3d_ns.data.synth): file layout, GT consistency, noise model."""

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from cues3d_ns.data.synth import (
    BASIC_CLASSES,
    CLASSES,
    SMALL_CLASSES,
    SegmenterNoise,
    build_scene,
    camera_poses,
    generate_scene,
    simulate_segmenter,
)

FRAMES, W, H = 8, 64, 48


def _gen(root: Path, seed: int) -> Path:
    out = root / f"seed{seed}"
    generate_scene(out, frames=FRAMES, width=W, height=H, seed=seed, progress=False)
    return out


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory) -> Path:
    return _gen(tmp_path_factory.mktemp("synth"), 0)


def _read(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert img is not None, path
    return img


def _frames(d: Path):
    return json.loads((d / "transforms.json").read_text())["frames"]


def _gt_inst(d: Path, i: int) -> np.ndarray:
    return _read(d / "gt" / "instance" / f"frame_{i:05d}.png")


def _read_ply(path: Path) -> np.ndarray:
    """Minimal binary little-endian PLY vertex reader."""
    raw = path.read_bytes()
    end = raw.index(b"end_header\n") + len(b"end_header\n")
    header = raw[:end].decode("ascii").splitlines()
    assert header[0] == "ply" and header[1] == "format binary_little_endian 1.0"
    types = {"float": "<f4", "uchar": "u1", "int": "<i4"}
    n, fields = None, []
    for line in header:
        parts = line.split()
        if parts[:2] == ["element", "vertex"]:
            n = int(parts[2])
        elif parts and parts[0] == "property":
            fields.append((parts[2], types[parts[1]]))
    data = np.frombuffer(raw[end:], dtype=np.dtype(fields))
    assert len(data) == n
    return data


def _dist_to_boxes(p: np.ndarray, boxes) -> np.ndarray:
    """Euclidean distance of points (N,3) to the union of boxes (0 inside)."""
    b = np.asarray(boxes, dtype=np.float64)
    lo, hi = b[None, :, :3], b[None, :, 3:]
    d = np.maximum(np.maximum(lo - p[:, None], p[:, None] - hi), 0.0)
    return np.linalg.norm(d, axis=-1).min(-1)


def test_files_and_formats(scene_dir):
    meta = json.loads((scene_dir / "transforms.json").read_text())
    assert meta["camera_model"] == "OPENCV" and meta["w"] == W and meta["h"] == H
    assert meta["fl_x"] == meta["fl_y"] and meta["cx"] == W / 2 and meta["cy"] == H / 2
    assert all(meta[k] == 0 for k in ("k1", "k2", "p1", "p2"))
    assert meta["cues3d_synth"]["seed"] == 0 and meta["cues3d_synth"]["version"] == 1
    assert len(meta["frames"]) == FRAMES
    for i, fr in enumerate(meta["frames"]):
        name = f"frame_{i:05d}.png"
        assert fr["file_path"] == f"images/{name}"
        c2w = np.array(fr["transform_matrix"])
        assert c2w.shape == (4, 4) and np.allclose(c2w[:3, :3] @ c2w[:3, :3].T, np.eye(3), atol=1e-9)
        rgb = _read(scene_dir / fr["file_path"])
        assert rgb.shape == (H, W, 3) and rgb.dtype == np.uint8
        for rel, dtype in ((fr["instance_file_path"], np.uint16), (fr["semantic_file_path"], np.uint8),
                           (f"gt/instance/{name}", np.uint16), (f"gt/semantic/{name}", np.uint8),
                           (f"gt/depth/{name}", np.uint16)):
            img = _read(scene_dir / rel)
            assert img.shape == (H, W) and img.dtype == dtype, rel
    assert (scene_dir / "classes.txt").read_text().splitlines() == list(CLASSES)
    classes = json.loads((scene_dir / "gt" / "classes.json").read_text())
    assert classes[0] == {"id": 0, "name": "unlabeled", "stuff": False}
    assert {c["name"] for c in classes if c["stuff"]} == {"wall", "floor", "ceiling"}
    # the room is closed: every pixel hits a surface
    assert all((_gt_inst(scene_dir, i) > 0).all() for i in range(FRAMES))


def test_rgb_channel_order(scene_dir):
    """Chairs are red: catches a BGR/RGB mix-up in the writer."""
    inst = json.loads((scene_dir / "gt" / "instances.json").read_text())
    chair_ids = [o["id"] for o in inst if o["class_id"] == CLASSES.index("chair")]
    reds = []
    for i in range(FRAMES):
        rgb = cv2.cvtColor(_read(scene_dir / "images" / f"frame_{i:05d}.png"), cv2.COLOR_BGR2RGB).astype(float)
        sel = np.isin(_gt_inst(scene_dir, i), chair_ids)
        if sel.sum() > 20:
            reds.append(rgb[sel, 0].mean() - rgb[sel, 2].mean())
    assert reds and np.mean(reds) > 30


def test_determinism_and_seed(scene_dir, tmp_path):
    again = _gen(tmp_path, 0)
    other = _gen(tmp_path, 1)
    for i in range(FRAMES):
        name = f"frame_{i:05d}.png"
        for sub in ("images", "instances", "semantics", "gt/instance", "gt/depth"):
            assert np.array_equal(_read(scene_dir / sub / name), _read(again / sub / name)), (sub, name)
        # the scene is fixed, the simulated segmenter is not
        assert np.array_equal(_read(scene_dir / "images" / name), _read(other / "images" / name))
    assert (scene_dir / "gt" / "points.ply").read_bytes() == (again / "gt" / "points.ply").read_bytes()
    ids0 = set(np.unique(_read(scene_dir / "instances" / "frame_00000.png"))) - {0}
    ids1 = set(np.unique(_read(other / "instances" / "frame_00000.png"))) - {0}
    assert ids0 != ids1


def test_depth_backprojects_onto_instance_boxes(scene_dir):
    """GT depth + intrinsics + camera-to-world (OpenGL) land on the boxes of the pixel's GT instance, in every
    frame: the GT ids are globally consistent and the poses are in nerfstudio's convention."""
    meta = json.loads((scene_dir / "transforms.json").read_text())
    boxes = {o["id"]: o["boxes"] for o in json.loads((scene_dir / "gt" / "instances.json").read_text())}
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    dirs = np.stack([(u - meta["cx"]) / meta["fl_x"], -(v - meta["cy"]) / meta["fl_y"], -np.ones_like(u)], -1)
    seen_in = {}
    for i, fr in enumerate(meta["frames"]):
        c2w = np.array(fr["transform_matrix"])
        z = _read(scene_dir / "gt" / "depth" / f"frame_{i:05d}.png").astype(np.float64) / 1000.0
        assert z.min() > 0.2
        pts = (dirs * z[..., None]).reshape(-1, 3) @ c2w[:3, :3].T + c2w[:3, 3]
        gid = _gt_inst(scene_dir, i).reshape(-1)
        for k in np.unique(gid):
            d = _dist_to_boxes(pts[gid == k], boxes[int(k)])
            assert d.max() < 0.01, (i, k, d.max())
            seen_in.setdefault(int(k), []).append(i)
    assert any(len(f) >= 2 for f in seen_in.values())  # the check above covered ids seen in several frames


def test_simulated_segmenter_is_noisy_but_faithful(scene_dir):
    gt_cls = {o["id"]: o["class_id"] for o in json.loads((scene_dir / "gt" / "instances.json").read_text())}
    id_sets, purities, unlabeled, sem_agree = [], [], [], []
    for i in range(FRAMES):
        name = f"frame_{i:05d}.png"
        sim = _read(scene_dir / "instances" / name).astype(np.int64)
        sem = _read(scene_dir / "semantics" / name)
        gt = _gt_inst(scene_dir, i).astype(np.int64)
        gt_sem = _read(scene_dir / "gt" / "semantic" / name)
        ids = set(np.unique(sim)) - {0}
        id_sets.append(frozenset(ids))
        for m in ids:
            counts = np.bincount(gt[sim == m])
            purities.append(counts.max() / counts.sum())
        unlabeled.append((sim == 0).mean())
        assert np.all(sem[sim == 0] == 0)
        lab = sim > 0
        sem_agree.append((sem[lab] == gt_sem[lab]).mean())
        assert set(np.unique(sem)) <= set(range(len(CLASSES)))
        assert np.array_equal(gt_sem, np.vectorize(lambda k: gt_cls[k])(gt))
    assert len(set(id_sets)) == FRAMES  # IDs are arbitrary per frame
    assert np.mean(purities) > 0.7
    assert 0.005 < np.mean(unlabeled) < 0.15
    assert 0.6 < np.mean(sem_agree) < 1.0  # mostly right, but with confusions
    ev = json.loads((scene_dir / "gt" / "segmenter_events.json").read_text())
    s = ev["summary"]
    assert s["merges"] > 0 and s["splits"] > 0 and s["drops"] > 0 and s["semantic_confusions"] > 0
    assert len(ev["frames"]) == FRAMES


def test_segmenter_noise_events_show_in_the_masks():
    """Unit test on a synthetic label map with forced merge / split / drop rates."""
    gt = np.zeros((60, 80), dtype=np.int32)
    gt[:, :] = 1  # stuff background (class wall)
    gt[10:50, 5:35] = 7  # a big thing
    gt[10:50, 35:45] = 8  # a thing adjacent to it
    gt[2:5, 70:73] = 9  # a tiny thing (9 px < 0.3 % of 4800 px)
    cls = np.zeros(10, dtype=np.int32)
    cls[1] = CLASSES.index("wall")
    cls[7:10] = CLASSES.index("table")
    rng = np.random.default_rng(0)

    merged, ev = simulate_segmenter(gt, cls, rng, SegmenterNoise(merge_prob=1.0, split_prob=0.0, drop_prob=0.0,
                                                                 small_drop_prob=1.0, boundary_jitter_px=0.0,
                                                                 boundary_zero_prob=0.0))
    assert ev["drops"] == [9] and np.all(merged[gt == 9] == 0)
    assert len(ev["merges"]) >= 1
    a, b = ev["merges"][0]
    assert len(np.unique(merged[(gt == a) | (gt == b)])) == 1

    split, ev = simulate_segmenter(gt, cls, rng, SegmenterNoise(merge_prob=0.0, split_prob=1.0, drop_prob=0.0,
                                                                small_drop_prob=0.0, boundary_jitter_px=0.0,
                                                                boundary_zero_prob=0.0))
    assert 7 in ev["splits"] and len(np.unique(split[gt == 7])) == 2
    ids = np.unique(split)
    assert ids.min() >= 1 and ids.max() <= 65535 and split.dtype == np.uint16


def test_look_alike_chairs(scene_dir):
    inst = json.loads((scene_dir / "gt" / "instances.json").read_text())
    chairs = [o for o in inst if o["class_id"] == CLASSES.index("chair")]
    assert len(chairs) == 4

    def canon(o, k):
        b = np.asarray(o["boxes"])
        c = np.array([(b[:, 0].min() + b[:, 3].max()) / 2, (b[:, 1].min() + b[:, 4].max()) / 2, 0.0])
        lo, hi = b[:, :3] - c, b[:, 3:] - c
        R = np.round(np.array([[np.cos(k * np.pi / 2), -np.sin(k * np.pi / 2), 0],
                               [np.sin(k * np.pi / 2), np.cos(k * np.pi / 2), 0], [0, 0, 1]]))
        lo, hi = lo @ R.T, hi @ R.T
        out = np.concatenate([np.minimum(lo, hi), np.maximum(lo, hi)], 1)
        return np.round(out[np.lexsort(out.T[::-1])], 6)

    ref = canon(chairs[0], 0)
    for o in chairs[1:]:
        assert any(np.allclose(canon(o, k), ref, atol=1e-6) for k in range(4)), o["name"]
    assert len({tuple(o["origin"]) for o in chairs}) == 4  # ... yet placed differently

    chair_ids = [o["id"] for o in chairs]
    together = [sum((_gt_inst(scene_dir, i) == c).sum() >= 10 for c in chair_ids) for i in range(FRAMES)]
    assert max(together) >= 2


@pytest.mark.parametrize("layout, things", [("tabletop", 18 + 16), ("basic", 18)])
def test_scene_objects_do_not_intersect(layout, things):
    scene = build_scene(layout)  # also self-checks
    inst = scene.box_instance
    ov = np.all(np.minimum(scene.hi[:, None], scene.hi[None]) - np.maximum(scene.lo[:, None], scene.lo[None]) > 1e-6,
                axis=-1)
    assert not np.any(ov & (inst[:, None] != inst[None]))
    assert sum(scene.instance_class[1:] > 3) == things  # thing instances
    # the camera loop stays in free space, 10 cm away from every box (cast_rays needs origins outside all boxes)
    for c2w in camera_poses(100):
        eye = c2w[:3, 3]
        assert not np.any(np.all((eye >= scene.lo - 0.1) & (eye <= scene.hi + 0.1), axis=-1))


def test_point_cloud_and_labels(scene_dir):
    v = _read_ply(scene_dir / "gt" / "points.ply")
    assert 100_000 <= len(v) <= 200_000
    labels = np.loadtxt(scene_dir / "gt" / "points_labels.txt", dtype=np.int64)
    assert labels.shape == (len(v),)
    inst = json.loads((scene_dir / "gt" / "instances.json").read_text())
    cls_of = {o["id"]: o["class_id"] for o in inst}
    boxes = {o["id"]: o["boxes"] for o in inst}
    assert set(np.unique(v["instance"])) == set(cls_of)  # every object has points
    assert np.array_equal(v["semantic"], np.vectorize(cls_of.get)(v["instance"]))
    assert np.array_equal(labels, v["semantic"].astype(np.int64) * 1000 + v["instance"])
    # points lie on the surface of their own instance
    xyz = np.stack([v["x"], v["y"], v["z"]], 1).astype(np.float64)
    sub = np.random.default_rng(0).choice(len(v), 5000, replace=False)
    for k in np.unique(v["instance"][sub]):
        sel = sub[v["instance"][sub] == k]
        assert _dist_to_boxes(xyz[sel], boxes[int(k)]).max() < 1e-3
    assert xyz.min(0).min() > -1e-3 and np.all(xyz.max(0) < np.array([6, 5, 2.7]) + 1e-3)
    assert v["red"].std() > 10  # textured


def test_output_dir_guard(tmp_path):
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(FileExistsError):
        generate_scene(foreign, frames=2, width=16, height=12, progress=False)
    out = tmp_path / "synth"
    generate_scene(out, frames=3, width=16, height=12, progress=False)
    generate_scene(out, frames=2, width=16, height=12, progress=False)  # re-running over our own output is fine
    assert len(list((out / "images").glob("*.png"))) == 2


# ---------------------------------------------------------------------------------------------- layouts
def _fingerprint(scene) -> str:
    import hashlib

    h = hashlib.sha256()
    for a in (scene.lo, scene.hi, scene.local_lo, scene.local_hi, scene.box_rot, scene.box_origin):
        h.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
    for a in (scene.box_instance, scene.box_material, scene.instance_class):
        h.update(np.ascontiguousarray(a, dtype=np.int64).tobytes())
    h.update(json.dumps([scene.material_names, scene.instances], sort_keys=True).encode())
    return h.hexdigest()


# build_scene() of the synth module before the tabletop layout existed (commit ca222d3), hashed as above
OLD_SCENE_SHA256 = "fdab5164528e78ed8bffe9b32c304e10dcb65d1ccca7197cb3c528e6efaf784c"


def test_basic_layout_is_the_old_scene(tmp_path):
    """--layout basic is exactly the room the README's older figures were measured on: same boxes, materials,
    instance ids and names, 24 objects (6 stuff slabs + 18 furniture), and the old 14-class list on disk."""
    scene = build_scene("basic")
    assert scene.num_instances == 24 and len(scene.lo) == 76
    assert sum(CLASSES[c] in ("wall", "floor", "ceiling") for c in scene.instance_class[1:]) == 6
    assert _fingerprint(scene) == OLD_SCENE_SHA256
    assert BASIC_CLASSES == ("unlabeled", "wall", "floor", "ceiling", "chair", "table", "bed", "sofa", "cabinet",
                             "bookshelf", "lamp", "box", "picture", "door")
    assert CLASSES[: len(BASIC_CLASSES)] == BASIC_CLASSES  # new classes are appended: old ids are unchanged
    # the tabletop layout is the basic one plus the small things (the furniture keeps its ids and boxes)
    top = build_scene()
    assert top.instances[:24] == scene.instances
    out = tmp_path / "basic"
    summary = generate_scene(out, frames=2, width=32, height=24, progress=False, layout="basic")
    assert (summary["objects"], summary["things"], summary["small_things"], summary["classes"]) == (24, 18, 0, 14)
    assert (out / "classes.txt").read_text().splitlines() == list(BASIC_CLASSES)
    assert [c["name"] for c in json.loads((out / "gt" / "classes.json").read_text())] == list(BASIC_CLASSES)
    assert json.loads((out / "transforms.json").read_text())["cues3d_synth"]["layout"] == "basic"
    assert len(json.loads((out / "gt" / "instances.json").read_text())) == 24
    with pytest.raises(ValueError, match="unknown synth layout"):
        build_scene("kitchen")


SMALL_W, SMALL_H, SMALL_FRAMES = 160, 120, 20  # the demo's resolution; every 5th view of its 100-frame loop


@pytest.fixture(scope="module")
def tabletop_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("tabletop") / "scene"
    generate_scene(out, frames=SMALL_FRAMES, width=SMALL_W, height=SMALL_H, progress=False)
    return out


def test_small_things_have_gt_in_every_map(tabletop_dir):
    """Every small thing of the default layout: in instances.json with its own class, in the GT instance maps of
    some frames with a mean area of ~20-200 px at 160x120 (some under 100 px), its class under it in gt/semantic,
    its depth on its own boxes, its points in points.ply / mesh.ply with its class."""
    d = tabletop_dir
    meta = json.loads((d / "transforms.json").read_text())
    assert meta["cues3d_synth"]["layout"] == "tabletop"
    classes = json.loads((d / "gt" / "classes.json").read_text())
    assert [c["name"] for c in classes] == list(CLASSES) == (d / "classes.txt").read_text().splitlines()
    assert all(not c["stuff"] and "benchmark_id" not in c for c in classes if c["name"] in SMALL_CLASSES)
    inst = json.loads((d / "gt" / "instances.json").read_text())
    small = [o for o in inst if CLASSES[o["class_id"]] in SMALL_CLASSES]
    assert len(small) == 16 and len(inst) == 40
    assert {CLASSES[o["class_id"]] for o in small} == set(SMALL_CLASSES)
    # look-alikes: the same template at several places (the mugs, the teddies, ...)
    templates = [o["template"] for o in small]
    assert templates.count("mug") == 3 and templates.count("teddy") == 3 and templates.count("bottle") == 2

    u, v = np.meshgrid(np.arange(SMALL_W) + 0.5, np.arange(SMALL_H) + 0.5)
    dirs = np.stack([(u - meta["cx"]) / meta["fl_x"], -(v - meta["cy"]) / meta["fl_y"], -np.ones_like(u)], -1)
    area = {o["id"]: [] for o in small}
    for i, fr in enumerate(meta["frames"]):
        name = f"frame_{i:05d}.png"
        gi = _gt_inst(d, i)
        gs = _read(d / "gt" / "semantic" / name)
        z = _read(d / "gt" / "depth" / name).astype(np.float64) / 1000.0
        c2w = np.array(fr["transform_matrix"])
        for o in small:
            sel = gi == o["id"]
            if not sel.any():
                continue
            area[o["id"]].append(int(sel.sum()))
            assert np.all(gs[sel] == o["class_id"]), (o["name"], name)
            pts = (dirs[sel] * z[sel][:, None]) @ c2w[:3, :3].T + c2w[:3, 3]
            assert _dist_to_boxes(pts, o["boxes"]).max() < 0.01, (o["name"], name)
    mean = {o["name"]: np.mean(area[o["id"]]) if area[o["id"]] else 0.0 for o in small}
    assert all(len(a) >= 2 for a in area.values()), mean  # each seen in several views
    assert all(15 <= m <= 300 for m in mean.values()), mean
    assert sum(m < 100 for m in mean.values()) >= 4 and sum(m >= 100 for m in mean.values()) >= 4, mean
    summary = json.loads((d / "gt" / "segmenter_events.json").read_text())["summary"]
    assert summary["small_things"] == 16 and summary["objects"] == 40
    assert summary["small_thing_mean_area_px"] == pytest.approx(mean, abs=0.06)

    v_ = _read_ply(d / "gt" / "points.ply")
    xyz = np.stack([v_["x"], v_["y"], v_["z"]], 1).astype(np.float64)
    from cues3d_ns.io.superpoints import read_mesh

    mxyz, tri = read_mesh(d / "gt" / "mesh.ply")
    np.testing.assert_array_equal(mxyz, xyz.astype(np.float32))
    in_tri = np.bincount(tri.ravel(), minlength=len(xyz)) > 0
    for o in small:
        sel = v_["instance"] == o["id"]
        assert sel.sum() >= 5, o["name"]
        assert np.all(v_["semantic"][sel] == o["class_id"])
        assert _dist_to_boxes(xyz[sel], o["boxes"]).max() < 1e-3
        assert in_tri[sel].any(), o["name"]


def test_small_things_go_through_the_simulated_segmenters(tabletop_dir):
    """The simulated instance and semantic segmenters treat the small things as any other object: they get masks
    of their own in most views where they are large enough, are sometimes dropped (small masks more often),
    merged with their neighbours, and sometimes get a confused class."""
    d = tabletop_dir
    inst = json.loads((d / "gt" / "instances.json").read_text())
    small = {o["id"]: o for o in inst if CLASSES[o["class_id"]] in SMALL_CLASSES}
    found, seen, right_class = 0, 0, []
    for i in range(SMALL_FRAMES):
        name = f"frame_{i:05d}.png"
        gi = _gt_inst(d, i)
        sim = _read(d / "instances" / name).astype(np.int64)
        sem = _read(d / "semantics" / name)
        for gid, o in small.items():
            sel = gi == gid
            if sel.sum() < 60:
                continue
            seen += 1
            ids, counts = np.unique(sim[sel], return_counts=True)
            k = counts.argmax()
            if ids[k] > 0 and counts[k] / sel.sum() > 0.5 and (gi[sim == ids[k]] == gid).mean() > 0.5:
                found += 1  # a mask that is mostly this thing
            lab = sel & (sem > 0)
            if lab.any():
                right_class.append((sem[lab] == o["class_id"]).mean())
    assert seen >= 20 and found / seen > 0.5, (found, seen)
    assert 0.6 < np.mean(right_class) < 1.0
    ev = json.loads((d / "gt" / "segmenter_events.json").read_text())["frames"]
    assert any(g in small for f in ev for g in f["drops"])
    assert any(c[1] in SMALL_CLASSES for f in ev for c in f["confusions"])
    assert any(a in small or b in small for f in ev for a, b in f["merges"])
