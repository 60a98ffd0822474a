"""``egoavflow-benchmark``: the paper's simulation experiments (section V), resumable, in one folder.

The command line of :func:`~lerobot_egoavflow.experiments.benchmark.stages.run_benchmark`: ``--out``,
``--fresh`` and ``--threads`` say where and how to run, every other flag sets a field of
:class:`~lerobot_egoavflow.experiments.benchmark.config.BenchmarkConfig`.
"""

from __future__ import annotations

import argparse
import shlex
import shutil
import sys
from dataclasses import fields, replace
from pathlib import Path

from lerobot_egoavflow.experiments.benchmark.config import (
    BASELINE_METHODS,
    METHODS,
    BenchmarkConfig,
    outputs_dir,
    quick_config,
)
from lerobot_egoavflow.experiments.benchmark.reports import markdown_tables
from lerobot_egoavflow.experiments.benchmark.rollout import evaluation_threads
from lerobot_egoavflow.experiments.benchmark.stages import run_benchmark
from lerobot_egoavflow.sim.tasks import TASK_NAMES


def build_parser() -> argparse.ArgumentParser:
    d = BenchmarkConfig()
    p = argparse.ArgumentParser(prog="egoavflow-benchmark", description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--out", type=Path, default=Path("outputs/benchmark"), help="results folder (resumed if it exists)"
    )
    p.add_argument(
        "--quick", action="store_true", help="tiny sizes, one task unless --tasks is given: minutes"
    )
    p.add_argument("--fresh", action="store_true", help="delete the results folder first")
    p.add_argument(
        "--threads",
        type=int,
        default=None,
        help="torch threads of the in-process evaluation (default: OMP_NUM_THREADS, else 1, as the "
        "training subprocess). Another count changes torch's summation order, so the sampled plans "
        "and an episode's figures can differ in detail",
    )
    p.add_argument("--tasks", nargs="+", choices=TASK_NAMES, help=f"default: all ({' '.join(TASK_NAMES)})")
    p.add_argument("--methods", nargs="+", choices=METHODS, help=f"default: {' '.join(d.methods)}")
    p.add_argument(
        "--baselines",
        action="store_true",
        help=f"add the robot-policy baselines of section V-C ({' '.join(BASELINE_METHODS)}): LeRobot's "
        "diffusion policy trained by lerobot-train on the same demonstrations, driven with EgoAVFlow's "
        "view planning",
    )
    p.add_argument("--baseline-steps", type=int, help="the baselines' training steps (default: --steps)")
    p.add_argument(
        "--baseline-down-dims",
        type=int,
        nargs="+",
        help=f"the baselines' U-Net widths (default {' '.join(map(str, d.baseline_down_dims))})",
    )
    p.add_argument(
        "--baseline-image-size",
        type=int,
        nargs=2,
        metavar=("H", "W"),
        help="the image baseline's input size (default "
        f"{' '.join(map(str, d.baseline_image_size))}; the env and demonstrations render 240 x 320)",
    )
    p.add_argument("--demos", type=int, help=f"human demonstrations per task (default {d.n_demos})")
    p.add_argument("--preset", choices=["default", "small"], help=f"policy size (default {d.preset})")
    p.add_argument("--hidden-dim", type=int, help="override the preset's transformer width")
    p.add_argument("--num-heads", type=int, help="override the preset's attention heads")
    p.add_argument(
        "--relative-actions",
        action="store_true",
        default=None,
        help="train pi_r / pi_v on offsets from the current pose (the paper: absolute poses)",
    )
    p.add_argument(
        "--view-prediction-type",
        choices=["epsilon", "sample"],
        help=f"pi_v's network output (default {d.view_prediction_type}, the policy's); 'sample' (x0) "
        "gives SVDD less diverse candidates (docs/results.md)",
    )
    p.add_argument("--steps", type=int, help=f"training steps (default {d.train_steps})")
    p.add_argument("--batch-size", type=int, help=f"training batch size (default {d.batch_size})")
    p.add_argument("--num-workers", type=int, help=f"data loader workers (default {d.num_workers})")
    p.add_argument(
        "--compile-training",
        action="store_true",
        default=None,
        help="train EgoAVFlow with its loss compiled by torch.compile (same loss; the first step "
        "compiles for minutes on a CPU)",
    )
    p.add_argument("--device", choices=["auto", "cpu", "cuda"], help="default auto")
    p.add_argument(
        "--episodes", type=int, help=f"evaluation episodes per task and method (default {d.n_episodes})"
    )
    p.add_argument(
        "--episode-length", type=int, help=f"control steps per episode (default {d.episode_length})"
    )
    p.add_argument(
        "--calibration", type=int, help=f"best-fixed-view calibration seeds (default {d.n_calibration})"
    )
    p.add_argument(
        "--start-pose",
        choices=["demonstrations", "home"],
        help=f"where the WidowX starts each evaluation episode (default {d.start_pose})",
    )
    p.add_argument("--coverage-views", choices=["library", "ring"], help=f"default {d.coverage_views}")
    p.add_argument("--coverage-points", choices=["object", "all"], help=f"default {d.coverage_points}")
    variants = p.add_argument_group(
        "evaluation variants",
        "ablations of the trained policies in a results folder: the same training, episodes in "
        "<task>/eval_<variant>/ and tables in variants/<variant>/ (e.g. H6, oracle, H6_oracle)",
    )
    variants.add_argument(
        "--n-action-steps",
        type=int,
        help="H, steps executed from each plan before replanning (default: the trained policy's, 12)",
    )
    variants.add_argument(
        "--oracle-tracking",
        action="store_true",
        default=None,
        help="the policy observes perfect tracking (every query point at its true position, flagged "
        "seen): what pi_r does when the camera's view does not limit what it knows",
    )
    variants.add_argument(
        "--perception",
        choices=["truth", "live"],
        help="the flow the policy observes: the simulator's (truth, default) or the live tracker's on "
        "the rendered colour and depth (live: what a rig would give it; the env still scores the truth)",
    )
    return p


