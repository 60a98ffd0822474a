"""The main job on an embedded default: the whole EgoAVFlow pipeline, end to end, on a CPU.

1. egocentric human demonstrations in the raw recording format (simulated, with realistic tracker,
   hand-pose and SLAM imperfections; see ``docs/raw_format.md``),
2. ``egoavflow-convert`` into a LeRobotDataset with 3D flow in the marker frame,
3. ``lerobot-train --policy.type=egoavflow`` (small preset, briefly),
4. ``lerobot-eval --env.type=egoavflow`` with SVDD view planning, then the same policy with the view
   policy's prior (human-viewpoint imitation), the WidowX starting where the demonstrations start,
   and the success rate and visibility of each.

Everything is generated here; nothing is downloaded. The full-size recipe is in the README.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

from lerobot_egoavflow import lerobot_compat
from lerobot_egoavflow.experiments.benchmark.stages import demonstration_start_pose
from lerobot_egoavflow.experiments.stages import console_script, run_logged, warmup_steps

REPO_ID = "egoavflow/demo"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="egoavflow-demo", description=__doc__.split("\n\n")[0])
    p.add_argument("--workdir", type=Path, default=Path("outputs/demo"), help="where everything is written")
    p.add_argument("--task", default="spray", choices=["spray", "doll", "toilet_paper", "towel"])
    p.add_argument("--episodes", type=int, default=12, help="human demonstrations to simulate")
    p.add_argument("--steps", type=int, default=1250, help="training steps of the small preset")
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--eval-episodes", type=int, default=3, help="lerobot-eval episodes per method")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--fresh", action="store_true", help="delete the work folder first")
    return p


def make_demonstrations(raw_dir: Path, task: str, episodes: int, seed: int) -> None:
    """Stage 1: simulated egocentric human demonstrations in the raw recording format."""
    from lerobot_egoavflow.sim.demos import generate_demos

    generate_demos(task, episodes, raw_dir, seed=seed, progress=False)


def convert(raw_dir: Path, dataset_root: Path) -> None:
    """Stage 2: raw recordings to a LeRobotDataset (no video: the policy does not use it)."""
    from lerobot_egoavflow.conversion.dataset_writer import convert_raw_dir
    from lerobot_egoavflow.conversion.quality import format_report

    report = convert_raw_dir(raw_dir, REPO_ID, dataset_root, video=False, progress=False)
    print(format_report(report.episodes, report.failures))
    if not report.written:
        raise RuntimeError(f"no episode of {raw_dir} could be converted")


def train(dataset_root: Path, out_dir: Path, steps: int, batch_size: int, seed: int, log: Path) -> Path:
    """Stage 3: ``lerobot-train`` with the small preset; returns the final pretrained_model folder."""
    run_logged(
        [
            console_script("lerobot-train"),
            "--policy.type=egoavflow",
            "--policy.preset=small",
            "--policy.device=cpu",
            "--policy.push_to_hub=false",
            f"--dataset.repo_id={REPO_ID}",
            f"--dataset.root={dataset_root}",
            f"--output_dir={out_dir}",
            f"--steps={steps}",
            f"--save_freq={steps}",
            f"--batch_size={batch_size}",
            "--num_workers=0",
            "--env_eval_freq=0",
            f"--log_freq={max(1, steps // 10)}",
            f"--seed={seed}",
            "--wandb.enable=false",
            f"--policy.scheduler_warmup_steps={warmup_steps(steps)}",
        ],
        log,
    )
    return lerobot_compat.pretrained_model_dir(out_dir)


def evaluate(
    policy_dir: Path,
    task: str,
    view_sampling: str,
    episodes: int,
    out_dir: Path,
    log: Path,
    wx_start_pose: list[float] | None = None,
) -> dict:
    """Stage 4: ``lerobot-eval`` in the simulated scene; returns LeRobot's aggregated metrics.

    ``wx_start_pose``: the WidowX's start gripper pose (10-D, marker frame), as the benchmark starts it
    where the demonstrations start (``None``: its home configuration)."""
    start = [f"--env.wx_start_pose={json.dumps(wx_start_pose)}"] if wx_start_pose is not None else []
    run_logged(
        [
            console_script("lerobot-eval"),
            f"--policy.path={policy_dir}",
            f"--policy.view_sampling={view_sampling}",
            "--policy.device=cpu",
            "--env.type=egoavflow",
            f"--env.task={task}",
            *start,
            f"--eval.n_episodes={episodes}",
            "--eval.batch_size=1",
            f"--output_dir={out_dir}",
        ],
        log,
    )
    info = json.loads((out_dir / "eval_info.json").read_text())
    return info.get("overall", info.get("aggregated", info))


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    work: Path = args.workdir
    if args.fresh and work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()

    raw_dir, dataset_root, train_dir = work / "raw", work / "dataset", work / "train"
    if not (raw_dir / "board.json").exists():
        print(
            f"[1/4] simulating {args.episodes} egocentric human demonstrations of '{args.task}' -> {raw_dir}"
        )
        make_demonstrations(raw_dir, args.task, args.episodes, args.seed)
    if not dataset_root.exists():
        print(f"[2/4] converting -> {dataset_root}")
        convert(raw_dir, dataset_root)
    policy_dir = lerobot_compat.pretrained_model_dir(train_dir)
    if not policy_dir.exists():
        print(
            f"[3/4] lerobot-train --policy.type=egoavflow (small preset, {args.steps} steps) -> {train_dir}"
        )
        train(dataset_root, train_dir, args.steps, args.batch_size, args.seed, work / "train.log")
    # The demonstrators' hands start behind the WidowX's base, far from its home pose (docs/simulation.md,
    # "Start pose"): start it where a typical demonstration starts, as the benchmark does.
    start_pose, _ = demonstration_start_pose(dataset_root, REPO_ID)
    results = {}
    for mode, label in (("svdd", "EgoAVFlow (SVDD views)"), ("prior", "HVI (prior views)")):
        print(f"[4/4] lerobot-eval --env.type=egoavflow --env.task={args.task}: {label}")
        eval_dir = work / f"eval_{mode}"
        shutil.rmtree(eval_dir, ignore_errors=True)
        results[label] = evaluate(
            policy_dir,
            args.task,
            mode,
            args.eval_episodes,
            eval_dir,
            work / f"eval_{mode}.log",
            start_pose.tolist(),
        )

    print(f"\nEgoAVFlow demo, task '{args.task}', {args.eval_episodes} episodes per method:")
    for label, metrics in results.items():
        success = metrics.get("pc_success", float("nan"))
        # The env's reward is each step's R_vis; lerobot-eval reports its sum per episode (it keeps no
        # episode lengths), so this is visibility summed over the steps, not a mean.
        vis = metrics.get("avg_sum_reward", float("nan"))
        print(f"  {label:<24} success {success:5.1f} %   R_vis summed over steps {vis:.1f}")
    print(f"done in {time.perf_counter() - t0:.0f} s; everything is under {work}")
    (work / "summary.json").write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
