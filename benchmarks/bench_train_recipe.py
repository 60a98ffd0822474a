"""The benchmark recipe's ``lerobot-train`` eager against ``--policy.compile_training=true``, and the
step count the compiled loss buys in the eager run's wall time.

Each round runs ``lerobot-train`` twice on the same dataset and settings (eager, then compiled), for
``--steps`` steps with the benchmark's own command line (``stages.egoavflow_train_command``; LeRobot
logs every tenth of them); its ``updt_s`` (mean update time over the interval) is what is compared.
Per round: the median update time of the intervals after the
first and before the last (the first holds the compile, the last may hold the epoch's shorter batch,
which compiles once more), the ratio eager / compiled, and the compile's cost (the extra time of the
first and last intervals). The first round compiles from an empty inductor cache
(``TORCHINDUCTOR_CACHE_DIR`` under ``--work``), later rounds find its kernels on disk. Last, the steps
the compiled run fits into the wall time of ``--recipe-steps`` eager steps, with a cold and a warm cache,
at the lowest ratio measured.

Run: ``OMP_NUM_THREADS=1 python benchmarks/bench_train_recipe.py
--dataset outputs/benchmark_wxai/spray/dataset [--rounds 2] [--steps 300] [--recipe-steps 4150]``
(the defaults are the wxai run's settings: ``small`` 128 wide, 8 heads, batch 32, no loader workers,
one thread). Without ``--dataset`` it trains on a synthetic dataset of the tests
(``tests/policy_dataset.py``).
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from policy_dataset import make_policy_dataset

from lerobot_egoavflow.experiments.benchmark.config import BenchmarkConfig
from lerobot_egoavflow.experiments.benchmark.stages import egoavflow_train_command


def run_train(
    args: argparse.Namespace, dataset: Path, task: str, out: Path, compiled: bool
) -> tuple[list, float]:
    """One ``lerobot-train`` run, the benchmark's own command line; its logged update times per
    interval and its wall time."""
    config = BenchmarkConfig(
        tasks=(task,),
        preset=args.preset,
        hidden_dim=args.hidden_dim,
        num_heads=args.num_heads,
        batch_size=args.batch_size,
        num_workers=0,
        device="cpu",
        train_steps=args.steps,
        compile_training=compiled,
    )
    cmd = egoavflow_train_command(task, dataset, out, config, args.steps, args.steps)
    shutil.rmtree(out, ignore_errors=True)
    env = {
        **os.environ,
        "HF_HUB_OFFLINE": "1",
        "HF_DATASETS_OFFLINE": "1",
        "WANDB_MODE": "disabled",
        "TORCHINDUCTOR_CACHE_DIR": str(args.work / "inductor_cache"),
    }
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
    wall = time.perf_counter() - t0
    log = proc.stdout + proc.stderr
    if proc.returncode != 0:
        raise SystemExit(f"lerobot-train ({'compiled' if compiled else 'eager'}) failed:\n{log[-4000:]}")
    return [float(v) for v in re.findall(r"updt_s:([\d.]+)", log)], wall


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--dataset", type=Path, help="a LeRobot dataset root (default: a synthetic one)")
    p.add_argument("--task", default="spray", help="the dataset's task (repo id egoavflow/sim_<task>)")
    p.add_argument("--work", type=Path, default=Path("outputs/bench_train_recipe"), help="scratch folder")
    p.add_argument("--rounds", type=int, default=2, help="eager / compiled pairs")
    p.add_argument("--steps", type=int, default=300, help="lerobot-train steps per run")
    p.add_argument("--preset", default="small")
    p.add_argument("--hidden-dim", type=int, default=128)
    p.add_argument("--num-heads", type=int, default=8)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--recipe-steps", type=int, default=4150, help="the eager recipe's steps")
    args = p.parse_args()
    if args.steps < 40:
        p.error("--steps must be at least 40 (lerobot-train logs every tenth of them)")
    args.log_freq = min(200, args.steps // 10)  # as the benchmark's training stage logs
    args.work = args.work.resolve()
    shutil.rmtree(args.work / "inductor_cache", ignore_errors=True)
    dataset = args.dataset
    if dataset is None:
        dataset = args.work / "dataset"
        if not dataset.exists():
            make_policy_dataset(dataset, n_episodes=20, n_frames=60, repo_id=f"egoavflow/sim_{args.task}")

    rows, ratios, eager_step, compile_cost = [], [], [], {}
    for r in range(1, args.rounds + 1):
        eager, eager_wall = run_train(args, dataset, args.task, args.work / "eager", compiled=False)
        comp, comp_wall = run_train(args, dataset, args.task, args.work / "compiled", compiled=True)
        e, c = statistics.median(eager[1:-1]), statistics.median(comp[1:-1])
        extra = args.log_freq * (comp[0] - c) + args.log_freq * max(0.0, comp[-1] - c)
        compile_cost["cold" if r == 1 else "warm"] = extra
        ratios.append(e / c)
        eager_step.append(e)
        cache = "empty" if r == 1 else "on disk"
        rows.append(
            f"| {r} ({cache}) | {e:.3f} | {c:.3f} | {e / c:.2f}x | {extra:.0f} s "
            f"| {eager_wall:.0f} / {comp_wall:.0f} s |"
        )
    print(
        f"\n{args.preset} {args.hidden_dim} wide, {args.num_heads} heads, batch {args.batch_size}, "
        f"{args.steps} steps per run, torch threads {os.environ.get('OMP_NUM_THREADS', 'unset')}\n"
    )
    print(
        "| round (inductor cache) | eager s/step | compiled s/step | eager / compiled | compile cost "
        "| wall eager / compiled |"
    )
    print("|---|---|---|---|---|---|")
    print("\n".join(rows))
    low = min(ratios)
    budget = args.recipe_steps * statistics.median(eager_step)
    step_c = statistics.median(eager_step) / low
    print(
        f"\nIn the wall time of {args.recipe_steps} eager steps ({budget / 60:.1f} min at the median eager "
        "step), "
        f"at the lowest ratio ({low:.2f}x):"
    )
    for cache, cost in compile_cost.items():
        fits = int((budget - cost) / step_c)
        verdict = f"{fits} steps" if fits > 0 else "none (the compile alone takes longer than the eager run)"
        print(f"  compiled, {cache} cache (compile {cost:.0f} s): {verdict}")


if __name__ == "__main__":
    main()
