"""The gymnasium env: the WidowX manipulates, the Z1 moves the D435, both driven at 4 Hz by the
paper's 19-D action (next gripper pose in the marker frame, then next camera pose). The WidowX is
the WidowX AI (Trossen's meshes) unless ``arm="wx250s"`` picks the WidowX 250.

Observation (the dataset contract of :mod:`lerobot_egoavflow.features`, under LeRobot's env keys):

* ``agent_pos`` (10) -> ``observation.state``: the gripper-equivalent pose ``T_marker_gripper`` (the
  WidowX tool point moved back along the tool's x, ``RobotConfig.T_tool_gripper``) as position + 6D
  rotation, and the commanded gripper state (1 closed, 0 open, like the hand's closure in the converted data).
* ``flow`` (N, 4) -> ``observation.flow``: the N query points (object, then goal) in the marker
  frame with the tracking indicator = unobstructed line of sight in the true MuJoCo geometry AND
  inside the current camera's image; an unseen point keeps its last seen position (the converter's
  rule, :func:`lerobot_egoavflow.flow3d.hold_last_valid`; the start positions count as seen, as the
  query points are annotated in the first frame).
* ``camera_pose`` (9) -> ``observation.camera_pose``: ``T_marker_cam`` of the D435 optical frame.
* ``pixels`` -> ``{"ego": (H, W, 3) uint8}`` -> ``observation.images.ego``, ray cast (no OpenGL);
  optional ``depth`` (H, W, 1) float32 metres.

Action (19): each pose is turned into joint targets by the robots' IK, warm-started from the
previous targets. A target IK cannot reach is replaced by IK's best attempt (the reachable pose
nearest to it, within joint limits) and flagged in ``info``; joint targets are then clipped to the
joint speed limits over the 0.25 s step. Between steps the servo targets ramp linearly.

Grasp: when the gripper is commanded closed and the object's grasp point lies between the open
fingers, a weld engages and holds the object where it is in the tool frame (the fingers close on
its width); it releases when the gripper opens. The WidowX does not collide with task objects.

Reward: this step's R_vis (the paper's visibility reward of the current view: the share of all N
query points visible), so ``lerobot-eval``'s ``avg_sum_reward`` / episode length is the mean R_vis.

Success (``info["is_success"]``): the object rests upright inside the goal fixture within the
task's tolerance, released, AND at every step after the first action at least
``min_visible_fraction`` of the object's query points were visible (default 0.7: the share the
paper's coverage metric in section V-A counts as visible; with 4 object points, 3 must be seen).
``info["failure"]`` names the paper's failure categories (section V-D) in their chronological order:
``grasp_failure`` (never lifted), ``out_of_view`` (lifted, but visibility dropped below the
threshold at some step), ``object_pose_failure`` (seen throughout, not placed), or ``none``.
``info["is_success_in_image"]`` is the paper's literal wording ("if the object drifts out of FoV"):
the same, with the threshold on the object's points inside the image, occlusion ignored.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import ClassVar

import gymnasium as gym
import mujoco
import numpy as np
import trimesh

from lerobot_egoavflow.flow3d import hold_last_valid
from lerobot_egoavflow.geometry.camera import D435_COLOR
from lerobot_egoavflow.geometry.pose_vector import (
    camera_pose9_from_transform,
    camera_pose9_to_transform,
    gripper_pose10_from_transform,
    gripper_pose10_to_transform,
)
from lerobot_egoavflow.geometry.se3 import invert_transform, transform_points
from lerobot_egoavflow.perception.live_flow import LiveFlow
from lerobot_egoavflow.perception.live_perception import ArmsMask, LivePerceptionConfig, gripper_holds
from lerobot_egoavflow.robots.config import DEFAULT_MANIPULATION_ARM, Z1_D435, RobotConfig, get_robot_config
from lerobot_egoavflow.robots.kinematics import IKConfig, RobotKinematics
from lerobot_egoavflow.sim.camera_render import (
    RayCastCamera,
    ShadingConfig,
    points_in_view,
    segment_blockers,
)
from lerobot_egoavflow.sim.scene import (
    GROUP_OBJECT,
    GROUP_SCENE,
    GROUP_WIDOWX,
    GROUP_Z1,
    T_MARKER_WORLD,
    T_WORLD_MARKER,
    ArmHandle,
    SimScene,
    static_scene_mesh,
)
from lerobot_egoavflow.sim.tasks import TASK_NAMES, Task
from lerobot_egoavflow.sim.viewpoints import look_at_world, viewpoint_library

FAILURES = ("none", "grasp_failure", "out_of_view", "object_pose_failure")
# Where one of the object's query points is for the camera (EgoAVFlowEnv.object_sight): visible,
# outside the image, or in it behind the WidowX, the Z1, the static scene (table, shelf, fixtures)
# or the object's own far side.
SIGHT_CATEGORIES = ("visible", "outside_image", "widowx", "z1", "scene", "object")
_SIGHT_OF_GROUP = {GROUP_WIDOWX: "widowx", GROUP_Z1: "z1", GROUP_SCENE: "scene", GROUP_OBJECT: "object"}


def sight_categories(in_view_n: np.ndarray, blocker_n: np.ndarray, geom_group: np.ndarray) -> np.ndarray:
    """``(N,)`` indices into :data:`SIGHT_CATEGORIES` from each point's in-image flag and blocking geom
    (``-1``: clear; :func:`segment_blockers`), by the blocking geom's group (``geom_group``: the
    model's, per geom)."""
    # Any other group (the demonstrations' hand, parked under the table in the env) counts as scene.
    size = max(int(np.max(geom_group, initial=0)), *_SIGHT_OF_GROUP) + 1
    code_of_group = np.full(size, SIGHT_CATEGORIES.index("scene"))
    for group, name in _SIGHT_OF_GROUP.items():
        code_of_group[group] = SIGHT_CATEGORIES.index(name)
    blocker_n = np.asarray(blocker_n)
    blocked_by = np.where(blocker_n >= 0, code_of_group[np.asarray(geom_group)[np.maximum(blocker_n, 0)]], 0)
    return np.where(~np.asarray(in_view_n, dtype=bool), 1, blocked_by).astype(np.int64)


