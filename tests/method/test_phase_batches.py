"""Phase-1 batches (RGB over all images, instance rays from one image), the phase-2 threshold units and the
phase-2 pixel filters."""

import numpy as np
import pytest
import torch

from cues3d_ns.core.mask_extraction import (
    MaskSet,
    drop_small_pieces,
    erode_masks,
    phase2_pixels,
    resize_labels,
    spare_emptied_masks,
    usable_depth,
)
from cues3d_ns.method.datamanager import sample_labelled_pixels


# ---------------------------------------------------------------------- instance rays of one image
def _two_masks() -> torch.Tensor:
    m = torch.zeros(40, 50, dtype=torch.int16)
    m[:, :30] = 7  # a big mask: 1,200 px
    m[35:39, 45:49] = 3  # a small one: 16 px
    return m


def test_instance_rays_are_labelled_pixels_and_pixel_sampling_is_area_proportional():
    m = _two_masks()
    yx = sample_labelled_pixels(m, 20000, torch.Generator().manual_seed(0), "pixels")
    labels = m[yx[:, 0], yx[:, 1]]
    assert bool((labels > 0).all())
    share_small = float((labels == 3).float().mean())
    assert share_small == pytest.approx(16 / 1216, abs=0.004)


def test_mask_sampling_gives_every_mask_the_same_share():
    m = _two_masks()
    yx = sample_labelled_pixels(m, 20000, torch.Generator().manual_seed(0), "masks")
    labels = m[yx[:, 0], yx[:, 1]]
    assert bool((labels > 0).all())
    assert float((labels == 3).float().mean()) == pytest.approx(0.5, abs=0.02)
    # every pixel of the small mask is reachable, none outside it
    small = {tuple(p) for p in yx[labels == 3].tolist()}
    assert small == {(y, x) for y in range(35, 39) for x in range(45, 49)}


def test_mixed_sampling_is_half_area_proportional_half_per_mask():
    """mixed: the small mask's share is (16/1216 + 1/2) / 2, and the batch has exactly the requested size."""
    m = _two_masks()
    yx = sample_labelled_pixels(m, 20001, torch.Generator().manual_seed(0), "mixed")
    assert yx.shape == (20001, 2)
    labels = m[yx[:, 0], yx[:, 1]]
    assert bool((labels > 0).all())
    assert float((labels == 3).float().mean()) == pytest.approx((16 / 1216 + 0.5) / 2, abs=0.01)


@pytest.mark.parametrize("mode", ["pixels", "masks", "mixed"])
def test_an_unlabelled_image_gives_no_instance_rays(mode):
    assert sample_labelled_pixels(torch.zeros(4, 4, dtype=torch.int16), 8, torch.Generator(), mode) is None


# ---------------------------------------------------------------------- the real datamanager
@pytest.fixture(scope="module")
def pipeline(tmp_path_factory):
    from unittest import mock

    from cues3d_ns.cli import train_config
    from cues3d_ns.data.synth import generate_scene

    scene = tmp_path_factory.mktemp("scene")
    generate_scene(scene, frames=12, width=64, height=48, progress=False)
    config = train_config(scene, tmp_path_factory.mktemp("runs"), device="cpu")
    config.pipeline.datamanager.train_num_rays_per_batch = 256
    config.pipeline.datamanager.instance_rays_per_batch = 128
    torch.manual_seed(0)
    with mock.patch("torchmetrics.image.lpip.LearnedPerceptualImagePatchSimilarity", lambda **_: None):
        return config.pipeline.setup(device="cpu", test_mode="val")


def test_phase1_rgb_rays_come_from_several_images_and_instance_rays_from_one(pipeline):
    from cues3d_ns.method.datamanager import INSTANCE_INDICES, INSTANCE_RAY_BUNDLE

    pipeline.labels.phase.fill_(1)
    images_seen = set()
    for step in range(len(pipeline.datamanager.train_dataset)):
        _, batch = pipeline.datamanager.next_train(step)
        assert len(torch.unique(batch["indices"][:, 0])) > 3  # the radiance field sees many views per step
        inst = batch[INSTANCE_INDICES]
        assert len(inst) == 128 and len(torch.unique(inst[:, 0])) == 1  # the Hungarian loss sees one
        assert batch[INSTANCE_RAY_BUNDLE].origins.shape == (128, 3)
        assert bool((batch["instance_labels"] > 0).all())  # labelled pixels only
        assert torch.equal(batch["instance_labels"], pipeline.labels.lookup(inst))
        images_seen.add(int(inst[0, 0]))
    # one pass over the training images visits each once (a fresh random order per pass)
    assert images_seen == set(range(len(pipeline.datamanager.train_dataset)))


