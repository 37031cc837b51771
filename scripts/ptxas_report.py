"""Registers and spills of our Triton kernels for a GPU target, compiled offline (no GPU needed).

Triton ships ptxas; this compiles a kernel of ``hpga_kernels`` at given constexprs for ``sm_90``
(H100/H200) and prints what ptxas reports: registers per thread, spill stores/loads and the stack
frame in bytes, plus Triton's shared-memory size. Spills are what made the fused attention
backward at 64-token tiles 23x slower than its forward on an H100 (see profiling/README.md).

    python scripts/ptxas_report.py attention --tile 64 64 --prec ieee,tf32
    python scripts/ptxas_report.py bilinear
    python scripts/ptxas_report.py block --prec tf32 --distance-aware   # fused P-GATr block
    python scripts/ptxas_report.py equi-linear --prec tf32   # folded GEMM and weight gradient
    python scripts/ptxas_report.py equi-linear --prec tf32 --ops --kernels-from /tmp/old/kernels
    python scripts/ptxas_report.py equi-linear --rule-configs  # only what the shape rule picks

``--kernels-from`` compiles another checkout's kernels (e.g. ``git worktree add /tmp/old REV``)
with this script's cases, so that two trees can be compared line by line; constexprs that tree's
kernels do not take are dropped and named (an older tree may predate a flag), and
``--constexpr NAME=VALUE`` gives the ones only that tree's kernels take (a flag since removed,
at the value that was its default). ``--ops`` adds the
PTX's counts of memory, barrier and tensor-core instructions by family, and ``sig``, a hash of
those instructions' full opcodes (access widths, cache and shape qualifiers) with their counts:
two builds with the same ``sig`` differ at most in arithmetic, addressing and control flow.

Each line: kernel, constexprs, num_warps, regs, spill stores / loads (bytes), stack, shared, the
widths of the asynchronous global-to-shared copies (4 B: one element per copy, e.g. a transposing
copy) and the most ``wgmma`` groups a wait leaves in flight (0: every dot waits for itself).
Pointers and sizes carry the runtime's divisible-by-16 hints (``--no-divisibility`` drops them).
Run with the interpreter off (``TRITON_INTERPRET`` unset); needs no CUDA device.
"""

from __future__ import annotations

import argparse
import collections
import hashlib
import importlib
import importlib.util
import os
import re
import subprocess
import sys
import tempfile

import triton
from triton.backends.compiler import GPUTarget
from triton.compiler import ASTSource

_REGS = re.compile(r"Used (\d+) registers")
_CP_ASYNC = re.compile(
    r"cp\.async\.c[ag]\.shared\.global[^\[]*\[[^\]]+\], \[[^\]]+\], (0x[0-9a-f]+)"
)
# (the loop's waits keep some groups in flight; the one before the epilogue drains to 0)
_WGMMA_WAIT = re.compile(r"warp_group_dot_wait .*pendings = (\d+)")
_FRAME = re.compile(r"(\d+) bytes stack frame, (\d+) bytes spill stores, (\d+) bytes spill loads")
# the instructions --ops counts, by PTX opcode prefix (ld.global.v4.b32 counts as ld.global)
_OPS = ("ld.global", "st.global", "ld.shared", "st.shared", "cp.async", "bar.sync",
        "wgmma.mma_async", "mma.sync", "atom", "red")
_OPCODE = re.compile(r"^\s*(?:@!?%p\d+\s+)?([a-z][a-z0-9_]*(?:\.[a-z0-9_:]+)*)", re.M)


def _jit(fn):
    while not isinstance(fn, triton.runtime.JITFunction):  # unwrap autotune / heuristics
        fn = fn.fn
    return fn


def _ptxas() -> str:
    base = os.path.join(os.path.dirname(triton.__file__), "backends", "nvidia", "bin")
    # the PTX ISA Triton emits may be newer than the Hopper ptxas understands
    for name in ("ptxas-blackwell", "ptxas"):
        path = os.path.join(base, name)
        if os.path.exists(path):
            return path
    raise SystemExit(f"no ptxas under {base}: this triton build has no NVIDIA backend")


