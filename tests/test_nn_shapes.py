"""Module shapes (empty batch dims, one item, odd/prime channels) and shape errors."""

import pytest
import torch

from hpga_fast import nn as gnn


@pytest.mark.parametrize("lead", [(), (0,), (1,), (3, 2)])
@pytest.mark.parametrize("items,c_in,c_out,s_in,s_out", [(1, 1, 1, None, None), (7, 5, 3, 11, 2)])
def test_pgatr_shapes(lead, items, c_in, c_out, s_in, s_out):
    torch.manual_seed(0)
    net = gnn.PGATr(c_in, c_out, 13, 2, s_in, s_out, num_heads=1 if s_in is None else 3)
    mv = torch.randn(*lead, items, c_in, 16)
    s = None if s_in is None else torch.randn(*lead, items, s_in)
    out_mv, out_s = net(mv, s)
    assert out_mv.shape == (*lead, items, c_out, 16)
    assert (out_s is None) == (s_out is None)
    if s_out is not None:
        assert out_s.shape == (*lead, items, s_out)
    assert torch.isfinite(out_mv).all()


def test_equilinear_rejects_wrong_channels():
    lin = gnn.EquiLinear(5, 3, 2, 4)
    with pytest.raises(ValueError, match=r"\(2, 4, 16\)"):
        lin(torch.zeros(2, 4, 16), torch.zeros(2, 2))
    with pytest.raises(ValueError, match=r"\(2, 3\)"):
        lin(torch.zeros(2, 5, 16), torch.zeros(2, 3))
    with pytest.raises(ValueError, match="None"):
        lin(torch.zeros(2, 5, 16), None)
    with pytest.raises(ValueError, match="0"):
        gnn.EquiLinear(0, 3)


def test_pgatr_rejects_wrong_rank():
    with pytest.raises(ValueError, match=r"\(5, 16\)"):
        gnn.PGATr(5, 3, 8, 1)(torch.zeros(5, 16))


def test_attention_rejects_bad_heads():
    with pytest.raises(ValueError, match="num_heads"):
        gnn.GeometricAttention(4, None, num_heads=0)
