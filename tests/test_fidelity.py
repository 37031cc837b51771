"""hPGA-DP as the paper builds it: the diffused latent's scale, the identity decoder, the loss
weights, the flat ablation codecs and the samplers against diffusers' schedulers (CPU)."""

from __future__ import annotations

import diffusers
import pytest
import torch

from hpga_fast.config import from_dict, tiny_preset
from hpga_fast.policy.normalizer import LatentScaler
from hpga_fast.policy.policy import DiffusionPolicy
from hpga_fast.policy.schedule import NoiseSchedule
from hpga_fast.policy.tokens import (
    TokenLayout,
    action_blade_mask,
    action_constants,
    action_to_tokens,
)
from hpga_fast.train import synthetic_tensors

LAYOUT = TokenLayout(n_obj=1, n_scalars=0)


def _policy(network: str, **diffusion) -> DiffusionPolicy:
    torch.manual_seed(0)
    cfg = from_dict(
        dict(
            tiny_preset(), network=network, diffusion=dict(tiny_preset()["diffusion"], **diffusion)
        )
    )
    return DiffusionPolicy(cfg, LAYOUT)


def _data(n: int = 40, seed: int = 1) -> dict[str, torch.Tensor]:
    return synthetic_tensors(LAYOUT, n, 2, 16, seed=seed)


# ----------------------------------------------------------------- the latent's own scale
def test_latent_scaler_spans_unit_box_and_round_trips():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(97, 5, 3, 16, generator=g, dtype=torch.float64) * torch.linspace(0.01, 3, 16)
    x[..., 14] = 1.0  # a constant component (a point's e123)
    sc = LatentScaler((3, 16)).double()
    sc.fit(x)
    z = sc.normalize(x)
    flat = z.reshape(-1, 3, 16)
    varying = torch.ones(3, 16, dtype=torch.bool)
    varying[:, 14] = False
    assert torch.allclose(flat.amax(0)[varying], torch.ones(()).double(), atol=1e-12)
    assert torch.allclose(flat.amin(0)[varying], -torch.ones(()).double(), atol=1e-12)
    assert torch.equal(z[..., 14], torch.zeros_like(z[..., 14]))  # constants map to 0
    assert torch.allclose(sc.unnormalize(z), x, rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="empty"):
        sc.fit(x[:0])


def test_rotor_blades_fill_the_unit_box_only_with_the_latent_scale():
    data = _data()
    on, off = _policy("hpga_u"), _policy("hpga_u", latent_norm=False)
    assert off.latent is None
    for p in (on, off):
        p.fit_normalizer(data)
    nb = on.normalizer.normalize_dict(data)
    x_a = action_to_tokens(nb["action_pos"], nb["action_quat"], nb["action_grip"])
    rotor = x_a[..., 1, [0, 8, 9, 10]]
    z = on._to_latent(x_a)[..., 1, [0, 8, 9, 10]]
    assert torch.allclose(z.amax((0, 1)), torch.ones(4), atol=1e-5)
    assert torch.allclose(z.amin((0, 1)), -torch.ones(4), atol=1e-5)
    assert torch.equal(off._to_latent(x_a), x_a)
    assert float((rotor.amax((0, 1)) - rotor.amin((0, 1))).min()) < 2.0 - 1e-3


class _Spy(torch.nn.Module):
    def __init__(self, inner, seen):
        super().__init__()
        self.inner, self.seen = inner, seen

    def forward(self, x):
        self.seen.append(x.detach().clone())
        return self.inner(x)


@pytest.mark.parametrize("network", ["hpga_u", "hpga_t"])
def test_encoder_and_decoder_see_geometric_units(network):
    policy = _policy(network, eta=1.0)
    data = _data()
    policy.fit_normalizer(data)
    enc_in, dec_in = [], []
    policy.encoder, policy.decoder = _Spy(policy.encoder, enc_in), _Spy(policy.decoder, dec_in)
    batch = {k: v[:6] for k, v in data.items()}
    policy.compute_loss(batch, generator=torch.Generator().manual_seed(0))
    out = policy.predict_action(batch, generator=torch.Generator().manual_seed(1))
    assert len(enc_in) == 2 and len(dec_in) == 2
    # the encoder input is the embedded observation: points carry e123 = 1 exactly
    for x in enc_in:
        assert torch.equal(x[..., 0, 14], torch.ones_like(x[..., 0, 14]))
    # the decoder input is back in geometric units: the pinned constants (e123 = 1, zeros)
    # there, not their latent images (0)
    const = ~action_blade_mask()
    for x in dec_in:
        assert torch.allclose(x[..., const], action_constants()[const].expand_as(x[..., const]))
        assert torch.allclose(x[..., 0, 14], torch.ones_like(x[..., 0, 14]))
    # and the sampled actions are unit quaternions in env units
    q = out["action_quat"]
    assert torch.allclose(q.norm(dim=-1), torch.ones(q.shape[:-1]), atol=1e-5)