def report(kernel, constexprs: dict, pointers: set[str], floats: set[str], num_warps: int,
           num_stages: int = 1, arch: int = 90, types: dict | None = None,
           divisible: bool = False) -> dict:  # fmt: skip
    """Compile ``kernel`` (JIT or autotuned) for ``sm_<arch>`` and return ptxas' resource use,
    plus what the pipeliner made of the loads: the byte widths of the asynchronous copies and the
    most ``wgmma`` groups a wait leaves in flight (0: each dot waits for itself).

    Arguments not in ``constexprs`` are fp32 pointers (``pointers``), fp32 scalars (``floats``)
    or int32; ``types`` overrides single arguments (e.g. ``{"tab_ptr": "*i32"}``).
    ``divisible`` marks every non-constexpr pointer and integer divisible by 16, as the runtime
    does for aligned tensors and sizes: without it no load is vectorised.
    """
    fn = _jit(kernel)
    unknown = set(constexprs) - set(fn.arg_names)
    if unknown:
        raise ValueError(f"{fn.__name__} has no arguments {sorted(unknown)}")
    sig = {}
    for n in fn.arg_names:
        if n in constexprs:
            sig[n] = "constexpr"
        elif n in pointers:
            sig[n] = "*fp32"
        elif n in floats:
            sig[n] = "fp32"
        else:
            sig[n] = "i32"
        sig[n] = (types or {}).get(n, sig[n])
    consts = {(fn.arg_names.index(k),): v for k, v in constexprs.items()}
    attrs = None
    if divisible:
        attrs = {(i,): [["tt.divisibility", 16]] for i, n in enumerate(fn.arg_names)
                 if sig[n] != "constexpr" and n not in floats}  # fmt: skip
    src = ASTSource(fn, signature=sig, constexprs=consts, attrs=attrs)
    k = triton.compile(
        src,
        target=GPUTarget("cuda", arch, 32),
        options={"num_warps": num_warps, "num_stages": num_stages},
    )
    with tempfile.TemporaryDirectory() as d:
        ptx = os.path.join(d, "k.ptx")
        with open(ptx, "w") as f:
            f.write(k.asm["ptx"])
        arch_flag = f"-arch=sm_{arch}a" if arch >= 90 else f"-arch=sm_{arch}"
        out = subprocess.run(
            [_ptxas(), arch_flag, "-v", ptx, "-o", os.devnull], capture_output=True, text=True
        )
    text = out.stderr + out.stdout
    m, f = _REGS.search(text), _FRAME.search(text)
    if m is None or f is None:
        raise RuntimeError(f"ptxas gave no resource lines:\n{text[-600:]}")
    regs = int(m.group(1))
    stack, st, ld = map(int, f.groups())
    copies = sorted({int(w, 16) for w in _CP_ASYNC.findall(k.asm["ptx"])})
    waits = [int(w) for w in _WGMMA_WAIT.findall(k.asm["ttgir"])]
    return {"regs": regs, "stack": stack, "spill_st": st, "spill_ld": ld,
            "shared": k.metadata.shared, "async_copy_bytes": copies,
            "wgmma_pending": max(waits) if waits else None,
            "ops": op_counts(k.asm["ptx"]), "ops_sig": op_signature(k.asm["ptx"])}  # fmt: skip


def _counted(ptx: str) -> list[tuple[str, str]]:
    """(family, full opcode) of every `_OPS` instruction in the PTX, predicated ones included."""
    found = []
    for opcode in _OPCODE.findall(ptx):
        for op in _OPS:
            if opcode == op or opcode.startswith(op + "."):
                found.append((op, opcode))
                break
    return found


