"""Geometry core shared by conversion, policy, reward and simulation.

Frame conventions (written down once, see ``docs/frames.md``):

* Camera optical frame: x right, y down, z forward (OpenCV / RealSense).
* Marker frame: the ChArUco board's frame (origin at the board's first corner, z out of the board).
  Every trajectory in a dataset is expressed in it.
* ``T_a_b`` is the 4x4 homogeneous transform that maps points written in frame ``b`` into frame ``a``
  (``p_a = T_a_b @ p_b``); it is also the pose of frame ``b`` seen from frame ``a``. A camera pose in
  the marker frame is therefore ``T_marker_cam`` (camera-to-marker).
"""

from lerobot_egoavflow.geometry.camera import D435_COLOR, PinholeCamera
from lerobot_egoavflow.geometry.pose_vector import (
    CAMERA_POSE_DIM,
    GRIPPER_POSE_DIM,
    camera_pose9_from_transform,
    camera_pose9_to_transform,
    gripper_pose10_from_transform,
    gripper_pose10_to_transform,
)
from lerobot_egoavflow.geometry.rotation6d import matrix_to_rot6d, rot6d_to_matrix
from lerobot_egoavflow.geometry.se3 import (
    interpolate_rotation,
    invert_transform,
    make_transform,
    matrix_to_quat_xyzw,
    quat_xyzw_to_matrix,
    rotation_angle,
    rotvec_to_matrix,
    transform_points,
)

__all__ = [
    "CAMERA_POSE_DIM",
    "D435_COLOR",
    "GRIPPER_POSE_DIM",
    "PinholeCamera",
    "camera_pose9_from_transform",
    "camera_pose9_to_transform",
    "gripper_pose10_from_transform",
    "gripper_pose10_to_transform",
    "interpolate_rotation",
    "invert_transform",
    "make_transform",
    "matrix_to_quat_xyzw",
    "matrix_to_rot6d",
    "quat_xyzw_to_matrix",
    "rot6d_to_matrix",
    "rotation_angle",
    "rotvec_to_matrix",
    "transform_points",
]
