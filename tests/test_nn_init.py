"""GATr's initialisation where it differs from plain variance preservation: the attention
output starts small (a pre-norm block begins near its skip) and the geometric product's right
factor starts near the unit scalar (``gp(l, r) ≈ l``)."""

import pytest
import torch

from hpga_fast import nn as gnn
from hpga_fast import ops


def _weights(lin):
    return [w for w in (lin.coeffs, lin.w_s2mv, lin.w_mv2s, lin.w_s2s) if w is not None]


def test_small_init_is_a_tenth_of_the_default():
    torch.manual_seed(3)
    default = gnn.EquiLinear(6, 4, 5, 7)
    torch.manual_seed(3)
    small = gnn.EquiLinear(6, 4, 5, 7, init="small")
    for a, b in zip(_weights(default), _weights(small)):
        assert torch.allclose(b, 0.1 * a, rtol=0, atol=1e-7)
    with pytest.raises(ValueError, match="init"):
        gnn.EquiLinear(2, 2, init="tiny")


def test_attention_output_starts_small_and_gp_right_factor_near_one():
    torch.manual_seed(0)
    block = gnn.PGATrBlock(4, 8, num_heads=2, distance_aware=True)
    assert block.attn.out.init == "small" and block.attn.qkv.init == "default"
    bl = block.bilinear
    h = bl.hidden
    assert torch.equal(bl.proj.bias[h : 2 * h], torch.ones(h))
    assert not bl.proj.bias[:h].any() and not bl.proj.bias[2 * h :].any()
    # the right factor's weights are half of the left factor's scale (the same default law)
    left, right = bl.proj.coeffs.detach()[:h], bl.proj.coeffs.detach()[h : 2 * h]
    ratio = right.std() / left.std()
    assert 0.3 < float(ratio) < 0.8, float(ratio)


def test_block_starts_near_its_skip():
    """At init the attention branch adds about 1 % of the input's size here (0.0083 with this
    seed; the full-scale output init of 3b6ad46 gave 0.094)."""
    torch.manual_seed(0)
    block = gnn.PGATrBlock(4, 8, num_heads=2, distance_aware=True)
    mv, s = torch.randn(3, 10, 4, 16), torch.randn(3, 10, 8)
    with ops.backend("reference"), torch.no_grad():
        h_mv, h_s = block.norm1(mv, s)
        a_mv, _ = block.attn(h_mv, h_s)
    assert float(a_mv.norm() / mv.norm()) < 0.03
