"""Re-write a ``cues3d synth`` scene in the raw on-disk formats of real datasets and 2D segmenters.

Used by ``tests/e2e/test_real_formats_e2e.py``. The synthetic room is geometrically exact (known poses, intrinsics,
GT instance/semantic maps, GT surface points), so a fixture written from it is a small *real* scene in each
format: the converters must get the same cameras and labels back, and training on the converted scene sees
consistent geometry.

Dataset layouts written (the state right after each dataset's own extraction step, see docs/datasets.md):

* ScanNet v2 (the raw ``<scene>.sens`` stream, its SensReader export, unzipped label zips, scan files),
  ``scannet/scans/scene0000_00/``: ``scene0000_00.sens`` (version 4: JPEG colour, zlib uint16 depth, float32 poses
  and both cameras' calibration, written here with ``struct`` field by field as ScanNet's ``SensorData.py`` reads
  it, independently of ``cues3d_ns.data.sens``; the export below holds the same JPEG bytes and depth), ``color/<i>.jpg`` (at another, anisotropic resolution, like 1296x968 vs 640x480), ``pose/<i>.txt``
  (camera-to-world, OpenCV axes; one frame with ScanNet's ``-inf`` lost-tracking pose),
  ``intrinsic/intrinsic_color.txt`` (+ depth intrinsics and extrinsics as SensReader writes them),
  ``label-filt/<i>.png`` (16-bit TSV ids), ``instance-filt/<i>.png`` (8-bit objectId + 1),
  ``<scene>_vh_clean_2.ply`` (x y z + red green blue alpha, with faces), ``<scene>.aggregation.json``,
  ``<scene>_vh_clean_2.0.010000.segs.json``, and ``scannet/scannetv2-labels.combined.tsv``.
* Replica, Semantic-NeRF renderings, ``Replica_Dataset/room_0/Sequence_1/``: ``rgb/rgb_<i>.png``,
  ``depth/depth_<i>.png``, ``semantic_class/semantic_class_<i>.png`` (+ ``vis_sem_class_<i>.png``),
  ``semantic_instance/semantic_instance_<i>.png`` (+ ``vis_sem_instance_<i>.png``), ``traj_w_c.txt`` (one
  row-major camera-to-world per line, OpenCV axes); the class names in ``Replica/room_0/habitat/info_semantic.json``.
  Semantic-NeRF's camera: ``fx = W / 2 / tan(hfov / 2)``, principal point at the image centre (``(W - 1) / 2`` in
  its pixel-index convention).
* ScanNet++ DSLR, ``scannetpp/data/<scene>/``: ``dslr/resized_images/DSC*.JPG`` (fisheye, OPENCV_FISHEYE),
  ``dslr/nerfstudio/transforms.json`` (nerfstudio/OpenGL camera-to-world, ``frames`` + ``test_frames``, one
  ``is_bad`` frame), ``dslr/train_test_lists.json``, ``scans/mesh_aligned_0.05.ply``, ``scans/segments.json``,
  ``scans/segments_anno.json``.

2D front-ends (what the segmenter would write for the *converted* images, named by the converted stems):
CropFormer ``<stem>.npz`` (pred_masks, pred_scores), SAM ``scripts/amg.py`` folders (``metadata.csv`` +
``<i>.png``, including a lower-scored "whole" mask covering two parts, as SAM's multi-granularity output has),
and colour-coded label PNGs.
"""

from __future__ import annotations

import csv
import json
import shutil
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional, Sequence

import cv2
import numpy as np

CV_GL = np.diag([1.0, -1.0, -1.0, 1.0])  # OpenCV <-> OpenGL camera axes (its own inverse)

# Training on CPU through the phase switch, as tests/e2e/test_integration.py does: phase 1 for steps 0-4, phase 2
# before step 5, phase 3 for steps 5-7; tiny ray batches.
TRAIN_ARGS = [
    "--machine.device-type", "cpu", "--vis", "tensorboard", "--max-num-iterations", "8",
    "--pipeline.phase-switch-step", "5", "--steps-per-save", "1000",
    "--steps-per-eval-batch", "1000", "--steps-per-eval-image", "1000",
    "--pipeline.datamanager.train-num-rays-per-batch", "512",
    # After 5 steps almost nothing is opaque yet; keep every pixel so phase 2 has masks to group.
    "--pipeline.min-accumulation", "0.0",
]
# An 8-step model has no reliable surface yet: score every rendered pixel (as tests/e2e/test_integration.py does).
LOOSE_EVAL_ARGS = ["--min-accumulation", "0.0", "--depth-tolerance", "1000"]


