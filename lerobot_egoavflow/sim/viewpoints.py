"""A library of camera viewpoints the Z1 can hold, per task: look-at poses around the task's fixtures.

Used for the env's start view, by the scripted oracle camera (which picks, step by step, the library
pose that keeps the most query points visible) and by the best-fixed-camera baseline (the single
library pose that does best over calibration episodes).

Candidates are random Z1 configurations whose camera looks at one of the task targets (start
slot, goal slot, points along the carry path) with a nearly level image, thinned to a spread of positions
and directions (see :func:`viewpoint_library`).
"""

from __future__ import annotations

import functools
import hashlib
import os
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from lerobot_egoavflow.geometry.camera import D435_COLOR
from lerobot_egoavflow.geometry.se3 import invert_transform, make_transform
from lerobot_egoavflow.robots.config import DEFAULT_MANIPULATION_ARM, Z1_D435
from lerobot_egoavflow.robots.kinematics import RobotKinematics
from lerobot_egoavflow.sim.camera_render import geomgroup_mask, segment_visible
from lerobot_egoavflow.sim.scene import GROUP_Z1, SimScene, manipulation_arm
from lerobot_egoavflow.sim.tasks import Task, tool_pose_for_grasp

_DOWN_WORLD = np.array([0.0, 0.0, -1.0])


def look_at_world(position_3: np.ndarray, target_3: np.ndarray) -> np.ndarray:
    """``T_world_cam`` (optical frame) at ``position`` looking at ``target``, image down = gravity."""
    z = np.asarray(target_3, dtype=np.float64) - position_3
    z = z / np.linalg.norm(z)
    x = np.cross(_DOWN_WORLD, z)
    n = np.linalg.norm(x)
    x = np.array([1.0, 0.0, 0.0]) if n < 1e-6 else x / n
    y = np.cross(z, x)
    return make_transform(np.stack([x, y, z], axis=-1), position_3)


@dataclass(frozen=True)
class ViewpointConfig:
    # The views that see past the WidowX into a drawer or crate during the grasp are few from behind
    # it: on the hardest oracle seeds (doll, toilet paper) 2,400 views solved 19 of 21, 1,200 only 5.
    n_samples: int = 1_200_000  # random Z1 configurations drawn (in chunks)
    chunk: int = 20_000  # configurations per forward-kinematics call
    max_views: int = 2400  # library size after thinning
    max_offaxis_deg: float = 18.0  # the optical axis passes this close to a task target, degrees
    distance_range: tuple[float, float] = (0.12, 0.7)  # camera-to-target distance, metres
    max_roll_deg: float = 35.0  # image roll from level (image down along gravity), degrees
    min_camera_height: float = 0.03  # metres above the table top
    n_carry_targets: int = 5  # targets along the carry path, besides the start and goal slots
    seed: int = 0


@dataclass
class ViewpointLibrary:
    q_z1: np.ndarray  # (V, 6) Z1 joint configurations
    T_world_cam: np.ndarray  # (V, 4, 4) camera poses they reach (FK)
    start_view: int  # index of the view the episodes start from


def task_targets(task: Task, n_carry: int = 3, shelf_entry: float = 0.2) -> np.ndarray:
    """Points the library's views look at: start slot, goal slot, ``n_carry`` points on the way and,
    for a shelf, the spot in front of its WidowX-side opening where the object goes in or comes out."""
    start = task.start_slot.T_world_slot[:3, 3] + np.array([0.0, 0.0, 0.7 * task.object.height])
    goal = task.goal_slot.T_world_slot[:3, 3] + np.array([0.0, 0.0, 0.5 * task.object.height])
    carry = [
        (1 - s) * start + s * goal + np.array([0.0, 0.0, 0.17]) for s in np.linspace(0, 1, n_carry + 2)[1:-1]
    ]
    entries = [
        slot.T_world_slot[:3, 3]
        - shelf_entry * slot.T_world_slot[:3, 0]
        + np.array([0.0, 0.0, 0.6 * task.object.height])
        for slot in (task.start_slot, task.goal_slot)
        if slot.kind == "shelf"
    ]
    return np.stack([start, goal, *carry, *entries])


