"""The ``compile`` backend (``torch.compile`` of the reference ops) on the CPU: every op, a P-GATr
block and two training steps, forward and backward in fp32 against the float64 reference.

torch 2.13's inductor miscompiled the backward of a gather (``x[..., index_tensor]``: an
``index_put``) into an out-of-bounds scatter that aborted the process (pytorch/pytorch#191837);
the reference takes the inner-product components as slices instead
(``hpga_fast.pga.functional.inner_components``). Compiling costs seconds per graph on a small
CPU, so each test compiles few shapes and the checks share them.
"""

from __future__ import annotations

import copy

import torch

import hpga_fast
from hpga_fast import ops
from hpga_fast.nn import PGATr, PGATrBlock

TOL = 1e-5  # fp32 against the float64 reference, relative to the largest reference value


def _rel(a: torch.Tensor, ref: torch.Tensor) -> float:
    a, ref = a.double(), ref.double()
    if not torch.isfinite(a).all():
        return float("inf")  # NaN never passes
    return ((a - ref).abs().max() / ref.abs().max().clamp_min(1e-30)).item()


def _tensors(out) -> list[torch.Tensor]:
    out = out if isinstance(out, tuple | list) else (out,)
    return [t for t in out if isinstance(t, torch.Tensor)]


def _mv(*shape: int) -> torch.Tensor:
    return torch.randn(*shape, 16, dtype=torch.float64)


def _cases() -> dict[str, tuple]:
    """op name -> its arguments (float64; tensors get gradients); small shapes."""
    n, c, s, h = 6, 4, 8, 2  # tokens, mv channels, scalars, heads
    x, y = _mv(2, n, c), _mv(2, n, c)
    xs = torch.randn(2, n, s, dtype=torch.float64)
    w = torch.randn(3, c, 9, dtype=torch.float64)
    block = PGATrBlock(c, s, h).double()
    ref = x.mean(dim=(-3, -2))[..., None, :]  # (2, 1, 16)
    mixed = (w, torch.randn(3), torch.randn(3, s), torch.randn(5, c), torch.randn(5, s),
             torch.randn(5))  # fmt: skip
    mixed = tuple(t.double() for t in mixed)
    residual = (_mv(2, n, 3), torch.randn(2, n, 5, dtype=torch.float64))
    qkv, qkv_s = _mv(2, n, 3 * h * 2), torch.randn(2, n, 3 * h * 4, dtype=torch.float64)
    return {
        "geometric_product": (x, y),
        "outer_product": (x, y),
        "join": (x, y, ref[:, None]),  # reference (2, 1, 1, 16)
        "inner_product": (x, y),
        "equi_linear": (x, w, torch.randn(3, dtype=torch.float64)),
        "equi_linear_mixed": (x, xs, *mixed, residual),
        "equi_layer_norm": (x, xs),
        "equi_layer_norm_with_skip": (x, xs, 0.01, True),
        "gated_gelu": (x, xs),
        "geometric_bilinear": (x, xs, torch.randn(8, c, 9, dtype=torch.float64), ref,
                               torch.randn(8, dtype=torch.float64),
                               torch.randn(8, s, dtype=torch.float64)),  # fmt: skip
        "geometric_attention": (_mv(2, h, n, 2), _mv(2, h, n, 2), _mv(2, h, n, 3),
                                torch.randn(2, h, n, 4, dtype=torch.float64),
                                torch.randn(2, h, n, 4, dtype=torch.float64),
                                torch.randn(2, h, n, 5, dtype=torch.float64), True),  # fmt: skip
        "packed_geometric_attention": (qkv, qkv_s, h, h, True),
        "pgatr_block": (x, xs, tuple(w.detach() for w in block.block_weights()), h, h, True),
    }


def _leaves(args) -> list[torch.Tensor]:
    out = []
    for a in args:
        if isinstance(a, torch.Tensor):
            out.append(a)
        elif isinstance(a, tuple | list):
            out += _leaves(a)
    return out


def _cast(args, dtype):
    """The arguments with every tensor a fresh leaf of ``dtype`` that requires grad."""
    if isinstance(args, torch.Tensor):
        return args.detach().to(dtype).requires_grad_(args.is_floating_point())
    if isinstance(args, tuple | list):
        return type(args)(_cast(a, dtype) for a in args)
    return args


def _forward_backward(name: str, args, cotangents=None):
    outs = _tensors(getattr(ops, name)(*args))
    if cotangents is None:
        cotangents = [torch.randn_like(o, dtype=torch.float64) for o in outs]
    loss = sum((o * g.to(o.dtype)).sum() for o, g in zip(outs, cotangents))
    leaves = [t for t in _leaves(args) if t.requires_grad]
    grads = torch.autograd.grad(loss, leaves, allow_unused=True)
    return outs, grads, cotangents


def test_every_op_forward_and_backward_matches_the_reference():
    bad = {}
    assert set(_cases()) == set(ops._REFERENCE), "a dispatched op has no case here"
    for name, args in _cases().items():
        a64, a32 = _cast(args, torch.float64), _cast(args, torch.float32)
        with hpga_fast.backend("reference"):
            want, want_g, cot = _forward_backward(name, a64)
        with hpga_fast.backend("compile"):
            got, got_g, _ = _forward_backward(name, a32, cot)
        errs = [_rel(g, w) for g, w in zip(got, want)]
        errs += [_rel(g, w) for g, w in zip(got_g, want_g) if w is not None]
        assert len(got) == len(want) and all(g.dtype == torch.float32 for g in got), name
        if not max(errs) < TOL:
            bad[name] = max(errs)
    assert not bad, f"compiled op differs from the float64 reference (rel err): {bad}"


def test_pgatr_and_two_training_steps_match_the_reference():
    """A P-GATr of one block (2 × 16 tokens: the shape that aborted the process) forward and
    backward, then two SGD steps, compiled in fp32 against the reference in float64. (SGD, not
    Adam: Adam's first steps turn gradients that are zero in exact arithmetic, such as the key
    bias's under the softmax, into lr-sized moves of rounding noise in either run.)"""
    torch.manual_seed(0)
    net = PGATr(3, 2, 4, 1, in_s_channels=5, out_s_channels=2, hidden_s_channels=8, num_heads=2,
                distance_aware=True)  # fmt: skip
    nets = {"reference": copy.deepcopy(net).double(), "compile": net}
    mv, s = _mv(2, 16, 3), torch.randn(2, 16, 5, dtype=torch.float64)
    target = _mv(2, 16, 2), torch.randn(2, 16, 2, dtype=torch.float64)
    opts = {k: torch.optim.SGD(m.parameters(), lr=0.05) for k, m in nets.items()}
    for step in range(2):
        got = {}
        for k, m in nets.items():
            dt = next(m.parameters()).dtype
            with hpga_fast.backend(k):
                o, os_ = m(mv.to(dt), s.to(dt))
            loss = ((o - target[0].to(dt)) ** 2).mean() + ((os_ - target[1].to(dt)) ** 2).mean()
            opts[k].zero_grad()
            loss.backward()
            got[k] = (loss.detach(), [p.grad.clone() for p in m.parameters()])
            opts[k].step()
        (lc, gc), (lr_, gr) = got["compile"], got["reference"]
        assert _rel(lc, lr_) < TOL, (step, lc.item(), lr_.item())
        errs = {n: _rel(a, b) for (n, _), a, b in zip(net.named_parameters(), gc, gr)}
        assert max(errs.values()) < TOL, f"step {step}: gradients' rel err {errs}"
    for (name, p), q in zip(net.named_parameters(), nets["reference"].parameters()):
        assert _rel(p, q) < TOL, name
