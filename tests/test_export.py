"""Export folders: ``save_pretrained`` / ``from_pretrained`` in the standard layout (read back by
plain ``safetensors`` and ``json``), sharding through the standard index, bfloat16 storage with
float32 buffers, no overwrite unasked, and the older ``policy.json`` layout still loading."""

from __future__ import annotations

import dataclasses
import json
import math
import os
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file

from hpga_fast.config import from_dict, tiny_preset
from hpga_fast.eval import resolve_export_dir
from hpga_fast.policy.export import load_weights, read_config, read_meta
from hpga_fast.policy.policy import DiffusionPolicy, load_policy
from hpga_fast.policy.tokens import TokenLayout
from hpga_fast.train import synthetic_tensors

LAYOUT = TokenLayout(n_obj=2, n_scalars=1)


def _policy(network: str) -> tuple[DiffusionPolicy, dict[str, torch.Tensor]]:
    torch.manual_seed(0)
    policy = DiffusionPolicy(from_dict(dict(tiny_preset(), network=network)), LAYOUT)
    data = synthetic_tensors(LAYOUT, 16, 2, 16, seed=0)
    policy.fit_normalizer(data)
    with torch.no_grad():  # a trained-looking decoder (it starts as the identity: zeros)
        for p in policy.parameters():
            p.add_(0.01 * torch.randn_like(p))
    return policy.eval(), {k: v[:6] for k, v in data.items()}


def _loss(policy: DiffusionPolicy, batch: dict[str, torch.Tensor]) -> torch.Tensor:
    with torch.no_grad():
        return policy.compute_loss(batch, generator=torch.Generator().manual_seed(3))


def _weight_files(d: Path) -> list[Path]:
    index = d / "model.safetensors.index.json"
    if index.is_file():
        names = sorted(set(json.loads(index.read_text())["weight_map"].values()))
        return [d / n for n in names]
    return [d / "model.safetensors"]


def _assert_standard_readable(d: Path, policy: DiffusionPolicy) -> dict[str, torch.Tensor]:
    """Plain safetensors + json read the folder; names and shapes are the policy's state dict."""
    meta = json.loads((d / "config.json").read_text())
    assert meta["config"] == json.loads(json.dumps(policy.cfg.to_dict()))
    assert meta["layout"] == dataclasses.asdict(LAYOUT)
    assert meta["parameter_counts"] == policy.parameter_counts()
    raw: dict[str, torch.Tensor] = {}
    for f in _weight_files(d):
        part = load_file(str(f))
        assert not set(part) & set(raw), f  # no tensor in two files
        raw.update(part)
    ref = policy.state_dict()
    assert sorted(raw) == sorted(ref)
    assert all(tuple(raw[k].shape) == tuple(v.shape) for k, v in ref.items())
    return raw


@pytest.mark.parametrize("network", ["unet", "hpga_u"])
def test_round_trip_is_bit_identical(tmp_path: Path, network: str):
    policy, batch = _policy(network)
    d = policy.save_pretrained(tmp_path / "ex")
    assert sorted(p.name for p in d.iterdir()) == ["config.json", "model.safetensors"]
    raw = _assert_standard_readable(d, policy)
    assert all(v.dtype == torch.float32 for v in raw.values() if v.is_floating_point())
    again = DiffusionPolicy.from_pretrained(d)
    assert not again.training and again.network == network
    ref, got = policy.state_dict(), again.state_dict()
    assert sorted(got) == sorted(ref)
    for k, v in ref.items():
        assert got[k].dtype == v.dtype and torch.equal(got[k], v), k
    assert torch.equal(_loss(again, batch), _loss(policy, batch))
    assert read_config(d) == policy.cfg


