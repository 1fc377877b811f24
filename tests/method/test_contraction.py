"""The faster L-inf contraction and hash encoding give nerfstudio's values and gradients (the model uses them
everywhere: tests/method/test_phase_batches.py)."""

import pytest
import torch

from nerfstudio.field_components.encodings import HashEncoding
from nerfstudio.field_components.spatial_distortions import SceneContraction

from cues3d_ns.method.encodings import FastHashEncoding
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


@pytest.mark.parametrize("levels,log2_table,max_res", [(8, 17, 512), (4, 10, 2048), (16, 19, 1024)])
def test_fast_hash_encoding_is_bit_identical_to_nerfstudio(levels, log2_table, max_res):
    """Same outputs, same gradients for the table and for the positions (the camera optimizer's path)."""
    torch.manual_seed(0)
    kwargs = dict(num_levels=levels, min_res=16, max_res=max_res, log2_hashmap_size=log2_table, features_per_level=2,
                  implementation="torch")
    theirs = HashEncoding(**kwargs)
    ours = FastHashEncoding(**kwargs)
    ours.load_state_dict(theirs.state_dict())  # same parameters and buffers: checkpoints are interchangeable
    x = torch.rand(3000, 3)
    x[:10] = torch.tensor([0.0, 1.0, 0.5])  # cell faces: ceil == floor
    xa, xb = x.clone().requires_grad_(True), x.clone().requires_grad_(True)
    out_a, out_b = ours(xa), theirs(xb)
    assert torch.equal(out_a, out_b)
    with torch.no_grad():  # the inference path (one gather, int32 indices): the same values
        assert torch.equal(ours(x), theirs(x))
    ours.hash_table.requires_grad_(False)  # a frozen table takes the inference path, and positions keep a gradient
    xc = x.clone().requires_grad_(True)
    out_c = ours(xc)
    assert torch.equal(out_c, out_b)
    ours.hash_table.requires_grad_(True)
    w = torch.randn_like(out_a)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # bit for bit is a single-threaded claim (see below)
    try:
        (out_a * w).sum().backward()
        (out_b * w).sum().backward()
    finally:
        torch.set_num_threads(threads)
    assert torch.equal(ours.hash_table.grad, theirs.hash_table.grad)
    assert torch.equal(xa.grad, xb.grad)
    (out_c * w).sum().backward()
    assert torch.equal(xc.grad, xb.grad)
    # With several threads the table's scatter-add does not sum in an order fixed by the index values alone (the
    # two index tensors are equal in value and still give other sums on 2 cores): agreement to float rounding.
    ours.hash_table.grad = theirs.hash_table.grad = None
    (ours(x) * w).sum().backward()
    (theirs(x) * w).sum().backward()
    assert torch.allclose(ours.hash_table.grad, theirs.hash_table.grad, rtol=1e-5, atol=1e-6)
