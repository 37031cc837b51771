"""Tests of ``python -m hpga_fast.profile kernels|model|convergence``, CPU only."""

from __future__ import annotations

import importlib.util
import json
import logging
import time

import pytest
import torch
from torch import nn

from hpga_fast.profile import convergence, kernels, split
from hpga_fast.profile.cli import main as profile_main

HAS_MPL = importlib.util.find_spec("matplotlib") is not None


# ---------------------------------------------------------------------------- step split
class _Sleep(torch.autograd.Function):
    """Identity whose forward and backward each take a known time."""

    @staticmethod
    def forward(ctx, x, fwd_s, bwd_s):
        ctx.bwd_s = bwd_s
        time.sleep(fwd_s)
        return x.clone()

    @staticmethod
    def backward(ctx, g):
        time.sleep(ctx.bwd_s)
        return g, None, None


class _Slow(nn.Module):
    def __init__(self, fwd_s: float, bwd_s: float) -> None:
        super().__init__()
        self.lin = nn.Linear(4, 4)
        self.fwd_s, self.bwd_s = fwd_s, bwd_s

    def forward(self, x):
        return _Sleep.apply(self.lin(x), self.fwd_s, self.bwd_s)


class _Toy(nn.Module):
    """encoder (input without grad) -> denoiser -> decoder, with known sleeps."""

    def __init__(self) -> None:
        super().__init__()
        self.encoder = _Slow(0.010, 0.060)
        self.denoiser = _Slow(0.030, 0.005)
        self.decoder = _Slow(0.005, 0.030)


def test_split_hooks_charge_forward_and_backward_to_the_right_module():
    toy = _Toy()
    rec = split.SplitRecorder(cuda=False)
    x = torch.randn(8, 4)
    with split.split_hooks(toy, rec) as names:
        assert names == ["encoder", "denoiser", "decoder"]
        for _ in range(2):
            rec.begin("other_fwd")
            y = toy.decoder(toy.denoiser(toy.encoder(x)))
            loss = y.square().mean()
            rec.mark("other_bwd")
            loss.backward()
            rec.mark("optimizer")
            time.sleep(0.003)
            rec.end()
    steps = rec.resolve()
    assert len(steps) == 2
    for s in steps:
        parts = sum(v for k, v in s.items() if k != "total")
        assert parts == pytest.approx(s["total"], rel=1e-9)
        # Lower bounds are the sleeps; an interval charged to the wrong module would carry a
        # neighbour's sleep (>= 30 ms more) past the upper bounds, which leave room for noise.
        assert 9.5 <= s["encoder_fwd"] < 30.0
        assert 29.5 <= s["denoiser_fwd"] < 60.0
        assert 4.5 <= s["decoder_fwd"] < 30.0
        # encoder input needs no grad: its backward is charged until the end of backward
        assert 59.5 <= s["encoder_bwd"]
        assert 4.5 <= s["denoiser_bwd"] < 50.0
        assert 29.5 <= s["decoder_bwd"] < 60.0
        assert 2.5 <= s["optimizer"] < 30.0
    # hooks are gone after the context
    assert not toy.encoder._forward_pre_hooks and not toy.decoder._backward_hooks


# ---------------------------------------------------------------------------- model
TINY = [
    "--task=lift",
    "--preset=tiny",
    "--data.synthetic=true",
    "--data.synthetic_episodes=2",
    "--device=cpu",
    "--max-steps=2",
    "--warmup=1",
    "--no-progress",
]