def test_sharded_export_uses_the_standard_index(tmp_path: Path):
    policy, batch = _policy("hpga_u")
    shard_mib = 0.3  # a quarter MiB header margin leaves 50 kB: many shards, some one tensor
    d = policy.save_pretrained(tmp_path / "ex", shard_mib=shard_mib)
    index = json.loads((d / "model.safetensors.index.json").read_text())
    files = _weight_files(d)
    assert len(files) > 2 and not (d / "model.safetensors").exists()
    n = len(files)
    assert [f.name for f in files] == [
        f"model-{i:05d}-of-{n:05d}.safetensors" for i in range(1, n + 1)
    ]
    raw = _assert_standard_readable(d, policy)
    assert set(index["weight_map"]) == set(raw)
    for f in files:  # each tensor where the index says; a file over the limit holds one tensor
        names = load_file(str(f)).keys()
        assert all(index["weight_map"][k] == f.name for k in names)
        assert f.stat().st_size <= shard_mib * 2**20 or len(names) == 1, f
    total = sum(v.numel() * v.element_size() for v in raw.values())
    assert index["metadata"]["total_size"] == total
    big = max(raw.values(), key=lambda v: v.numel())
    assert big.numel() * 4 > (shard_mib * 2**20 - 256 * 1024)  # the case "one tensor, own shard"
    again = load_policy(d)
    for k, v in policy.state_dict().items():
        assert torch.equal(again.state_dict()[k], v), k
    assert torch.equal(_loss(again, batch), _loss(policy, batch))


def test_bfloat16_parameters_float32_buffers(tmp_path: Path):
    policy, _ = _policy("hpga_u")
    d = policy.save_pretrained(tmp_path / "ex", dtype="bfloat16")
    raw = load_file(str(d / "model.safetensors"))
    params = dict(policy.named_parameters())
    buffers = dict(policy.named_buffers())
    assert any(k.startswith("latent.") for k in buffers) and any("normalizer" in k for k in buffers)
    for k, v in raw.items():
        if k in params:
            assert v.dtype == torch.bfloat16, k
        elif buffers[k].is_floating_point():
            assert v.dtype == torch.float32 and torch.equal(v, buffers[k]), k
    assert json.loads((d / "config.json").read_text())["param_dtype"] == "bfloat16"
    again = load_policy(d)
    for k, v in again.state_dict().items():
        assert v.dtype == policy.state_dict()[k].dtype
        if k in params:
            assert torch.equal(v, params[k].detach().to(torch.bfloat16).float()), k


def test_no_overwrite_unasked_and_a_replaced_export_keeps_no_stale_file(
    tmp_path: Path, monkeypatch
):
    policy, _ = _policy("unet")
    d = policy.save_pretrained(tmp_path / "ex", shard_mib=0.3, extra={"epoch": 1})
    before = {p.name: p.read_bytes() for p in d.iterdir()}
    with pytest.raises(FileExistsError, match="is not empty"):
        policy.save_pretrained(d, extra={"epoch": 2})
    assert {p.name: p.read_bytes() for p in d.iterdir()} == before
    policy.save_pretrained(d, extra={"epoch": 2}, overwrite=True)  # one file now
    assert sorted(p.name for p in d.iterdir()) == ["config.json", "model.safetensors"]
    assert read_meta(d)["epoch"] == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ex"]  # no temp or old folder left
    (tmp_path / "empty").mkdir()
    monkeypatch.chdir(tmp_path / "empty")
    policy.save_pretrained(".")  # an empty folder is no export to protect; "." is a folder too
    assert read_meta(tmp_path / "empty") and load_weights(tmp_path / "empty")
    with pytest.raises(ValueError, match="written by save_pretrained itself"):
        policy.save_pretrained(tmp_path / "x", extra={"layout": {}})
    assert not (tmp_path / "x").exists()


def test_a_failed_swap_keeps_the_previous_export(tmp_path: Path, monkeypatch):
    import hpga_fast.policy.export as ex

    policy, _ = _policy("unet")
    d = policy.save_pretrained(tmp_path / "ex", extra={"epoch": 1})
    real = os.replace

    def replace(src, dst):  # the new folder cannot be renamed into place
        if ".tmp-" in Path(src).name:
            raise OSError("disk trouble")
        real(src, dst)

    monkeypatch.setattr(ex.os, "replace", replace)
    with pytest.raises(OSError, match="disk trouble"):
        policy.save_pretrained(d, extra={"epoch": 2}, overwrite=True)
    assert read_meta(d)["epoch"] == 1 and sorted(p.name for p in tmp_path.iterdir()) == ["ex"]


