"""The scripted oracle (privileged: it reads the true object pose) and the best-fixed-camera baseline.

The oracle's gripper follows a waypoint plan built from the true start pose: approach along the
fixture axis, close, lift, leave the start fixture, carry at a height that clears every rim, enter
the goal fixture, release, back off. Its camera follows a plan over the library viewpoints
(:mod:`lerobot_egoavflow.sim.viewpoints`) that keeps the query points visible at the most steps
(:class:`ScriptedOracle`). The fixed-camera baseline runs the same gripper plan with the camera held
at one library viewpoint from the first frame; the best one is chosen on calibration seeds
(:func:`best_fixed_view`).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from lerobot_egoavflow.geometry.pose_vector import (
    camera_pose9_from_transform,
    camera_pose9_to_transform,
    gripper_pose10_from_transform,
    gripper_pose10_to_transform,
)
from lerobot_egoavflow.geometry.se3 import invert_transform, make_transform
from lerobot_egoavflow.robots.config import Z1_D435
from lerobot_egoavflow.sim.camera_render import geomgroup_mask, segment_visible
from lerobot_egoavflow.sim.egoavflow_env import ArmIK, EgoAVFlowEnv
from lerobot_egoavflow.sim.scene import GROUP_Z1, T_MARKER_WORLD, T_WORLD_MARKER
from lerobot_egoavflow.sim.tasks import FixtureSlot, Task, tool_pose_for_grasp, yaw_matrix, yaw_of
from lerobot_egoavflow.sim.viewpoints import z1_touches_anything


@dataclass(frozen=True)
class Waypoint:
    position: np.ndarray  # tool point, world frame
    yaw: float  # tool yaw (tool x horizontal, z up)
    closed: float  # gripper command
    max_step: float  # metres per control step on the way here
    hold: int = 0  # extra control steps to stay here


@dataclass(frozen=True)
class PlanConfig:
    carry_step: float = 0.04  # metres per control step in free space
    lift_step: float = 0.03  # metres per control step when lifting out of / lowering into fixtures
    fine_step: float = 0.03  # metres per control step inside fixtures
    back_off: float = 0.2  # distance out of a shelf / away from a placed object, metres
    shelf_lift: float = 0.015  # lift inside a shelf, metres (unless the shelf's slot sets its own)
    release_drop: float = 0.008  # height above the goal floor the object is released at
    close_steps: int = 1  # steps the gripper stays still while closing / opening


def _axis(slot: FixtureSlot) -> np.ndarray:
    return slot.T_world_slot[:3, 0]


def plan_waypoints(task: Task, T_world_obj: np.ndarray, cfg: PlanConfig = PlanConfig()) -> list[Waypoint]:
    """The oracle's gripper plan for an object at ``T_world_obj`` (in the start fixture)."""
    obj = task.object
    s, g = task.start_slot, task.goal_slot
    ys, yg = s.yaw, g.yaw
    T_world_tool = tool_pose_for_grasp(T_world_obj, obj, ys)
    grasp = T_world_tool[:3, 3]
    up = np.array([0.0, 0.0, 1.0])
    carry_z = max(s.clear_height, g.clear_height, 0.2)
    wps: list[Waypoint] = []
    if s.kind == "shelf":
        lift = cfg.shelf_lift if s.lift is None else s.lift
        outside = grasp - cfg.back_off * _axis(s)
        wps += [Waypoint(outside, ys, 0.0, cfg.carry_step), Waypoint(grasp, ys, 0.0, cfg.fine_step)]
        wps += [Waypoint(grasp, ys, 1.0, cfg.fine_step, hold=cfg.close_steps)]
        lifted = grasp + lift * up
        out = outside + lift * up
        wps += [Waypoint(lifted, ys, 1.0, cfg.fine_step), Waypoint(out, ys, 1.0, cfg.fine_step, hold=1)]
        wps += [Waypoint(np.array([out[0], out[1], carry_z]), ys, 1.0, cfg.lift_step)]
    else:
        above = np.array([grasp[0], grasp[1], carry_z])
        # A pause above the object before going down: the camera settles on a view from above first.
        wps += [Waypoint(above, ys, 0.0, cfg.carry_step, hold=2), Waypoint(grasp, ys, 0.0, cfg.carry_step)]
        wps += [Waypoint(grasp, ys, 1.0, cfg.fine_step, hold=cfg.close_steps)]
        wps += [Waypoint(above, ys, 1.0, cfg.lift_step)]
    # The object keeps its pose in the tool frame; place its base at the goal slot, turned with the tool.
    T_tool_obj = invert_transform(T_world_tool) @ T_world_obj
    T_goal_obj = make_transform(yaw_matrix(yg + yaw_of(T_tool_obj)), g.T_world_slot[:3, 3])
    goal = (T_goal_obj @ invert_transform(T_tool_obj))[:3, 3]
    if g.kind == "shelf":
        place = goal + cfg.release_drop * up
        outside = goal - cfg.back_off * _axis(g)
        lifted_out = outside + cfg.shelf_lift * up
        wps += [Waypoint(np.array([outside[0], outside[1], carry_z]), yg, 1.0, cfg.carry_step)]
        wps += [
            # Down in front of the shelf, then a pause: a camera looking into the shelf sits low.
            Waypoint(lifted_out, yg, 1.0, cfg.lift_step, hold=2),
            Waypoint(place + cfg.shelf_lift * up, yg, 1.0, cfg.fine_step),
        ]
        wps += [
            Waypoint(place, yg, 1.0, cfg.fine_step),
            Waypoint(place, yg, 0.0, cfg.fine_step, hold=cfg.close_steps),
        ]
        wps += [Waypoint(outside + cfg.release_drop * up, yg, 0.0, cfg.fine_step, hold=8)]
    else:
        place = goal + cfg.release_drop * up
        wps += [Waypoint(np.array([place[0], place[1], carry_z]), yg, 1.0, cfg.carry_step)]
        wps += [
            Waypoint(place, yg, 1.0, cfg.lift_step),
            Waypoint(place, yg, 0.0, cfg.fine_step, hold=cfg.close_steps),
        ]
        back = place - cfg.back_off * _axis(g)
        wps += [
            Waypoint(back, yg, 0.0, cfg.fine_step),
            Waypoint(back + 0.1 * up, yg, 0.0, cfg.fine_step, hold=8),
        ]
    return wps


