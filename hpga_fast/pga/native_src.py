"""C source of the ``native`` backend's kernels, generated from the PGA tables.

Every multivector here is 16 contiguous floats, the last axis of the torch layout
``(..., C, 16)``, so the kernels read the tensors where they are: no component-major copies, no
256-wide outer products. Two kinds of kernel:

- Bilinear products (geometric, outer, join): straight-line code with the non-zero terms of the
  table as constants (192 for the geometric product, 81 for the join), one pair of multivectors
  per loop iteration. The backward is the same terms read the other way round.
- Equi-linear: each output component ``k`` takes its grade's map from component ``k`` of every
  input channel and at most one e0 map from one other component ``src[k]`` (the basis'
  structure, see :func:`component_maps`), so with the weights laid out per component
  ``(out, in, 16)`` one output channel is ``Σ_i Wg[o, i, :] * x[i, :] + We[o, i, :] * xs[i, :]``
  over 16-wide rows, ``xs`` being ``x`` with its components permuted by ``src``. The compiler
  vectorises the 16-wide rows (one AVX-512 register, or two AVX2 ones).

Each function exists for ``float`` and ``double`` (suffix ``_f32`` / ``_f64``); the float64
kernels let the tests compare against the reference oracle at float64 precision. The loops over
rows run under OpenMP with the thread count passed in (torch's intra-op thread count).
"""

from __future__ import annotations

import functools

from hpga_fast.pga import tables

__all__ = ["component_maps", "source", "PRODUCTS"]

PRODUCTS = ("gp", "outer", "join")
# Rows (pairs of multivectors, or tokens) below which a loop runs on one thread: starting the
# OpenMP team costs more than the work.
_PARALLEL_MIN_ROWS = 256
# Input channels per block of the equi-linear weight gradient: 2 × IB accumulators of 16 stay in
# registers over the rows (32 AVX-512 registers).
_IB = 4
# Rows per block of the equi-linear forward (each weight row is loaded once per block).
_PB = 4


def _terms(kind: str):
    return tables.join_terms() if kind == "join" else tables.product_terms(kind)


def _sum(parts: list[str]) -> str:
    return " ".join(parts).lstrip("+ ") if parts else "0"


def _signed(sign: int, expr: str) -> str:
    return f"{'+' if sign > 0 else '-'} {expr}"


@functools.cache
def component_maps() -> tuple[tuple[int, ...], tuple[float, ...], tuple[int, ...],
                              tuple[int, ...], tuple[float, ...]]:  # fmt: skip
    """Per output component ``k``: the grade map's basis index and scale, and the e0 map's
    basis index, source component and scale (scale 0, source ``k``, where no e0 map reaches
    ``k``)."""
    basis = tables.equi_linear_basis()
    grade, g_scale, e0, src, e_scale = [], [], [], [], []
    for m in range(16):
        a = next(a for a in range(5) if basis[a, m, m] != 0)
        grade.append(a)
        g_scale.append(float(basis[a, m, m]))
        hits = [(a, n) for a in range(5, 9) for n in range(16) if basis[a, m, n] != 0]
        if len(hits) > 1:  # the layout below relies on it
            raise AssertionError(f"component {m} has {len(hits)} e0 maps, expected at most 1")
        a, n = hits[0] if hits else (5, m)
        e0.append(a)
        src.append(n)
        e_scale.append(float(basis[a, m, n]) if hits else 0.0)
    return tuple(grade), tuple(g_scale), tuple(e0), tuple(src), tuple(e_scale)


