"""Policies, diffusion schedule, EMA, normalizer, configuration and weight export (CPU)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from hpga_fast.config import (
    NETWORKS,
    PRESET_DIR,
    TASKS,
    from_dict,
    load_config,
    paper_preset,
    tiny_preset,
)
from hpga_fast.policy.ema import EMA
from hpga_fast.policy.normalizer import Normalizer
from hpga_fast.policy.policy import DiffusionPolicy, _masked_first, eta_mask, fixed_decode_rows
from hpga_fast.policy.schedule import NoiseSchedule
from hpga_fast.policy.tokens import TokenLayout, action_to_tokens, tokens_to_action
from hpga_fast.train import synthetic_tensors

LAYOUT = TokenLayout(n_obj=2, n_scalars=1)
_OBS = ("eef_pos", "eef_quat", "gripper", "obj_pos", "obj_quat", "scalars")


def _tiny(network: str, **over) -> object:
    return from_dict(dict(tiny_preset(), network=network, **over))


def _batch(n: int = 12, seed: int = 0) -> dict[str, torch.Tensor]:
    return synthetic_tensors(LAYOUT, n, 2, 16, seed=seed)


# ------------------------------------------------------------------------- networks
@pytest.mark.parametrize("network", NETWORKS)
def test_network_loss_and_predict(network):
    torch.manual_seed(0)
    cfg = _tiny(network)
    policy = DiffusionPolicy(cfg, LAYOUT)
    data = _batch(24)
    policy.fit_normalizer(data)
    batch = {k: v[:8] for k, v in data.items()}
    loss, terms = policy.compute_loss(batch, return_terms=True)
    assert loss.ndim == 0 and torch.isfinite(loss)
    assert torch.allclose(terms["loss"], loss.detach())
    loss.backward()
    grads = [p.grad for p in policy.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)
    if network in ("hpga_u", "hpga_t", "mlp_u", "mlp_t", "trans_u", "trans_t"):
        assert "loss_dec" in terms
        # the encoder receives gradient through the denoiser's condition
        assert any(
            p.grad is not None and p.grad.abs().sum() > 0 for p in policy.encoder.parameters()
        )
    # plain compute_loss returns a Tensor
    assert isinstance(policy.compute_loss(batch), torch.Tensor)
    policy.eval()
    out = policy.predict_action({k: v[:3] for k, v in data.items() if not k.startswith("action")})
    assert out["action_pos"].shape == (3, 16, 3)
    assert out["action_quat"].shape == (3, 16, 4)
    assert out["action_grip"].shape == (3, 16, 1)
    assert torch.allclose(out["action_quat"].norm(dim=-1), torch.ones(3, 16), atol=1e-5)
    assert torch.isfinite(out["action_pos"]).all()
    assert (out["start"], out["end"]) == (1, 9)


def test_ablation_decoder_loss_is_unmasked():
    cfg = _tiny("mlp_u")
    policy = DiffusionPolicy(cfg, LAYOUT)
    data = _batch(16)
    policy.fit_normalizer(data)
    _, terms = policy.compute_loss(data, return_terms=True)
    assert float(terms["dec_frac"]) == 1.0


# ------------------------------------------------------------------------- η mask
def test_eta_mask_selects_exactly_the_last_steps():
    t = torch.arange(100)
    k_thresh = 100 - math.floor(0.25 * 100)
    m = eta_mask(t, 100, 0.25, "denoised")
    # k = K_max - 1 - t is the reverse-step index; exactly k >= K_thresh, i.e. t <= 24
    k = 99 - t
    assert torch.equal(m, k >= k_thresh)
    assert int(m.sum()) == 25 and bool(m[24]) and not bool(m[25])
    m_lit = eta_mask(t, 100, 0.25, "timestep")
    assert torch.equal(m_lit, t >= k_thresh) and int(m_lit.sum()) == 25 and bool(m_lit[75])
    assert int(eta_mask(t, 100, 0.0).sum()) == 0
    assert int(eta_mask(t, 100, 1.0).sum()) == 100
    # floor: eta = 0.255 -> floor(25.5) = 25 steps, not 26
    assert int(eta_mask(t, 100, 0.255).sum()) == 25


@pytest.mark.parametrize("masked_only,sigma", [(True, 6.0), (False, None), (False, 6.0)])
def test_decoder_loss_uses_only_masked_rows(masked_only, sigma):
    torch.manual_seed(0)
    cfg = _tiny(
        "hpga_u",
        diffusion=dict(
            tiny_preset()["diffusion"],
            eta=0.4,
            decode_masked_only=masked_only,
            decode_cap_sigma=sigma,
        ),
    )
    policy = DiffusionPolicy(cfg, LAYOUT)
    data = _batch(64)
    policy.fit_normalizer(data)
    seen = []
    dec = policy.decoder
    policy.decoder = _Recorder(dec, seen)
    g = torch.Generator().manual_seed(123)
    _, terms = policy.compute_loss(data, generator=g, return_terms=True)
    # replay the same draws to know t
    g2 = torch.Generator().manual_seed(123)
    t = torch.randint(0, 100, (64,), generator=g2)
    mask = eta_mask(t, 100, 0.4)
    assert 0 < int(mask.sum()) < 64
    assert abs(float(terms["dec_frac"]) - float(mask.float().mean())) < 1e-7
    if masked_only:
        assert seen == [int(mask.sum())]
        assert "dec_overflow" not in terms
    elif sigma is None:
        assert seen == [64] and "dec_overflow" not in terms
    else:  # fixed shapes, capped: ⌈64·0.4 + 6·√(64·0.4·0.6)⌉ = 50 rows, none of the mask lost
        assert seen == [50] == [policy.decoder_rows(64)]
        assert int(mask.sum()) <= 50 and float(terms["dec_overflow"]) == 0.0
    # the decoder loss equals the masked per-sample MSE recomputed by hand
    # (diffused in the latent scale, decoded in geometric units, averaged over the 8 diffused
    # components of each step like the ε-MSE)
    nb = policy.normalizer.normalize_dict(data)
    x_a = action_to_tokens(nb["action_pos"], nb["action_quat"], nb["action_grip"])
    x0 = policy.latent.normalize(x_a)
    noise = torch.randn(x0.shape, generator=g2)
    policy.decoder = dec
    with torch.no_grad():
        cond = policy._encode_obs(nb)
        x_t = policy.schedule.add_noise(x0, noise, t)
        pin_mask, _ = policy._pinned()  # active_blades_only (default): constants stay pinned
        x_t = torch.where(pin_mask, x_t, x0)
        eps = policy._denoise(x_t.reshape(64, 16, -1), t, cond).reshape(x0.shape)
        z0 = policy.schedule.predict_x0(x_t, eps, t)
        z0 = torch.where(pin_mask, z0, x0).clamp(-1, 1)
        sq = (dec(policy.latent.unnormalize(z0)) - x_a).pow(2)  # (64, 16, 3, 16)
        per = sq[:, :, pin_mask].mean((1, 2))
        expect = (per * mask.float()).sum() / 64
        eps_mse = (eps - noise).pow(2)[:, :, pin_mask].mean()
    assert int(pin_mask.sum()) == 8
    assert torch.allclose(terms["loss_dec"], expect, rtol=1e-4, atol=1e-7)
    assert torch.allclose(terms["loss_eps"], eps_mse, rtol=1e-5, atol=1e-8)


@pytest.mark.parametrize(
    "batch,share,sigma,expect",
    [
        (256, 0.25, 6.0, 106),  # 64 + 6·6.93 = 105.6
        (256, 0.25, None, 256),
        (256, 1.0, 6.0, 256),
        (256, 0.0, 6.0, 0),
        (16, 0.5, 6.0, 16),  # clipped to the batch
        (7, 0.25, 0.0, 2),  # ⌈1.75⌉
        (0, 0.25, 6.0, 0),
    ],
)
def test_fixed_decode_rows(batch, share, sigma, expect):
    assert fixed_decode_rows(batch, share, sigma) == expect


@pytest.mark.parametrize("n", [0, 1, 2, 13, 64])
def test_masked_first_is_a_stable_partition(n):
    g = torch.Generator().manual_seed(n)
    for mask in (
        torch.rand(n, generator=g) < 0.3,
        torch.ones(n, dtype=torch.bool),
        torch.zeros(n, dtype=torch.bool),
    ):
        order = _masked_first(mask)
        inside = torch.nonzero(mask).squeeze(-1)
        outside = torch.nonzero(~mask).squeeze(-1)
        assert torch.equal(order, torch.cat([inside, outside]))


def test_capped_decode_matches_masked_decode_in_loss_and_every_grad():
    """Fixed shapes with the cap give the masked-only loss and the same gradient everywhere."""
    data = _batch(48, seed=3)
    results = []
    for masked_only in (True, False):
        torch.manual_seed(0)
        cfg = _tiny(
            "hpga_u",
            diffusion=dict(tiny_preset()["diffusion"], eta=0.3, decode_masked_only=masked_only),
        )
        policy = DiffusionPolicy(cfg, LAYOUT)
        policy.fit_normalizer(data)
        assert masked_only or policy.decoder_rows(48) < 48
        runs = []
        for seed in (5, 6):  # fresh draws; .grad cleared in between
            policy.zero_grad(set_to_none=True)
            loss, terms = policy.compute_loss(
                data, generator=torch.Generator().manual_seed(seed), return_terms=True
            )
            loss.backward()
            grads = {k: p.grad.clone() for k, p in policy.named_parameters() if p.grad is not None}
            runs.append((loss.detach(), terms, grads))
        results.append(runs)
    for (l_m, t_m, g_m), (l_c, t_c, g_c) in zip(*results, strict=True):
        assert 0.0 < float(t_m["dec_frac"]) < 1.0 and float(t_c["dec_overflow"]) == 0.0
        assert torch.allclose(l_m, l_c, rtol=1e-6, atol=0.0)
        assert torch.allclose(t_m["loss_dec"], t_c["loss_dec"], rtol=1e-5, atol=1e-9)
        assert g_m.keys() == g_c.keys() and any("decoder" in k for k in g_m)
        for k in g_m:
            err = (g_m[k] - g_c[k]).norm() / g_m[k].norm().clamp_min(1e-30)
            assert err < 1e-5, (k, float(err))


def test_capped_decode_counts_the_masked_rows_it_leaves_out():
    torch.manual_seed(0)
    cfg = _tiny(
        "hpga_u",
        diffusion=dict(
            tiny_preset()["diffusion"], eta=0.5, decode_masked_only=False, decode_cap_sigma=0.0
        ),
    )
    policy = DiffusionPolicy(cfg, LAYOUT)
    data = _batch(16)
    policy.fit_normalizer(data)
    assert policy.decoder_rows(16) == 8
    seen = []
    policy.decoder = _Recorder(policy.decoder, seen)
    overflowed = 0
    for seed in range(20):
        _, terms = policy.compute_loss(
            data, generator=torch.Generator().manual_seed(seed), return_terms=True
        )
        count = round(float(terms["dec_frac"]) * 16)
        assert float(terms["dec_overflow"]) == max(0, count - 8)
        overflowed += count > 8
    assert seen == [8] * 20
    assert overflowed > 0  # the cap did bind in some draws, so the counting was exercised


@pytest.mark.parametrize("bad", [-1.0, float("nan"), float("inf"), "abc"])
def test_decode_cap_sigma_rejects_bad_values(bad):
    with pytest.raises(ValueError, match="decode_cap_sigma"):
        _tiny("hpga_u", diffusion=dict(tiny_preset()["diffusion"], decode_cap_sigma=bad))


def test_decode_cap_sigma_from_the_command_line():
    def sigma(flag):
        return load_config(["--preset=tiny", flag]).diffusion.decode_cap_sigma

    assert sigma("--diffusion.decode_cap_sigma=null") is None
    assert sigma("--diffusion.decode_cap_sigma=4") == 4.0


class _Recorder(torch.nn.Module):
    def __init__(self, inner, seen):
        super().__init__()
        self.inner = inner
        self.seen = seen

    def forward(self, x):
        self.seen.append(int(x.shape[0]))
        return self.inner(x)


# ------------------------------------------------------------------------- schedule / EMA
def _oracle_eps(s: NoiseSchedule, x0: torch.Tensor):
    """The exact ε of x_t for a known clean sample x0 (B, ...)."""

    def eps(x, tt):
        a = s.alpha_bars[tt].float().view(-1, *([1] * (x0.dim() - 1)))
        return (x - a.sqrt() * x0) / (1 - a).sqrt()

    return eps


def _oracle_sample(s, x0, method, steps, seed, **kw):
    """Sample with the oracle ε network of ``x0`` (CPU, fp32, seeded)."""
    gen = torch.Generator().manual_seed(seed)
    return s.sample(
        _oracle_eps(s, x0), tuple(x0.shape), "cpu", torch.float32, method, steps, gen, **kw
    )


def test_schedule_forward_inverse_and_oracle_sampling():
    s = NoiseSchedule(100, "squaredcos_cap_v2", clip_sample=True)
    ab = s.alpha_bars
    assert (ab[1:] < ab[:-1]).all() and ab[0] < 1 and ab[-1] > 0
    x0 = torch.rand(5, 16, 3) * 1.6 - 0.8
    eps = torch.randn_like(x0)
    t = torch.tensor([0, 10, 50, 90, 99])
    xt = s.add_noise(x0, eps, t)
    assert torch.allclose(s.predict_x0(xt, eps, t), x0, atol=1e-3)
    # An oracle ε network recovers x0 with DDIM (deterministic) and DDPM (last step is exact).
    for method, steps in (("ddim", 10), ("ddpm", 100), ("ddpm", 20)):
        out = _oracle_sample(s, x0, method, steps, seed=0)
        assert torch.allclose(out, x0, atol=1e-4), method
    assert s.inference_timesteps(10, "ddim") == [90, 80, 70, 60, 50, 40, 30, 20, 10, 0]
    with pytest.raises(ValueError, match="101"):
        s.inference_timesteps(101, "ddim")


@pytest.mark.parametrize("n", [1, 7, 10, 16, 20, 99, 100])
@pytest.mark.parametrize("method", ["ddim", "ddpm"])
def test_trailing_spacing(n, method):
    s = NoiseSchedule(100)
    ts = s.inference_timesteps(n, method, "trailing")
    assert len(ts) == len(set(ts)) == n
    assert ts[0] == 99 and ts == sorted(ts, reverse=True) and ts[-1] >= 0
    lead = s.inference_timesteps(n, method, "leading")
    assert len(lead) == n and lead[-1] == 0
    if n == 100:
        assert ts == lead == list(range(99, -1, -1))
    else:
        assert lead[0] < 99  # the leading chain starts short of K_max − 1
    x0 = torch.randn(3, 4, 2, generator=torch.Generator().manual_seed(n))
    out = _oracle_sample(s, x0, method, n, seed=1, spacing="trailing")
    assert torch.allclose(out, x0.clamp(-1, 1), atol=1e-4)


def test_bad_spacing_is_rejected():
    with pytest.raises(ValueError, match="'middle'"):
        NoiseSchedule(100).inference_timesteps(10, "ddim", "middle")


def test_ema_decay_schedule():
    m = torch.nn.Linear(2, 2)
    ema = EMA(m, power=0.75, max_value=0.9999)
    assert ema.get_decay(0) == 0.0 and ema.get_decay(1) == 0.0
    assert abs(ema.get_decay(11) - (1 - 11**-0.75)) < 1e-12
    assert ema.get_decay(10**9) == 0.9999
    with torch.no_grad():
        m.weight.fill_(1.0)
    ema.step(m)  # decay 0: copy
    assert torch.equal(ema.model.weight, m.weight)


def test_ema_step_matches_the_per_tensor_formula():
    torch.manual_seed(0)
    m = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.BatchNorm1d(4), torch.nn.Linear(4, 2))
    m[2].bias.requires_grad_(False)  # frozen parameters are copied, not averaged
    ema = EMA(m, power=0.75, max_value=0.9999)
    ref = {k: v.clone() for k, v in ema.model.state_dict().items()}
    for step in range(4):
        with torch.no_grad():
            for p in m.parameters():
                p.add_(torch.randn_like(p))
            m[1].running_mean.add_(1.0)
        d = ema.get_decay(step)
        ema.step(m)
        assert ema.decay == d
        for k, v in m.state_dict().items():
            frozen = k == "2.bias"
            if d == 0.0 or frozen or not v.is_floating_point() or "running" in k:
                ref[k] = v.clone()
            else:
                ref[k] = d * ref[k] + (1 - d) * v
        for k, v in ema.model.state_dict().items():
            assert torch.allclose(v, ref[k], atol=1e-6, rtol=0), (step, k)


# ------------------------------------------------------------------------- normalizer / tokens
def test_multivector_normalizer_is_a_similarity():
    data = _batch(50)
    n = Normalizer("multivector", LAYOUT.feature_shapes())
    n.fit(data)
    inv = n.action_pos__inv_scale
    assert torch.allclose(inv, inv[0].expand(3)) and torch.equal(n.eef_pos__inv_scale, inv)
    assert torch.equal(n.obj_pos__inv_scale, inv.expand(2, 3))
    allp = torch.cat(
        [n.normalize(k, data[k]).reshape(-1, 3) for k in ("eef_pos", "obj_pos", "action_pos")]
    )
    assert allp.abs().max() <= 1 + 1e-6 and allp.abs().max() > 0.99
    q = n.normalize("action_quat", data["action_quat"])
    assert torch.equal(q, data["action_quat"])
    back = n.unnormalize("action_pos", n.normalize("action_pos", data["action_pos"]))
    assert torch.allclose(back, data["action_pos"], atol=1e-6)
    flat = Normalizer("minmax", LAYOUT.feature_shapes())
    flat.fit(data)
    assert not torch.allclose(flat.action_pos__inv_scale, flat.action_pos__inv_scale[0])


def test_token_round_trip():
    d = _batch(4)
    x = action_to_tokens(d["action_pos"], d["action_quat"], d["action_grip"])
    assert x.shape == (4, 16, 3, 16)
    back = tokens_to_action(x)
    assert torch.allclose(back["action_pos"], d["action_pos"], atol=1e-6)
    assert torch.allclose(back["action_quat"], d["action_quat"], atol=1e-6)
    assert torch.allclose(back["action_grip"], d["action_grip"])


# ------------------------------------------------------------------------- config
def test_unknown_key_rejected_naming_it():
    with pytest.raises(ValueError, match="train.epochz"):
        load_config(["--train.epochz=3"])
    with pytest.raises(ValueError, match="'bogus'"):
        from_dict({"bogus": 1})
    with pytest.raises(ValueError, match="model.unet.kernel"):
        from_dict({"model": {"unet": {"kernel": 3}}})


def test_bad_value_rejected_quoting_it():
    with pytest.raises(ValueError, match="-3"):
        load_config(["--train.epochs=-3"])
    with pytest.raises(ValueError, match="'hpga_x'"):
        load_config(["--network=hpga_x"])
    with pytest.raises(ValueError, match="'fast'"):
        load_config(["--train.batch_size=fast"])
    with pytest.raises(ValueError, match="1.5"):
        load_config(["--diffusion.eta=1.5"])
    with pytest.raises(ValueError, match="'nope'"):
        load_config(["--preset=nope"])
    with pytest.raises(ValueError, match="'tf16' for 'train.fp32_precision'"):
        load_config(["--train.fp32_precision=tf16"])
    assert load_config(["--train.fp32_precision=ieee"]).train.fp32_precision == "ieee"


def test_config_layers_and_types():
    cfg = load_config(
        [
            "--preset=stack_hpga_u",
            "--train.epochs=3",
            "--train.lr=3e-4",
            "--model.unet.down_dims=[32,64]",
            "--resume",
        ]
    )
    assert cfg.task == "stack" and cfg.train.epochs == 3 and cfg.train.lr == 3e-4
    assert cfg.model.unet.down_dims == [32, 64] and cfg.resume is True
    assert cfg.model.encoder.num_blocks == 2  # from the preset
    again = from_dict(yaml.safe_load(cfg.to_yaml()))
    assert again == cfg


def test_preset_files_match_generator():
    for task in TASKS:
        for net in NETWORKS:
            path = PRESET_DIR / f"{task}_{net}.yaml"
            assert yaml.safe_load(path.read_text()) == paper_preset(task, net), path
            from_dict(paper_preset(task, net))
    assert yaml.safe_load((PRESET_DIR / "tiny.yaml").read_text()) == tiny_preset()


# ------------------------------------------------------------------------- parameter counts
def _count(task: str, net: str) -> int:
    from hpga_fast.envs import TASKS as SPECS

    spec = SPECS[task]
    layout = TokenLayout(n_obj=len(spec.objects), n_scalars=len(spec.extra_scalars))
    with torch.device("meta"):
        p = DiffusionPolicy(from_dict(paper_preset(task, net)), layout)
    return p.parameter_counts()["total"]


@pytest.mark.parametrize("task", TASKS)
def test_paper_parameter_counts_matched(task):
    unet, hu = _count(task, "unet"), _count(task, "hpga_u")
    trans, ht = _count(task, "transformer"), _count(task, "hpga_t")
    assert 21e6 <= unet <= 24e6 and 21e6 <= hu <= 24e6, (unet, hu)
    assert 34e6 <= trans <= 38e6 and 34e6 <= ht <= 38e6, (trans, ht)
    assert abs(hu / unet - 1) < 0.05, (hu, unet)
    assert abs(ht / trans - 1) < 0.05, (ht, trans)


# ------------------------------------------------------------------------- rollout policy
@pytest.mark.parametrize("network", ["hpga_u", "unet"])
def test_rollout_policy_act_batch_rows_are_independent(tmp_path: Path, network):
    from hpga_fast.eval import RolloutPolicy

    cfg = _tiny(network)
    policy = DiffusionPolicy(cfg, LAYOUT)
    data = _batch(20)
    policy.fit_normalizer(data)
    policy.save_pretrained(tmp_path)
    rp = RolloutPolicy(tmp_path, threads=None, sampler="ddpm", steps=3)

    def history(i: int, length: int) -> list[dict]:
        # per-step observation dicts (extract_obs format) from sample i of the synthetic data
        return [
            {k: data[k][i, min(j, data[k].shape[1] - 1)].numpy() for k in _OBS}
            for j in range(length)
        ]

    hs = [history(0, 1), history(1, 3), history(2, 2)]
    rp.gen.manual_seed(7)
    a = rp.act_batch(hs)
    assert len(a) == 3
    for c in a:
        assert c.shape == (rp.policy.h_a, 7) and np.isfinite(c).all()
    # changing the last episode's observations leaves the other rows as they were (same noise)
    rp.gen.manual_seed(7)
    b = rp.act_batch(hs[:2] + [history(5, 2)])
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert not np.allclose(a[2], b[2])
    # act() is a batch of one
    rp.gen.manual_seed(3)
    single = rp.act(hs[1])
    assert single.shape == (rp.policy.h_a, 7) and np.isfinite(single).all()
