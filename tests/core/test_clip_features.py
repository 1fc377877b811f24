"""CLIP mask voting and instance queries, end to end with a tiny randomly initialised CLIP (no weights downloaded).

The tiny model is registered with open_clip from a JSON config, its random state dict saved to a file and loaded
back through :func:`load_clip`, so the real offline loading path is exercised.
"""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from cues3d_ns.core.clip_features import (
    GREY,
    ClipWeightsError,
    class_prompts,
    clip_votes,
    extract_mask_features,
    instance_embeddings,
    load_clip,
    mask_crops,
    rank_instances,
    score_masks,
)

TINY = "cues3d-test-tiny-clip"
TINY_CFG = {
    "embed_dim": 32,
    "vision_cfg": {"image_size": 32, "layers": 1, "width": 32, "head_width": 16, "patch_size": 16},
    # vocab_size must be the BPE tokenizer's; a short context keeps the text tower tiny.
    "text_cfg": {"context_length": 16, "vocab_size": 49408, "width": 32, "heads": 2, "layers": 1},
}
NAMES = ["unlabeled", "wall", "chair", "sofa"]
MIN_AREA = 50


@pytest.fixture(scope="module")
def tiny_clip(tmp_path_factory):
    import open_clip

    root = tmp_path_factory.mktemp("clip")
    cfg_file = root / f"{TINY}.json"
    cfg_file.write_text(json.dumps(TINY_CFG))
    open_clip.add_model_config(cfg_file)
    torch.manual_seed(0)
    reference = open_clip.create_model(TINY)  # random init, nothing loaded
    ckpt = root / "tiny_clip.pt"
    torch.save(reference.state_dict(), ckpt)
    clip = load_clip(TINY, ckpt, "cpu", config_file=cfg_file)
    return clip, reference, ckpt


def _scene():
    """Two 40x48 views; per view the instances with >= MIN_AREA pixels are listed in EXPECTED."""
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 256, (40, 48, 3), dtype=np.uint8) for _ in range(2)]
    m0 = np.zeros((40, 48), np.int16)
    m0[2:20, 2:14] = 1  # 216 px
    m0[25:35, 30:45] = 2  # 150 px
    m0[36:40, 0:5] = 3  # 20 px: below MIN_AREA
    m1 = np.zeros((40, 48), np.int16)
    m1[10:30, 10:30] = 1  # 400 px
    m1[0:8, 40:48] = 3  # 64 px; instance 2 is absent
    return images, [m0, m1]


EXPECTED = {0: [1, 2], 1: [1, 3]}


def test_checkpoint_is_required_and_never_downloaded(tmp_path):
    with pytest.raises(ClipWeightsError, match="pass a local checkpoint file.*never downloads"):
        load_clip("ViT-B-32", None)
    with pytest.raises(ClipWeightsError, match="missing"):
        load_clip("ViT-B-32", tmp_path / "nope.bin")
    fake = tmp_path / "w.bin"
    fake.write_bytes(b"")
    with pytest.raises(ClipWeightsError, match="hf-hub"):
        load_clip("hf-hub:laion/CLIP-ViT-B-32-laion2B-s34B-b79K", fake)
    with pytest.raises(ClipWeightsError, match="unknown open_clip model"):
        load_clip("no-such-model", fake)


def test_loaded_weights_are_the_saved_ones(tiny_clip):
    clip, reference, _ = tiny_clip
    model, preprocess, tokenizer = clip  # unpacks like a 3-tuple
    assert not model.training
    for (name, a), (_, b) in zip(model.state_dict().items(), reference.state_dict().items()):
        assert torch.equal(a, b), name
    assert tokenizer(["a photo of a chair."]).shape == (1, 16)  # offline BPE vocab, the config's context length


def test_mask_crops_are_square_masked_and_filtered():
    images, maps = _scene()
    crops = mask_crops(images[0], maps[0], min_area=MIN_AREA)
    assert [u for u, _ in crops] == EXPECTED[0]
    u, crop = crops[0]
    assert crop.shape == (18, 18, 3) and crop.dtype == np.uint8  # 18x12 box padded to a square
    np.testing.assert_array_equal(crop[:, 3:15], images[0][2:20, 2:14])  # the mask fills its box: kept as is
    assert (crop[:, :3] == GREY).all() and (crop[:, 15:] == GREY).all()  # padding
    # Pixels of the box outside the mask are greyed.
    m = np.zeros((10, 10), np.int16)
    m[2:8, 2:8] = 4
    m[2, 2] = 0
    img = np.full((10, 10, 3), 200, np.uint8)
    (_, c), = mask_crops(img, m, min_area=1)
    assert (c[0, 0] == GREY).all() and (c[1, 1] == 200).all()
    (_, c), = mask_crops(img, m, min_area=1, background="keep", margin=0.5)
    assert c.shape == (10, 10, 3) and (c == 200).all()
    (_, c), = mask_crops(img, m, min_area=1, background="blur")
    assert c.shape == (6, 6, 3)
    assert mask_crops(img, m, min_area=1000) == []
    with pytest.raises(ValueError, match="uint8"):
        mask_crops(img.astype(np.float32), m)