def test_model_tiny_writes_schema_split_and_readme(tmp_path):
    out, readme = tmp_path / "model.json", tmp_path / "README.md"
    rc = profile_main(
        ["model", *TINY, "--networks=unet,hpga_u", "--backends=reference",
         f"--out={out}", f"--readme={readme}"]
    )  # fmt: skip
    assert rc == 0
    res = json.loads(out.read_text())
    for k in ("card", "torch", "triton", "command", "networks", "ratios"):
        assert k in res
    assert res["card"] == "cpu" and "--networks=unet,hpga_u" in res["command"]
    assert res["precision"] == "tf32"  # the default: same fp32 math for every network
    assert "partial" not in res  # the per-entry partial writes end with the complete document
    nets = res["networks"]
    assert set(nets) == {"unet@none", "hpga_u@reference"}
    for key, e in nets.items():
        for k in ("met_s", "ms_per_step", "peak_mem_mb", "split_ms", "backend"):
            assert k in e, (key, k)
        assert e["met_s"] > 0 and e["ms_per_step"] > 0 and e["timed_steps"] == 2
        split = e["split_ms"]
        parts = sum(v for k, v in split.items() if k != "total")
        assert parts == pytest.approx(split["total"], rel=1e-6)
        # MET of a truncated epoch: mean step × full steps per epoch
        assert e["met_extrapolated"] is True
        assert e["met_s"] == pytest.approx(split["total"] * e["steps_per_epoch"] / 1e3, rel=1e-6)
        assert split["optimizer"] > 0 and split["denoiser_fwd"] > 0 and split["denoiser_bwd"] > 0
    h = nets["hpga_u@reference"]
    assert h["backend"] == "reference" and nets["unet@none"]["backend"] == "none"
    for k in ("encoder_fwd", "encoder_bwd", "decoder_fwd", "decoder_bwd"):
        assert h["split_ms"][k] > 0
    assert not any(k.startswith(("encoder", "decoder")) for k in nets["unet@none"]["split_ms"])
    (ratio,) = [r for r in res["ratios"] if r["ratio"] == "hpga_u/unet"]
    assert ratio["met_ratio"] == pytest.approx(h["met_s"] / nets["unet@none"]["met_s"])
    assert ratio["paper_label"] == "1.39"
    text = readme.read_text()
    assert "<!-- model-cpu:start -->" in text and "<!-- model-cpu:end -->" in text
    assert "| hpga_u@reference |" in text and "| hpga_u/unet |" in text
    # --render rebuilds the same section from the JSON alone (results fetched from a GPU host)
    readme2 = tmp_path / "R2.md"
    assert profile_main(["model", f"--render={out}", f"--readme={readme2}"]) == 0
    assert (
        readme2.read_text().split("<!-- model-cpu:start -->")[1]
        == text.split("<!-- model-cpu:start -->")[1]
    )


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the CPU-only error records")
def test_model_records_unrunnable_combinations_and_continues(tmp_path, monkeypatch):
    # The kernel suite's conftest turns on Triton's interpreter for the whole session; without it
    # (as a user on a CPU machine has it) the triton backend must be recorded as unrunnable.
    monkeypatch.setenv("TRITON_INTERPRET", "0")
    out = tmp_path / "m.json"
    rc = profile_main(
        ["model", *TINY, "--networks=transformer,hpga_t", "--backends=reference,triton",
         "--modes=eager,graph", f"--out={out}"]
    )  # fmt: skip
    assert rc == 0
    nets = json.loads(out.read_text())["networks"]
    # the Transformer has no P-GATr parts: one entry per mode, not one per backend
    assert set(nets) == {
        "transformer@none", "hpga_t@reference", "hpga_t@triton",
        "transformer@none+graph", "hpga_t@reference+graph", "hpga_t@triton+graph",
    }  # fmt: skip
    assert "error" not in nets["hpga_t@reference"] and nets["hpga_t@reference"]["met_s"] > 0
    assert "error" in nets["hpga_t@triton"]
    assert "CUDA" in nets["hpga_t@reference+graph"]["error"]


