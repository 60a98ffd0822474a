"""``compile_training``: the training loss under ``torch.compile`` computes the eager one's losses and
gradients, compiles a fixed number of graphs over steps, stays out of the state dict, copies and
sampling, and runs through ``lerobot-train`` (accelerate, bf16 autocast) with no LeRobot change."""

from __future__ import annotations

import copy
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import torch._dynamo
from lerobot.configs import PreTrainedConfig
from test_policy_numerics import reference_batch, reference_state_dict, tiny_policy

from lerobot_egoavflow.features import CAMERA_POSE, FLOW, STATE

pytestmark = pytest.mark.usefixtures("single_thread")
LEROBOT_TRAIN = str(Path(sys.executable).parent / "lerobot-train")


def reference_policy(compile_training: bool, use_ema: bool = True):
    policy = tiny_policy()
    policy.config.use_ema = use_ema
    if use_ema:  # tiny_policy has no EMA copy: rebuild with one, from the same weights
        policy = type(policy)(policy.config)
    policy.load_state_dict(reference_state_dict(), strict=False)
    policy.config.compile_training = compile_training
    return policy.train()


def compiled_graphs() -> int:
    from torch._dynamo.utils import counters

    return counters["stats"]["unique_graphs"]


def test_compile_settings_round_trip_and_bad_modes_are_refused(tmp_path):
    policy = tiny_policy()
    policy.config.compile_training, policy.config.compile_mode = True, "max-autotune-no-cudagraphs"
    policy.config._save_pretrained(tmp_path)
    loaded = PreTrainedConfig.from_pretrained(tmp_path)
    assert (loaded.compile_training, loaded.compile_mode) == (True, "max-autotune-no-cudagraphs")
    with pytest.raises(ValueError, match="compile_mode must be one of"):
        type(policy.config)(preset="small", compile_mode="fast")


def test_copies_and_state_dicts_hold_no_compiled_callable():
    """The compiled loss is bound to the policy it was built for: a copy (the benchmark's, a pickled
    policy) builds its own, and the state dict is the eager policy's."""
    policy = reference_policy(compile_training=True)
    keys = set(policy.state_dict())
    policy._compiled = lambda *args: None  # stands for a built one
    assert copy.deepcopy(policy)._compiled is None
    assert policy._compiled is not None and set(policy.state_dict()) == keys


@pytest.mark.slow  # two inductor compiles (forward and backward graphs): ~40 s warm, minutes cold
@pytest.mark.timeout(1500)
def test_compiled_training_follows_the_eager_step_and_compiles_once():
    """fp32, fixed batch, weights and seeds: each step's loss within 1e-5 and every gradient within
    1e-4 relative of the eager policy's, over 4 steps of AdamW and EMA updates (the same noise drawn);
    one graph compiled at the first step, none after, none by sampling; the weights match after."""
    torch._dynamo.reset()
    before = compiled_graphs()  # dynamo's counters count over the process
    batch = reference_batch(tiny_policy())
    policies = {c: reference_policy(c) for c in (False, True)}
    policies[True].noise_seed.copy_(policies[False].noise_seed)  # the same training noise
    optimizers = {c: torch.optim.AdamW(p.get_optim_params(), lr=1e-3) for c, p in policies.items()}
    graphs = []
    for _ in range(4):
        got = {}
        for c, policy in policies.items():
            optimizers[c].zero_grad()
            loss, info = policy.forward(batch)
            loss.backward()
            got[c] = (loss.item(), info, {k: p.grad.clone() for k, p in policy.models.named_parameters()})
            optimizers[c].step()
            policy.update()
        graphs.append(compiled_graphs() - before)
        (eager_loss, eager_info, eager_grads), (loss, info, grads) = got[False], got[True]
        assert loss == pytest.approx(eager_loss, abs=1e-5)
        for key in eager_info:
            assert info[key] == pytest.approx(eager_info[key], abs=1e-5), key
        for key, g in eager_grads.items():
            error = (grads[key] - g).norm().item()
            assert error <= 1e-4 * g.norm().item() + 1e-7, (key, error, g.norm().item())
    assert graphs == [1, 1, 1, 1], graphs
    eager, compiled = policies[False], policies[True]
    for (key, a), b in zip(eager.state_dict().items(), compiled.state_dict().values(), strict=True):
        torch.testing.assert_close(b, a, rtol=1e-4, atol=1e-5, msg=key)
    assert int(compiled.ema.n_averaged) == 4
    compiled.eval()
    with torch.no_grad():
        compiled.predict_action_chunk(
            {k: batch[k][:2] for k in (STATE, FLOW, CAMERA_POSE)}, torch.Generator().manual_seed(0)
        )
        compiled.forward(batch)  # an evaluation forward: eager
    assert compiled_graphs() - before == 1