# ----------------------------------------------------------------------------------------------------------------
# The synth scene
# ----------------------------------------------------------------------------------------------------------------
@dataclass
class Synth:
    root: Path
    K: Dict[str, float]  # fl_x fl_y cx cy w h (nerfstudio convention: pixel i's centre at i + 0.5)
    c2w: List[np.ndarray]  # OpenGL camera-to-world per frame
    stems: List[str]
    classes: List[str]  # synth class names, 0 = unlabeled
    instance_class: Dict[int, int]  # synth instance id -> synth class id
    xyz: np.ndarray  # GT surface points (subsampled)
    rgb: np.ndarray
    point_instance: np.ndarray
    point_class: np.ndarray

    def __len__(self) -> int:
        return len(self.stems)

    def _read(self, sub: str, i: int, flags=cv2.IMREAD_UNCHANGED) -> np.ndarray:
        img = cv2.imread(str(self.root / sub / f"{self.stems[i]}.png"), flags)
        assert img is not None, (sub, i)
        return img

    def image(self, i: int) -> np.ndarray:  # BGR
        return self._read("images", i, cv2.IMREAD_COLOR)

    def sim_instance(self, i: int) -> np.ndarray:
        return self._read("instances", i).astype(np.int64)

    def sim_semantic(self, i: int) -> np.ndarray:
        return self._read("semantics", i).astype(np.int64)

    def gt_instance(self, i: int) -> np.ndarray:
        return self._read("gt/instance", i).astype(np.int64)

    def gt_semantic(self, i: int) -> np.ndarray:
        return self._read("gt/semantic", i).astype(np.int64)

    def gt_depth(self, i: int) -> np.ndarray:
        return self._read("gt/depth", i)

    def class_name_of_instance(self, inst: int) -> str:
        return self.classes[self.instance_class[inst]]


def load_synth(root: Path, point_step: int = 4) -> Synth:
    from cues3d_ns.io.ply import read_ply

    root = Path(root)
    meta = json.loads((root / "transforms.json").read_text())
    K = {k: meta[k] for k in ("fl_x", "fl_y", "cx", "cy", "w", "h")}
    frames = meta["frames"]
    v = read_ply(root / "gt" / "points.ply")
    sel = slice(None, None, point_step)
    instances = json.loads((root / "gt" / "instances.json").read_text())
    return Synth(
        root=root, K=K, c2w=[np.asarray(f["transform_matrix"], dtype=np.float64) for f in frames],
        stems=[Path(f["file_path"]).stem for f in frames],
        classes=(root / "classes.txt").read_text().splitlines(),
        instance_class={int(o["id"]): int(o["class_id"]) for o in instances},
        xyz=np.stack([v["x"], v["y"], v["z"]], 1)[sel].astype(np.float32),
        rgb=np.stack([v["red"], v["green"], v["blue"]], 1)[sel].astype(np.uint8),
        point_instance=v["instance"][sel].astype(np.int64), point_class=v["semantic"][sel].astype(np.int64),
    )


def _lut(mapping: Dict[int, int], size: int) -> np.ndarray:
    lut = np.zeros(size, dtype=np.int64)
    for k, v in mapping.items():
        lut[k] = v
    return lut


def segments_of(synth: Synth, cell: float = 0.4) -> np.ndarray:
    """A mesh over-segmentation like ScanNet's: per object, vertices grouped by a coarse voxel grid. The segment id
    is the index of its first vertex (ScanNet's segIndices are vertex indices too, so they are sparse and large)."""
    key = np.concatenate([synth.point_instance[:, None], np.floor(synth.xyz / cell).astype(np.int64)], axis=1)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    return first[inverse.reshape(-1)].astype(np.int64)


