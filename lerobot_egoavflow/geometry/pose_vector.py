"""The paper's pose vectors.

* Gripper pose / proprioception ``p_t`` (10): position (3), 6D rotation (6), gripper command (1; 1 =
  closed, 0 = open) of ``T_marker_gripper``.
* Camera pose ``v_t`` (9): position (3), 6D rotation (6) of ``T_marker_cam`` (camera optical frame).
"""

from __future__ import annotations

import numpy as np

from lerobot_egoavflow.geometry.rotation6d import matrix_to_rot6d, rot6d_to_matrix
from lerobot_egoavflow.geometry.se3 import make_transform

GRIPPER_POSE_DIM = 10
CAMERA_POSE_DIM = 9


def camera_pose9_from_transform(T_marker_cam: np.ndarray) -> np.ndarray:
    """``(..., 4, 4)`` to ``(..., 9)``."""
    T = np.asarray(T_marker_cam, dtype=np.float64)
    return np.concatenate([T[..., :3, 3], matrix_to_rot6d(T[..., :3, :3])], axis=-1)


def camera_pose9_to_transform(v9: np.ndarray) -> np.ndarray:
    """``(..., 9)`` to ``(..., 4, 4)``; the rotation part is re-orthonormalised."""
    v9 = np.asarray(v9, dtype=np.float64)
    return make_transform(rot6d_to_matrix(v9[..., 3:9]), v9[..., :3])


def gripper_pose10_from_transform(
    T_marker_gripper: np.ndarray, gripper_closed: np.ndarray | float
) -> np.ndarray:
    """``(..., 4, 4)`` and a gripper command ``(...)`` to ``(..., 10)``."""
    v9 = camera_pose9_from_transform(T_marker_gripper)
    g = np.broadcast_to(np.asarray(gripper_closed, dtype=np.float64), v9.shape[:-1])[..., None]
    return np.concatenate([v9, g], axis=-1)


def gripper_pose10_to_transform(p10: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(..., 10)`` to ``(T_marker_gripper (..., 4, 4), gripper command (...))``."""
    p10 = np.asarray(p10, dtype=np.float64)
    return camera_pose9_to_transform(p10[..., :9]), p10[..., 9]