# ------------------------------------------------------------ the decoder starts as identity
@pytest.mark.parametrize("network", ["hpga_u", "hpga_t", "mlp_u", "mlp_t", "trans_u", "trans_t"])
def test_decoder_is_identity_at_initialisation(network):
    policy = _policy(network)
    shape = (5, 16, 3, 16) if network.startswith("hpga") else (5, 16, 8)
    x = torch.randn(shape)
    assert torch.equal(policy.decoder(x), x)


def test_random_decoder_init_still_available_and_differs():
    torch.manual_seed(0)
    base = tiny_preset()
    cfg = from_dict(
        dict(base, network="hpga_u", model=dict(base["model"], decoder_identity_init=False))
    )
    policy = DiffusionPolicy(cfg, LAYOUT)
    x = torch.randn(5, 16, 3, 16)
    assert not torch.allclose(policy.decoder(x), x)


def test_decoded_constant_blades_are_repinned():
    policy = _policy("hpga_u")
    policy.fit_normalizer(_data())
    x = torch.randn(4, 16, 3, 16)
    y = policy._repin(x)
    mask = action_blade_mask()
    assert torch.equal(y[..., mask], x[..., mask])
    assert torch.equal(y[..., 0, 14], torch.ones(4, 16))
    assert float(y[..., ~mask].abs().sum()) == 16 * 4  # e123 = 1, every other constant 0


# --------------------------------------------------------- the two loss terms' components
def test_decoder_loss_over_all_components_is_the_old_weighting():
    data = _data(24)
    losses = {}
    for over in ("diffused", "all"):
        p = _policy("hpga_u", eta=1.0, decoder_loss_over=over)
        p.fit_normalizer(data)
        with torch.no_grad():
            p.decoder.net.linear_out.coeffs.normal_()  # a decoder with a non-zero error
        _, terms = p.compute_loss(
            data, generator=torch.Generator().manual_seed(3), return_terms=True
        )
        losses[over] = float(terms["loss_dec"])
    # the constant blades decode with an error too, so "all" is not "diffused" × 8/48 exactly;
    # but it averages over 48 components per step instead of 8
    assert losses["diffused"] != pytest.approx(losses["all"], rel=1e-3)
    with pytest.raises(ValueError, match="decoder_loss_over"):
        _policy("hpga_u", decoder_loss_over="some")


# ------------------------------------------------------------- the ablations' flat codecs
@pytest.mark.parametrize("network", ["mlp_u", "trans_t"])
def test_ablation_codecs_work_on_flat_vectors(network):
    policy = _policy(network)
    assert policy.normalizer.mode == "minmax"  # per-dimension scaling, as the flat baselines
    data = _data()
    policy.fit_normalizer(data)
    enc_in, dec_in = [], []
    policy.encoder, policy.decoder = _Spy(policy.encoder, enc_in), _Spy(policy.decoder, dec_in)
    batch = {k: v[:6] for k, v in data.items()}
    loss, terms = policy.compute_loss(batch, return_terms=True)
    assert torch.isfinite(loss) and "loss_dec" in terms
    assert enc_in[0].shape == (6, 2, LAYOUT.flat_obs_dim)
    assert dec_in[0].shape == (6, 16, 8)
    assert float(enc_in[0].abs().max()) <= 1.0 + 1e-5  # minmax-normalised flat state
    out = policy.predict_action(batch)
    assert out["action_pos"].shape == (6, 16, 3)


# ---------------------------------------------------- samplers against diffusers' oracle
@pytest.mark.parametrize("method", ["ddim", "ddpm"])
@pytest.mark.parametrize("n", [10, 50, 100])
@pytest.mark.parametrize("clip", [True, False])
def test_sampler_steps_match_diffusers(method, n, clip):
    k = 100
    ours = NoiseSchedule(k, "squaredcos_cap_v2", clip, 1.0)
    common = dict(num_train_timesteps=k, beta_schedule="squaredcos_cap_v2", clip_sample=clip)
    if method == "ddim":
        ref = diffusers.DDIMScheduler(**common, set_alpha_to_one=True, steps_offset=0)
    else:
        ref = diffusers.DDPMScheduler(**common, variance_type="fixed_small")
    ref.set_timesteps(n)
    ts = ours.inference_timesteps(n, method)
    assert ref.timesteps.tolist() == ts
    g = torch.Generator().manual_seed(n)
    x = 2.0 * torch.randn(3, 16, 8, generator=g, dtype=torch.float64)
    worst = 0.0
    for i, t in enumerate(ts):
        t_prev = ts[i + 1] if i + 1 < len(ts) else -1
        eps = 1.5 * torch.randn(x.shape, generator=g, dtype=torch.float64)
        a = ours.step(eps, t, t_prev, x, method, generator=torch.Generator().manual_seed(i))
        b = ref.step(eps, t, x, generator=torch.Generator().manual_seed(i)).prev_sample
        assert torch.isfinite(a).all()
        worst = max(worst, float((a - b).abs().max() / b.abs().max().clamp_min(1.0)))
        x = b
    # diffusers keeps its tables in float32
    assert worst < 1e-5, worst