def test_model_trace_mode(tmp_path):
    out, readme = tmp_path / "m.json", tmp_path / "README.md"
    rc = profile_main(
        ["model", *TINY, "--networks=unet,hpga_u", "--backends=reference",
         "--modes=eager,trace", f"--out={out}", f"--readme={readme}"]
    )  # fmt: skip
    assert rc == 0
    res = json.loads(out.read_text())
    tr = res["networks"]["hpga_u@reference+trace"]
    assert tr["mode"] == "trace" and tr["timeline"] == "cpu ops" and tr["trace_steps"] == 5
    top = tr["top"]
    assert top and [r["ms"] for r in top] == sorted((r["ms"] for r in top), reverse=True)
    assert 0 < tr["busy_ms_per_step"] and 0 < sum(r["share"] for r in top) <= 1 + 1e-9
    # the geometric network runs many more ops per step than the U-Net of the same preset
    assert tr["launches_per_step"] > res["networks"]["unet@none+trace"]["launches_per_step"]
    # trace entries have no MET: they stay out of the ratio rows and get their own table
    assert all("trace" not in r["numerator"] for r in res["ratios"])
    text = readme.read_text()
    assert "Where the step's time goes" in text and "hpga_u@reference+trace" in text


def test_model_rejects_unknown_network(tmp_path):
    out = tmp_path / "m.json"
    assert profile_main(["model", *TINY, "--networks=unet,nope", f"--out={out}"]) == 2
    assert not out.exists()


def test_model_needs_out_and_writes_nothing_else(tmp_path, monkeypatch, caplog):
    monkeypatch.chdir(tmp_path)
    with caplog.at_level(logging.ERROR, logger="hpga_fast.profile"):
        assert profile_main(["model", *TINY, "--networks=unet", "--backends=reference"]) == 2
    errs = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]
    assert len(errs) == 1 and "--out" in errs[0]
    # without --readme the table is only logged: the run writes its --out file and nothing else
    (tmp_path / "res").mkdir()
    rc = profile_main(["model", *TINY, "--networks=unet", "--backends=reference",
                       "--out=res/m.json"])  # fmt: skip
    assert rc == 0
    assert sorted(p.relative_to(tmp_path).as_posix() for p in tmp_path.rglob("*")) == [
        "res", "res/m.json"
    ]
    # --render without --readme prints the table and writes nothing
    assert profile_main(["model", "--render=res/m.json"]) == 0
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["m.json", "res"]


def test_model_merge_refuses_another_precision(tmp_path):
    out = tmp_path / "model.json"
    before = json.dumps({"precision": "ieee", "networks": {}})
    out.write_text(before)
    rc = profile_main(["model", *TINY, "--networks=unet", "--backends=reference", "--merge",
                       "--precision=tf32", f"--out={out}"])
    assert rc == 2 and out.read_text() == before


# ---------------------------------------------------------------------------- convergence
def _write_run(d, recs, summary=None, config=None, evals=None):
    d.mkdir(parents=True)
    (d / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))
    if summary is not None:
        (d / "summary.json").write_text(json.dumps(summary))
    if config is not None:
        (d / "config.yaml").write_text(config)
    for name, ev in (evals or {}).items():
        (d / name).write_text(json.dumps(ev))
    return d


def _two_runs(tmp_path):
    a = _write_run(
        tmp_path / "stack_hpga_u",
        [
            {"epoch": 1, "met_s": 2.0, "train_time_s": 2.0, "loss": 0.3},
            {"epoch": 2, "met_s": 2.0, "train_time_s": 4.0, "loss": 0.2, "success": 0.5},
            {"epoch": 3, "met_s": 2.0, "train_time_s": 6.0, "loss": 0.1},
            {"epoch": 3, "final_eval": True, "success": 0.9, "train_time_s": 6.0},
        ],
        summary={"task": "stack", "network": "hpga_u", "met_s": 2.0, "success_rate": 0.9},
        evals={"eval.json": {"success_rate": 0.9, "policy": {"epoch": 3}}},
    )
    b = _write_run(
        tmp_path / "stack_unet",
        [{"epoch": e, "met_s": 1.0, "train_time_s": 1.0 * e} for e in (1, 2, 3)],
        config="task: stack\nnetwork: unet\n",
        evals={"eval_final.json": {"success_rate": 0.3, "outcomes": [1, 0, 0]}},
    )
    return a, b


