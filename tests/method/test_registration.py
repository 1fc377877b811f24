"""nerfstudio discovers both methods, their settings are the paper's, and --help documents every option."""

import os
import subprocess
import sys
from pathlib import Path

import torch

from nerfstudio.plugins.registry import discover_methods


def test_methods_are_discovered():
    methods, descriptions = discover_methods()
    assert {"cues3d", "cues3d-tiny"} <= set(methods)
    assert "Cues3D" in descriptions["cues3d"]


def test_paper_settings():
    methods, _ = discover_methods()
    paper = methods["cues3d"]
    assert paper.max_num_iterations == 30000
    assert paper.pipeline.phase_switch_step == 20000
    m = paper.pipeline.model
    assert m.num_instances == 200 and m.instance_hidden_layers == 4 and m.instance_layer_width == 256
    assert m.instance_samples_per_ray == 0  # exact volume rendering of the instance logits
    p = paper.pipeline
    assert (p.voxel_size, p.match_distance, p.min_matches) == (0.05, 0.075, 50)
    assert p.datamanager.dataparser.train_split_fraction == 0.8


def test_tiny_keeps_phase_proportions_and_thresholds():
    methods, _ = discover_methods()
    tiny = methods["cues3d-tiny"]
    assert tiny.pipeline.phase_switch_step / tiny.max_num_iterations == 2 / 3
    assert tiny.pipeline.model.num_instances == 200
    assert (tiny.pipeline.voxel_size, tiny.pipeline.match_distance, tiny.pipeline.min_matches) == (0.05, 0.075, 50)


def test_instance_field_is_four_hidden_layers_of_256():
    from cues3d_ns.method.instance_field import InstanceField

    field = InstanceField(num_instances=200, num_layers=5, layer_width=256, num_levels=4, log2_hashmap_size=12,
                          aabb=torch.tensor([[-1.0, -1, -1], [1, 1, 1]]), implementation="torch")
    linears = [m for m in field.mlp.modules() if m.__class__.__name__ == "Linear"]
    assert [lin.out_features for lin in linears] == [256, 256, 256, 256, 200]


def test_instance_field_maps_positions_into_the_unit_cube_of_its_grid():
    """With and without scene contraction, the hash grid sees [0, 1] coordinates (the bounded path once fed it
    [-2, 2], so three quarters of the grid were never used and positions outside [0, 1] wrapped)."""
    from nerfstudio.field_components.spatial_distortions import SceneContraction

    from cues3d_ns.method.instance_field import InstanceField

    aabb = torch.tensor([[-3.0, -1, 0], [1, 1, 2]])
    corners = torch.tensor([[-3.0, -1, 0], [1, 1, 2], [-1, 0, 1]])
    for distortion, expected in ((None, [[0.0, 0, 0], [1, 1, 1], [0.5, 0.5, 0.5]]),
                                 (SceneContraction(order=float("inf")), None)):
        field = InstanceField(num_instances=8, num_layers=2, layer_width=16, num_levels=2, log2_hashmap_size=8,
                              spatial_distortion=distortion, aabb=aabb, implementation="torch")
        seen = []
        field.encoding.register_forward_hook(lambda mod, inp, out: seen.append(inp[0].detach()))
        logits = field(corners * (1 if distortion is None else 10))  # contraction: far points too
        assert logits.shape == (3, 8)
        assert float(seen[0].min()) >= 0.0 and float(seen[0].max()) <= 1.0
        if expected is not None:
            assert torch.allclose(seen[0], torch.tensor(expected))


