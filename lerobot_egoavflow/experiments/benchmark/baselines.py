"""The robot-policy baselines of the paper's section V-C: LeRobot's ``diffusion`` policy trained by
``lerobot-train --policy.type=diffusion`` on the same simulated human demonstrations as EgoAVFlow.

* ``image_diffusion`` (Phantom / AMPLIFY-style): the egocentric colour image and the proprioception.
  The demonstrations' images are the simulated human's, hand and forearm in view (the sim neither
  inpaints the hand nor overlays a robot, as Phantom does); the evaluation's images show the robots.
* ``points_diffusion`` (EgoZero-style): the current 3D flow points (``observation.flow`` flattened into
  ``observation.environment_state``, the key LeRobot's diffusion policy reads a state vector from) and
  the proprioception; no flow model predicts where they go.

Both predict the gripper-equivalent targets pi_r predicts (the first 10 of the dataset's 19-D action),
which the env turns into the WidowX's joints with the same IK. The camera is EgoAVFlow's: its own
pi_v with SVDD plans the view (its reward scores f's flow predicted for pi_r's plan, which runs but
is not executed), so only the robot policy differs from the ``egoavflow`` method.
"""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np

from lerobot_egoavflow.features import ACTION, CAMERA_POSE, FLOW, IMAGE, STATE
from lerobot_egoavflow.geometry.pose_vector import GRIPPER_POSE_DIM

ENV_STATE = "observation.environment_state"  # LeRobot's OBS_ENV_STATE


def baseline_dataset(src_root: Path, src_repo_id: str, dst_root: Path, dst_repo_id: str, inputs: str) -> dict:
    """The training set of one baseline, derived from a converted dataset with LeRobot's dataset tools:
    ``observation.state``, the baseline's input (``observation.images.ego``, or
    ``observation.environment_state`` = ``observation.flow`` flattened to ``(N * 4,)``) and ``action`` =
    the gripper target (10), with statistics recomputed. Returns the features written."""
    from lerobot.datasets.dataset_tools import add_features, modify_features, recompute_stats
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    if inputs not in ("images", "points"):
        raise ValueError(f"baseline inputs must be 'images' or 'points', got {inputs!r}")
    src = LeRobotDataset(src_repo_id, root=src_root)
    features = src.meta.features
    if inputs == "images" and IMAGE not in features:
        raise ValueError(
            f"{src_root}: the image baseline needs {IMAGE}; convert the demonstrations with video"
        )
    table = src.hf_dataset.with_format("numpy")
    row_of_index = {int(i): k for k, i in enumerate(table["index"])}
    action_t10 = np.stack(table[ACTION])[:, :GRIPPER_POSE_DIM].astype(np.float32)
    action_names = features[ACTION].get("names")
    action_info = {
        "dtype": "float32",
        "shape": [GRIPPER_POSE_DIM],
        "names": list(action_names[:GRIPPER_POSE_DIM]) if action_names else None,
    }
    remove = [k for k in (FLOW, CAMERA_POSE, ACTION) if k in features]
    if inputs == "points":
        remove += [k for k in features if features[k]["dtype"] in ("image", "video")]
    add = {}
    if inputs == "points":
        flow_tn = np.stack(table[FLOW]).reshape(len(action_t10), -1).astype(np.float32)
        add[ENV_STATE] = (
            lambda row, _ep, _frame: flow_tn[row_of_index[int(row["index"])]],
            {"dtype": "float32", "shape": [flow_tn.shape[1]], "names": None},
        )
    staged = dst_root.with_name(dst_root.name + ".stage")
    for path in (staged, dst_root):
        shutil.rmtree(path, ignore_errors=True)
    # modify_features cannot replace a feature in one pass: drop the 19-D action, then add the 10-D one.
    first = modify_features(
        src, add_features=add or None, remove_features=remove, output_dir=staged, repo_id=dst_repo_id
    )
    derived = add_features(
        first,
        {ACTION: (lambda row, _ep, _frame: action_t10[row_of_index[int(row["index"])]], action_info)},
        output_dir=dst_root,
        repo_id=dst_repo_id,
    )
    recompute_stats(derived)
    shutil.rmtree(staged, ignore_errors=True)
    return {
        k: list(v["shape"])
        for k, v in derived.meta.features.items()
        if k in (STATE, IMAGE, ENV_STATE, ACTION)
    }