def test_convergence_table_plots_and_json(tmp_path):
    a, b = _two_runs(tmp_path)
    plots, out, readme = tmp_path / "plots", tmp_path / "conv.json", tmp_path / "README.md"
    rc = profile_main(
        ["convergence", str(a), str(b), f"--out-dir={plots}", f"--out={out}",
         f"--readme={readme}"]
    )  # fmt: skip
    assert rc == 0
    res = json.loads(out.read_text())
    t = res["table"]
    assert t["hpga_u"]["stack"]["success"] == pytest.approx(0.9)
    assert t["hpga_u"]["stack"]["met_s"] == pytest.approx(2.0)
    assert t["unet"]["stack"]["success"] == pytest.approx(0.3)
    assert t["unet"]["stack"]["met_s"] == pytest.approx(1.0)
    runs = {r["network"]: r for r in res["runs"]}
    # epoch 2 from metrics, epoch 3 from the final eval (metrics and eval.json agree: one point)
    assert [tuple(p) for p in runs["hpga_u"]["points"]] == [(2, 4.0, 0.5), (3, 6.0, 0.9)]
    # only an eval JSON without an epoch: it is the last point, at the last epoch
    assert [tuple(p) for p in runs["unet"]["points"]] == [(3, 3.0, 0.3)]
    md = readme.read_text()
    assert "<!-- convergence:start -->" in md
    rows = {line.split("|")[1].strip(): line for line in md.splitlines() if line.startswith("| ")}
    assert "0.90 (0.98)" in rows["hpga_u"] and "stack 2.00 (4.35)" in rows["hpga_u"]
    assert "0.30 (0.22)" in rows["unet"] and "stack 1.00 (3.12)" in rows["unet"]
    assert rows["network"].split("|")[2].strip() == "stack"
    if HAS_MPL:
        for kind in ("epoch", "time"):
            png = plots / f"convergence-stack-{kind}.png"
            assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 2000
            assert f"plots/convergence-stack-{kind}.png" in md


def test_convergence_without_readme_writes_only_out_and_its_plots(tmp_path):
    a, b = _two_runs(tmp_path)
    res_dir = tmp_path / "res"
    rc = profile_main(["convergence", str(a), str(b), f"--out={res_dir / 'conv.json'}"])
    assert rc == 0
    written = sorted(p.name for p in res_dir.iterdir())
    expected = ["conv.json"] + (
        ["convergence-stack-epoch.png", "convergence-stack-time.png"] if HAS_MPL else []
    )
    assert written == expected
    assert not list(tmp_path.glob("*.md")) and not list(tmp_path.rglob("*.md"))


def test_convergence_requires_out(tmp_path):
    a, b = _two_runs(tmp_path)
    assert profile_main(["convergence", str(a), str(b)]) == 2


def test_convergence_eval_glob_selects_the_sampler(tmp_path):
    d = _write_run(
        tmp_path / "lift_unet",
        [{"epoch": e, "met_s": 1.0, "train_time_s": float(e)} for e in (1, 2)],
        summary={"task": "lift", "network": "unet"},
        evals={
            "eval.json": {"success_rate": 0.8, "policy": {"epoch": 2}},
            "ddim16-e1.json": {"success_rate": 0.4, "policy": {"epoch": 1}},
            "ddim16-e2.json": {"success_rate": 0.9, "policy": {"epoch": 2}},
        },
    )
    assert convergence.read_run(d).points == [(2, 2.0, 0.8)]
    assert convergence.read_run(d, "ddim16-*.json").points == [(1, 1.0, 0.4), (2, 2.0, 0.9)]


def test_convergence_bad_run_dir_gives_one_clear_error(tmp_path, caplog):
    a, _ = _two_runs(tmp_path)
    bad = tmp_path / "empty_run"
    bad.mkdir()
    with caplog.at_level(logging.ERROR, logger="hpga_fast.profile"):
        rc = profile_main(
            ["convergence", str(a), str(bad), f"--out-dir={tmp_path / 'p'}",
             f"--out={tmp_path / 'c.json'}"]
        )  # fmt: skip
    assert rc == 2
    errs = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]
    assert len(errs) == 1 and str(bad) in errs[0] and "metrics.jsonl" in errs[0]
    assert not (tmp_path / "c.json").exists()
    with pytest.raises(convergence.ConvergenceError, match="not a directory"):
        convergence.read_run(tmp_path / "missing")
    no_eval = _write_run(
        tmp_path / "no_eval", [{"epoch": 1, "met_s": 1.0, "train_time_s": 1.0}],
        summary={"task": "lift", "network": "unet"},
    )  # fmt: skip
    with pytest.raises(convergence.ConvergenceError, match="no success measurements"):
        convergence.read_run(no_eval)
    no_meta = _write_run(tmp_path / "no_meta", [{"epoch": 1, "success": 0.1}])
    with pytest.raises(convergence.ConvergenceError, match="summary.json and config.yaml"):
        convergence.read_run(no_meta)


