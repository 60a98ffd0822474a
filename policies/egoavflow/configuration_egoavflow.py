"""Configuration of the EgoAVFlow policy (paper section IV-A), registered in LeRobot as ``egoavflow``.

Three diffusion transformers share one config: the robot policy pi_r, the future 3D flow model f and
the view policy pi_v. Horizons are counted in dataset frames (at the paper's 4 Hz, T = 24 is 6 s).

Importing this module also makes LeRobot's training dataset skip the video the policy never reads
(see :func:`drop_unused_video_features`).
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field
from typing import Any

import torch
from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.optim import AdamWConfig, DiffuserSchedulerConfig, OptimizerConfig

from lerobot_egoavflow import lerobot_compat
from lerobot_egoavflow.features import ACTION, ACTION_DIM, CAMERA_POSE, DEPTH, FLOW, STATE
from lerobot_egoavflow.geometry.camera import PinholeCamera
from lerobot_egoavflow.geometry.pose_vector import CAMERA_POSE_DIM, GRIPPER_POSE_DIM
from lerobot_egoavflow.planning.reward_config import RewardConfig
from lerobot_egoavflow.robots.config import get_robot_config

logger = logging.getLogger(__name__)

# Transformer width, depth and heads per preset: "default" is the public EgoAVFlow code's size,
# "small" trains in minutes on a laptop CPU.
MODEL_PRESETS: dict[str, tuple[int, int, int]] = {"default": (512, 12, 16), "small": (64, 4, 4)}
# AdamW learning rate per preset: the public code's 1e-4 for its size; the small preset, trained for a
# few thousand steps on a CPU, fits its demonstrations far better at 1e-3 (docs/policy.md, "Training").
PRESET_LR: dict[str, float] = {"default": 1e-4, "small": 1e-3}
# Condition token groups of the largest model (f: flow, proprioception, viewpoint, future actions);
# every group must be cross-attended by at least one layer.
MAX_CONDITION_GROUPS = 4


# torch.compile's modes, for compile_training ("reduce-overhead" adds CUDA graphs on a GPU).
COMPILE_MODES = ("default", "reduce-overhead", "max-autotune", "max-autotune-no-cudagraphs")

# torch.optim.AdamW's implementation flags per implementation name. Both flags are always given as
# booleans: LeRobot's checkpoint loader requires the saved param groups' values to have the types of the
# new optimizer's, so a None in one implementation and a bool in another would not resume.
ADAMW_IMPLEMENTATIONS: dict[str, dict[str, bool]] = {
    "fused": {"fused": True, "foreach": False},
    "foreach": {"fused": False, "foreach": True},
    "for-loop": {"fused": False, "foreach": False},
}


class ImplementedAdamW(torch.optim.AdamW):
    """torch's AdamW that keeps its implementation when a state dict is loaded (torch takes the saved
    param groups' ``fused`` / ``foreach`` flags, i.e. the checkpoint's implementation, not the config's)."""

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        flags = [{k: group[k] for k in ("fused", "foreach")} for group in self.param_groups]
        super().load_state_dict(state_dict)
        for group, own in zip(self.param_groups, flags, strict=True):
            group.update(own)
            if own["fused"]:  # the fused kernel reads its step counts as fp32 on the weights' device
                for p in group["params"]:
                    state = self.state.get(p)
                    if state and "step" in state:
                        state["step"] = state["step"].to(device=p.device, dtype=torch.float32)


