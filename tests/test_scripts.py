"""Helpers of the diagnostic scripts under scripts/ that run without a GPU."""

import importlib.util
import json
import math
import os
import pathlib
import shutil
import subprocess

import pytest
import torch

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _load(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "scripts" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _ptxas_report(*args: str, timeout: int = 900) -> subprocess.CompletedProcess:
    """Run scripts/ptxas_report.py with the interpreter off (it compiles for sm_90 offline)."""
    env = {k: v for k, v in os.environ.items() if k != "TRITON_INTERPRET"}
    env["TRITON_DEFAULT_FP_FUSION"] = "1"
    return subprocess.run(
        ["python", str(ROOT / "scripts" / "ptxas_report.py"), *args],
        capture_output=True, text=True, env=env, cwd=ROOT, timeout=timeout,
    )  # fmt: skip


def test_open_loop_chunk_errors_count_only_the_executed_steps():
    fit = _load("open_loop_fit")
    b, hp = 3, 16
    demo = {
        "action_pos": torch.randn(b, hp, 3),
        "action_grip": torch.randn(b, hp, 1),
        "action_quat": torch.nn.functional.normalize(torch.randn(b, hp, 4), dim=-1),
    }
    out = {k: v.clone() for k, v in demo.items()}
    out["start"], out["end"] = 1, 9
    zero = fit.chunk_errors(out, demo)
    assert all(abs(v) < 1e-5 for v in zero.values()), zero
    # shift positions by 2 cm and flip gripper by 0.5 inside the slice; rotate 90° about z
    out["action_pos"][:, 1:9] += torch.tensor([0.02, 0.0, 0.0])
    out["action_grip"][:, 1:9] += 0.5
    out["action_pos"][:, 9:] += 10.0  # outside the executed slice: must not count
    half = math.sqrt(0.5)
    rot = torch.tensor([0.0, 0.0, half, half])  # xyzw, 90° about z
    x, y, z, w = demo["action_quat"].unbind(-1)
    rx, ry, rz, rw = rot
    out["action_quat"] = -torch.stack([  # the sign flip is the same rotation
        rw * x + rx * w + ry * z - rz * y,
        rw * y - rx * z + ry * w + rz * x,
        rw * z + rx * y - ry * x + rz * w,
        rw * w - rx * x - ry * y - rz * z,
    ], dim=-1)  # fmt: skip
    err = fit.chunk_errors(out, demo)
    assert abs(err["action_pos"] - 0.02) < 1e-5
    assert abs(err["action_grip"] - 0.5) < 1e-5
    assert abs(err["rot_deg"] - 90.0) < 1e-2


def test_ptxas_report_parses_register_and_spill_counts():
    """scripts/ptxas_report.py compiles for sm_90 with Triton's own ptxas (no GPU needed)."""
    res = _ptxas_report("attention", "--tile", "16", "16", "--prec", "tf32", timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    lines = [ln for ln in res.stdout.splitlines() if "regs=" in ln]
    names = [ln.split()[0] for ln in lines]
    assert names == ["fwd", "bwd-fused", "bwd-split-A", "bwd-split-dkdv", "bwd-split-dq"]
    for ln in lines:
        fields = dict(f.split("=", 1) for f in ln.split() if "=" in f and "{" not in f)
        assert 0 < int(fields["regs"]) <= 255, ln
        st, ld = fields["spill"].split("/")
        assert int(st) >= 0 and int(ld) >= 0 and int(fields["shared"]) > 0, ln


def test_ptx_op_counts_count_predicated_instructions_and_skip_the_rest():
    """`op_counts` (``--ops``) counts by opcode prefix; params, labels, comments and other
    opcodes (ld.param, ldmatrix, mov) do not count."""
    ptx = """
    .param .u64 .ptr .global .align 1 k_param_0,
    ld.param.u64 %rd1, [k_param_0];
$L__BB0_1:
    @%p1 ld.global.v4.b32 { %r1, %r2, %r3, %r4 }, [ %rd2 + 0 ];
    @!%p2 ld.global.b32 { %r5 }, [ %rd3 + 0 ];
    ld.shared.v2.f32 {%f1, %f2}, [%r6];
    ldmatrix.sync.aligned.m8n8.x4.shared.b16 {%r7, %r8, %r9, %r10}, [%r11];
    st.shared.b32 [%r12], %r13;   // st.global in a comment
    st.global.v4.b32 [%rd4], {%r1, %r2, %r3, %r4};
    cp.async.cg.shared.global [ %r14 + 0 ], [ %rd5 + 0 ], 0x10, %r15;
    bar.sync 0;
    wgmma.mma_async.sync.aligned.m64n64k8.f32.tf32.tf32 {%f3}, %rd6, %rd7, p, 1, 1;
    mov.u32 %r16, %r17;
    red.global.add.f32 [%rd8], %f4;
"""
    pr = _load("ptxas_report")
    counts = pr.op_counts(ptx)
    assert counts == {"ld.global": 2, "st.global": 1, "ld.shared": 1, "st.shared": 1,
                      "cp.async": 1, "bar.sync": 1, "wgmma.mma_async": 1, "mma.sync": 0,
                      "atom": 0, "red": 1}, counts  # fmt: skip
    # the signature sees an access width the family counts do not, and nothing uncounted
    sig = pr.op_signature(ptx)
    narrower = ptx.replace("st.global.v4.b32", "st.global.v2.b32")
    assert pr.op_counts(narrower) == counts and pr.op_signature(narrower) != sig
    assert pr.op_signature(ptx.replace("mov.u32", "add.s32")) == sig
    assert pr.op_signature(ptx.replace("bar.sync 0;", "")) != sig


def test_ptxas_report_kernels_from_another_tree(tmp_path):
    """``--kernels-from`` compiles the kernels/ folder it is given (here a copy of ours: the same
    lines must come out, ``ops=`` included), and a folder without a package is refused."""
    copy = tmp_path / "other" / "kernels"
    shutil.copytree(ROOT / "kernels", copy, ignore=shutil.ignore_patterns("__pycache__"))
    cmd = ("attention", "--tile", "16", "16", "--prec", "tf32", "--ops")
    runs = [_ptxas_report(*cmd, *extra) for extra in ((), ("--kernels-from", str(copy)))]
    for res in runs:
        assert res.returncode == 0, res.stderr[-2000:]
    assert f"kernels from {copy}" in runs[1].stderr, runs[1].stderr[-2000:]
    assert "kernels from" not in runs[0].stderr
    ours, theirs = (sorted(ln for ln in r.stdout.splitlines() if "regs=" in ln) for r in runs)
    assert len(ours) == 5 and ours == theirs, (ours, theirs)
    assert all(" ops=" in ln and "ld.global:" in ln for ln in ours), ours
    bad = _ptxas_report(*cmd, "--kernels-from", str(tmp_path))
    assert bad.returncode != 0 and "no __init__.py" in bad.stderr and str(tmp_path) in bad.stderr


@pytest.mark.parametrize(
    "args",
    [
        ["attention", "--tile", "16", "16", "--prec", "tf32", "--multi-kv"],
        ["blade", "--prec", "tf32"],
        ["bilinear", "--prec", "tf32"],
    ],
    ids=["attention-multi-kv", "blade", "bilinear"],
)
def test_kernels_compile_for_sm90(args):
    """Compiled for the GPU, not only interpreted: on an H100 the several-key-block attention
    backward failed to compile (a loop-carried offset changed shape), which the interpreter
    cannot see; every kernel here must compile for sm_90 without that."""
    res = _ptxas_report(*args)
    assert res.returncode == 0, res.stderr[-2000:]
    lines = [ln for ln in res.stdout.splitlines() if "regs=" in ln]
    blade = importlib.import_module("hpga_kernels.equi_linear_blade")
    gb = importlib.import_module("hpga_kernels.geometric_bilinear")
    want = {"attention": 5, "blade": len(blade._MM_CONFIGS) + len(blade._WG_CONFIGS),
            # W as folded, the Wᵀ copy, the Wᵀ copy while also storing [x | s]ᵀ in a loop of
            # its own, by the first channel block, shared out (without and with the prefetch),
            # or by side programs
            "bilinear": 6 * len(gb._GEMM_CONFIGS)}[args[0]]  # fmt: skip
    assert len(lines) == want, res.stdout
    if args[0] == "bilinear":  # the Wᵀ copy gives the B operand 16-byte copies only
        assert all("async_copy=16 " in ln for ln in lines if ln.startswith("fused-fwd-wt")), lines
        _assert_split_copy_keeps_pipeline(lines, "fused-fwd-wt")


def _shared(line: str) -> int:
    return int(line.split("shared=")[1].split()[0])


def _spill(line: str) -> int:
    st, ld = line.split(" spill=")[1].split()[0].split("/")
    return int(st) + int(ld)


def _assert_split_copy_keeps_pipeline(lines: list[str], base: str) -> None:
    """Per config, in compile order: ``base-at-split``, ``base-at-spread``, ``base-at-side`` and
    ``base-at-spread-pf`` (the transposed copy in a loop of its own, by the first column block,
    shared out over all, by side programs, or shared out with the next tile's loads in flight)
    keep exactly the shared memory of ``base``, the GEMM without the copy; the prefetch spills
    no more than the copy without it (the 128 × 256 GEMM spills, copy or not).
    (Stored from inside the GEMM's loop instead, the A tiles left the pipelined buffers and the
    shared memory shrank at every pipelined config; on an H200 that GEMM was the slower one,
    profiling/README.md.)"""
    variants = ("-at-split", "-at-spread", "-at-side", "-at-spread-pf")
    rows = {v: [ln for ln in lines if ln.split()[0] == base + v] for v in ("", *variants)}
    assert len({len(r) for r in rows.values()}) == 1 and rows[""], lines
    for plain, *copying in zip(*rows.values()):
        for line in copying:
            assert _shared(line) == _shared(plain), (plain, line)
        spread, prefetch = copying[1], copying[3]
        assert _spill(prefetch) <= _spill(spread), (spread, prefetch)


def test_wgrad_kernel_loads_16_byte_vectors_for_sm90():
    """The equi-linear weight gradient compiled for sm_90 at every autotune config: no spills,
    and its row-major operands copied into shared memory as 16-byte vectors. A variant whose
    tiles never straddle the x|s boundary got 4-byte transposing copies instead (and a wgmma in
    flight, and half the shared memory) and measured 1.7x slower on an H100 (2026-12-15)."""
    res = _ptxas_report("equi-linear", "--prec", "tf32")
    assert res.returncode == 0, res.stderr[-2000:]
    el = importlib.import_module("hpga_kernels.equi_linear")
    lines = [ln for ln in res.stdout.splitlines() if "regs=" in ln]
    wgrad = [ln for ln in lines if ln.startswith("wgrad")]
    # per GEMM config: forward, input gradient, and the input gradient storing [gy | gso]ᵀ in
    # a loop of its own, by the first column block, shared out, by side programs, and shared
    # out with the prefetch
    assert len(wgrad) == len(el._WG_CONFIGS) and len(lines) == len(wgrad) + 6 * len(
        el._MM_CONFIGS
    ), res.stdout
    _assert_split_copy_keeps_pipeline(lines, "mm-dgrad")
    for ln in wgrad:
        fields = dict(f.split("=", 1) for f in ln.split() if "=" in f and "{" not in f)
        assert fields["spill"] == "0/0", ln
        assert fields["async_copy"] == "16", ln
    # the forward reads W (K, N) through 4-byte copies, the input gradient (W read transposed)
    # through 16-byte ones: why HPGA_FOLD_TRANSPOSED gives the forward a Wᵀ copy
    fwd = [ln for ln in lines if ln.startswith("mm-fwd") and "BLOCK_M': 64, 'BLOCK_N': 64" in ln]
    dgrad = [ln for ln in lines if ln.startswith("mm-dgrad")]
    assert fwd and all("async_copy=4,16" in ln for ln in fwd), fwd
    assert dgrad and all("async_copy=16 " in ln for ln in dgrad), dgrad


def test_gemm_layout_probe_variants_match_float64(tmp_path):
    """scripts/gemm_layout_probe.py under the interpreter: every weight-gradient variant (among
    them the kernel reading transposed operands through their strides, and a shape with no
    scalar output) and both forward layouts agree with the float64 product."""
    out = tmp_path / "probe.json"
    res = subprocess.run(
        ["python", str(ROOT / "scripts" / "gemm_layout_probe.py"), "--device", "cpu", "--rows",
         "37", "--shapes", "linear-288x288,hpga_u-out-288x16", "--out", str(out)],
        capture_output=True, text=True, env={**os.environ, "TRITON_INTERPRET": "1"}, cwd=ROOT,
        timeout=900,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr[-2000:]
    doc = json.loads(out.read_text())
    got = {(r["shape"], r["variant"]) for r in doc["results"]}
    variants = {"wgrad", "wgrad-torch", "wgrad-kmajor", "wgrad-transpose", "mm", "mm-wt"}
    assert got == {(s, v) for s in ("linear-288x288", "hpga_u-out-288x16") for v in variants}
    for r in doc["results"]:
        assert r["rel_err"] < 1e-5, r  # NaN fails too


def test_gemm_layout_probe_config_sweep(tmp_path):
    """``--configs``: every shape-rule config of both GEMMs runs (forced through the rule's
    hook, under the interpreter too), agrees with float64, and exactly one per GEMM is marked
    as the rule's pick."""
    out = tmp_path / "sweep.json"
    res = subprocess.run(
        ["python", str(ROOT / "scripts" / "gemm_layout_probe.py"), "--device", "cpu", "--rows",
         "37", "--configs", "--shapes", "hpga_u-out-288x16", "--out", str(out)],
        capture_output=True, text=True, env={**os.environ, "TRITON_INTERPRET": "1"}, cwd=ROOT,
        timeout=900,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr[-2000:]
    doc = json.loads(out.read_text())
    el = importlib.import_module("hpga_kernels.equi_linear")
    for kind, configs in (("mm", el._MM_CONFIGS), ("wgrad", el._WG_CONFIGS)):
        rows = [r for r in doc["results"] if r["variant"].startswith(kind + "/")]
        assert [r["config"] for r in rows] == [str(c) for c in configs]
        assert sum(r["rule_pick"] for r in rows) == 1
        assert all(r["rel_err"] < 1e-5 for r in rows), rows  # NaN fails too
    assert {"mm-rule", "mm-best", "wgrad-rule", "wgrad-best"} <= set(doc["totals_ms"])


def test_gemm_layout_probe_sweep_skips_a_config_out_of_shared_memory(tmp_path):
    """A config the card cannot hold (``OutOfResources``, as the k-major weight gradient's
    128 x 128 x 64 tile on an H200) is recorded as skipped, with NaN time and error, and the
    sweep goes on to the next config. (A subprocess: the kernels must be imported with the
    interpreter on.)"""
    script = str(ROOT / "scripts" / "gemm_layout_probe.py")
    code = f"""
import importlib, importlib.util, json, sys, torch
from triton.runtime.errors import OutOfResources
spec = importlib.util.spec_from_file_location("probe", {script!r})
probe = importlib.util.module_from_spec(spec); spec.loader.exec_module(probe)
el = importlib.import_module("hpga_kernels.equi_linear")
seen = []
def bench(fn):
    seen.append(1)
    if len(seen) == 2:
        raise OutOfResources(294912, 232448, "shared memory")
    return 1.0
rows = probe._sweep_shape(el, (32, 4, 16, 0), 37, torch.device("cpu"),
                          torch.Generator().manual_seed(0), "ieee", bench)
json.dump([[r[0], r[1], r[2], r[4]] for r in rows], sys.stdout)
"""
    res = subprocess.run(["python", "-c", code], capture_output=True, text=True, cwd=ROOT,
                         env={**os.environ, "TRITON_INTERPRET": "1"}, timeout=600)  # fmt: skip
    assert res.returncode == 0, res.stderr[-2000:]
    rows = json.loads(res.stdout)
    el = importlib.import_module("hpga_kernels.equi_linear")
    assert len(rows) == len(el._MM_CONFIGS) + len(el._WG_CONFIGS)
    skipped = [r for r in rows if "skipped" in r[3]]
    assert [r[0] for r in skipped] == ["mm/cfg1"]
    assert math.isnan(skipped[0][1]) and "shared memory" in skipped[0][3]["skipped"]
    assert all(r[1] == 1.0 and r[2] < 1e-5 for r in rows if "skipped" not in r[3]), rows


def test_host_profile_reports_the_eager_step(tmp_path):
    """scripts/host_profile.py on the CPU with the Triton launches stubbed: it times the steps,
    profiles them and writes the report atomically; bad flag combinations are refused."""
    out = tmp_path / "host.txt"
    cmd = ["python", str(ROOT / "scripts" / "host_profile.py"), "--device", "cpu",
           "--stub-launches", "--batch", "2", "--tokens", "3", "--steps", "2", "--warmup", "1",
           "--top", "5", "--out", str(out)]  # fmt: skip
    res = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    text = out.read_text()
    head = text.splitlines()[0]
    assert head.startswith("eager PGATr fwd+bwd (2x3, cpu, launches stubbed): ")
    wall = float(head.split(": ")[1].split(" ms/step wall")[0])
    assert 0 < wall < 10_000
    assert "own time per step by area: " in text and "hpga " in text
    assert not (tmp_path / "host.txt.tmp").exists()
    bad = subprocess.run(cmd[:3], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert bad.returncode == 2 and "--stub-launches" in bad.stderr


def test_gemm_floors_counts_pgatr_gemms_and_the_rest():
    """scripts/gemm_floors.py: the folded-GEMM multiply-adds of the P-GATr layers by hook, the
    rest (here one nn.Linear) by FlopCounterMode, with the reference einsums inside P-GATr
    taken out of the latter."""
    from hpga_fast.nn.layers import EquiLinear, PGATr

    floors = _load("gemm_floors")

    class Toy(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.net = PGATr(3, 2, 4, 1, 5, 6, 8, num_heads=2)
            self.lin = torch.nn.Linear(7, 11)
            self.head = EquiLinear(2, 1)  # outside any PGATr: counted by its hook only

        def compute_loss(self, batch, generator=None):
            mv, s = self.net(batch["mv"], batch["s"])
            out = self.head(mv)[0].sum() + s.sum()
            return out + self.lin(batch["x"]).sum()

    toy = Toy()
    b, n = 2, 5
    batch = {"mv": torch.randn(b, n, 3, 16), "s": torch.randn(b, n, 5), "x": torch.randn(13, 7)}
    counts = floors.count_step(toy, batch)
    assert counts["other"] == 13 * 7 * 11
    rows = b * n
    # PGATr(3 -> 2, hidden 4, 1 block, s 5 -> 6 hidden 8, 2 heads): linear in; q|k|v (3 parts
    # x 2 heads x 2 mv + 4 s); attention out; bilinear out (2h = 8 -> 8 mv, 8 -> 16 s); MLP lin
    # (8 + 16 -> 4 + 8); linear out
    lin = [(3, 5, 4, 8), (4, 8, 12, 24), (4, 8, 4, 8), (8, 8, 8, 16), (8, 16, 4, 8), (4, 8, 2, 6)]
    want = sum(rows * (16 * i + si) * (16 * o + so) for i, si, o, so in lin)
    want += rows * 16 * 2 * 16 * 1  # the head
    assert counts["equi_linear"] == want
    assert counts["bilinear_proj"] == rows * (16 * 4 + 8) * 16 * 16  # 4h = 16 channels, h = 4
    assert counts["attention"] == 2 * b * 2 * n * n * (16 * 2 + 4)  # 2 heads of 2 mv + 4 s
