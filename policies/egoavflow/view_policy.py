"""The view policy pi_v (paper IV-A): a prior over camera trajectories, refined at inference by SVDD."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor

from lerobot_egoavflow.geometry.pose_vector import CAMERA_POSE_DIM, GRIPPER_POSE_DIM

from .configuration_egoavflow import EgoAVFlowConfig
from .diffusion_transformer import ConditionalDiffusion


def default_svdd_sampler() -> Callable[..., Any]:
    """The SVDD sampler (:mod:`lerobot_egoavflow.planning.svdd_sampler`), imported on first use."""
    from lerobot_egoavflow.planning.svdd_sampler import svdd_sample

    return svdd_sample


class ViewPolicy(ConditionalDiffusion):
    """pi_v(F_{t-h:t}, v_{t-h:t}, a_{t+1:t+T}) -> v_{t+1:t+T}, the 9-D camera targets ``(B, T, 9)``.

    The same context as f without the proprioception (paper). Condition groups: ``flow``, ``view``,
    ``action``.
    """

    def __init__(self, config: EgoAVFlowConfig, n_points: int):
        h, T = config.n_obs_steps, config.horizon
        super().__init__(
            config,
            CAMERA_POSE_DIM,
            {"flow": (h, 4 * n_points), "view": (h, CAMERA_POSE_DIM), "action": (T, GRIPPER_POSE_DIM)},
            prediction_type=config.view_prediction_type,
        )

    @staticmethod
    def conditions(flow_bhn4: Tensor, view_bh9: Tensor, actions_bt10: Tensor) -> dict[str, Tensor]:
        return {"flow": flow_bhn4.flatten(2), "view": view_bh9, "action": actions_bt10}

    @torch.no_grad()
    def sample_svdd(
        self,
        conditions: dict[str, Tensor],
        reward_fn: Callable[[Tensor], Tensor],
        inpaint_first: Tensor | None = None,
        generator: torch.Generator | None = None,
        sampler: Callable[..., Any] | None = None,
    ) -> Any:
        """Soft value-based decoding (Algorithm 1, RewMaxDiff): an ``SVDDResult`` with x0 ``(B, T, 9)``.

        ``reward_fn`` maps model-space candidates ``(B, M, T, 9)`` to rewards ``(B, M)``.
        """
        cfg = self.config
        batch_size = next(iter(conditions.values())).shape[0]
        sampler = sampler or default_svdd_sampler()
        return sampler(
            self.denoiser(conditions, repeats=cfg.num_candidates),
            self.sample_scheduler,
            reward_fn,
            (batch_size, cfg.horizon, self.sample_dim),
            cfg.num_candidates,
            cfg.num_inference_steps,
            eta=cfg.svdd_eta,
            alpha=cfg.svdd_alpha,
            generator=generator,
            inpaint_first=inpaint_first,
        )