def _thin(features_vf: np.ndarray, k: int) -> np.ndarray:
    """Farthest-point subset of ``k`` rows (deterministic: starts from row 0)."""
    if len(features_vf) <= k:
        return np.arange(len(features_vf))
    chosen = [0]
    d = np.linalg.norm(features_vf - features_vf[0], axis=-1)
    for _ in range(k - 1):
        i = int(np.argmax(d))
        chosen.append(i)
        d = np.minimum(d, np.linalg.norm(features_vf - features_vf[i], axis=-1))
    return np.asarray(chosen)


def z1_touches_anything(scene: SimScene, data: mujoco.MjData) -> bool:
    """Whether the Z1 penetrates anything but itself in ``data``'s contacts (after ``mj_forward``)."""
    m = scene.model
    z1_bodies = set(scene.z1.bodies.tolist())
    for c in data.contact[: data.ncon]:
        b1, b2 = m.geom_bodyid[c.geom1], m.geom_bodyid[c.geom2]
        if (b1 in z1_bodies) != (b2 in z1_bodies) and c.dist < 0.0:
            return True
    return False


_CACHE_VERSION = "3"  # bump when the library's construction changes


def _cache_path(task_name: str, cfg: ViewpointConfig, arm: str) -> Path | None:
    """Where a computed library is kept between processes (``EGOAVFLOW_SIM_CACHE=0`` turns it off).

    The key hashes everything the library depends on: the task's geometry, the config, both arms'
    configs and model files.
    """
    if os.environ.get("EGOAVFLOW_SIM_CACHE", "1") == "0":
        return None
    task = Task(task_name)
    wx_config = manipulation_arm(arm)
    h = hashlib.sha256()
    for part in (
        _CACHE_VERSION,
        task_name,
        repr(cfg),
        repr(task.fixtures),
        repr(task.object),
        repr(Z1_D435),
        repr(task.T_marker_z1_base.round(9).tolist()),
        repr(wx_config),
    ):
        h.update(part.encode())
    for config in (Z1_D435, wx_config):
        for path in config.model_files():
            h.update(path.read_bytes())
    root = Path(
        os.environ.get("EGOAVFLOW_SIM_CACHE_DIR", Path.home() / ".cache" / "lerobot-egoavflow" / "sim")
    )
    return root / f"viewpoints-{task_name}-{h.hexdigest()[:16]}.npz"


@functools.lru_cache(maxsize=8)
def viewpoint_library(
    task_name: str, cfg: ViewpointConfig = ViewpointConfig(), arm: str = DEFAULT_MANIPULATION_ARM
) -> ViewpointLibrary:
    """The task's library with ``arm`` as the manipulation arm: computed once per task and arm and
    kept on disk (see :func:`_cache_path`)."""
    path = _cache_path(task_name, cfg, arm)
    if path is not None and path.is_file():
        try:
            with np.load(path) as f:
                return ViewpointLibrary(
                    q_z1=f["q_z1"], T_world_cam=f["T_world_cam"], start_view=int(f["start_view"])
                )
        except (OSError, KeyError, ValueError):
            pass  # a damaged cache file is rebuilt below
    lib = build_viewpoint_library(task_name, cfg, arm)
    if path is not None:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(f".{os.getpid()}.tmp.npz")
            np.savez(tmp, q_z1=lib.q_z1, T_world_cam=lib.T_world_cam, start_view=lib.start_view)
            os.replace(tmp, path)
        except OSError:
            pass  # a read-only home only costs the rebuild next time
    return lib


