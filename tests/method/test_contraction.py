"""The faster L-inf contraction gives nerfstudio's values and gradients, and the model uses it everywhere."""

import torch

from nerfstudio.field_components.spatial_distortions import SceneContraction

from cues3d_ns.method.model import InfNormContraction


def test_inf_norm_contraction_matches_nerfstudio():
    torch.manual_seed(0)
    x = (torch.randn(500, 7, 3) * 2).requires_grad_(True)
    y = x.detach().clone().requires_grad_(True)
    ours, theirs = InfNormContraction(order=float("inf"))(x), SceneContraction(order=float("inf"))(y)
    assert torch.equal(ours, theirs)
    ours.sum().backward()
    theirs.sum().backward()
    assert torch.allclose(x.grad, y.grad, atol=1e-6)
    z = torch.randn(50, 3) * 3  # other orders go to nerfstudio's code
    assert torch.equal(InfNormContraction(order=None)(z), SceneContraction(order=None)(z))