# ---------------------------------------------------------------------------- kernels: PGATr row
def test_pgatr_case_grads_are_one_steps_not_accumulated():
    """The PGATr benchmark's fwd+bwd leaves one step's weight grads, as a training step does
    (zero_grad(set_to_none=True)): the second call's grads equal the first's."""

    torch.manual_seed(0)
    net, run = kernels.pgatr_case(torch.float64, torch.device("cpu"), batch=2, tokens=3)
    run()
    first = {n: p.grad.clone() for n, p in net.named_parameters()}
    assert first and any(g.abs().sum() > 0 for g in first.values())
    run()
    for n, p in net.named_parameters():
        torch.testing.assert_close(p.grad, first[n], rtol=1e-12, atol=0, msg=n)


def test_tuning_picks_lists_autotuner_and_rule_choices(monkeypatch):
    """The PGATr row records, per kernel, the configs the autotuner (or the HPGA_AUTOTUNE=0 shape
    rule) chose for each key, so that the rule can be compared with the autotuner offline."""
    import importlib

    import triton


    el = importlib.import_module("hpga_kernels.equi_linear")
    cfg = triton.Config({"BLOCK_M": 64, "BLOCK_N": 64, "BLOCK_K": 32, "GROUP_M": 8}, num_warps=4)
    monkeypatch.setattr(el._mm_tuned, "cache", {(4096, 288, "torch.float32"): cfg})
    monkeypatch.setattr(el, "_RULE_CACHE", {(id(el._WG_CONFIGS), (288, 288, 16), 132): cfg})
    picks = kernels.tuning_picks()
    mm = picks["equi_linear._mm_tuned"]
    assert mm == [{"key": ["4096", "288", "torch.float32"], "config": str(cfg)}]
    assert "BLOCK_M: 64" in mm[0]["config"]
    assert picks["rule"] == [{"key": ["(288, 288, 16)", "132"], "config": str(cfg)}]
    # kernels that have not run have no entry
    assert all(v for v in picks.values())


