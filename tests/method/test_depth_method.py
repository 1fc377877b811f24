"""The depth readouts of ``--pipeline.model.depth-method`` on hand-made rays: Nerfacto's ``median``,
``conditional-median`` and ``median-else-conditional`` (the default)."""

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
    # the default: Nerfacto's where the ray reaches 0.5 (ray 1), the ray's own median where it does not (ray 0)
    assert ConditionalMedianDepthRenderer(keep_median=True)(weights, samples)[:, 0].tolist() == [2.5, 4.5, 9.5]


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


def test_keep_median_changes_only_the_rays_under_half_opacity():
    # accumulation 0.6: Nerfacto's median (3.5) stays with keep_median; the plain conditional median moves it to 1.5
    samples = _samples([[0.0, 1.0, 2.0, 3.0]] * 2)
    weights = torch.tensor([[[0.2], [0.15], [0.1], [0.15]], [[0.05], [0.3], [0.05], [0.0]]])  # 0.6 and 0.4
    assert DepthRenderer(method="median")(weights, samples)[:, 0].tolist() == [3.5, 3.5]
    assert ConditionalMedianDepthRenderer()(weights, samples)[:, 0].tolist() == [1.5, 1.5]
    assert ConditionalMedianDepthRenderer(keep_median=True)(weights, samples)[:, 0].tolist() == [3.5, 1.5]
    # random rays: identical to Nerfacto's wherever the accumulation reaches 0.5, never behind it elsewhere
    torch.manual_seed(0)
    samples = _samples(torch.arange(32.0).expand(500, 32))
    weights = torch.rand(500, 32, 1) ** 4
    weights = weights / weights.sum(dim=1, keepdim=True) * torch.rand(500, 1, 1)  # accumulations uniform in [0, 1]
    reached = weights.sum(dim=(1, 2)) >= 0.5
    assert 100 < int(reached.sum()) < 400
    nerfacto = DepthRenderer(method="median")(weights, samples)[:, 0]
    kept = ConditionalMedianDepthRenderer(keep_median=True)(weights, samples)[:, 0]
    assert torch.equal(kept[reached], nerfacto[reached])
    assert bool((kept[~reached] < nerfacto[~reached]).all())  # Nerfacto's is the last sample there
