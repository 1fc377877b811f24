"""Multi-view semantic voting (paper Sec. 3.5), things/stuff panoptic maps, colours and persistence."""

import json
import time

import numpy as np
import pytest

from cues3d_ns.core import semantics
from cues3d_ns.core.palette import instance_palette
from cues3d_ns.core.semantics import (
    DEFAULT_STUFF,
    colorize_panoptic,
    colorize_semantic,
    instance_class_confidence,
    instance_classes,
    mask_classes,
    panoptic_map,
    panoptic_segment_ids,
    semantic_map,
    semantic_palette,
    stuff_class_ids,
    voting_matrix,
)
from cues3d_ns.io import votes as votes_io
from cues3d_ns.io.votes import load_votes, save_votes

NAMES = ["unlabeled", "wall", "floor", "chair", "sofa", "table"]
WALL, FLOOR, CHAIR, SOFA, TABLE = 1, 2, 3, 4, 5


def _three_views():
    """3 views of 2 instances: instance 1 is a chair in views 0 and 2 but a sofa in view 1 (huge there);
    instance 2 is absent from view 1."""
    inst, sem = [], []
    # view 0: instance 1 (chair) on the left, instance 2 (table) on the right
    m = np.zeros((6, 8), np.int16); s = np.zeros((6, 8), np.uint8)
    m[:, :4] = 1; s[:, :4] = CHAIR
    m[:, 5:] = 2; s[:, 5:] = TABLE
    inst.append(m); sem.append(s)
    # view 1: instance 1 fills almost the whole image and the segmenter says sofa; instance 2 out of view
    m = np.ones((6, 8), np.int16); s = np.full((6, 8), SOFA, np.uint8)
    m[0, 0] = 0
    inst.append(m); sem.append(s)
    # view 2: instance 1 is a small chair, partly over class-0 pixels (which must not count); instance 2 a table
    m = np.zeros((6, 8), np.int16); s = np.zeros((6, 8), np.uint8)
    m[:2, :2] = 1; s[0, :2] = CHAIR  # row 1 of the mask is class 0
    m[3:, 3:] = 2; s[3:, 3:] = TABLE
    inst.append(m); sem.append(s)
    return inst, sem


def test_majority_over_views_with_one_vote_per_view():
    inst, sem = _three_views()
    V = voting_matrix(inst, sem, num_instances=2, num_classes=len(NAMES))
    assert V.shape == (3, len(NAMES)) and V.dtype == np.int64
    # The sofa view has 47 sofa pixels against 24 + 2 chair pixels, but it is one vote against two.
    assert V[1].tolist() == [0, 0, 0, 2, 1, 0]
    # Instance 2 is absent from view 1: two votes, not three.
    assert V[2].tolist() == [0, 0, 0, 0, 0, 2]
    assert V[0].sum() == 0 and V[:, 0].sum() == 0  # "no instance" never votes, "none" never wins a vote
    cls = instance_classes(V)
    assert cls.tolist() == [0, CHAIR, TABLE]
    np.testing.assert_allclose(instance_class_confidence(V), [0.0, 2 / 3, 1.0], rtol=1e-6)


def test_mask_classes_majority_in_the_masks_own_view():
    """Each mask takes the class it overlaps most in its own view; class-0 pixels do not count; ties -> smaller."""
    m0 = np.array([[1, 1, 1, 2], [1, 0, 2, 2]])
    s0 = np.array([[4, 4, 2, 0], [0, 1, 0, 0]])
    m1 = np.array([[1, 1, 3, 3], [1, 1, 3, 3]])
    s1 = np.array([[2, 2, 1, 1], [3, 3, 2, 2]])
    # view 0: mask 1 -> {4: 2, 2: 1} (its class-0 pixel ignored) = 4; mask 2 only over class 0 -> 0.
    # view 1: mask 1 -> {2: 2, 3: 2} tie = 2; mask 3 -> {1: 2, 2: 2} tie = 1.
    got = mask_classes([m0, m1], [s0, s1], frames=[0, 0, 1, 1], mask_ids=[1, 2, 1, 3], num_classes=5)
    np.testing.assert_array_equal(got, [4, 0, 2, 1])
    np.testing.assert_array_equal(mask_classes([m0], [s0], [0], [2], num_classes=5, ignore_class=None), [0])
    with pytest.raises(ValueError, match="semantic"):
        mask_classes([m0], [s0], [0], [1], num_classes=4)