def config_from_args(args: argparse.Namespace) -> BenchmarkConfig:
    base = quick_config(tuple(args.tasks) if args.tasks else ("spray",)) if args.quick else BenchmarkConfig()
    methods = tuple(args.methods) if args.methods else base.methods
    if args.baselines:
        methods += tuple(m for m in BASELINE_METHODS if m not in methods)
    overrides = {
        "tasks": tuple(args.tasks) if args.tasks else None,
        "methods": methods,
        "baseline_train_steps": args.baseline_steps,
        "baseline_down_dims": tuple(args.baseline_down_dims) if args.baseline_down_dims else None,
        "baseline_image_size": tuple(args.baseline_image_size) if args.baseline_image_size else None,
        "n_demos": args.demos,
        "preset": args.preset,
        "hidden_dim": args.hidden_dim,
        "num_heads": args.num_heads,
        "relative_actions": args.relative_actions,
        "view_prediction_type": args.view_prediction_type,
        "train_steps": args.steps,
        "batch_size": args.batch_size,
        "num_workers": args.num_workers,
        "compile_training": args.compile_training,
        "device": args.device,
        "n_episodes": args.episodes,
        "episode_length": args.episode_length,
        "start_pose": args.start_pose,
        "n_calibration": args.calibration,
        "coverage_views": args.coverage_views,
        "coverage_points": args.coverage_points,
        "n_action_steps": args.n_action_steps,
        "oracle_tracking": args.oracle_tracking,
        "perception": args.perception,
    }
    names = {f.name for f in fields(BenchmarkConfig)}
    return replace(base, **{k: v for k, v in overrides.items() if v is not None and k in names})


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser().parse_args(argv)
    config = config_from_args(args)
    import torch

    # One process per task on a 2-core machine oversubscribes it at torch's default thread count
    # (an evaluation episode took 4-5 times longer); alone, one thread is as fast as two.
    torch.set_num_threads(evaluation_threads(args.threads))
    if args.fresh and args.out.exists():
        shutil.rmtree(args.out)
    command = shlex.join(["egoavflow-benchmark", *argv])
    results = run_benchmark(args.out, config, command=command)
    print(markdown_tables(results))
    where = outputs_dir(args.out, config)
    print(f"results: {where / 'results.json'}, {where / 'results.md'} ({results['wall_s'] / 60:.1f} min)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
