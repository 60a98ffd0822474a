"""The parameters of the visibility-aware reward (paper Sec. IV-B), defined once for reward and policy.

A module of its own, without the reward's heavy imports (Embree, numba), so the policy config can
hold a :class:`RewardConfig` and ``lerobot-train --policy.reward.lambda_close=...`` can set it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

__all__ = ["RewardConfig"]


@dataclass
class RewardConfig:
    """Weights and scales of ``R = R_vis + lambda_c R_close + lambda_m R_marg + lambda_s R_safe``."""

    lambda_close: float = 0.5  # weight lambda_c of R_close (public code: 0.5)
    lambda_margin: float = 0.1  # weight lambda_m of R_marg (public code: 0.1)
    lambda_safe: float = 1.0  # weight lambda_s of R_safe (R_safe lies in [-1, 0])
    close_mode: Literal["paper", "peak"] = "paper"  # "paper": exp(-d); "peak": exp(-|d - close_peak|)
    close_peak: float = 0.3  # preferred camera-to-point distance of the "peak" mode, metres
    n_perturb: int = 5  # J, perturbed viewpoints per camera pose for R_marg (0 disables R_marg)
    sigma_pos: float = 0.02  # std of the position perturbation, metres, per axis
    sigma_rot: float = 0.05  # std of the rotation perturbation, radians, per rotation-vector axis
    lambda_var: float = 0.1  # lambda_var, weight of the variance in R_marg
    sigma_safe: float = 0.1  # length scale of R_safe, metres
    margin_px: float = 3.0  # a point must project at least this far inside the image border, pixels
    surface_eps: float = 0.01  # metres cut off the segment's far end: a point's own surface never hides it
    seed: int = 0  # seed of the R_marg perturbations (drawn once per replan: the reward is deterministic)
    num_threads: int = 1  # threads for the Embree queries (embreex releases the GIL)

    def __post_init__(self):
        if self.close_mode not in ("paper", "peak"):
            raise ValueError(f"RewardConfig.close_mode must be 'paper' or 'peak', got {self.close_mode!r}")
        for name in ("sigma_pos", "sigma_rot", "lambda_var", "margin_px", "surface_eps", "close_peak"):
            if getattr(self, name) < 0:
                raise ValueError(f"RewardConfig.{name} must be >= 0, got {getattr(self, name)}")
        if self.sigma_safe <= 0:
            raise ValueError(f"RewardConfig.sigma_safe must be > 0, got {self.sigma_safe}")
        if self.n_perturb < 0 or self.num_threads < 1:
            raise ValueError(
                "RewardConfig.n_perturb must be >= 0 and num_threads >= 1, "
                f"got {self.n_perturb}, {self.num_threads}"
            )