def _product_fns(kind: str, t: str, suf: str) -> str:
    terms = _terms(kind)
    def lines(lhs: str, pick) -> str:
        # one statement per component: lhs[n] = the signed terms that ``pick`` assigns to n
        out = []
        for n in range(16):
            parts = [_signed(s, e) for k, i, j, s in terms for e in [pick(n, k, i, j)] if e]
            out.append(f"    {lhs}[{n}] = {_sum(parts)};")
        return "\n".join(out)

    fwd_s = lines("o", lambda n, k, i, j: f"a[{i}] * b[{j}]" if k == n else None)
    ga_s = lines("ga", lambda n, k, i, j: f"g[{k}] * b[{j}]" if i == n else None)
    gb_s = lines("gb", lambda n, k, i, j: f"g[{k}] * a[{i}]" if j == n else None)
    return f"""
static inline void {kind}_one_{suf}(const {t}* restrict a, const {t}* restrict b,
        {t}* restrict o) {{
{fwd_s}
}}
static inline void {kind}_grad_{suf}(const {t}* restrict a, const {t}* restrict b,
        const {t}* restrict g, {t}* restrict ga, {t}* restrict gb) {{
{ga_s}
{gb_s}
}}
void {kind}_fwd_{suf}(const {t}* restrict x, const {t}* restrict y, {t}* restrict out,
        int64_t n, int nt) {{
    #pragma omp parallel for schedule(static) num_threads(nt) if(n >= {_PARALLEL_MIN_ROWS})
    for (int64_t p = 0; p < n; ++p) {kind}_one_{suf}(x + 16 * p, y + 16 * p, out + 16 * p);
}}
void {kind}_bwd_{suf}(const {t}* restrict x, const {t}* restrict y, const {t}* restrict g,
        {t}* restrict gx, {t}* restrict gy, int64_t n, int nt) {{
    #pragma omp parallel for schedule(static) num_threads(nt) if(n >= {_PARALLEL_MIN_ROWS})
    for (int64_t p = 0; p < n; ++p)
        {kind}_grad_{suf}(x + 16 * p, y + 16 * p, g + 16 * p, gx + 16 * p, gy + 16 * p);
}}
"""


def _bilinear_fns(t: str, suf: str) -> str:
    # z (m, 4h, 16) -> out (m, 2h, 16): gp(z[:, c], z[:, h + c]) and r[m] · join(z[:, 2h + c],
    # z[:, 3h + c]) for c < h; the geometric bilinear layer's products without slice copies.
    return f"""
void bilinear_fwd_{suf}(const {t}* restrict z, const {t}* restrict r, {t}* restrict out,
        int64_t m, int64_t h, int nt) {{
    #pragma omp parallel for schedule(static) num_threads(nt) if(m * h >= {_PARALLEL_MIN_ROWS})
    for (int64_t p = 0; p < m; ++p) {{
        const {t}* zp = z + p * 64 * h;
        {t}* op = out + p * 32 * h;
        for (int64_t c = 0; c < h; ++c) {{
            gp_one_{suf}(zp + 16 * c, zp + 16 * (h + c), op + 16 * c);
            {t} j[16];
            join_one_{suf}(zp + 16 * (2 * h + c), zp + 16 * (3 * h + c), j);
            for (int k = 0; k < 16; ++k) op[16 * (h + c) + k] = r[p] * j[k];
        }}
    }}
}}
void bilinear_bwd_{suf}(const {t}* restrict z, const {t}* restrict r, const {t}* restrict g,
        {t}* restrict gz, {t}* restrict gr, int64_t m, int64_t h, int nt) {{
    #pragma omp parallel for schedule(static) num_threads(nt) if(m * h >= {_PARALLEL_MIN_ROWS})
    for (int64_t p = 0; p < m; ++p) {{
        const {t}* zp = z + p * 64 * h;
        const {t}* gp = g + p * 32 * h;
        {t}* gzp = gz + p * 64 * h;
        {t} acc = 0;
        for (int64_t c = 0; c < h; ++c) {{
            gp_grad_{suf}(zp + 16 * c, zp + 16 * (h + c), gp + 16 * c, gzp + 16 * c,
                          gzp + 16 * (h + c));
            {t} j[16], gj[16];
            join_one_{suf}(zp + 16 * (2 * h + c), zp + 16 * (3 * h + c), j);
            for (int k = 0; k < 16; ++k) {{
                acc += j[k] * gp[16 * (h + c) + k];
                gj[k] = r[p] * gp[16 * (h + c) + k];
            }}
            join_grad_{suf}(zp + 16 * (2 * h + c), zp + 16 * (3 * h + c), gj,
                            gzp + 16 * (2 * h + c), gzp + 16 * (3 * h + c));
        }}
        gr[p] = acc;
    }}
}}
"""