def op_counts(ptx: str) -> dict[str, int]:
    """How many instructions of each `_OPS` family the PTX holds."""
    counts = dict.fromkeys(_OPS, 0)
    for op, _ in _counted(ptx):
        counts[op] += 1
    return counts


def op_signature(ptx: str) -> str:
    """A short hash of the `_OPS` instructions' full opcodes and how often each occurs."""
    full = sorted(collections.Counter(opcode for _, opcode in _counted(ptx)).items())
    return hashlib.sha1(repr(full).encode()).hexdigest()[:10]


def use_kernels_from(path: str) -> None:
    """Make ``import hpga_kernels`` load the package in ``path`` (another checkout's
    ``kernels/`` folder) instead of the installed one."""
    init = os.path.join(path, "__init__.py")
    if not os.path.isfile(init):
        raise SystemExit(f"--kernels-from {path!r}: no __init__.py there (want a kernels/ folder)")
    spec = importlib.util.spec_from_file_location("hpga_kernels", init,
                                                  submodule_search_locations=[path])  # fmt: skip
    mod = importlib.util.module_from_spec(spec)
    sys.modules["hpga_kernels"] = mod
    spec.loader.exec_module(mod)
    print(f"kernels from {os.path.dirname(os.path.abspath(mod.__file__))}", file=sys.stderr)


def _attention(a) -> list[tuple]:
    att = importlib.import_module("hpga_kernels.attention")
    ptrs = set("Q K V QS KS VS O OS DO DOS LSE P DS DQ DK DV DQS DKS DVS".split())
    br, bm = a.tile
    cases = []
    for prec in a.prec.split(","):
        for cfg in att._configs() if a.all_configs else [att._configs()[0]]:
            base = dict(DA=a.distance_aware, CAUSAL=False, HAS_S=1, HAS_VS=1,
                        SINGLE_KV=not a.multi_kv,
                        BLOCK_R=br, BLOCK_M=bm, S_PAD=16, SV_PAD=16, DOT_PREC=prec,
                        **cfg.kwargs)  # fmt: skip
            kern = [("fwd", att._attn_fwd_kernel, {}),
                    ("bwd-fused", att._attn_bwd_kernel, {"FUSED": True}),
                    ("bwd-split-A", att._attn_bwd_kernel, {"FUSED": False}),
                    ("bwd-split-dkdv", att._attn_bwd_dkdv_kernel, {}),
                    ("bwd-split-dq", att._attn_bwd_dq_kernel, {})]  # fmt: skip
            for name, k, extra in kern:
                names = set(_jit(k).arg_names)
                c = {key: v for key, v in {**base, **extra}.items() if key in names}
                cases.append((name, k, c, ptrs, {"qk_scale", "scale"}, cfg.num_warps, 1))
    return cases


def _bilinear(a) -> list[tuple]:
    gb = importlib.import_module("hpga_kernels.geometric_bilinear")
    ptrs = set("x_ptr s_ptr w_ptr b_ptr r_ptr o_ptr z_ptr at_ptr".split())
    cases = []
    for prec in a.prec.split(","):
        for cfg in gb._GEMM_CONFIGS:
            # W read through its Wᵀ (N, K) storage (swk = 1), as the layer passes it; "-at": also
            # storing [x | s]ᵀ for the weight gradient (a training forward)
            c = dict(HAS_S=True, HAS_BIAS=True, SAVE_Z=True, WRITE_AT=False, PRECISION=prec,
                     DOT_F32=False, I64=False, swk=1, **cfg.kwargs)  # fmt: skip
            for name, extra in (("fused-fwd", {}), ("fused-fwd-at", {"WRITE_AT": True})):
                cases.append((name, gb._fused_fwd_kernel, {**c, **extra}, ptrs, set(),
                              cfg.num_warps, cfg.num_stages))  # fmt: skip
    return cases