# The gripper-equivalent frame of the dataset behind the default arm's tool point (a property of the
# arm's tool, ``RobotConfig.T_tool_gripper``; the env uses its own arm's, ``EgoAVFlowEnv.T_tool_gripper``).
GRIPPER_FRAME_OFFSET_M = get_robot_config(DEFAULT_MANIPULATION_ARM).gripper_frame_offset_m
T_TOOL_GRIPPER = get_robot_config(DEFAULT_MANIPULATION_ARM).T_tool_gripper


@dataclass(frozen=True)
class EnvParams:
    """Physical and evaluation settings of :class:`EgoAVFlowEnv`."""

    control_hz: float = 4.0  # policy rate (the paper's 4 Hz)
    ramp_fraction: float = 0.4  # share of a control period over which servo targets ramp
    min_visible_fraction: float = 0.7  # object points that must be visible at every step for success
    los_surface_eps: float = 0.01  # segment test stops this short of a point (metres), as the reward does
    in_image_margin_px: float = 0.0  # in-image test margin at the full D435 resolution
    grasp_tolerance: tuple[float, float, float] = (
        0.02,
        0.02,
        0.025,
    )  # grasp point offset allowed in the tool frame
    grasp_yaw_tolerance: float = np.deg2rad(30.0)  # fingers vs the object's width axis (non-round objects)
    rest_speed: float = 0.03  # object speed below which it counts as resting, m/s
    settle_steps: int = 100  # physics steps the objects settle for at reset


