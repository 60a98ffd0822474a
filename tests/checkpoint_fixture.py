"""The tiny EgoAVFlow checkpoint of ``tests/fixtures/egoavflow_tiny`` and the inputs it is replayed on.

The checkpoint (a few training steps on ``policy_dataset``, EMA on, with its pre- and post-processors)
and ``expected_actions.npz`` (the actions it gave) are committed files: ``test_checkpoint_compat``
loads the checkpoint with today's code and requires the same actions. The inputs below must never
change, or the recorded actions no longer answer them. ``python tests/checkpoint_fixture.py`` rewrites
the fixture; do that only when a change of the actions is intended (and say so in the commit).
"""

from __future__ import annotations

import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

FIXTURE_DIR = Path(__file__).parent / "fixtures" / "egoavflow_tiny"
EXPECTED = FIXTURE_DIR / "expected_actions.npz"
N_POINTS = 5
# (view sampling, scene) of each recorded rollout: "board" sets a 40 cm box as the scene mesh,
# "depth" fuses a flat depth image (TSDF) into it.
SCENARIOS = {"prior": ("prior", None), "svdd_board": ("svdd", "board"), "svdd_depth": ("svdd", "depth")}
SEEDS = {"prior": 11, "svdd_board": 12, "svdd_depth": 13}
DEPTH_HW = (24, 32)


def observations(n_steps: int, batch_size: int = 2) -> list[dict[str, torch.Tensor]]:
    """Raw observations (metres, marker frame) of ``n_steps`` control steps, from two synthetic episodes."""
    from policy_dataset import synthetic_episode

    from lerobot_egoavflow.features import CAMERA_POSE, FLOW, STATE

    rng = np.random.default_rng(123)
    episodes = [synthetic_episode(rng, 40, N_POINTS) for _ in range(batch_size)]
    return [
        {
            key: torch.as_tensor(np.stack([e[key][5 + t] for e in episodes]), dtype=torch.float32)
            for key in (STATE, FLOW, CAMERA_POSE)
        }
        for t in range(n_steps)
    ]


def board_mesh():
    import trimesh

    return trimesh.creation.box([0.4, 0.4, 0.02])


def rollout(policy, pre, post, scenario: str) -> np.ndarray:
    """Actions ``(steps, B, 19)`` of ``select_action`` over two replans (``n_action_steps + 1`` steps)."""
    from lerobot_egoavflow.features import DEPTH

    mode, scene = SCENARIOS[scenario]
    policy.config.view_sampling = mode
    policy.reset()
    policy.set_scene_mesh(board_mesh() if scene == "board" else None)
    generator = torch.Generator().manual_seed(SEEDS[scenario])
    actions = []
    for obs in observations(policy.config.n_action_steps + 1):
        obs = dict(obs)
        if scene == "depth":
            obs[DEPTH] = torch.full((obs[next(iter(obs))].shape[0], 1, *DEPTH_HW), 0.45)
        with torch.no_grad():
            action = post(policy.select_action(pre(obs), generator=generator))
        actions.append(action.double().numpy())
    return np.stack(actions)


def load(path: Path = FIXTURE_DIR):
    """The checkpoint's policy (eval mode) and processors, loaded the way ``lerobot-eval`` does."""
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot_egoavflow.policies.egoavflow import EgoAVFlowPolicy

    policy = EgoAVFlowPolicy.from_pretrained(path).eval()
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(path))
    return policy, pre, post


def write_fixture() -> None:
    """Train the tiny policy a few steps and record its checkpoint and actions."""
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_policy, make_pre_post_processors
    from lerobot_egoavflow.policies.egoavflow import EgoAVFlowConfig
    from policy_dataset import make_policy_dataset

    from lerobot_egoavflow.planning.reward_config import RewardConfig

    torch.manual_seed(0)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "dataset"
        make_policy_dataset(root, n_episodes=2, n_frames=40, n_points=N_POINTS)
        cfg = EgoAVFlowConfig(
            preset="small",
            hidden_dim=16,
            num_heads=2,
            n_obs_steps=2,
            horizon=8,
            n_action_steps=4,
            num_inference_steps=3,
            num_candidates=3,
            reward=RewardConfig(n_perturb=2),
            camera_fx=29.4,
            camera_fy=29.3,
            camera_cx=15.8,
            camera_cy=12.1,
            camera_width=32,
            camera_height=24,
            device="cpu",
        )
        meta = LeRobotDataset("egoavflow/policy-test", root=root).meta
        dataset = LeRobotDataset(
            "egoavflow/policy-test", root=root, delta_timestamps=resolve_delta_timestamps(cfg, meta)
        )
        policy = make_policy(cfg, ds_meta=dataset.meta)
        pre, post = make_pre_post_processors(cfg, dataset_stats=dataset.meta.stats)
        opt = torch.optim.AdamW(policy.get_optim_params(), lr=3e-3)
        batch = pre(torch.utils.data.default_collate([dataset[i] for i in range(0, 60, 4)]))
        for _ in range(5):
            loss, _ = policy.forward(batch)
            opt.zero_grad()
            loss.backward()
            opt.step()
            policy.update()
        if FIXTURE_DIR.exists():
            shutil.rmtree(FIXTURE_DIR)
        for saved in (policy, pre, post):
            saved.save_pretrained(FIXTURE_DIR)
    policy, pre, post = load()
    np.savez(EXPECTED, **{scenario: rollout(policy, pre, post, scenario) for scenario in SCENARIOS})


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).parent))
    write_fixture()
    print(f"wrote {FIXTURE_DIR}")
