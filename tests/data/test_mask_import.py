"""Mask import (CropFormer, SAM amg.py, label PNGs), RLE decoding, and run_sam with random tiny weights."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from cues3d_ns.data.masks import (
    MaskImportError,
    import_masks,
    paint_masks,
    rle_counts_from_string,
    rle_counts_to_string,
    rle_decode,
    rle_encode,
    run_sam,
)

W, H = 32, 24
SAM_HEADER = ("id,area,bbox_x0,bbox_y0,bbox_w,bbox_h,point_input_x,point_input_y,predicted_iou,stability_score,"
              "crop_box_x0,crop_box_y0,crop_box_w,crop_box_h")


@pytest.fixture()
def scene(tmp_path):
    """A user scene: two images and a transforms.json with an extra key of the user's."""
    data = tmp_path / "scene"
    (data / "images").mkdir(parents=True)
    rng = np.random.default_rng(0)
    for stem in ("a", "b"):
        cv2.imwrite(str(data / "images" / f"{stem}.jpg"), rng.integers(0, 255, (H, W, 3), dtype=np.uint8))
    meta = {"camera_model": "OPENCV", "fl_x": 20.0, "fl_y": 20.0, "cx": 16.0, "cy": 12.0, "w": W, "h": H,
            "user_note": "keep me",
            "frames": [{"file_path": "images/a.jpg", "transform_matrix": np.eye(4).tolist()},
                       {"file_path": "images/b.jpg", "transform_matrix": np.eye(4).tolist()}]}
    text = json.dumps(meta, indent=4)
    (data / "transforms.json").write_text(text)
    images = {p.name: p.read_bytes() for p in (data / "images").iterdir()}
    return data, text, images


def _rect(y0, y1, x0, x1, h=H, w=W):
    m = np.zeros((h, w), bool)
    m[y0:y1, x0:x1] = True
    return m


A = _rect(2, 14, 2, 18)    # 192 px
B = _rect(8, 20, 10, 28)   # 216 px, overlaps A on rows 8-13, cols 10-17
TINY = _rect(22, 24, 0, 2)  # 4 px


def _read(path: Path) -> np.ndarray:
    m = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert m is not None, path
    return m


def _check_scene_after(data: Path, original_text: str, images: dict):
    meta = json.loads((data / "transforms.json").read_text())
    assert [f["instance_file_path"] for f in meta["frames"]] == ["instances/a.png", "instances/b.png"]
    assert meta["user_note"] == "keep me"
    assert (data / "transforms.json.bak").read_text() == original_text
    assert {p.name: p.read_bytes() for p in (data / "images").iterdir()} == images


def test_paint_overlap_small_and_ids():
    label, st = paint_masks(np.stack([B, A, TINY]), np.array([0.5, 0.9, 0.99]), min_area_frac=0.01)
    assert label.dtype == np.uint16 and label.shape == (H, W)
    # A (higher score) wins the overlap and gets ID 1; the 4-px mask is under 1 % of 768 px and is dropped
    assert np.all(label[A] == 1)
    assert np.all(label[B & ~A] == 2)
    assert label[TINY].max() == 0
    assert st == {"input": 3, "dropped_small": 1, "dropped_covered": 0, "kept": 2}
    # a mask hidden under a better one disappears; IDs stay contiguous
    label, st = paint_masks(np.stack([A, _rect(3, 5, 3, 5)]), np.array([0.9, 0.1]), min_area_frac=0.001)
    assert set(np.unique(label)) == {0, 1} and st["dropped_covered"] == 1
    # without scores, larger masks are painted first: the smaller A (192 px) stays visible on top of B (216 px);
    # IDs then follow the visible area (A 192 px, B 168 px)
    label, _ = paint_masks(np.stack([B, A]), None, min_area_frac=0.0)
    assert np.all(label[A] == 1) and np.all(label[B & ~A] == 2)


def test_rle_decoding_hand_made():
    # counts [3, 2, 5] in column-major order on a 2x5 image: pixels 3,4 set -> (1,1) and (0,2)
    expected = np.zeros((2, 5), bool)
    expected[1, 1] = expected[0, 2] = True
    np.testing.assert_array_equal(rle_decode({"size": [2, 5], "counts": [3, 2, 5]}), expected)
    np.testing.assert_array_equal(rle_decode({"size": [2, 5], "counts": "325"}), expected)
    # delta coding (i > 2 is relative to i - 2), negative deltas, multi-character values
    assert rle_counts_from_string("3252") == [3, 2, 5, 4]
    assert rle_counts_from_string("3:5G") == [3, 10, 5, 1]
    assert rle_counts_from_string(b"T3") == [100]
    assert rle_counts_to_string([3, 10, 5, 1]) == "3:5G"
    # a mask starting with foreground has a leading zero run
    m = np.zeros((3, 4), bool)
    m[0, 0] = m[2, 3] = m[1, 2] = True
    enc = rle_encode(m, compressed=False)
    assert enc["counts"][0] == 0
    np.testing.assert_array_equal(rle_decode(enc), m)
    np.testing.assert_array_equal(rle_decode(rle_encode(m)), m)
    with pytest.raises(MaskImportError):
        rle_decode({"size": [2, 5], "counts": [3, 2]})


