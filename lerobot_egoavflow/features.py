"""The dataset contract: feature names and shapes shared by the converter, the policy and the env.

All poses and points are in the marker frame (see ``lerobot_egoavflow.geometry``).
"""

from __future__ import annotations

from typing import Any

from lerobot_egoavflow.geometry.pose_vector import CAMERA_POSE_DIM, GRIPPER_POSE_DIM

STATE = "observation.state"  # p_t (10): gripper-equivalent position, 6D rotation, closed (1) / open (0)
FLOW = "observation.flow"  # F_t (N, 4): query points x, y, z and the tracking indicator (1 = observed)
CAMERA_POSE = "observation.camera_pose"  # v_t (9): position and 6D rotation of T_marker_cam
IMAGE = "observation.images.ego"  # egocentric colour video (H, W, 3)
DEPTH = "observation.images.depth"  # aligned depth video (H, W, 1), metres, optional
ACTION = "action"  # (19): next gripper pose target p_{t+1} (10) then next camera pose v_{t+1} (9)

ACTION_DIM = GRIPPER_POSE_DIM + CAMERA_POSE_DIM
ACTION_GRIPPER = slice(0, GRIPPER_POSE_DIM)
ACTION_CAMERA = slice(GRIPPER_POSE_DIM, ACTION_DIM)
FLOW_INDICATOR = 3  # channel of the indicator in the last axis of FLOW

_POSE_NAMES = ["x", "y", "z", "r11", "r21", "r31", "r12", "r22", "r32"]


def dataset_features(
    n_points: int, image_hw: tuple[int, int] = (480, 640), video: bool = True, depth: bool = False
) -> dict[str, dict[str, Any]]:
    """LeRobotDataset feature spec for an EgoAVFlow dataset with ``n_points`` query points."""
    h, w = image_hw
    features: dict[str, dict[str, Any]] = {
        STATE: {"dtype": "float32", "shape": (GRIPPER_POSE_DIM,), "names": [*_POSE_NAMES, "gripper"]},
        FLOW: {"dtype": "float32", "shape": (n_points, 4), "names": ["point", "xyz_indicator"]},
        CAMERA_POSE: {"dtype": "float32", "shape": (CAMERA_POSE_DIM,), "names": _POSE_NAMES},
        ACTION: {
            "dtype": "float32",
            "shape": (ACTION_DIM,),
            "names": [f"gripper.{n}" for n in [*_POSE_NAMES, "gripper"]]
            + [f"camera.{n}" for n in _POSE_NAMES],
        },
    }
    if video:
        features[IMAGE] = {"dtype": "video", "shape": (h, w, 3), "names": ["height", "width", "channels"]}
    if depth:
        features[DEPTH] = {
            "dtype": "video",
            "shape": (h, w, 1),
            "names": ["height", "width", "channels"],
            "info": {"is_depth_map": True},
        }
    return features
