"""Multi-process training through LeRobot's own path: ``accelerate launch --multi_gpu --num_processes 2
lerobot-train --policy.type=egoavflow --policy.device=cpu`` against one process at twice the batch, a
two-process checkpoint resumed by one process, the compiled loss (``compile_training``) under DDP
against the eager two-process run, and the policy sharded by torch's FSDP2 (``fully_shard``), eager and
compiled, against data parallelism by hand.

accelerate's ``--cpu`` flag selects its single-process launcher (several CPU processes need MPI); the
``--multi_gpu`` launcher starts the processes with torchrun and ``lerobot-train`` builds its Accelerator
with ``cpu=True`` from ``--policy.device=cpu``, which is DDP over gloo (``DistributedType.MULTI_CPU``).
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from policy_dataset import make_policy_dataset, tiny_train_args

BIN = Path(sys.executable).parent
STEPS = 8
# lerobot-train as two gloo processes (accelerate's torchrun launcher; see the module docstring)
LAUNCH_TWO = [
    str(BIN / "accelerate"),
    "launch",
    "--multi_gpu",
    "--num_processes=2",
    "--num_machines=1",
    "--mixed_precision=no",
    "--dynamo_backend=no",
    str(BIN / "lerobot-train"),
]

pytestmark = pytest.mark.slow


def _run(command: list[str], cwd: Path) -> str:
    env = {
        **os.environ,
        "HF_HUB_OFFLINE": "1",
        "HF_DATASETS_OFFLINE": "1",
        "WANDB_MODE": "disabled",
        "OMP_NUM_THREADS": "1",
    }
    out = subprocess.run(command, cwd=cwd, env=env, capture_output=True, text=True, timeout=600, check=False)
    log = out.stdout + out.stderr
    assert out.returncode == 0, log[-6000:]
    return log


def _train_args(root: Path, out: Path, batch_size: int) -> list[str]:
    return tiny_train_args(
        root,
        out,
        steps=STEPS,
        batch_size=batch_size,
        extra=("--policy.view_sampling=prior", "--policy.scheduler_warmup_steps=0", "--seed=3"),
    )


def _losses(log: str) -> dict[int, float]:
    """The logged training loss per step (``step:3 smpl:... loss:0.123 ...``)."""
    return {int(s): float(v) for s, v in re.findall(r"step:(\d+) smpl:\S+ .*? loss:([\d.]+)", log)}


def test_two_processes_follow_one_process_at_twice_the_batch_and_resume_in_one(tmp_path):
    root = tmp_path / "dataset"
    make_policy_dataset(root, n_episodes=2, n_frames=30)
    two = tmp_path / "two"
    log_two = _run([*LAUNCH_TWO, *_train_args(root, two, batch_size=4)], tmp_path)
    assert "Effective batch size: 4 x 2 = 8" in log_two
    log_one = _run([str(BIN / "lerobot-train"), *_train_args(root, tmp_path / "one", batch_size=8)], tmp_path)
    assert "Effective batch size: 8 x 1 = 8" in log_one

    curve_two, curve_one = _losses(log_two), _losses(log_one)
    assert sorted(curve_two) == sorted(curve_one) == list(range(1, STEPS + 1)), (curve_two, curve_one)
    two_l = np.array([curve_two[s] for s in range(1, STEPS + 1)])
    one_l = np.array([curve_one[s] for s in range(1, STEPS + 1)])
    print("loss per step, 2 processes x batch 4:", two_l.round(3).tolist())
    print("loss per step, 1 process  x batch 8:", one_l.round(3).tolist())
    # The same samples at every step (LeRobot's EpisodeAwareSampler, sharded by accelerate) and the same
    # weights at step 1: the first losses agree up to the diffusion noise and timesteps, which each process
    # draws for its own half; the curves stay together and both fall.
    assert abs(two_l[0] - one_l[0]) < 0.25 * one_l[0]
    assert abs(two_l.mean() - one_l.mean()) < 0.15 * one_l.mean()
    assert two_l[-3:].mean() < two_l[:3].mean() and one_l[-3:].mean() < one_l[:3].mean()

    checkpoint = two / "checkpoints" / f"{STEPS:06d}"
    assert json.loads((checkpoint / "pretrained_model" / "config.json").read_text())["type"] == "egoavflow"
    log_resume = _run(
        [
            str(BIN / "lerobot-train"),
            f"--config_path={checkpoint / 'pretrained_model' / 'train_config.json'}",
            "--resume=true",
            f"--steps={STEPS + 2}",
        ],
        tmp_path,
    )
    assert f"step:{STEPS + 1} " in log_resume and "step:1 " not in log_resume
    resumed = _losses(log_resume)
    assert resumed[STEPS + 1] < 1.5 * two_l[-3:].mean()  # continues from the trained weights
    final = two / "checkpoints" / f"{STEPS + 2:06d}" / "training_state" / "training_step.json"
    assert json.loads(final.read_text())["step"] == STEPS + 2


def test_the_compiled_loss_under_ddp_follows_the_eager_ddp_curve(tmp_path):
    """``--policy.compile_training=true`` with two processes: each rank compiles its own graph and DDP
    reduces the gradients after the compiled backward; the logged losses equal the eager two-process
    run's at every step (the same samples, noise and weights; the log keeps three decimals)."""
    root = tmp_path / "dataset"
    make_policy_dataset(root, n_episodes=2, n_frames=30)
    eager = _losses(_run([*LAUNCH_TWO, *_train_args(root, tmp_path / "eager", batch_size=4)], tmp_path))
    compiled_args = [
        *_train_args(root, tmp_path / "compiled", batch_size=4),
        "--policy.compile_training=true",
    ]
    compiled = _losses(_run([*LAUNCH_TWO, *compiled_args], tmp_path))
    print("loss per step, eager:   ", [eager[s] for s in sorted(eager)])
    print("loss per step, compiled:", [compiled[s] for s in sorted(compiled)])
    assert sorted(eager) == sorted(compiled) == list(range(1, STEPS + 1))
    assert all(abs(eager[s] - compiled[s]) <= 2e-3 for s in eager), (eager, compiled)
    config = tmp_path / "compiled" / "checkpoints" / f"{STEPS:06d}" / "pretrained_model" / "config.json"
    assert json.loads(config.read_text())["compile_training"] is True


