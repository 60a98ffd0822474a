"""The future 3D flow model f (paper IV-A): how the planned robot motion moves the query points."""

from __future__ import annotations

from torch import Tensor

from lerobot_egoavflow.geometry.pose_vector import CAMERA_POSE_DIM, GRIPPER_POSE_DIM

from .configuration_egoavflow import EgoAVFlowConfig
from .diffusion_transformer import ConditionalDiffusion


class FlowModel(ConditionalDiffusion):
    """f(F_{t-h:t}, p_{t-h:t}, v_{t-h:t}, a_{t+1:t+T}) -> F_{t+1:t+T} ``(B, T, N, 4)``.

    The sequence has one token per future step holding all N points (x, y, z, indicator). Condition
    groups: ``flow``, ``proprio``, ``view`` (histories) and ``action`` (the T future gripper targets:
    ground truth while training, pi_r's sample at inference).
    """

    def __init__(self, config: EgoAVFlowConfig, n_points: int):
        h, T = config.n_obs_steps, config.horizon
        super().__init__(
            config,
            4 * n_points,
            {
                "flow": (h, 4 * n_points),
                "proprio": (h, GRIPPER_POSE_DIM),
                "view": (h, CAMERA_POSE_DIM),
                "action": (T, GRIPPER_POSE_DIM),
            },
        )
        self.n_points = n_points

    @staticmethod
    def conditions(
        flow_bhn4: Tensor, proprio_bh10: Tensor, view_bh9: Tensor, actions_bt10: Tensor
    ) -> dict[str, Tensor]:
        return {
            "flow": flow_bhn4.flatten(2),
            "proprio": proprio_bh10,
            "view": view_bh9,
            "action": actions_bt10,
        }

    @staticmethod
    def to_sequence(flow_btn4: Tensor) -> Tensor:
        return flow_btn4.flatten(2)

    def from_sequence(self, x_btd: Tensor) -> Tensor:
        return x_btd.unflatten(2, (self.n_points, 4))
