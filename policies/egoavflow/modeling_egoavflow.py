"""EgoAVFlow policy (paper section IV): pi_r -> f -> pi_v on the shared 3D flow representation.

Training sums the three DDPM losses; f and pi_v are conditioned on the ground-truth future gripper
actions. Inference chains them (Algorithm 1): pi_r samples the gripper chunk, f the future flow given
it, and pi_v the camera chunk given it, either by plain DDIM (``view_sampling="prior"``, the paper's
Human Viewpoint Imitation baseline) or by SVDD with the visibility-aware reward (``"svdd"``).
"""

from __future__ import annotations

import logging
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.policies.utils import populate_queues
from torch import Tensor, nn
from torch.optim.swa_utils import AveragedModel

from lerobot_egoavflow.features import (
    ACTION,
    ACTION_CAMERA,
    ACTION_DIM,
    ACTION_GRIPPER,
    CAMERA_POSE,
    DEPTH,
    FLOW,
    FLOW_INDICATOR,
    STATE,
)
from lerobot_egoavflow.geometry.camera import PinholeCamera
from lerobot_egoavflow.geometry.pose_vector import (
    CAMERA_POSE_DIM,
    GRIPPER_POSE_DIM,
    camera_pose9_to_transform,
    gripper_pose10_to_transform,
)
from lerobot_egoavflow.geometry.se3 import invert_transform

from .configuration_egoavflow import EgoAVFlowConfig
from .flow_model import FlowModel
from .processor_egoavflow import egoavflow_normalization_stats
from .robot_policy import RobotPolicy
from .view_policy import ViewPolicy

logger = logging.getLogger(__name__)

GRIPPER_COMMAND = GRIPPER_POSE_DIM - 1  # channel of the open / closed command in p_t (never relative)
OBSERVATION_KEYS = (STATE, FLOW, CAMERA_POSE)

# Builds the reward of one replan from the predicted query points (B, T, N, 3) and gripper poses
# (B, T, 10), in metres; the returned callable scores camera trajectories (B, M, T, 9) -> (B, M) and
# returns its terms {name: (B, M)}.
RewardBuilder = Callable[
    [np.ndarray, np.ndarray], Callable[[np.ndarray], tuple[np.ndarray, dict[str, np.ndarray]]]
]


@dataclass
class EgoAVFlowPlan:
    """The latest plan in physical units (metres, marker frame), on the CPU, for visualisation and logs."""

    actions: Tensor  # (B, T, 19) gripper targets then camera targets
    future_flow: Tensor  # (B, T, N, 4) f's prediction: x, y, z and the tracking indicator
    viewpoints: Tensor  # (B, T, 9) the chosen camera trajectory (= actions[..., 10:19])
    view_sampling: str  # "svdd" or "prior"
    candidates: Tensor | None = None  # (K, B, M, T, 9) SVDD's x0-hat camera trajectories at every step
    candidate_rewards: Tensor | None = None  # (K, B, M) their rewards
    chosen: Tensor | None = None  # (K, B) index of the candidate kept at each step
    reward: Tensor | None = None  # (B,) reward of the chosen trajectory
    reward_terms: dict[str, Tensor] = field(default_factory=dict)  # its terms, each (B,)


class NormalizationStats(nn.Module):
    """Mean and std the processors normalise with, kept as buffers so they are saved with the model.

    The policy needs physical units inside: the SVDD reward raycasts in metres.
    """

    def __init__(self, shapes: dict[str, tuple[int, ...]], stats: dict[str, dict[str, Any]] | None):
        super().__init__()
        self.keys = list(shapes)
        for key, shape in shapes.items():
            mean, std = torch.zeros(shape), torch.ones(shape)
            if stats is not None and key in stats:
                mean = torch.as_tensor(np.asarray(stats[key]["mean"]), dtype=torch.float32).reshape(shape)
                std = torch.as_tensor(np.asarray(stats[key]["std"]), dtype=torch.float32).reshape(shape)
            self.register_buffer(self._name(key, "mean"), mean)
            self.register_buffer(self._name(key, "std"), std)

    @staticmethod
    def _name(key: str, stat: str) -> str:
        return f"{key.replace('.', '_')}_{stat}"

    def mean(self, key: str, part: slice = slice(None)) -> Tensor:
        return getattr(self, self._name(key, "mean"))[..., part]

    def std(self, key: str, part: slice = slice(None)) -> Tensor:
        return getattr(self, self._name(key, "std"))[..., part]

    def normalize(self, x: Tensor, key: str, part: slice = slice(None)) -> Tensor:
        return (x - self.mean(key, part)) / self.std(key, part)

    def unnormalize(self, x: Tensor, key: str, part: slice = slice(None)) -> Tensor:
        return x * self.std(key, part) + self.mean(key, part)


