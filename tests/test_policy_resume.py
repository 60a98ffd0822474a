"""Acceptance: a ``lerobot-train`` run resumed from a checkpoint reproduces the uninterrupted run's weights.

One run trains N steps with a checkpoint at N/2; its final weights are kept, and the run is resumed
from the N/2 checkpoint to N in a new process. A resume reads nothing but the checkpoint, so this is
what a run killed right after the N/2 checkpoint and resumed gives. The weights (EMA included) and
the optimizer state at N must be identical, bit for bit, on the CPU.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from policy_dataset import make_policy_dataset
from safetensors.torch import load_file

LEROBOT_TRAIN = str(Path(sys.executable).parent / "lerobot-train")
STEPS = 16


def _train(args: list[str], cwd: Path) -> str:
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1", "WANDB_MODE": "disabled"}
    out = subprocess.run(
        [LEROBOT_TRAIN, *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=400, check=False
    )
    log = out.stdout + out.stderr
    assert out.returncode == 0, log[-6000:]
    return log


@pytest.mark.slow
def test_a_resumed_run_reproduces_the_uninterrupted_weights(tmp_path):
    root = tmp_path / "dataset"
    # 2 x 30 frames, batch 4: the checkpoint at step 8 falls inside an epoch.
    make_policy_dataset(root, n_episodes=2, n_frames=30)
    out = tmp_path / "run"
    _train(
        [
            "--policy.type=egoavflow",
            "--policy.preset=small",
            "--policy.hidden_dim=16",
            "--policy.num_heads=2",
            "--policy.horizon=8",
            "--policy.n_action_steps=4",
            "--policy.view_sampling=prior",
            "--policy.scheduler_warmup_steps=4",
            "--policy.device=cpu",
            "--policy.push_to_hub=false",
            "--dataset.repo_id=egoavflow/policy-test",
            f"--dataset.root={root}",
            f"--output_dir={out}",
            f"--steps={STEPS}",
            f"--save_freq={STEPS // 2}",
            "--batch_size=4",
            "--num_workers=0",
            "--env_eval_freq=0",
            "--log_freq=100",
            "--seed=3",
            "--wandb.enable=false",
        ],
        tmp_path,
    )
    final = out / "checkpoints" / f"{STEPS:06d}"
    uninterrupted = tmp_path / "uninterrupted"
    shutil.copytree(final, uninterrupted)
    shutil.rmtree(final)
    middle = out / "checkpoints" / f"{STEPS // 2:06d}" / "pretrained_model" / "train_config.json"
    log = _train([f"--config_path={middle}", "--resume=true", f"--steps={STEPS}"], tmp_path)
    assert "Resuming data order at epoch" in log

    def tensors(checkpoint: Path, name: str) -> dict[str, torch.Tensor]:
        return load_file(next(checkpoint.rglob(name)))

    want = tensors(uninterrupted, "model.safetensors")
    got = tensors(final, "model.safetensors")
    assert want.keys() == got.keys() and any(key.startswith("ema.") for key in want)
    differing = {key: float((want[key].double() - got[key].double()).abs().max()) for key in want}
    differing = {
        key: gap for key, gap in differing.items() if gap > 0 or not torch.equal(want[key], got[key])
    }
    assert not differing, f"{len(differing)} tensors differ, e.g. {list(differing.items())[:3]}"
    want_opt = tensors(uninterrupted, "optimizer_state.safetensors")
    got_opt = tensors(final, "optimizer_state.safetensors")
    assert all(torch.equal(want_opt[key], got_opt[key]) for key in want_opt)


def _tiny_policy():
    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot_egoavflow.policies.egoavflow import EgoAVFlowConfig, EgoAVFlowPolicy

    from lerobot_egoavflow.features import ACTION, CAMERA_POSE, FLOW, STATE

    cfg = EgoAVFlowConfig(
        preset="small", hidden_dim=16, num_heads=2, horizon=8, n_action_steps=4, device="cpu"
    )
    cfg.input_features = {
        STATE: PolicyFeature(FeatureType.STATE, (10,)),
        FLOW: PolicyFeature(FeatureType.STATE, (3, 4)),
        CAMERA_POSE: PolicyFeature(FeatureType.STATE, (9,)),
    }
    cfg.output_features = {ACTION: PolicyFeature(FeatureType.ACTION, (19,))}
    torch.manual_seed(0)
    return EgoAVFlowPolicy(cfg)


def _steps(policy, optimizer, n: int, seed: int) -> None:
    """``n`` AdamW steps on gradients drawn from ``seed`` (the same gradients for every optimizer)."""
    g = torch.Generator().manual_seed(seed)
    for _ in range(n):
        for p in policy.get_optim_params():
            p.grad = torch.randn(p.shape, generator=g)
        optimizer.step()


@pytest.mark.usefixtures("single_thread")
@pytest.mark.parametrize(("saved", "resumed"), [("for-loop", "fused"), ("fused", "for-loop")])
def test_adamw_state_resumes_across_implementations(tmp_path, saved, resumed):
    """The policy's optimizer preset builds torch's AdamW with the implementation the config names; a
    state saved by LeRobot's checkpointing from one implementation loads into another, which keeps
    its own kernel, and the next steps follow the uninterrupted run's (the kernels round differently:
    within 1e-6)."""
    import copy
    import dataclasses

    from lerobot.optim.optimizers import load_optimizer_state, save_optimizer_state

    def optimizer_for(policy, implementation):
        preset = policy.config.get_optimizer_preset()
        assert preset.type == "adamw_implemented"
        return dataclasses.replace(preset, implementation=implementation).build(policy.get_optim_params())

    policy = _tiny_policy()
    optimizer = optimizer_for(policy, saved)
    assert optimizer.defaults["fused"] == (saved == "fused")
    _steps(policy, optimizer, 3, seed=1)
    save_optimizer_state(optimizer, tmp_path)
    resumed_policy = copy.deepcopy(policy)
    _steps(policy, optimizer, 3, seed=2)

    resumed_optimizer = load_optimizer_state(optimizer_for(resumed_policy, resumed), tmp_path)
    for state in resumed_optimizer.state.values():
        assert int(state["step"]) == 3
    # The resumed optimizer runs the implementation it was built with, not the checkpoint's.
    assert all(group["fused"] == (resumed == "fused") for group in resumed_optimizer.param_groups)
    _steps(resumed_policy, resumed_optimizer, 3, seed=2)
    for (key, want), got in zip(policy.named_parameters(), resumed_policy.parameters(), strict=True):
        torch.testing.assert_close(got, want, rtol=1e-6, atol=1e-6, msg=key)


def test_an_unknown_adamw_implementation_is_refused():
    from lerobot_egoavflow.policies.egoavflow import EgoAVFlowConfig

    with pytest.raises(ValueError, match=r"optimizer_implementation must be one of .*got 'fast'"):
        EgoAVFlowConfig(preset="small", optimizer_implementation="fast")
