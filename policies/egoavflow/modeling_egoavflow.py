"""EgoAVFlow policy (paper section IV): pi_r -> f -> pi_v on the shared 3D flow representation.

Training sums the three DDPM losses; f and pi_v are conditioned on the ground-truth future gripper
actions. Inference chains them (Algorithm 1): pi_r samples the gripper chunk, f the future flow given
it, and pi_v the camera chunk given it, either by plain DDIM (``view_sampling="prior"``, the paper's
Human Viewpoint Imitation baseline) or by SVDD with the visibility-aware reward (``"svdd"``). The
view search's scene, robot mesh, reward and sampler belong to the policy's
:class:`~lerobot_egoavflow.planning.view_planner.ViewPlanner` (``policy.planner``); the policy maps
its normalised model space to the planner's metres.
"""

from __future__ import annotations

import contextlib
import functools
import logging
from collections import deque
from collections.abc import Callable, Iterator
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
)
from lerobot_egoavflow.planning.view_planner import ViewPlanner, ViewScore

from .async_replan import BackgroundReplanner
from .configuration_egoavflow import EgoAVFlowConfig
from .diffusion_transformer import ConditionalDiffusion, MemberNet, StackedDiffusionTransformer
from .flow_model import FlowModel
from .inductor_cache import own_inductor_cache_dir
from .processor_egoavflow import egoavflow_normalization_stats
from .robot_policy import RobotPolicy
from .view_policy import ViewPolicy

logger = logging.getLogger(__name__)

GRIPPER_COMMAND = GRIPPER_POSE_DIM - 1  # channel of the open / closed command in p_t (never relative)
OBSERVATION_KEYS = (STATE, FLOW, CAMERA_POSE)
_REAL_DTYPES = (torch.bool, torch.uint8, torch.int8, torch.int16, torch.int32, torch.int64)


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