def _block(a) -> list[tuple]:
    """The fused P-GATr block kernels at hPGA-DP's block (16 tokens, 16 mv / 32 scalar channels,
    4 heads; ``--multi-kv``: one kv head; ``--distance-aware``)."""
    pb = importlib.import_module("hpga_kernels.pgatr_block")
    sh = pb.BlockShape(16, 16, 32, 4, 1 if a.multi_kv else 4, 4, 8)
    floats = {"eps", "s_eps", "scale"}
    cases = []
    for prec in a.prec.split(","):
        for name, k, bwd in (("block-fwd", pb._block_fwd_kernel, False),
                             ("block-bwd", pb._block_bwd_kernel, True)):  # fmt: skip
            c = dict(pb._kernel_kwargs(sh, a.distance_aware, False, prec, bwd))
            warps = c.pop("num_warps")
            ptrs = {n for n in _jit(k).arg_names if n not in c and n not in floats and n != "N"}
            cases.append((name, k, c, ptrs, floats, warps, 1))
    return cases


def rule_configs(configs: list, grid_keys: tuple[str, ...]) -> list:
    """The configs `hpga_kernels.equi_linear.rule_config` can pick: it compares configs by
    their grids and output tiles only, both set by ``grid_keys``, and takes the earlier config
    on ties, so a config whose ``grid_keys`` values repeat an earlier one's is never picked."""
    seen, picked = set(), []
    for c in configs:
        key = tuple(c.kwargs[k] for k in grid_keys)
        if key not in seen:
            seen.add(key)
            picked.append(c)
    return picked


def _equi_linear(a) -> list[tuple]:
    el = importlib.import_module("hpga_kernels.equi_linear")
    wg_ptrs = set("a1_ptr a2_ptr g1_ptr g2_ptr part_ptr".split())
    mm_ptrs = set("a1_ptr a2_ptr b_ptr c1_ptr c2_ptr bias1_ptr bias2_ptr r1_ptr r2_ptr "
                  "at_ptr".split())
    wg_configs, mm_configs = el._WG_CONFIGS, el._MM_CONFIGS
    if a.rule_configs:
        wg_configs = rule_configs(wg_configs, ("BLOCK_K", "BLOCK_N"))
        mm_configs = rule_configs(mm_configs, ("BLOCK_M", "BLOCK_N"))
    cases = []
    for prec in a.prec.split(","):
        for cfg in wg_configs:
            # "wgrad": both operands as the GEMMs store them transposed (rows contiguous, one
            # source each); "wgrad-gy": the upstream gradients row-major, as the backward passes
            # them when no input gradient is wanted (the runtime specialises the unit strides)
            base = dict(PRECISION=prec, DOT_F32=False, stride_a1m=1, **cfg.kwargs)
            for name, c in (("wgrad", {**base, "HAS_A2": False, "HAS_G2": False,
                                       "stride_g1m": 1}),
                            ("wgrad-gy", {**base, "HAS_A2": False, "HAS_G2": True,
                                          "stride_g1n": 1, "stride_g2n": 1})):  # fmt: skip
                cases.append((name, el._wgrad_kernel, c, wg_ptrs, set(), cfg.num_warps,
                              cfg.num_stages))  # fmt: skip
        for cfg in mm_configs:
            # B read with the reduction dimension contiguous (stride_bk = 1): the forward reads
            # the fold's Wᵀ copy, the input gradient W itself; "-at": also storing the A operand
            # transposed for the weight gradient (training)
            base = dict(HAS_A2=True, HAS_C2=True, HAS_BIAS1=True, BIAS1_EVERY=16, HAS_BIAS2=True,
                        HAS_R1=False, HAS_R2=False, WRITE_AT=False, PRECISION=prec,
                        DOT_F32=False, stride_a1k=1, stride_a2k=1, stride_bk=1, stride_c1n=1,
                        stride_c2n=1, **cfg.kwargs)  # fmt: skip
            for name, c in (("mm", base), ("mm-at", {**base, "WRITE_AT": True})):
                cases.append((name, el._mm_kernel, c, mm_ptrs, set(), cfg.num_warps,
                              cfg.num_stages))  # fmt: skip
    return cases