@OptimizerConfig.register_subclass("adamw_implemented")
@dataclass
class ImplementedAdamWConfig(AdamWConfig):
    """LeRobot's ``adamw`` with torch's implementation chosen (``--optimizer.type=adamw_implemented``).

    LeRobot's ``AdamWConfig`` leaves it to torch, which on a CPU takes the for-loop implementation,
    several memory passes over every weight per step. The fused kernel makes one: 4.7-5.2x faster
    on one CPU thread (0.9 M and 156 M weights). The optimizer state is the same in every implementation
    (``exp_avg``, ``exp_avg_sq``, ``step``), so a checkpoint of one resumes in another.
    """

    implementation: str = "fused"  # "fused", "foreach" or "for-loop" (ADAMW_IMPLEMENTATIONS)

    def build(self, params) -> torch.optim.Optimizer:
        if self.implementation not in ADAMW_IMPLEMENTATIONS:
            raise ValueError(
                f"adamw_implemented: implementation must be one of {sorted(ADAMW_IMPLEMENTATIONS)}, "
                f"got {self.implementation!r}"
            )
        return ImplementedAdamW(
            params,
            lr=self.lr,
            betas=self.betas,
            eps=self.eps,
            weight_decay=self.weight_decay,
            **ADAMW_IMPLEMENTATIONS[self.implementation],
        )


