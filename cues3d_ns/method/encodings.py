"""nerfstudio's multi-resolution hash encoding with a faster pure-torch forward (CPU runs without tinycudann).

Every field of a cues3d model (Nerfacto's, its proposal networks', the instance field) encodes positions with
nerfstudio's ``HashEncoding``. With tinycudann that is one fused kernel; without it (CPU, the tests, the demo)
``HashEncoding.pytorch_fwd`` runs, and it is most of a step and of a render on CPU. It hashes each of the 8 cell
corners separately, multiplying the corner's int32 coordinates by the three primes (an int64 product) and reducing
with ``%`` (int64 division). ``FastHashEncoding`` multiplies the ceil and floor coordinates once each and combines
the corners from those products, and reduces with ``& (T - 1)``, equal to ``% T`` for the power-of-two table sizes
nerfstudio uses (two's complement: ``x & (2^k - 1) == x mod 2^k`` also for negative ``x``).

Two paths, the same values:

- When the table takes a gradient (training), the 8 gathers and the trilinear interpolation are nerfstudio's, in
  the same order, so outputs *and* gradients are bit-identical (gradients single-threaded: with several CPU threads
  the table's scatter-add may sum in another order, and its gradient agrees to float rounding).
- Without a gradient (renders, phase 2's extraction, the proposal networks on the steps nerfstudio's proposal sampler
  does not update them, the density part of the phase-1 instance rays), the corner indices are reduced once per
  coordinate and kept in int32 (``(x ^ y ^ z) & m == (x & m) ^ (y & m) ^ (z & m)``), and the 8 corners are read with
  one ``index_select``. ``index_select``'s backward (``index_add_``) is slower than indexing's on CPU, which is why
  the gradient path keeps nerfstudio's gathers. The interpolation is the same arithmetic, so outputs stay
  bit-identical to nerfstudio's (tests/method/test_contraction.py); ~1.5-2x faster per call on CPU
  (``python benchmarks/hash_encoding.py``).

Parameters and buffers are nerfstudio's, so checkpoints are unchanged.
"""

from __future__ import annotations

import torch
from torch import Tensor

from nerfstudio.field_components.encodings import HashEncoding

# Instant-NGP's spatial hash primes, as nerfstudio's HashEncoding.hash_fn.
_PRIMES = (1, 2654435761, 805459861)


def _trilinear(f_0, f_1, f_2, f_3, f_4, f_5, f_6, f_7, offset: Tensor) -> Tensor:
    """HashEncoding.pytorch_fwd's interpolation of the 8 corner features, in its order (same rounding)."""
    ox, oy, oz = offset[..., 0:1], offset[..., 1:2], offset[..., 2:3]
    f_03 = f_0 * ox + f_3 * (1 - ox)
    f_12 = f_1 * ox + f_2 * (1 - ox)
    f_56 = f_5 * ox + f_6 * (1 - ox)
    f_47 = f_4 * ox + f_7 * (1 - ox)
    f0312 = f_03 * oy + f_12 * (1 - oy)
    f4756 = f_47 * oy + f_56 * (1 - oy)
    encoded_value = f0312 * oz + f4756 * (1 - oz)  # [..., num_levels, features_per_level]
    return torch.flatten(encoded_value, start_dim=-2, end_dim=-1)


class FastHashEncoding(HashEncoding):
    """``HashEncoding`` whose pure-torch forward computes the same values with fewer int64 operations."""

    def pytorch_fwd(self, in_tensor: Tensor) -> Tensor:
        size = int(self.hash_table_size)
        if size & (size - 1):  # not a power of two: only nerfstudio's modulo is right
            return super().pytorch_fwd(in_tensor)
        assert in_tensor.shape[-1] == 3
        in_tensor = in_tensor[..., None, :]  # [..., 1, 3]
        scaled = in_tensor * self.scalings.view(-1, 1).to(in_tensor.device)  # [..., L, 3]
        scaled_c = torch.ceil(scaled).type(torch.int32)
        scaled_f = torch.floor(scaled).type(torch.int32)
        offset = scaled - scaled_f
        primes = torch.tensor(_PRIMES, device=in_tensor.device)
        mask = size - 1
        table = self.hash_table
        if not (torch.is_grad_enabled() and table.requires_grad):
            return self._inference_fwd(scaled_c, scaled_f, offset, primes, mask)
        cx, cy, cz = (scaled_c * primes).unbind(-1)  # the int64 products hash_fn forms, once per coordinate
        fx, fy, fz = (scaled_f * primes).unbind(-1)
        hash_offset = self.hash_offset.to(in_tensor.device)

        def corner(x: Tensor, y: Tensor, z: Tensor) -> Tensor:
            return table[((x ^ y ^ z) & mask) + hash_offset]

        # Corners as HashEncoding.pytorch_fwd (same order: same rounding, same gradients).
        return _trilinear(corner(cx, cy, cz), corner(cx, fy, cz), corner(fx, fy, cz), corner(fx, cy, cz),
                          corner(cx, cy, fz), corner(cx, fy, fz), corner(fx, fy, fz), corner(fx, cy, fz), offset)

    def _inference_fwd(self, scaled_c: Tensor, scaled_f: Tensor, offset: Tensor, primes: Tensor, mask: int) -> Tensor:
        """The same values without a gradient: int32 indices reduced once per coordinate, one gather."""
        # The low bits of each product only (the xor of the reduced products is the reduced xor).
        cx, cy, cz = ((scaled_c * primes) & mask).to(torch.int32).unbind(-1)
        fx, fy, fz = ((scaled_f * primes) & mask).to(torch.int32).unbind(-1)
        hash_offset = self.hash_offset.to(device=offset.device, dtype=torch.int32)
        index = torch.stack([cx ^ cy ^ cz, cx ^ fy ^ cz, fx ^ fy ^ cz, fx ^ cy ^ cz,
                             cx ^ cy ^ fz, cx ^ fy ^ fz, fx ^ fy ^ fz, fx ^ cy ^ fz]) + hash_offset  # [8, ..., L]
        corners = torch.index_select(self.hash_table, 0, index.reshape(-1)).view(*index.shape, -1)
        return _trilinear(*corners.unbind(0), offset)
