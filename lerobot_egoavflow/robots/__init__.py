"""Robot models: the WidowX AI and the WidowX 250 6DOF (manipulation), the Unitree Z1 with a RealSense
D435 (viewpoint).

``RobotConfig`` describes an arm (URDF or MJCF, frames, limits, placement); ``RobotKinematics`` gives batched
FK, IK and posed meshes for it. See ``docs/robots.md``.
"""

from lerobot_egoavflow.robots.config import (
    DEFAULT_MANIPULATION_ARM,
    MANIPULATION_ARMS,
    ROBOT_CONFIGS,
    WIDOWX_250S,
    WIDOWX_AI,
    Z1_D435,
    RobotConfig,
    get_robot_config,
)
from lerobot_egoavflow.robots.kinematics import IKConfig, IKResult, RobotKinematics

__all__ = [
    "DEFAULT_MANIPULATION_ARM",
    "MANIPULATION_ARMS",
    "ROBOT_CONFIGS",
    "WIDOWX_250S",
    "WIDOWX_AI",
    "Z1_D435",
    "IKConfig",
    "IKResult",
    "RobotConfig",
    "RobotKinematics",
    "get_robot_config",
]
