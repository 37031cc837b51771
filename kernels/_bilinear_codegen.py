"""Generator of ``_bilinear_generated.py``: unrolled Triton helpers of the PGA bilinear products.

Every bilinear product of G(3,0,1) used by the kernels is ``z[o] = Σ sign · x[j] · y[k]`` over a
sparse term list derived in ``hpga_fast.pga.tables`` (never typed in by hand):

- ``gp``:    ``product_terms("gp")``, 192 terms
- ``outer``: ``product_terms("outer")``, 81 terms
- ``join``:  ``join_terms()``, 81 terms (the unscaled regressive product; kernels apply the
  reference scale)

For each product the generator writes three ``@triton.jit`` functions on 16 + 16 scalars/tensors:
``<name>_fwd(x.., y..) -> z..``, ``<name>_bwd_x(y.., g..) -> gx..`` with
``gx[j] = Σ sign · g[o] · y[k]`` and ``<name>_bwd_y(x.., g..) -> gy..`` with
``gy[k] = Σ sign · g[o] · x[j]``. It also writes the row load/store helpers (``load16`` /
``store16``: a coalesced ``[B, 16]`` tile load split into 16 column vectors by a reshape/split tree,
or 16 strided loads, picked by a constexpr) and ``split32`` for the fused GEMM epilogue.

The generated module is committed; ``tests/kernels/test_geometric_product.py`` checks that
regenerating reproduces it byte for byte. Regenerate with
``python -m hpga_kernels._bilinear_codegen`` (or ``python kernels/_bilinear_codegen.py``) after
changing the tables or this generator.
"""

from __future__ import annotations

import pathlib
import sys

N = 16
TARGET = pathlib.Path(__file__).with_name("_bilinear_generated.py")
_INDENT = "    "


def _products() -> dict[str, tuple[tuple[int, int, int, int], ...]]:
    from hpga_fast.pga import tables

    return {
        "gp": tables.product_terms("gp"),
        "outer": tables.product_terms("outer"),
        "join": tables.join_terms(),
    }


def _names(prefix: str, n: int = N) -> list[str]:
    return [f"{prefix}{i}" for i in range(n)]


def _wrap_call(head: str, items: list[str], tail: str, indent: str) -> list[str]:
    """``head(items...)tail`` wrapped at 100 columns, one continuation level deeper."""
    one = f"{indent}{head}{', '.join(items)}{tail}"
    if len(one) <= 100:
        return [one]
    lines = [f"{indent}{head}"]
    inner = indent + _INDENT
    cur = ""
    for it in items:
        piece = f"{it},"
        if cur and len(inner) + len(cur) + 1 + len(piece) > 100:
            lines.append(inner + cur)
            cur = piece
        else:
            cur = f"{cur} {piece}" if cur else piece
    if cur:
        lines.append(inner + cur)
    lines.append(f"{indent}{tail}")
    return lines


def _sum_expr(name: str, terms: list[tuple[int, str, str]], zero_like: str) -> list[str]:
    """``name = ±a*b ± c*d ...`` wrapped in parentheses when long; terms are (sign, a, b)."""
    if not terms:
        return [f"{_INDENT}{name} = {zero_like} * 0.0"]
    pieces = []
    for n, (sign, a, b) in enumerate(terms):
        prod = f"{a} * {b}"
        if n == 0:
            pieces.append(prod if sign > 0 else f"-{prod}")
        else:
            pieces.append(f"+ {prod}" if sign > 0 else f"- {prod}")
    one = f"{_INDENT}{name} = {' '.join(pieces)}"
    if len(one) <= 100:
        return [one]
    lines = [f"{_INDENT}{name} = ("]
    inner = _INDENT * 2
    cur = ""
    for p in pieces:
        if cur and len(inner) + len(cur) + 1 + len(p) > 100:
            lines.append(inner + cur)
            cur = p
        else:
            cur = f"{cur} {p}" if cur else p
    lines.append(inner + cur)
    lines.append(f"{_INDENT})")
    return lines