class EgoAVFlowModels(nn.Module):
    """pi_r, f and pi_v (``models["robot"]``, ``["flow"]``, ``["view"]``) on one
    :class:`StackedDiffusionTransformer` that holds the three transformers' weights.

    Training runs the three in one batched pass (:meth:`losses`); sampling runs each on its own, as its
    :class:`ConditionalDiffusion`. Checkpoints with one transformer per model (keys
    ``robot.net.blocks.0.self_attn.to_q.weight``, ...) are converted when they are loaded.
    """

    def __init__(self, config: EgoAVFlowConfig, n_points: int):
        super().__init__()
        # Built as three models first, so the initial weights are drawn as for three separate models.
        members: dict[str, ConditionalDiffusion] = {
            "robot": RobotPolicy(config, n_points),
            "flow": FlowModel(config, n_points),
            "view": ViewPolicy(config, n_points),
        }
        self.net = StackedDiffusionTransformer({name: model.net for name, model in members.items()})
        for index, model in enumerate(members.values()):
            model.share_net(MemberNet(self.net, index))
        self.members = nn.ModuleDict(members)

    def __getitem__(self, name: str) -> ConditionalDiffusion:
        return self.members[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self.members)

    def __len__(self) -> int:
        return len(self.members)

    def keys(self) -> Any:
        return self.members.keys()

    def values(self) -> Any:
        return self.members.values()

    def items(self) -> Any:
        return self.members.items()

    def losses(
        self,
        x0: dict[str, Tensor],
        conditions: dict[str, Tensor],
        valid: dict[str, Tensor | None],
        losses_from_noise: Callable[..., dict[str, Tensor]] | None = None,
    ) -> dict[str, Tensor]:
        """Each model's DDPM loss per sample ``(B,)`` (what its ``loss`` gives), from one batched pass.

        ``x0[name]`` is the model's clean sequence, ``conditions`` every condition group once (the
        models read the same flow, proprioception, viewpoint and action tensors), ``valid[name]`` its
        loss mask. Noise and timesteps are drawn model after model, as three ``loss`` calls draw them;
        the rest is :meth:`losses_from_noise`, or ``losses_from_noise`` (its compiled form) when given.
        """
        noise = {name: model.draw_training_noise(x0[name]) for name, model in self.members.items()}
        return (losses_from_noise or self.losses_from_noise)(x0, noise, conditions, valid)

    def losses_from_noise(
        self,
        x0: dict[str, Tensor],
        noise: dict[str, tuple[Tensor, Tensor]],
        conditions: dict[str, Tensor],
        valid: dict[str, Tensor | None],
    ) -> dict[str, Tensor]:
        """The deterministic part of :meth:`losses` given each model's drawn ``noise[name] = (noise, t)``:
        noising, the stacked transformer and the masked MSE (what ``compile_training`` compiles)."""
        drawn = {name: model.noised(x0[name], *noise[name]) for name, model in self.members.items()}
        predictions = self.net([d[0] for d in drawn.values()], [d[1] for d in drawn.values()], conditions)
        return {
            name: ConditionalDiffusion.masked_error(prediction, drawn[name][2], valid[name])
            for name, prediction in zip(self.members, predictions, strict=True)
        }

    def member_state_dict(self) -> dict[str, Tensor]:
        """This module's weights in the layout of one transformer per model (``robot.net....``)."""
        return {
            f"{name}.net.{key}": value
            for name, state in self.net.member_states().items()
            for key, value in state.items()
        }

    def _load_from_state_dict(
        self, state_dict: dict[str, Any], prefix: str, *args: Any, **kwargs: Any
    ) -> None:
        """Convert the weights of a checkpoint with one transformer per model, then load as usual."""
        old = [
            k for k in state_dict if k.startswith(prefix) and k[len(prefix) :].split(".", 2)[1:2] == ["net"]
        ]
        old = [k for k in old if k[len(prefix) :].split(".", 1)[0] in self.members]
        if old:
            states: dict[str, dict[str, Tensor]] = {name: {} for name in self.members}
            for key in old:
                name, rest = key[len(prefix) :].split(".net.", 1)
                states[name][rest] = state_dict.pop(key)
            missing = [name for name, state in states.items() if not state]
            if missing:
                raise ValueError(f"EgoAVFlowModels: the checkpoint holds no weights for {missing}")
            for key, value in self.net.stack_states(states).items():
                state_dict[f"{prefix}net.{key}"] = value
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)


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
        brings its own. ``dataset_meta`` (passed by ``make_policy``) gives the reward its camera."""
        super().__init__(config)
        if dataset_meta is not None:
            config.set_dataset_camera(dataset_meta)
        config.validate_features()
        self.config = config
        n = config.n_points
        self.models = EgoAVFlowModels(config, n)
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
        # What a training forward's noise is drawn from (see _training_noise), saved with the weights.
        self.register_buffer("noise_seed", torch.tensor(torch.initial_seed() % 2**63, dtype=torch.long))
        self.register_buffer("optimizer_steps", torch.zeros((), dtype=torch.long))
        self._forwards_since_update = 0
        # compile_training's compiled EgoAVFlowModels.losses_from_noise, built by the first training
        # forward: a plain attribute (no module), so it is in no state dict, and copies drop it.
        self._compiled: Callable[..., dict[str, Tensor]] | None = None
        # The view search's scene, robot mesh and reward (its reward_builder and sampler replaceable).
        self.planner = ViewPlanner(**self._planner_settings())
        self.last_plan: EgoAVFlowPlan | None = None
        self.replanner: BackgroundReplanner | None = None  # with config.replan_lead_steps (select_action)
        self.reset()

    def __getstate__(self) -> dict[str, Any]:
        # A copy (deepcopy, pickle) compiles its own training loss: the compiled callable is bound to
        # this policy's modules.
        state = dict(self.__dict__)
        state["_compiled"] = None
        return state

    def _compiled_losses(self) -> Callable[..., dict[str, Tensor]]:
        """``self.models.losses_from_noise`` under ``torch.compile`` (``compile_training``), built once.

        Only the training loss is compiled, with static shapes (``dynamic=False``): one graph for the
        forward and one for the backward, which a batch of another size (an epoch's last, with
        LeRobot's ``drop_last=False``) compiles once more. The noise draw stays eager, so the compiled
        step draws the eager step's noise and timesteps; sampling and evaluation forwards stay eager.
        """
        if self._compiled is None:
            cache = own_inductor_cache_dir()
            logger.info(
                "EgoAVFlow: compiling the training loss (torch.compile, mode %s, inductor cache %s); "
                "the first step waits for it",
                self.config.compile_mode,
                cache,
            )
            mode = None if self.config.compile_mode == "default" else self.config.compile_mode
            self._compiled = torch.compile(self.models.losses_from_noise, dynamic=False, mode=mode)
        return self._compiled

    # ------------------------------------------------------------------ LeRobot interface
    def get_optim_params(self) -> Any:
        return self.models.parameters()

    def reset(self) -> None:
        """Clear the observation history, the action queue and per-episode scene state."""
        if self.replanner is not None:
            self.replanner.reset()  # waits for a background plan in flight, which reads the planner
        self._queues = {key: deque(maxlen=self.config.n_obs_steps) for key in OBSERVATION_KEYS}
        self._queues[ACTION] = deque(maxlen=self.config.n_action_steps)
        self.planner.reset()

    def update(self) -> None:
        """Count the optimizer step and update the EMA weights; ``lerobot-train`` calls this after every
        optimizer step."""
        self.optimizer_steps += 1
        self._forwards_since_update = 0
        if self.ema is not None:
            self.ema.update_parameters(self.models)

    @contextlib.contextmanager
    def _training_noise(self, device: torch.device) -> Iterator[None]:
        """Draw the enclosed diffusion noise and timesteps from ``(noise_seed, optimizer_steps, forwards
        since the last update)`` alone, and leave the global torch stream as it was.

        LeRobot's checkpoint restores the global stream, but PyTorch's DataLoader draws a base seed from
        it whenever an iterator starts: at every epoch and, on a resume, once more at the start. Noise
        drawn from the global stream would then differ from the uninterrupted run's after a resume.
        """
        entropy = [int(self.noise_seed), int(self.optimizer_steps), self._forwards_since_update]
        if torch.distributed.is_available() and torch.distributed.is_initialized():
            # Each process of a multi-GPU run draws its own noise (rank 0 as a single process does).
            entropy += [torch.distributed.get_rank()] if torch.distributed.get_rank() else []
        words = np.random.SeedSequence(entropy).generate_state(2, np.uint32)
        self._forwards_since_update += 1
        devices = [device] if device.type == "cuda" else []
        with torch.random.fork_rng(devices=devices):
            torch.manual_seed(int(words[0]) << 32 | int(words[1]))
            yield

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

        # Training forwards draw their noise from the policy's own seed and step (exact resume);
        # evaluation forwards from the global stream.
        noise = self._training_noise(action.device) if self.training else contextlib.nullcontext()
        losses_fn = self.models.losses
        if self.training and self.config.compile_training:
            losses_fn = functools.partial(losses_fn, losses_from_noise=self._compiled_losses())
        with noise:
            losses = losses_fn(
                {
                    "robot": gripper - gripper_offset[:, None],
                    "flow": FlowModel.to_sequence(future_flow),
                    "view": camera - camera_offset[:, None],
                },
                # f's conditions hold every group pi_r and pi_v read (the same tensors).
                FlowModel.conditions(flow, state, view, gripper),
                {"robot": valid_action, "flow": valid_flow, "view": valid_action},
            )
        loss_robot, loss_flow, loss_view = losses["robot"], losses["flow"], losses["view"]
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
        state, flow, view = self._observation_history(
            self._checked_observation(batch, "predict_action_chunk")
        )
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
                view_conditions, reward_fn, inpaint, generator, self.planner.sample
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
        """The next action ``(B, 19)``; replans every ``n_action_steps`` calls from the queued history.

        ``batch`` is one normalised step, ``(B, ...)`` or unbatched; the batch size stays the same
        until :meth:`reset`.
        """
        batch = self._checked_observation(batch, "select_action", history=False)
        lead = self.config.replan_lead_steps
        if lead is not None:  # the next plan in the background (policies/egoavflow/async_replan.py)
            if self.replanner is None or self.replanner.lead_steps != lead:
                self.replanner = BackgroundReplanner(self, lead)
            return self.replanner.select_action(batch, generator)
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
        self.planner.set_scene_mesh(mesh)

    def current_scene_mesh(self, index: int = 0) -> Any | None:
        """The scene occluders of batch element ``index`` (:meth:`ViewPlanner.current_scene_mesh`)."""
        return self._view_planner().current_scene_mesh(index)

    @property
    def camera(self) -> PinholeCamera:
        """The reward's camera, ``config.reward_camera()``."""
        return self.config.reward_camera()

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

    def _planner_settings(self) -> dict[str, Any]:
        cfg = self.config
        return {
            "camera": cfg.reward_camera(),
            "reward_config": cfg.reward,
            "robot": cfg.robot,
            "T_marker_robot_base": cfg.T_marker_robot_base,
            "use_robot_mesh": cfg.use_robot_mesh,
            "gripper_frame_offset_m": cfg.gripper_frame_offset_m,
            "scene_mesh_path": cfg.scene_mesh_path,
            "tsdf_voxel_size": cfg.tsdf_voxel_size,
        }

    def _view_planner(self) -> ViewPlanner:
        """The planner with the config's current settings: one changed on a loaded policy takes effect."""
        for name, value in self._planner_settings().items():
            setattr(self.planner, name, value)
        return self.planner

    def _inference_models(self) -> nn.ModuleDict:
        if self.ema is not None and int(self.ema.n_averaged) > 0:
            return self.ema.module
        return self.models

    def _checked_observation(
        self, batch: dict[str, Any], caller: str, history: bool = True
    ) -> dict[str, Any]:
        """``batch`` with its observations as the models' dtype and device, each with a batch axis.

        Raises one ``ValueError`` naming the key and the fix for: a missing observation, a shape other
        than the trained features' (one step ``(B, *shape)``, or with ``history`` a window
        ``(B, S >= n_obs_steps, *shape)``), unequal batch sizes, NaN or inf values, and a batch size
        other than the queued history's (before :meth:`reset`). Unbatched observations get a batch
        axis of 1, as LeRobot's ``AddBatchDimensionProcessorStep`` gives ``observation.state``.
        """
        where = f"EgoAVFlowPolicy.{caller}"
        missing = [key for key in OBSERVATION_KEYS if key not in batch]
        if missing:
            raise ValueError(
                f"{where}: the observation lacks {missing} (it has {sorted(batch)}); the policy reads "
                f"{list(OBSERVATION_KEYS)}, normalised by its preprocessor"
            )
        parameter = next(self.models.parameters())
        h = self.config.n_obs_steps
        out = dict(batch)
        sizes: dict[str, int] = {}
        single_step = False
        for key in (*OBSERVATION_KEYS, DEPTH):
            if key not in batch:
                continue
            x = batch[key]
            try:
                x = torch.as_tensor(x)
            except (TypeError, ValueError, RuntimeError) as e:
                raise ValueError(
                    f"{where}: '{key}' is a {type(x).__name__}, not a numeric array ({e})"
                ) from e
            if x.is_complex() or not (x.is_floating_point() or x.dtype in _REAL_DTYPES):
                raise ValueError(f"{where}: '{key}' has dtype {x.dtype}, expected a real number type")
            given = tuple(x.shape)
            if key == DEPTH:  # (B, 1, H, W), (B, H, W, 1), (B, H, W) or an unbatched (H, W)
                if x.ndim == 2:
                    x = x[None]
                if x.ndim not in (3, 4):
                    raise ValueError(
                        f"{where}: '{key}' has shape {given}, expected (B, H, W) or (B, 1, H, W)"
                    )
            else:
                step = tuple(self.config.input_features[key].shape)
                if x.ndim == len(step):  # unbatched
                    x = x[None]
                window = x.ndim == len(step) + 2
                if tuple(x.shape[x.ndim - len(step) :]) != step or not (
                    x.ndim == len(step) + 1 or (history and window and x.shape[1] >= h)
                ):
                    expected = f"(B, {', '.join(map(str, step))})"
                    if history:
                        expected += f" or (B, S >= {h}, {', '.join(map(str, step))})"
                    hint = ""
                    if key == FLOW and x.ndim >= 2 and x.shape[-2] != step[0]:
                        hint = f"; the policy was trained with N = {step[0]} query points, not {x.shape[-2]}"
                    raise ValueError(f"{where}: '{key}' has shape {given}, expected {expected}{hint}")
                single_step = single_step or not window
                finite = torch.isfinite(x)
                if not bool(finite.all()):
                    first = tuple(int(i) for i in torch.nonzero(~finite)[0])
                    if len(given) < x.ndim:
                        first = first[1:]
                    raise ValueError(
                        f"{where}: '{key}' holds {int((~finite).sum())} NaN or inf values, the first at "
                        f"index {first} of its shape {given}; the policy refuses them (they would make "
                        "every action NaN): repair or drop the observation"
                    )
            sizes[key] = x.shape[0]
            out[key] = x.to(device=parameter.device, dtype=parameter.dtype)
        if len(set(sizes.values())) > 1:
            raise ValueError(f"{where}: the observations' batch sizes differ: {sizes}")
        queued = self._queues[STATE]
        size = sizes[STATE]
        if single_step and queued and queued[-1].shape[0] != size:
            raise ValueError(
                f"{where}: a batch of {size} after batches of {queued[-1].shape[0]}: the queued history "
                "and actions belong to the earlier batch; call policy.reset() before changing the batch size"
            )
        return out

    def _observation_history(self, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor, Tensor]:
        """``(state (B, h, 10), flow (B, h, N, 4), view (B, h, 9))`` from a checked batch or the queues."""
        h = self.config.n_obs_steps
        single_step_ndim = {STATE: 2, FLOW: 3, CAMERA_POSE: 2}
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
            else:
                x = x[:, :h]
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
    ) -> tuple[ViewScore, Callable[[Tensor], Tensor]]:
        """The replan's reward in metres, and SVDD's reward on pi_v's model space: candidates
        ``(B, M, T, 9)`` -> rewards ``(B, M)``."""
        flow_m = self.stats.unnormalize(future_flow_btn4, FLOW)
        gripper_m = self.stats.unnormalize(gripper_bt10, ACTION, ACTION_GRIPPER)
        score = self._view_planner().reward(
            flow_m[..., :FLOW_INDICATOR].double().cpu().numpy(), gripper_m.double().cpu().numpy()
        )
        offset = camera_offset_b9[:, None, None]

        def reward_fn(x0hat_bmt9: Tensor) -> Tensor:
            camera_m = self.stats.unnormalize(x0hat_bmt9 + offset, ACTION, ACTION_CAMERA)
            rewards, _ = score(camera_m.double().cpu().numpy())
            return torch.as_tensor(rewards, dtype=torch.float32, device=x0hat_bmt9.device)

        return score, reward_fn

    def _observe_depth(self, batch: dict[str, Tensor]) -> None:
        """Fuse ``observation.images.depth`` (metres) into the planner's TSDF, unless a mesh is known."""
        if DEPTH not in batch or CAMERA_POSE not in batch or self.config.view_sampling != "svdd":
            return
        planner = self._view_planner()
        if not planner.fuses_depth:
            return
        depth = batch[DEPTH].detach().float().cpu()  # (B, 1, H, W), (B, H, W, 1) or (B, H, W)
        if depth.ndim == 4:
            depth = depth[:, 0] if depth.shape[1] == 1 else depth[..., 0]
        T_marker_cam = camera_pose9_to_transform(
            self.stats.unnormalize(batch[CAMERA_POSE], CAMERA_POSE).double().cpu().numpy()
        )
        planner.observe_depth(depth.numpy(), T_marker_cam)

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
