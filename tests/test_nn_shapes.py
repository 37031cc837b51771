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


@pytest.mark.parametrize("multi_query", [False, True])
def test_attention_loads_checkpoints_with_separate_q_kv(multi_query):
    """A state dict from before the q|k|v projection was one layer (``q.*`` + ``kv.*``) loads into
    ``qkv.*`` rows, q first, and gives the same outputs; a current one loads unchanged."""
    from hpga_fast.nn.layers import GeometricAttention

    torch.manual_seed(0)
    new = GeometricAttention(6, 8, num_heads=2, multi_query=multi_query)
    sd = new.state_dict()
    nq = 2 * new.hmv  # q rows of the mv outputs; of the scalar outputs: 2 * hs
    old = {}
    for k, v in sd.items():
        if not k.startswith("qkv."):
            old[k] = v.clone()
            continue
        name = k[len("qkv."):]
        rows = 2 * new.hs if name in ("w_mv2s", "w_s2s", "b_s") else nq
        old["q." + name], old["kv." + name] = v[:rows].clone(), v[rows:].clone()
    fresh = GeometricAttention(6, 8, num_heads=2, multi_query=multi_query)
    fresh.load_state_dict(old)  # strict: no missing or unexpected keys
    for k, v in sd.items():
        assert torch.equal(fresh.state_dict()[k], v), k
    # the layer as it was: q and kv projections, heads split and transposed, k|v chunks
    from hpga_fast.nn.layers import EquiLinear
    from hpga_fast.pga.layers import geometric_attention

    h, hk, c, cs = 2, new.kv_heads, new.hmv, new.hs
    q_lin, kv_lin = EquiLinear(6, h * c, 8, h * cs), EquiLinear(6, 2 * hk * c, 8, 2 * hk * cs)
    q_lin.load_state_dict({k[2:]: v for k, v in old.items() if k.startswith("q.")})
    kv_lin.load_state_dict({k[3:]: v for k, v in old.items() if k.startswith("kv.")})
    mv, s = torch.randn(3, 5, 6, 16), torch.randn(3, 5, 8)
    (q, qs), (kv, kvs) = q_lin(mv, s), kv_lin(mv, s)

    def heads(t, nh, ch):
        return t.unflatten(2, (nh, ch)).transpose(1, 2)

    k, v = heads(kv, 2 * hk, c).chunk(2, dim=1)
    ks, vs = heads(kvs, 2 * hk, cs).chunk(2, dim=1)
    o, os_ = geometric_attention(heads(q, h, c), k, v, heads(qs, h, cs), ks, vs)
    want = fresh.out(o.transpose(1, 2).flatten(2, 3), os_.transpose(1, 2).flatten(2, 3))
    for a, b in zip(fresh(mv, s), want):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    with pytest.raises(RuntimeError, match="Unexpected key"):
        GeometricAttention(6, 8, num_heads=2, multi_query=multi_query).load_state_dict(
            {**sd, "q.coeffs": sd["qkv.coeffs"]}
        )