def _constexpr(text: str) -> tuple[str, object]:
    """``NAME=VALUE`` of ``--constexpr``: VALUE an int, True / False, or a string."""
    name, sep, value = text.partition("=")
    if not sep or not name:
        raise argparse.ArgumentTypeError(f"want NAME=VALUE, got {text!r}")
    if value in ("True", "False"):
        return name, value == "True"
    try:
        return name, int(value)
    except ValueError:
        return name, value


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("kernel", choices=("attention", "bilinear", "block", "equi-linear"))
    ap.add_argument("--tile", type=int, nargs=2, default=(64, 64), metavar=("ROWS", "KEYS"),
                    help="attention BLOCK_R BLOCK_M (64 64: the P-GATr denoiser)")  # fmt: skip
    ap.add_argument("--prec", default="ieee,tf32", help="fp32 dot precisions, comma-separated")
    ap.add_argument("--all-configs", action="store_true", help="every autotune config")
    ap.add_argument("--rule-configs", action="store_true",
                    help="equi-linear: only the configs the HPGA_AUTOTUNE=0 shape rule can pick")
    ap.add_argument("--distance-aware", action="store_true")
    ap.add_argument("--multi-kv", action="store_true",
                    help="attention: the path with several key blocks (SINGLE_KV=False)")
    ap.add_argument("--arch", type=int, default=90)
    ap.add_argument("--no-divisibility", action="store_true",
                    help="compile without the runtime's divisible-by-16 hints (no vector loads)")
    ap.add_argument("--ops", action="store_true",
                    help="also count the PTX's memory, barrier and tensor-core instructions")
    ap.add_argument("--kernels-from", metavar="DIR",
                    help="compile the kernels/ folder of another checkout (to compare trees)")
    ap.add_argument("--constexpr", type=_constexpr, action="append", default=[],
                    metavar="NAME=VALUE",
                    help="extra constexpr for every kernel that takes it (repeatable)")
    a = ap.parse_args(argv)
    if os.environ.get("TRITON_INTERPRET") == "1":
        raise SystemExit("unset TRITON_INTERPRET: this compiles for a GPU target")
    if a.kernels_from:
        use_kernels_from(a.kernels_from)
    cases = {"attention": _attention, "bilinear": _bilinear, "block": _block,
             "equi-linear": _equi_linear}[a.kernel](a)  # fmt: skip
    for name, k, c, ptrs, floats, warps, stages, *types in cases:
        takes = set(_jit(k).arg_names)
        c = {**c, **{key: v for key, v in a.constexpr if key in takes}}
        dropped = ""
        if a.kernels_from:
            dropped = ",".join(sorted(key for key in c if key not in takes))
            c = {key: v for key, v in c.items() if key in takes}
        r = report(k, c, ptrs, floats, warps, stages, a.arch, *types,
                   divisible=not a.no_divisibility)  # fmt: skip
        shown = {key: v for key, v in c.items() if key.startswith("BLOCK") or key == "DOT_PREC"}
        shown.update({key: v for key, v in c.items() if key in ("PRECISION", "PREC")})
        print(f"{name:15s} {shown} warps={warps} regs={r['regs']} "
              f"spill={r['spill_st']}/{r['spill_ld']} B stack={r['stack']} B "
              f"shared={r['shared']} B "
              f"async_copy={','.join(map(str, r['async_copy_bytes'])) or '-'} B "
              f"wgmma_pending={'-' if r['wgmma_pending'] is None else r['wgmma_pending']}"
              + (" ops=" + ",".join(f"{op}:{n}" for op, n in r["ops"].items() if n)
                 + f" sig={r['ops_sig']}" if a.ops else "")
              + (f" dropped={dropped}" if dropped else ""),
              flush=True)  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
