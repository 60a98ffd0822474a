"""The simulated rig's task scene: a sim task's table, board, fixtures and object around the rig's arms.

With ``--robot.z1.mujoco_task=spray`` (any :data:`~lerobot_egoavflow.sim.tasks.TASK_NAMES`) the Z1's
MuJoCo backend runs in the scene the simulation env builds for that task (:class:`SimScene` of
:class:`Task`: one definition of table, board, fixtures, object and the two arms' placements), and
the ``egoavflow_mujoco`` D435 renders it with the env's ray-cast camera (the objects' printed
texture on, as for the env's live perception), so the live perception of a rollout sees what the
env's policy sees.

The Z1 is simulated here (its position servos, stepped by its backend). The WidowX AI's physics is
``trossen_arm_sim``'s; here it is a puppet posed from the joints the rig reads from the controller
(:meth:`RigTaskScene.pose_widowx`), touching nothing, with the env's kinematic grasp: when the
carriages close with the object's grasp point between them the object is held where it is in the
tool frame, and it is let go when they open. The truth a test checks the live flow against is
:meth:`RigTaskScene.query_points_marker`: the task's query points in the marker frame and whether
the D435 sees each (inside the image and an unobstructed line of sight in the true geometry).
"""

from __future__ import annotations

import threading

import mujoco
import numpy as np

from lerobot_egoavflow.geometry.camera import D435_COLOR, PinholeCamera
from lerobot_egoavflow.geometry.se3 import invert_transform, transform_points
from lerobot_egoavflow.robots import Z1_D435
from lerobot_egoavflow.sim.camera_render import RayCastCamera, ShadingConfig, points_in_view, segment_blockers
from lerobot_egoavflow.sim.egoavflow_env import EnvParams
from lerobot_egoavflow.sim.scene import T_MARKER_WORLD, T_WORLD_MARKER, SimScene
from lerobot_egoavflow.sim.tasks import TASK_NAMES, Task

# The rig's WidowX model (its driver's joints joint_0..joint_5 and the left carriage).
RIG_WIDOWX = "widowx_ai"
# Texture contrast of the objects' print (the env's, with --env.perception=live).
OBJECT_TEXTURE = 0.6