def _linear_fns(t: str, suf: str) -> str:
    _, _, _, src, e_scale = component_maps()
    hit = [k for k in range(16) if e_scale[k] != 0.0]
    perm = "\n".join(f"    xs[{k}] = x[{src[k]}];" for k in range(16))
    # gx[k] gets the grade part of component k and the e0 part of every k2 with src[k2] == k
    scatter = "\n".join(
        f"            gxp[{k}] = ag[{k}]"
        + "".join(f" + ae[{k2}]" for k2 in hit if src[k2] == k)
        + ";"
        for k in range(16)
    )
    return f"""
// xs[k] = x[src[k]], straight-line so that the compiler can emit one permute
static inline void permute_{suf}(const {t}* restrict x, {t}* restrict xs) {{
{perm}
}}
// y[p, o, :] = sum_i wg[o, i, :] * x[p, i, :] + we[o, i, :] * x[p, i, src[:]]
//              (+ extra[p, o] on component 0) (+ add[p, o, :])
void linear_fwd_{suf}(const {t}* restrict x, const {t}* restrict wg, const {t}* restrict we,
        const {t}* restrict extra, const {t}* restrict add, {t}* restrict y,
        int64_t m, int64_t ci, int64_t co, int nt) {{
    // blocks of PB rows: each weight row loaded once for the block's PB accumulators
    const int64_t npb = (m + {_PB} - 1) / {_PB};
    #pragma omp parallel num_threads(nt) if(m >= {_PARALLEL_MIN_ROWS} / 4)
    {{
        {t}* xs = ({t}*)malloc(sizeof({t}) * 16 * {_PB} * (ci > 0 ? ci : 1));
        #pragma omp for schedule(static)
        for (int64_t q = 0; q < npb; ++q) {{
            const int64_t p0 = q * {_PB};
            const int64_t nb = m - p0 < {_PB} ? m - p0 : {_PB};
            const {t}* xp = x + p0 * 16 * ci;
            for (int64_t r = 0; r < nb * ci; ++r)
                permute_{suf}(xp + 16 * r, xs + 16 * r);
            for (int64_t o = 0; o < co; ++o) {{
                {t} acc[{_PB}][16];
                for (int b = 0; b < {_PB}; ++b)
                    for (int k = 0; k < 16; ++k) acc[b][k] = 0;
                const {t}* wgo = wg + o * 16 * ci;
                const {t}* weo = we + o * 16 * ci;
                if (nb == {_PB}) {{
                    for (int64_t i = 0; i < ci; ++i)
                        for (int b = 0; b < {_PB}; ++b)
                            for (int k = 0; k < 16; ++k)
                                acc[b][k] += wgo[16 * i + k] * xp[16 * (b * ci + i) + k]
                                           + weo[16 * i + k] * xs[16 * (b * ci + i) + k];
                }} else {{
                    for (int64_t i = 0; i < ci; ++i)
                        for (int b = 0; b < nb; ++b)
                            for (int k = 0; k < 16; ++k)
                                acc[b][k] += wgo[16 * i + k] * xp[16 * (b * ci + i) + k]
                                           + weo[16 * i + k] * xs[16 * (b * ci + i) + k];
                }}
                for (int b = 0; b < nb; ++b) {{
                    const int64_t row = (p0 + b) * co + o;
                    if (add) for (int k = 0; k < 16; ++k) acc[b][k] += add[row * 16 + k];
                    if (extra) acc[b][0] += extra[row];
                    for (int k = 0; k < 16; ++k) y[row * 16 + k] = acc[b][k];
                }}
            }}
        }}
        free(xs);
    }}
}}
// gx[p, i, :] from gy; gwg, gwe (out, in, 16) summed over the rows (zeroed here)
void linear_bwd_{suf}(const {t}* restrict x, const {t}* restrict wg, const {t}* restrict we,
        const {t}* restrict gy, {t}* restrict gx, {t}* restrict gwg, {t}* restrict gwe,
        int64_t m, int64_t ci, int64_t co, int nt) {{
    if (gx) {{
        #pragma omp parallel for schedule(static) num_threads(nt) if(m >= {_PARALLEL_MIN_ROWS} / 4)
        for (int64_t p = 0; p < m; ++p) {{
            const {t}* gyp = gy + p * 16 * co;
            for (int64_t i = 0; i < ci; ++i) {{
                {t} ag[16], ae[16];
                for (int k = 0; k < 16; ++k) {{ ag[k] = 0; ae[k] = 0; }}
                for (int64_t o = 0; o < co; ++o) {{
                    const {t}* wgo = wg + (o * ci + i) * 16;
                    const {t}* weo = we + (o * ci + i) * 16;
                    for (int k = 0; k < 16; ++k) {{
                        ag[k] += wgo[k] * gyp[16 * o + k];
                        ae[k] += weo[k] * gyp[16 * o + k];
                    }}
                }}
                {t}* gxp = gx + (p * ci + i) * 16;
{scatter}
            }}
        }}
    }}
    if (gwg) {{
        // Blocks of IB input channels, copied block-major with the src-permuted copy beside
        // (xb[ib][p][2][IB][16], zero-padded), and gy channel-major (gyt[o][p][16]): the sums
        // below then stream contiguous rows. Read in place, the rows' stride (in·64 or out·64
        // bytes) maps every row of a column onto a few cache sets once it is a multiple of 2 KiB.
        const int64_t nib = (ci + {_IB} - 1) / {_IB};
        const int64_t bs = 2 * {_IB} * 16;  // one row of one block: x, then xs
        {t}* xb = ({t}*)calloc((size_t)(nib * m * bs > 0 ? nib * m * bs : 1), sizeof({t}));
        {t}* gyt = ({t}*)malloc(sizeof({t}) * 16 * (m * co > 0 ? m * co : 1));
        #pragma omp parallel num_threads(nt) if(m * co >= {_PARALLEL_MIN_ROWS})
        {{
            #pragma omp for schedule(static)
            for (int64_t p = 0; p < m; ++p) {{
                for (int64_t i = 0; i < ci; ++i) {{
                    {t}* dst = xb + ((i / {_IB}) * m + p) * bs + (i % {_IB}) * 16;
                    const {t}* src = x + (p * ci + i) * 16;
                    for (int k = 0; k < 16; ++k) dst[k] = src[k];
                    permute_{suf}(src, dst + {_IB} * 16);
                }}
                for (int64_t o = 0; o < co; ++o)
                    for (int k = 0; k < 16; ++k)
                        gyt[(o * m + p) * 16 + k] = gy[(p * co + o) * 16 + k];
            }}
            // one output channel and one input block per iteration, the sums over the rows held
            // in registers; the input block outermost, so that a thread keeps one block of x in
            // its cache against every output channel (each thread owns its blocks of gwg, gwe)
            #pragma omp for schedule(static)
            for (int64_t q = 0; q < co * nib; ++q) {{
                const int64_t o = q % co, ib = q / co, i0 = ib * {_IB};
                const int64_t nb = ci - i0 < {_IB} ? ci - i0 : {_IB};
                {t} ag[{_IB}][16], ae[{_IB}][16];
                for (int b = 0; b < {_IB}; ++b)
                    for (int k = 0; k < 16; ++k) {{ ag[b][k] = 0; ae[b][k] = 0; }}
                const {t}* xr = xb + ib * m * bs;
                const {t}* gr = gyt + o * m * 16;
                for (int64_t p = 0; p < m; ++p)
                    for (int b = 0; b < {_IB}; ++b)
                        for (int k = 0; k < 16; ++k) {{
                            ag[b][k] += gr[16 * p + k] * xr[bs * p + 16 * b + k];
                            ae[b][k] += gr[16 * p + k] * xr[bs * p + 16 * ({_IB} + b) + k];
                        }}
                for (int b = 0; b < nb; ++b)
                    for (int k = 0; k < 16; ++k) {{
                        gwg[(o * ci + i0 + b) * 16 + k] = ag[b][k];
                        gwe[(o * ci + i0 + b) * 16 + k] = ae[b][k];
                    }}
            }}
        }}
        free(xb);
        free(gyt);
    }}
}}
"""


@functools.cache
def source() -> str:
    """The whole C translation unit (both precisions)."""
    parts = ["#include <stdint.h>\n#include <stdlib.h>\n"]
    for t, suf in (("float", "f32"), ("double", "f64")):
        for kind in PRODUCTS:
            parts.append(_product_fns(kind, t, suf))
        parts.append(_bilinear_fns(t, suf))
        parts.append(_linear_fns(t, suf))
    return "".join(parts)
