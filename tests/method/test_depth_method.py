"""The conditional-median depth readout (``--pipeline.model.depth-method conditional-median``) on hand-made rays."""

import torch

from nerfstudio.cameras.rays import Frustums, RaySamples
from nerfstudio.model_components.renderers import DepthRenderer

from cues3d_ns.method.model import ConditionalMedianDepthRenderer


def _samples(starts):
    starts = torch.as_tensor(starts, dtype=torch.float32)[..., None]  # [rays, samples, 1]
    ends = starts + 1.0
    shape = starts.shape[:-1]
    zeros = torch.zeros(*shape, 3)
    frustums = Frustums(origins=zeros, directions=zeros + torch.tensor([0.0, 0.0, 1.0]), starts=starts, ends=ends,
                        pixel_area=torch.ones(*shape, 1))
    return RaySamples(frustums=frustums)


def test_a_ray_that_never_reaches_half_opacity_gets_its_own_density_depth():
    # sample centres 0.5 ... 9.5; ray 0: a faint surface at sample 2 (accumulation 0.3, e.g. a grazing floor);
    # ray 1: an opaque surface at sample 4 with a faint film before it; ray 2: no density at all.
    samples = _samples([[float(i) for i in range(10)]] * 3)
    weights = torch.zeros(3, 10, 1)
    weights[0, 2] = 0.3
    weights[1, 1], weights[1, 4] = 0.1, 0.85
    nerfacto = DepthRenderer(method="median")(weights, samples)[:, 0]
    ours = ConditionalMedianDepthRenderer()(weights, samples)[:, 0]
    # Nerfacto: ray 0 goes to the last sample (9.5); ours: where its density is (2.5).
    assert nerfacto.tolist() == [9.5, 4.5, 9.5]
    assert ours.tolist() == [2.5, 4.5, 9.5]


def test_the_median_of_the_ray_own_weights():
    # accumulation 0.6 over four samples: Nerfacto's median waits for 0.5 (sample 3), ours for 0.3 (sample 1).
    samples = _samples([[0.0, 1.0, 2.0, 3.0]])
    weights = torch.tensor([[[0.2], [0.15], [0.1], [0.15]]])
    assert DepthRenderer(method="median")(weights, samples).item() == 3.5
    assert ConditionalMedianDepthRenderer()(weights, samples).item() == 1.5
    # Scaling every weight (the same shape of density, more or less opaque) leaves the readout where it is.
    assert ConditionalMedianDepthRenderer()(weights * 1.5, samples).item() == 1.5
    # An opaque ray (accumulation 1): the two readouts agree.
    opaque = torch.tensor([[[0.2], [0.5], [0.2], [0.1]]])
    assert DepthRenderer(method="median")(opaque, samples).item() == ConditionalMedianDepthRenderer()(opaque, samples).item() == 1.5