def test_class_zero_pixels_are_ignored():
    m = np.ones((4, 4), np.int16)
    s = np.zeros((4, 4), np.uint8)
    s[0, 0] = SOFA  # 1 sofa pixel against 15 "none" pixels: sofa wins, none does not count
    V = voting_matrix([m], [s], 1, len(NAMES))
    assert V[1].tolist() == [0, 0, 0, 0, 1, 0]
    # An instance whose pixels are all class 0 casts no vote at all.
    V = voting_matrix([m], [np.zeros_like(s)], 1, len(NAMES))
    assert V.sum() == 0 and instance_classes(V).tolist() == [0, 0]
    # With ignore_class=None, class 0 is an ordinary class.
    V = voting_matrix([m], [s], 1, len(NAMES), ignore_class=None)
    assert V[1, 0] == 1


def test_ties_go_to_the_smaller_class_id():
    # Within a view: equal overlap with sofa and chair → chair (smaller ID).
    m = np.ones((2, 4), np.int16)
    s = np.array([[SOFA, SOFA, CHAIR, CHAIR]] * 2, np.uint8)
    V = voting_matrix([m], [s], 1, len(NAMES))
    assert V[1].tolist() == [0, 0, 0, 1, 0, 0]
    # Across views: one vote each → the smaller class ID wins.
    V = voting_matrix([m, m], [np.full_like(s, TABLE), np.full_like(s, SOFA)], 1, len(NAMES))
    assert instance_classes(V)[1] == SOFA
    assert instance_class_confidence(V)[1] == pytest.approx(0.5)


def test_bad_inputs_are_named():
    m = np.ones((2, 2), np.int16)
    with pytest.raises(ValueError, match="differ in shape"):
        voting_matrix([m], [np.zeros((3, 2), np.uint8)], 1, 3)
    with pytest.raises(ValueError, match=r"view 0: semantic map has IDs in \[7, 7\], expected 0..2"):
        voting_matrix([m], [np.full((2, 2), 7, np.uint8)], 1, 3)
    with pytest.raises(ValueError, match=r"instance map has IDs in \[1, 1\], expected 0..0"):
        voting_matrix([m], [np.zeros((2, 2), np.uint8)], 0, 3)
    with pytest.raises(ValueError, match="2 instance maps but 1 semantic maps"):
        voting_matrix([m, m], [m], 1, 3)


def test_voting_is_fast_at_paper_scale():
    rng = np.random.default_rng(0)
    inst = rng.integers(0, 201, (480, 640)).astype(np.int16)
    sem = rng.integers(0, 21, (480, 640)).astype(np.uint8)
    start = time.perf_counter()
    V = voting_matrix([inst] * 24, [sem] * 24, 200, 21)
    per_view = (time.perf_counter() - start) / 24
    assert V.sum() == 24 * 200
    assert per_view < 0.1  # 240 views well under a minute even on a loaded machine


def test_stuff_ids_and_panoptic_merge():
    assert DEFAULT_STUFF == ("wall", "floor", "ceiling")
    assert stuff_class_ids(NAMES) == [WALL, FLOOR]
    assert stuff_class_ids(["unlabeled", " Wall ", "chair"]) == [1]
    assert stuff_class_ids(["wall", "chair"]) == []  # class 0 is never stuff, whatever its name

    # instances 1 and 2 are both walls, 3 is a chair, 4 a sofa, 5 has no class
    inst = np.array([[1, 1, 2, 2, 0],
                     [3, 3, 2, 4, 5]], np.int16)
    cls = np.array([0, WALL, WALL, CHAIR, SOFA, 0])
    assert semantic_map(inst, cls).tolist() == [[1, 1, 1, 1, 0], [3, 3, 1, 4, 0]]
    sem, pan = panoptic_map(inst, cls, stuff_class_ids(NAMES))
    assert sem.tolist() == [[1, 1, 1, 1, 0], [3, 3, 1, 4, 0]]
    # Both wall instances → one (wall, 0) segment; things keep their IDs; unclassified → void (0, 0).
    assert pan.tolist() == [[0, 0, 0, 0, 0], [3, 3, 0, 4, 0]]
    seg = panoptic_segment_ids(sem, pan)
    assert len(np.unique(seg[sem == WALL])) == 1 and seg[0, 0] == WALL * 1000
    assert seg[1, 0] == CHAIR * 1000 + 3 and seg[1, 4] == 0
    with pytest.raises(ValueError, match="only 6 classes"):
        semantic_map(np.array([[9]]), cls)