def _product_functions(name: str, terms) -> list[str]:
    xs, ys, gs, zs = _names("x"), _names("y"), _names("g"), _names("z")
    out: list[str] = []

    # forward: z[o] = Σ s x[j] y[k]
    out += ["", "", "@triton.jit"]
    out += _wrap_call(f"def {name}_fwd(", xs + ys, "):", "")
    out.append(f'{_INDENT}"""{name}: z[o] = Σ s·x[j]·y[k] over {len(terms)} terms."""')
    for o in range(N):
        tl_ = [(s, f"x{j}", f"y{k}") for (oo, j, k, s) in terms if oo == o]
        out += _sum_expr(f"z{o}", tl_, "x0")
    out += _wrap_call("return (", zs, ")", _INDENT)

    # backward wrt x: gx[j] = Σ s g[o] y[k]
    out += ["", "", "@triton.jit"]
    out += _wrap_call(f"def {name}_bwd_x(", ys + gs, "):", "")
    out.append(f'{_INDENT}"""d{name}/dx contracted with g: gx[j] = Σ s·g[o]·y[k]."""')
    for j in range(N):
        tl_ = [(s, f"g{o}", f"y{k}") for (o, jj, k, s) in terms if jj == j]
        out += _sum_expr(f"z{j}", tl_, "g0")
    out += _wrap_call("return (", zs, ")", _INDENT)

    # backward wrt y: gy[k] = Σ s g[o] x[j]
    out += ["", "", "@triton.jit"]
    out += _wrap_call(f"def {name}_bwd_y(", xs + gs, "):", "")
    out.append(f'{_INDENT}"""d{name}/dy contracted with g: gy[k] = Σ s·g[o]·x[j]."""')
    for k in range(N):
        tl_ = [(s, f"g{o}", f"x{j}") for (o, j, kk, s) in terms if kk == k]
        out += _sum_expr(f"z{k}", tl_, "g0")
    out += _wrap_call("return (", zs, ")", _INDENT)
    return out


def _split_tree(n: int) -> tuple[list[str], list[str]]:
    """Lines splitting ``t`` ([B, n]) into n column vectors ``c0..c{n-1}`` ([B]).

    ``reshape([B, m]) -> [B, m/2, 2]`` then ``tl.split`` gives the even and odd columns; recursing
    halves the count until single columns remain. Returns (lines, names in component order).
    """
    lines: list[str] = []
    # Each work item: (var name, list of component indices it holds in column order)
    level = [("t", list(range(n)))]
    counter = 0
    while len(level[0][1]) > 1:
        nxt = []
        for var, comps in level:
            m = len(comps)
            a, b = f"s{counter}", f"s{counter + 1}"
            counter += 2
            if m > 2:
                lines.append(f"{_INDENT}{a}, {b} = tl.split(tl.reshape({var}, (B, {m // 2}, 2)))")
            else:
                lines.append(f"{_INDENT}{a}, {b} = tl.split({var})")
            nxt += [(a, comps[0::2]), (b, comps[1::2])]
        level = nxt
    by_comp = {comps[0]: var for var, comps in level}
    return lines, [by_comp[i] for i in range(n)]


def _join_tree(n: int, src: list[str]) -> list[str]:
    """Lines joining column vectors ``src`` (component order, [B] each) into ``t`` ([B, n])."""
    lines: list[str] = []
    # Build the same tree as the split, bottom-up: a node holding comps C joins the nodes holding
    # C[0::2] and C[1::2].
    counter = 0

    def build(comps: list[int]) -> str:
        nonlocal counter
        if len(comps) == 1:
            return src[comps[0]]
        a = build(comps[0::2])
        b = build(comps[1::2])
        var = f"j{counter}"
        counter += 1
        m = len(comps)
        if m > 2:
            lines.append(f"{_INDENT}{var} = tl.reshape(tl.join({a}, {b}), (B, {m}))")
        else:
            lines.append(f"{_INDENT}{var} = tl.join({a}, {b})")
        return var

    root = build(list(range(n)))
    lines.append(f"{_INDENT}t = {root}")
    return lines