def _seg_groups(synth: Synth, seg_indices: np.ndarray, label_of_class: Dict[str, str]) -> List[Dict]:
    groups = []
    for inst in sorted(synth.instance_class):
        segs = np.unique(seg_indices[synth.point_instance == inst])
        groups.append({"id": inst - 1, "objectId": inst - 1, "segments": segs.tolist(),
                       "label": label_of_class[synth.class_name_of_instance(inst)]})
    return groups


def _write_mesh_ply(path: Path, xyz: np.ndarray, rgb: np.ndarray, alpha: bool = True, normals: bool = False,
                    faces: int = 64) -> None:
    """A binary little-endian mesh PLY (vertex element, then a face element with a list property)."""
    props = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if normals:
        props += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    props += [("red", "u1"), ("green", "u1"), ("blue", "u1")] + ([("alpha", "u1")] if alpha else [])
    v = np.zeros(len(xyz), dtype=props)
    v["x"], v["y"], v["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    if normals:
        v["nz"] = 1.0
    v["red"], v["green"], v["blue"] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    if alpha:
        v["alpha"] = 255
    f = np.zeros(faces, dtype=[("n", "u1"), ("i", "<i4", (3,))])
    f["n"] = 3
    f["i"] = np.arange(faces * 3).reshape(faces, 3) % len(xyz)
    names = {"<f4": "float", "u1": "uchar"}
    header = ["ply", "format binary_little_endian 1.0", "comment written by tests/real_format_writers.py",
              f"element vertex {len(xyz)}"] + [f"property {names[t]} {n}" for n, t in props] + \
             [f"element face {faces}", "property list uchar int vertex_indices", "end_header"]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(("\n".join(header) + "\n").encode() + v.tobytes() + f.tobytes())


def _savetxt_matrix(path: Path, m: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(" ".join(f"{x:.9f}" if np.isfinite(x) else "-inf" for x in row) for row in m) + "\n")


# ----------------------------------------------------------------------------------------------------------------
# ScanNet v2
# ----------------------------------------------------------------------------------------------------------------
# synth class -> the ScanNet raw_category its objects are annotated with
SCANNET_RAW = {"wall": "wall", "floor": "floor", "ceiling": "ceiling", "chair": "chair", "table": "table",
               "bed": "bed", "sofa": "couch", "cabinet": "cabinet", "bookshelf": "bookshelf", "lamp": "lamp",
               "box": "box", "picture": "picture", "door": "door"}
TSV_HEADER = ["id", "raw_category", "category", "count", "nyu40id", "eigen13id", "nyu40class", "mpcat40index",
              "mpcat40", "wnsynsetid", "wnsynsetkey", "ShapeNetCore55", "synsetoffset", "synsetid", "ModelNet40"]
# (id, raw_category, category, count, nyu40id, eigen13id, nyu40class, mpcat40index, mpcat40): a few rows in the
# real file's column layout; "office chair" maps to chair too, "ceiling" (NYU40 22), "lamp" (35) and "box" (29) are
# outside the 20-class benchmark set.
TSV_ROWS = [
    (1, "wall", "wall", 8277, 1, 12, "wall", 1, "wall"),
    (2, "chair", "chair", 4646, 5, 4, "chair", 3, "chair"),
    (3, "floor", "floor", 2249, 2, 5, "floor", 2, "floor"),
    (4, "table", "table", 1546, 7, 10, "table", 5, "table"),
    (5, "door", "door", 1442, 8, 12, "door", 4, "door"),
    (6, "couch", "couch", 1000, 6, 9, "sofa", 10, "sofa"),
    (7, "cabinet", "cabinet", 731, 3, 6, "cabinet", 7, "cabinet"),
    (10, "office chair", "chair", 595, 5, 4, "chair", 3, "chair"),
    (11, "bed", "bed", 370, 4, 1, "bed", 11, "bed"),
    (14, "picture", "picture", 312, 11, 8, "picture", 6, "picture"),
    (17, "bookshelf", "bookshelf", 300, 10, 7, "bookshelf", 31, "shelving"),
    (23, "box", "box", 254, 29, 13, "box", 39, "objects"),
    (25, "lamp", "lamp", 238, 35, 13, "lamp", 28, "lighting"),
    (41, "ceiling", "ceiling", 120, 22, 3, "ceiling", 17, "ceiling"),
]
# What the converter must make of each synth class with the 20-class label set (None: outside the set).
SCANNET20_OF_SYNTH = {"wall": "wall", "floor": "floor", "ceiling": None, "chair": "chair", "table": "table",
                      "bed": "bed", "sofa": "sofa", "cabinet": "cabinet", "bookshelf": "bookshelf", "lamp": None,
                      "box": None, "picture": "picture", "door": "door"}


@dataclass
class RawScanNet:
    scene: Path
    color_size: tuple
    K_color: np.ndarray
    lost: int  # the frame whose pose is -inf
    sens: Optional[Path] = None  # <scene>.sens holding the same frames as the export
    K_depth: Optional[np.ndarray] = None


def write_sens_stream(path: Path, K_color: np.ndarray, K_depth: np.ndarray, color_size, depth_size,
                      poses: Sequence[np.ndarray], jpegs: Sequence[bytes], depths: Sequence[np.ndarray],
                      depth_shift: float = 1000.0) -> None:
    """A ScanNet ``.sens`` file, field by field in ``SensorData.py``'s read order (little-endian, no padding)."""
    name = b"StructureSensor"
    out = [struct.pack("<I", 4), struct.pack("<Q", len(name)), name]
    for m in (K_color, np.eye(4), K_depth, np.eye(4)):  # intrinsic_color, extrinsic_color, intrinsic_depth, ...
        out.append(struct.pack("<16f", *np.asarray(m, np.float64).reshape(16)))
    out.append(struct.pack("<i", 2))  # COMPRESSION_TYPE_COLOR 2 = jpeg
    out.append(struct.pack("<i", 1))  # COMPRESSION_TYPE_DEPTH 1 = zlib_ushort
    out.append(struct.pack("<IIII", color_size[0], color_size[1], depth_size[0], depth_size[1]))
    out.append(struct.pack("<f", depth_shift))
    out.append(struct.pack("<Q", len(poses)))
    for i, (pose, jpg, depth) in enumerate(zip(poses, jpegs, depths)):
        packed = zlib.compress(np.ascontiguousarray(depth, dtype="<u2").tobytes())
        out.append(struct.pack("<16f", *np.asarray(pose, np.float64).reshape(16)))
        out.append(struct.pack("<QQQQ", 1000 * i, 1000 * i + 7, len(jpg), len(packed)))
        out += [jpg, packed]
    path.write_bytes(b"".join(out))


def write_scannet(synth: Synth, root: Path, scene_id: str = "scene0000_00", color_size=(96, 60),
                  lost: int = 6, export: bool = True) -> RawScanNet:
    """``root/scannet/scans/<scene_id>/`` after SensReader + unzip, and ``root/scannet/<TSV>``; ``export=False``:
    as downloaded + unzipped, i.e. the ``.sens`` without SensReader's color/, depth/, pose/, intrinsic/."""
    scannet = Path(root) / "scannet"
    scene = scannet / "scans" / scene_id
    scannet.mkdir(parents=True, exist_ok=True)
    with open(scannet / "scannetv2-labels.combined.tsv", "w", newline="") as f:
        w = csv.writer(f, delimiter="\t", lineterminator="\n")
        w.writerow(TSV_HEADER)
        for row in TSV_ROWS:
            w.writerow(list(row) + [""] * (len(TSV_HEADER) - len(row)))
    tsv_id = {row[1]: row[0] for row in TSV_ROWS}
    W, H = synth.K["w"], synth.K["h"]
    sx, sy = color_size[0] / W, color_size[1] / H
    Kc = np.array([[synth.K["fl_x"] * sx, 0, synth.K["cx"] * sx, 0], [0, synth.K["fl_y"] * sy, synth.K["cy"] * sy, 0],
                   [0, 0, 1, 0], [0, 0, 0, 1]])
    Kd = np.array([[synth.K["fl_x"], 0, synth.K["cx"], 0], [0, synth.K["fl_y"], synth.K["cy"], 0],
                   [0, 0, 1, 0], [0, 0, 0, 1]])
    for name, m in (("intrinsic_color", Kc), ("intrinsic_depth", Kd), ("extrinsic_color", np.eye(4)),
                    ("extrinsic_depth", np.eye(4))):
        _savetxt_matrix(scene / "intrinsic" / f"{name}.txt", m)
    cls_tsv = {c: tsv_id[SCANNET_RAW[n]] for c, n in enumerate(synth.classes) if n in SCANNET_RAW}
    inst_tsv = _lut({i: cls_tsv[c] for i, c in synth.instance_class.items()}, max(synth.instance_class) + 1)
    for sub in ("color", "depth", "pose", "label-filt", "instance-filt"):
        (scene / sub).mkdir(parents=True, exist_ok=True)
    sens_frames = ([], [], [])
    for i in range(len(synth)):
        color = cv2.resize(synth.image(i), color_size, interpolation=cv2.INTER_LINEAR)
        cv2.imwrite(str(scene / "color" / f"{i}.jpg"), color, [cv2.IMWRITE_JPEG_QUALITY, 95])
        cv2.imwrite(str(scene / "depth" / f"{i}.png"), synth.gt_depth(i))
        pose = np.full((4, 4), -np.inf) if i == lost else synth.c2w[i] @ CV_GL
        _savetxt_matrix(scene / "pose" / f"{i}.txt", pose)
        for store, item in zip(sens_frames, (pose, (scene / "color" / f"{i}.jpg").read_bytes(), synth.gt_depth(i))):
            store.append(item)
        inst = synth.gt_instance(i)
        cv2.imwrite(str(scene / "label-filt" / f"{i}.png"), inst_tsv[inst].astype(np.uint16))
        cv2.imwrite(str(scene / "instance-filt" / f"{i}.png"), inst.astype(np.uint8))
    _write_mesh_ply(scene / f"{scene_id}_vh_clean_2.ply", synth.xyz, synth.rgb, alpha=True)
    seg = segments_of(synth)
    (scene / f"{scene_id}_vh_clean_2.0.010000.segs.json").write_text(json.dumps(
        {"params": {"kThresh": "0.0001", "segMinVerts": "20", "minPoints": "750", "maxPoints": "30000",
                    "thinThresh": "0.05", "flatThresh": "0.001", "minLength": "0.02", "maxLength": "1"},
         "sceneId": scene_id, "segIndices": seg.tolist()}))
    (scene / f"{scene_id}.aggregation.json").write_text(json.dumps(
        {"sceneId": f"scannet.{scene_id}", "appId": "Aggregator.v2",
         "segGroups": _seg_groups(synth, seg, SCANNET_RAW),
         "segmentsFile": f"scannet.{scene_id}_vh_clean_2.0.010000.segs.json"}))
    sens = scene / f"{scene_id}.sens"
    write_sens_stream(sens, Kc, Kd, color_size, (W, H), *sens_frames)
    if not export:
        for sub in ("color", "depth", "pose", "intrinsic"):
            shutil.rmtree(scene / sub)
    return RawScanNet(scene=scene, color_size=tuple(color_size), K_color=Kc, lost=lost, sens=sens, K_depth=Kd)


# ----------------------------------------------------------------------------------------------------------------
# Replica (Semantic-NeRF renderings)
# ----------------------------------------------------------------------------------------------------------------
# synth class -> (Replica class id, Replica class name)
REPLICA_CLASSES = {"wall": (93, "wall"), "floor": (40, "floor"), "ceiling": (31, "ceiling"), "chair": (20, "chair"),
                   "table": (80, "table"), "bed": (7, "bed"), "sofa": (76, "sofa"), "cabinet": (14, "cabinet"),
                   "bookshelf": (66, "shelf"), "lamp": (47, "lamp"), "box": (9, "box"),
                   "picture": (59, "picture"), "door": (37, "door")}
REPLICA_INSTANCE_OFFSET = 100  # Replica object ids are not the synth ids


@dataclass
class RawReplica:
    scene: Path
    info: Path
    hfov: float


def write_replica_semantic_nerf(synth: Synth, root: Path, scene_id: str = "room_0") -> RawReplica:
    from cues3d_ns.core.palette import colorize_ids

    seq = Path(root) / "Replica_Dataset" / scene_id / "Sequence_1"
    for sub in ("rgb", "depth", "semantic_class", "semantic_instance"):
        (seq / sub).mkdir(parents=True, exist_ok=True)
    cls_replica = _lut({c: REPLICA_CLASSES[n][0] for c, n in enumerate(synth.classes) if n in REPLICA_CLASSES},
                       len(synth.classes))
    rows = []
    for i in range(len(synth)):
        cv2.imwrite(str(seq / "rgb" / f"rgb_{i}.png"), synth.image(i))
        cv2.imwrite(str(seq / "depth" / f"depth_{i}.png"), synth.gt_depth(i))
        sem = cls_replica[synth.gt_semantic(i)].astype(np.uint8)
        inst = synth.gt_instance(i)
        inst = np.where(inst > 0, inst + REPLICA_INSTANCE_OFFSET, 0).astype(np.uint16)
        cv2.imwrite(str(seq / "semantic_class" / f"semantic_class_{i}.png"), sem)
        cv2.imwrite(str(seq / "semantic_class" / f"vis_sem_class_{i}.png"), colorize_ids(sem, 101)[..., ::-1])
        cv2.imwrite(str(seq / "semantic_instance" / f"semantic_instance_{i}.png"), inst)
        cv2.imwrite(str(seq / "semantic_instance" / f"vis_sem_instance_{i}.png"), colorize_ids(inst)[..., ::-1])
        rows.append(" ".join(f"{x:.12f}" for x in (synth.c2w[i] @ CV_GL).reshape(-1)))
    (seq / "traj_w_c.txt").write_text("\n".join(rows) + "\n")
    info = Path(root) / "Replica" / scene_id / "habitat" / "info_semantic.json"
    info.parent.mkdir(parents=True, exist_ok=True)
    classes = sorted({v for v in REPLICA_CLASSES.values()}) + [(3, "bike"), (44, "indoor-plant")]
    info.write_text(json.dumps({
        "classes": [{"id": cid, "name": name} for cid, name in sorted(classes)],
        "objects": [{"id": inst + REPLICA_INSTANCE_OFFSET, "class_id": int(REPLICA_CLASSES[synth.classes[c]][0]),
                     "class_name": REPLICA_CLASSES[synth.classes[c]][1]} for inst, c in synth.instance_class.items()],
    }))
    # Semantic-NeRF renders with a 90 degree horizontal field of view; the synth camera has its own.
    hfov = float(np.degrees(2 * np.arctan(synth.K["w"] / 2 / synth.K["fl_x"])))
    return RawReplica(scene=seq.parent, info=info, hfov=hfov)


# ----------------------------------------------------------------------------------------------------------------
# ScanNet++ (DSLR, fisheye)
# ----------------------------------------------------------------------------------------------------------------
SCANNETPP_LABEL = {"wall": "wall", "floor": "floor", "ceiling": "ceiling", "chair": "office chair",
                   "table": "table", "bed": "bed", "sofa": "sofa", "cabinet": "cabinet", "bookshelf": "bookshelf",
                   "lamp": "table lamp", "box": "box", "picture": "picture", "door": "door"}


@dataclass
class RawScanNetpp:
    scene: Path
    names: List[str]  # image file name per synth frame
    is_bad: int
    test: Sequence[int]
    fisheye: Dict[str, float]


def pinhole_to_fisheye(img: np.ndarray, K_pin: Dict[str, float], fish: Dict[str, float], interpolation) -> np.ndarray:
    """Resample a pinhole image into an OPENCV_FISHEYE camera with the same centre and orientation.

    Both cameras are in the COLMAP/nerfstudio pixel convention (pixel i's centre at i + 0.5); OpenCV's functions use
    pixel-index coordinates, hence the half-pixel shifts."""
    W, H = int(fish["w"]), int(fish["h"])
    Kf = np.array([[fish["fl_x"], 0, fish["cx"] - 0.5], [0, fish["fl_y"], fish["cy"] - 0.5], [0, 0, 1]])
    D = np.array([fish[k] for k in ("k1", "k2", "k3", "k4")], dtype=np.float64)
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    pts = np.stack([u, v], -1).reshape(-1, 1, 2)
    xy = cv2.fisheye.undistortPoints(pts, Kf, D).reshape(H, W, 2)
    map_x = (K_pin["fl_x"] * xy[..., 0] + K_pin["cx"] - 0.5).astype(np.float32)
    map_y = (K_pin["fl_y"] * xy[..., 1] + K_pin["cy"] - 0.5).astype(np.float32)
    return cv2.remap(img, map_x, map_y, interpolation=interpolation, borderMode=cv2.BORDER_CONSTANT)


def reproject_pinhole(img: np.ndarray, K_src: Dict[str, float], K_dst: Dict[str, float], interpolation) -> np.ndarray:
    """Resample an image of one pinhole camera into another with the same centre and orientation."""
    W, H = int(K_dst["w"]), int(K_dst["h"])
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    map_x = ((u - K_dst["cx"]) / K_dst["fl_x"] * K_src["fl_x"] + K_src["cx"] - 0.5).astype(np.float32)
    map_y = ((v - K_dst["cy"]) / K_dst["fl_y"] * K_src["fl_y"] + K_src["cy"] - 0.5).astype(np.float32)
    return cv2.remap(img, map_x, map_y, interpolation=interpolation, borderMode=cv2.BORDER_CONSTANT)


def write_scannetpp(synth: Synth, root: Path, scene_id: str = "7b6477cb95", is_bad: int = 7,
                    test: Sequence[int] = (3, 9)) -> RawScanNetpp:
    """``root/scannetpp/data/<scene_id>/`` with a fisheye DSLR capture (3:2 images, like 1752x1168)."""
    scene = Path(root) / "scannetpp" / "data" / scene_id
    dslr = scene / "dslr"
    for sub in ("resized_images", "nerfstudio"):
        (dslr / sub).mkdir(parents=True, exist_ok=True)
    # Narrower than the synth camera everywhere, so every fisheye pixel sees rendered content.
    fish = {"w": 96, "h": 64, "fl_x": 100.0, "fl_y": 100.5, "cx": 48.3, "cy": 31.8,
            "k1": 0.02, "k2": -0.004, "k3": 0.001, "k4": 0.0}
    names = [f"DSC{3600 + 7 * i:05d}.JPG" for i in range(len(synth))]
    for i, name in enumerate(names):
        big = cv2.resize(synth.image(i), None, fx=4, fy=4, interpolation=cv2.INTER_CUBIC)  # supersampled source
        K4 = {k: synth.K[k] * 4 for k in ("fl_x", "fl_y", "cx", "cy")}
        cv2.imwrite(str(dslr / "resized_images" / name), pinhole_to_fisheye(big, K4, fish, cv2.INTER_AREA),
                    [cv2.IMWRITE_JPEG_QUALITY, 95])

    def frame(i):
        return {"file_path": names[i], "transform_matrix": synth.c2w[i].tolist(), "is_bad": i == is_bad,
                "mask_path": names[i][:-4] + ".png"}

    train = [i for i in range(len(synth)) if i not in test]
    meta = {"camera_model": "OPENCV_FISHEYE", **fish, "has_mask": True,
            "aabb_range": [[0.0, 6.0], [0.0, 5.0], [0.0, 2.7]],
            "frames": [frame(i) for i in train], "test_frames": [frame(i) for i in test]}
    (dslr / "nerfstudio" / "transforms.json").write_text(json.dumps(meta, indent=4))
    (dslr / "train_test_lists.json").write_text(json.dumps(
        {"train": [names[i] for i in train], "test": [names[i] for i in test]}))
    seg = segments_of(synth, cell=0.3)
    _write_mesh_ply(scene / "scans" / "mesh_aligned_0.05.ply", synth.xyz, synth.rgb, alpha=False, normals=True)
    (scene / "scans" / "segments.json").write_text(json.dumps(
        {"sceneId": scene_id, "segIndices": seg.tolist()}))
    (scene / "scans" / "segments_anno.json").write_text(json.dumps(
        {"sceneId": scene_id, "segGroups": _seg_groups(synth, seg, SCANNETPP_LABEL)}))
    return RawScanNetpp(scene=scene, names=names, is_bad=is_bad, test=tuple(test), fisheye=fish)


# ----------------------------------------------------------------------------------------------------------------
# 2D front-ends
# ----------------------------------------------------------------------------------------------------------------
def _binary_masks(label: np.ndarray) -> tuple:
    ids = [int(i) for i in np.unique(label) if i > 0]
    return ids, (np.stack([label == i for i in ids]) if ids else np.zeros((0, *label.shape), bool))


def write_cropformer_npz(out: Path, stem: str, label: np.ndarray, rng: np.random.Generator) -> None:
    """CropFormer predictions saved per image: pred_masks (N, H, W) bool, pred_scores (N,)."""
    out.mkdir(parents=True, exist_ok=True)
    _, masks = _binary_masks(label)
    np.savez_compressed(out / f"{stem}.npz", pred_masks=masks, pred_scores=rng.uniform(0.3, 1.0, len(masks)))


SAM_HEADER = ["id", "area", "bbox_x0", "bbox_y0", "bbox_w", "bbox_h", "point_input_x", "point_input_y",
              "predicted_iou", "stability_score", "crop_box_x0", "crop_box_y0", "crop_box_w", "crop_box_h"]


def write_sam_amg(out: Path, stem: str, label: np.ndarray, rng: np.random.Generator) -> None:
    """segment-anything ``scripts/amg.py`` output for one image (its write_masks_to_folder): ``<stem>/<i>.png``
    binary masks and ``metadata.csv``. Besides the parts it adds the union of the two largest masks with a lower
    predicted_iou (SAM's "whole" granularity): painted first, it ends up fully covered and must be dropped."""
    folder = out / stem
    folder.mkdir(parents=True, exist_ok=True)
    _, masks = _binary_masks(label)
    scores = list(rng.uniform(0.9, 1.0, len(masks)))
    masks = list(masks)
    if len(masks) >= 2:
        big = np.argsort([-m.sum() for m in masks])[:2]
        masks.append(masks[big[0]] | masks[big[1]])
        scores.append(0.8)
    h, w = label.shape
    with open(folder / "metadata.csv", "w", newline="") as f:
        wr = csv.writer(f)
        wr.writerow(SAM_HEADER)
        for i, (m, s) in enumerate(zip(masks, scores)):
            cv2.imwrite(str(folder / f"{i}.png"), m.astype(np.uint8) * 255)
            ys, xs = np.nonzero(m)
            x0, y0 = int(xs.min()), int(ys.min())
            wr.writerow([i, int(m.sum()), x0, y0, int(xs.max()) - x0, int(ys.max()) - y0, float(xs.mean()),
                         float(ys.mean()), round(float(s), 6), round(float(rng.uniform(0.9, 1.0)), 6), 0, 0, w, h])


def write_colour_png(out: Path, stem: str, label: np.ndarray) -> None:
    """A colour-coded label PNG: one distinct non-black RGB colour per mask, black = none."""
    out.mkdir(parents=True, exist_ok=True)
    values, rank = np.unique(label, return_inverse=True)  # segmenter IDs are arbitrary; colour by rank
    rank = rank.reshape(label.shape).astype(np.int64) + (values[0] != 0)  # rank 0 only for "no mask"
    assert rank.max() < 256
    colour = np.stack([(rank * 53) % 256, (rank * 101 + 40) % 256, rank], -1).astype(np.uint8)
    colour[label == 0] = 0
    cv2.imwrite(str(out / f"{stem}.png"), colour[..., ::-1])


def class_lut(synth: Synth, dst_classes: Sequence[str], name_of_synth: Dict[str, Optional[str]]) -> np.ndarray:
    """synth class id -> class id in a converted scene's classes.txt (0 where the class is not in it)."""
    index = {n.lower(): i for i, n in enumerate(dst_classes) if i > 0}
    lut = np.zeros(len(synth.classes), dtype=np.int64)
    for c, n in enumerate(synth.classes):
        target = name_of_synth.get(n)
        if c > 0 and target is not None and target.lower() in index:
            lut[c] = index[target.lower()]
    return lut