def test_fsdp_sharded_training_equals_data_parallel_training_eager_and_compiled(tmp_path):
    """Two gloo ranks (``torchrun``, ``tests/fsdp_worker.py``): the policy with every ``StackedBlock`` and
    the ``StackedDiffusionTransformer`` sharded (the policy's and the EMA's) trains 3 AdamW steps with its
    EMA; its losses equal those of an unsharded copy whose gradients are averaged over the ranks by hand,
    and its gathered full state dict is that copy's (the 261 entries of a checkpoint, same keys and
    values: eager exactly, compiled within 1e-5). accelerate applies FSDP only to GPU runs, so this is the
    sharding its FSDP2 path applies, run on the CPU directly."""
    log = _run(
        [str(BIN / "torchrun"), "--nproc_per_node=2", str(Path(__file__).parent / "fsdp_worker.py")], tmp_path
    )
    ranks = [json.loads(path.read_text()) for path in sorted(tmp_path.glob("fsdp_rank*.json"))]
    assert sorted(r["rank"] for r in ranks) == [0, 1], log[-3000:]
    for r in ranks:
        assert r["world"] == 2 and r["n_keys"] == 261
        assert r["compiled_graphs"] >= 1
        reference = np.array(r["losses"]["reference"])
        assert np.all(np.isfinite(reference)) and len(reference) == 3
        assert r["losses"]["eager"] == r["losses"]["reference"]
        assert np.allclose(r["losses"]["compiled"], reference, atol=1e-5, rtol=0)
        for name, tolerance in (("eager", 0.0), ("compiled", 1e-5)):
            assert r[name]["all_dtensor"] and r[name]["same_keys"], (name, r[name])
            assert r[name]["max_abs_diff"] <= tolerance, (name, r[name])
    # Each rank draws its own diffusion noise: different losses, one averaged gradient.
    assert ranks[0]["losses"]["reference"][0] != ranks[1]["losses"]["reference"][0]
