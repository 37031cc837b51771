"""Data-parallel training (torchrun / DDP) on CPU with gloo, synthetic data, two processes.

What is checked:

* the sampler gives every index exactly once per epoch across ranks, and the single-process
  batches are unchanged;
* a global batch that does not split over the ranks is a clear ``ValueError``;
* drawing the diffusion noise for the global batch and slicing makes the per-rank losses
  average to the single-process loss;
* a 2-process run (``torch.multiprocessing.spawn``) has the single-process first-step
  gradients, identical replicas (weights and EMA) on both ranks, the single-process loss curve,
  checkpoints written by rank 0 only, and resumes to the unbroken run's weights;
* ``python -m torch.distributed.run --nproc_per_node=2`` on the CLI's entry point
  (``--preset=tiny``) reaches a checkpoint, with INFO logs from rank 0 only, and frees the
  DDP wrapper before destroying the group even with the garbage collector off.

Tolerances: a 2-process step sums each rank's half-batch gradient, then all-reduces (sum, /2);
one process reduces the whole batch at once. Both are float32 sums of the same terms in a
different order, so they differ by rounding of the summed magnitudes: observed at most 4e-6 of
a tensor's largest entry (worst on conv biases ahead of GroupNorm, whose per-sample terms nearly
cancel) and 2.5e-7 absolute. The bound ``3e-5 · scale + 1e-7`` keeps a ~10x margin, while a
wrong shard, noise slice or loss normalisation gives errors of order one. Logged losses differ
by ~1e-7 (bound 1e-5).
"""

from __future__ import annotations

import datetime
import glob
import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import torch.multiprocessing as mp
from _cli_testing import tiny_argv

from hpga_fast.config import load_config
from hpga_fast.policy.policy import DiffusionPolicy
from hpga_fast.policy.tokens import TokenLayout
from hpga_fast.train import distributed as ddp
from hpga_fast.train import synthetic_tensors, train

LAYOUT = TokenLayout(n_obj=1)
N_SAMPLES = 96
WORLD = 2
REPO = Path(__file__).resolve().parents[1]


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _data() -> dict[str, torch.Tensor]:
    return synthetic_tensors(LAYOUT, N_SAMPLES, 2, 16, seed=5)


def _cfg(out: Path, *extra: str):
    return load_config(
        [
            "--preset=tiny",
            "--network=hpga_u",
            "--device=cpu",
            f"--out_dir={out}",
            "--train.batch_size=16",
            "--train.progress=false",
            "--train.tensorboard=false",
            "--train.log_every=1",
            "--eval.after_training=false",
            "--seed=11",
            *extra,
        ]
    )


def _grad_run_cfg(out: Path):
    # Stops after one epoch of one step: the gradients of step 1 stay on the parameters.
    return _cfg(out, "--train.epochs=2", "--train.max_steps_per_epoch=1")


def _curve_cfg(out: Path, *extra: str):
    return _cfg(out, "--train.epochs=3", "--train.max_steps_per_epoch=3", *extra)


