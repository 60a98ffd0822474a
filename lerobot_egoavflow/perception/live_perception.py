"""The policy's observation on a rig, tick by tick: ``observation.flow``, ``observation.state`` and
``observation.camera_pose`` (:mod:`lerobot_egoavflow.features`) from the two arms' joints and the
D435's colour and depth.

The camera pose is the Z1's forward kinematics to its camera link composed with the hand-eye
calibration; the state is the WidowX's gripper-equivalent pose (its tool point moved back along the
tool's x axis, the frame the human demonstrations' hand poses are retargeted to) in the marker frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from lerobot_egoavflow.features import CAMERA_POSE, FLOW, STATE
from lerobot_egoavflow.geometry.camera import PinholeCamera
from lerobot_egoavflow.geometry.pose_vector import camera_pose9_from_transform, gripper_pose10_from_transform
from lerobot_egoavflow.robots.config import RobotConfig, get_robot_config, tool_gripper_transform
from lerobot_egoavflow.robots.kinematics import RobotKinematics

from .live_flow import LiveFlow, LiveFlowConfig

# The rig's WidowX AI's gripper-equivalent frame (robots/config.py), the one the simulation uses too.
GRIPPER_FRAME_OFFSET_M = get_robot_config("widowx_ai").gripper_frame_offset_m
# A closed gripper holds something when its jaws stopped at least this far (per jaw, metres) short of
# their closed position: an object is between them. The task objects are 5.6-6.8 cm wide (2.8-3.4 cm
# per jaw); the WidowX AI's jaws close to 0.
HOLDING_MARGIN_M = 0.005


def gripper_holds(gripper_closed: float, jaw_m: float, closed_jaw_m: float) -> bool:
    """Whether a gripper commanded closed (``gripper_closed`` > 0.5) holds an object: its measured jaw
    position ``jaw_m`` stopped ``HOLDING_MARGIN_M`` short of ``closed_jaw_m``. A grasp that missed closes
    the jaws fully, and the tracker must then not move the object's points with the gripper."""
    return gripper_closed > 0.5 and jaw_m > closed_jaw_m + HOLDING_MARGIN_M


class ArmsMask:
    """The pixels showing the two arms, for the tracker (:meth:`LiveFlow.step`) and the scene mesh.

    Both arms' visual convex covers (``mesh="planning"``: never smaller than the visuals, a sixteenth of
    the vendor STLs' triangles, a third of their Embree cost), posed by their joints and the WidowX's jaws
    at their measured position, raycast from the camera (:func:`~.live_scene.robot_mask`). Undilated by
    default: the cover is the margin, and on the rig's 160 x 120 frames one pixel more hid a third of the
    carried bottle's visible points (agreement 0.85 -> 0.46)."""

    def __init__(
        self,
        widowx: RobotConfig,
        z1: RobotConfig,
        T_marker_widowx_base: np.ndarray,
        T_marker_z1_base: np.ndarray,
    ):
        self.widowx = RobotKinematics(widowx, mesh="planning")
        self.z1 = RobotKinematics(z1, mesh="planning")
        self.T_marker_widowx_base = np.asarray(T_marker_widowx_base, dtype=np.float64)
        self.T_marker_z1_base = np.asarray(T_marker_z1_base, dtype=np.float64)

    def __call__(
        self,
        camera: PinholeCamera,
        T_marker_cam: np.ndarray,
        depth_m: np.ndarray,
        q_widowx: np.ndarray,
        q_z1: np.ndarray,
        jaw_m: float | None = None,
        dilate_px: int = 0,
    ) -> np.ndarray:
        """``(H, W)`` bool. ``jaw_m``: the WidowX's jaw position (per jaw, metres; None: open)."""
        from .live_scene import LiveSceneConfig, robot_mask

        meshes = [
            kinematics.posed_mesh(np.asarray(q, dtype=np.float64)[None], T_marker_base, finger_b=jaw)[0]
            for kinematics, q, T_marker_base, jaw in (
                (self.widowx, q_widowx, self.T_marker_widowx_base, jaw_m),
                (self.z1, q_z1, self.T_marker_z1_base, None),
            )
        ]
        margin = LiveSceneConfig().mask_margin_m
        return robot_mask(meshes, camera, T_marker_cam, depth_m, margin_m=margin, dilate_px=dilate_px)


@dataclass(frozen=True)
class LivePerceptionConfig:
    flow: LiveFlowConfig = field(default_factory=LiveFlowConfig)  # the query-point tracker's settings
    gripper_frame_offset_m: float = GRIPPER_FRAME_OFFSET_M  # gripper-equivalent point behind the tool point
    # The tracker reads no depth where the arms are (their posed convex covers, :class:`ArmsMask`): the
    # WidowX passing in front of a point otherwise passes the public code's 10 cm depth rule and drags
    # the point along, and a grasp then carries it from the wrong place.
    mask_arms: bool = True
    mask_dilate_px: int = 0  # its dilation, pixels (the scene mesh's mask dilates it further)