def test_phase1_step_trains_the_instance_head_on_the_instance_batch_only(pipeline):
    pipeline.labels.phase.fill_(1)
    pipeline.train()
    _, loss_dict, metrics = pipeline.get_train_loss_dict(step=1)
    assert "instance_hungarian_loss" in loss_dict and "instance_ce_loss" not in loss_dict
    # the instance loss reaches the instance field and nothing else
    pipeline.model.zero_grad()
    loss_dict["instance_hungarian_loss"].backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in pipeline.model.instance_field.parameters())
    assert all(p.grad is None or p.grad.abs().sum() == 0 for p in pipeline.model.field.parameters())
    assert all(p.grad is None or p.grad.abs().sum() == 0 for p in pipeline.model.camera_optimizer.parameters())


def test_logit_decay_is_on_by_default_weights_the_instance_batch_and_reaches_the_instance_field_only(pipeline):
    pipeline.labels.phase.fill_(1)
    pipeline.train()
    weight = pipeline.model.config.instance_logit_decay
    assert weight == pytest.approx(1e-3)  # session 20's default (README)
    _, loss_dict, metrics = pipeline.get_train_loss_dict(step=1)
    assert float(loss_dict["instance_logit_decay_loss"]) == pytest.approx(weight * float(metrics["instance_logit_sq"]))
    pipeline.model.zero_grad()
    loss_dict["instance_logit_decay_loss"].backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in pipeline.model.instance_field.parameters())
    assert all(p.grad is None or p.grad.abs().sum() == 0 for p in pipeline.model.field.parameters())
    pipeline.model.config.instance_logit_decay = 0.0  # the paper's loss: no such term, the scale still logged
    try:
        _, loss_dict, metrics = pipeline.get_train_loss_dict(step=1)
        assert "instance_logit_decay_loss" not in loss_dict and "instance_logit_sq" in metrics
    finally:
        pipeline.model.config.instance_logit_decay = weight


def test_phase3_uses_the_all_image_batch_with_cross_entropy(pipeline):
    from cues3d_ns.method.datamanager import INSTANCE_RAY_BUNDLE

    pipeline.labels.phase.fill_(3)
    try:
        _, batch = pipeline.datamanager.next_train(0)
        assert INSTANCE_RAY_BUNDLE not in batch
        assert torch.equal(batch["instance_labels"], pipeline.labels.lookup(batch["indices"]))
        pipeline.train()
        _, loss_dict, _ = pipeline.get_train_loss_dict(step=2)
        assert "instance_ce_loss" in loss_dict and "instance_hungarian_loss" not in loss_dict
        assert "instance_logit_decay_loss" in loss_dict  # the bound holds in phase 3 too
    finally:
        pipeline.labels.phase.fill_(1)


def test_field_proposals_and_instance_field_use_the_fast_contraction(pipeline):
    from cues3d_ns.method.model import InfNormContraction

    model = pipeline.model
    fields = [model.field, model.instance_field, *model.proposal_networks]
    assert all(type(f.spatial_distortion) is InfNormContraction for f in fields)


def test_every_hash_grid_uses_the_fast_encoding(pipeline):
    from nerfstudio.field_components.encodings import HashEncoding

    from cues3d_ns.method.encodings import FastHashEncoding

    grids = [m for m in pipeline.model.modules() if isinstance(m, HashEncoding)]
    # Nerfacto's field, its two proposal networks and the instance field (tinycudann builds none of these)
    assert len(grids) == 4 and all(type(g) is FastHashEncoding for g in grids)