def test_score_masks_shapes(tiny_clip):
    clip, _, _ = tiny_clip
    images, maps = _scene()
    crops = mask_crops(images[0], maps[0], MIN_AREA)
    _, prompts = class_prompts(NAMES)
    assert prompts == ["a photo of a wall.", "a photo of a chair.", "a photo of a sofa."]
    probs = score_masks(*clip, crops, prompts, "cpu")
    assert probs.shape == (2, 3) and probs.dtype == np.float32
    np.testing.assert_allclose(probs.sum(1), 1.0, rtol=1e-5)
    cos = score_masks(*clip, [c for _, c in crops], prompts, "cpu", similarity="cosine")
    assert cos.shape == (2, 3) and (np.abs(cos) <= 1 + 1e-5).all()


def test_clip_votes_thresholds_and_queries(tiny_clip):
    clip, _, _ = tiny_clip
    images, maps = _scene()
    V = clip_votes(images, maps, NAMES, clip, min_area=MIN_AREA)
    assert V.shape == (4, len(NAMES)) and V.dtype == np.int64  # K = 3 from the maps, even if 3 were filtered

    features = extract_mask_features(clip, images, maps, min_area=MIN_AREA)
    assert features.view.tolist() == [0, 0, 1, 1] and features.instance.tolist() == [1, 2, 1, 3]
    np.testing.assert_allclose(np.linalg.norm(features.embeddings, axis=1), 1.0, rtol=1e-5)

    none = clip_votes(None, maps, NAMES, clip, threshold=1.01, features=features)
    assert none.sum() == 0
    for similarity in ("softmax", "cosine"):
        every = clip_votes(None, maps, NAMES, clip, num_instances=3, threshold=-1, similarity=similarity,
                           features=features)
        # One vote per (view, mask >= MIN_AREA): instance 1 in both views, 2 and 3 in one each, 0 never.
        assert every.sum(1).tolist() == [0, 2, 1, 1]
        assert every[:, 0].sum() == 0  # "unlabeled" is never prompted

    emb = instance_embeddings(features, num_instances=4)
    assert emb.shape == (5, 32)
    np.testing.assert_allclose(emb[1], features.embeddings[[0, 2]].mean(0), rtol=1e-5)
    assert (emb[0] == 0).all() and (emb[4] == 0).all()
    scores = rank_instances("chair", clip, emb)
    assert scores.shape == (5,) and scores.dtype == np.float32
    assert np.isneginf(scores[[0, 4]]).all()
    assert np.isfinite(scores[1:4]).all() and (np.abs(scores[1:4]) <= 1 + 1e-5).all()
    assert np.argsort(-scores)[-2:].tolist() in ([0, 4], [4, 0])  # unseen instances rank last


def test_missing_clip_extra_is_one_line_with_the_pip_command(monkeypatch):
    import sys

    from cues3d_ns.core.clip_features import _import_open_clip
    from cues3d_ns.core.extras import MissingExtraError

    monkeypatch.setitem(sys.modules, "open_clip", None)  # as if the [clip] extra were not installed
    with pytest.raises(MissingExtraError, match=r"needs the optional \[clip\] extra: pip install 'open_clip_torch==2\.32\.0'"):
        _import_open_clip()


def test_extras_pins_are_the_pyproject_extras():
    """The pip line a missing extra prints is the requirement pyproject.toml declares for that extra."""
    import tomllib

    from cues3d_ns.core.extras import EXTRAS

    extras = tomllib.loads((Path(__file__).resolve().parents[2] / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    for name, (_, requirement) in EXTRAS.items():
        assert extras[name] == [requirement], name
    assert "cues3d-ns[clip,sam]" in extras["test"]  # the test suite runs the CLIP and SAM tests
    assert "cuda" not in extras