def build_viewpoint_library(
    task_name: str, cfg: ViewpointConfig = ViewpointConfig(), arm: str = DEFAULT_MANIPULATION_ARM
) -> ViewpointLibrary:
    """Compute the task's library (deterministic).

    Views come from random joint configurations (forward kinematics, so each is exactly reachable:
    IK towards prescribed look-at poses fails for most of them, as the camera sits 0.2 m ahead of
    the wrist), kept when the optical axis passes near a task target at a useful distance with a
    nearly level, upright image, the camera stands above the table and the Z1 touches nothing with
    the WidowX at home; then thinned to a spread of positions and viewing directions.
    """
    task = Task(task_name)
    scene = SimScene(task.fixtures, (task.object.model,), T_marker_z1_base=task.T_marker_z1_base, arm=arm)
    wx_config = scene.arm_config
    kin = RobotKinematics(Z1_D435)
    rng = np.random.default_rng(cfg.seed)
    targets = task_targets(task, cfg.n_carry_targets)
    lo, hi = cfg.distance_range
    q_keep, T_keep = [], []
    for _ in range(0, cfg.n_samples, cfg.chunk):
        q = kin.random_joints(cfg.chunk, rng, margin=0.05)
        T_cam = scene.z1.T_world_base @ kin.forward(q)
        pos, view, right, down = T_cam[:, :3, 3], T_cam[:, :3, 2], T_cam[:, :3, 0], T_cam[:, :3, 1]
        to_target = targets[None] - pos[:, None]  # (S, targets, 3)
        dist = np.linalg.norm(to_target, axis=-1)
        cos_off = np.einsum("sti,si->st", to_target, view) / np.maximum(dist, 1e-9)
        looks = (cos_off >= np.cos(np.deg2rad(cfg.max_offaxis_deg))) & (dist >= lo) & (dist <= hi)
        level = (np.abs(right[:, 2]) <= np.sin(np.deg2rad(cfg.max_roll_deg))) & (down[:, 2] < 0)
        ok = looks.any(axis=1) & level & (pos[:, 2] >= cfg.min_camera_height)
        q_keep.append(q[ok])
        T_keep.append(T_cam[ok])
    q, T_cam = np.concatenate(q_keep), np.concatenate(T_keep)

    data = mujoco.MjData(scene.model)
    scene_data, scene.data = scene.data, data
    scene.set_arm_qpos(scene.wx, wx_config.home, wx_config.gripper_range[1])
    good = []
    for i in range(len(q)):
        scene.set_arm_qpos(scene.z1, q[i])
        mujoco.mj_forward(scene.model, data)
        if not z1_touches_anything(scene, data):
            good.append(i)
    scene.data = scene_data
    good = np.asarray(good, dtype=int)
    q, T_cam = q[good], T_cam[good]
    keep = _thin(np.concatenate([T_cam[:, :3, 3], 0.15 * T_cam[:, :3, 2]], axis=1), cfg.max_views)
    q, T_cam = q[keep], T_cam[keep]
    start = _pick_start_view(task, scene, q, T_cam)
    return ViewpointLibrary(q_z1=q, T_world_cam=T_cam, start_view=start)


def _pick_start_view(
    task: Task, scene: SimScene, q_vz: np.ndarray, T_world_cam: np.ndarray, n_starts: int = 16
) -> int:
    """The view that sees the object best over a spread of random starts, with the WidowX at home
    and with it holding the object at the grasp (its arm is the first occluder).

    Ranked by the number of (start, arm pose) cases where every object point is visible, then by the
    points seen, then by closeness to the start slot.
    """
    rng = np.random.default_rng(1234)
    data = mujoco.MjData(scene.model)
    mask = geomgroup_mask(exclude=(GROUP_Z1,))
    wx_config = scene.arm_config
    wx_kin = RobotKinematics(wx_config)
    all_seen = np.zeros(len(q_vz))
    seen = np.zeros(len(q_vz))
    name = task.object.model.name
    k = task.n_object_points
    saved, scene.data = scene.data, data
    T_cam_world = invert_transform(T_world_cam)
    for _ in range(n_starts):
        T_obj = task.sample_start(rng)
        T_tool = tool_pose_for_grasp(T_obj, task.object, task.start_slot.yaw)
        q_grasp = wx_kin.inverse(invert_transform(scene.wx.T_world_base) @ T_tool, wx_config.home[None]).q[0]
        points = task.points_world(T_obj)[:k]
        p_cam = np.einsum("vij,nj->vni", T_cam_world[:, :3, :3], points) + T_cam_world[:, None, :3, 3]
        in_view = D435_COLOR.sees(p_cam, 8.0)  # (V, K)
        for q_wx in (wx_config.home, q_grasp):
            scene.set_arm_qpos(scene.wx, q_wx, wx_config.gripper_range[1])
            scene.set_object_pose(name, T_obj)
            mujoco.mj_kinematics(scene.model, data)
            for v in np.flatnonzero(in_view.any(axis=1)):
                vis = in_view[v] & segment_visible(
                    scene.model, data, T_world_cam[v][:3, 3], points, geomgroup=mask
                )
                all_seen[v] += vis.all()
                seen[v] += vis.sum()
    scene.data = saved
    dist = np.linalg.norm(T_world_cam[:, :3, 3] - task.start_slot.T_world_slot[:3, 3], axis=-1)
    return int(np.argmax(1000.0 * all_seen + seen - 0.01 * dist))
