"""Running the pipeline's stages as their own processes, as a user would (``lerobot-train``,
``lerobot-eval``): shared by the main job (:mod:`.demo`) and the benchmark (:mod:`.benchmark`)."""

from __future__ import annotations

import os
import shlex
import subprocess
import sys
from pathlib import Path


def console_script(name: str) -> str:
    """Path of a console script installed beside this interpreter (lerobot-train, lerobot-eval, ...)."""
    path = Path(sys.executable).parent / name
    if not path.exists():
        raise FileNotFoundError(f"{name} not found beside {sys.executable}; is the environment installed?")
    return str(path)


def stage_environment() -> dict[str, str]:
    """The environment of a stage: offline, no wandb, and one intra-op thread unless the caller set
    ``OMP_NUM_THREADS`` (the policy's small tensors run 10-70x slower with two threads on a loaded
    2-core machine, measured in benchmarks/bench_kinematics.py and bench_policy.py)."""
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1", "WANDB_MODE": "disabled"}
    env.setdefault("OMP_NUM_THREADS", "1")
    return env


def run_logged(cmd: list[str], log_file: Path, append: bool = False) -> None:
    """Run ``cmd`` with its output in ``log_file``; a failure raises with the log's last 40 lines."""
    with log_file.open("a" if append else "w") as log:
        log.write(f"$ {shlex.join(cmd)}\n")
        log.flush()
        proc = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT, env=stage_environment(), check=False)
    if proc.returncode != 0:
        tail = "".join(log_file.read_text().splitlines(keepends=True)[-40:])
        raise RuntimeError(f"{Path(cmd[0]).name} failed (exit {proc.returncode}); log {log_file}:\n{tail}")


def warmup_steps(train_steps: int) -> int:
    """Learning-rate warm-up for a ``lerobot-train`` run of ``train_steps``: the public code's 500
    (made for runs of tens of thousands of steps), at most a tenth of a shorter run."""
    return max(1, min(500, train_steps // 10))