def test_pgatr_rows_capture_triton_first_and_report_graph_speedups(tmp_path, monkeypatch):
    """Every backend's PGATr row is timed (the captured step included), triton's first: a failed
    capture can leave the process unusable, so the other backends' captures come after it. The
    rows keep the order of ``--backends``, and the captured speedup is read against the captured
    reference."""
    calls = []

    def fake(backend, dtype, device, fused=True):
        label = backend if fused else f"{backend}-per-op"
        calls.append(label)
        ms = {"reference": (40.0, 12.0), "triton": (16.0, 2.0), "compile": (30.0, 6.0),
              "triton-per-op": (20.0, 4.0)}[label]  # fmt: skip
        return {"op": "PGATr(4 blocks, 16mv+32s)", "shape": "256x16", "backend": label,
                "fwd_bwd_ms": ms[0], "fwd_bwd_graph_ms": ms[1], "kernel_launches": 5,
                "kernel_ms": 1.0, "peak_mem_mb": 10.0}  # fmt: skip

    monkeypatch.setattr(kernels, "bench_pgatr", fake)
    out = tmp_path / "k.json"
    rc = profile_main(["kernels", "--backends", "reference,compile,triton", "--ops", "PGATr",
                    "--out", str(out)])  # fmt: skip
    assert rc == 0
    # triton twice: its fused block kernels, then the per-op kernels
    assert calls == ["triton", "triton-per-op", "reference", "compile"]
    rows = json.loads(out.read_text())["rows"]
    assert [r["backend"] for r in rows] == ["reference", "compile", "triton", "triton-per-op"]
    tri = rows[2]
    assert tri["speedup_fwd_bwd_ms"] == pytest.approx(2.5)
    assert tri["speedup_fwd_bwd_graph_ms"] == pytest.approx(6.0)
    assert rows[1]["speedup_fwd_bwd_graph_ms"] == pytest.approx(2.0)
    table = kernels.markdown_table(json.loads(out.read_text()))
    assert "| PGATr(4 blocks, 16mv+32s) | triton | 16.000 | 2.000 | 2.50× | 6.00× | 5 |" in table
    # no --readme: the run wrote its --out file and nothing else
    assert [p.name for p in tmp_path.iterdir()] == ["k.json"]
    # --readme FILE: the table goes into FILE's kernels-<card> block, text around it kept
    readme = tmp_path / "R.md"
    readme.write_text("# mine\n\nbefore\n")
    rc = profile_main(["kernels", "--backends", "reference,triton", "--ops", "PGATr",
                    "--out", str(out), f"--readme={readme}"])  # fmt: skip
    assert rc == 0
    text = readme.read_text()
    assert text.startswith("# mine\n\nbefore\n") and "<!-- kernels-cpu:start -->" in text
    assert "| PGATr(4 blocks, 16mv+32s) | triton | 16.000 |" in text
    # --out is required, and the old --no-readme flag is gone
    for argv in (["kernels", "--ops", "PGATr"], ["kernels", "--out", str(out), "--no-readme"]):
        assert profile_main(argv) == 2


# ---------------------------------------------------------------------------- package layout
def test_profile_modules_import_each_other_without_cycles():
    """``hpga_fast.profile``'s modules (function-level imports included) form no import cycle,
    and only the CLI and ``__main__`` import the CLI."""
    import ast
    import pathlib

    pkg = pathlib.Path(kernels.__file__).parent
    names = {
        ".".join(p.relative_to(pkg.parent).with_suffix("").parts).removesuffix(".__init__"): p
        for p in pkg.rglob("*.py")
    }
    names = {f"hpga_fast.{k}": v for k, v in names.items()}
    deps = {}
    for name, path in names.items():
        found = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module:
                found |= {node.module, *(f"{node.module}.{a.name}" for a in node.names)}
            elif isinstance(node, ast.Import):
                found |= {a.name for a in node.names}
        deps[name] = {d for d in found if d in names and d != name}
    assert "hpga_fast.profile.kernels" in deps and deps["hpga_fast.profile.cli"]
    importers_of_cli = {n for n, d in deps.items() if "hpga_fast.profile.cli" in d}
    assert importers_of_cli == {"hpga_fast.profile.__main__"}
    done: set[str] = set()

    def visit(n: str, path: tuple[str, ...]) -> None:
        assert n not in path, " -> ".join((*path, n))
        if n not in done:
            for d in deps[n]:
                visit(d, (*path, n))
            done.add(n)

    for n in deps:
        visit(n, ())


def test_variants_finds_the_case_modules_and_times_reference_and_candidate(tmp_path, monkeypatch):
    """``profile variants --modules=layer_norm`` reads :mod:`hpga_fast.profile.cases.layer_norm`
    (shapes shrunk to one tiny one here) and writes one row per reference and candidate."""
    from hpga_fast.profile.cases import layer_norm

    monkeypatch.setattr(layer_norm, "SHAPES", [(1, 2, 2)])
    out = tmp_path / "v.json"
    assert profile_main(["variants", "--modules=layer_norm", f"--out={out}"]) == 0
    rows = json.loads(out.read_text())["rows"]
    assert [(r["module"], r["variant"], r["shape"]) for r in rows] == [
        ("layer_norm", "reference[equi_layer_norm]", "(1, 2, 2)"),
        ("layer_norm", "equi_layer_norm[triton]", "(1, 2, 2)"),
    ]
    assert rows[0]["fwd_ms"] > 0 and rows[0]["fwd_bwd_ms"] > 0 and "error" not in rows[0]