class ArmIK:
    """The robots' IK as the env uses it: warm start first, random restarts only when needed.

    A warm-started solve from the previous targets keeps consecutive solutions on one branch; it is
    accepted when it converges, or nearly does (within ``near_tolerance``: close to a wrist
    singularity the solver stalls a hair short). Otherwise the solve with random restarts decides,
    and if nothing converges the attempt with the smaller error is returned as the nearest
    reachable pose. The restarts are seeded from the goal and the warm start, so a solve is a pure
    function of its inputs: episodes repeat, and the oracle can predict the env's joint targets.
    """

    def __init__(self, config, near_tolerance: tuple[float, float] = (0.004, 0.04)):
        self.local = RobotKinematics(config, ik_config=IKConfig(num_retries=0, max_iterations=60))
        self.full = RobotKinematics(config, ik_config=IKConfig())
        self.near_tolerance = near_tolerance

    def solve(self, T_base_link: np.ndarray, q_prev: np.ndarray) -> tuple[np.ndarray, bool, float]:
        """``(q, converged, position error)`` for one goal ``(4, 4)`` in the arm's base frame."""
        near_pos, near_rot = self.near_tolerance
        local = self.local.inverse(T_base_link[None], q_prev[None])
        if local.converged[0] or (
            local.position_error[0] <= near_pos and local.rotation_error[0] <= near_rot
        ):
            return local.q[0], True, float(local.position_error[0])
        key = np.round(np.concatenate([np.asarray(T_base_link)[:3].ravel(), q_prev]), 6)
        # Restarts seeded from the inputs: the solve is a function of the goal and the previous q.
        rng = np.random.default_rng(int.from_bytes(hashlib.sha256(key.tobytes()).digest()[:8], "little"))
        full = self.full.inverse(T_base_link[None], q_prev[None], rng=rng)
        if full.converged[0]:
            return full.q[0], True, float(full.position_error[0])
        cfg = self.full.ik_config
        err = [
            r.position_error[0] / cfg.pos_tolerance + r.rotation_error[0] / cfg.rot_tolerance
            for r in (local, full)
        ]
        best = local if err[0] <= err[1] else full
        return best.q[0], False, float(best.position_error[0])


