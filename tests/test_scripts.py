"""Helpers of the diagnostic scripts under scripts/ that run without a GPU."""

import importlib.util
import json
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


def _fields(line: str) -> dict[str, str]:
    return dict(f.split("=", 1) for f in line.split() if "=" in f and "{" not in f)


def _report_lines(res: subprocess.CompletedProcess) -> list[str]:
    assert res.returncode == 0, res.stderr[-2000:]
    return [ln for ln in res.stdout.splitlines() if "regs=" in ln]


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


def test_ptxas_report_constexpr_values():
    """``--constexpr NAME=VALUE`` (a flag only an older tree's kernels take): ints, booleans and
    strings; anything without ``=`` is refused."""
    import argparse

    pr = _load("ptxas_report")
    assert pr._constexpr("AT_SPLIT=2") == ("AT_SPLIT", 2)
    assert pr._constexpr("AT_PREFETCH=False") == ("AT_PREFETCH", False)
    assert pr._constexpr("PRECISION=tf32") == ("PRECISION", "tf32")
    with pytest.raises(argparse.ArgumentTypeError, match="'AT_SPLIT'"):
        pr._constexpr("AT_SPLIT")


def test_ptxas_report_kernels_from_another_tree(tmp_path):
    """scripts/ptxas_report.py compiles for sm_90 with Triton's own ptxas (no GPU needed) and
    parses registers, spills and shared memory. ``--kernels-from`` compiles the kernels/ folder
    it is given (here a copy of ours: the same lines must come out, ``ops=`` included), and a
    folder without a package is refused."""
    copy = tmp_path / "other" / "kernels"
    shutil.copytree(ROOT / "kernels", copy, ignore=shutil.ignore_patterns("__pycache__"))
    cmd = ("attention", "--tile", "16", "16", "--prec", "tf32", "--ops")
    runs = [_ptxas_report(*cmd, *extra) for extra in ((), ("--kernels-from", str(copy)))]
    ours, theirs = (_report_lines(r) for r in runs)
    assert [ln.split()[0] for ln in ours] == ["fwd", "bwd-fused", "bwd-split-A",
                                               "bwd-split-dkdv", "bwd-split-dq"]  # fmt: skip
    for ln in ours:
        fields = _fields(ln)
        assert 0 < int(fields["regs"]) <= 255, ln
        st, ld = fields["spill"].split("/")
        assert int(st) >= 0 and int(ld) >= 0 and int(fields["shared"]) > 0, ln
    assert f"kernels from {copy}" in runs[1].stderr, runs[1].stderr[-2000:]
    assert "kernels from" not in runs[0].stderr
    assert sorted(ours) == sorted(theirs), (ours, theirs)
    assert all(" ops=" in ln and "ld.global:" in ln for ln in ours), ours
    bad = _ptxas_report(*cmd, "--kernels-from", str(tmp_path))
    assert bad.returncode != 0 and "no __init__.py" in bad.stderr and str(tmp_path) in bad.stderr


def test_kernels_compile_for_sm90_attention_multi_kv():
    """Compiled for the GPU, not only interpreted: on an H100 the several-key-block attention
    backward failed to compile (a loop-carried offset changed shape), which the interpreter
    cannot see; it must compile for sm_90 without that."""
    lines = _report_lines(_ptxas_report("attention", "--tile", "16", "16", "--prec", "tf32",
                                        "--multi-kv"))  # fmt: skip
    assert len(lines) == 5, lines


def _shared(line: str) -> int:
    return int(_fields(line)["shared"])


def _assert_copy_keeps_pipeline(lines: list[str], base: str) -> None:
    """Per config, in compile order, ``base-at`` (the GEMM also storing its A operand
    transposed, in a loop of its own) keeps exactly the shared memory of ``base``, the GEMM
    without the copy. (Stored from inside the GEMM's loop instead, the A tiles left the
    pipelined buffers and the shared memory shrank at every pipelined config; on an H200 that
    GEMM was the slower one, profiling/README.md.)"""
    plain = [ln for ln in lines if ln.split()[0] == base]
    copying = [ln for ln in lines if ln.split()[0] == base + "-at"]
    assert plain and len(plain) == len(copying), lines
    for a, b in zip(plain, copying):
        assert _shared(a) == _shared(b), (a, b)