# ------------------------------ model.obs_scaling: a control measured and removed (2026-12-24)
def test_config_saved_with_geometric_obs_scaling_still_loads():
    """Configs and exports written while the control existed carry obs_scaling="geometric":
    the observations were scaled as they are today."""
    saved = tiny_preset()
    saved["model"] = dict(saved.get("model", {}), obs_scaling="geometric")
    cfg = from_dict(saved)
    assert not hasattr(cfg.model, "obs_scaling")
    assert cfg.model == from_dict(tiny_preset()).model


def test_config_saved_with_per_dim_obs_scaling_is_refused_by_name():
    with pytest.raises(ValueError, match=r"model.obs_scaling='per_dim'.*removed"):
        from_dict(dict(tiny_preset(), model=dict(obs_scaling="per_dim")))


# ------------------------------------- the denoiser sees the diffused components (8 of 48)
@pytest.mark.parametrize("network", ["hpga_u", "hpga_t"])
def test_denoiser_reads_and_predicts_only_the_diffused_components(network):
    policy = _policy(network)
    data = _data()
    policy.fit_normalizer(data)
    active = action_blade_mask().flatten()
    assert policy._denoised_idx.tolist() == active.nonzero().flatten().tolist()
    if network == "hpga_u":  # the U-Net's first convolution has 8 input channels, not 48
        first = next(m for m in policy.denoiser.modules() if isinstance(m, torch.nn.Conv1d))
        assert first.in_channels == int(action_blade_mask().sum()) == 8
    B = 4
    x = torch.randn(B, 16, 48)
    t = torch.randint(0, 100, (B,))
    cond = policy._encode_obs(policy.normalizer.normalize_dict({k: v[:B] for k, v in data.items()}))
    eps = policy._denoise(x, t, cond)
    pinned = ~active
    assert eps.shape == x.shape and not eps[..., pinned].any()
    assert eps[..., ~pinned].abs().sum() > 0
    # the pinned inputs are not read: changing them changes nothing
    y = x.clone()
    y[..., pinned] = torch.randn_like(y[..., pinned])
    assert torch.equal(policy._denoise(y, t, cond), eps)


def test_denoiser_channels_all_keeps_the_wide_denoiser_and_old_configs_keep_it():
    from hpga_fast.config import Config
    from hpga_fast.config_parts.diffusion import DiffusionConfig

    wide = _policy("hpga_u", denoiser_channels="all")
    assert wide._denoised_idx is None
    first = next(m for m in wide.denoiser.modules() if isinstance(m, torch.nn.Conv1d))
    assert first.in_channels == 48
    # a section dumped before the key existed (every other key) keeps the 48-channel denoiser;
    # a partial one (a preset, a config file) gets the default
    saved = Config().to_dict()
    del saved["diffusion"]["denoiser_channels"]
    assert from_dict(saved).diffusion.denoiser_channels == "all"
    assert from_dict({"diffusion": {"eta": 0.1}}).diffusion.denoiser_channels == "diffused"
    assert DiffusionConfig().denoiser_channels == "diffused"
    with pytest.raises(ValueError, match="denoiser_channels"):
        from_dict({"diffusion": {"denoiser_channels": "eight"}})


def test_export_from_before_denoiser_channels_loads_its_wide_denoiser(tmp_path):
    import json

    wide = _policy("hpga_u", denoiser_channels="all")
    wide.fit_normalizer(_data())
    d = wide.save_pretrained(tmp_path / "old")
    meta = json.loads((d / "config.json").read_text())
    del meta["config"]["diffusion"]["denoiser_channels"]  # as written before 2026-12-24
    (d / "config.json").write_text(json.dumps(meta))
    back = DiffusionPolicy.from_pretrained(d)
    assert back.cfg.diffusion.denoiser_channels == "all" and back._denoised_idx is None
    for k, v in wide.state_dict().items():
        assert torch.equal(back.state_dict()[k], v), k
