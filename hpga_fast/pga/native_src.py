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

- Attention features, layer norm, gated GELU: one pass over the rows each way (see their
  comments).

Each function exists for ``float`` and ``double`` (suffix ``_f32`` / ``_f64``); the float64
kernels let the tests compare against the reference oracle at float64 precision. The loops over
rows run under OpenMP with the thread count passed in (torch's intra-op thread count).
"""

from __future__ import annotations

import functools

from hpga_fast.pga import tables

__all__ = ["component_maps", "source", "PRODUCTS", "attention_features"]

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
    grade, g_scale, e0, _, _ = component_maps()
    fold = "\n".join(
        f"        wg[16 * q + {k}] = {g_scale[k]!r} * c[{grade[k]}];"
        f" we[16 * q + {k}] = {e_scale[k]!r} * c[{e0[k]}];"
        for k in range(16)
    )
    unfold = "\n".join(
        f"        gc[{a}] = "
        + _sum(
            [f"+ {g_scale[k]!r} * gwg[16 * q + {k}]" for k in range(16) if grade[k] == a]
            + [f"+ {e_scale[k]!r} * gwe[16 * q + {k}]" for k in hit if e0[k] == a]
        )
        + ";"
        for a in range(9)
    )
    return f"""
// the 9 basis coefficients of each (out, in) pair -> per-component weights (grade and e0 maps)
void linear_fold_{suf}(const {t}* restrict coeffs, {t}* restrict wg, {t}* restrict we, int64_t n) {{
    for (int64_t q = 0; q < n; ++q) {{
        const {t}* c = coeffs + 9 * q;
{fold}
    }}
}}
// the per-component weight gradients -> the 9 basis coefficients' gradients
void linear_unfold_{suf}(const {t}* restrict gwg, const {t}* restrict gwe, {t}* restrict gcoeffs,
        int64_t n) {{
    for (int64_t q = 0; q < n; ++q) {{
        {t}* gc = gcoeffs + 9 * q;
{unfold}
    }}
}}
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


def attention_features(channels: int, scalars: int, distance_aware: bool) -> int:
    """Features per head of the native attention: 8 Euclidean components per channel (the
    reference's inner product), 5 distance terms per channel, the scalars; their count is the
    reference's logit scale's."""
    return (13 if distance_aware else 8) * channels + scalars


def _attention_fns(t: str, suf: str) -> str:
    eu = tables.INNER_PRODUCT_INDICES
    q_mv = "\n".join(f"                f[{j}] = m[{e}];" for j, e in enumerate(eu))
    g_mv = "\n".join(f"                gm[{e}] = gf[{j}];" for j, e in enumerate(eu))
    return f"""
// Head split and features of a packed q|k|v projection. qkv (b, n, P·c, 16), qs (b, n, P·sc)
// or NULL, P = h + 2·hk: queries qf (b, h, n, F), keys kf (b, hk, n, F), values vv (b, hk, n,
// 16·c + sc). Per channel the 8 Euclidean components, then (dist) per channel queries
// [t0², |t|², 2 t0 t] and keys [-|t|², -t0², t0 t] (t = components 11..13, t0 = 14), then the
// scalars: a query's features dotted with a key's give the reference's logit.
void attn_features_fwd_{suf}(const {t}* restrict qkv, const {t}* restrict qs, {t}* restrict qf,
        {t}* restrict kf, {t}* restrict vv, int64_t b, int64_t n, int64_t h, int64_t hk,
        int64_t c, int64_t sc, int dist, int nt) {{
    const int64_t P = h + 2 * hk, F = (dist ? 13 : 8) * c + sc, V = 16 * c + sc;
    #pragma omp parallel for schedule(static) num_threads(nt) if(b * n >= {_PARALLEL_MIN_ROWS} / 4)
    for (int64_t r = 0; r < b * n; ++r) {{
        const int64_t bi = r / n, ni = r % n;
        for (int64_t hh = 0; hh < h + hk; ++hh) {{
            const int is_q = hh < h;
            const int64_t head = is_q ? hh : hh - h;
            {t}* f = is_q ? qf + ((bi * h + head) * n + ni) * F
                          : kf + ((bi * hk + head) * n + ni) * F;
            {t}* fd = f + 8 * c;
            for (int64_t ch = 0; ch < c; ++ch) {{
                const {t}* m = qkv + (r * P * c + hh * c + ch) * 16;
{q_mv.replace("f[", "f[8 * ch + ")}
                if (dist) {{
                    const {t} t0 = m[14], t1 = m[11], t2 = m[12], t3 = m[13];
                    const {t} tt = t1 * t1 + t2 * t2 + t3 * t3;
                    {t}* d = fd + 5 * ch;
                    if (is_q) {{
                        d[0] = t0 * t0; d[1] = tt; d[2] = 2 * t0 * t1; d[3] = 2 * t0 * t2;
                        d[4] = 2 * t0 * t3;
                    }} else {{
                        d[0] = -tt; d[1] = -t0 * t0; d[2] = t0 * t1; d[3] = t0 * t2; d[4] = t0 * t3;
                    }}
                }}
            }}
            {t}* fs = f + (dist ? 13 : 8) * c;
            for (int64_t j = 0; j < sc; ++j) fs[j] = qs[r * P * sc + hh * sc + j];
        }}
        for (int64_t head = 0; head < hk; ++head) {{
            {t}* v = vv + ((bi * hk + head) * n + ni) * V;
            const {t}* m = qkv + (r * P * c + (h + hk + head) * c) * 16;
            for (int64_t j = 0; j < 16 * c; ++j) v[j] = m[j];
            for (int64_t j = 0; j < sc; ++j)
                v[16 * c + j] = qs[r * P * sc + (h + hk + head) * sc + j];
        }}
    }}
}}
// The gradients of qkv and qs (every element written) from those of qf, kf and vv.
void attn_features_bwd_{suf}(const {t}* restrict qkv, const {t}* restrict gqf,
        const {t}* restrict gkf, const {t}* restrict gvv, {t}* restrict gqkv, {t}* restrict gqs,
        int64_t b, int64_t n, int64_t h, int64_t hk, int64_t c, int64_t sc, int dist, int nt) {{
    const int64_t P = h + 2 * hk, F = (dist ? 13 : 8) * c + sc, V = 16 * c + sc;
    #pragma omp parallel for schedule(static) num_threads(nt) if(b * n >= {_PARALLEL_MIN_ROWS} / 4)
    for (int64_t r = 0; r < b * n; ++r) {{
        const int64_t bi = r / n, ni = r % n;
        for (int64_t hh = 0; hh < h + hk; ++hh) {{
            const int is_q = hh < h;
            const int64_t head = is_q ? hh : hh - h;
            const {t}* gf0 = is_q ? gqf + ((bi * h + head) * n + ni) * F
                                  : gkf + ((bi * hk + head) * n + ni) * F;
            for (int64_t ch = 0; ch < c; ++ch) {{
                const {t}* m = qkv + (r * P * c + hh * c + ch) * 16;
                {t}* gm = gqkv + (r * P * c + hh * c + ch) * 16;
                const {t}* gf = gf0 + 8 * ch;
                for (int k = 0; k < 16; ++k) gm[k] = 0;
{g_mv}
                if (dist) {{
                    const {t} t0 = m[14], t1 = m[11], t2 = m[12], t3 = m[13];
                    const {t}* g = gf0 + 8 * c + 5 * ch;
                    if (is_q) {{
                        gm[14] += 2 * t0 * g[0] + 2 * (t1 * g[2] + t2 * g[3] + t3 * g[4]);
                        gm[11] = 2 * t1 * g[1] + 2 * t0 * g[2];
                        gm[12] = 2 * t2 * g[1] + 2 * t0 * g[3];
                        gm[13] = 2 * t3 * g[1] + 2 * t0 * g[4];
                    }} else {{
                        gm[14] += -2 * t0 * g[1] + (t1 * g[2] + t2 * g[3] + t3 * g[4]);
                        gm[11] = -2 * t1 * g[0] + t0 * g[2];
                        gm[12] = -2 * t2 * g[0] + t0 * g[3];
                        gm[13] = -2 * t3 * g[0] + t0 * g[4];
                    }}
                }}
            }}
            const {t}* gs = gf0 + (dist ? 13 : 8) * c;
            if (gqs) for (int64_t j = 0; j < sc; ++j) gqs[r * P * sc + hh * sc + j] = gs[j];
        }}
        for (int64_t head = 0; head < hk; ++head) {{
            const {t}* gv = gvv + ((bi * hk + head) * n + ni) * V;
            {t}* gm = gqkv + (r * P * c + (h + hk + head) * c) * 16;
            for (int64_t j = 0; j < 16 * c; ++j) gm[j] = gv[j];
            if (gqs)
                for (int64_t j = 0; j < sc; ++j)
                    gqs[r * P * sc + (h + hk + head) * sc + j] = gv[16 * c + j];
        }}
    }}
}}
"""


def _pointwise_fns(t: str, suf: str) -> str:
    eu = set(tables.INNER_PRODUCT_INDICES)
    w = ", ".join("1" if k in eu else "0" for k in range(16))
    sqrt, exp = ("sqrtf", "expf") if t == "float" else ("sqrt", "exp")
    return f"""
static const {t} EUCLID_{suf}[16] = {{{w}}};
// Equivariant layer norm of m rows of c multivectors: sq[p] = mean over the channels of the
// squared Euclidean components (saved for the backward), y = x / sqrt(max(sq, eps)).
void norm_fwd_{suf}(const {t}* restrict x, {t}* restrict y, {t}* restrict sq, int64_t m,
        int64_t c, {t} eps, int nt) {{
    #pragma omp parallel for schedule(static) num_threads(nt) if(m * c >= {_PARALLEL_MIN_ROWS} * 4)
    for (int64_t p = 0; p < m; ++p) {{
        const {t}* xp = x + p * 16 * c;
        {t} acc[16] = {{0}};
        for (int64_t ch = 0; ch < c; ++ch)
            for (int k = 0; k < 16; ++k)
                acc[k] += EUCLID_{suf}[k] * xp[16 * ch + k] * xp[16 * ch + k];
        {t} total = 0;
        for (int k = 0; k < 16; ++k) total += acc[k];
        total /= ({t})c;
        sq[p] = total;
        const {t} r = 1 / {sqrt}(total > eps ? total : eps);
        for (int64_t j = 0; j < 16 * c; ++j) y[p * 16 * c + j] = xp[j] * r;
    }}
}}
// gx = r g - [sq >= eps] r^3 (sum g x) / c * euclid * x, r = 1 / sqrt(max(sq, eps))
void norm_bwd_{suf}(const {t}* restrict x, const {t}* restrict sq, const {t}* restrict g,
        {t}* restrict gx, int64_t m, int64_t c, {t} eps, int nt) {{
    #pragma omp parallel for schedule(static) num_threads(nt) if(m * c >= {_PARALLEL_MIN_ROWS} * 4)
    for (int64_t p = 0; p < m; ++p) {{
        const {t}* xp = x + p * 16 * c;
        const {t}* gp = g + p * 16 * c;
        {t} acc[16] = {{0}};
        for (int64_t j = 0; j < 16 * c; ++j) acc[j % 16] += gp[j] * xp[j];
        {t} dot = 0;
        for (int k = 0; k < 16; ++k) dot += acc[k];
        const {t} s = sq[p], r = 1 / {sqrt}(s > eps ? s : eps);
        const {t} coef = s >= eps ? r * r * r * dot / ({t})c : 0;
        for (int64_t ch = 0; ch < c; ++ch)
            for (int k = 0; k < 16; ++k)
                gx[p * 16 * c + 16 * ch + k] = r * gp[16 * ch + k]
                                             - coef * EUCLID_{suf}[k] * xp[16 * ch + k];
    }}
}}
// Gated GELU of n multivectors: y = x * sigmoid(a), a = C (x0 + 0.044715 x0^3)
void gelu_fwd_{suf}(const {t}* restrict x, {t}* restrict y, int64_t n, {t} cg, int nt) {{
    #pragma omp parallel for schedule(static) num_threads(nt) if(n >= {_PARALLEL_MIN_ROWS} * 4)
    for (int64_t p = 0; p < n; ++p) {{
        const {t} g = x[16 * p], a = cg * (g + ({t})0.044715 * g * g * g);
        const {t} sg = 1 / (1 + {exp}(-a));
        for (int k = 0; k < 16; ++k) y[16 * p + k] = x[16 * p + k] * sg;
    }}
}}
// gx = gy sigmoid(a), and on component 0 + (sum gy x) sigmoid'(a) da/dx0
void gelu_bwd_{suf}(const {t}* restrict x, const {t}* restrict gy, {t}* restrict gx, int64_t n,
        {t} cg, int nt) {{
    #pragma omp parallel for schedule(static) num_threads(nt) if(n >= {_PARALLEL_MIN_ROWS} * 4)
    for (int64_t p = 0; p < n; ++p) {{
        const {t} g = x[16 * p], a = cg * (g + ({t})0.044715 * g * g * g);
        const {t} sg = 1 / (1 + {exp}(-a));
        {t} dot = 0;
        for (int k = 0; k < 16; ++k) {{
            dot += gy[16 * p + k] * x[16 * p + k];
            gx[16 * p + k] = gy[16 * p + k] * sg;
        }}
        gx[16 * p] += dot * sg * (1 - sg) * cg * (1 + 3 * ({t})0.044715 * g * g);
    }}
}}
"""


@functools.cache
def source() -> str:
    """The whole C translation unit (both precisions)."""
    parts = ["#include <math.h>\n#include <stdint.h>\n#include <stdlib.h>\n"]
    for t, suf in (("float", "f32"), ("double", "f64")):
        for kind in PRODUCTS:
            parts.append(_product_fns(kind, t, suf))
        parts.append(_bilinear_fns(t, suf))
        parts.append(_linear_fns(t, suf))
        parts.append(_attention_fns(t, suf))
        parts.append(_pointwise_fns(t, suf))
    return "".join(parts)