@pytest.mark.slow  # a lerobot-train run that compiles (~1 min warm, minutes cold)
@pytest.mark.timeout(1500)
def test_lerobot_train_compiles_under_accelerates_bf16_autocast(tmp_path):
    """``--policy.compile_training=true --policy.use_amp=true``: LeRobot's own loop (accelerate's
    bf16 autocast, its gradient clipping, the optimizer, the policy's update hook) trains the compiled
    loss, logs finite losses and saves a checkpoint whose config keeps the switch."""
    from policy_dataset import make_policy_dataset, tiny_train_args

    root = tmp_path / "dataset"
    make_policy_dataset(root, n_episodes=2, n_frames=30)
    out = tmp_path / "run"
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1", "WANDB_MODE": "disabled"}
    args = tiny_train_args(
        root,
        out,
        steps=3,
        extra=("--policy.view_sampling=prior", "--policy.compile_training=true", "--policy.use_amp=true"),
    )
    run = subprocess.run(
        [LEROBOT_TRAIN, *args], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=1400
    )
    log = run.stdout + run.stderr
    assert run.returncode == 0, log[-6000:]
    assert "EgoAVFlow: compiling the training loss" in log, log[-3000:]
    losses = [float(part.split(":")[1]) for part in log.split() if part.startswith("loss:")]
    assert len(losses) == 3 and all(0 < x < 100 for x in losses), losses
    config = json.loads((out / "checkpoints" / "000003" / "pretrained_model" / "config.json").read_text())
    assert config["compile_training"] is True and config["use_amp"] is True


def test_each_running_process_gets_its_own_inductor_cache_folder(tmp_path, monkeypatch):
    """Slots under the cache root: a second running process takes the next free one, a process after
    this one's exit reuses its slot (a warm cache); a folder the user set elsewhere is kept."""
    from lerobot_egoavflow.policies.egoavflow import inductor_cache

    module_file = inductor_cache.__file__

    def other_process() -> str:
        code = (
            "import importlib.util, sys; s = importlib.util.spec_from_file_location('c', sys.argv[1]); "
            "m = importlib.util.module_from_spec(s); s.loader.exec_module(m); "
            "print(m.own_inductor_cache_dir(sys.argv[2]))"
        )
        env = {k: v for k, v in os.environ.items() if k != "TORCHINDUCTOR_CACHE_DIR"}
        run = subprocess.run(
            [sys.executable, "-c", code, module_file, str(tmp_path)], env=env, capture_output=True, text=True
        )
        assert run.returncode == 0, run.stderr
        return run.stdout.strip()

    monkeypatch.delenv("TORCHINDUCTOR_CACHE_DIR", raising=False)
    monkeypatch.setattr(inductor_cache, "_held", {})
    mine = inductor_cache.own_inductor_cache_dir(tmp_path)
    assert mine == str(tmp_path / "egoavflow-slot0") == os.environ["TORCHINDUCTOR_CACHE_DIR"]
    assert other_process() == str(tmp_path / "egoavflow-slot1")
    inductor_cache._held["lock"].close()  # as when this process exits
    assert other_process() == str(tmp_path / "egoavflow-slot0")
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path / "mine"))
    assert inductor_cache.own_inductor_cache_dir(tmp_path) == str(tmp_path / "mine")
