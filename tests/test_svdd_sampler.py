"""SVDD on diffusers' DDIM: the kernel against DDIMScheduler.step, and reward guidance on an exact prior."""

import math

import numpy as np
import pytest
import torch
import trimesh
from diffusers import DDIMScheduler
from scipy.stats import chi2

from lerobot_egoavflow.geometry import PinholeCamera, camera_pose9_from_transform, make_transform
from lerobot_egoavflow.planning.svdd_sampler import (
    alpha_prod,
    ddim_kernel,
    ddim_sample,
    predict_x0_eps,
    previous_timestep,
    svdd_sample,
)
from lerobot_egoavflow.planning.visibility_reward import RewardConfig, VisibilityReward

torch.set_num_threads(1)


def make_scheduler(**kw) -> DDIMScheduler:
    cfg = dict(num_train_timesteps=100, beta_schedule="squaredcos_cap_v2", clip_sample=False)
    cfg.update(kw)
    return DDIMScheduler(**cfg)


class GaussianMixtureDenoiser:
    """The exact epsilon of x0 ~ sum_k w_k N(mu_k, s^2 I) under the scheduler's forward process.

    x_t = sqrt(a) x0 + sqrt(1 - a) eps has the mixture density sum_k w_k N(sqrt(a) mu_k, (a s^2 + 1 - a) I),
    and eps(x_t) = -sqrt(1 - a) grad log p(x_t): the optimal denoiser, so DDIM samples the prior.
    """

    def __init__(self, scheduler: DDIMScheduler, means_kTD: torch.Tensor, std: float):
        self.scheduler = scheduler
        self.means = means_kTD.reshape(len(means_kTD), -1).double()
        self.std = std
        self.calls: list[int] = []

    def __call__(self, x_nTD: torch.Tensor, t_n: torch.Tensor) -> torch.Tensor:
        self.calls.append(len(x_nTD))
        a = self.scheduler.alphas_cumprod[t_n.cpu()].double()[:, None]
        x = x_nTD.reshape(len(x_nTD), -1).double()
        var = a * self.std**2 + 1 - a
        diff = x[:, None, :] - a.sqrt()[:, :, None] * self.means[None]
        w = torch.softmax(-(diff**2).sum(-1) / (2 * var), dim=1)
        mean = a.sqrt() * (w @ self.means)
        eps = (1 - a).sqrt() * (x - mean) / var
        return eps.reshape(x_nTD.shape).to(x_nTD.dtype)


@pytest.mark.parametrize(
    "kw",
    [
        {},
        {"clip_sample": True, "clip_sample_range": 1.0},
        {"timestep_spacing": "trailing", "set_alpha_to_one": False},
        {"prediction_type": "v_prediction", "beta_schedule": "linear"},
    ],
)
def test_ddim_kernel_matches_diffusers_step(kw):
    scheduler = make_scheduler(**kw)
    scheduler.set_timesteps(10)
    g = torch.Generator().manual_seed(0)
    for t in scheduler.timesteps:
        t = int(t)
        sample = torch.randn(3, 5, 4, generator=g, dtype=torch.float64)
        model_out = torch.randn(3, 5, 4, generator=g, dtype=torch.float64)
        noise = torch.randn(3, 5, 4, generator=g, dtype=torch.float64)
        mean0, std0 = ddim_kernel(scheduler, model_out, sample, t, eta=0.0)
        assert std0 == 0.0
        ref0 = scheduler.step(model_out, t, sample, eta=0.0).prev_sample
        torch.testing.assert_close(
            mean0, ref0, rtol=1e-6, atol=1e-6
        )  # diffusers keeps alphas_cumprod in float32
        mean1, std1 = ddim_kernel(scheduler, model_out, sample, t, eta=1.0)
        ref1 = scheduler.step(model_out, t, sample, eta=1.0, variance_noise=noise).prev_sample
        torch.testing.assert_close(
            mean1 + std1 * noise, ref1, rtol=1e-6, atol=1e-6
        )  # diffusers keeps alphas_cumprod in float32
        # The eta = 1 variance is the DDPM posterior variance of DDIM's Eq. 16.
        a_t, a_p = alpha_prod(scheduler, t), alpha_prod(scheduler, previous_timestep(scheduler, t))
        assert math.isclose(std1**2, (1 - a_p) / (1 - a_t) * (1 - a_t / a_p), rel_tol=1e-6, abs_tol=1e-9)


