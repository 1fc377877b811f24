"""Validation and loading of user label maps (cues3d_ns.io.label_io) and the checkpointed store."""

import json
import logging

import cv2
import numpy as np
import pytest
import torch

from cues3d_ns.io import label_io
from cues3d_ns.io.label_io import LabelDataError
from cues3d_ns.method.state import LabelStore


def _write(path, array):
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), array)
    return path


def test_missing_file_names_the_file(tmp_path):
    with pytest.raises(LabelDataError, match=r"frame_1\.png: instance mask file is missing"):
        label_io.read_label_map(tmp_path / "instances" / "frame_1.png")


def test_unreadable_file(tmp_path):
    path = tmp_path / "bad.png"
    path.write_bytes(b"this is not a png")
    with pytest.raises(LabelDataError, match=r"bad\.png: .*unreadable"):
        label_io.read_label_map(path)


def test_rgb_instead_of_single_channel(tmp_path):
    path = _write(tmp_path / "rgb.png", np.zeros((8, 8, 3), np.uint8))
    with pytest.raises(LabelDataError, match=r"rgb\.png: .*3 channels \(RGB\).*single-channel"):
        label_io.read_label_map(path)


def test_16_bit_ids_are_kept(tmp_path):
    m = np.zeros((6, 8), np.uint16)
    m[:3] = 40000
    m[3:, :2] = 7
    out = label_io.read_label_map(_write(tmp_path / "m.png", m))
    assert out.dtype == np.uint16 and set(np.unique(out)) == {0, 7, 40000}


def test_size_mismatch_is_an_error_and_same_aspect_is_resized_nearest(tmp_path):
    m = np.zeros((60, 80), np.uint16)
    m[:, 40:] = 513  # a value that interpolation would corrupt
    with pytest.raises(LabelDataError, match=r"80x60 but its image is 100x60"):
        label_io.fit_to_camera(m, 60, 100, tmp_path / "x.png")
    small = label_io.fit_to_camera(m, 30, 40, tmp_path / "x.png")
    assert small.shape == (30, 40)
    assert set(np.unique(small)) == {0, 513}
    assert (small[:, 20:] == 513).all() and (small[:, :20] == 0).all()


def test_compaction_orders_by_area_and_caps(tmp_path, caplog):
    m = np.zeros((10, 10), np.uint16)
    m[0:5] = 900  # 50 px
    m[5:8] = 3  # 30 px
    m[8, :] = 65000  # 10 px
    m[9, :4] = 12  # 4 px
    compact, dropped = label_io.compact_instance_ids(m, max_ids=10)
    assert dropped == 0
    assert compact[0, 0] == 1 and compact[5, 0] == 2 and compact[8, 0] == 3 and compact[9, 0] == 4
    assert compact.dtype == np.int16
    paths = [_write(tmp_path / f"f{i}.png", m) for i in range(3)]
    with caplog.at_level(logging.WARNING):
        maps, stats = label_io.load_instance_maps(paths, [(10, 10)] * 3, max_ids=2)
    assert stats["frames_truncated"] == 3 and stats["masks_dropped"] == 6
    assert all(int(x.max()) == 2 for x in maps)
    assert (maps[0][8:] == 0).all()  # the smallest masks became "no mask"
    assert sum("keeping the 2 largest" in r.getMessage() for r in caplog.records) == 1  # said once


def test_resolve_paths_prefers_frame_key_then_folder(tmp_path):
    (tmp_path / "transforms.json").write_text(json.dumps({"frames": [
        {"file_path": "images/a.jpg", "instance_file_path": "masks_cropformer/a_mask.png"},
        {"file_path": "images/b.jpg"},
    ]}))
    paths = label_io.resolve_label_paths(tmp_path, [tmp_path / "images/a.jpg", tmp_path / "images/b.jpg"])
    assert paths == [tmp_path / "masks_cropformer/a_mask.png", tmp_path / "instances/b.png"]
    # --data may also name the transforms file itself
    assert label_io.resolve_label_paths(tmp_path / "transforms.json", [tmp_path / "images/b.jpg"]) == [tmp_path / "instances/b.png"]


def test_user_files_are_not_modified(tmp_path):
    m = (np.arange(120).reshape(10, 12) % 5).astype(np.uint8)
    path = _write(tmp_path / "m.png", m)
    before = path.read_bytes()
    label_io.load_instance_maps([path], [(5, 6)], max_ids=3)
    assert path.read_bytes() == before


def test_label_store_lookup_and_checkpoint_roundtrip():
    a = np.arange(12, dtype=np.int16).reshape(3, 4)
    b = np.arange(6, dtype=np.int16).reshape(2, 3) + 100
    store = LabelStore()
    store.set_maps([a, b])
    idx = torch.tensor([[0, 2, 3], [1, 1, 2], [0, 0, 0]])
    assert store.lookup(idx).tolist() == [11, 105, 0]
    store.phase.fill_(3)
    # A store built empty (ns-viewer reads no masks) takes the checkpoint's shapes.
    fresh = LabelStore()
    fresh.load_state_dict(store.state_dict())
    assert int(fresh.phase) == 3
    assert np.array_equal(fresh.get_map(1).numpy(), b)


def test_label_store_view_support_only_after_phase_2():
    """Before phase 2 the maps hold each image's own mask IDs (mask 1 of view 0 and of view 1 are unrelated), so
    there is no view support; after the switch each global ID's support is the fraction of views holding it, also
    in a store loaded from the checkpoint (what cues3d eval / export read)."""
    store = LabelStore()
    store.set_maps([np.array([[1, 2]], np.int16), np.array([[1, 0]], np.int16)])
    assert store.view_support(4) is None
    store.start_cross_entropy_phase([np.array([[1, 2]], np.int16), np.array([[3, 1]], np.int16)], num_instances=3)
    assert np.allclose(store.view_support(4), [0.0, 1.0, 0.5, 0.5])
    fresh = LabelStore()
    fresh.load_state_dict(store.state_dict())
    assert np.allclose(fresh.view_support(4), [0.0, 1.0, 0.5, 0.5])
    assert LabelStore().view_support(4) is None  # an empty store (ns-viewer before loading)


def test_semantic_state_loads_into_an_empty_model():
    from cues3d_ns.method.state import SemanticState

    a = SemanticState(10)
    a.set(np.arange(10) % 3, np.linspace(0, 1, 10), ["unlabeled", "wall", "chair"], np.eye(3), [1])
    b = SemanticState(10)  # as built by ns-viewer before the checkpoint is loaded
    b.load_state_dict(a.state_dict())
    assert b.class_names == ["unlabeled", "wall", "chair"] and b.class_is_stuff.tolist() == [False, True, False]
    out = b.outputs(torch.tensor([[1, 2], [0, 4]]), torch.rand(10, 3))
    assert out["semantic_id"][..., 0].tolist() == [[1, 2], [0, 1]]
    assert torch.equal(out["panoptic_rgb"][0, 0], out["semantic_rgb"][0, 0])  # instance 1 has class 1 = wall: stuff takes its class colour
