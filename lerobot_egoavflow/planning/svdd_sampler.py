"""Soft value-based decoding (SVDD, Li et al. 2024) on a diffusers DDIM scheduler: RewMaxDiff of Algorithm 1.

At each of the K DDIM steps the sampler draws M candidates ``x_{k-1}`` from the pre-trained DDIM kernel
``p(x_{k-1} | x_k)``, scores each by the reward of its posterior-mean estimate ``x0_hat(x_{k-1})``
(Tweedie's formula with the model's output at the candidates' timestep), and keeps one candidate,
drawn with weights ``exp(r / alpha)`` (``alpha = 0``: the argmax, as the public EgoAVFlow code does).
The model output computed for the kept candidate is exactly what its next DDIM step needs, so the
whole sample costs one forward pass of batch ``B * M`` per step (plus the initial one), against one
of batch ``B`` for plain DDIM: on hardware where a batch of M costs little more than a batch of one,
SVDD is nearly free.

The DDIM kernel is written with the scheduler's own quantities (``alphas_cumprod``,
``final_alpha_cumprod``, ``timesteps``, its prediction type and clipping) so that it matches
``DDIMScheduler.step`` while exposing the kernel's mean and standard deviation, which candidate
drawing needs; no schedule is re-implemented here.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from diffusers import DDIMScheduler

Denoiser = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
RewardFn = Callable[[torch.Tensor], "torch.Tensor | np.ndarray"]


@dataclass
class SVDDResult:
    x0: torch.Tensor  # (B, T, D) the chosen sample after the last step
    candidates: torch.Tensor  # (K, B, M, T, D) x0_hat of every step's candidates
    rewards: torch.Tensor  # (K, B, M) their rewards (float64, CPU)
    chosen: torch.Tensor  # (K, B) index of the kept candidate at each step (long, CPU)


# --- DDIM kernel from the scheduler's quantities ---------------------------------------------------------


def _check_scheduler(scheduler: DDIMScheduler) -> None:
    if not isinstance(scheduler, DDIMScheduler):
        raise TypeError(f"svdd: scheduler must be a diffusers DDIMScheduler, got {type(scheduler).__name__}")
    if scheduler.config.thresholding:
        raise ValueError("svdd: DDIMScheduler.config.thresholding is not supported (use clip_sample)")
    if scheduler.config.prediction_type not in ("epsilon", "sample", "v_prediction"):
        raise ValueError(f"svdd: unknown prediction_type {scheduler.config.prediction_type!r}")


def alpha_prod(scheduler: DDIMScheduler, timestep: int) -> float:
    """``alpha_bar`` at a timestep; below 0 it is the scheduler's ``final_alpha_cumprod``."""
    a = scheduler.alphas_cumprod[timestep] if timestep >= 0 else scheduler.final_alpha_cumprod
    return float(a)


def previous_timestep(scheduler: DDIMScheduler, timestep: int) -> int:
    """The timestep a DDIM step from ``timestep`` lands on (as ``DDIMScheduler.step`` computes it)."""
    return int(timestep) - scheduler.config.num_train_timesteps // scheduler.num_inference_steps