def test_rle_matches_pycocotools():
    mask_utils = pytest.importorskip("pycocotools.mask")
    rng = np.random.default_rng(3)
    for _ in range(5):
        m = rng.random((37, 53)) < rng.uniform(0.05, 0.9)
        m[5:30, 10:40] = True
        coco = mask_utils.encode(np.asfortranarray(m.astype(np.uint8)))
        np.testing.assert_array_equal(rle_decode({"size": coco["size"], "counts": coco["counts"]}), m)
        assert rle_encode(m)["counts"] == coco["counts"].decode()


def test_cropformer_npz_and_png(scene, tmp_path):
    data, text, images = scene
    src = tmp_path / "cropformer"
    src.mkdir()
    np.savez(src / "a.npz", pred_masks=np.stack([B, A, TINY]), pred_scores=np.array([0.5, 0.9, 0.99], np.float32))
    # b: an 8-bit id map at twice the image resolution (resized with nearest neighbour), ids arbitrary
    ids = np.zeros((2 * H, 2 * W), np.uint8)
    ids[:, :20], ids[:, 40:] = 7, 200
    cv2.imwrite(str(src / "b.png"), ids)
    s = import_masks("cropformer", src, data, min_area_frac=0.01, verbose=False)
    a = _read(data / "instances" / "a.png")
    assert a.dtype == np.uint16 and a.shape == (H, W)
    assert np.all(a[A] == 1) and np.all(a[B & ~A] == 2) and a[TINY].max() == 0
    b = _read(data / "instances" / "b.png")
    # compacted by area: id 200 (24 of 64 columns) -> 1, id 7 (20 columns) -> 2
    assert b.shape == (H, W) and np.all(b[:, 20:] == 1) and np.all(b[:, :10] == 2) and np.all(b[:, 10:20] == 0)
    assert s["frames_written"] == 2 and s["masks_kept"] == 4 and s["masks_dropped_small"] == 1
    assert s["transforms_rewritten"]
    _check_scene_after(data, text, images)
    # re-import needs --overwrite; nothing changes in transforms.json then, and the backup stays the original
    with pytest.raises(MaskImportError, match="overwrite"):
        import_masks("cropformer", src, data, verbose=False)
    s = import_masks("cropformer", src, data, overwrite=True, verbose=False)
    assert not s["transforms_rewritten"]
    _check_scene_after(data, text, images)


def test_cropformer_npz_scores_key_and_missing(scene, tmp_path):
    data, _, _ = scene
    src = tmp_path / "cf"
    src.mkdir()
    np.savez(src / "a.npz", pred_masks=np.stack([A, B]).astype(np.uint8), scores=np.array([0.2, 0.8]))
    with pytest.raises(MaskImportError, match="allow-missing"):
        import_masks("cropformer", src, data, verbose=False)
    assert not (data / "instances").exists() or not any((data / "instances").iterdir())
    s = import_masks("cropformer", src, data, allow_missing=True, verbose=False)
    a = _read(data / "instances" / "a.png")
    assert np.all(a[B] == 1) and np.all(a[A & ~B] == 2)  # B has the higher score here
    assert _read(data / "instances" / "b.png").max() == 0 and s["frames_missing"] == 1


def _write_amg_folder(folder: Path, masks, ious):
    folder.mkdir(parents=True)
    rows = [SAM_HEADER]
    for i, (m, iou) in enumerate(zip(masks, ious)):
        cv2.imwrite(str(folder / f"{i}.png"), m.astype(np.uint8) * 255)
        ys, xs = np.nonzero(m)
        rows.append(f"{i},{int(m.sum())},{xs.min()},{ys.min()},{xs.ptp() + 1},{ys.ptp() + 1},{xs.mean()},{ys.mean()},"
                    f"{iou},0.97,0,0,{W},{H}")
    (folder / "metadata.csv").write_text("\n".join(rows))


