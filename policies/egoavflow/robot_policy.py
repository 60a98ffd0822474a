"""The robot policy pi_r (paper IV-A): gripper action chunks from the 3D flow and proprioception history."""

from __future__ import annotations

from torch import Tensor

from lerobot_egoavflow.geometry.pose_vector import GRIPPER_POSE_DIM

from .configuration_egoavflow import EgoAVFlowConfig
from .diffusion_transformer import ConditionalDiffusion


class RobotPolicy(ConditionalDiffusion):
    """pi_r(F_{t-h:t}, p_{t-h:t}) -> a_{t+1:t+T}, the 10-D gripper targets ``(B, T, 10)``.

    Condition groups: ``flow`` (one token per history step holding all N points) and ``proprio``.
    """

    def __init__(self, config: EgoAVFlowConfig, n_points: int):
        h = config.n_obs_steps
        super().__init__(
            config, GRIPPER_POSE_DIM, {"flow": (h, 4 * n_points), "proprio": (h, GRIPPER_POSE_DIM)}
        )

    @staticmethod
    def conditions(flow_bhn4: Tensor, proprio_bh10: Tensor) -> dict[str, Tensor]:
        return {"flow": flow_bhn4.flatten(2), "proprio": proprio_bh10}