def _grads(policy: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {
        n: (p.grad.detach().clone() if p.grad is not None else torch.zeros_like(p))
        for n, p in policy.named_parameters()
    }


# ------------------------------------------------------------------------------ spawn worker
def _worker(rank: int, world: int, port: int, out: str) -> None:
    """One rank of the 2-process run; writes what the test compares under ``out``."""
    os.environ.update(
        MASTER_ADDR="127.0.0.1",
        MASTER_PORT=str(port),
        RANK=str(rank),
        WORLD_SIZE=str(world),
        LOCAL_RANK=str(rank),
    )
    torch.set_num_threads(1)
    torch.distributed.init_process_group(
        "gloo",
        init_method=f"tcp://127.0.0.1:{port}",
        rank=rank,
        world_size=world,
        timeout=datetime.timedelta(seconds=120),
    )
    import hpga_fast.train.trainer as tr  # where Trainer.save_checkpoint finds it

    root = Path(out)
    saves = root / f"saves_rank{rank}.txt"
    saves.write_text("")
    real_save = tr._atomic_torch_save

    def counting_save(obj, path):  # records which rank writes which file
        with open(saves, "a") as f:
            f.write(f"{path}\n")
        real_save(obj, path)

    tr._atomic_torch_save = counting_save
    try:
        # 1) first-step gradients and replica consistency
        res = train(_grad_run_cfg(root / "grads"), _data(), LAYOUT, stop_after_epochs=1)
        trainer = res["trainer"]
        in_sync, diff = ddp.replicas_in_sync([trainer.policy, trainer.ema.model])
        torch.save(
            {
                "grads": _grads(trainer.policy),
                "params": {k: v.clone() for k, v in trainer.policy.state_dict().items()},
                "in_sync": in_sync,
                "diff": diff,
                "local_batch": trainer.local_batch_size,
                "world_size": trainer.world_size,
            },
            root / f"grads_rank{rank}.pt",
        )
        # 2) loss curve of an unbroken run
        train(_curve_cfg(root / "curve"), _data(), LAYOUT)
        # 3) killed after epoch 1, resumed under DDP
        train(_curve_cfg(root / "resumed"), _data(), LAYOUT, stop_after_epochs=1)
        train(_curve_cfg(root / "resumed", "--resume"), _data(), LAYOUT)
    finally:
        torch.distributed.destroy_process_group()


@pytest.fixture(scope="module")
def two_process_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ddp")
    mp.spawn(_worker, args=(WORLD, _free_port(), str(out)), nprocs=WORLD, join=True)
    return out


@pytest.fixture(scope="module")
def one_process_run(tmp_path_factory) -> Path:
    assert "WORLD_SIZE" not in os.environ, "the single-process reference must run without DDP"
    out = tmp_path_factory.mktemp("single")
    res = train(_grad_run_cfg(out / "grads"), _data(), LAYOUT, stop_after_epochs=1)
    torch.save({"grads": _grads(res["trainer"].policy)}, out / "grads.pt")
    train(_curve_cfg(out / "curve"), _data(), LAYOUT)
    return out


def _metrics(path: Path) -> list[dict]:
    return [json.loads(x) for x in path.read_text().splitlines() if x.strip()]


# ------------------------------------------------------------------------------ unit tests
@pytest.mark.parametrize("world", [1, 2, 3])
def test_sampler_covers_each_index_once_per_epoch(world: int):
    n, gb = 96, 24
    samplers = [
        ddp.DistributedBatchSampler(n, gb, seed=7, rank=r, world_size=world) for r in range(world)
    ]
    for epoch in (0, 1):
        per_rank = [list(s.batches(epoch)) for s in samplers]
        assert all(len(b) == n // gb for b in per_rank)
        assert all(x.numel() == gb // world for b in per_rank for x in b)
        seen = torch.cat([x for b in per_rank for x in b])
        assert seen.numel() == n
        assert torch.equal(seen.sort().values, torch.arange(n))  # exactly once each
        # step i's global batch = the ranks' slices in rank order = the permutation's i-th block
        perm = samplers[0].permutation(epoch)
        for i in range(n // gb):
            glob_i = torch.cat([per_rank[r][i] for r in range(world)])
            assert torch.equal(glob_i, perm[i * gb : (i + 1) * gb])
    assert not torch.equal(samplers[0].permutation(0), samplers[0].permutation(1))


def test_sampler_single_process_batches_unchanged():
    """World size 1 reproduces the pre-DDP trainer's batches (randperm of the epoch seed)."""
    from hpga_fast.train.trainer import _epoch_seed

    n, bs, seed, epoch = 50, 8, 3, 4
    s = ddp.DistributedBatchSampler(n, bs, seed)
    g = torch.Generator().manual_seed(_epoch_seed(seed, epoch))
    perm = torch.randperm(n, generator=g)
    want = [perm[i * bs : (i + 1) * bs] for i in range(n // bs)]  # ragged tail dropped
    got = list(s.batches(epoch))
    assert len(got) == len(want) == 6
    assert all(torch.equal(a, b) for a, b in zip(got, want))


def test_non_divisible_global_batch_is_a_clear_error():
    with pytest.raises(
        ValueError, match=r"global batch size 30 .* not divisible by the world size 4"
    ):
        ddp.split_batch(30, 4)
    with pytest.raises(ValueError, match="not divisible"):
        ddp.DistributedBatchSampler(100, 33, seed=0, rank=1, world_size=2)
    with pytest.raises(ValueError, match="not divisible"):
        ddp.split_batch(1, 2)  # fewer rows than ranks
    assert ddp.split_batch(32, 4) == 8


def test_env_info_and_single_process_defaults():
    assert ddp.env_info({}) == ddp.DistInfo()
    info = ddp.env_info({"WORLD_SIZE": "4", "RANK": "2", "LOCAL_RANK": "0"})
    assert (info.rank, info.world_size, info.local_rank, info.launched) == (2, 4, 0, True)
    with pytest.raises(ValueError, match="inconsistent"):
        ddp.env_info({"WORLD_SIZE": "2", "RANK": "2"})
    assert not ddp.is_distributed() and ddp.rank() == 0 and ddp.world_size() == 1
    assert ddp.all_reduce_mean({"a": torch.tensor(2.0)})["a"] == 2.0
    assert ddp.device_for_rank(torch.device("cpu"), info) == torch.device("cpu")


@pytest.mark.parametrize("value", ["ten", "0", "-5", "inf"])
def test_collective_timeout_env_is_checked(value, monkeypatch):
    monkeypatch.setenv("HPGA_DIST_TIMEOUT_MIN", "90")
    assert ddp._timeout() == datetime.timedelta(minutes=90)
    monkeypatch.setenv("HPGA_DIST_TIMEOUT_MIN", value)
    with pytest.raises(ValueError, match=f"HPGA_DIST_TIMEOUT_MIN .*'{value}'"):
        ddp._timeout()


def test_sliced_noise_draw_averages_to_the_global_loss():
    """Loss of a global batch = mean of the half-batch losses on the sliced global draw."""
    cfg = _cfg(Path("unused"))
    torch.manual_seed(0)
    policy = DiffusionPolicy(cfg, LAYOUT)
    data = _data()
    policy.fit_normalizer(data)
    batch = {k: v[:16] for k, v in data.items()}

    def loss(b, **kw):
        g = torch.Generator().manual_seed(123)
        return policy.compute_loss(b, generator=g, return_terms=True, **kw)

    full, tf = loss(batch)
    halves = [
        loss({k: v[o : o + 8] for k, v in batch.items()}, draw_batch=16, draw_offset=o)
        for o in (0, 8)
    ]
    mean = 0.5 * (halves[0][0] + halves[1][0])
    assert torch.allclose(mean, full, rtol=1e-5, atol=1e-7), (float(mean), float(full))
    frac = 0.5 * (halves[0][1]["dec_frac"] + halves[1][1]["dec_frac"])
    assert torch.allclose(frac, tf["dec_frac"])
    # without the global draw each half would redraw its own noise: a different loss
    own = 0.5 * sum(loss({k: v[o : o + 8] for k, v in batch.items()})[0] for o in (0, 8))
    assert not torch.allclose(own, full, rtol=1e-3)
    with pytest.raises(ValueError, match="draw_offset"):
        loss({k: v[:8] for k, v in batch.items()}, draw_batch=16, draw_offset=9)


# ------------------------------------------------------------------------------ 2 processes
def test_first_step_gradients_match_single_process(two_process_run: Path, one_process_run: Path):
    ref = torch.load(one_process_run / "grads.pt", weights_only=False)["grads"]
    ranks = [
        torch.load(two_process_run / f"grads_rank{r}.pt", weights_only=False) for r in range(WORLD)
    ]
    assert [r["local_batch"] for r in ranks] == [8, 8]
    assert [r["world_size"] for r in ranks] == [2, 2]
    assert set(ranks[0]["grads"]) == set(ref)
    nonzero = 0
    for name, g1 in ref.items():
        g2 = ranks[0]["grads"][name]
        # after the all-reduce both ranks hold bit-identical gradients
        assert torch.equal(g2, ranks[1]["grads"][name]), name
        scale = float(g1.abs().max())
        nonzero += scale > 0
        err = float((g2 - g1).abs().max())
        assert err <= 3e-5 * scale + 1e-7, (name, err, scale)
    assert nonzero > len(ref) // 2  # the comparison is not vacuous


def test_replicas_identical_after_steps(two_process_run: Path):
    ranks = [
        torch.load(two_process_run / f"grads_rank{r}.pt", weights_only=False) for r in range(WORLD)
    ]
    assert all(r["in_sync"] and r["diff"] == 0.0 for r in ranks)
    for k, v in ranks[0]["params"].items():
        assert torch.equal(v, ranks[1]["params"][k]), k


def test_loss_curve_matches_single_process(two_process_run: Path, one_process_run: Path):
    m1 = _metrics(one_process_run / "curve" / "metrics.jsonl")
    m2 = _metrics(two_process_run / "curve" / "metrics.jsonl")
    assert [r["epoch"] for r in m1] == [r["epoch"] for r in m2] == [1, 2, 3]
    for a, b in zip(m1, m2):
        for key in ("loss", "loss_eps", "loss_dec", "dec_frac", "grad_norm"):
            assert abs(a[key] - b[key]) <= 1e-5 * max(1.0, abs(a[key])), (key, a[key], b[key])
    c1 = torch.load(one_process_run / "curve" / "checkpoint.pt", weights_only=False)
    c2 = torch.load(two_process_run / "curve" / "checkpoint.pt", weights_only=False)
    assert c2["distributed"] == {"world_size": 2, "rank": 0}
    assert len(c2["rng_ranks"]) == 2
    # Weights after 9 steps agree to 1e-6, except where the true gradient is exactly zero: the
    # attention key biases (softmax is invariant to them) get rounding-noise gradients of
    # ~1e-10 that differ between the two reduction orders, and Adam's normalisation (eps 1e-8)
    # turns them into updates of ~1e-6 per step.
    g0 = torch.load(one_process_run / "grads.pt", weights_only=False)["grads"]
    n_loose = 0
    for k, v in c1["model"].items():
        d = (v.float() - c2["model"][k].float()).abs()
        if k in g0:
            loose = d > 1e-6
            assert (g0[k].abs()[loose] < 1e-8).all(), (k, float(d.max()))
            assert (d < 1e-3).all(), k
            n_loose += int(loose.sum())
        else:  # buffers (normalizer statistics)
            assert torch.equal(v, c2["model"][k]), k
    assert n_loose < 1e-3 * sum(v.numel() for v in g0.values())


def test_checkpoints_written_by_rank0_only(two_process_run: Path):
    rank0 = (two_process_run / "saves_rank0.txt").read_text().split()
    rank1 = (two_process_run / "saves_rank1.txt").read_text().split()
    assert rank1 == []
    # grads run: 1 epoch; curve: 3 epochs; resumed: 1 + 2 epochs (checkpoint_every=1)
    assert len(rank0) == 1 + 3 + 3
    assert all(p.endswith("checkpoint.pt") for p in rank0)
    for sub in ("grads", "curve", "resumed"):
        assert (two_process_run / sub / "checkpoint.pt").exists()
        assert not list((two_process_run / sub).glob("*.tmp"))


def test_resume_under_ddp_matches_unbroken_run(two_process_run: Path):
    a = torch.load(two_process_run / "curve" / "checkpoint.pt", weights_only=False)
    b = torch.load(two_process_run / "resumed" / "checkpoint.pt", weights_only=False)
    assert a["step"] == b["step"] == 9
    for k, v in a["model"].items():
        assert torch.equal(v, b["model"][k]), k
    for k, v in a["ema"]["model"].items():
        assert torch.equal(v, b["ema"]["model"][k]), k
    la = _metrics(two_process_run / "curve" / "metrics.jsonl")
    lb = _metrics(two_process_run / "resumed" / "metrics.jsonl")
    assert [r["loss"] for r in la] == [r["loss"] for r in lb]


# The CLI's entry point with the collector off, so that what only a collection would free
# outlives train(); the rank then records how many DDP wrappers are still alive (in the
# folder of LIVE_DDP_DIR). One that is alive still holds the gloo group, which can abort the
# process while it shuts down.
_NO_GC_ENTRY = """
import gc, os, sys
from pathlib import Path
from torch.nn.parallel import DistributedDataParallel
from hpga_fast.train.cli import main
gc.disable()
rc = main(sys.argv[1:])
live = sum(isinstance(o, DistributedDataParallel) for o in gc.get_objects())
Path(os.environ["LIVE_DDP_DIR"], f"live_ddp_rank{os.environ['RANK']}.txt").write_text(str(live))
sys.exit(rc)
"""


def test_torchrun_cli_reaches_checkpoint(tmp_path: Path):
    out, logs = tmp_path / "run", tmp_path / "logs"
    entry = tmp_path / "entry.py"
    entry.write_text(_NO_GC_ENTRY)
    env = {k: v for k, v in os.environ.items() if k not in ("RANK", "WORLD_SIZE", "LOCAL_RANK")}
    env["OMP_NUM_THREADS"] = "1"
    env["LIVE_DDP_DIR"] = str(tmp_path)
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        f"--nproc_per_node={WORLD}",
        "--master_addr=127.0.0.1",
        f"--master_port={_free_port()}",
        f"--log-dir={logs}",
        "--redirects=3",
        str(entry),
        # the tiny preset's own batch (32), split across the ranks
        *tiny_argv(out, "--train.batch_size=32", "--train.max_steps_per_epoch=2"),
    ]
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=150)
    rank_logs = {
        r: "".join(
            Path(f).read_text() for f in sorted(glob.glob(f"{logs}/**/{r}/*.log", recursive=True))
        )
        for r in range(WORLD)
    }
    assert proc.returncode == 0, proc.stderr[-3000:] + rank_logs[0][-3000:] + rank_logs[1][-3000:]
    ck = torch.load(out / "checkpoint.pt", weights_only=False)
    assert ck["epoch"] == 1 and ck["step"] == 2
    assert ck["distributed"] == {"world_size": 2, "rank": 0}
    summary = json.loads((out / "summary.json").read_text())
    assert summary["world_size"] == 2
    assert "data parallel: 2 ranks x batch 16 = global batch 32" in rank_logs[0]
    assert "epoch 1/1 done" in rank_logs[0]
    assert " INFO hpga_fast" not in rank_logs[1]  # rank 1 logs warnings only
    # the trainer's DDP wrapper was freed before the group was destroyed, on both ranks
    live = [(tmp_path / f"live_ddp_rank{r}.txt").read_text() for r in range(WORLD)]
    assert live == ["0"] * WORLD
