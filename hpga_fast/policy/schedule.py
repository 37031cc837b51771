"""DDPM noise schedule with DDPM and DDIM samplers (ε prediction).

Written for this project from the equations of Ho et al. (2020), Nichol & Dhariwal (2021, the
``squaredcos_cap_v2`` cosine schedule) and Song et al. (2021, DDIM); no ``diffusers`` dependency.

Conventions: timesteps ``t`` run ``0 .. num_train_steps - 1``; larger ``t`` means more noise
(``alpha_bar`` decreases with ``t``). Sampling walks ``t`` from high to low.
"""

from __future__ import annotations

import math

import torch

__all__ = ["NoiseSchedule", "cosine_betas", "linear_betas"]


def cosine_betas(num_steps: int, max_beta: float = 0.999) -> torch.Tensor:
    """Betas of the cosine schedule (``squaredcos_cap_v2``).

    ``alpha_bar(s) = cos((s + 0.008) / 1.008 · π/2)²`` on ``s = t / T``;
    ``beta_t = min(1 − alpha_bar((t+1)/T) / alpha_bar(t/T), max_beta)``.

    Returns
    -------
    Tensor (num_steps,) float64
    """

    def alpha_bar(s: float) -> float:
        return math.cos((s + 0.008) / 1.008 * math.pi / 2) ** 2

    betas = [
        min(1.0 - alpha_bar((i + 1) / num_steps) / alpha_bar(i / num_steps), max_beta)
        for i in range(num_steps)
    ]
    return torch.tensor(betas, dtype=torch.float64)


def linear_betas(num_steps: int, beta_start: float = 1e-4, beta_end: float = 0.02) -> torch.Tensor:
    """Linearly spaced betas (Ho et al.). Returns (num_steps,) float64."""
    return torch.linspace(beta_start, beta_end, num_steps, dtype=torch.float64)


SPACINGS = ("leading", "trailing")  # see NoiseSchedule.inference_timesteps


def check_spacing(spacing: str) -> str:
    """``spacing`` if it names a timestep spacing, else a ValueError quoting it."""
    if spacing not in SPACINGS:
        raise ValueError(f"spacing must be 'leading' or 'trailing', got {spacing!r}")
    return spacing