def _ema_decay_fn(power: float, max_decay: float) -> Callable[[list[Tensor], list[Tensor], Tensor], None]:
    """In-place EMA update with diffusers' EMAModel warm-up schedule ``1 - (1 + step) ** -power``."""

    def update(ema_params: list[Tensor], params: list[Tensor], num_averaged: Tensor) -> None:
        decay = min(max_decay, 1.0 - (1.0 + float(num_averaged)) ** -power)
        torch._foreach_lerp_(ema_params, params, 1.0 - decay)  # one multi-tensor op, not one per parameter

    return update


class EgoAVFlowPolicy(PreTrainedPolicy):
    """The three EgoAVFlow diffusion transformers as one LeRobot policy.

    Batches are normalised by the processors of ``processor_egoavflow``; ``predict_action_chunk``
    returns normalised actions ``(B, T, 19)``, which the post-processor unnormalises.
    """

    config_class = EgoAVFlowConfig
    name = "egoavflow"

    def __init__(
        self,
        config: EgoAVFlowConfig,
        dataset_stats: dict[str, dict[str, Any]] | None = None,
        dataset_meta: Any | None = None,
        **kwargs: Any,
    ):
        """``dataset_stats`` (passed by ``make_policy``) fill the statistics buffers; a loaded checkpoint
        brings its own. ``dataset_meta`` is accepted as ``make_policy`` passes it, and not needed."""
        super().__init__(config)
        config.validate_features()
        self.config = config
        n = config.n_points
        self.models = nn.ModuleDict(
            {"robot": RobotPolicy(config, n), "flow": FlowModel(config, n), "view": ViewPolicy(config, n)}
        )
        self.ema: AveragedModel | None = None
        if config.use_ema:
            self.ema = AveragedModel(
                self.models,
                multi_avg_fn=_ema_decay_fn(config.ema_power, config.ema_max_decay),
                use_buffers=False,
            )
            self.ema.requires_grad_(False)
            # AveragedModel deep-copies the sub-models, their config included: share the policy's, so
            # a setting changed on a loaded policy (view_sampling, num_candidates, ...) reaches the
            # weights that sample (_inference_models) too.
            for model in self.ema.module.values():
                model.config = config
        self.stats = NormalizationStats(
            {
                STATE: (GRIPPER_POSE_DIM,),
                FLOW: (4,),
                CAMERA_POSE: (CAMERA_POSE_DIM,),
                ACTION: (ACTION_DIM,),
            },
            egoavflow_normalization_stats(dataset_stats, config.min_std),
        )
        # Inference-time collaborators, replaceable for tests and other setups. None selects the
        # paper's: VisibilityReward (IV-B) and lerobot_egoavflow.planning.svdd_sampler.svdd_sample.
        self.view_reward_builder: RewardBuilder | None = None
        self.svdd_sampler: Callable[..., Any] | None = None
        self.scene_mesh = None  # trimesh.Trimesh of the static scene, marker frame (see set_scene_mesh)
        self.last_plan: EgoAVFlowPlan | None = None
        self._kinematics = None
        self._view_rewards: list[Any] = []  # VisibilityReward per batch element, kept across replans
        self._view_rewards_config = None  # (RewardConfig, PinholeCamera) they were made with
        self.reset()

    # ------------------------------------------------------------------ LeRobot interface
    def get_optim_params(self) -> Any:
        return self.models.parameters()

    def reset(self) -> None:
        """Clear the observation history, the action queue and per-episode scene state."""
        self._queues = {key: deque(maxlen=self.config.n_obs_steps) for key in OBSERVATION_KEYS}
        self._queues[ACTION] = deque(maxlen=self.config.n_action_steps)
        self._tsdf: list[Any] = []
        self._tsdf_mesh: list[tuple[int, Any] | None] = []  # (frames fused, mesh) last extracted
        self._ik_warm_start: list[tuple[np.ndarray, np.ndarray] | None] = []

    def update(self) -> None:
        """Update the EMA weights; ``lerobot-train`` calls this after every optimizer step."""
        if self.ema is not None:
            self.ema.update_parameters(self.models)

    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict[str, float]]:
        """Sum of the three diffusion losses, each logged (``loss_robot``, ``loss_flow``, ``loss_view``)."""
        h, T = self.config.n_obs_steps, self.config.horizon
        self._check_training_batch(batch)
        state, flow, view = batch[STATE][:, :h], batch[FLOW][:, :h], batch[CAMERA_POSE][:, :h]
        future_flow = batch[FLOW][:, h : h + T]
        action = batch[ACTION]
        gripper, camera = action[..., ACTION_GRIPPER], action[..., ACTION_CAMERA]
        gripper_offset, camera_offset = self._relative_offsets(state[:, -1], view[:, -1])

        valid_action = valid_flow = None
        if self.config.do_mask_loss_for_padding:
            valid_action = ~batch[f"{ACTION}_is_pad"] if f"{ACTION}_is_pad" in batch else None
            if f"{FLOW}_is_pad" in batch:
                valid_flow = ~batch[f"{FLOW}_is_pad"][:, h : h + T]

        robot, flow_model, view_policy = self.models["robot"], self.models["flow"], self.models["view"]
        loss_robot = robot.loss(
            gripper - gripper_offset[:, None], RobotPolicy.conditions(flow, state), valid_action
        )
        loss_flow = flow_model.loss(
            FlowModel.to_sequence(future_flow), FlowModel.conditions(flow, state, view, gripper), valid_flow
        )
        loss_view = view_policy.loss(
            camera - camera_offset[:, None], ViewPolicy.conditions(flow, view, gripper), valid_action
        )
        loss = loss_robot + loss_flow + loss_view
        # One device-to-host copy for the three logged figures (each .item() waits for the device).
        means = torch.stack([loss_robot.mean(), loss_flow.mean(), loss_view.mean()]).detach().tolist()
        info = dict(zip(("loss_robot", "loss_flow", "loss_view"), means, strict=True))
        return (loss if reduction == "none" else loss.mean()), info

    @torch.no_grad()
    def predict_action_chunk(
        self, batch: dict[str, Tensor], generator: torch.Generator | None = None
    ) -> Tensor:
        """One plan: normalised actions ``(B, T, 19)``; the plan in metres is kept in ``self.last_plan``.

        ``batch`` holds the normalised observations, either with a history axis (``(B, S, ...)``, the
        first ``n_obs_steps`` are used) or one step (``(B, ...)``, the queued history is used when
        ``select_action`` filled it, else the step is repeated).
        """
        cfg = self.config
        state, flow, view = self._observation_history(batch)
        models = self._inference_models()
        gripper_offset, camera_offset = self._relative_offsets(state[:, -1], view[:, -1])

        gripper = (
            models["robot"].sample(RobotPolicy.conditions(flow, state), generator) + gripper_offset[:, None]
        )
        future_flow = models["flow"].from_sequence(
            models["flow"].sample(FlowModel.conditions(flow, state, view, gripper), generator)
        )
        view_conditions = ViewPolicy.conditions(flow, view, gripper)
        svdd = None
        if cfg.view_sampling == "prior":
            camera = models["view"].sample(view_conditions, generator) + camera_offset[:, None]
        else:
            score, reward_fn = self._model_space_reward(future_flow, gripper, camera_offset)
            inpaint = None
            if cfg.inpaint_first_pose:
                current = self.stats.unnormalize(view[:, -1], CAMERA_POSE)
                inpaint = self.stats.normalize(current, ACTION, ACTION_CAMERA) - camera_offset
            svdd = models["view"].sample_svdd(
                view_conditions, reward_fn, inpaint, generator, self.svdd_sampler
            )
            camera = svdd.x0 + camera_offset[:, None]
        actions = torch.cat([gripper, camera], dim=-1)
        self.last_plan = self._make_plan(actions, future_flow, svdd, camera_offset)
        if svdd is not None:
            reward, terms = score(self.last_plan.viewpoints[:, None].double().numpy())
            self.last_plan.reward = torch.as_tensor(reward[:, 0])
            self.last_plan.reward_terms = {k: torch.as_tensor(v[:, 0]) for k, v in terms.items()}
        return actions

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], generator: torch.Generator | None = None) -> Tensor:
        """The next action ``(B, 19)``; replans every ``n_action_steps`` calls from the queued history."""
        self._observe_depth(batch)
        self._queues = populate_queues(
            self._queues, {k: v for k, v in batch.items() if k in OBSERVATION_KEYS}
        )
        if len(self._queues[ACTION]) == 0:
            history = {key: torch.stack(list(self._queues[key]), dim=1) for key in OBSERVATION_KEYS}
            actions = self.predict_action_chunk(history, generator=generator)
            self._queues[ACTION].extend(actions[:, : self.config.n_action_steps].transpose(0, 1))
        return self._queues[ACTION].popleft()

    # ------------------------------------------------------------------ scene
    def set_scene_mesh(self, mesh: Any | None) -> None:
        """Use a known static scene mesh (``trimesh.Trimesh``, marker frame) in the visibility reward,
        e.g. the simulation's ground truth; ``None`` falls back to ``scene_mesh_path``, then the TSDF."""
        self.scene_mesh = mesh

    def current_scene_mesh(self, index: int = 0) -> Any | None:
        """The scene occluders of batch element ``index``: the set mesh, ``config.scene_mesh_path``, the
        TSDF fused from ``observation.images.depth``, or None (robot mesh only)."""
        if self.scene_mesh is None and self.config.scene_mesh_path:
            import trimesh

            self.scene_mesh = trimesh.load(self.config.scene_mesh_path, force="mesh")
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

    @property
    def camera(self) -> PinholeCamera:
        cfg = self.config
        return PinholeCamera(
            cfg.camera_fx, cfg.camera_fy, cfg.camera_cx, cfg.camera_cy, cfg.camera_width, cfg.camera_height
        )

    # ------------------------------------------------------------------ internals
    def _check_training_batch(self, batch: dict[str, Tensor]) -> None:
        cfg = self.config
        h, T, n = cfg.n_obs_steps, cfg.horizon, cfg.n_points
        expected = {
            STATE: (h + T, GRIPPER_POSE_DIM),
            FLOW: (h + T, n, 4),
            CAMERA_POSE: (h + T, CAMERA_POSE_DIM),
            ACTION: (T, ACTION_DIM),
        }
        problems = [
            f"'{key}' is {'missing' if key not in batch else tuple(batch[key].shape)}, "
            f"expected {('B', *shape)}"
            for key, shape in expected.items()
            if key not in batch or tuple(batch[key].shape[1:]) != shape
        ]
        if problems:
            raise ValueError(
                "EgoAVFlowPolicy.forward: " + "; ".join(problems) + ". Build the dataset with the config's "
                "delta timestamps (lerobot.datasets.factory.resolve_delta_timestamps)."
            )

    def _inference_models(self) -> nn.ModuleDict:
        if self.ema is not None and int(self.ema.n_averaged) > 0:
            return self.ema.module
        return self.models

    def _observation_history(self, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor, Tensor]:
        """``(state (B, h, 10), flow (B, h, N, 4), view (B, h, 9))`` from a batch or the queues."""
        h = self.config.n_obs_steps
        single_step_ndim = {STATE: 2, FLOW: 3, CAMERA_POSE: 2}
        missing = [key for key in OBSERVATION_KEYS if key not in batch]
        if missing:
            raise ValueError(f"EgoAVFlowPolicy: the observation lacks {missing}")
        out = []
        for key in OBSERVATION_KEYS:
            x = batch[key]
            if x.ndim == single_step_ndim[key]:
                queue = self._queues[key]
                x = (
                    torch.stack(list(queue), dim=1)
                    if len(queue) == h
                    else x[:, None].expand(-1, h, *x.shape[1:])
                )
            elif x.ndim == single_step_ndim[key] + 1 and x.shape[1] >= h:
                x = x[:, :h]
            else:
                raise ValueError(f"EgoAVFlowPolicy: '{key}' has shape {tuple(x.shape)}")
            out.append(x)
        return out[0], out[1], out[2]

    def _relative_offsets(self, state_b10: Tensor, view_b9: Tensor) -> tuple[Tensor, Tensor]:
        """The current gripper / camera pose in the action's normalised space (zero for absolute actions).

        With ``relative_actions`` pi_r and pi_v model ``action - offset``; the gripper command stays absolute.
        """
        if not self.config.relative_actions:
            return torch.zeros_like(state_b10), torch.zeros_like(view_b9)
        gripper = self.stats.normalize(self.stats.unnormalize(state_b10, STATE), ACTION, ACTION_GRIPPER)
        gripper = gripper.clone()
        gripper[:, GRIPPER_COMMAND] = 0.0
        camera = self.stats.normalize(self.stats.unnormalize(view_b9, CAMERA_POSE), ACTION, ACTION_CAMERA)
        return gripper, camera

    def _model_space_reward(
        self, future_flow_btn4: Tensor, gripper_bt10: Tensor, camera_offset_b9: Tensor
    ) -> tuple[Callable[[np.ndarray], tuple[np.ndarray, dict[str, np.ndarray]]], Callable[[Tensor], Tensor]]:
        """The replan's reward in metres, and SVDD's reward on pi_v's model space: candidates
        ``(B, M, T, 9)`` -> rewards ``(B, M)``."""
        flow_m = self.stats.unnormalize(future_flow_btn4, FLOW)
        gripper_m = self.stats.unnormalize(gripper_bt10, ACTION, ACTION_GRIPPER)
        builder = self.view_reward_builder or self._visibility_reward
        score = builder(flow_m[..., :FLOW_INDICATOR].double().cpu().numpy(), gripper_m.double().cpu().numpy())
        offset = camera_offset_b9[:, None, None]

        def reward_fn(x0hat_bmt9: Tensor) -> Tensor:
            camera_m = self.stats.unnormalize(x0hat_bmt9 + offset, ACTION, ACTION_CAMERA)
            rewards, _ = score(camera_m.double().cpu().numpy())
            return torch.as_tensor(rewards, dtype=torch.float32, device=x0hat_bmt9.device)

        return score, reward_fn

    def _visibility_reward(
        self, query_points_btn3: np.ndarray, gripper_bt10: np.ndarray
    ) -> Callable[[np.ndarray], tuple[np.ndarray, dict[str, np.ndarray]]]:
        """The paper's reward (:mod:`lerobot_egoavflow.planning.visibility_reward`), one per batch element."""
        from lerobot_egoavflow.planning.visibility_reward import RewardConfig, VisibilityReward

        cfg = self.config
        reward_config = RewardConfig(
            lambda_close=cfg.reward_lambda_close,
            lambda_margin=cfg.reward_lambda_margin,
            lambda_safe=cfg.reward_lambda_safe,
            close_mode=cfg.reward_close_mode,
            close_peak=cfg.reward_close_peak,
            n_perturb=cfg.reward_margin_perturbations,
            sigma_pos=cfg.reward_sigma_pos,
            sigma_rot=cfg.reward_sigma_rot,
            lambda_var=cfg.reward_lambda_var,
            sigma_safe=cfg.reward_sigma_safe,
            margin_px=cfg.reward_margin_px,
        )
        # One VisibilityReward per batch element, kept across replans: it keeps the scene's BVH while the
        # same unchanged mesh is passed, so only the robot's (one small build) is redone per replan.
        camera = self.camera
        if self._view_rewards_config != (reward_config, camera):
            self._view_rewards, self._view_rewards_config = [], (reward_config, camera)
        while len(self._view_rewards) < len(query_points_btn3):
            self._view_rewards.append(VisibilityReward(camera, reward_config))
        rewards = self._view_rewards[: len(query_points_btn3)]
        for b, reward in enumerate(rewards):
            vertices, faces = self._robot_mesh(gripper_bt10[b], b)
            reward.prepare(query_points_btn3[b], gripper_bt10[b], vertices, faces, self.current_scene_mesh(b))

        def score(camera_bmt9: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
            per_batch = [reward(camera_mt9) for reward, camera_mt9 in zip(rewards, camera_bmt9, strict=True)]
            terms = {k: np.stack([t[k] for _, t in per_batch]) for k in per_batch[0][1]}
            return np.stack([r for r, _ in per_batch]), terms

        return score

    def _robot_mesh(self, gripper_t10: np.ndarray, index: int) -> tuple[np.ndarray | None, np.ndarray | None]:
        """The arm posed by IK at each predicted gripper pose: vertices ``(T, V, 3)`` (marker frame), faces"""
        if not self.config.use_robot_mesh:
            return None, None
        from lerobot_egoavflow.robots import RobotKinematics, get_robot_config

        robot = get_robot_config(self.config.robot)
        if self._kinematics is None:
            self._kinematics = RobotKinematics(robot)
        T_marker_base = (
            np.asarray(self.config.T_marker_robot_base, dtype=np.float64)
            if self.config.T_marker_robot_base is not None
            else robot.T_marker_base
        )
        T_marker_tool, command = gripper_pose10_to_transform(gripper_t10)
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

    def _observe_depth(self, batch: dict[str, Tensor]) -> None:
        """Fuse ``observation.images.depth`` (metres) into a TSDF per batch element, unless a mesh is set."""
        if DEPTH not in batch or CAMERA_POSE not in batch or self.config.view_sampling != "svdd":
            return
        if self.scene_mesh is not None or self.config.scene_mesh_path:
            return
        from lerobot_egoavflow.planning.scene_reconstruction import TSDFVolume

        depth = batch[DEPTH].detach().float().cpu()  # (B, 1, H, W), (B, H, W, 1) or (B, H, W)
        if depth.ndim == 4:
            depth = depth[:, 0] if depth.shape[1] == 1 else depth[..., 0]
        T_marker_cam = camera_pose9_to_transform(
            self.stats.unnormalize(batch[CAMERA_POSE], CAMERA_POSE).double().cpu().numpy()
        )
        camera = self.camera
        if depth.shape[-1] != camera.width:
            camera = camera.scaled(depth.shape[-1] / camera.width)
        while len(self._tsdf) < depth.shape[0]:
            self._tsdf.append(TSDFVolume(voxel_size=self.config.tsdf_voxel_size))
        for b in range(depth.shape[0]):
            self._tsdf[b].integrate(depth[b].numpy(), camera, T_marker_cam[b])

    def _make_plan(
        self, actions: Tensor, future_flow: Tensor, svdd: Any | None, camera_offset: Tensor
    ) -> EgoAVFlowPlan:
        actions_m = self.stats.unnormalize(actions, ACTION).cpu()
        plan = EgoAVFlowPlan(
            actions=actions_m,
            future_flow=self.stats.unnormalize(future_flow, FLOW).cpu(),
            viewpoints=actions_m[..., ACTION_CAMERA],
            view_sampling=self.config.view_sampling,
        )
        if svdd is not None:
            offset = camera_offset[None, :, None, None]
            plan.candidates = self.stats.unnormalize(svdd.candidates + offset, ACTION, ACTION_CAMERA).cpu()
            plan.candidate_rewards = torch.as_tensor(svdd.rewards).cpu()
            plan.chosen = torch.as_tensor(svdd.chosen).cpu()
        return plan