@PreTrainedConfig.register_subclass("egoavflow")
@dataclass
class EgoAVFlowConfig(PreTrainedConfig):
    """EgoAVFlow: pi_r, f and pi_v trained together; pi_v sampled with SVDD at inference.

    Inputs ``observation.state`` (10), ``observation.flow`` (N, 4), ``observation.camera_pose`` (9);
    output ``action`` (19) = next gripper pose then next camera pose (``lerobot_egoavflow.features``).
    """

    # Horizons (paper IV-A).
    n_obs_steps: int = 3  # h: frames of flow, proprioception and viewpoint history (t-h+1 .. t)
    horizon: int = 24  # T: steps predicted by each of the three models
    n_action_steps: int = 12  # H: steps executed from each plan before replanning (paper 12, public code 8)
    drop_n_last_frames: int | None = None  # last frames of each episode never sampled; None: horizon - H
    relative_actions: bool = False  # pi_r / pi_v predict offsets from the current gripper / camera pose
    # select_action's replanning: None computes each plan when the last one's H steps are spent
    # (Algorithm 1 as written, deterministic: training, lerobot-eval); k >= 0 computes the next plan in a
    # background thread from the tick that leaves k steps queued, so no control tick waits for it (a rig,
    # docs/deploy.md).
    replan_lead_steps: int | None = None  # None: replan in line; k: in the background, k steps ahead

    # Normalisation.
    normalization_mapping: dict[str, NormalizationMode] = field(  # mean-std for state, flow, pose, action
        default_factory=lambda: {
            "VISUAL": NormalizationMode.IDENTITY,
            "STATE": NormalizationMode.MEAN_STD,
            "ACTION": NormalizationMode.MEAN_STD,
        }
    )
    min_std: float = 1e-2  # floor of every normalisation std, so a near-constant channel cannot blow up

    # Transformer backbone (RDT-style), one per model.
    preset: str = "default"  # model size preset: "default" (512 / 12 / 16) or "small" (64 / 4 / 4)
    hidden_dim: int | None = None  # transformer width; None takes it from the preset
    num_layers: int | None = None  # transformer blocks; None takes it from the preset (>= 4)
    num_heads: int | None = None  # attention heads; None takes it from the preset
    mlp_ratio: float = 4.0  # feed-forward width / hidden_dim
    dropout: float = 0.0  # dropout in attention and feed-forward layers

    # Diffusion (diffusers DDPMScheduler for training, DDIMScheduler for sampling).
    num_train_timesteps: int = 100  # DDPM steps
    beta_schedule: str = "squaredcos_cap_v2"  # DDPM beta schedule
    beta_start: float = 1e-4  # first beta (linear schedules only)
    beta_end: float = 0.02  # last beta (linear schedules only)
    prediction_type: str = "sample"  # network output: "sample" (x0, as RDT) or "epsilon" (the public code)
    view_prediction_type: str | None = "epsilon"  # pi_v's output (docs/results.md); None: prediction_type
    clip_sample: bool = False  # clip x0 while sampling (off: mean-std data is not bounded to [-1, 1])
    clip_sample_range: float = 1.0  # clipping range when clip_sample is on
    num_inference_steps: int = 10  # K, DDIM steps per sample
    ddim_eta: float = 0.0  # DDIM eta of pi_r, f and prior-mode pi_v (0: deterministic given the noise)
    do_mask_loss_for_padding: bool = False  # leave copy-padded steps past an episode's end out of the loss

    # View sampling.
    view_sampling: str = "svdd"  # "svdd": reward-guided (paper); "prior": plain DDIM (the HVI baseline)
    num_candidates: int = 10  # M, SVDD candidates per denoising step
    svdd_eta: float = 1.0  # DDIM eta of the SVDD candidate noise
    svdd_alpha: float = 0.0  # SVDD temperature; 0 selects the best candidate (argmax)
    inpaint_first_pose: bool = True  # SVDD re-imposes the current camera pose as the first step

    # Visibility-aware reward (paper IV-B): weights, R_marg's perturbations, R_safe's scale.
    reward: RewardConfig = field(default_factory=RewardConfig)  # --policy.reward.lambda_close=... etc.
    # The same parameters under the names of configs saved before `reward` (FLAT_REWARD_KEYS); a value
    # given here moves into `reward` (unless `reward` sets that field to a non-default) and reads None.
    reward_lambda_close: float | None = None  # alias of reward.lambda_close
    reward_lambda_margin: float | None = None  # alias of reward.lambda_margin
    reward_lambda_safe: float | None = None  # alias of reward.lambda_safe
    reward_close_mode: str | None = None  # alias of reward.close_mode
    reward_close_peak: float | None = None  # alias of reward.close_peak
    reward_margin_perturbations: int | None = None  # alias of reward.n_perturb
    reward_sigma_pos: float | None = None  # alias of reward.sigma_pos
    reward_sigma_rot: float | None = None  # alias of reward.sigma_rot
    reward_lambda_var: float | None = None  # alias of reward.lambda_var
    reward_margin_px: float | None = None  # alias of reward.margin_px
    reward_sigma_safe: float | None = None  # alias of reward.sigma_safe

    # Egocentric camera intrinsics: the dataset's camera when make_policy builds the policy from a dataset
    # that states it (meta/egoavflow_cameras.json), else the RealSense D435 colour stream, 640 x 480.
    camera_fx: float = 587.91  # focal length x, pixels
    camera_fy: float = 586.79  # focal length y, pixels
    camera_cx: float = 335.57  # principal point x, pixels
    camera_cy: float = 242.20  # principal point y, pixels
    camera_width: int = 640  # image width, pixels
    camera_height: int = 480  # image height, pixels
    camera_source: str = "default: RealSense D435 colour"  # where the camera above came from

    # Scene for the visibility reward.
    robot: str = "widowx_ai"  # manipulation arm whose planning mesh occludes query points (RobotConfig name)
    T_marker_robot_base: list[list[float]] | None = None  # 4x4 robot base pose; None: the RobotConfig's
    use_robot_mesh: bool = True  # add the arm, posed by IK along the predicted actions, to the occluders
    # When IK poses the arm, the predicted gripper-equivalent pose sits this far behind its tool point
    # (tool x, metres). None is replaced by the arm's (RobotConfig.T_tool_gripper), so config.json records
    # the value planned with; 0 uses the pose as the tool pose, as checkpoints saved without the field did.
    gripper_frame_offset_m: float | None = None  # gripper-equivalent frame behind the tool point (m)
    scene_mesh_path: str | None = None  # mesh of the static scene (marker frame); None: TSDF or none
    tsdf_voxel_size: float = 0.01  # voxel size of the TSDF fused from depth observations, metres

    # Exponential moving average of the weights, used for inference and saved with the model.
    use_ema: bool = True  # keep and sample from an EMA copy (updated by LeRobot's `policy.update()` hook)
    ema_power: float = 0.75  # decay warm-up 1 - (1 + step) ** -power (diffusers' EMAModel schedule)
    ema_max_decay: float = 0.9999  # upper bound of the decay

    # Training presets (public code: AdamW 1e-4, weight decay 1e-2, cosine with 500 warm-up steps).
    optimizer_lr: float | None = None  # AdamW learning rate; None takes it from the preset (PRESET_LR)
    optimizer_betas: tuple = (0.95, 0.999)  # AdamW betas
    optimizer_eps: float = 1e-8  # AdamW epsilon
    optimizer_weight_decay: float = 1e-2  # AdamW weight decay
    optimizer_grad_clip_norm: float = 10.0  # gradient clipping norm used by lerobot-train
    optimizer_implementation: str = "fused"  # torch's AdamW kernel: "fused", "foreach" or "for-loop"
    scheduler_name: str = "cosine"  # diffusers learning-rate schedule
    scheduler_warmup_steps: int = 500  # warm-up steps of the schedule
    # torch.compile of the training loss (noising, the stacked transformer, the MSE; forward and
    # backward), built at the first training forward; sampling and evaluation stay eager (docs/policy.md).
    compile_training: bool = False  # compile the training loss with torch.compile (static shapes)
    compile_mode: str = "default"  # torch.compile mode of compile_training (COMPILE_MODES)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.preset not in MODEL_PRESETS:
            raise ValueError(f"preset must be one of {sorted(MODEL_PRESETS)}, got {self.preset!r}")
        hidden, layers, heads = MODEL_PRESETS[self.preset]
        self.hidden_dim = hidden if self.hidden_dim is None else self.hidden_dim
        self.num_layers = layers if self.num_layers is None else self.num_layers
        self.num_heads = heads if self.num_heads is None else self.num_heads
        self.optimizer_lr = PRESET_LR[self.preset] if self.optimizer_lr is None else self.optimizer_lr
        if self.drop_n_last_frames is None:
            self.drop_n_last_frames = self.horizon - self.n_action_steps
        self._move_flat_reward_keys()
        if self.gripper_frame_offset_m is None:
            self.gripper_frame_offset_m = get_robot_config(self.robot).gripper_frame_offset_m
        self._check_values()

    def _move_flat_reward_keys(self) -> None:
        """Move the values given under the flat aliases into ``reward`` (validated there)."""
        defaults = RewardConfig()
        moved = {}
        for old, new in FLAT_REWARD_KEYS.items():
            value = getattr(self, old)
            if value is not None and getattr(self.reward, new) == getattr(defaults, new):
                moved[new] = value
            setattr(self, old, None)
        if moved:
            self.reward = dataclasses.replace(self.reward, **moved)

    def _check_values(self) -> None:
        errors = []
        if self.hidden_dim % self.num_heads:
            errors.append(f"hidden_dim ({self.hidden_dim}) must be divisible by num_heads ({self.num_heads})")
        if self.num_layers < MAX_CONDITION_GROUPS:
            errors.append(
                f"num_layers must be >= {MAX_CONDITION_GROUPS} (one layer per condition group of f), "
                f"got {self.num_layers}"
            )
        if self.n_obs_steps < 1 or self.horizon < 1:
            errors.append("n_obs_steps and horizon must be positive")
        if not 1 <= self.n_action_steps <= self.horizon:
            errors.append(f"n_action_steps must be in [1, horizon={self.horizon}], got {self.n_action_steps}")
        if self.replan_lead_steps is not None and not (
            0 <= self.replan_lead_steps <= self.horizon - self.n_action_steps - 1
        ):
            errors.append(
                f"replan_lead_steps must be None or in [0, horizon - n_action_steps - 1 = "
                f"{self.horizon - self.n_action_steps - 1}] (the late plan's H steps must lie inside its "
                f"horizon), got {self.replan_lead_steps}"
            )
        if self.prediction_type not in ("epsilon", "sample"):
            errors.append(f"prediction_type must be 'epsilon' or 'sample', got {self.prediction_type!r}")
        if self.view_prediction_type not in (None, "epsilon", "sample"):
            errors.append(
                f"view_prediction_type must be None, 'epsilon' or 'sample', got {self.view_prediction_type!r}"
            )
        if self.view_sampling not in ("svdd", "prior"):
            errors.append(f"view_sampling must be 'svdd' or 'prior', got {self.view_sampling!r}")
        if self.num_candidates < 1 or self.num_inference_steps < 1:
            errors.append("num_candidates and num_inference_steps must be positive")
        if self.optimizer_implementation not in ADAMW_IMPLEMENTATIONS:
            errors.append(
                f"optimizer_implementation must be one of {sorted(ADAMW_IMPLEMENTATIONS)}, "
                f"got {self.optimizer_implementation!r}"
            )
        if self.compile_mode not in COMPILE_MODES:
            errors.append(f"compile_mode must be one of {list(COMPILE_MODES)}, got {self.compile_mode!r}")
        if self.T_marker_robot_base is not None and (
            len(self.T_marker_robot_base) != 4 or any(len(row) != 4 for row in self.T_marker_robot_base)
        ):
            errors.append("T_marker_robot_base must be a 4x4 matrix (list of 4 rows of 4)")
        if errors:
            raise ValueError("EgoAVFlowConfig: " + "; ".join(errors))

    def reward_camera(self) -> PinholeCamera:
        """The camera the visibility reward projects with (the dataset's, see :meth:`set_dataset_camera`)."""
        return PinholeCamera(
            self.camera_fx,
            self.camera_fy,
            self.camera_cx,
            self.camera_cy,
            self.camera_width,
            self.camera_height,
        )

    def set_dataset_camera(self, dataset_meta: Any) -> None:
        """Take the camera from the dataset's metadata (``LeRobotDatasetMetadata`` or its root folder).

        A dataset that does not state its camera leaves the config's camera (with a warning); one whose
        episodes have different cameras raises ValueError (one policy scores with one camera).
        """
        from lerobot_egoavflow.conversion.dataset_camera import dataset_camera

        camera = dataset_camera(dataset_meta)
        if camera is None:
            logger.warning(
                "EgoAVFlow: the dataset does not state its camera; the reward uses %s (%s)",
                self.reward_camera(),
                self.camera_source,
            )
            return
        self.camera_fx, self.camera_fy, self.camera_cx, self.camera_cy = (
            camera.fx,
            camera.fy,
            camera.cx,
            camera.cy,
        )
        self.camera_width, self.camera_height = camera.width, camera.height
        name = getattr(dataset_meta, "repo_id", None) or str(dataset_meta)
        self.camera_source = f"dataset: {name}"

    @property
    def n_points(self) -> int:
        """N, the number of query points, read from the dataset's ``observation.flow`` shape."""
        return int(self.input_features[FLOW].shape[0])

    def validate_features(self) -> None:
        """Require the EgoAVFlow features with their shapes, and keep only the inputs the policy reads."""
        inputs = self.input_features or {}
        outputs = self.output_features or {}
        expected = {
            STATE: (inputs, (GRIPPER_POSE_DIM,)),
            FLOW: (inputs, ("N", 4)),
            CAMERA_POSE: (inputs, (CAMERA_POSE_DIM,)),
            ACTION: (outputs, (ACTION_DIM,)),
        }
        problems = []
        for key, (features, shape) in expected.items():
            if key not in features:
                problems.append(f"'{key}' is missing (expected shape {shape})")
                continue
            got = tuple(features[key].shape)
            ok = len(got) == 2 and got[0] >= 1 and got[1] == 4 if key == FLOW else got == shape
            if not ok:
                problems.append(f"'{key}' has shape {got}, expected {shape}")
        if problems:
            raise ValueError(
                "EgoAVFlow policy: the dataset does not provide the features it needs: "
                + "; ".join(problems)
                + ". EgoAVFlow datasets are written by the converter "
                "(lerobot_egoavflow.features.dataset_features lists the contract)."
            )
        # Images are not policy inputs (a depth video is read at inference, for the scene TSDF).
        self.input_features = {k: ft for k, ft in inputs.items() if k in (STATE, FLOW, CAMERA_POSE, DEPTH)}

    @property
    def observation_delta_indices(self) -> list[int]:
        # History t-h+1..t for the condition tokens, then t+1..t+T: the future flow is f's target.
        return list(range(1 - self.n_obs_steps, 1 + self.horizon))

    @property
    def action_delta_indices(self) -> list[int]:
        # action_t = [p_{t+1}, v_{t+1}], so actions t..t+T-1 are the targets a_{t+1:t+T}, v_{t+1:t+T}.
        return list(range(self.horizon))

    @property
    def reward_delta_indices(self) -> None:
        return None

    def get_optimizer_preset(self) -> AdamWConfig:
        return ImplementedAdamWConfig(
            lr=self.optimizer_lr,
            betas=self.optimizer_betas,
            eps=self.optimizer_eps,
            weight_decay=self.optimizer_weight_decay,
            grad_clip_norm=self.optimizer_grad_clip_norm,
            implementation=self.optimizer_implementation,
        )

    def get_scheduler_preset(self) -> DiffuserSchedulerConfig:
        return DiffuserSchedulerConfig(name=self.scheduler_name, num_warmup_steps=self.scheduler_warmup_steps)


