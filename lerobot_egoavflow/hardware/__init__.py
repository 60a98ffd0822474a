"""LeRobot robots and cameras of the EgoAVFlow rig: the WidowX AI, the Unitree Z1, the rig with its D435.

Importing this package registers the robot types ``widowx_ai``, ``z1`` and ``egoavflow_rig`` and the
camera type ``egoavflow_mujoco`` with LeRobot (the plugin imports it, so every LeRobot CLI knows them).
LeRobot's factories find each device class here by its config's name without "Config".
"""

from lerobot_egoavflow.hardware.mujoco_camera import MujocoCamera, MujocoCameraConfig
from lerobot_egoavflow.hardware.rig import EgoAVFlowRig, EgoAVFlowRigConfig
from lerobot_egoavflow.hardware.widowx_ai import WidowXAI, WidowXAIConfig
from lerobot_egoavflow.hardware.z1 import Z1, Z1Config

__all__ = [
    "Z1",
    "EgoAVFlowRig",
    "EgoAVFlowRigConfig",
    "MujocoCamera",
    "MujocoCameraConfig",
    "WidowXAI",
    "WidowXAIConfig",
    "Z1Config",
]
