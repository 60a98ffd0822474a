"""Acceptance: ``lerobot-train --policy.type=egoavflow`` trains from the CLI, checkpoints, and resumes."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from policy_dataset import make_policy_dataset, tiny_train_args

LEROBOT_TRAIN = str(Path(sys.executable).parent / "lerobot-train")


def _run(args: list[str], cwd: Path) -> str:
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1", "WANDB_MODE": "disabled"}
    out = subprocess.run(
        [LEROBOT_TRAIN, *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=400, check=False
    )
    log = out.stdout + out.stderr
    assert out.returncode == 0, log[-6000:]
    return log


def _step(checkpoint: Path) -> int:
    return json.loads((checkpoint / "training_state" / "training_step.json").read_text())["step"]


@pytest.mark.slow
def test_lerobot_train_runs_checkpoints_and_resumes(tmp_path):
    root = tmp_path / "dataset"
    make_policy_dataset(root, n_episodes=2, n_frames=30, video=True)
    out = tmp_path / "run"
    log = _run(
        tiny_train_args(root, out, steps=4, save_freq=2, extra=("--policy.view_sampling=prior",)),
        tmp_path,
    )
    assert "training without decoding the video features ['observation.images.ego']" in log
    assert "loss_robot:" in log and "loss_flow:" in log and "loss_view:" in log
    checkpoint = out / "checkpoints" / "000004"
    model = checkpoint / "pretrained_model"
    for name in ("config.json", "model.safetensors", "train_config.json", "policy_preprocessor.json"):
        assert (model / name).is_file(), name
    assert json.loads((model / "config.json").read_text())["type"] == "egoavflow"
    assert _step(checkpoint) == 4 and _step(out / "checkpoints" / "000002") == 2

    log = _run(
        [f"--config_path={model / 'train_config.json'}", "--resume=true", "--steps=6"],
        tmp_path,
    )
    assert "step:5 " in log and "step:1 " not in log
    assert _step(out / "checkpoints" / "000006") == 6