def test_a_pixel_subset_render_equals_the_full_render_on_those_pixels(pipeline):
    cameras = pipeline.datamanager.train_dataset.cameras
    camera = pipeline.model.refined_train_camera(cameras, 3)
    full = pipeline.model.render_depth_and_instances(camera)
    pixels = torch.zeros(48, 64, dtype=torch.bool)
    pixels[5:30:2, 7:60:3] = True
    pixels[40, 63] = True
    part = pipeline.model.render_depth_and_instances(camera, num_rays_per_chunk=37, pixels=pixels)
    for name, value in full.items():
        assert part[name].shape == value.shape, name
        assert torch.allclose(part[name][pixels].float(), value[pixels].float(), atol=1e-5), name
        assert not part[name][~pixels].any(), name  # 0 where nothing was rendered
    empty = pipeline.model.render_depth_and_instances(camera, pixels=torch.zeros(48, 64, dtype=torch.bool))
    assert all(not v.any() and v.shape == full[k].shape for k, v in empty.items())


def test_threshold_units(pipeline):
    """'model': thresholds are nerfstudio scene units (the paper); 'metres': scaled by the dataparser's scale."""
    scale = float(pipeline.datamanager.train_dataparser_outputs.dataparser_scale)
    config = pipeline.config
    saved = config.threshold_units, config.metres_per_unit
    try:
        config.threshold_units = "model"
        assert pipeline.threshold_scale() == 1.0
        config.threshold_units = "metres"
        config.metres_per_unit = 1.0
        assert pipeline.threshold_scale() == pytest.approx(scale)
        config.metres_per_unit = 0.5  # poses in half-metres: 1 m is 2 pose units
        assert pipeline.threshold_scale() == pytest.approx(2 * scale)
    finally:
        config.threshold_units, config.metres_per_unit = saved


def test_phase2_filters_every_mask_by_its_dominant_clusters_in_threshold_units(pipeline):
    """extract_masks hands each mask's points to dominant_clusters with the configured cell (times the threshold
    scale) and share, and --pipeline.mask-cluster-cell 0 turns it off."""
    from unittest import mock

    from cues3d_ns.core import mask_extraction

    calls = []
    real = mask_extraction.dominant_clusters

    def recorder(points, cell, min_share=0.5):
        calls.append((len(points), cell, min_share))
        return real(points, cell, min_share)

    config = pipeline.config
    saved = config.threshold_units, config.metres_per_unit, config.mask_cluster_cell
    maps, _ = pipeline.datamanager.read_instance_maps(max_ids=pipeline.model.config.num_instances - 1)
    try:
        config.threshold_units, config.metres_per_unit = "metres", 0.5
        with mock.patch.object(mask_extraction, "dominant_clusters", recorder):
            masks, _ = pipeline.extract_masks(maps)
            assert len(calls) == len(masks) > 0
            cell = config.mask_cluster_cell * pipeline.threshold_scale()
            assert cell != pytest.approx(config.mask_cluster_cell)  # the metres scale is applied, not the raw value
            assert all(c == pytest.approx(cell) and share == config.mask_cluster_min_share for _, c, share in calls)
            calls.clear()
            config.mask_cluster_cell = 0.0
            pipeline.extract_masks(maps)
            assert calls == []
    finally:
        config.threshold_units, config.metres_per_unit, config.mask_cluster_cell = saved


# ---------------------------------------------------------------------- which pixels become 3D points
def test_drop_small_pieces_keeps_the_body_and_drops_specks():
    m = np.zeros((10, 12), np.int16)
    m[1:6, 1:6] = 4  # body, 25 px
    m[8, 10] = 4  # a 1-px speck of the same mask
    m[8:10, 0:2] = 9  # a mask that is only 4 px
    out = drop_small_pieces(m, min_pixels=5)
    assert (out[1:6, 1:6] == 4).all() and out[8, 10] == 0 and (out[8:10, 0:2] == 0).all()
    assert np.array_equal(drop_small_pieces(m, 0), m)
    assert out.dtype == m.dtype


def test_erode_masks_removes_boundary_pixels_of_each_mask():
    m = np.zeros((9, 9), np.int16)
    m[1:8, 1:4] = 1
    m[1:8, 4:8] = 2  # touching mask
    out = erode_masks(m, 1)
    assert (out[2:7, 2] == 1).all() and (out[:, 3] == 0).all() and (out[:, 4] == 0).all()
    assert (out[2:7, 5:7] == 2).all() and (out[1] == 0).all()
    assert int((out == 1).sum()) == 5 and int((out == 2).sum()) == 10


