"""Acceptance: the small preset learns the synthetic dataset (losses halve, sampled chunks match it)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from lerobot.datasets.factory import resolve_delta_timestamps
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.factory import make_policy, make_pre_post_processors
from lerobot_egoavflow.policies.egoavflow import EgoAVFlowConfig
from policy_dataset import make_policy_dataset

from lerobot_egoavflow.features import ACTION, CAMERA_POSE, FLOW, STATE

KEYS = (STATE, FLOW, CAMERA_POSE, ACTION)


@pytest.fixture(scope="module")
def trained_small_policy(tmp_path_factory):
    """The small preset trained 300 steps on the synthetic dataset, with its held-out losses before and
    after, and the preprocessed training bank (one core, the same seeds every run)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        root = tmp_path_factory.mktemp("policy-training") / "dataset"
        make_policy_dataset(root, n_episodes=4, n_frames=40, seed=1)
        # The small preset with its width halved (32) to keep the test short on one core.
        cfg = EgoAVFlowConfig(preset="small", hidden_dim=32, num_heads=2, device="cpu", use_ema=False)
        meta = LeRobotDataset("egoavflow/policy-test", root=root).meta
        dataset = LeRobotDataset(
            "egoavflow/policy-test", root=root, delta_timestamps=resolve_delta_timestamps(cfg, meta)
        )
        policy = make_policy(cfg, ds_meta=dataset.meta)
        preprocessor, _ = make_pre_post_processors(cfg, dataset_stats=dataset.meta.stats)
        samples = torch.utils.data.default_collate([dataset[i] for i in range(len(dataset))])
        bank = preprocessor({k: samples[k] for k in KEYS})
        held = {k: bank[k][::3] for k in KEYS}

        def held_out_losses() -> dict[str, float]:
            # An evaluation-mode forward draws from the global stream: the same noise and timesteps at
            # every evaluation.
            torch.manual_seed(1234)
            policy.eval()
            with torch.no_grad():
                losses = policy.forward(held)[1]
            policy.train()
            return losses

        initial = held_out_losses()
        # A short run: AdamW at 1e-3 (the small preset's rate) without warm-up.
        optimizer = torch.optim.AdamW(policy.get_optim_params(), lr=1e-3, weight_decay=1e-2)
        generator = torch.Generator().manual_seed(0)
        for _ in range(300):
            idx = torch.randint(0, len(dataset), (32,), generator=generator)
            loss, _ = policy.forward({k: bank[k][idx] for k in KEYS})
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
        final = held_out_losses()
        policy.eval()
        yield {"policy": policy, "bank": bank, "samples": samples, "initial": initial, "final": final}
    finally:
        torch.set_num_threads(threads)


@pytest.mark.slow
def test_small_preset_loss_halves_within_300_steps(trained_small_policy):
    initial, final = trained_small_policy["initial"], trained_small_policy["final"]
    figures = {k: f"{initial[k]:.3f} -> {final[k]:.3f} ({final[k] / initial[k]:.0%})" for k in initial}
    print("EgoAVFlow small preset, 300 steps:", figures)
    for key in ("loss_robot", "loss_flow", "loss_view"):
        assert final[key] < 0.5 * initial[key], figures


@pytest.mark.slow
def test_sampled_chunks_reproduce_the_training_trajectories(trained_small_policy):
    """What the policy executes: DDIM samples of pi_r, not the loss, must match the demonstrations.

    Baseline: the dataset's mean gripper position (what an unconditioned model would output). With
    epsilon prediction the same 300 steps sample chunks 1.7x worse than that baseline (x0 is read
    off the epsilon output, amplified ~7x at the first DDIM step of squaredcos_cap_v2); with x0
    prediction they are ~0.1x of it. Position errors are in metres, averaged over the 24-step chunk.
    """
    policy, bank, samples = (trained_small_policy[k] for k in ("policy", "bank", "samples"))
    truth_bt3 = samples[ACTION][:, :, :3].numpy()
    mean_baseline = np.linalg.norm(truth_bt3 - truth_bt3.reshape(-1, 3).mean(0), axis=-1).mean()
    errors = []
    with torch.no_grad():
        for i in range(0, len(truth_bt3), 7):
            policy.reset()
            policy.predict_action_chunk(
                {k: bank[k][i : i + 1] for k in KEYS if k != ACTION}, torch.Generator().manual_seed(0)
            )
            plan_t3 = policy.last_plan.actions[0, :, :3].numpy()
            errors.append(np.linalg.norm(plan_t3 - truth_bt3[i], axis=-1).mean())
    error = float(np.mean(errors))
    print(f"pi_r chunk error {error:.4f} m, dataset-mean baseline {mean_baseline:.4f} m")
    assert error < 0.3 * mean_baseline


@pytest.mark.slow  # every item of LeRobot's __getitem__ against the cache (~5 s)
def test_frame_cache_serves_exactly_lerobots_items(tmp_path):
    """The in-memory training view gives every item LeRobot's ``__getitem__`` gives (windows clamped
    to the episode, padding masks, task string)."""
    import pickle

    from lerobot_egoavflow.policies.egoavflow.frame_cache import FrameCache, cache_frames

    root = tmp_path / "dataset"
    make_policy_dataset(root, n_episodes=3, n_frames=20, seed=2)
    cfg = EgoAVFlowConfig(preset="small", device="cpu")
    meta = LeRobotDataset("egoavflow/policy-test", root=root).meta
    dataset = LeRobotDataset(
        "egoavflow/policy-test", root=root, delta_timestamps=resolve_delta_timestamps(cfg, meta)
    )
    cached = cache_frames(dataset)
    assert isinstance(cached, FrameCache) and len(cached) == len(dataset) == 60
    for i in range(len(dataset)):
        want, got = dataset[i], cached[i]
        assert want.keys() == got.keys()
        for key, value in want.items():
            if isinstance(value, torch.Tensor):
                assert value.dtype == got[key].dtype and torch.equal(value, got[key]), (i, key)
            else:
                assert value == got[key]
    assert any(bool(dataset[i][f"{ACTION}_is_pad"].any()) for i in range(len(dataset)))
    assert cached.meta is dataset.meta and cached.num_episodes == 3
    clone = pickle.loads(pickle.dumps(cached))  # data loader workers receive a pickled copy
    assert torch.equal(clone[7][ACTION], dataset[7][ACTION])
    # Filtered to some episodes, items are left to LeRobot.
    subset = LeRobotDataset("egoavflow/policy-test", root=root, episodes=[1])
    assert cache_frames(subset) is subset