def _io_functions() -> list[str]:
    cs = _names("c")
    out: list[str] = []
    split_lines, split_names = _split_tree(16)

    out += ["", "", "@triton.jit", "def split16(t, B: tl.constexpr):"]
    out.append(f'{_INDENT}"""[B, 16] tile -> its 16 columns ([B] each), in component order."""')
    out += split_lines
    out += _wrap_call("return (", split_names, ")", _INDENT)

    lines32, names32 = _split_tree(32)
    out += ["", "", "@triton.jit", "def split32(t, B: tl.constexpr):"]
    out.append(f'{_INDENT}"""[B, 32] tile -> its 32 columns ([B] each), in column order."""')
    out += lines32
    out += _wrap_call("return (", names32, ")", _INDENT)

    out += ["", "", "@triton.jit"]
    out += _wrap_call("def join16(", cs + ["B: tl.constexpr"], "):", "")
    out.append(f'{_INDENT}"""16 column vectors ([B] each) -> the [B, 16] tile."""')
    out += _join_tree(16, cs)
    out.append(f"{_INDENT}return t")

    # load16: rows is a [B] int tensor of row indices, mask its validity.
    out += ["", "", "@triton.jit"]
    out.append(
        "def load16(ptr, rows, mask, stride_r, stride_c, B: tl.constexpr, TILE: tl.constexpr):"
    )
    out.append(
        f'{_INDENT}"""Load 16 components of each of B rows as fp32 column vectors ([B] each).'
    )
    out.append("")
    out.append(f"{_INDENT}TILE: one coalesced [B, 16] load split in registers (vector loads);")
    out.append(f"{_INDENT}else 16 strided loads of one component each (L1 merges the lines).")
    out.append(f'{_INDENT}"""')
    out.append(f"{_INDENT}if TILE:")
    out.append(f"{_INDENT * 2}cols = tl.arange(0, 16)")
    out.append(
        f"{_INDENT * 2}offs = rows[:, None] * stride_r + cols[None, :] * stride_c"
    )
    out.append(
        f"{_INDENT * 2}t = tl.load(ptr + offs, mask=mask[:, None], other=0.0).to(tl.float32)"
    )
    out += _wrap_call("(", cs, ") = split16(t, B)", _INDENT * 2)
    out.append(f"{_INDENT}else:")
    out.append(f"{_INDENT * 2}base = ptr + rows * stride_r")
    for i in range(16):
        off = "base" if i == 0 else f"base + {i} * stride_c"
        out.append(f"{_INDENT * 2}c{i} = tl.load({off}, mask=mask, other=0.0).to(tl.float32)")
    out += _wrap_call("return (", cs, ")", _INDENT)

    out += ["", "", "@triton.jit"]
    out += _wrap_call(
        "def store16(",
        ["ptr", "rows", "mask", "stride_r", "stride_c"] + cs
        + ["B: tl.constexpr", "TILE: tl.constexpr"],
        "):",
        "",
    )
    out.append(f'{_INDENT}"""Store 16 column vectors ([B] each) as B rows in ptr\'s dtype."""')
    out.append(f"{_INDENT}dt = ptr.dtype.element_ty")
    out.append(f"{_INDENT}if TILE:")
    out.append(f"{_INDENT * 2}cols = tl.arange(0, 16)")
    out.append(
        f"{_INDENT * 2}offs = rows[:, None] * stride_r + cols[None, :] * stride_c"
    )
    out += _wrap_call("t = join16(", cs + ["B"], ")", _INDENT * 2)
    out.append(f"{_INDENT * 2}tl.store(ptr + offs, t.to(dt), mask=mask[:, None])")
    out.append(f"{_INDENT}else:")
    out.append(f"{_INDENT * 2}base = ptr + rows * stride_r")
    for i in range(16):
        off = "base" if i == 0 else f"base + {i} * stride_c"
        out.append(f"{_INDENT * 2}tl.store({off}, c{i}.to(dt), mask=mask)")
    return out


def generate() -> str:
    """The full text of ``_bilinear_generated.py``."""
    prods = _products()
    counts = ", ".join(f"{k} {len(v)} terms" for k, v in prods.items())
    lines = [
        '"""GENERATED by kernels/_bilinear_codegen.py from hpga_fast.pga.tables -- do not edit.',
        "",
        f"Unrolled Triton helpers of the PGA bilinear products ({counts})",
        "and the row load/store helpers.",
        "Regenerate: ``python -m hpga_kernels._bilinear_codegen``.",
        '"""',
        "",
        "import triton",
        "import triton.language as tl",
    ]
    for name, terms in prods.items():
        lines += _product_functions(name, terms)
    lines += _io_functions()
    return "\n".join(lines) + "\n"


def write(path: pathlib.Path = TARGET) -> bool:
    """Write the generated module; returns True when the file changed."""
    text = generate()
    if path.exists() and path.read_text() == text:
        return False
    path.write_text(text)
    return True


if __name__ == "__main__":
    # Run as a script from a source checkout: make ``hpga_fast`` importable.
    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
    changed = write()
    print(f"{TARGET}: {'written' if changed else 'up to date'}")
    sys.exit(0)