def test_tweedie_estimate_is_the_posterior_mean_of_a_gaussian():
    scheduler = make_scheduler()
    mu, s = torch.full((1, 4, 3), 0.4, dtype=torch.float64), 0.3
    denoiser = GaussianMixtureDenoiser(scheduler, mu, s)
    x = torch.randn(6, 4, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    for t in (90, 50, 10):
        x0, _ = predict_x0_eps(scheduler, denoiser(x, torch.full((6,), t)), x, t)
        a = float(scheduler.alphas_cumprod[t])
        expected = mu + a**0.5 * s**2 / (a * s**2 + 1 - a) * (x - a**0.5 * mu)
        torch.testing.assert_close(x0, expected.expand_as(x0))


def test_one_forward_pass_of_batch_BM_per_step_and_determinism():
    scheduler = make_scheduler()
    denoiser = GaussianMixtureDenoiser(
        scheduler, torch.randn(3, 4, 2, generator=torch.Generator().manual_seed(0)), 0.1
    )

    def reward(x0_hat):
        return -x0_hat.pow(2).sum(dim=(-1, -2))

    B, M, K = 2, 5, 10
    res = svdd_sample(
        denoiser, scheduler, reward, (B, 4, 2), M, K, generator=torch.Generator().manual_seed(7)
    )
    assert denoiser.calls == [B * M] * K  # the kept candidate's output is reused, never recomputed
    assert res.x0.shape == (B, 4, 2) and res.candidates.shape == (K, B, M, 4, 2)
    assert res.rewards.shape == (K, B, M) and res.chosen.shape == (K, B)
    torch.testing.assert_close(res.chosen, res.rewards.argmax(dim=-1))  # alpha = 0: greedy
    torch.testing.assert_close(res.x0, res.candidates[-1, torch.arange(B), res.chosen[-1]])
    again = svdd_sample(
        denoiser, scheduler, reward, (B, 4, 2), M, K, generator=torch.Generator().manual_seed(7)
    )
    torch.testing.assert_close(again.x0, res.x0, rtol=0, atol=0)
    other = svdd_sample(
        denoiser, scheduler, reward, (B, 4, 2), M, K, generator=torch.Generator().manual_seed(8)
    )
    assert not torch.equal(other.x0, res.x0)
    # The reward may be numpy, and softmax resampling (alpha > 0) is seeded too.
    soft = [
        svdd_sample(
            denoiser,
            scheduler,
            lambda x: reward(x).numpy(),
            (B, 4, 2),
            M,
            K,
            alpha=0.5,
            generator=torch.Generator().manual_seed(3),
        ).chosen
        for _ in range(2)
    ]
    torch.testing.assert_close(soft[0], soft[1])


def test_one_candidate_is_plain_ddim():
    scheduler = make_scheduler()
    denoiser = GaussianMixtureDenoiser(
        scheduler, torch.randn(3, 4, 2, generator=torch.Generator().manual_seed(0)), 0.1
    )
    first = torch.tensor([[0.3, -0.2]])
    for eta in (0.0, 1.0):
        prior = ddim_sample(
            denoiser,
            scheduler,
            (1, 4, 2),
            10,
            eta=eta,
            generator=torch.Generator().manual_seed(5),
            inpaint_first=first,
        )
        svdd = svdd_sample(
            denoiser,
            scheduler,
            lambda x: torch.zeros(x.shape[:2]),
            (1, 4, 2),
            1,
            10,
            eta=eta,
            generator=torch.Generator().manual_seed(5),
            inpaint_first=first,
        )
        torch.testing.assert_close(svdd.x0, prior, rtol=0, atol=0)
        torch.testing.assert_close(prior[:, 0], first)


def test_eta0_ddim_sample_matches_a_diffusers_loop():
    scheduler = make_scheduler(clip_sample=True)
    denoiser = GaussianMixtureDenoiser(
        scheduler, torch.randn(2, 3, 2, generator=torch.Generator().manual_seed(0)), 0.1
    )
    x_ref = torch.randn(2, 3, 2, generator=torch.Generator().manual_seed(4))
    scheduler.set_timesteps(10)
    for t in scheduler.timesteps:
        x_ref = scheduler.step(denoiser(x_ref, torch.full((2,), int(t))), t, x_ref, eta=0.0).prev_sample
    ours = ddim_sample(
        denoiser, scheduler, (2, 3, 2), 10, eta=0.0, generator=torch.Generator().manual_seed(4)
    )
    torch.testing.assert_close(ours, x_ref)


# --- reward guidance: a ring of camera modes, most hidden behind walls -----------------------------------

CAMERA = PinholeCamera(fx=300.0, fy=300.0, cx=159.5, cy=119.5, width=320, height=240)
N_MODES, OPEN_MODES, T_H, STD = 8, (0, 4), 4, 0.03
CENTRE = np.array([0.0, 0.0, 0.05])


def look_at(eye, target):
    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(z, (0.0, 0.0, 1.0))
    x /= np.linalg.norm(x)
    return make_transform(np.stack([x, np.cross(z, x), z], axis=-1), eye)


def ring_prior_means() -> np.ndarray:
    """(modes, T, 9): cameras on a 0.7 m ring, 0.3 m high, drifting slowly, looking at the centre."""
    means = np.zeros((N_MODES, T_H, 9))
    for k in range(N_MODES):
        for t in range(T_H):
            phi = 2 * np.pi * k / N_MODES + 0.03 * t
            eye = np.array([0.7 * np.cos(phi), 0.7 * np.sin(phi), 0.3])
            means[k, t] = camera_pose9_from_transform(look_at(eye, CENTRE))
    return means


def walled_scene() -> trimesh.Trimesh:
    """Tall wall panels at 0.3 m facing every mode except the open ones."""
    panels = []
    for k in range(N_MODES):
        if k in OPEN_MODES:
            continue
        phi = 2 * np.pi * k / N_MODES
        panel = trimesh.creation.box([0.01, 2 * 0.3 * np.tan(np.pi / N_MODES) + 0.02, 1.2])
        R = trimesh.transformations.rotation_matrix(phi, (0, 0, 1))
        R[:3, 3] = (0.3 * np.cos(phi), 0.3 * np.sin(phi), 0.5)
        panel.apply_transform(R)
        panels.append(panel)
    return trimesh.util.concatenate(panels)


def test_svdd_raises_visibility_within_the_prior_support():
    scheduler = make_scheduler()
    means = ring_prior_means()
    denoiser = GaussianMixtureDenoiser(scheduler, torch.as_tensor(means), STD)
    rng = np.random.default_rng(0)
    q = (
        CENTRE
        + rng.normal(size=(1, 6, 3)) * 0.03
        + np.linspace(0, 0.03, T_H)[:, None, None] * [1.0, 0.0, 0.0]
    )
    gripper = np.zeros((T_H, 10))
    gripper[:, :3] = CENTRE + np.array([0.0, 0.0, 0.3])
    reward = VisibilityReward(CAMERA, RewardConfig(lambda_close=0.5, lambda_margin=0.1, lambda_safe=1.0))
    reward.prepare(q, gripper, scene_mesh=walled_scene())

    def reward_fn(x0_hat):
        B, M = x0_hat.shape[:2]
        return reward(x0_hat.reshape(B * M, T_H, 9).numpy())[0].reshape(B, M)

    svdd, prior = [], []
    for seed in range(50):
        svdd.append(
            svdd_sample(
                denoiser,
                scheduler,
                reward_fn,
                (1, T_H, 9),
                10,
                10,
                eta=1.0,
                generator=torch.Generator().manual_seed(seed),
            )
            .x0[0]
            .double()
            .numpy()
        )
        prior.append(
            ddim_sample(
                denoiser, scheduler, (1, T_H, 9), 10, eta=1.0, generator=torch.Generator().manual_seed(seed)
            )[0]
            .double()
            .numpy()
        )
    svdd, prior = np.stack(svdd), np.stack(prior)
    _, terms_svdd = reward(svdd)
    _, terms_prior = reward(prior)
    print(f"mean R_vis: prior {terms_prior['vis'].mean():.3f}, SVDD {terms_svdd['vis'].mean():.3f}")
    assert terms_prior["vis"].mean() < 0.5  # the walls hide the points from most of the prior's modes
    assert terms_svdd["vis"].mean() >= terms_prior["vis"].mean() + 0.3

    # Within the prior's support: every sample is a plausible draw of one mixture mode ...
    bound = STD**2 * chi2.ppf(1 - 1e-6, T_H * 9)
    for samples in (prior, svdd):
        d2 = ((samples[:, None] - means[None]) ** 2).sum(axis=(-1, -2)).min(axis=1)
        assert np.all(d2 < bound)
    # ... the cameras stay in the ring's workspace, and R_close stays in the prior's range.
    radius = np.linalg.norm(svdd[..., :2], axis=-1)
    assert np.all((radius > 0.55) & (radius < 0.85) & (svdd[..., 2] > 0.15) & (svdd[..., 2] < 0.45))
    lo, hi = terms_prior["close"].min(), terms_prior["close"].max()
    assert np.all((terms_svdd["close"] > lo - 0.02) & (terms_svdd["close"] < hi + 0.02))


def test_inpainting_imposes_the_first_element():
    """The known first pose is on the output and on every scored x0_hat; the rest stays a prior draw.

    (Replacement inpainting conditions the rest only through the model; the first pose here is one the
    single-mode prior agrees with, as the current pose is for a view policy conditioned on its history.)
    """
    scheduler = make_scheduler()
    bound = STD**2 * chi2.ppf(1 - 1e-6, (T_H - 1) * 9)
    for seed in range(4):
        means = ring_prior_means()[seed : seed + 1]
        denoiser = GaussianMixtureDenoiser(scheduler, torch.as_tensor(means), STD)
        first = torch.as_tensor(means[0, 0], dtype=torch.float32)[None]
        res = svdd_sample(
            denoiser,
            scheduler,
            lambda x: -x.pow(2).sum(dim=(-1, -2)),
            (1, T_H, 9),
            4,
            10,
            generator=torch.Generator().manual_seed(seed),
            inpaint_first=first,
        )
        torch.testing.assert_close(res.x0[0, 0], first[0], rtol=0, atol=0)
        torch.testing.assert_close(res.candidates[:, 0, :, 0], first.expand(10, 4, 9), rtol=0, atol=0)
        rest = res.x0[0, 1:].double().numpy()
        assert ((rest[None] - means[:, 1:]) ** 2).sum(axis=(-1, -2)).min() < bound


def test_bad_arguments_raise():
    scheduler = make_scheduler()
    denoiser = GaussianMixtureDenoiser(scheduler, torch.zeros(1, 2, 2), 0.1)
    with pytest.raises(ValueError, match="reward_fn must return rewards of shape"):
        svdd_sample(denoiser, scheduler, lambda x: torch.zeros(3), (1, 2, 2), 3, 2)
    with pytest.raises(ValueError, match="inpaint_first must be"):
        svdd_sample(
            denoiser, scheduler, lambda x: torch.zeros(1, 3), (1, 2, 2), 3, 2, inpaint_first=torch.zeros(2)
        )
    with pytest.raises(TypeError, match="DDIMScheduler"):
        svdd_sample(denoiser, object(), lambda x: torch.zeros(1, 3), (1, 2, 2), 3, 2)
    with pytest.raises(ValueError, match="NaN"):
        svdd_sample(denoiser, scheduler, lambda x: torch.full((1, 3), float("nan")), (1, 2, 2), 3, 2)