class EgoAVFlowEnv(gym.Env):
    """WidowX + Z1/D435 occlusion tasks for ``lerobot-eval --env.type=egoavflow``."""

    metadata: ClassVar[dict] = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(
        self,
        task: str = "spray",
        image_size: tuple[int, int] = (240, 320),
        depth: bool = False,
        render_mode: str | None = "rgb_array",
        render_size: tuple[int, int] = (240, 320),
        episode_length: int = 80,
        params: EnvParams | None = None,
        pixels: bool = True,
        min_visible_fraction: float | None = None,
        wx_start_pose: Sequence[float] | None = None,
        arm: str | RobotConfig = DEFAULT_MANIPULATION_ARM,
        perception: str = "truth",
    ):
        if task not in TASK_NAMES:
            raise ValueError(f"EgoAVFlowEnv: unknown task {task!r}; choose one of {list(TASK_NAMES)}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"EgoAVFlowEnv: render_mode must be 'rgb_array' or None, got {render_mode!r}")
        self.params = params or EnvParams()
        if min_visible_fraction is not None:
            self.params = replace(self.params, min_visible_fraction=float(min_visible_fraction))
        self.task_spec = Task(task)
        self.task = task
        self.task_description = self.task_spec.description
        self.render_mode = render_mode
        self._max_episode_steps = int(episode_length)
        self.scene = SimScene(
            self.task_spec.fixtures,
            (self.task_spec.object.model,),
            T_marker_z1_base=self.task_spec.T_marker_z1_base,
            arm=arm,
        )
        self.wx_config: RobotConfig = self.scene.arm_config
        # The action's and observation's gripper-equivalent pose in the WidowX tool frame.
        self.T_tool_gripper = self.wx_config.T_tool_gripper
        self.arm = self.wx_config.name
        self._obj = self.task_spec.object.model.name
        self.wx: ArmHandle = self.scene.wx
        self.z1: ArmHandle = self.scene.z1
        self.wx_ik = ArmIK(self.wx_config)
        self.z1_ik = ArmIK(Z1_D435)
        self.wx_start_qpos = self.wx_config.home.copy()
        if wx_start_pose is not None:
            self.wx_start_qpos = self.wx_start_from_pose(wx_start_pose)
        self.library = viewpoint_library(task, arm=self.arm)
        self.z1_start_qpos = self.library.q_z1[self.library.start_view]

        h, w = image_size
        self.camera = D435_COLOR.scaled(w / D435_COLOR.width)
        if (self.camera.height, self.camera.width) != (h, w):
            raise ValueError(f"EgoAVFlowEnv: image_size {image_size} is not a 4:3 D435 image")
        self._render_camera = D435_COLOR.scaled(render_size[1] / D435_COLOR.width)
        common = dict(
            board=self.scene.board,
            board_geom=self.scene.board_geom,
            table_geom=self.scene.table_geom,
            T_world_marker=T_WORLD_MARKER,
        )
        self.use_pixels = pixels
        self.use_depth = depth
        if perception not in ("truth", "live"):
            raise ValueError(f"EgoAVFlowEnv: perception must be 'truth' or 'live', got {perception!r}")
        self.perception = perception
        self._live: LiveFlow | None = None
        self._arms_mask: ArmsMask | None = None  # the tracker's arm mask, as the rig's perception finds it
        # Live perception tracks points in the colour image: the objects carry a printed texture there.
        ego_shading = ShadingConfig(object_texture=0.6) if perception == "live" else None
        self._ego = RayCastCamera(self.scene.model, self.camera, shading=ego_shading, **common)
        self._ego_render = RayCastCamera(self.scene.model, self._render_camera, **common)
        self._overview = RayCastCamera(self.scene.model, self._render_camera, **common)
        self.T_world_overview = look_at_world(np.array([0.08, -0.95, 0.75]), np.array([0.08, -0.12, 0.05]))
        self._margin_px = self.params.in_image_margin_px * self.camera.width / D435_COLOR.width

        n = self.task_spec.n_points
        spaces = {
            "agent_pos": gym.spaces.Box(
                np.array([-2.0] * 3 + [-1.0] * 6 + [0.0], dtype=np.float32),
                np.array([2.0] * 3 + [1.0] * 6 + [1.0], dtype=np.float32),
                dtype=np.float32,
            ),
            "flow": gym.spaces.Box(
                np.tile(np.array([-2.0, -2.0, -2.0, 0.0], dtype=np.float32), (n, 1)),
                np.tile(np.array([2.0, 2.0, 2.0, 1.0], dtype=np.float32), (n, 1)),
                dtype=np.float32,
            ),
            "camera_pose": gym.spaces.Box(
                np.array([-2.0] * 3 + [-1.0] * 6, dtype=np.float32),
                np.array([2.0] * 3 + [1.0] * 6, dtype=np.float32),
                dtype=np.float32,
            ),
        }
        if pixels:
            spaces["pixels"] = gym.spaces.Dict({"ego": gym.spaces.Box(0, 255, (h, w, 3), dtype=np.uint8)})
        if depth:
            spaces["depth"] = gym.spaces.Box(0.0, 10.0, (h, w, 1), dtype=np.float32)
        self.observation_space = gym.spaces.Dict(spaces)
        # Positions in the marker frame (metres), 6D rotation entries, gripper command.
        low = np.array([-1.5] * 3 + [-1.0] * 6 + [0.0] + [-1.5] * 3 + [-1.0] * 6, dtype=np.float32)
        high = np.array([1.5] * 3 + [1.0] * 6 + [1.0] + [1.5] * 3 + [1.0] * 6, dtype=np.float32)
        self.action_space = gym.spaces.Box(low, high, dtype=np.float32)
        self._reset_state()

    # ------------------------------------------------------------------ episode state
    def _reset_state(self) -> None:
        self._step_count = 0
        self._wx_target = self.wx_start_qpos.copy()
        self._z1_target = self.z1_start_qpos.copy()
        self._gripper_closed = 0.0
        self._held_points = np.zeros((self.task_spec.n_points, 3))
        self._visible_ok = True
        self._in_image_ok = True
        self._ever_grasped = False
        self._ever_lifted = False
        self._achieved = False
        self._r_vis_sum = 0.0
        self._min_visible = 1.0
        self._T_obj_start = np.eye(4)
        self._last_visible = np.zeros(self.task_spec.n_points, dtype=bool)
        self._last_in_image = np.zeros(self.task_spec.n_points, dtype=bool)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = options or {}
        self._reset_state()
        sc = self.scene
        sc.reset()
        T_obj = self.task_spec.sample_start(self.np_random)
        if "wx_qpos" in options:
            self._wx_target = np.clip(
                np.asarray(options["wx_qpos"], dtype=np.float64), self.wx_config.lower, self.wx_config.upper
            )
        if "z1_qpos" in options:
            self._z1_target = np.clip(
                np.asarray(options["z1_qpos"], dtype=np.float64), Z1_D435.lower, Z1_D435.upper
            )
        sc.set_arm_qpos(self.wx, self._wx_target, self.wx_config.gripper_range[1])
        sc.set_arm_qpos(self.z1, self._z1_target)
        sc.set_object_pose(self._obj, T_obj)
        mujoco.mj_step(sc.model, sc.data, nstep=self.params.settle_steps)
        mujoco.mj_kinematics(sc.model, sc.data)
        self._T_obj_start = sc.object_pose(self._obj)
        self._held_points = self.task_spec.points_world(self._T_obj_start)
        if self.perception == "live":  # the annotation: where the query points are when tracking starts
            self._live = LiveFlow(self.camera, transform_points(T_MARKER_WORLD, self._held_points))
        obs = self._observation()
        return obs, self._info(obs_visible=self._last_visible)

    # ------------------------------------------------------------------ stepping
    def step(self, action):
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (19,) or not np.all(np.isfinite(a)):
            raise ValueError(
                f"EgoAVFlowEnv.step: action must be 19 finite numbers, got shape {np.shape(action)}"
            )
        sc, p = self.scene, self.params
        T_marker_gripper, g_cmd = gripper_pose10_to_transform(a[:10])
        T_marker_tool = T_marker_gripper @ invert_transform(self.T_tool_gripper)
        T_marker_cam = camera_pose9_to_transform(a[10:19])
        wx_q, wx_flag, wx_err = self._solve(self.wx, self.wx_ik, T_marker_tool, self._wx_target)
        z1_q, z1_flag, z1_err = self._solve(self.z1, self.z1_ik, T_marker_cam, self._z1_target)
        closed = float(g_cmd >= 0.5)
        self._update_grasp(closed)
        finger = self._finger_target(closed)

        n_sub = round(1.0 / (p.control_hz * sc.model.opt.timestep))
        n_ramp = max(1, round(p.ramp_fraction * n_sub))
        chunks = 5
        sizes = np.diff(np.linspace(0, n_sub, chunks + 1).round().astype(int))
        done = 0
        wx0, z10 = self._wx_target, self._z1_target
        f0 = sc.data.ctrl[self.wx.finger_actuators].copy()
        for size in sizes:
            done += size
            s = min(1.0, done / n_ramp)
            sc.data.ctrl[self.wx.actuators] = wx0 + s * (wx_q - wx0)
            sc.data.ctrl[self.z1.actuators] = z10 + s * (z1_q - z10)
            sc.data.ctrl[self.wx.finger_actuators] = f0 + s * (finger - f0)
            mujoco.mj_step(sc.model, sc.data, nstep=int(size))
        mujoco.mj_kinematics(sc.model, sc.data)  # poses of the final state (mj_step leaves them one step old)
        self._wx_target, self._z1_target = wx_q, z1_q
        self._gripper_closed = closed
        self._step_count += 1

        obs = self._observation()
        visible = self._last_visible
        k = self.task_spec.n_object_points
        frac = float(np.mean(visible[:k]))
        self._min_visible = min(self._min_visible, frac)
        self._visible_ok &= frac >= p.min_visible_fraction
        self._in_image_ok &= float(np.mean(self._last_in_image[:k])) >= p.min_visible_fraction
        self._r_vis_sum += float(np.mean(visible))
        T_obj = sc.object_pose(self._obj)
        if sc.grasped(self._obj) and self.task_spec.object_lifted(T_obj, self._T_obj_start):
            self._ever_lifted = True
        at_goal = self.task_spec.object_at_goal(T_obj)
        speed = float(
            np.linalg.norm(sc.data.qvel[sc.object_dof_adr[self._obj] : sc.object_dof_adr[self._obj] + 3])
        )
        self._achieved = at_goal and not sc.grasped(self._obj) and speed < p.rest_speed and self._ever_lifted
        terminated = self._achieved
        truncated = self._step_count >= self._max_episode_steps and not terminated
        info = self._info(
            obs_visible=visible,
            gripper_unreachable=wx_flag,
            camera_unreachable=z1_flag,
            gripper_ik_error=wx_err,
            camera_ik_error=z1_err,
            at_goal=at_goal,
        )
        return obs, float(np.mean(visible)), terminated, truncated, info

    def _solve(
        self, arm: ArmHandle, solver: ArmIK, T_marker_link: np.ndarray, q_prev: np.ndarray
    ) -> tuple[np.ndarray, bool, float]:
        """Joint targets for a marker-frame link pose: IK (best attempt if unreachable), speed-clipped."""
        q, converged, pos_err = solver.solve(invert_transform(arm.T_marker_base) @ T_marker_link, q_prev)
        step = arm.config.max_joint_step()
        return q_prev + np.clip(q - q_prev, -step, step), not converged, pos_err

    def wx_start_from_pose(self, gripper_pose10: Sequence[float]) -> np.ndarray:
        """The WidowX configuration nearest to a marker-frame gripper pose (10-D; its gripper value is
        ignored), by the env's IK from the home configuration: where an episode starts the arm.

        A policy trained on human demonstrations has seen gripper states only where the demonstrators'
        hands were; the benchmark starts the robot at the reachable pose nearest to a typical first
        hand pose of its training set (``docs/simulation.md``, "Start pose").
        """
        pose = np.asarray(gripper_pose10, dtype=np.float64).reshape(-1)
        if pose.shape != (10,) or not np.all(np.isfinite(pose)):
            raise ValueError(f"EgoAVFlowEnv: wx_start_pose must be 10 finite numbers, got {np.shape(pose)}")
        T_marker_gripper, _ = gripper_pose10_to_transform(pose)
        T_marker_tool = T_marker_gripper @ invert_transform(self.T_tool_gripper)
        T_base_tool = invert_transform(self.wx.T_marker_base) @ T_marker_tool
        q, _, _ = self.wx_ik.solve(T_base_tool, self.wx_config.home)
        return np.clip(q, self.wx_config.lower, self.wx_config.upper)

    def _update_grasp(self, closed: float) -> None:
        sc, p = self.scene, self.params
        obj = self.task_spec.object
        if closed < 0.5:
            if sc.grasped(self._obj):
                sc.release_grasp(self._obj)
            return
        if sc.grasped(self._obj) or self._gripper_closed >= 0.5:
            return  # already holding, or closed on nothing: closing again needs an open gripper first
        T_tool = sc.body_pose(self.wx.tool_body)
        T_obj = sc.object_pose(self._obj)
        grasp_point = T_obj[:3, 3] + T_obj[:3, :3] @ obj.grasp_point
        offset = T_tool[:3, :3].T @ (grasp_point - T_tool[:3, 3])
        if np.any(np.abs(offset) > np.asarray(p.grasp_tolerance)):
            return
        if not obj.round:
            # the fingers close along the tool's y; the object's width is along its own y
            c = abs(float(T_tool[:3, 1] @ T_obj[:3, 1]))
            if np.arccos(np.clip(c, -1.0, 1.0)) > p.grasp_yaw_tolerance:
                return
        sc.engage_grasp(self._obj)
        self._ever_grasped = True

    def _finger_target(self, closed: float) -> float:
        lo, hi = self.wx_config.gripper_range
        if closed < 0.5:
            return hi
        if self.scene.grasped(self._obj):
            return float(np.clip(self.task_spec.object.grasp_width / 2, lo, hi))
        return lo

    # ------------------------------------------------------------------ observation
    def T_world_cam(self, data: mujoco.MjData | None = None) -> np.ndarray:
        return self.scene.body_pose(self.z1.camera_body, data)

    def visibility(
        self, points_world: np.ndarray, T_world_cam: np.ndarray, data: mujoco.MjData | None = None
    ):
        """Per point: unobstructed line of sight (true geometry) AND inside the image, ``(N,)`` bool."""
        return self._sight(points_world, T_world_cam, data)[1]

    def object_sight(self) -> np.ndarray:
        """Where each of the object's query points is for the camera now, ``(K,)`` indices into
        :data:`SIGHT_CATEGORIES` (what hides the object when an episode fails out of view)."""
        points = self.task_spec.points_world(self.object_pose_world())[: self.task_spec.n_object_points]
        T_world_cam = self.T_world_cam()
        in_view = points_in_view(points, T_world_cam, self.camera, self._margin_px)
        return sight_categories(in_view, self._blockers(points, T_world_cam), self.scene.model.geom_group)

    def _blockers(
        self, points_world: np.ndarray, T_world_cam: np.ndarray, data: mujoco.MjData | None = None
    ) -> np.ndarray:
        """Per point the geom hiding it from the camera (true geometry), ``(N,)`` int, -1 where clear."""
        return segment_blockers(
            self.scene.model,
            self.scene.data if data is None else data,
            T_world_cam[:3, 3],
            points_world,
            body_exclude=self.z1.camera_housing_body,
            surface_eps=self.params.los_surface_eps,
        )

    def _sight(
        self, points_world: np.ndarray, T_world_cam: np.ndarray, data: mujoco.MjData | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Per point ``(N,)`` bool: inside the image, and visible (inside the image AND line of sight)."""
        in_view = points_in_view(points_world, T_world_cam, self.camera, self._margin_px)
        return in_view, in_view & (self._blockers(points_world, T_world_cam, data) < 0)

    def _observation(self) -> dict:
        sc = self.scene
        T_world_cam = self.T_world_cam()
        T_world_tool = sc.body_pose(self.wx.tool_body)
        points = self.task_spec.points_world(sc.object_pose(self._obj))
        self._last_in_image, visible = self._sight(points, T_world_cam)
        held = hold_last_valid(
            np.stack([self._held_points, points]), np.stack([np.ones_like(visible), visible])
        )[1]
        self._held_points = held
        self._last_visible = visible
        flow = np.concatenate(
            [transform_points(T_MARKER_WORLD, held), visible[:, None].astype(np.float64)], axis=1
        )
        rgb = depth = None
        if self.use_pixels or self.use_depth or self._live is not None:
            rgb, depth, _ = self._ego.render(sc.data, T_world_cam, self.z1.camera_housing_body)
        if self._live is not None:
            # The WidowX's tool pose (its FK on a rig) lets the tracker follow a carried object while the
            # closed gripper holds one (its jaws, as a rig's gripper reports them, stopped short).
            jaw_m = float(np.mean(sc.data.qpos[self.wx.finger_qpos_adr]))
            holding = gripper_holds(self._gripper_closed, jaw_m, self.wx_config.gripper_range[0])
            T_marker_gripper = T_MARKER_WORLD @ T_world_tool if holding else None
            T_marker_cam = T_MARKER_WORLD @ T_world_cam
            if self._arms_mask is None:
                self._arms_mask = ArmsMask(
                    self.wx.config, self.z1.config, self.wx.T_marker_base, self.z1.T_marker_base
                )
            q = sc.data.qpos
            mask = self._arms_mask(
                self.camera,
                T_marker_cam,
                depth,
                q[self.wx.qpos_adr],
                q[self.z1.qpos_adr],
                jaw_m,
                LivePerceptionConfig().mask_dilate_px,
            )
            flow = self._live.step(rgb, depth, T_marker_cam, T_marker_gripper, mask)
        obs = {
            "agent_pos": _box(
                gripper_pose10_from_transform(
                    T_MARKER_WORLD @ T_world_tool @ self.T_tool_gripper, self._gripper_closed
                ),
                2.0,
            ),
            "flow": _box(flow, 2.0),
            "camera_pose": _box(camera_pose9_from_transform(T_MARKER_WORLD @ T_world_cam), 2.0),
        }
        if self.use_pixels or self.use_depth:
            if self.use_pixels:
                obs["pixels"] = {"ego": rgb}
            if self.use_depth:
                obs["depth"] = np.clip(depth, 0.0, 10.0)[..., None].astype(np.float32)
        return obs

    def _info(self, obs_visible: np.ndarray, **extra) -> dict:
        k = self.task_spec.n_object_points
        frac = float(np.mean(obs_visible[:k]))
        steps = max(self._step_count, 1)
        if not self._ever_lifted:
            failure = "grasp_failure"
        elif not self._visible_ok:
            failure = "out_of_view"
        elif not self._achieved:
            failure = "object_pose_failure"
        else:
            failure = "none"
        info = {
            "is_success": bool(self._achieved and self._visible_ok),
            "visible_fraction": frac,
            "visible": obs_visible.copy(),
            "r_vis": float(np.mean(obs_visible)),
            "r_vis_mean": self._r_vis_sum / steps if self._step_count else float(np.mean(obs_visible)),
            "min_visible_fraction": self._min_visible,
            "visible_throughout": bool(self._visible_ok),
            # The paper's wording of a success ("if the object drifts out of FoV, we treat this trial as
            # a failure"): the same threshold on the object's points inside the image, occlusion ignored.
            "in_image_fraction": float(np.mean(self._last_in_image[:k])),
            "in_image_throughout": bool(self._in_image_ok),
            "is_success_in_image": bool(self._achieved and self._in_image_ok),
            "grasped": bool(self.scene.grasped(self._obj)),
            "failure": failure,
            "gripper_unreachable": False,
            "camera_unreachable": False,
            "gripper_ik_error": 0.0,
            "camera_ik_error": 0.0,
            "at_goal": False,
            "task_achieved": bool(self._achieved),
        }
        info.update(extra)
        return info

    # ------------------------------------------------------------------ privileged access (oracle)
    def static_scene_mesh(self) -> trimesh.Trimesh:
        """The static scene (table, board, riser, fixtures) in the marker frame: the sampler's ``M^e``
        when the true scene stands in for a reconstruction."""
        task = self.task_spec
        return static_scene_mesh(task.fixtures, self.scene.config, task.T_marker_z1_base)

    def object_pose_world(self) -> np.ndarray:
        return self.scene.object_pose(self._obj)

    def perfect_flow_observation(self) -> np.ndarray:
        """The ``flow`` observation ``(N, 4)`` of a perfect tracker: every query point at its true
        position (marker frame), flagged seen. The benchmark's ``--oracle-tracking`` feeds it to the
        policy to separate what pi_r can do from what the camera lets it see."""
        points = self.task_spec.points_world(self.object_pose_world())
        flow = np.concatenate([transform_points(T_MARKER_WORLD, points), np.ones((len(points), 1))], axis=1)
        return _box(flow, 2.0)

    # ------------------------------------------------------------------ rendering
    def render(self) -> np.ndarray:
        """An overview of the table and the D435's view side by side, ``(H, 2W, 3)`` uint8.

        Query points are drawn into the camera's view, green when visible, red when not; the camera
        is marked in the overview.
        """
        import cv2

        sc = self.scene
        T_world_cam = self.T_world_cam()
        overview, _, _ = self._overview.render(sc.data, self.T_world_overview)
        view, _, _ = self._ego_render.render(sc.data, T_world_cam, self.z1.camera_housing_body)
        points = self.task_spec.points_world(sc.object_pose(self._obj))
        cam = self._render_camera
        uv, z = cam.project(transform_points(invert_transform(T_world_cam), points))
        for (u, v), zi, vis in zip(uv, z, self._last_visible, strict=True):
            if zi > 0 and cam.in_image(np.array([u, v])):
                colour = (40, 220, 60) if vis else (230, 40, 40)
                cv2.circle(view, (round(u), round(v)), 3, colour, -1)
        uv_c, z_c = cam.project(
            transform_points(invert_transform(self.T_world_overview), T_world_cam[:3, 3][None])
        )
        if z_c[0] > 0 and cam.in_image(uv_c[0]):
            cv2.circle(overview, (round(uv_c[0, 0]), round(uv_c[0, 1])), 5, (250, 200, 0), 2)
        frame = np.concatenate([overview, view], axis=1)
        k = self.task_spec.n_object_points
        text = f"{self.task} t={self._step_count} visible {int(self._last_visible[:k].sum())}/{k}"
        cv2.putText(frame, text, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (20, 20, 20), 1, cv2.LINE_AA)
        return frame


def _box(x: np.ndarray, bound: float) -> np.ndarray:
    """float32 copy clamped to the observation box (keeps check_env happy if an object falls off)."""
    return np.clip(np.asarray(x, dtype=np.float64), -bound, bound).astype(np.float32)


__all__ = ["FAILURES", "SIGHT_CATEGORIES", "EgoAVFlowEnv", "EnvParams", "sight_categories"]