def test_sam_amg_folders_and_coco_rle_json(scene, tmp_path):
    data, text, images = scene
    src = tmp_path / "sam"
    # a: amg.py binary_mask output; b: coco_rle json (compressed strings) mixed with SAM's uncompressed counts
    _write_amg_folder(src / "a", [A, B, TINY], [0.91, 0.95, 0.99])
    anns = [{"segmentation": rle_encode(A), "area": int(A.sum()), "predicted_iou": 0.97, "stability_score": 0.9},
            {"segmentation": rle_encode(B, compressed=False), "area": int(B.sum()), "predicted_iou": 0.9,
             "stability_score": 0.99}]
    (src / "b.json").write_text(json.dumps(anns))
    s = import_masks("sam", src, data, min_area_frac=0.01, verbose=False)
    a = _read(data / "instances" / "a.png")
    assert np.all(a[B] == 1) and np.all(a[A & ~B] == 2) and a[TINY].max() == 0  # predicted_iou 0.95 > 0.91
    b = _read(data / "instances" / "b.png")
    assert np.all(b[A] == 1) and np.all(b[B & ~A] == 2)
    assert s["masks_kept"] == 4
    _check_scene_after(data, text, images)
    # another score column flips the overlap of b
    import_masks("sam", src, data, score_key="stability_score", overwrite=True, min_area_frac=0.01, verbose=False)
    b = _read(data / "instances" / "b.png")
    assert np.all(b[B] == 1)


def test_png_rgb_and_16bit(scene, tmp_path):
    data, text, images = scene
    src = tmp_path / "png"
    src.mkdir()
    rgb = np.zeros((H, W, 3), np.uint8)
    rgb[:, :8] = (255, 0, 0)
    rgb[:, 8:24] = (0, 128, 255)
    rgb[0, 31] = (9, 9, 9)  # one-pixel colour: below 0.1 % of 768 px? 1 px >= 0.77 px, kept
    cv2.imwrite(str(src / "a.png"), rgb)
    ids16 = np.zeros((H, W), np.uint16)
    ids16[:12] = 40000
    ids16[12:, :4] = 3
    cv2.imwrite(str(src / "b.png"), ids16)
    s = import_masks("png", src, data, verbose=False)
    a = _read(data / "instances" / "a.png")
    assert set(np.unique(a)) == {0, 1, 2, 3}
    assert np.all(a[:, 8:24] == 1) and np.all(a[:, :8] == 2) and a[0, 31] == 3 and a[5, 30] == 0
    b = _read(data / "instances" / "b.png")
    assert np.all(b[:12] == 1) and np.all(b[12:, :4] == 2)
    assert s["masks_kept"] == 5
    _check_scene_after(data, text, images)
    with pytest.raises(MaskImportError, match="unknown mask format"):
        import_masks("detectron", src, data, verbose=False)


def test_run_sam_tiny_random_weights(scene, tmp_path):
    """The real loading path (registry builder + torch.load of a local state dict) with a tiny random SAM."""
    torch = pytest.importorskip("torch")
    sa = pytest.importorskip("segment_anything")
    from segment_anything.build_sam import _build_sam

    def tiny(checkpoint=None):
        return _build_sam(encoder_embed_dim=16, encoder_depth=1, encoder_num_heads=1, encoder_global_attn_indexes=[],
                          checkpoint=checkpoint)

    sa.sam_model_registry["cues3d_test_tiny"] = tiny
    try:
        torch.manual_seed(0)
        ckpt = tmp_path / "tiny_sam.pth"
        torch.save(tiny().state_dict(), ckpt)
        data, text, images = scene
        s = run_sam(data, ckpt, model_type="cues3d_test_tiny", points_per_side=1, pred_iou_thresh=0.0,
                    stability_score_thresh=0.0, verbose=False)
    finally:
        del sa.sam_model_registry["cues3d_test_tiny"]
    for stem in ("a", "b"):
        m = _read(data / "instances" / f"{stem}.png")
        assert m.dtype == np.uint16 and m.shape == (H, W)
        ids = np.unique(m[m > 0])
        np.testing.assert_array_equal(ids, np.arange(1, len(ids) + 1))  # possibly empty, always contiguous
    assert s["frames_written"] == 2
    _check_scene_after(data, text, images)
    with pytest.raises(MaskImportError, match="checkpoint not found"):
        run_sam(data, tmp_path / "nope.pth", overwrite=True, verbose=False)