class RigTaskScene:
    """A sim task's scene with the rig's two arms; the Z1 servoed, the WidowX posed from readings.

    ``object_seed`` draws the object's start in its start fixture as the env's ``reset(seed=...)``
    does (the same pose for the same seed).
    """

    def __init__(self, task: str, object_seed: int = 0, params: EnvParams | None = None):
        if task not in TASK_NAMES:
            raise ValueError(f"z1: mujoco_task must be one of {list(TASK_NAMES)}, got {task!r}")
        self.task = Task(task)
        self.params = params or EnvParams()
        self.scene = SimScene(
            self.task.fixtures,
            (self.task.object.model,),
            T_marker_z1_base=self.task.T_marker_z1_base,
            arm=RIG_WIDOWX,
        )
        sc = self.scene
        self.model, self.data = sc.model, sc.data
        self.lock = threading.Lock()
        self.z1, self.wx = sc.z1, sc.wx
        self._obj = self.task.object.model.name
        # The WidowX is a puppet of the controller's readings: it collides with nothing here.
        on_wx = np.isin(self.model.geom_bodyid, self.wx.bodies)
        self.model.geom_contype[on_wx] = 0
        self.model.geom_conaffinity[on_wx] = 0
        sc.reset()
        sc.set_arm_qpos(self.wx, self.wx.config.home, self.wx.config.gripper_range[1])
        sc.set_arm_qpos(self.z1, Z1_D435.home)
        sc.set_object_pose(self._obj, self.task.sample_start(np.random.default_rng(object_seed)))
        mujoco.mj_step(self.model, self.data, nstep=self.params.settle_steps)
        mujoco.mj_kinematics(self.model, self.data)
        self._T_tool_obj: np.ndarray | None = None  # the object in the tool frame while held
        self._cameras: dict[tuple[int, int], RayCastCamera] = {}

    # ------------------------------------------------------------------ placements
    @property
    def T_marker_widowx_base(self) -> np.ndarray:
        return self.wx.T_marker_base

    @property
    def T_marker_z1_base(self) -> np.ndarray:
        return self.z1.T_marker_base

    # ------------------------------------------------------------------ the WidowX puppet
    def pose_widowx(self, q: np.ndarray, carriage_m: float) -> None:
        """Pose the WidowX at the controller's joints ``q`` (6) and left-carriage opening (m); grasp
        or release the object as the carriages close or open, carry it while held."""
        obj = self.task.object
        lo, hi = self.wx.config.gripper_range
        held_opening = float(np.clip(obj.grasp_width / 2, lo, hi))
        with self.lock:
            sc = self.scene
            if self._T_tool_obj is not None and carriage_m > held_opening + 0.002:
                sc.release_grasp(self._obj)
                self._T_tool_obj = None
            fingers = held_opening if self._T_tool_obj is not None else float(np.clip(carriage_m, lo, hi))
            sc.set_arm_qpos(self.wx, np.asarray(q, dtype=np.float64), fingers)
            mujoco.mj_kinematics(self.model, self.data)
            T_tool = sc.body_pose(self.wx.tool_body)
            if self._T_tool_obj is None and carriage_m < held_opening and self._between_fingers(T_tool):
                sc.engage_grasp(self._obj)
                self._T_tool_obj = invert_transform(T_tool) @ sc.object_pose(self._obj)
                sc.set_arm_qpos(self.wx, np.asarray(q, dtype=np.float64), held_opening)
            if self._T_tool_obj is not None:
                sc.set_object_pose(self._obj, T_tool @ self._T_tool_obj)
            mujoco.mj_forward(self.model, self.data)

    def _between_fingers(self, T_tool: np.ndarray) -> bool:
        """The env's grasp test: the object's grasp point inside the tool's tolerance box (and, for a
        non-round object, its width across the fingers)."""
        obj, p = self.task.object, self.params
        T_obj = self.scene.object_pose(self._obj)
        grasp_point = T_obj[:3, 3] + T_obj[:3, :3] @ obj.grasp_point
        offset = T_tool[:3, :3].T @ (grasp_point - T_tool[:3, 3])
        if np.any(np.abs(offset) > np.asarray(p.grasp_tolerance)):
            return False
        if obj.round:
            return True
        c = abs(float(T_tool[:3, 1] @ T_obj[:3, 1]))
        return bool(np.arccos(np.clip(c, -1.0, 1.0)) <= p.grasp_yaw_tolerance)

    @property
    def holding(self) -> bool:
        return self._T_tool_obj is not None

    # ------------------------------------------------------------------ the D435 and the truth
    def T_world_cam(self) -> np.ndarray:
        return self.scene.body_pose(self.z1.camera_body)

    @staticmethod
    def camera(width: int, height: int) -> PinholeCamera:
        """The simulated D435's intrinsics at ``width`` x ``height`` (the D435's, scaled; 4:3)."""
        cam = D435_COLOR.scaled(width / D435_COLOR.width)
        if (cam.width, cam.height) != (width, height):
            raise ValueError(
                f"egoavflow_mujoco: a task scene renders the D435 at 4:3 ({D435_COLOR.width}x"
                f"{D435_COLOR.height} scaled), got width {width} height {height}"
            )
        return cam

    def render(self, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
        """The D435's colour ``(H, W, 3)`` uint8 and depth ``(H, W)`` metres (0: no return)."""
        key = (width, height)
        if key not in self._cameras:
            self._cameras[key] = RayCastCamera(
                self.model,
                self.camera(width, height),
                shading=ShadingConfig(object_texture=OBJECT_TEXTURE),
                board=self.scene.board,
                board_geom=self.scene.board_geom,
                table_geom=self.scene.table_geom,
                T_world_marker=T_WORLD_MARKER,
            )
        with self.lock:
            rgb, depth, _ = self._cameras[key].render(
                self.data, self.T_world_cam(), self.z1.camera_housing_body
            )
        return rgb, depth

    def query_points_marker(self, camera: PinholeCamera | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The task's ``N`` query points now, marker frame ``(N, 3)``, and whether the D435 sees each
        ``(N,)`` (inside ``camera``'s image, default the full D435, and an unobstructed line of sight)."""
        with self.lock:
            points = self.task.points_world(self.scene.object_pose(self._obj))
            T_world_cam = self.T_world_cam()
            in_view = points_in_view(points, T_world_cam, camera or D435_COLOR)
            clear = (
                segment_blockers(
                    self.model,
                    self.data,
                    T_world_cam[:3, 3],
                    points,
                    body_exclude=self.z1.camera_housing_body,
                    surface_eps=self.params.los_surface_eps,
                )
                < 0
            )
        return transform_points(T_MARKER_WORLD, points), in_view & clear
