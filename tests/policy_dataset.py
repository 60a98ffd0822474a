"""A small EgoAVFlow LeRobotDataset with smooth synthetic trajectories, for the policy tests and benchmark.

Each episode is a pick-and-place in the marker frame (z points into the table): the gripper moves to
a cube, closes, carries it to a goal and opens; the N query points sit on the cube and move with the
gripper while it is closed; the egocentric camera follows the gripper from behind and above, looking
at it. Written with ``lerobot_egoavflow.features.dataset_features``, optionally with a small video.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_egoavflow.features import ACTION, CAMERA_POSE, FLOW, IMAGE, STATE, dataset_features
from lerobot_egoavflow.geometry.pose_vector import camera_pose9_from_transform, gripper_pose10_from_transform
from lerobot_egoavflow.geometry.se3 import make_transform

TASK = "pick up the cube and put it down"
DOWN = np.array([0.0, 0.0, 1.0])


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _look_at(position: np.ndarray, target: np.ndarray) -> np.ndarray:
    """``T_marker_cam`` of an optical-frame camera at ``position`` looking at ``target``, image y down."""
    z = target - position
    z /= np.linalg.norm(z)
    y = DOWN - (DOWN @ z) * z
    y /= np.linalg.norm(y)
    return make_transform(np.stack([np.cross(y, z), y, z], axis=1), position)


def synthetic_episode(rng: np.random.Generator, n_frames: int, n_points: int) -> dict[str, np.ndarray]:
    """State (L, 10), flow (L, N, 4), camera pose (L, 9) and action (L, 19) of one episode."""
    t = np.arange(n_frames, dtype=np.float64)
    cube = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), -0.02])
    goal = cube + np.array([rng.uniform(0.1, 0.2), rng.uniform(-0.1, 0.1), 0.0])
    start = np.array([0.0, -0.25, -0.25]) + rng.normal(0.0, 0.02, 3)
    t_grasp = n_frames / 3 + rng.uniform(-2, 2)
    t_release = 2 * n_frames / 3 + rng.uniform(-2, 2)

    reach = _smoothstep(t / t_grasp)[:, None]
    carry = _smoothstep((t - t_grasp) / (t_release - t_grasp))[:, None]
    lift = 0.08 * np.sin(np.pi * carry[:, 0])
    retreat = _smoothstep((t - t_release) / (n_frames - t_release))[:, None]
    position = np.where(t[:, None] < t_grasp, start + reach * (cube - start), cube + carry * (goal - cube))
    position[:, 2] -= lift
    position = np.where(t[:, None] >= t_release, goal + retreat * np.array([0.0, 0.0, -0.15]), position)
    closed = ((t >= t_grasp) & (t < t_release)).astype(np.float64)

    yaw = rng.uniform(-0.5, 0.5) * t / n_frames
    R = np.zeros((n_frames, 3, 3))
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = (
        np.cos(yaw),
        -np.sin(yaw),
        np.sin(yaw),
        np.cos(yaw),
        1,
    )
    state = gripper_pose10_from_transform(make_transform(R, position), closed)

    offsets = rng.uniform(-0.02, 0.02, (n_points, 3))
    anchor = np.where(t[:, None] < t_grasp, cube, np.where(t[:, None] < t_release, position, goal))
    points = anchor[:, None] + offsets[None]
    indicator = (rng.random((n_frames, n_points)) > 0.05).astype(np.float64)
    flow = np.concatenate([points, indicator[..., None]], axis=-1)

    camera_position = position + np.array([0.0, -0.3, -0.3]) + 0.02 * np.sin(t / 5.0)[:, None]
    camera = camera_pose9_from_transform(
        np.stack([_look_at(c, p) for c, p in zip(camera_position, position, strict=True)])
    )
    nxt = np.minimum(np.arange(n_frames) + 1, n_frames - 1)
    action = np.concatenate([state[nxt], camera[nxt]], axis=-1)
    return {STATE: state, FLOW: flow, CAMERA_POSE: camera, ACTION: action}


def make_policy_dataset(
    root: Path,
    n_episodes: int = 4,
    n_frames: int = 48,
    n_points: int = 6,
    video: bool = False,
    image_hw: tuple[int, int] = (64, 96),
    fps: int = 4,
    seed: int = 0,
    repo_id: str = "egoavflow/policy-test",
) -> LeRobotDataset:
    """Write the dataset under ``root`` (which must not exist) and return it."""
    rng = np.random.default_rng(seed)
    features = dataset_features(n_points=n_points, image_hw=image_hw, video=video)
    dataset = LeRobotDataset.create(repo_id, fps, features, root=root, robot_type="wx250s", use_videos=video)
    h, w = image_hw
    for _ in range(n_episodes):
        episode = synthetic_episode(rng, n_frames, n_points)
        for i in range(n_frames):
            frame = {key: episode[key][i].astype(np.float32) for key in (STATE, FLOW, CAMERA_POSE, ACTION)}
            frame["task"] = TASK
            if video:
                shade = np.linspace(0, 255, w, dtype=np.float64)[None, :, None] * (0.5 + 0.5 * i / n_frames)
                frame[IMAGE] = np.broadcast_to(shade, (h, w, 3)).astype(np.uint8)
            dataset.add_frame(frame)
        dataset.save_episode()
    dataset.finalize()
    return dataset


def tiny_train_args(
    root: Path,
    out: Path,
    *,
    steps: int,
    batch_size: int = 4,
    save_freq: int | None = None,
    repo_id: str = "egoavflow/policy-test",
    log_freq: int = 1,
    extra: tuple[str, ...] = (),
) -> list[str]:
    """``lerobot-train`` arguments of the tests' tiny EgoAVFlow (small preset, 32 wide, 2 heads, CPU) on
    the dataset at ``root``, checkpointing into ``out`` every ``save_freq`` steps (default: at the end);
    ``extra`` adds options (keys not already set here)."""
    return [
        "--policy.type=egoavflow",
        "--policy.preset=small",
        "--policy.hidden_dim=32",
        "--policy.num_heads=2",
        "--policy.device=cpu",
        "--policy.push_to_hub=false",
        f"--dataset.repo_id={repo_id}",
        f"--dataset.root={root}",
        f"--output_dir={out}",
        f"--steps={steps}",
        f"--save_freq={save_freq or steps}",
        f"--batch_size={batch_size}",
        "--num_workers=0",
        "--env_eval_freq=0",
        f"--log_freq={log_freq}",
        "--wandb.enable=false",
        *extra,
    ]