def test_bilinear_compiles_for_sm90():
    """The fused bilinear forward at every autotune config, with and without the transposed
    copy of [x | s]: the Wᵀ storage gives the B operand 16-byte asynchronous copies, and the copy
    keeps the GEMM's shared memory."""
    gb = importlib.import_module("hpga_kernels.geometric_bilinear")
    lines = _report_lines(_ptxas_report("bilinear", "--prec", "tf32"))
    assert len(lines) == 2 * len(gb._GEMM_CONFIGS), lines
    assert all(_fields(ln)["async_copy"] == "16" for ln in lines), lines
    _assert_copy_keeps_pipeline(lines, "fused-fwd")


def test_rule_configs_cover_every_pick_of_the_shape_rule():
    """``ptxas_report --rule-configs`` compiles `rule_configs`: every config
    `equi_linear.rule_config` returns over GEMM shapes from one row to a million, on cards of
    4 to 160 SMs, is among them (the others differ from an earlier config only in what the rule
    does not look at, so it never picks them)."""
    el = importlib.import_module("hpga_kernels.equi_linear")
    pr = _load("ptxas_report")

    def cdiv(a, b):
        return -(-a // b)

    kinds = ((el._MM_CONFIGS, ("BLOCK_M", "BLOCK_N"), el._mm_tile),
             (el._WG_CONFIGS, ("BLOCK_K", "BLOCK_N"), el._wgrad_tile))  # fmt: skip
    for configs, keys, tile in kinds:
        allowed = pr.rule_configs(configs, keys)
        picked = set()
        for rows in (1, 37, 256, 1000, 4096, 16384, 65536, 1 << 20):
            for cols in (16, 35, 288, 544, 1056, 4096):
                for sms in (4, 78, 114, 132, 160):
                    def programs(c, rows=rows, cols=cols, keys=keys):
                        a, b = (c.kwargs[k] for k in keys)
                        return cdiv(rows, a) * cdiv(cols, b)

                    picked.add(id(el.rule_config(configs, programs, tile, sms)))
        assert picked <= {id(c) for c in allowed}, (keys, allowed)
        assert len(picked) > 1 and len(allowed) < len(configs)


def test_equi_linear_gemms_compile_for_sm90():
    """The equi-linear GEMMs compiled for sm_90 at every config the shape rule can pick.
    Weight gradient, on the transposed copies (``wgrad``) and on row-major upstream gradients
    (``wgrad-gy``): no spills, 16-byte asynchronous copies into shared memory, and on the copies
    a ``wgmma`` kept in flight (the reason for the copies: row-major operands made each dot wait
    for itself). GEMM (B read with the reduction contiguous): 16-byte copies, and storing the
    transposed copy keeps its shared memory. Everything fits in an H100's shared memory."""
    lines = _report_lines(_ptxas_report("equi-linear", "--prec", "tf32", "--rule-configs"))
    el = importlib.import_module("hpga_kernels.equi_linear")
    pr = _load("ptxas_report")
    n_wg = len(pr.rule_configs(el._WG_CONFIGS, ("BLOCK_K", "BLOCK_N")))
    n_mm = len(pr.rule_configs(el._MM_CONFIGS, ("BLOCK_M", "BLOCK_N")))
    names = [ln.split()[0] for ln in lines]
    assert names.count("wgrad") == names.count("wgrad-gy") == n_wg, lines
    assert names.count("mm") == names.count("mm-at") == n_mm and len(lines) == 2 * (n_wg + n_mm)
    for ln in lines:
        fields = _fields(ln)
        assert fields["async_copy"] == "16", ln
        assert int(fields["shared"]) <= 232448, ln  # (227 KiB per block on an H100)
        if ln.startswith("wgrad"):
            assert fields["spill"] == "0/0", ln
        if ln.startswith("wgrad "):
            assert int(fields["wgmma_pending"]) >= 1, ln
    _assert_copy_keeps_pipeline(lines, "mm")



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
    assert [p.name for p in tmp_path.iterdir()] == ["host.txt"]  # (no temp file left)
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


def test_fused_block_kernels_compile_for_sm90():
    """The fused P-GATr block kernels compile for sm_90 at hPGA-DP's block (the interpreter
    accepts code the GPU compiler refuses, e.g. reassigned constexprs), within the register
    file: at most a few bytes of spill (8 B in the backward at 4 warps, 2026-12-18)."""
    lines = _report_lines(_ptxas_report("block", "--prec", "tf32", "--distance-aware"))
    assert [ln.split()[0] for ln in lines] == ["block-fwd", "block-bwd"]
    for ln in lines:
        fields = _fields(ln)
        st, ld = fields["spill"].split("/")
        assert int(fields["regs"]) <= 255 and int(st) <= 64 and int(ld) <= 64, ln


def test_compare_loss_curves(tmp_path, capsys):
    """scripts/compare_loss_curves.py: per-epoch losses of two runs, the largest relative gap
    to the first, a PNG; a missing metrics file or an existing PNG is one line, exit 2."""
    cl = _load("compare_loss_curves")
    for name, losses in (("a", [1.0, 0.5, 0.25]), ("b", [1.0, 0.55, 0.25])):
        (tmp_path / name).mkdir()
        (tmp_path / name / "metrics.jsonl").write_text("".join(
            json.dumps({"epoch": e + 1, "loss": v, "met_s": 1.0}) + "\n"
            for e, v in enumerate(losses)))  # fmt: skip
    png = tmp_path / "c.png"
    assert cl.main([str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(png)]) == 0
    out = capsys.readouterr().out
    assert "largest relative gap to a over 3 epochs: 10.00%" in out
    assert png.stat().st_size > 0
    with pytest.raises(SystemExit) as e:
        cl.main([str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(png)])
    assert e.value.code == 2 and "not overwriting" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        cl.main([str(tmp_path / "a"), str(tmp_path), "--out", str(tmp_path / "d.png")])
    assert e.value.code == 2 and "no metrics.jsonl" in capsys.readouterr().err


_HELP_ALL = """
import contextlib, io, json, runpy, sys
out = {}
for path in sys.argv[1:]:
    buf = io.StringIO()
    sys.argv = [path, "--help"]
    try:
        with contextlib.redirect_stdout(buf):
            runpy.run_path(path, run_name="__main__")
        code = 0
    except SystemExit as e:
        code = e.code or 0
    out[path] = [code, buf.getvalue()]
sys.stdout.write(json.dumps(out))
"""


def test_every_script_has_help_and_a_test():
    """scripts/ holds developer tools only: each answers --help (exit 0, a usage line) and is
    exercised by a test under tests/ (its name appears there outside this check)."""
    scripts = sorted((ROOT / "scripts").glob("*.py"))
    env = {k: v for k, v in os.environ.items() if k != "TRITON_INTERPRET"}
    res = subprocess.run(["python", "-c", _HELP_ALL, *map(str, scripts)], capture_output=True,
                         text=True, cwd=ROOT, env=env, timeout=600)  # fmt: skip
    assert res.returncode == 0, res.stderr[-3000:]
    got = json.loads(res.stdout)
    for p in scripts:
        code, text = got[str(p)]
        assert code == 0 and text.startswith("usage: "), (p.name, code, text[:300])
    sh = subprocess.run(["bash", str(ROOT / "scripts" / "offline_host.sh"), "--help"],
                        capture_output=True, text=True, timeout=60)  # fmt: skip
    assert sh.returncode == 0 and "offline_host.sh COMMAND" in sh.stdout, sh.stderr
    none = subprocess.run(["bash", str(ROOT / "scripts" / "offline_host.sh")],
                          capture_output=True, text=True, timeout=60)  # fmt: skip
    assert none.returncode == 2 and "a COMMAND is required" in none.stderr
    here = pathlib.Path(__file__)
    head, tail = here.read_text().split("\ndef test_every_script_has_help_and_a_test(")
    own = head + tail.split("\ndef ", 1)[1]  # this file without this check
    others = own + "".join(f.read_text() for f in here.parent.rglob("test_*.py") if f != here)
    for p in [*scripts, ROOT / "scripts" / "offline_host.sh"]:
        assert p.stem in others or p.name in others, f"{p.name} has no test"


def _stack_export(tmp_path):
    """Two fake Stack demos and an (untrained, perturbed) tiny hPGA-U export fitted to them."""
    from _fakes import fake_episode

    from hpga_fast.config import from_dict, tiny_preset
    from hpga_fast.data.hdf5 import write_demos
    from hpga_fast.policy.policy import DiffusionPolicy
    from hpga_fast.policy.tokens import TokenLayout
    from hpga_fast.train import load_training_tensors

    data = tmp_path / "stack.hdf5"
    eps = [fake_episode(T, i, "stack", object_vector=True) for i, T in enumerate((21, 17))]
    write_demos(data, "stack", eps, {"env_name": "Stack", "type": 1, "env_kwargs": {}})
    cfg = from_dict(dict(tiny_preset(), network="hpga_u", task="stack",
                         data={"path": str(data)}))  # fmt: skip
    torch.manual_seed(0)
    policy = DiffusionPolicy(cfg, TokenLayout(n_obj=2, n_scalars=0))
    tensors, _ = load_training_tensors(cfg)
    policy.fit_normalizer(tensors)
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(0.01 * torch.randn_like(p))
    return policy.eval().save_pretrained(tmp_path / "export"), data, tensors


def test_check_export_scores_the_same_batch_under_each_backend(tmp_path, capsys):
    ce = _load("check_export")
    ex, data, tensors = _stack_export(tmp_path)
    assert ce.main([str(ex), str(data), "--backends", "reference,reference", "--n", "8"]) == 0
    out = capsys.readouterr().out
    assert "relative loss gap 0 (ok)" in out
    printed = [ln for ln in out.splitlines() if "backend=reference" in ln]
    assert len(printed) == 2 and printed[0] == printed[1]
    # the loss it prints is the policy's on 8 samples drawn with seed 0, noise with seed 1
    from hpga_fast.policy.policy import load_policy

    pol = load_policy(ex, "cpu")
    idx = torch.randint(0, tensors["eef_pos"].shape[0], (8,),
                        generator=torch.Generator().manual_seed(0))  # fmt: skip
    with torch.no_grad():
        _, terms = pol.compute_loss({k: v[idx] for k, v in tensors.items()},
                                    generator=torch.Generator().manual_seed(1),
                                    return_terms=True)  # fmt: skip
    assert f"'loss': {round(float(terms['loss']), 6)}" in printed[0]
    for argv, needle in (
        ([str(ex), str(data), "--backends", "reference"], "at least two"),
        ([str(ex), str(data), "--backends", "reference,tpu"], "unknown backend 'tpu'"),
        ([str(ex), str(tmp_path / "none.hdf5")], "none.hdf5"),
        ([str(tmp_path), str(data)], str(tmp_path)),
    ):
        with pytest.raises(SystemExit) as e:
            ce.main(argv)
        err = capsys.readouterr().err.strip()
        assert e.value.code == 2 and needle in err and len(err.splitlines()) == 1, (argv, err)


def test_kernel_sweep_refuses_bad_input_before_any_timing(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("HPGA_AUTOTUNE", os.environ.get("HPGA_AUTOTUNE", "1"))  # restored after
    ks = _load("kernel_sweep")
    out = tmp_path / "sweep.json"
    cases = [
        (["--shapes", "hpga_u-encoder,nope"], "unknown shape 'nope' in --shapes"),
        (["--linear-shapes", "x"], "unknown shape 'x' in --linear-shapes"),
        (["--variants", "ieee/bogus"], "unknown attention variant 'ieee/bogus'"),
        (["--bilinear-variants", "fused,fast"], "unknown bilinear variant 'fast'"),
    ]
    if not torch.cuda.is_available():
        cases.append(([], "needs a CUDA device"))
    for extra, needle in cases:
        with pytest.raises(SystemExit) as e:
            ks.main([str(out), *extra])
        err = capsys.readouterr().err
        assert e.value.code == 2 and needle in err, (extra, err)
    out.write_text("{}")
    with pytest.raises(SystemExit) as e:
        ks.main([str(out)])
    assert e.value.code == 2 and "not overwriting" in capsys.readouterr().err
    assert out.read_text() == "{}"


def test_launch_census_counts_the_fused_block_path():
    """scripts/launch_census.py in the interpreter: one P-GATr block fused into one forward and
    one backward kernel, and the totals are the sums of the per-kernel counts."""
    res = subprocess.run(
        ["python", str(ROOT / "scripts" / "launch_census.py"), "--blocks", "1", "--mv", "2",
         "--s", "4", "--batch", "1", "--items", "2"],
        capture_output=True, text=True, cwd=ROOT, timeout=600,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr[-2000:]
    lines = res.stdout.splitlines()
    assert lines[0].startswith("PGATr(1 blocks, 2 mv + 4 s) fwd+bwd on the triton path")
    for ln in lines[1:3]:
        total, parts = ln.split(":", 1)
        counts = {k: int(n) for n, k in (p.split() for p in parts.split(","))}
        assert int(total.split()[0]) == sum(counts.values()) > 0, ln
    triton = dict((k, int(n)) for n, k in (p.split() for p in lines[1].split(":", 1)[1].split(",")))
    assert triton["_block_fwd_kernel"] == 1 and triton["_block_bwd_kernel"] == 1, triton