def test_damaged_files_are_named(tmp_path: Path):
    policy, _ = _policy("unet")
    d = policy.save_pretrained(tmp_path / "one")
    w = d / "model.safetensors"
    w.write_bytes(w.read_bytes()[:200])
    with pytest.raises(ValueError, match=f"export shard '{w}' is unreadable or truncated"):
        load_policy(d)
    d = policy.save_pretrained(tmp_path / "many", shard_mib=0.3)
    gone = _weight_files(d)[1]
    gone.unlink()
    with pytest.raises(ValueError, match=f"shard '{gone.name}' listed in model.safetensors.index"):
        load_policy(d)
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "config.json").write_text('{"config": {"network": "nope"}}')
    with pytest.raises(ValueError, match="config.json' holds an invalid config"):
        load_policy(tmp_path / "bad")


# ------------------------------------------------------------------------- the older layout
def _write_old_export(policy: DiffusionPolicy, out: Path, shard_mib: float, epoch: int) -> None:
    """The layout exports had before 2026-12-18 (its writer lives on only here): config.yaml,
    policy.json, and shards in which a tensor over the budget is cut along dim 0 into
    ``name@@part{i}`` pieces (a single row over it flattened first)."""
    out.mkdir(parents=True)
    budget = int(shard_mib * 2**20)
    pieces, shapes = [], {}
    for name, t in policy.state_dict().items():
        t = t.detach().contiguous()
        nbytes = t.numel() * t.element_size()
        if nbytes <= budget or t.dim() == 0:
            pieces.append((name, t))
            continue
        shapes[name] = list(t.shape)
        if t.shape[0] <= 1:
            t = t.reshape(-1)
        rows = max(1, budget // max(nbytes // t.shape[0], 1))
        n = math.ceil(t.shape[0] / rows)
        pieces += [(f"{name}@@part{i}", t[i * rows : (i + 1) * rows]) for i in range(n)]
    shards: list[dict[str, torch.Tensor]] = [{}]
    size = 0
    for name, t in pieces:
        nb = t.numel() * t.element_size()
        if size + nb > budget and shards[-1]:
            shards.append({})
            size = 0
        shards[-1][name] = t.clone()
        size += nb
    files = [f"model-{i + 1:05d}-of-{len(shards):05d}.safetensors" for i in range(len(shards))]
    for f, sd in zip(files, shards):
        save_file(sd, str(out / f), metadata={"format": "pt"})
    meta = {
        "shards": files,
        "param_dtype": "float32",
        "shapes": shapes,
        "layout": dataclasses.asdict(policy.layout),
        "parameter_counts": policy.parameter_counts(),
        "epoch": epoch,
    }
    (out / "policy.json").write_text(json.dumps(meta))
    (out / "config.yaml").write_text(policy.cfg.to_yaml())


def test_old_layout_still_loads(tmp_path: Path):
    policy, batch = _policy("hpga_u")
    run = tmp_path / "run"
    _write_old_export(policy, run / "export", shard_mib=0.05, epoch=7)
    d = run / "export"
    assert any("@@part" in k for f in d.glob("*.safetensors") for k in load_file(str(f)))
    assert resolve_export_dir(run) == d and resolve_export_dir(d) == d
    assert read_meta(d)["epoch"] == 7 and read_config(d) == policy.cfg
    state = load_weights(d)
    for k, v in policy.state_dict().items():
        assert torch.equal(state[k], v), k
    again = load_policy(d)
    assert torch.equal(_loss(again, batch), _loss(policy, batch))
    # both layouts side by side: resolve_export_dir takes the new one too
    new = policy.save_pretrained(tmp_path / "new" / "export")
    assert resolve_export_dir(tmp_path / "new") == new
