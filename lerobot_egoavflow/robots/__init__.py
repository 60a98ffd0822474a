"""Robot models: the WidowX 250 6DOF (manipulation) and the Unitree Z1 with a RealSense D435 (viewpoint).

``RobotConfig`` describes an arm (URDF, frames, limits, placement); ``RobotKinematics`` gives batched
FK, IK and posed meshes for it. See ``docs/robots.md``.
"""

from lerobot_egoavflow.robots.config import (
    ROBOT_CONFIGS,
    WIDOWX_250S,
    Z1_D435,
    RobotConfig,
    get_robot_config,
)
from lerobot_egoavflow.robots.kinematics import IKConfig, IKResult, RobotKinematics

__all__ = [
    "ROBOT_CONFIGS",
    "WIDOWX_250S",
    "Z1_D435",
    "IKConfig",
    "IKResult",
    "RobotConfig",
    "RobotKinematics",
    "get_robot_config",
]