def test_ns_train_help_documents_cues3d_options():
    env = {**os.environ, "COLUMNS": "250", "PYTHONWARNINGS": "ignore"}
    out = subprocess.run([str(Path(sys.executable).parent / "ns-train"), "cues3d", "--help"], capture_output=True,
                         text=True, env=env, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    text = " ".join(out.stdout.split())
    for flag, words in {
        "--pipeline.phase-switch-step": "loss switches from Hungarian",
        "--pipeline.skip-disambiguation": "w/o instance disambiguation",
        "--pipeline.voxel-size": "metres of the captured scene",
        "--pipeline.model.num-instances": "number of instance slots",
        "--pipeline.model.instance-hidden-layers": "Hidden layers of the instance MLP",
        "--pipeline.datamanager.instance-dir": "instance masks",
    }.items():
        assert flag in text, flag
        assert words in text, words


def test_presets_match_configs_readme():
    """configs/README.md documents these numbers; keep them true."""
    methods, _ = discover_methods()
    paper, tiny = methods["cues3d"], methods["cues3d-tiny"]
    assert (paper.pipeline.datamanager.train_num_rays_per_batch, tiny.pipeline.datamanager.train_num_rays_per_batch) == (4096, 1024)
    assert (tiny.max_num_iterations, tiny.pipeline.phase_switch_step) == (1500, 1000)
    pm, tm = paper.pipeline.model, tiny.pipeline.model
    assert (pm.num_levels, pm.log2_hashmap_size, pm.max_res) == (16, 19, 2048)
    assert (tm.num_levels, tm.log2_hashmap_size, tm.max_res) == (8, 17, 512)
    assert (tm.hidden_dim, tm.hidden_dim_color) == (32, 32)
    assert (tuple(pm.num_proposal_samples_per_ray), pm.num_nerf_samples_per_ray) == ((256, 96), 48)
    assert (tuple(tm.num_proposal_samples_per_ray), tm.num_nerf_samples_per_ray) == ((64, 32), 24)
    assert (pm.instance_num_levels, pm.instance_log2_hashmap_size, pm.instance_max_res) == (16, 19, 1024)
    assert (tm.instance_num_levels, tm.instance_log2_hashmap_size, tm.instance_max_res) == (8, 16, 256)
    assert (tm.instance_hidden_layers, tm.instance_layer_width, tm.num_instances) == (4, 256, 200)
    assert tm.instance_samples_per_ray == 8
    assert (paper.vis, tiny.vis) == ("viewer", "tensorboard")
    pd, td = paper.pipeline.datamanager, tiny.pipeline.datamanager
    assert (pd.instance_rays_per_batch, td.instance_rays_per_batch) == (4096, 512)
    assert (paper.pipeline.threshold_units, tiny.pipeline.threshold_units) == ("model", "model")
    assert (paper.pipeline.phase2_pixel_stride, tiny.pipeline.phase2_pixel_stride) == (1, 2)
    for preset in (paper, tiny):
        assert (preset.pipeline.mask_cluster_cell, preset.pipeline.mask_cluster_min_share) == (0.3, 0.5)
        p = preset.pipeline
        assert (p.rejoin_within_groups, p.rejoin_min_matches, p.min_views_per_instance) == (True, float("inf"), 2)
        assert p.unsupported_instances == "drop"
    text = (Path(__file__).parents[2] / "configs" / "README.md").read_text()
    assert "| phase-2 pixels back-projected | every mask pixel (paper) | one per 2×2 of masks ≥ 1 % of the image, smaller masks whole |" in text
    assert "| phase-1 instance rays per step (one image) | 4,096 | 512 |" in text
    assert "| 3D points of a mask | its dominant 3D clusters: cells of 0.3, clusters ≥ ½ of the largest (beyond the paper) | same |" in text
    assert "| iterations / phase switch | 30,000 / 20,000 | 1,500 / 1,000" in text
    assert ("| passes after the tree (beyond the paper) | instances of a group rejoin by the half-overlap rule alone "
            "(no τ_n), then instances seen in < 2 views lose their labels (left out of phase 3) | same |") in text


def test_disambiguate_overrides_are_pipeline_fields():
    """`cues3d disambiguate` sets each of its fields (but the two paths) on the run's pipeline config by name: a
    misspelt or stale field would silently set an attribute phase 2 never reads."""
    import dataclasses

    from cues3d_ns.cli import Disambiguate
    from cues3d_ns.method.pipeline import Cues3DPipelineConfig

    pipeline_fields = {f.name for f in dataclasses.fields(Cues3DPipelineConfig)}
    overrides = {f.name for f in dataclasses.fields(Disambiguate)} - {"load_config", "output"}
    assert {"rejoin_within_groups", "min_views_per_instance", "voxel_size", "skip_disambiguation",
            "mask_cluster_cell", "mask_cluster_min_share"} <= overrides
    assert overrides <= pipeline_fields


def test_rejoin_pass_gets_its_own_tau_n(monkeypatch):
    """Phase 2 gives the tree the paper's tau_n and the rejoin pass --pipeline.rejoin-min-matches (default inf: the
    half-overlap rule only), in the same units."""
    from types import SimpleNamespace

    import numpy as np

    from cues3d_ns.core.mask_extraction import MaskSet
    from cues3d_ns.method import pipeline as pl

    calls = {}

    def spy(name, fn):
        def wrapped(*args, **kwargs):
            calls[name] = kwargs
            return fn(*args, **kwargs)

        monkeypatch.setattr(pl, name, wrapped)

    spy("disambiguate", pl.disambiguate)
    spy("rejoin_within_groups", pl.rejoin_within_groups)
    config = pl.Cues3DPipelineConfig()
    assert config.min_matches == 50 and config.rejoin_min_matches == float("inf")
    masks = MaskSet(points=[np.zeros((3, 3), np.float32), np.ones((3, 3), np.float32)], group_ids=[1, 1],
                    frame=[0, 1], mask_id=[1, 1], area=[3, 3])
    fake = SimpleNamespace(config=config, threshold_scale=lambda: 0.5)
    pl.Cues3DPipeline.disambiguate_masks(fake, masks)
    assert calls["disambiguate"]["min_matches"] == 50
    assert calls["rejoin_within_groups"]["min_matches"] == float("inf")
    assert calls["rejoin_within_groups"]["voxel_size"] == calls["disambiguate"]["voxel_size"] == 0.05 * 0.5
    config.rejoin_min_matches = 120
    pl.Cues3DPipeline.disambiguate_masks(fake, masks)
    assert calls["rejoin_within_groups"]["min_matches"] == 120


def test_separating_views_reaches_phase_2():
    """--pipeline.separating-views K: phase 2 gives the tree each mask's view (two masks of one view never join) and
    the rejoin pass the count K. One group, two views, each with a floor patch and a flat patch lying on it (every
    point within tau_d of the floor): off, the tree joins all four; on, floor and patch are two instances."""
    from types import SimpleNamespace

    import numpy as np

    from cues3d_ns.core.mask_extraction import MaskSet
    from cues3d_ns.method import pipeline as pl

    config = pl.Cues3DPipelineConfig()
    floor = np.stack(np.meshgrid(np.linspace(0, 1, 20), np.linspace(0, 1, 20), [0.0]), -1).reshape(-1, 3)
    patch = np.stack(np.meshgrid(np.linspace(0.4, 0.5, 3), np.linspace(0.4, 0.5, 3), [0.03]), -1).reshape(-1, 3)
    masks = MaskSet(points=[floor.astype(np.float32), patch.astype(np.float32), (floor + [0.01, 0, 0]).astype(np.float32),
                            (patch + [0.01, 0, 0]).astype(np.float32)],
                    group_ids=[1, 1, 1, 1], frame=[0, 0, 1, 1], mask_id=[1, 2, 1, 2], area=[400, 9, 400, 9])
    fake = SimpleNamespace(config=config, threshold_scale=lambda: 1.0)
    assert config.separating_views == 0
    np.testing.assert_array_equal(pl.Cues3DPipeline.disambiguate_masks(fake, masks), [1, 1, 1, 1])
    config.separating_views = 2
    np.testing.assert_array_equal(pl.Cues3DPipeline.disambiguate_masks(fake, masks), [1, 2, 1, 2])


def test_views_vote_reaches_the_tree_and_the_rejoin_pass(monkeypatch):
    """--pipeline.views-vote (with separating-views K) hands each mask's ID and the views' surfaces that phase 2
    kept to the rejoin pass ('rejoin') or to the tree and the rejoin pass ('tree'); off (the default), the count
    alone: no surfaces."""
    from types import SimpleNamespace

    import numpy as np

    from cues3d_ns.core.mask_extraction import MaskSet
    from cues3d_ns.method import pipeline as pl

    calls = {}

    def spy(name):
        fn = getattr(pl, name)

        def wrapped(*args, **kwargs):
            calls[name] = kwargs
            return fn(*args, **kwargs)

        monkeypatch.setattr(pl, name, wrapped)

    spy("disambiguate")
    spy("rejoin_within_groups")
    config = pl.Cues3DPipelineConfig(separating_views=2)
    assert config.views_vote == "off"
    masks = MaskSet(points=[np.zeros((3, 3), np.float32), np.ones((3, 3), np.float32)], group_ids=[1, 1],
                    frame=[0, 1], mask_id=[4, 5], area=[3, 3])
    fake = SimpleNamespace(config=config, threshold_scale=lambda: 1.0)
    expect = {"off": (None, None), "rejoin": (None, masks.surfaces), "tree": (masks.surfaces, masks.surfaces)}
    for mode, (tree, rejoin) in expect.items():
        config.views_vote = mode
        pl.Cues3DPipeline.disambiguate_masks(fake, masks)
        assert calls["disambiguate"]["surfaces"] is tree and calls["rejoin_within_groups"]["surfaces"] is rejoin
        assert list(calls["rejoin_within_groups"]["mask_ids"]) == [4, 5]
        assert calls["disambiguate"]["separating_views"] == 1 and calls["rejoin_within_groups"]["separating_views"] == 2


def test_unsupported_instances_reach_phase_2(monkeypatch):
    """--pipeline.unsupported-instances picks what absorb_unsupported does with instances seen in too few views;
    dropped masks come back as ID 0, which phase 2's map rewrite leaves unlabelled."""
    from types import SimpleNamespace

    import numpy as np

    from cues3d_ns.core.mask_extraction import MaskSet
    from cues3d_ns.method import pipeline as pl

    config = pl.Cues3DPipelineConfig()
    assert config.unsupported_instances == "drop" and config.min_views_per_instance == 2
    # one group: a wall seen in views 0 and 1 (its two masks overlap), and a mask of view 2 whose depth puts it
    # 10 units away (matches nothing, one view)
    wall = np.stack(np.meshgrid(np.linspace(0, 1, 20), np.linspace(0, 1, 20), [0.0]), -1).reshape(-1, 3)
    masks = MaskSet(points=[wall.astype(np.float32), (wall + [0.02, 0, 0]).astype(np.float32),
                            (wall + [10, 0, 0]).astype(np.float32)],
                    group_ids=[1, 1, 1], frame=[0, 1, 2], mask_id=[1, 1, 1], area=[400, 400, 400])
    fake = SimpleNamespace(config=config, threshold_scale=lambda: 1.0)
    np.testing.assert_array_equal(pl.Cues3DPipeline.disambiguate_masks(fake, masks), [1, 1, 0])
    config.unsupported_instances = "join"
    np.testing.assert_array_equal(pl.Cues3DPipeline.disambiguate_masks(fake, masks), [1, 1, 1])


def test_unsupported_stuff_reaches_phase_2():
    """--pipeline.unsupported-stuff class: the dropped one-view instance of test_unsupported_instances_reach_phase_2
    takes the wall's ID when its masks vote for a stuff class (the wall's; 'class', the default), and stays dropped
    when they vote for a thing or with 'drop'."""
    from types import SimpleNamespace

    import numpy as np

    from cues3d_ns.core.mask_extraction import MaskSet
    from cues3d_ns.method import pipeline as pl

    config = pl.Cues3DPipelineConfig()
    assert config.unsupported_stuff == "class"  # the default (README Results, session 24)
    config.unsupported_stuff = "drop"
    wall = np.stack(np.meshgrid(np.linspace(0, 1, 20), np.linspace(0, 1, 20), [0.0]), -1).reshape(-1, 3)
    masks = MaskSet(points=[wall.astype(np.float32), (wall + [0.02, 0, 0]).astype(np.float32),
                            (wall + [10, 0, 0]).astype(np.float32)],
                    group_ids=[1, 1, 1], frame=[0, 1, 2], mask_id=[1, 1, 1], area=[400, 400, 400])
    fake = SimpleNamespace(config=config, threshold_scale=lambda: 1.0)
    stuff_fragment = pl.MaskClasses(np.array([1, 1, 1]), [1], [1])
    thing_fragment = pl.MaskClasses(np.array([1, 1, 4]), [1], [1])
    np.testing.assert_array_equal(pl.Cues3DPipeline.disambiguate_masks(fake, masks, stuff_fragment), [1, 1, 0])
    config.unsupported_stuff = "class"
    np.testing.assert_array_equal(pl.Cues3DPipeline.disambiguate_masks(fake, masks, stuff_fragment), [1, 1, 1])
    np.testing.assert_array_equal(pl.Cues3DPipeline.disambiguate_masks(fake, masks, thing_fragment), [1, 1, 0])
    config.rejoin_same_class = "off"  # the adoption does not need the rejoin pass
    np.testing.assert_array_equal(pl.Cues3DPipeline.disambiguate_masks(fake, masks, stuff_fragment), [1, 1, 1])


def test_rejoin_same_class_reaches_phase_2():
    """With mask classes (what --pipeline.rejoin-same-class computes from the scene's semantic maps) two instances
    of different rendered groups that overlap and vote for one class become one; without, the groups stay apart;
    with a class list ('stuff') only instances of those classes are compared."""
    from types import SimpleNamespace

    import numpy as np

    from cues3d_ns.core.mask_extraction import MaskSet
    from cues3d_ns.method import pipeline as pl

    config = pl.Cues3DPipelineConfig()
    assert config.rejoin_same_class == "stuff"  # the default (measured in the README); what it compares is passed in
    floor = np.stack(np.meshgrid(np.linspace(0, 1, 20), np.linspace(0, 1, 20), [0.0]), -1).reshape(-1, 3)
    masks = MaskSet(points=[floor.astype(np.float32), floor.astype(np.float32), (floor + [0.02, 0, 0]).astype(np.float32),
                            (floor + [0.01, 0, 0]).astype(np.float32)],
                    group_ids=[1, 1, 2, 2], frame=[0, 1, 2, 3], mask_id=[1, 1, 1, 1], area=[400] * 4)
    fake = SimpleNamespace(config=config, threshold_scale=lambda: 1.0)
    np.testing.assert_array_equal(pl.Cues3DPipeline.disambiguate_masks(fake, masks), [1, 1, 2, 2])
    np.testing.assert_array_equal(
        pl.Cues3DPipeline.disambiguate_masks(fake, masks, pl.MaskClasses(np.array([2, 2, 2, 2]), None, [])), [1, 1, 1, 1])
    np.testing.assert_array_equal(
        pl.Cues3DPipeline.disambiguate_masks(fake, masks, pl.MaskClasses(np.array([2, 2, 3, 3]), None, [])), [1, 1, 2, 2])
    # 'stuff' passes the stuff classes: class 2 is compared only when it is one of them
    np.testing.assert_array_equal(
        pl.Cues3DPipeline.disambiguate_masks(fake, masks, pl.MaskClasses(np.array([2, 2, 2, 2]), [1, 3], [1, 3])),
        [1, 1, 2, 2])
    config.rejoin_same_class = "off"  # the classes are there, the pass is not
    np.testing.assert_array_equal(
        pl.Cues3DPipeline.disambiguate_masks(fake, masks, pl.MaskClasses(np.array([2, 2, 2, 2]), None, [])), [1, 1, 2, 2])


def test_mask_semantic_classes_reads_the_scenes_semantic_maps(tmp_path):
    """Phase 2 reads semantics/<stem>.png and classes.txt as voting does; a scene without them skips the pass."""
    from types import SimpleNamespace

    import cv2
    import numpy as np

    from cues3d_ns.core.mask_extraction import MaskSet
    from cues3d_ns.method import pipeline as pl

    images = [tmp_path / "images" / "a.jpg", tmp_path / "images" / "b.jpg"]
    fake = SimpleNamespace(datamanager=SimpleNamespace(config=SimpleNamespace(dataparser=SimpleNamespace(data=tmp_path)),
                                                       train_dataparser_outputs=SimpleNamespace(image_filenames=images)))
    maps = [np.array([[1, 1, 2, 2]] * 2, np.uint16), np.array([[0, 3, 3, 3]] * 2, np.uint16)]
    masks = MaskSet(points=[np.zeros((1, 3), np.float32)] * 3, group_ids=[1, 1, 2], frame=[0, 0, 1], mask_id=[1, 2, 3],
                    area=[4, 4, 6])
    assert pl.Cues3DPipeline.mask_semantic_classes(fake, masks, maps) is None
    (tmp_path / "semantics").mkdir()
    cv2.imwrite(str(tmp_path / "semantics" / "a.png"), np.array([[2, 2, 1, 0]] * 2, np.uint8))
    cv2.imwrite(str(tmp_path / "semantics" / "b.png"), np.array([[1, 2, 2, 0]] * 2, np.uint8))
    (tmp_path / "classes.txt").write_text("unlabeled\nfloor\nchair\n")
    per_mask, compared, stuff = pl.Cues3DPipeline.mask_semantic_classes(fake, masks, maps)
    np.testing.assert_array_equal(per_mask, [2, 1, 2])
    assert compared is None and stuff == [1]  # 'all' compares every class; the stuff list is always there
    assert pl.Cues3DPipeline.mask_semantic_classes(fake, masks, maps, "stuff").compared == [1]  # floor