def test_colours():
    pal = semantic_palette(len(NAMES))
    assert pal.shape == (6, 3) and pal.dtype == np.float32
    assert (pal[0] == 0).all() and (pal[1:] > 0).any(axis=1).all()
    assert len({tuple(c) for c in pal.round(3)}) == 6  # distinct
    np.testing.assert_array_equal(pal, semantic_palette(len(NAMES)))  # deterministic
    np.testing.assert_array_equal(semantic_palette(10)[:6], pal)  # a class keeps its colour as the list grows

    sem = np.array([[WALL, CHAIR, 0]])
    pan = np.array([[0, 3, 0]])
    rgb = colorize_semantic(sem, len(NAMES))
    assert rgb.dtype == np.uint8 and rgb.shape == (1, 3, 3)
    assert (rgb[0, 2] == 0).all()
    prgb = colorize_panoptic(sem, pan, len(NAMES), num_instances=10)
    assert (prgb[0, 0] == rgb[0, 0]).all()  # stuff: class colour
    np.testing.assert_array_equal(prgb[0, 1], (instance_palette(11)[3] * 255).round().astype(np.uint8))  # thing
    assert (prgb[0, 2] == 0).all()


def test_save_load_roundtrip(tmp_path):
    inst, sem = _three_views()
    V = voting_matrix(inst, sem, 2, len(NAMES))
    emb = np.random.default_rng(1).normal(size=(3, 4)).astype(np.float32)
    npz, js = save_votes(tmp_path / "run" / "semantic_votes.npz", V, NAMES, [FLOOR, WALL], source="semantic-maps",
                         embeddings=emb)
    assert npz.name == "semantic_votes.npz" and js.name == "semantic_votes.json"
    meta = json.loads(js.read_text())
    assert meta["instance_classes"] == {"1": CHAIR, "2": TABLE} and meta["stuff_ids"] == [WALL, FLOOR]
    for path in (tmp_path / "run" / "semantic_votes", npz, js):  # any of the three spellings
        got = load_votes(path)
        np.testing.assert_array_equal(got.votes, V)
        assert got.class_names == NAMES and got.stuff_ids == [WALL, FLOOR] and got.source == "semantic-maps"
        np.testing.assert_array_equal(got.instance_classes, instance_classes(V))
        np.testing.assert_array_equal(got.embeddings, emb)
    with np.load(npz, allow_pickle=False) as data:  # plain arrays only
        assert set(data.files) == {"votes", "instance_classes", "confidence", "embeddings"}
    save_votes(tmp_path / "plain", V, NAMES, [])
    assert load_votes(tmp_path / "plain").embeddings is None
    with pytest.raises(FileNotFoundError, match="missing"):
        load_votes(tmp_path / "nothing")
    with pytest.raises(ValueError, match="do not match"):
        save_votes(tmp_path / "bad", V[:, :3], NAMES, [])


def test_class_names_reader_is_label_io(tmp_path):
    (tmp_path / "classes.txt").write_text("\n".join(NAMES) + "\n\n")
    assert votes_io.load_class_names(tmp_path / "classes.txt") == NAMES


def test_iou_rule_lets_a_small_instance_that_spills_onto_the_table_vote_its_own_class():
    """A 10-pixel cup instance, 4 px over cup (class 2, 5 px in the view) and 6 px over table (class 1, 60 px):
    overlap votes table (6 > 4), IoU votes cup (4/11 vs 6/64). The table instance votes table under both rules."""
    sem = np.zeros((8, 10), np.int64)
    sem[:6, :] = 1          # table: 60 px
    sem[6, :5] = 2          # cup: 5 px
    inst = np.zeros_like(sem)
    inst[:6, :] = 1         # table instance over the table...
    inst[5, 4:10] = 2       # ...but its last 6 table pixels belong to the cup instance
    inst[6, :4] = 2         # and 4 of the 5 cup pixels
    ids, cls = semantics.view_votes(inst, sem, num_instances=2, num_classes=3)
    assert dict(zip(ids.tolist(), cls.tolist())) == {1: 1, 2: 1}
    ids, cls = semantics.view_votes(inst, sem, num_instances=2, num_classes=3, rule="iou")
    assert dict(zip(ids.tolist(), cls.tolist())) == {1: 1, 2: 2}
    # Summed over views exactly as the overlap rule; an unknown rule is named.
    votes = semantics.voting_matrix([inst, inst], [sem, sem], num_instances=2, num_classes=3, rule="iou")
    assert votes.tolist() == [[0, 0, 0], [0, 2, 0], [0, 0, 2]]
    with pytest.raises(ValueError, match="vote rule 'area'"):
        semantics.view_votes(inst, sem, 2, 3, rule="area")


def test_iou_rule_ignores_class_zero_in_the_union():
    """Unlabelled pixels neither vote nor enlarge the union: the IoU rule equals overlap when one class is seen."""
    sem = np.array([[0, 0, 3, 3]])
    inst = np.array([[1, 1, 1, 0]])
    for rule in semantics.VOTE_RULES:
        ids, cls = semantics.view_votes(inst, sem, num_instances=1, num_classes=4, rule=rule)
        assert ids.tolist() == [1] and cls.tolist() == [3]