# ---------------------------------------------------------------------- resumable automatic masks (masks sam)
def _four_frame_scene(root: Path) -> Path:
    data = root / "scene4"
    (data / "images").mkdir(parents=True)
    frames = []
    for i in range(4):
        img = np.zeros((H, W, 3), np.uint8)
        img[:, : 4 + 6 * i] = 255  # frame i: a white band of 4 + 6 i columns on the left
        cv2.imwrite(str(data / "images" / f"{i:03d}.png"), img)
        frames.append({"file_path": f"images/{i:03d}.png", "transform_matrix": np.eye(4).tolist()})
    (data / "transforms.json").write_text(json.dumps({"camera_model": "OPENCV", "fl_x": 20.0, "fl_y": 20.0,
                                                      "cx": 16.0, "cy": 12.0, "w": W, "h": H, "frames": frames}))
    return data


def _stub_generator(calls: list, fail_at=None):
    """SAM-shaped output from the image itself: the white band (score 0.9) and the rest (0.8)."""
    def generate(rgb):
        calls.append(int((rgb[0, :, 0] > 127).sum()))  # which frame: its band width
        if fail_at is not None and len(calls) == fail_at:
            raise RuntimeError("killed")
        band = rgb[..., 0] > 127
        return [{"segmentation": band, "predicted_iou": 0.9}, {"segmentation": ~band, "predicted_iou": 0.8}]
    return generate


def test_generate_masks_writes_each_frame_and_resumes_where_it_stopped(tmp_path):
    from cues3d_ns.data.masks import RUN_STATE_NAME, generate_masks

    data = _four_frame_scene(tmp_path)
    before = (data / "transforms.json").read_text()
    calls: list = []
    with pytest.raises(RuntimeError, match="killed"):
        generate_masks(data, _stub_generator(calls, fail_at=3), "stub", {"k": 1}, verbose=False)
    # frames 0 and 1 are on disk already; transforms.json is untouched until every frame is done
    assert sorted(p.name for p in (data / "instances").glob("*.png")) == ["000.png", "001.png"]
    assert (data / "instances" / RUN_STATE_NAME).is_file() and (data / "transforms.json").read_text() == before
    # a different setting is not a resume
    with pytest.raises(MaskImportError, match=r"unfinished run with other settings \(k\)"):
        generate_masks(data, _stub_generator([]), "stub", {"k": 2}, verbose=False)
    calls = []
    s = generate_masks(data, _stub_generator(calls), "stub", {"k": 1}, verbose=False)
    assert calls == [16, 22]  # only frames 2 and 3 were segmented (bands of 4 + 6 i columns)
    assert s["frames_resumed"] == 2 and s["frames_written"] == 4 and s["masks_per_frame"] == 2.0
    assert not (data / "instances" / RUN_STATE_NAME).exists()
    meta = json.loads((data / "transforms.json").read_text())
    assert [f["instance_file_path"] for f in meta["frames"]] == [f"instances/{i:03d}.png" for i in range(4)]
    for i in range(4):  # the same maps as an uninterrupted run: band = 1 (higher score), rest = 2
        m = _read(data / "instances" / f"{i:03d}.png")
        assert np.all(m[:, : 4 + 6 * i] == 1) and np.all(m[:, 4 + 6 * i:] == 2)
    # finished: starting again needs --overwrite, which redoes every frame
    with pytest.raises(MaskImportError, match="exist already"):
        generate_masks(data, _stub_generator([]), "stub", {"k": 1}, verbose=False)
    calls = []
    generate_masks(data, _stub_generator(calls), "stub", {"k": 2}, overwrite=True, verbose=False)
    assert len(calls) == 4


def test_sam_device_default_and_missing_extra(scene, tmp_path, monkeypatch):
    import sys

    import torch

    from cues3d_ns.core.extras import MissingExtraError
    from cues3d_ns.data import masks as mask_import

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert mask_import.default_device() == "cuda"
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert mask_import.default_device() == "cpu"
    monkeypatch.setitem(sys.modules, "segment_anything", None)  # as if the [sam] extra were not installed
    with pytest.raises(MissingExtraError, match=r"cues3d masks sam needs the optional \[sam\] extra: "
                                                r"pip install 'segment-anything==1\.0'"):
        run_sam(scene[0], tmp_path / "x.pth", verbose=False)


def test_cli_reports_a_missing_extra_in_one_line(scene, tmp_path, monkeypatch):
    import sys

    from cues3d_ns import cli

    ckpt = tmp_path / "sam.pth"
    ckpt.write_bytes(b"")
    monkeypatch.setitem(sys.modules, "segment_anything", None)
    monkeypatch.setattr(sys, "argv", ["cues3d", "masks", "sam", "--data", str(scene[0]), "--checkpoint", str(ckpt)])
    with pytest.raises(SystemExit) as exit_info:
        cli.entrypoint()
    message = str(exit_info.value.code)
    assert message.startswith("cues3d: cues3d masks sam needs the optional [sam] extra: pip install") and "\n" not in message