def gripper_pose_in_marker(
    kinematics: RobotKinematics,
    q: np.ndarray,
    T_marker_base: np.ndarray,
    gripper_closed: float,
    offset_m: float = GRIPPER_FRAME_OFFSET_M,
) -> np.ndarray:
    """The WidowX's ``observation.state`` (10,): its gripper-equivalent pose from FK, marker frame."""
    T_base_tool = kinematics.forward(np.asarray(q, dtype=np.float64))[0]
    return gripper_pose10_from_transform(
        T_marker_base @ T_base_tool @ tool_gripper_transform(offset_m), gripper_closed
    )


def camera_pose_in_marker(
    kinematics: RobotKinematics, q: np.ndarray, T_marker_base: np.ndarray, T_link_cam: np.ndarray
) -> np.ndarray:
    """``T_marker_cam`` (4, 4) from the Z1's FK to its camera link and the hand-eye ``T_link_cam``."""
    link = kinematics.config.camera_link or kinematics.config.tool_link
    return T_marker_base @ kinematics.forward(np.asarray(q, dtype=np.float64), link=link)[0] @ T_link_cam


class LivePerception:
    """Stateful across ticks (tracker, last-valid memory): the dataset's observation features per tick."""

    def __init__(
        self,
        camera: PinholeCamera,
        widowx: RobotKinematics,
        z1: RobotKinematics,
        T_marker_widowx_base: np.ndarray,
        T_marker_z1_base: np.ndarray,
        T_link_cam: np.ndarray,
        config: LivePerceptionConfig | None = None,
    ):
        """``T_link_cam``: the hand-eye calibration (camera in the Z1's camera link)."""
        self.camera = camera
        self.widowx, self.z1 = widowx, z1
        self.T_marker_widowx_base = np.asarray(T_marker_widowx_base, dtype=np.float64)
        self.T_marker_z1_base = np.asarray(T_marker_z1_base, dtype=np.float64)
        self.T_link_cam = np.asarray(T_link_cam, dtype=np.float64)
        self.config = config or LivePerceptionConfig()
        self.flow: LiveFlow | None = None
        self.arms_mask = ArmsMask(widowx.config, z1.config, self.T_marker_widowx_base, self.T_marker_z1_base)
        self.last_arms_mask: np.ndarray | None = None  # the last tick's mask (``mask_arms``)

    def T_marker_cam(self, q_z1: np.ndarray) -> np.ndarray:
        return camera_pose_in_marker(self.z1, q_z1, self.T_marker_z1_base, self.T_link_cam)

    def start(self, query_uv_n2: np.ndarray, rgb: np.ndarray, depth_m: np.ndarray, q_z1: np.ndarray) -> None:
        """Start tracking the query pixels (clicked, or from :func:`transfer_query_pixels`) in a frame."""
        self.flow = LiveFlow.from_pixels(
            self.camera, query_uv_n2, rgb, depth_m, self.T_marker_cam(q_z1), self.config.flow
        )

    def step(
        self,
        rgb: np.ndarray,
        depth_m: np.ndarray,
        q_z1: np.ndarray,
        q_widowx: np.ndarray,
        gripper_closed: float,
        holding: bool | None = None,
        jaw_m: float | None = None,
    ) -> dict[str, np.ndarray]:
        """One tick: ``{observation.flow (N, 4), observation.state (10,), observation.camera_pose (9,)}``.

        ``holding``: whether the closed gripper holds an object (:func:`gripper_holds` of its measured
        jaws); None takes a closed gripper as holding. ``jaw_m``: the WidowX's measured jaw position (per
        jaw, metres), which poses its jaws in the arm mask (None: open)."""
        if self.flow is None:
            raise RuntimeError("LivePerception.step before start(): no query points to track")
        T_marker_cam = self.T_marker_cam(q_z1)
        # While the gripper holds an object its pose (FK) lets the tracker follow the carried object.
        T_marker_tool = None
        if gripper_closed > 0.5 and holding is not False:
            T_marker_tool = (
                self.T_marker_widowx_base @ self.widowx.forward(np.asarray(q_widowx, dtype=np.float64))[0]
            )
        mask = None
        if self.config.mask_arms:
            args = (self.camera, T_marker_cam, depth_m, q_widowx, q_z1, jaw_m, self.config.mask_dilate_px)
            mask = self.arms_mask(*args)
        self.last_arms_mask = mask
        flow_n4 = self.flow.step(rgb, depth_m, T_marker_cam, T_marker_tool, mask)
        state = gripper_pose_in_marker(
            self.widowx,
            q_widowx,
            self.T_marker_widowx_base,
            gripper_closed,
            self.config.gripper_frame_offset_m,
        )
        return {
            FLOW: flow_n4.astype(np.float32),
            STATE: state.astype(np.float32),
            CAMERA_POSE: camera_pose9_from_transform(T_marker_cam).astype(np.float32),
        }