def interpolate_plan(start_position: np.ndarray, start_yaw: float, waypoints: list[Waypoint]) -> list[tuple]:
    """Per-control-step ``(position, yaw, closed)`` targets along the waypoints."""
    out = []
    p, yaw = np.asarray(start_position, dtype=np.float64), start_yaw
    for wp in waypoints:
        dyaw = (wp.yaw - yaw + np.pi) % (2 * np.pi) - np.pi
        n = max(1, int(np.ceil(max(np.linalg.norm(wp.position - p) / wp.max_step, abs(dyaw) / 0.35))))
        for i in range(1, n + 1):
            out.append((p + (wp.position - p) * i / n, yaw + dyaw * i / n, wp.closed))
        out += [(wp.position.copy(), yaw + dyaw, wp.closed)] * wp.hold
        p, yaw = wp.position.copy(), yaw + dyaw
    return out


@dataclass(frozen=True)
class CameraPlanConfig:
    visible_bonus: float = 10.0  # reward for a step whose object visibility meets the env's threshold
    full_bonus: float = 8.0  # extra reward when every object point is visible (a margin)
    object_weight: float = 3.0  # reward per unit visible fraction of the object's points
    goal_weight: float = 1.0  # reward per unit visible fraction of the goal's points
    motion_cost: float = 0.3  # cost per radian of Z1 joint motion (sum over joints)
    speed_margin: float = 0.8  # share of the joint speed limit a planned step may use
    image_margin_px: float = 4.0  # planned views keep points this far inside the image (full D435 px)