def predict_x0_eps(
    scheduler: DDIMScheduler, model_output: torch.Tensor, sample: torch.Tensor, timestep: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Tweedie's posterior mean ``x0_hat`` (clipped as the scheduler clips) and the model's epsilon."""
    a = alpha_prod(scheduler, timestep)
    b = 1.0 - a
    kind = scheduler.config.prediction_type
    if kind == "epsilon":
        x0, eps = (sample - b**0.5 * model_output) / a**0.5, model_output
    elif kind == "sample":
        x0, eps = model_output, (sample - a**0.5 * model_output) / b**0.5
    else:  # v_prediction
        x0, eps = a**0.5 * sample - b**0.5 * model_output, a**0.5 * model_output + b**0.5 * sample
    if scheduler.config.clip_sample:
        r = scheduler.config.clip_sample_range
        x0 = x0.clamp(-r, r)
    return x0, eps


def ddim_kernel(
    scheduler: DDIMScheduler, model_output: torch.Tensor, sample: torch.Tensor, timestep: int, eta: float
) -> tuple[torch.Tensor, float]:
    """Mean and standard deviation of the DDIM kernel ``p(x_prev | x_t)`` (DDIM paper, Eqs. 12 and 16).

    ``sigma^2 = eta^2 (1 - a_prev) / (1 - a_t) (1 - a_t / a_prev)``;
    ``mean = sqrt(a_prev) x0_hat + sqrt(1 - a_prev - sigma^2) eps``.
    """
    prev = previous_timestep(scheduler, timestep)
    a_t, a_prev = alpha_prod(scheduler, timestep), alpha_prod(scheduler, prev)
    x0, eps = predict_x0_eps(scheduler, model_output, sample, timestep)
    variance = (1.0 - a_prev) / (1.0 - a_t) * (1.0 - a_t / a_prev)
    std = eta * variance**0.5
    mean = a_prev**0.5 * x0 + max(1.0 - a_prev - std**2, 0.0) ** 0.5 * eps
    return mean, std


# --- samplers ----------------------------------------------------------------------------------------------


def _randn(shape, generator, device, dtype) -> torch.Tensor:
    gen_device = generator.device if generator is not None else device
    return torch.randn(shape, generator=generator, device=gen_device, dtype=dtype).to(device)


def _noised_first(scheduler, inpaint_first, z0, timestep) -> torch.Tensor:
    # The noisy first element on the deterministic DDIM path of a point mass at the known value.
    a = alpha_prod(scheduler, timestep)
    return a**0.5 * inpaint_first + (1.0 - a) ** 0.5 * z0


def _as_reward_tensor(r, shape) -> torch.Tensor:
    r = torch.as_tensor(
        r.detach().cpu() if isinstance(r, torch.Tensor) else np.asarray(r), dtype=torch.float64
    )
    if tuple(r.shape) != tuple(shape):
        raise ValueError(f"svdd: reward_fn must return rewards of shape {tuple(shape)}, got {tuple(r.shape)}")
    if not torch.all(torch.isfinite(r)):
        raise ValueError("svdd: reward_fn returned NaN or inf")
    return r


def _select(rewards_bm: torch.Tensor, alpha: float, generator, device) -> torch.Tensor:
    """One index per row: argmax for ``alpha == 0``, else a draw from ``softmax(r / alpha)``."""
    if alpha == 0:
        return rewards_bm.argmax(dim=1)
    probs = torch.softmax(rewards_bm / alpha, dim=1)
    gen_device = generator.device if generator is not None else device
    u = torch.rand((rewards_bm.shape[0],), generator=generator, device=gen_device, dtype=torch.float64).cpu()
    cdf = probs.cumsum(dim=1)
    return torch.searchsorted(cdf, u[:, None]).squeeze(1).clamp_max(rewards_bm.shape[1] - 1)


def _prepare(scheduler, shape, num_inference_steps, generator, inpaint_first, device, dtype):
    _check_scheduler(scheduler)
    if len(shape) != 3:
        raise ValueError(f"svdd: shape must be (B, T, D), got {tuple(shape)}")
    if device is None:
        device = inpaint_first.device if inpaint_first is not None else torch.device("cpu")
    scheduler.set_timesteps(num_inference_steps, device=device)
    x = _randn(shape, generator, device, dtype) * scheduler.init_noise_sigma
    z0 = None
    if inpaint_first is not None:
        if tuple(inpaint_first.shape) != (shape[0], shape[2]):
            raise ValueError(
                f"svdd: inpaint_first must be (B, D) = {(shape[0], shape[2])}, got {inpaint_first.shape}"
            )
        inpaint_first = inpaint_first.to(device=device, dtype=dtype)
        z0 = x[:, 0].clone()
        x[:, 0] = _noised_first(scheduler, inpaint_first, z0, int(scheduler.timesteps[0]))
    return x, z0, inpaint_first, device


@torch.no_grad()
def ddim_sample(
    denoiser: Denoiser,
    scheduler: DDIMScheduler,
    shape: tuple[int, int, int],
    num_inference_steps: int,
    eta: float = 0.0,
    generator: torch.Generator | None = None,
    inpaint_first: torch.Tensor | None = None,
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
) -> torch.Tensor:
    """Plain DDIM from the prior (the ``prior`` / HVI mode): K forward passes of batch B.

    With the same seed it draws the same numbers as :func:`svdd_sample` with one candidate.
    """
    x, z0, inpaint_first, device = _prepare(
        scheduler, shape, num_inference_steps, generator, inpaint_first, device, dtype
    )
    B = shape[0]
    for t in scheduler.timesteps:
        t = int(t)
        out = denoiser(x, torch.full((B,), t, device=device, dtype=torch.long))
        mean, std = ddim_kernel(scheduler, out, x, t, eta)
        x = mean + std * _randn(x.shape, generator, device, dtype)
        if inpaint_first is not None:
            x[:, 0] = _noised_first(scheduler, inpaint_first, z0, previous_timestep(scheduler, t))
    if inpaint_first is not None:
        x[:, 0] = inpaint_first
    return x


@torch.no_grad()
def svdd_sample(
    denoiser: Denoiser,
    scheduler: DDIMScheduler,
    reward_fn: RewardFn,
    shape: tuple[int, int, int],
    num_candidates: int,
    num_inference_steps: int,
    eta: float = 1.0,
    alpha: float = 0.0,
    generator: torch.Generator | None = None,
    inpaint_first: torch.Tensor | None = None,
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
) -> SVDDResult:
    """Reward-guided DDIM sampling by per-step candidate resampling (Algorithm 1, RewMaxDiff).

    Args:
        denoiser: ``denoiser(x_nTD, t_n) -> model output (n, T, D)`` with ``n = B * M`` (the caller
            repeats its condition M times, candidate-major within each batch element); its output is
            read per ``scheduler.config.prediction_type`` (epsilon for the EgoAVFlow models).
        scheduler: a diffusers ``DDIMScheduler``; its timesteps are set here.
        reward_fn: ``reward_fn(x0_hat (B, M, T, D)) -> rewards (B, M)``, torch or numpy.
        shape: ``(B, T, D)`` of the samples, in the model's (normalised) space.
        num_candidates: M, candidates per step.
        num_inference_steps: K, DDIM steps.
        eta: DDIM stochasticity of the candidate kernel (1: DDPM-like; 0 makes all candidates equal).
        alpha: temperature of the resampling weights ``exp(r / alpha)``; 0 keeps the argmax.
        generator: seeds the initial noise, the candidates and the resampling draws.
        inpaint_first: ``(B, D)`` known first element (the current pose), in the model's space:
            imposed on every candidate at its noise level, on the x0_hat scored, and on the output.
    """
    if num_candidates < 1 or num_inference_steps < 1:
        raise ValueError(
            f"svdd: num_candidates and num_inference_steps must be >= 1, got {num_candidates}, "
            f"{num_inference_steps}"
        )
    if alpha < 0 or eta < 0:
        raise ValueError(f"svdd: alpha and eta must be >= 0, got {alpha}, {eta}")
    x, z0, inpaint_first, device = _prepare(
        scheduler, shape, num_inference_steps, generator, inpaint_first, device, dtype
    )
    B, T, D = shape
    M = num_candidates
    rows = torch.arange(B, device=device)

    def forward(x_bmtd: torch.Tensor, t: int) -> torch.Tensor:
        out = denoiser(x_bmtd.reshape(B * M, T, D), torch.full((B * M,), t, device=device, dtype=torch.long))
        if tuple(out.shape) != (B * M, T, D):
            raise ValueError(f"svdd: denoiser must return ({B * M}, {T}, {D}), got {tuple(out.shape)}")
        return out.reshape(B, M, T, D)

    timesteps = [int(t) for t in scheduler.timesteps]
    out = forward(x[:, None].expand(B, M, T, D), timesteps[0])[:, 0]
    all_x0, all_r, all_chosen = [], [], []
    for t in timesteps:
        prev = previous_timestep(scheduler, t)
        mean, std = ddim_kernel(scheduler, out, x, t, eta)
        cand = mean[:, None] + std * _randn((B, M, T, D), generator, device, dtype)
        if inpaint_first is not None:
            cand[:, :, 0] = _noised_first(scheduler, inpaint_first, z0, prev)[:, None]
        if prev >= 0:
            cand_out = forward(cand, prev)
            x0_hat, _ = predict_x0_eps(scheduler, cand_out, cand, prev)
        else:  # the last step lands on the output itself
            cand_out, x0_hat = None, cand.clone()
        if inpaint_first is not None:
            x0_hat[:, :, 0] = inpaint_first[:, None]
        rewards = _as_reward_tensor(reward_fn(x0_hat), (B, M))
        chosen = _select(rewards, alpha, generator, device)
        x = cand[rows, chosen.to(device)]
        if cand_out is not None:
            out = cand_out[rows, chosen.to(device)]
        all_x0.append(x0_hat)
        all_r.append(rewards)
        all_chosen.append(chosen)
    if inpaint_first is not None:
        x[:, 0] = inpaint_first
    return SVDDResult(
        x0=x, candidates=torch.stack(all_x0), rewards=torch.stack(all_r), chosen=torch.stack(all_chosen)
    )