def test_usable_depth_needs_opacity_and_agreeing_depths():
    acc = np.array([[0.9, 0.9, 0.3]])
    median = np.array([[2.0, 2.0, 2.0]])
    expected = np.array([[2.05, 3.0, 2.0]])
    assert usable_depth(acc, median, expected, 0.5).tolist() == [[True, True, False]]
    assert usable_depth(acc, median, expected, 0.5, max_depth_gap=0.1).tolist() == [[True, False, False]]


def test_spare_emptied_masks_gives_back_only_masks_the_strict_test_emptied():
    # mask 1 keeps one strict pixel; mask 2 loses all of them (it gets back its opacity-only pixels, not its
    # transparent one); mask 3 has no pixel under either test and stays empty; 0 is never a mask
    labels = np.array([[1, 1, 2, 2, 2, 3, 0]])
    strict = np.array([[True, False, False, False, False, False, True]])
    loose = np.array([[True, True, True, True, False, False, True]])
    assert spare_emptied_masks(labels, strict, loose).tolist() == [[True, False, True, True, False, False, True]]
    assert spare_emptied_masks(labels, loose, loose).tolist() == loose.tolist()


def test_resize_labels_is_nearest_neighbour():
    m = np.arange(16, dtype=np.int16).reshape(4, 4)
    small = resize_labels(m, 2, 2)
    assert small.shape == (2, 2) and set(small.ravel()) <= set(m.ravel())
    assert resize_labels(m, 4, 4) is m


def test_phase2_pixels_keep_small_masks_whole_and_a_grid_of_large_ones():
    m = np.zeros((40, 50), dtype=np.int32)
    m[:, :30] = 7  # 1,200 px: one pixel per 2x2 cell
    m[35:39, 45:49] = 3  # 16 px: every pixel
    m[21, 32:48] = 5  # 16 px thin line on an odd row: no grid pixel, but small → whole anyway
    m[1, :] = np.where(m[1, :] == 0, 9, m[1, :])  # 20 px on row 1 (odd): no grid pixel → whole although large
    sel = phase2_pixels(m, stride=2, full_mask_area=17)
    assert not sel[m == 0].any()
    assert sel[m == 3].all() and sel[m == 5].all() and sel[m == 9].all()
    big = sel[:, :30] & (m[:, :30] == 7)
    assert big.sum() == 20 * 15  # its even-row, even-column pixels
    assert phase2_pixels(m, stride=1, full_mask_area=17).sum() == (m > 0).sum()


def test_add_frame_counts_only_rendered_pixels_but_keeps_the_area():
    m = np.zeros((4, 6), dtype=np.int32)
    m[:, :3] = 1
    m[:, 3:] = 2
    ids = np.zeros((4, 6), dtype=np.int32)
    ids[:, :3] = 4
    ids[:, 3:] = 8
    ids[0, 3:] = 5  # mask 2's majority is 8 over all pixels, 5 over the rendered ones below
    rendered = np.zeros((4, 6), dtype=bool)
    rendered[:, :3] = True
    rendered[0, 3:] = True
    rendered[1, 3] = True
    pts = np.arange(72, dtype=np.float32).reshape(4, 6, 3)
    full, part = MaskSet(), MaskSet()
    full.add_frame(0, m, ids, pts)
    part.add_frame(0, m, ids, pts, rendered=rendered)
    assert full.group_ids == [4, 8] and part.group_ids == [4, 5]
    assert full.area == part.area == [12, 12]
    assert [len(p) for p in part.points] == [12, 4]