class ScriptedOracle:
    """Drives an :class:`EgoAVFlowEnv` with the privileged plan.

    ``camera="oracle"`` plans the camera: at reset the gripper plan is rolled out kinematically (IK
    per step, the object carried rigidly between grasp and release), every library view's
    visibility of the query points is computed at every planned step, and dynamic programming over
    the views picks the sequence with the most visible steps that the Z1 can follow within its joint
    speed limits. An integer ``camera`` holds that library view from the first frame (a fixed camera).
    """

    def __init__(
        self,
        env: EgoAVFlowEnv,
        camera: str | int = "oracle",
        plan: PlanConfig = PlanConfig(),
        camera_plan: CameraPlanConfig = CameraPlanConfig(),
    ):
        if camera != "oracle" and not (0 <= int(camera) < len(env.library.q_z1)):
            raise ValueError(
                f"ScriptedOracle: camera must be 'oracle' or a library view index, got {camera!r}"
            )
        self.env = env
        self.camera = camera
        self.plan_cfg = plan
        self.camera_cfg = camera_plan
        self.library = env.library
        self._ik = ArmIK(env.wx_config)
        self._z1_ik = ArmIK(Z1_D435)
        self._scratch = mujoco.MjData(env.scene.model)
        self._steps: list[tuple] = []
        self._views: np.ndarray = np.zeros(0, dtype=int)
        self._t = 0
        step = env.z1.config.max_joint_step() * camera_plan.speed_margin
        dq = np.abs(self.library.q_z1[:, None] - self.library.q_z1[None])  # (V, V, 6)
        self._adjacent = np.all(dq <= step, axis=-1)
        self._motion = dq.sum(axis=-1)

    def reset_options(self) -> dict:
        """``env.reset`` options that start the Z1 where this oracle's camera starts."""
        if self.camera == "oracle":
            return {}
        return {"z1_qpos": self.library.q_z1[int(self.camera)]}

    def reset(self) -> None:
        """Plan the episode from the env's current (just reset) state."""
        env = self.env
        T_tool = env.scene.body_pose(env.wx.tool_body)
        yaw = float(np.arctan2(T_tool[1, 0], T_tool[0, 0]))
        waypoints = plan_waypoints(env.task_spec, env.object_pose_world(), self.plan_cfg)
        self._steps = interpolate_plan(T_tool[:3, 3], yaw, waypoints)
        self._t = 0
        if self.camera == "oracle":
            states = self.planned_states()
            self._views = self._plan_views(self.planned_visibility(states), states)

    def _tool_target(self, t: int) -> tuple[np.ndarray, float]:
        p, yaw, closed = self._steps[min(t, len(self._steps) - 1)]
        return make_transform(yaw_matrix(yaw), p), closed

    def act(self) -> np.ndarray:
        T_tool, closed = self._tool_target(self._t)
        if self.camera == "oracle":
            v = int(self._views[min(self._t, len(self._views) - 1)])
        else:
            v = int(self.camera)
        self._t += 1
        T_cam = self.library.T_world_cam[v]
        return np.concatenate(
            [
                gripper_pose10_from_transform(T_MARKER_WORLD @ T_tool @ self.env.T_tool_gripper, closed),
                camera_pose9_from_transform(T_MARKER_WORLD @ T_cam),
            ]
        ).astype(np.float32)

    # ------------------------------------------------------------------ the camera plan
    def planned_states(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """``(WidowX q, T_world_obj)`` after each planned step (kinematic rollout of the plan)."""
        env = self.env
        T_obj = env.object_pose_world()
        q = env._wx_target.copy()  # the env chains its IK from its previous joint targets
        T_base_world = invert_transform(env.wx.T_world_base)
        T_tool_obj = None
        states = []
        for t in range(len(self._steps)):
            T_tool, closed = self._tool_target(t)
            q_ik, _, _ = self._ik.solve(T_base_world @ _as_commanded_tool(T_tool, env.T_tool_gripper), q)
            q = q + np.clip(q_ik - q, -env.wx.config.max_joint_step(), env.wx.config.max_joint_step())
            T_tool_reached = env.wx.T_world_base @ self._ik.local.forward(q)[0]
            if closed >= 0.5 and T_tool_obj is None:
                T_tool_obj = invert_transform(T_tool_reached) @ T_obj
            elif closed < 0.5 and T_tool_obj is not None:
                T_tool_obj = None
                T_obj = T_obj.copy()
                T_obj[2, 3] -= self.plan_cfg.release_drop  # it drops onto the floor
            if T_tool_obj is not None:
                T_obj = T_tool_reached @ T_tool_obj
            states.append((q, T_obj))
        return states

    def planned_visibility(self, states: list | None = None) -> np.ndarray:
        """Visible share of object and goal points per planned step and library view, ``(T, V, 2)``.

        Rays leave the Z1 out (its own links do not block its camera); the env's check includes it.
        """
        env, sc, lib = self.env, self.env.scene, self.library
        d = self._scratch
        k = env.task_spec.n_object_points
        margin = self.camera_cfg.image_margin_px * env.camera.width / 640.0
        mask = geomgroup_mask(exclude=(GROUP_Z1,))
        threshold = env.params.min_visible_fraction
        mujoco.mj_copyData(d, sc.model, sc.data)
        states = self.planned_states() if states is None else states
        out = np.zeros((len(states), len(lib.q_z1), 2))
        T_cam_world = invert_transform(lib.T_world_cam)  # (V, 4, 4)
        for t, (q, T_obj) in enumerate(states):
            d.qpos[env.wx.qpos_adr] = q
            sc.set_object_pose(env._obj, T_obj, d)
            mujoco.mj_kinematics(sc.model, d)
            points = env.task_spec.points_world(T_obj)
            p_cam = np.einsum("vij,nj->vni", T_cam_world[:, :3, :3], points) + T_cam_world[:, None, :3, 3]
            in_view = env.camera.sees(p_cam, margin)  # (V, N)
            # Views that cannot reach the threshold even unobstructed count as seeing nothing.
            for v in np.flatnonzero(in_view[:, :k].mean(axis=1) >= threshold):
                los = segment_visible(
                    sc.model,
                    d,
                    lib.T_world_cam[v, :3, 3],
                    points,
                    geomgroup=mask,
                    surface_eps=env.params.los_surface_eps,
                )
                vis = in_view[v] & los
                out[t, v, 0] = vis[:k].mean()
                out[t, v, 1] = vis[k:].mean()
        return out

    def _reward(self, vis_tv2: np.ndarray) -> np.ndarray:
        cfg = self.camera_cfg
        threshold = self.env.params.min_visible_fraction
        return (
            cfg.visible_bonus * (vis_tv2[..., 0] >= threshold)
            + cfg.full_bonus * (vis_tv2[..., 0] >= 1.0)
            + cfg.object_weight * vis_tv2[..., 0]
            + cfg.goal_weight * vis_tv2[..., 1]
        )

    def _dp(self, reward_tv: np.ndarray) -> np.ndarray:
        """Dynamic programming over library views from the Z1's start (max reward, feasible moves)."""
        cfg = self.camera_cfg
        T, V = reward_tv.shape
        transition = np.where(self._adjacent, -cfg.motion_cost * self._motion, -np.inf)  # (from, to)
        step = self.env.z1.config.max_joint_step() * cfg.speed_margin
        dq0 = np.abs(self.library.q_z1 - self.env._z1_target)
        feasible0 = np.all(dq0 <= step, axis=1)
        value = np.where(feasible0, -cfg.motion_cost * dq0.sum(axis=1), -np.inf) + reward_tv[0]
        back = np.zeros((T, V), dtype=int)
        for t in range(1, T):
            total = value[:, None] + transition
            back[t] = np.argmax(total, axis=0)
            value = total[back[t], np.arange(V)] + reward_tv[t]
        views = np.zeros(T, dtype=int)
        views[-1] = int(np.argmax(value))
        for t in range(T - 1, 0, -1):
            views[t - 1] = back[t, views[t]]
        return views

    def _verify(self, views: np.ndarray, states: list) -> np.ndarray:
        """Visible shares ``(T, 2)`` along a view sequence with the Z1 where the env's IK will put it.

        The env solves each camera target from the previous joint targets and clips the motion to
        the speed limits; another IK branch for the same camera pose moves the Z1's own links, which
        can then block the view. The check includes every geom. A step where the Z1 would touch the
        WidowX (the WidowX AI's upper arm leans back towards it), the scene or the object sees nothing.
        """
        env, sc, lib = self.env, self.env.scene, self.library
        d = self._scratch
        k = env.task_spec.n_object_points
        step = env.z1.config.max_joint_step()
        T_base_world = invert_transform(env.z1.T_world_base)
        q = env._z1_target.copy()
        out = np.zeros((len(views), 2))
        for t, v in enumerate(views):
            q_ik, _, _ = self._z1_ik.solve(T_base_world @ _as_commanded_camera(lib.T_world_cam[v]), q)
            q = q + np.clip(q_ik - q, -step, step)
            q_wx, T_obj = states[t]
            d.qpos[env.wx.qpos_adr] = q_wx
            d.qpos[env.z1.qpos_adr] = q
            sc.set_object_pose(env._obj, T_obj, d)
            mujoco.mj_forward(sc.model, d)
            if z1_touches_anything(sc, d):
                continue
            vis = env.visibility(env.task_spec.points_world(T_obj), env.T_world_cam(d), d)
            out[t] = vis[:k].mean(), vis[k:].mean()
        return out

    def _plan_views(self, vis_tv2: np.ndarray, states: list, repairs: int = 3) -> np.ndarray:
        """The DP plan, checked with the Z1 posed by IK and re-planned around views that fail there."""
        threshold = self.env.params.min_visible_fraction
        reward = self._reward(vis_tv2)
        best, best_score = None, -np.inf
        for _ in range(repairs + 1):
            views = self._dp(reward)
            real = self._verify(views, states)
            score = float(np.sum(real[:, 0] >= threshold)) + 1e-3 * float(real[:, 0].sum())
            if score > best_score:
                best, best_score = views, score
            planned = vis_tv2[np.arange(len(views)), views]
            worse = np.flatnonzero(real[:, 0] < planned[:, 0] - 1e-9)
            if len(worse) == 0:
                break
            reward[worse, views[worse]] = self._reward(real[worse])
        return best


def _as_commanded_camera(T_world_cam: np.ndarray) -> np.ndarray:
    """The camera pose as the env receives it: a float32 9-D action, decoded."""
    v9 = camera_pose9_from_transform(T_MARKER_WORLD @ T_world_cam).astype(np.float32)
    return T_WORLD_MARKER @ camera_pose9_to_transform(v9)


def _as_commanded_tool(T_world_tool: np.ndarray, T_tool_gripper: np.ndarray) -> np.ndarray:
    """The tool pose as the env receives it (float32 10-D action of the gripper frame), decoded."""
    p10 = gripper_pose10_from_transform(T_MARKER_WORLD @ T_world_tool @ T_tool_gripper, 0.0).astype(
        np.float32
    )
    return T_WORLD_MARKER @ gripper_pose10_to_transform(p10)[0] @ invert_transform(T_tool_gripper)


@dataclass
class EpisodeResult:
    seed: int
    success: bool
    failure: str
    steps: int
    r_vis_mean: float
    min_visible_fraction: float
    success_in_image: bool = False  # info["is_success_in_image"]: the object in the image, occlusion ignored


def run_episode(env: EgoAVFlowEnv, oracle: ScriptedOracle, seed: int) -> EpisodeResult:
    """One oracle episode in the env (true physics and visibility)."""
    env.reset(seed=seed, options=oracle.reset_options())
    oracle.reset()
    info: dict = {}
    steps = 0
    while steps < env._max_episode_steps:
        _, _, terminated, truncated, info = env.step(oracle.act())
        steps += 1
        if terminated or truncated:
            break
    return EpisodeResult(
        seed=seed,
        success=bool(info["is_success"]),
        failure=str(info["failure"]),
        steps=steps,
        r_vis_mean=float(info["r_vis_mean"]),
        min_visible_fraction=float(info["min_visible_fraction"]),
        success_in_image=bool(info["is_success_in_image"]),
    )


def best_fixed_view(env: EgoAVFlowEnv, calibration_seeds: list[int]) -> tuple[int, np.ndarray]:
    """The library view a fixed camera does best from, and every view's calibration score.

    On each calibration seed the oracle's plan is rolled out kinematically and every view's
    visibility is computed at every step (:meth:`ScriptedOracle.planned_visibility`); a view scores
    the number of seeds where it keeps ``min_visible_fraction`` of the object points at every step,
    plus its mean visible fraction (a tie-break below 1).
    """
    oracle = ScriptedOracle(env, camera=0)
    threshold = env.params.min_visible_fraction
    ok = np.zeros(len(env.library.q_z1))
    mean = np.zeros(len(env.library.q_z1))
    for seed in calibration_seeds:
        env.reset(seed=seed)
        oracle.reset()
        vis = oracle.planned_visibility()[..., 0]  # (T, V)
        ok += np.all(vis >= threshold, axis=0)
        mean += vis.mean(axis=0) / len(calibration_seeds)
    score = ok + mean
    return int(np.argmax(score)), score