class NoiseSchedule:
    """Forward process and reverse samplers for ε-prediction diffusion.

    Parameters
    ----------
    num_train_steps : int
        K_max, the number of forward diffusion steps (paper: 100).
    beta_schedule : {"squaredcos_cap_v2", "linear"}
    clip_sample : bool
        Clamp the predicted clean sample to ``[-clip_sample_range, clip_sample_range]`` in each
        reverse step (Chi et al. do this for their normalised actions).
    clip_sample_range : float
    """

    def __init__(
        self,
        num_train_steps: int = 100,
        beta_schedule: str = "squaredcos_cap_v2",
        clip_sample: bool = True,
        clip_sample_range: float = 1.0,
    ) -> None:
        if beta_schedule == "squaredcos_cap_v2":
            betas = cosine_betas(num_train_steps)
        elif beta_schedule == "linear":
            betas = linear_betas(num_train_steps)
        else:
            raise ValueError(f"unknown beta_schedule {beta_schedule!r}")
        self.num_train_steps = num_train_steps
        self.clip_sample = clip_sample
        self.clip_sample_range = clip_sample_range
        # float64 tables on CPU; `_at` gathers and casts to the caller's device/dtype.
        self.betas = betas
        self.alphas = 1.0 - betas
        self.alpha_bars = torch.cumprod(self.alphas, dim=0)
        self._cache: dict[tuple, torch.Tensor] = {}

    # ------------------------------------------------------------------ helpers
    def _table(self, name: str, device: torch.device, dtype: torch.dtype) -> torch.Tensor:
        key = (name, device, dtype)
        t = self._cache.get(key)
        if t is None:
            t = getattr(self, name).to(device=device, dtype=dtype)
            self._cache[key] = t
        return t

    def _at(self, name: str, t: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
        """Gather table ``name`` at timesteps ``t`` (B,) and broadcast to ``like`` (B, ...)."""
        vals = self._table(name, like.device, like.dtype)[t]
        return vals.reshape(t.shape + (1,) * (like.dim() - t.dim()))

    # ----------------------------------------------------------------- forward
    def add_noise(self, x0: torch.Tensor, noise: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """``x_t = sqrt(ᾱ_t) x0 + sqrt(1 − ᾱ_t) ε``.

        Parameters
        ----------
        x0, noise : Tensor (B, ...)
        t : LongTensor (B,)
        """
        ab = self._at("alpha_bars", t, x0)
        return ab.sqrt() * x0 + (1.0 - ab).sqrt() * noise

    def predict_x0(self, x_t: torch.Tensor, eps: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """``x̂0 = (x_t − sqrt(1 − ᾱ_t) ε̂) / sqrt(ᾱ_t)`` (paper §IV, Ho et al. eq. 15).

        Not clipped: the decoder loss uses the raw estimate.
        """
        ab = self._at("alpha_bars", t, x_t)
        return (x_t - (1.0 - ab).sqrt() * eps) / ab.sqrt()

    # ---------------------------------------------------------------- samplers
    def inference_timesteps(
        self, num_inference_steps: int | None, method: str, spacing: str = "leading"
    ) -> list[int]:
        """Descending timesteps visited by the sampler.

        ``spacing="leading"`` (the default; Chi et al.'s and diffusers' DDIM default): evenly
        strided ``t = i · (K_max // n)`` for i = n−1 .. 0, so the chain starts at
        ``(n−1)·(K_max // n)`` (90 for n = 16), where ᾱ_t is not yet ≈ 0 although the sampler
        starts from pure noise. ``"trailing"``: ``t = round(K_max − i·K_max/n) − 1`` for
        i = 0 .. n−1, which starts at K_max − 1 (Lin et al. 2024, "Common diffusion noise
        schedules and sample steps are flawed"). With n = K_max both give K_max−1 .. 0.
        """
        n = self.num_train_steps if num_inference_steps is None else int(num_inference_steps)
        if not 1 <= n <= self.num_train_steps:
            raise ValueError(
                f"num_inference_steps must be in [1, {self.num_train_steps}], got {n!r}"
            )
        check_spacing(spacing)
        k = self.num_train_steps
        if n == k:
            return list(range(k - 1, -1, -1))
        if spacing == "trailing":
            return [int(round(k - i * k / n)) - 1 for i in range(n)]
        stride = k // n
        return [i * stride for i in range(n - 1, -1, -1)]

    def _clip(self, x0: torch.Tensor) -> torch.Tensor:
        if self.clip_sample:
            return x0.clamp(-self.clip_sample_range, self.clip_sample_range)
        return x0

    def step(
        self,
        eps: torch.Tensor,
        t: int,
        t_prev: int,
        x_t: torch.Tensor,
        method: str = "ddpm",
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """One reverse step ``x_t -> x_{t_prev}`` (``t_prev = -1`` means the clean sample).

        Parameters
        ----------
        eps : Tensor (B, ...)  predicted noise at ``t``
        t, t_prev : int
        x_t : Tensor (B, ...)
        method : {"ddpm", "ddim"}
            DDPM: ancestral sampling with the posterior variance β̃ ("fixed_small").
            DDIM: deterministic (η_DDIM = 0).
        """
        dev, dt = x_t.device, x_t.dtype
        ab = self._table("alpha_bars", dev, dt)
        ab_t = ab[t]
        ab_prev = ab[t_prev] if t_prev >= 0 else torch.ones((), device=dev, dtype=dt)
        x0 = self._clip((x_t - (1 - ab_t).sqrt() * eps) / ab_t.sqrt())
        if method == "ddim":
            # The direction term uses the network's own ε̂, not one re-derived from the clipped
            # x̂0 (diffusers' DDIMScheduler default, which Chi et al. sample with). Re-deriving
            # it pulls every step towards the clip box, more so the more steps the chain has.
            return ab_prev.sqrt() * x0 + (1 - ab_prev).sqrt() * eps
        if method != "ddpm":
            raise ValueError(f"unknown sampling method {method!r}")
        # Posterior q(x_{t_prev} | x_t, x0) for a (possibly strided) step with
        # effective alpha = ᾱ_t / ᾱ_prev.
        alpha_eff = ab_t / ab_prev
        beta_eff = 1 - alpha_eff
        coef_x0 = ab_prev.sqrt() * beta_eff / (1 - ab_t)
        coef_xt = alpha_eff.sqrt() * (1 - ab_prev) / (1 - ab_t)
        mean = coef_x0 * x0 + coef_xt * x_t
        if t_prev < 0:
            return mean
        var = (beta_eff * (1 - ab_prev) / (1 - ab_t)).clamp_min(1e-20)
        noise = torch.randn(x_t.shape, device=dev, dtype=dt, generator=generator)
        return mean + var.sqrt() * noise

    @torch.no_grad()
    def sample(
        self,
        eps_fn,
        shape: tuple[int, ...],
        device: torch.device | str,
        dtype: torch.dtype = torch.float32,
        method: str = "ddim",
        num_inference_steps: int | None = None,
        generator: torch.Generator | None = None,
        project=None,
        spacing: str = "leading",
    ) -> torch.Tensor:
        """Run the reverse process from Gaussian noise.

        Parameters
        ----------
        eps_fn : callable (x_t (B, ...), t (B,) long) -> ε̂ (B, ...)
        shape : (B, ...)
        project : callable x -> x, optional
            Applied to the initial noise and after every step (e.g. to pin components that are
            not diffused to their constant values).
        spacing : {"leading", "trailing"}
            Which timesteps a chain of fewer than K_max steps visits (`inference_timesteps`).

        Returns
        -------
        Tensor ``shape``: the clean sample estimate x_0.
        """
        x = torch.randn(shape, device=device, dtype=dtype, generator=generator)
        if project is not None:
            x = project(x)
        ts = self.inference_timesteps(num_inference_steps, method, spacing)
        for i, t in enumerate(ts):
            t_prev = ts[i + 1] if i + 1 < len(ts) else -1
            tt = torch.full((shape[0],), t, device=device, dtype=torch.long)
            eps = eps_fn(x, tt)
            x = self.step(eps.to(dtype), t, t_prev, x, method=method, generator=generator)
            if project is not None:
                x = project(x)
        return x