def test_depth_methods_share_parameters_and_the_default_is_nerfactos_median_where_the_ray_is_opaque(pipeline):
    """--pipeline.model.depth-method: same parameters (checkpoints load either way); the default,
    median-else-conditional, is Nerfacto's median wherever the accumulation reaches 0.5 - every pixel phase 2 and
    the rendered protocol use at min-accumulation 0.5 - and never behind it elsewhere; conditional-median never behind."""
    import dataclasses
    from unittest import mock

    from cues3d_ns.method.model import ConditionalMedianDepthRenderer

    model = pipeline.model
    assert model.config.depth_method == "median-else-conditional"
    assert isinstance(model.renderer_depth, ConditionalMedianDepthRenderer) and model.renderer_depth.keep_median
    others = {}
    for method in ("median", "conditional-median"):
        config = dataclasses.replace(model.config, depth_method=method)
        others[method] = config.setup(scene_box=model.scene_box, num_train_data=model.num_train_data,
                                      metadata=model.kwargs.get("metadata", {}))
        others[method].load_state_dict(model.state_dict())  # strict: no parameter or buffer added
        others[method].eval()
    assert type(others["median"].renderer_depth).__name__ == "DepthRenderer"
    was_training = model.training
    model.eval()
    camera = model.refined_train_camera(pipeline.datamanager.train_dataset.cameras, 2)
    # After a few steps every ray of this scene is opaque, which would leave the check of the other pixels empty.
    # So the radiance field's density is thinned 100x on the left of the plane through the camera's centre, its
    # optical axis and its up vector: the left half of the image (rays stay on their side of a plane through their
    # origin) never reaches 0.5, the right half still does. The same in all three models.
    c2w = camera.camera_to_worlds[0]
    def thinned(get_density):
        def get(ray_samples):
            density, embedding = get_density(ray_samples)
            left = ((ray_samples.frustums.get_positions() - c2w[:, 3]) @ c2w[:, 0]) < 0
            return torch.where(left[..., None], density * 0.01, density), embedding
        return get
    fields = [model.field] + [m.field for m in others.values()]
    for f in fields:
        f.get_density = thinned(f.get_density)
    readout = ConditionalMedianDepthRenderer.forward
    try:
        with torch.no_grad(), mock.patch.object(ConditionalMedianDepthRenderer, "forward", autospec=True,
                                                side_effect=readout) as spy:
            ours = model.render_depth_and_instances(camera)
            assert spy.called  # the whole-image render (phase 2, export, eval) reads depth through it
            nerfacto = others["median"].render_depth_and_instances(camera)
            conditional = others["conditional-median"].render_depth_and_instances(camera)
    finally:
        for f in fields:
            del f.get_density  # back to the class's method (the fixture is shared)
        model.train(was_training)
    acc = nerfacto["accumulation"]
    assert torch.equal(ours["accumulation"], acc)
    opaque = acc >= 0.5
    # both kinds of pixel are in this render, so neither half of the check is empty
    assert bool(opaque.any()) and bool((~opaque).any())
    assert torch.equal(ours["depth"][opaque], nerfacto["depth"][opaque])
    assert not torch.equal(ours["depth"][~opaque], nerfacto["depth"][~opaque])  # the readout does change those
    assert bool((ours["depth"] <= nerfacto["depth"] + 1e-6).all())
    assert bool((conditional["depth"] <= nerfacto["depth"] + 1e-6).all())


def test_random_background_warmup_switches_at_its_step_and_on_resume(pipeline):
    """--pipeline.model.random-background-steps N: random background for steps < N, background-color from N on,
    decided from the step each iteration (a resume on either side of N trains as an uninterrupted run would)."""
    from nerfstudio.engine.callbacks import TrainingCallbackLocation

    model = pipeline.model
    before = TrainingCallbackLocation.BEFORE_TRAIN_ITERATION
    default_callbacks = len(model.get_training_callbacks(None))
    assert model.config.random_background_steps == 0  # the model's default is Nerfacto's
    assert model.renderer_rgb.background_color == model.config.background_color == "last_sample"
    model.config.random_background_steps = 5
    try:
        callbacks = model.get_training_callbacks(None)
        assert len(callbacks) == default_callbacks + 1
        switch = callbacks[-1]
        seen = {}
        for step in (0, 4, 5, 999, 3, 6):  # 3 after 999: a run resumed before the switch
            switch.run_callback_at_location(step, before)
            seen[step] = model.renderer_rgb.background_color
        assert seen == {0: "random", 4: "random", 5: "last_sample", 999: "last_sample", 3: "random", 6: "last_sample"}
        # while random, the RGB loss sees a random colour behind every ray that is not opaque (Nerfacto's rule)
        switch.run_callback_at_location(0, before)
        pred, gt = torch.full((4, 3), 0.2), torch.full((4, 3), 0.2)
        acc = torch.tensor([[1.0], [0.0], [0.5], [1.0]])
        blended, target = model.renderer_rgb.blend_background_for_loss_computation(pred, acc, gt)
        assert torch.equal(blended[[0, 3]], pred[[0, 3]]) and torch.equal(target, gt)
        assert not torch.equal(blended[1], pred[1])
    finally:
        model.config.random_background_steps = 0
        model.renderer_rgb.background_color = model.config.background_color