def diffusion_horizon(n_obs_steps: int, n_action_steps: int, n_levels: int) -> int:
    """The shortest diffusion horizon that holds the observation window's last step and ``n_action_steps``
    more (LeRobot's diffusion U-Net halves the horizon once per level, so it is a multiple of
    ``2 ** n_levels``)."""
    factor = 2**n_levels
    return factor * math.ceil((n_obs_steps - 1 + n_action_steps) / factor)


def diffusion_train_args(
    dataset_root: Path,
    repo_id: str,
    output_dir: Path,
    *,
    inputs: str,
    n_obs_steps: int,
    n_action_steps: int,
    down_dims: tuple[int, ...],
    image_size: tuple[int, int],
    device: str,
) -> list[str]:
    """``lerobot-train`` arguments of a baseline's diffusion policy beyond the run's common ones: the
    same observation history and executed steps as EgoAVFlow's policy, no pretrained backbone (no
    download at run time: the ResNet-18 is trained from scratch, with group norm as LeRobot advises)."""
    horizon = diffusion_horizon(n_obs_steps, n_action_steps, len(down_dims))
    args = [
        "--policy.type=diffusion",
        f"--policy.device={device}",
        "--policy.push_to_hub=false",
        f"--dataset.repo_id={repo_id}",
        f"--dataset.root={dataset_root}",
        f"--output_dir={output_dir}",
        f"--policy.n_obs_steps={n_obs_steps}",
        f"--policy.horizon={horizon}",
        f"--policy.n_action_steps={n_action_steps}",
        f"--policy.drop_n_last_frames={horizon - n_action_steps - n_obs_steps + 1}",
        f"--policy.down_dims=[{','.join(map(str, down_dims))}]",
        "--policy.pretrained_backbone_weights=null",
    ]
    if inputs == "images":
        args += [
            "--policy.use_group_norm=true",
            f"--policy.resize_shape=[{image_size[0]},{image_size[1]}]",
            "--policy.crop_ratio=0.95",  # LeRobot's random-crop augmentation, 95 % of each side
        ]
    return args


class DiffusionRobotPolicy:
    """A trained baseline with LeRobot's processors: per control step, the gripper target (10) in the
    marker frame from the env's observation (``lerobot-eval``'s path: ``preprocess_observation`` ->
    preprocessor -> ``select_action`` -> postprocessor)."""

    def __init__(self, policy_dir: Path, device: str = "cpu", n_action_steps: int | None = None):
        from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
        from lerobot.policies.factory import make_pre_post_processors

        from lerobot_egoavflow.experiments.benchmark.rollout import evaluation_policy_config

        cfg = evaluation_policy_config(policy_dir, device, n_action_steps)
        self.config = cfg
        self.policy = DiffusionPolicy.from_pretrained(policy_dir, config=cfg)
        self.policy.eval()
        self.preprocessor, self.postprocessor = make_pre_post_processors(
            cfg,
            pretrained_path=str(policy_dir),
            preprocessor_overrides={"device_processor": {"device": device}},
        )
        self.uses_images = bool(cfg.image_features)

    def reset(self) -> None:
        self.policy.reset()

    def gripper_target(self, obs: dict) -> np.ndarray:
        """The next gripper-equivalent target ``(10,)`` for one env observation."""
        import torch
        from lerobot.envs.utils import preprocess_observation

        raw = {"agent_pos": np.asarray(obs["agent_pos"])[None]}
        if self.uses_images:
            raw["pixels"] = {"ego": np.asarray(obs["pixels"]["ego"])[None]}
        else:
            raw["environment_state"] = np.asarray(obs["flow"], dtype=np.float32).reshape(1, -1)
        batch = self.preprocessor(preprocess_observation(raw))
        with torch.inference_mode():
            action = self.postprocessor(self.policy.select_action(batch))
        return action[0].detach().cpu().numpy().astype(np.float64)