# The flat alias of each RewardConfig field, as configs saved before ``reward`` name them.
FLAT_REWARD_KEYS = {
    "reward_lambda_close": "lambda_close",
    "reward_lambda_margin": "lambda_margin",
    "reward_lambda_safe": "lambda_safe",
    "reward_close_mode": "close_mode",
    "reward_close_peak": "close_peak",
    "reward_margin_perturbations": "n_perturb",
    "reward_sigma_pos": "sigma_pos",
    "reward_sigma_rot": "sigma_rot",
    "reward_lambda_var": "lambda_var",
    "reward_margin_px": "margin_px",
    "reward_sigma_safe": "sigma_safe",
}


def drop_unused_video_features(dataset: Any) -> list[str]:
    """Make a training ``LeRobotDataset`` stop decoding its videos; returns the keys dropped.

    LeRobot 0.6.1 decodes every video key of a dataset's metadata on every ``__getitem__`` (the
    current frame, or one frame per entry of ``observation_delta_indices``, which LeRobot applies to
    all ``observation.*`` keys: 27 frames per sample here). EgoAVFlow trains on flow, poses and
    actions only, so the video features are removed from this dataset instance's metadata and delta
    windows. Nothing on disk changes. A dataset type without these attributes is left untouched.
    """
    meta = getattr(dataset, "meta", None)
    reader = getattr(dataset, "reader", None)
    if meta is None or not hasattr(meta, "info") or not hasattr(reader, "delta_indices"):
        logger.warning(
            "EgoAVFlow: %s is not a LeRobotDataset; its videos are decoded", type(dataset).__name__
        )
        return []
    video_keys = [key for key, ft in meta.info.features.items() if ft.get("dtype") == "video"]
    if not video_keys:
        return []
    meta.info.features = {key: ft for key, ft in meta.info.features.items() if key not in video_keys}
    for windows in (getattr(dataset, "delta_timestamps", None), reader.delta_indices):
        for key in video_keys:
            if windows is not None:
                windows.pop(key, None)
    logger.info("EgoAVFlow: training without decoding the video features %s", video_keys)
    return video_keys


def _video_free_training_dataset(cfg, dataset):
    """``lerobot-train --policy.type=egoavflow`` reads no video (LeRobot has no option to leave video
    features out) and serves its items from memory (:mod:`.frame_cache`). Other policies are
    unaffected."""
    from .frame_cache import cache_frames

    if isinstance(getattr(cfg, "trainable_config", None), EgoAVFlowConfig):
        drop_unused_video_features(dataset)
        dataset = cache_frames(dataset)
    return dataset


lerobot_compat.add_training_dataset_hook(_video_free_training_dataset)


# The values checkpoints saved before a field existed were made with: a saved egoavflow config.json
# without one of these keys loads with its value here, while a config built in code or on the command
# line keeps the field's default (lerobot_compat.set_absent_key_defaults).
LEGACY_DEFAULTS: dict[str, Any] = {"gripper_frame_offset_m": 0.0}
lerobot_compat.set_absent_key_defaults(EgoAVFlowConfig.get_choice_name(EgoAVFlowConfig), LEGACY_DEFAULTS)
