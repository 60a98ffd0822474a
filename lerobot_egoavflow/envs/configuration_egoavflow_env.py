"""``--env.type=egoavflow``: the simulated WidowX + Z1/D435 occlusion tasks for ``lerobot-eval``.

The env's observation keys map onto the dataset contract of :mod:`lerobot_egoavflow.features`
(``features_map``), so a policy trained on converted human demonstrations runs unchanged:
``agent_pos`` -> ``observation.state``, ``flow`` -> ``observation.flow``, ``camera_pose`` ->
``observation.camera_pose``, ``pixels/ego`` -> ``observation.images.ego`` and, with ``depth=true``,
``depth`` -> ``observation.images.depth`` (moved there and made channel-first by the env processor).

Example::

    lerobot-eval --policy.path=OUT/checkpoints/last/pretrained_model \\
        --env.type=egoavflow --env.task=spray --eval.n_episodes=10 --eval.batch_size=1

The manipulation arm is the WidowX AI; ``--env.arm=wx250s`` runs the same tasks with the WidowX 250.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import gymnasium as gym
from lerobot.configs import FeatureType, PipelineFeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.processor import ObservationProcessorStep, PolicyProcessorPipeline, ProcessorStepRegistry
from lerobot.utils.constants import ACTION

from lerobot_egoavflow.features import ACTION_DIM, CAMERA_POSE, DEPTH, FLOW, IMAGE, STATE
from lerobot_egoavflow.geometry.pose_vector import CAMERA_POSE_DIM, GRIPPER_POSE_DIM
from lerobot_egoavflow.robots.config import DEFAULT_MANIPULATION_ARM, MANIPULATION_ARMS
from lerobot_egoavflow.sim.tasks import TASK_NAMES, Task

GYM_NAMESPACE = "EgoAVFlow"
_DEPTH_ENV_KEY = "observation.depth"  # where LeRobot's preprocess_observation puts the env's "depth"


def gym_id(task: str) -> str:
    return f"{GYM_NAMESPACE}/{task}-v0"


for _task in TASK_NAMES:
    if gym_id(_task) not in gym.registry:
        gym.register(
            id=gym_id(_task),
            entry_point="lerobot_egoavflow.sim.egoavflow_env:EgoAVFlowEnv",
            kwargs={"task": _task},
        )


@dataclass
@ProcessorStepRegistry.register(name="egoavflow_depth_processor")
class EgoAVFlowDepthProcessorStep(ObservationProcessorStep):
    """Move the env's depth ``(B, H, W, 1)`` metres to ``observation.images.depth`` ``(B, 1, H, W)``."""

    def observation(self, observation):
        if _DEPTH_ENV_KEY in observation:
            depth = observation.pop(_DEPTH_ENV_KEY)
            observation[DEPTH] = depth.permute(0, 3, 1, 2).contiguous() if depth.ndim == 4 else depth
        return observation

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features


@EnvConfig.register_subclass("egoavflow")
@dataclass
class EgoAVFlowEnvConfig(EnvConfig):
    # One of spray, doll, toilet_paper, towel (paper section V).
    task: str | None = "spray"
    # Control rate, Hz (the paper's 4 Hz); also the frame rate of the recorded videos.
    fps: int = 4
    # Control steps before truncation (20 s at 4 Hz; the scripted oracle needs 45-60).
    episode_length: int = 80
    # Ego camera image size (a scaled D435 colour stream, 4:3).
    observation_height: int = 240
    observation_width: int = 320
    # Also observe the aligned depth image (metres) as observation.images.depth.
    depth: bool = False
    # Observe the colour image (turn off for flow-only policies: ray casting is most of a step's time).
    pixels: bool = True
    # Size of each half of the rendered video frame (overview | camera view).
    render_height: int = 240
    render_width: int = 320
    render_mode: str = "rgb_array"
    # Object query points that must be visible at every step for a success (paper section V-A's 0.7).
    min_visible_fraction: float = 0.7
    # Marker-frame gripper pose (10-D) the WidowX starts nearest to; None: its home configuration.
    # egoavflow-benchmark passes a typical first hand pose of the training demonstrations.
    wx_start_pose: list[float] | None = None
    # Manipulation arm: "widowx_ai" (Trossen WidowX AI, its published meshes) or "wx250s" (WidowX 250).
    arm: str = DEFAULT_MANIPULATION_ARM
    # Where observation.flow comes from: "truth" (the simulator's query points and true visibility) or
    # "live" (tracked in the rendered colour stream and unprojected with the rendered depth, as on a rig).
    perception: str = "truth"
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(default_factory=dict)

    def __post_init__(self):
        if self.task not in TASK_NAMES:
            raise ValueError(f"--env.task must be one of {list(TASK_NAMES)}, got {self.task!r}")
        if self.perception not in ("truth", "live"):
            raise ValueError(f"--env.perception must be 'truth' or 'live', got {self.perception!r}")
        if not 0.0 <= self.min_visible_fraction <= 1.0:
            raise ValueError(f"--env.min_visible_fraction must be in [0, 1], got {self.min_visible_fraction}")
        if self.arm not in MANIPULATION_ARMS:
            raise ValueError(f"--env.arm must be one of {list(MANIPULATION_ARMS)}, got {self.arm!r}")
        n_points = Task(self.task).n_points
        h, w = self.observation_height, self.observation_width
        self.features = {
            ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(ACTION_DIM,)),
            "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(GRIPPER_POSE_DIM,)),
            "flow": PolicyFeature(type=FeatureType.STATE, shape=(n_points, 4)),
            "camera_pose": PolicyFeature(type=FeatureType.STATE, shape=(CAMERA_POSE_DIM,)),
        }
        self.features_map = {
            ACTION: ACTION,
            "agent_pos": STATE,
            "flow": FLOW,
            "camera_pose": CAMERA_POSE,
        }
        if self.pixels:
            self.features["pixels/ego"] = PolicyFeature(type=FeatureType.VISUAL, shape=(h, w, 3))
            self.features_map["pixels/ego"] = IMAGE
        if self.depth:
            self.features["depth"] = PolicyFeature(type=FeatureType.VISUAL, shape=(h, w, 1))
            self.features_map["depth"] = DEPTH

    @property
    def package_name(self) -> str:
        return "lerobot_egoavflow.envs.configuration_egoavflow_env"

    @property
    def gym_id(self) -> str:
        return gym_id(self.task)

    @property
    def gym_kwargs(self) -> dict:
        return {
            "max_episode_steps": self.episode_length,
            "episode_length": self.episode_length,
            "image_size": (self.observation_height, self.observation_width),
            "render_size": (self.render_height, self.render_width),
            "render_mode": self.render_mode,
            "depth": self.depth,
            "pixels": self.pixels,
            "min_visible_fraction": self.min_visible_fraction,
            "wx_start_pose": self.wx_start_pose,
            "arm": self.arm,
            "perception": self.perception,
        }

    def get_env_processors(self):
        steps = [EgoAVFlowDepthProcessorStep()] if self.depth else []
        return PolicyProcessorPipeline(steps=steps), PolicyProcessorPipeline(steps=[])
