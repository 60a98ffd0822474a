"""The view planner of one policy: scene occluders, the robot posed by IK, the visibility reward, SVDD.

Everything the view policy's test-time search needs besides the networks, kept per batch element
across the replans of an episode: the scene mesh ``M^e`` (given, loaded from a file or fused from
depth frames into a TSDF), the IK warm starts that pose the arm along each predicted gripper
trajectory, and one :class:`~lerobot_egoavflow.planning.visibility_reward.VisibilityReward` per
element, which keeps the scene's BVH while the mesh is unchanged. Everything is in metres and in the
marker frame; the caller maps its model space to camera poses (the planner knows no network).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from lerobot_egoavflow.geometry.camera import PinholeCamera
from lerobot_egoavflow.geometry.pose_vector import gripper_pose10_to_transform
from lerobot_egoavflow.geometry.se3 import invert_transform
from lerobot_egoavflow.planning.reward_config import RewardConfig

# Scores camera trajectories (B, M, T, 9), metres: rewards (B, M) and their terms {name: (B, M)}.
ViewScore = Callable[[np.ndarray], tuple[np.ndarray, dict[str, np.ndarray]]]
# Builds the replan's ViewScore from the predicted query points (B, T, N, 3) and gripper poses (B, T, 10).
RewardBuilder = Callable[[np.ndarray, np.ndarray], ViewScore]


class ViewPlanner:
    """Scene, robot mesh and reward of the view search, per batch element, across an episode's replans.

    Args:
        camera: intrinsics the reward projects with and the depth frames are fused with.
        reward_config: the reward's parameters (read at every replan: a change takes effect there).
        robot: ``RobotConfig`` name of the arm whose posed mesh occludes the query points (its
            conservative planning mesh, :mod:`lerobot_egoavflow.robots.planning_mesh`).
        T_marker_robot_base: 4x4 robot base pose; None takes the ``RobotConfig``'s.
        use_robot_mesh: add the arm, posed by IK along the predicted gripper poses, to the occluders.
        gripper_frame_offset_m: how far the predicted gripper-equivalent pose sits behind the arm's tool
            point along the tool's x (IK poses the tool at ``T_marker_gripper @ inv(T_tool_gripper)``);
            None takes the ``RobotConfig``'s (``RobotConfig.T_tool_gripper``), 0 uses the pose as is.
        scene_mesh_path: mesh file of the static scene (marker frame), loaded on first use.
        tsdf_voxel_size: voxel size of the TSDF fused from depth frames when no mesh is known, metres.
    """

    def __init__(
        self,
        camera: PinholeCamera,
        reward_config: RewardConfig,
        robot: str = "widowx_ai",
        T_marker_robot_base: Any | None = None,
        use_robot_mesh: bool = True,
        gripper_frame_offset_m: float | None = None,
        scene_mesh_path: str | None = None,
        tsdf_voxel_size: float = 0.01,
    ):
        self.camera = camera
        self.reward_config = reward_config
        self.robot = robot
        self.T_marker_robot_base = T_marker_robot_base
        self.use_robot_mesh = use_robot_mesh
        self.gripper_frame_offset_m = gripper_frame_offset_m
        self.scene_mesh_path = scene_mesh_path
        self.tsdf_voxel_size = tsdf_voxel_size
        # Replaceable for tests and other setups; None selects the paper's reward (VisibilityReward)
        # and sampler (lerobot_egoavflow.planning.svdd_sampler.svdd_sample).
        self.reward_builder: RewardBuilder | None = None
        self.sampler: Callable[..., Any] | None = None
        self.scene_mesh = None  # trimesh.Trimesh of the static scene, marker frame (set_scene_mesh)
        self._kinematics = None
        self._rewards: list[Any] = []  # VisibilityReward per batch element, kept across replans
        self._rewards_key: tuple[RewardConfig, PinholeCamera] | None = None  # what they were made with
        self.reset()

    def reset(self) -> None:
        """Forget the episode: fused depth, extracted meshes and IK warm starts (a set mesh stays)."""
        self._tsdf: list[Any] = []
        self._tsdf_mesh: list[tuple[int, Any] | None] = []  # (frames fused, mesh) last extracted
        self._ik_warm_start: list[tuple[np.ndarray, np.ndarray] | None] = []

    # ------------------------------------------------------------------ scene
    def set_scene_mesh(self, mesh: Any | None) -> None:
        """Use a known static scene mesh (``trimesh.Trimesh``, marker frame); ``None`` falls back to
        ``scene_mesh_path``, then the TSDF."""
        self.scene_mesh = mesh

    @property
    def fuses_depth(self) -> bool:
        """Whether depth frames build the scene (no mesh is set or configured)."""
        return self.scene_mesh is None and not self.scene_mesh_path

    def observe_depth(self, depth_bhw: np.ndarray, T_marker_cam_b44: np.ndarray) -> None:
        """Fuse one depth frame (metres) per batch element into its TSDF, unless a mesh is known."""
        if not self.fuses_depth:
            return
        from lerobot_egoavflow.planning.scene_reconstruction import TSDFVolume

        camera = self.camera
        if depth_bhw.shape[-1] != camera.width:
            camera = camera.scaled(depth_bhw.shape[-1] / camera.width)
        while len(self._tsdf) < depth_bhw.shape[0]:
            self._tsdf.append(TSDFVolume(voxel_size=self.tsdf_voxel_size))
        for b in range(depth_bhw.shape[0]):
            self._tsdf[b].integrate(depth_bhw[b], camera, T_marker_cam_b44[b])

    def current_scene_mesh(self, index: int = 0) -> Any | None:
        """The scene occluders of batch element ``index``: the set mesh, ``scene_mesh_path``, the TSDF
        fused from depth frames, or None (robot mesh only)."""
        if self.scene_mesh is None and self.scene_mesh_path:
            import trimesh

            self.scene_mesh = trimesh.load(self.scene_mesh_path, force="mesh")
        if self.scene_mesh is not None:
            return self.scene_mesh
        if index < len(self._tsdf) and self._tsdf[index].num_frames > 0:
            # Extract once per fused frame count: unchanged TSDF, same mesh object, BVH kept by the reward.
            while len(self._tsdf_mesh) <= index:
                self._tsdf_mesh.append(None)
            frames = self._tsdf[index].num_frames
            cached = self._tsdf_mesh[index]
            if cached is None or cached[0] != frames:
                self._tsdf_mesh[index] = cached = (frames, self._tsdf[index].extract_mesh())
            return cached[1]
        return None

    # ------------------------------------------------------------------ robot
    def robot_mesh(self, gripper_t10: np.ndarray, index: int) -> tuple[np.ndarray | None, np.ndarray | None]:
        """The arm posed by IK at each gripper-equivalent pose (T, 10), its tool point
        ``gripper_frame_offset_m`` ahead of it: vertices ``(T, V, 3)``, marker frame; faces."""
        if not self.use_robot_mesh:
            return None, None
        from lerobot_egoavflow.robots import RobotKinematics, get_robot_config
        from lerobot_egoavflow.robots.config import tool_gripper_transform

        robot = get_robot_config(self.robot)
        if self._kinematics is None or self._kinematics.config != robot:
            # The planning mesh: the visuals' convex cover, never smaller than them and a few thousand
            # triangles where the vendor's STL meshes have tens of thousands (the BVH is rebuilt per replan).
            self._kinematics = RobotKinematics(robot, mesh="planning")
            self._ik_warm_start = []
        T_marker_base = (
            np.asarray(self.T_marker_robot_base, dtype=np.float64)
            if self.T_marker_robot_base is not None
            else robot.T_marker_base
        )
        offset = (
            robot.gripper_frame_offset_m
            if self.gripper_frame_offset_m is None
            else self.gripper_frame_offset_m
        )
        T_marker_gripper, command = gripper_pose10_to_transform(gripper_t10)
        T_marker_tool = T_marker_gripper @ invert_transform(tool_gripper_transform(offset))
        T_base_tool = invert_transform(T_marker_base) @ T_marker_tool
        while len(self._ik_warm_start) <= index:
            self._ik_warm_start.append(None)
        warm = self._ik_warm_start[index]
        q_init = None
        if warm is not None:
            # Each goal starts from the previous replan's solution for the goal nearest to it: the same
            # future time shifted by the executed steps in a control loop (or the same goal when the
            # plan is unchanged), so round one of the solve usually converges from the warm start alone.
            previous_pos_t3, previous_q_td = warm
            gap = np.linalg.norm(T_base_tool[:, None, :3, 3] - previous_pos_t3[None], axis=-1)
            q_init = previous_q_td[np.argmin(gap, axis=1)]
        # Restarts from the configured seed at every replan, so a plan's robot mesh (and with it its
        # reward) depends on the replan's inputs, not on the episodes run before it.
        rng = np.random.default_rng(self._kinematics.ik_config.seed)
        ik = self._kinematics.inverse(T_base_tool, q_init_bd=q_init, rng=rng)
        self._ik_warm_start[index] = (T_base_tool[:, :3, 3], ik.q)
        fingers = robot.finger_position(command) if robot.gripper_range is not None else None
        return self._kinematics.posed_vertices(ik.q, T_marker_base, fingers), self._kinematics.faces

    # ------------------------------------------------------------------ reward and search
    def reward(self, query_points_btn3: np.ndarray, gripper_bt10: np.ndarray) -> ViewScore:
        """The replan's reward of camera trajectories, from the predicted query points and gripper poses."""
        builder = self.reward_builder or self._visibility_reward
        return builder(query_points_btn3, gripper_bt10)

    def _visibility_reward(self, query_points_btn3: np.ndarray, gripper_bt10: np.ndarray) -> ViewScore:
        """The paper's reward (:mod:`lerobot_egoavflow.planning.visibility_reward`), one per batch element."""
        from lerobot_egoavflow.planning.visibility_reward import VisibilityReward

        # One VisibilityReward per batch element, kept across replans: it keeps the scene's BVH while the
        # same unchanged mesh is passed, so only the robot's (one small build) is redone per replan.
        key = (dataclasses.replace(self.reward_config), self.camera)
        if self._rewards_key != key:
            self._rewards, self._rewards_key = [], key
        while len(self._rewards) < len(query_points_btn3):
            self._rewards.append(VisibilityReward(key[1], key[0]))
        rewards = self._rewards[: len(query_points_btn3)]
        for b, reward in enumerate(rewards):
            vertices, faces = self.robot_mesh(gripper_bt10[b], b)
            reward.prepare(query_points_btn3[b], gripper_bt10[b], vertices, faces, self.current_scene_mesh(b))

        def score(camera_bmt9: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
            per_batch = [reward(camera_mt9) for reward, camera_mt9 in zip(rewards, camera_bmt9, strict=True)]
            terms = {k: np.stack([t[k] for _, t in per_batch]) for k in per_batch[0][1]}
            return np.stack([r for r, _ in per_batch]), terms

        return score

    def sample(
        self,
        denoiser: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
        scheduler: Any,
        reward_fn: Callable[[torch.Tensor], Any],
        shape: tuple[int, int, int],
        num_candidates: int,
        num_inference_steps: int,
        **kwargs: Any,
    ) -> Any:
        """SVDD over the denoiser's samples scored by ``reward_fn`` (the model-space form of
        :meth:`reward`): the arguments and ``SVDDResult`` of
        :func:`lerobot_egoavflow.planning.svdd_sampler.svdd_sample`, or of the sampler set instead."""
        if self.sampler is None:
            from lerobot_egoavflow.planning.svdd_sampler import svdd_sample

            sampler = svdd_sample
        else:
            sampler = self.sampler
        return sampler(denoiser, scheduler, reward_fn, shape, num_candidates, num_inference_steps, **kwargs)
