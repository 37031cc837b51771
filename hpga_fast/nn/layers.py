"""P-GATr layers as torch modules. The math lives in ``hpga_fast.pga``/``hpga_kernels``; every
module calls it through ``hpga_fast.ops`` so the backend switch reaches all of them.

Tensors: multivectors ``(..., items, channels, 16)``, scalars ``(..., items, s_channels)``.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from hpga_fast import ops
from hpga_fast.pga import tables


def _check_mv_channels(mv: torch.Tensor, channels: int, name: str) -> None:
    if mv.ndim < 2 or mv.shape[-1] != 16 or mv.shape[-2] != channels:
        raise ValueError(
            f"{name} expects multivectors of shape (..., {channels}, 16), got {tuple(mv.shape)}"
        )


def _check_s_channels(s: torch.Tensor | None, channels: int | None, name: str) -> None:
    if channels is None:
        if s is not None:
            raise ValueError(f"{name} takes no scalars, got scalars of shape {tuple(s.shape)}")
        return
    if s is None:
        raise ValueError(f"{name} expects scalars of shape (..., {channels}), got None")
    if s.shape[-1] != channels:
        raise ValueError(f"{name} expects scalars of shape (..., {channels}), got {tuple(s.shape)}")


class EquiLinear(nn.Module):
    """Pin(3,0,1)-equivariant linear layer with optional scalar channels.

    ``mv_out[o] = Σ_{i,a} coeffs[o,i,a] W_a mv[i] (+ bias on component 0) (+ s @ s2mv on comp. 0)``,
    ``s_out = mv[..., 0] @ mv2s + s @ s2s + b_s``.

    Parameters
    ----------
    in_mv_channels, out_mv_channels : int
    in_s_channels, out_s_channels : int or None
    bias : bool
        Bias on component 0 of each output multivector channel (and on the output scalars).
    init : {"default", "small"}
        ``"small"`` scales every weight of the default init by 0.1 (GATr's ``output_init=
        "small"`` of its attention outputs: a pre-norm block then starts close to its skip).
    """

    def __init__(
        self,
        in_mv_channels: int,
        out_mv_channels: int,
        in_s_channels: int | None = None,
        out_s_channels: int | None = None,
        bias: bool = True,
        init: str = "default",
    ) -> None:
        super().__init__()
        if init not in ("default", "small"):
            raise ValueError(f"init must be 'default' or 'small', got {init!r}")
        self.init = init
        for name, v in (("in_mv_channels", in_mv_channels), ("out_mv_channels", out_mv_channels)):
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be a positive int, got {v!r}")
        for name, v in (("in_s_channels", in_s_channels), ("out_s_channels", out_s_channels)):
            if v is not None and (not isinstance(v, int) or v < 1):
                raise ValueError(f"{name} must be None or a positive int, got {v!r}")
        self.in_mv_channels, self.out_mv_channels = in_mv_channels, out_mv_channels
        self.in_s_channels, self.out_s_channels = in_s_channels, out_s_channels
        self.coeffs = nn.Parameter(torch.empty(out_mv_channels, in_mv_channels, 9))
        self.bias = nn.Parameter(torch.zeros(out_mv_channels)) if bias else None
        self.w_s2mv = (
            nn.Parameter(torch.empty(out_mv_channels, in_s_channels)) if in_s_channels else None
        )
        self.w_mv2s = (
            nn.Parameter(torch.empty(out_s_channels, in_mv_channels)) if out_s_channels else None
        )
        self.w_s2s = (
            nn.Parameter(torch.empty(out_s_channels, in_s_channels))
            if (in_s_channels and out_s_channels)
            else None
        )
        self.b_s = nn.Parameter(torch.zeros(out_s_channels)) if (out_s_channels and bias) else None
        self.reset_parameters()

    @torch.no_grad()
    def reset_parameters(self) -> None:
        # Variance-preserving init: each basis map was divided by its Frobenius norm sqrt(n_a),
        # so scale its coefficient by sqrt(n_a) to give every component unit gain per input; the
        # e0 maps add to components that a grade projection also reaches, so they get half the
        # variance.
        basis = torch.as_tensor(tables.equi_linear_basis())
        n_a = (basis != 0).sum(dim=(1, 2)).double()
        fan_in = self.in_mv_channels + (self.in_s_channels or 0)
        std = torch.sqrt(n_a / fan_in)
        std[5:] *= math.sqrt(0.5)
        self.coeffs.normal_()
        self.coeffs.mul_(std.to(self.coeffs.dtype))
        if self.w_s2mv is not None:
            self.w_s2mv.normal_(0.0, 1.0 / math.sqrt(fan_in))
        if self.w_mv2s is not None:
            self.w_mv2s.normal_(0.0, 1.0 / math.sqrt(fan_in))
        if self.w_s2s is not None:
            self.w_s2s.normal_(0.0, 1.0 / math.sqrt(fan_in))
        if self.init == "small":
            for w in (self.coeffs, self.w_s2mv, self.w_mv2s, self.w_s2s):
                if w is not None:
                    w.mul_(0.1)

    def forward(self, mv: torch.Tensor, s: torch.Tensor | None = None, residual=None):
        """mv (..., in_mv, 16), s (..., in_s) or None -> (mv (..., out_mv, 16), s or None).

        ``residual`` (r_mv, r_s or None), shaped like the outputs, is added to them (fused into
        the GEMM on the triton backend).
        """
        _check_mv_channels(mv, self.in_mv_channels, "EquiLinear")
        _check_s_channels(s, self.in_s_channels, "EquiLinear")
        if self.in_s_channels is None and self.out_s_channels is None and residual is None:
            return ops.equi_linear(mv, self.coeffs, self.bias), None
        return ops.equi_linear_mixed(
            mv, s, self.coeffs, self.bias, self.w_s2mv, self.w_mv2s, self.w_s2s, self.b_s,
            residual=residual,
        )

    def extra_repr(self) -> str:
        return (
            f"mv {self.in_mv_channels}->{self.out_mv_channels}, "
            f"s {self.in_s_channels}->{self.out_s_channels}"
        )


class EquiLayerNorm(nn.Module):
    """``x / sqrt(clamp(mean_c <x_c, x_c>, eps))``; plain layer norm (no affine) on scalars."""

    def __init__(self, eps: float = 0.01) -> None:
        super().__init__()
        if not eps > 0:
            raise ValueError(f"eps must be > 0, got {eps!r}")
        self.eps = eps

    def forward(self, mv: torch.Tensor, s: torch.Tensor | None = None):
        return ops.equi_layer_norm(mv, s, self.eps)

    def with_skip(self, mv: torch.Tensor, s: torch.Tensor | None = None, reference=False):
        """``(*self(mv, s), mv, s)``: the inputs come back for the skip branch, whose gradient
        the triton backend then adds inside the norm's backward kernel; with ``reference=True``
        also ``pga.layers.reference_multivector`` of mv (its gradient added in the same kernel)."""
        return ops.equi_layer_norm_with_skip(mv, s, self.eps, reference=reference)


class GatedGELU(nn.Module):
    """Scalar-gated GELU on multivectors (gate = tanh-approx GELU(x₀)/x₀); exact GELU on scalars."""

    def forward(self, mv: torch.Tensor, s: torch.Tensor | None = None):
        return ops.gated_gelu(mv, s)


class GeometricBilinear(nn.Module):
    """Geometric product and join of equivariant projections, concatenated and projected out.

    Four projections of the input (two factors for ``gp``, two for ``join``, h channels each, one
    fused op), then ``EquiLinear(2h -> out)`` which also mixes in the input scalars.

    Parameters
    ----------
    in_mv_channels, out_mv_channels : int
    in_s_channels, out_s_channels : int or None
    hidden_mv_channels : int or None
        h; default ``max(1, out_mv_channels // 2)``.
    """

    def __init__(
        self,
        in_mv_channels: int,
        out_mv_channels: int,
        in_s_channels: int | None = None,
        out_s_channels: int | None = None,
        hidden_mv_channels: int | None = None,
    ) -> None:
        super().__init__()
        h = hidden_mv_channels or max(1, out_mv_channels // 2)
        self.hidden = h
        self.proj = EquiLinear(in_mv_channels, 4 * h, in_s_channels, None)
        self.out = EquiLinear(2 * h, out_mv_channels, in_s_channels, out_s_channels)
        self.reset_parameters()

    @torch.no_grad()
    def reset_parameters(self) -> None:
        """The projections' default init, then the geometric product's right factor close to
        the unit scalar (GATr's ``"almost_unit_scalar"``: half the weights, bias 1 on
        component 0), so that at the start ``gp(l, r) ≈ l`` passes its left factor on."""
        self.proj.reset_parameters()
        self.out.reset_parameters()
        h, p = self.hidden, self.proj
        p.coeffs[h : 2 * h].mul_(0.5)
        if p.w_s2mv is not None:
            p.w_s2mv[h : 2 * h].mul_(0.5)
        if p.bias is not None:
            p.bias[h : 2 * h].fill_(1.0)

    def forward(self, mv: torch.Tensor, s: torch.Tensor | None, reference: torch.Tensor):
        """mv (..., C, 16), s (..., S) or None, reference (..., 16) broadcast over channels."""
        _check_mv_channels(mv, self.proj.in_mv_channels, "GeometricBilinear")
        _check_s_channels(s, self.proj.in_s_channels, "GeometricBilinear")
        p = self.proj
        z = ops.geometric_bilinear(mv, s, p.coeffs, reference, p.bias, p.w_s2mv)
        return self.out(z, s)


class GeometricAttention(nn.Module):
    """Multi-head GATr attention over the ``items`` dimension.

    Logits from per-channel inner products of multivector queries and keys (plus scalar channels
    and, optionally, the distance-aware term); values carry all 16 components and the scalars.

    Parameters
    ----------
    mv_channels, s_channels : input/output channels (s_channels may be None)
    num_heads : int
    hidden_mv_channels, hidden_s_channels : per-head channels
    multi_query : one key/value head shared by all query heads
    distance_aware : add −‖q·k₀ − k·q₀‖² per channel to the logits
    causal : mask future items
    """

    def __init__(
        self,
        mv_channels: int,
        s_channels: int | None = None,
        num_heads: int = 4,
        hidden_mv_channels: int | None = None,
        hidden_s_channels: int | None = None,
        multi_query: bool = False,
        distance_aware: bool = False,
        causal: bool = False,
    ) -> None:
        super().__init__()
        if not isinstance(num_heads, int) or num_heads < 1:
            raise ValueError(f"num_heads must be a positive int, got {num_heads!r}")
        self.num_heads = num_heads
        self.kv_heads = 1 if multi_query else num_heads
        self.hmv = hidden_mv_channels or max(1, mv_channels // num_heads)
        self.hs = (hidden_s_channels or max(1, s_channels // num_heads)) if s_channels else None
        self.distance_aware, self.causal = distance_aware, causal
        hs = self.hs
        parts = num_heads + 2 * self.kv_heads
        # one projection for q | k | v (heads concatenated in that order): one GEMM and one
        # weight-grad reduction instead of two, and the attention reads it without copies
        self.qkv = EquiLinear(mv_channels, parts * self.hmv, s_channels, parts * hs if hs else None)
        # GATr's attention output starts small (output_init="small"): each pre-norm block
        # begins close to its skip connection
        self.out = EquiLinear(
            num_heads * self.hmv, mv_channels, num_heads * hs if hs else None, s_channels,
            init="small",
        )  # fmt: skip
        self.register_load_state_dict_pre_hook(_merge_q_kv)

    def forward(self, mv: torch.Tensor, s: torch.Tensor | None = None, residual=None):
        """mv (..., N, C, 16), s (..., N, S) or None -> same shapes (+ ``residual``, a pair shaped
        like the outputs, added in the output projection)."""
        if mv.ndim < 3:
            raise ValueError(f"GeometricAttention expects (..., N, C, 16), got {tuple(mv.shape)}")
        qkv_mv, qkv_s = self.qkv(mv, s)
        o_mv, o_s = ops.packed_geometric_attention(
            qkv_mv, qkv_s, self.num_heads, self.kv_heads, self.distance_aware, self.causal
        )
        return self.out(o_mv, o_s, residual=residual)


def _merge_q_kv(module, state_dict, prefix, *args) -> None:
    """Load checkpoints from before the q|k|v projection was one layer (separate ``q.*`` and
    ``kv.*`` entries): their rows concatenated, q first, are the ``qkv.*`` entries."""
    for name in ("coeffs", "bias", "w_s2mv", "w_mv2s", "w_s2s", "b_s"):
        q, kv = f"{prefix}q.{name}", f"{prefix}kv.{name}"
        if q in state_dict and kv in state_dict and f"{prefix}qkv.{name}" not in state_dict:
            state_dict[f"{prefix}qkv.{name}"] = torch.cat([state_dict.pop(q), state_dict.pop(kv)])


class PGATrBlock(nn.Module):
    """Pre-norm P-GATr block: ``x + Attn(Norm(x))``, then ``x + Lin(GELU(Bilinear(Norm(x))))``."""

    def __init__(
        self,
        mv_channels: int,
        s_channels: int | None = None,
        num_heads: int = 4,
        hidden_mv_channels: int | None = None,
        hidden_s_channels: int | None = None,
        multi_query: bool = False,
        distance_aware: bool = False,
        causal: bool = False,
    ) -> None:
        super().__init__()
        self.norm1 = EquiLayerNorm()
        self.attn = GeometricAttention(
            mv_channels, s_channels, num_heads, hidden_mv_channels, hidden_s_channels,
            multi_query, distance_aware, causal,
        )  # fmt: skip
        self.norm2 = EquiLayerNorm()
        hid_mv = 2 * mv_channels
        hid_s = 2 * s_channels if s_channels else None
        self.bilinear = GeometricBilinear(mv_channels, hid_mv, s_channels, hid_s)
        self.gelu = GatedGELU()
        self.lin = EquiLinear(hid_mv, mv_channels, hid_s, s_channels)

    def block_weights(self) -> tuple[torch.Tensor, ...]:
        """The 27 weights in the order of ``hpga_fast.pga.layers.pgatr_block``."""
        names = ("coeffs", "bias", "w_s2mv", "w_mv2s", "w_s2s", "b_s")
        layers = ((self.attn.qkv, 6), (self.attn.out, 6), (self.bilinear.proj, 3),
                  (self.bilinear.out, 6), (self.lin, 6))  # fmt: skip
        return tuple(getattr(layer, n) for layer, k in layers for n in names[:k])

    def forward(self, mv: torch.Tensor, s: torch.Tensor | None = None, reference=None):
        """mv (..., N, C, 16), s (..., N, S) or None; reference (..., 1, 16) or None (computed)."""
        a = self.attn
        if (
            reference is None and s is not None and mv.ndim >= 3
            and self.norm1.eps == self.norm2.eps
            and ops.fuses_block(mv, (mv.shape[-3], mv.shape[-2], s.shape[-1], a.num_heads,
                                     a.kv_heads, a.hmv, a.hs))
        ):  # fmt: skip
            # the whole block as two kernels (forward, backward): see hpga_kernels.pgatr_block
            return ops.pgatr_block(
                mv, s, self.block_weights(), a.num_heads, a.kv_heads, a.distance_aware,
                a.causal, self.norm1.eps,
            )  # fmt: skip
        # the skip connections are added inside the output projections (one kernel fewer each),
        # the skip branch's and the reference's gradients inside the norm's backward
        if reference is None:
            h_mv, h_s, mv, s, reference = self.norm1.with_skip(mv, s, reference=True)
        else:
            h_mv, h_s, mv, s = self.norm1.with_skip(mv, s)
        mv, s = self.attn(h_mv, h_s, residual=(mv, s))
        h_mv, h_s, mv, s = self.norm2.with_skip(mv, s)
        h_mv, h_s = self.bilinear(h_mv, h_s, reference)
        h_mv, h_s = self.gelu(h_mv, h_s)
        return self.lin(h_mv, h_s, residual=(mv, s))


class PGATr(nn.Module):
    """P-GATr: equi-linear in, N pre-norm blocks, equi-linear out, optional scalar stream.

    Parameters
    ----------
    in_mv_channels, out_mv_channels, hidden_mv_channels : int
    num_blocks : int
    in_s_channels, out_s_channels, hidden_s_channels : int or None
        The scalar stream exists when ``hidden_s_channels`` is given (default: 32 if in or out
        scalars are given, else none).
    num_heads, multi_query, distance_aware, causal : attention options

    Shapes: ``forward(mv (..., N, in_mv, 16), s (..., N, in_s) or None)`` ->
    ``(mv (..., N, out_mv, 16), s (..., N, out_s) or None)``.
    """

    def __init__(
        self,
        in_mv_channels: int,
        out_mv_channels: int,
        hidden_mv_channels: int,
        num_blocks: int,
        in_s_channels: int | None = None,
        out_s_channels: int | None = None,
        hidden_s_channels: int | None = None,
        num_heads: int = 4,
        multi_query: bool = False,
        distance_aware: bool = False,
        causal: bool = False,
    ) -> None:
        super().__init__()
        if not isinstance(num_blocks, int) or num_blocks < 0:
            raise ValueError(f"num_blocks must be a non-negative int, got {num_blocks!r}")
        if hidden_s_channels is None and (in_s_channels or out_s_channels):
            hidden_s_channels = 32
        self.in_s_channels = in_s_channels
        self.linear_in = EquiLinear(
            in_mv_channels, hidden_mv_channels, in_s_channels, hidden_s_channels
        )
        self.blocks = nn.ModuleList(
            PGATrBlock(
                hidden_mv_channels, hidden_s_channels, num_heads,
                multi_query=multi_query, distance_aware=distance_aware, causal=causal,
            )  # fmt: skip
            for _ in range(num_blocks)
        )
        self.linear_out = EquiLinear(
            hidden_mv_channels, out_mv_channels, hidden_s_channels, out_s_channels
        )

    def forward(self, mv: torch.Tensor, s: torch.Tensor | None = None):
        if mv.ndim < 3:
            raise ValueError(f"PGATr expects (..., items, channels, 16), got {tuple(mv.shape)}")
        h_mv, h_s = self.linear_in(mv, s)
        for block in self.blocks:
            h_mv, h_s = block(h_mv, h_s)
        return self.linear_out(h_mv, h_s)
