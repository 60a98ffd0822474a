"""The benchmark's stages, each resumable from ``<task>/state.json``: demonstrations, conversion,
``lerobot-train`` (subprocesses, as a user would run them), coverage, the best fixed view, the WidowX's
start pose, the training fit and the evaluation (in-process, :mod:`.rollout`); :func:`run_benchmark`
runs them for every task and writes the outputs (:mod:`.reports`)."""

from __future__ import annotations

import shutil
import time
from pathlib import Path

import numpy as np

from lerobot_egoavflow import lerobot_compat
from lerobot_egoavflow.experiments.benchmark.config import (
    BASELINE_INPUTS,
    METHOD_LABELS,
    METHOD_VIEW_SAMPLING,
    BenchmarkConfig,
    TaskState,
    check_config,
    eval_dir,
    outputs_dir,
)
from lerobot_egoavflow.experiments.benchmark.records import (
    RESULTS_SCHEMA_VERSION,
    EpisodeRecord,
    append_record,
    read_records,
    write_records,
)
from lerobot_egoavflow.experiments.benchmark.reports import write_outputs
from lerobot_egoavflow.experiments.benchmark.rollout import PolicyRunner, training_fit
from lerobot_egoavflow.experiments.benchmark.statistics import (
    aggregate,
    paired_comparisons,
    success_ratio,
    summarize_method,
    variant_against_main,
)
from lerobot_egoavflow.experiments.stages import console_script, run_logged, warmup_steps


def trained_policy_dir(train_dir: Path) -> Path:
    """The policy ``lerobot-train --output_dir=train_dir`` saved last (LeRobot's checkpoint layout)."""
    return lerobot_compat.pretrained_model_dir(train_dir)


def stage_demos(
    task: str, task_dir: Path, config: BenchmarkConfig, state: TaskState, progress: bool = True
) -> Path:
    """Stage 1: simulated egocentric human demonstrations in the raw recording format (the generator
    skips finished episodes, so an interrupted stage continues)."""
    raw = task_dir / "raw"
    if state.done("demos"):
        return raw
    from lerobot_egoavflow.sim.demos import generate_demos

    t0 = time.perf_counter()
    generate_demos(task, config.n_demos, raw, seed=config.demo_seed, progress=progress)
    state.mark(
        "demos", {"n_demos": config.n_demos, "seed": config.demo_seed, "wall_s": time.perf_counter() - t0}
    )
    return raw


def stage_dataset(task: str, task_dir: Path, raw: Path, state: TaskState) -> Path:
    """Stage 2: the converter (resumable by itself), without video: the policy reads none."""
    root = task_dir / "dataset"
    if state.done("dataset"):
        return root
    from lerobot_egoavflow.conversion.dataset_writer import convert_raw_dir

    t0 = time.perf_counter()
    report = convert_raw_dir(raw, f"egoavflow/sim_{task}", root, video=False, resume=True, progress=False)
    if not report.written:
        raise RuntimeError(f"{raw}: no demonstration could be converted: {report.failures}")
    frames = int(sum(q.num_frames for q in report.episodes))
    state.mark(
        "dataset",
        {
            "episodes": len(report.episodes),
            "frames": frames,
            "skipped": dict(report.failures),
            "wall_s": time.perf_counter() - t0,
        },
    )
    return root


def stage_image_dataset(task: str, task_dir: Path, raw: Path, state: TaskState) -> Path:
    """Stage 2b, for the image baseline only: the demonstrations converted once more with the colour
    video (H.264, which encodes faster than LeRobot's AV1), into ``dataset_images/``."""
    root = task_dir / "dataset_images"
    if state.done("dataset_images"):
        return root
    from lerobot_egoavflow.conversion.dataset_writer import convert_raw_dir

    t0 = time.perf_counter()
    report = convert_raw_dir(
        raw, f"egoavflow/sim_{task}_images", root, video=True, vcodec="h264", resume=True, progress=False
    )
    if not report.written:
        raise RuntimeError(f"{raw}: no demonstration could be converted: {report.failures}")
    state.mark("dataset_images", {"episodes": len(report.episodes), "wall_s": time.perf_counter() - t0})
    return root


def stage_baseline_dataset(
    task: str, task_dir: Path, method: str, source: Path, source_repo_id: str, state: TaskState
) -> tuple[Path, str]:
    """Stage 2c: a baseline's training set (:func:`.baselines.baseline_dataset`), ``dataset_<method>/``."""
    from lerobot_egoavflow.experiments.benchmark.baselines import baseline_dataset

    root, repo_id = task_dir / f"dataset_{method}", f"egoavflow/sim_{task}_{method}"
    key = f"dataset_{method}"
    if not state.done(key):
        t0 = time.perf_counter()
        shapes = baseline_dataset(source, source_repo_id, root, repo_id, BASELINE_INPUTS[method])
        state.mark(key, {"features": shapes, "wall_s": time.perf_counter() - t0})
    return root, repo_id


def _run_train_args(config: BenchmarkConfig, steps: int, save_freq: int) -> list[str]:
    """The ``lerobot-train`` arguments every policy of a run shares: its budget, data loading and seed."""
    return [
        f"--steps={steps}",
        f"--save_freq={save_freq}",
        f"--batch_size={config.batch_size}",
        f"--num_workers={config.num_workers}",
        "--env_eval_freq=0",
        f"--log_freq={max(1, min(200, steps // 10))}",
        f"--seed={config.train_seed}",
        "--wandb.enable=false",
        # The public code's 500 warm-up steps are for runs of tens of thousands of steps; a short run
        # would spend most of it warming up.
        f"--policy.scheduler_warmup_steps={warmup_steps(steps)}",
    ]


def egoavflow_train_command(
    task: str, dataset: Path, train_dir: Path, config: BenchmarkConfig, steps: int, save_freq: int
) -> list[str]:
    """The ``lerobot-train --policy.type=egoavflow`` command line of a task's training stage."""
    cmd = [
        console_script("lerobot-train"),
        "--policy.type=egoavflow",
        f"--policy.preset={config.preset}",
        f"--policy.device={config.resolved_device()}",
        "--policy.push_to_hub=false",
        f"--dataset.repo_id=egoavflow/sim_{task}",
        f"--dataset.root={dataset}",
        f"--output_dir={train_dir}",
        *_run_train_args(config, steps, save_freq),
    ]
    if config.hidden_dim is not None:
        cmd.append(f"--policy.hidden_dim={config.hidden_dim}")
    if config.num_heads is not None:
        cmd.append(f"--policy.num_heads={config.num_heads}")
    if config.relative_actions:
        cmd.append("--policy.relative_actions=true")
    cmd.append(f"--policy.view_prediction_type={config.view_prediction_type}")
    if config.compile_training:
        cmd.append("--policy.compile_training=true")
    return cmd


def _last_step(train_dir: Path) -> int:
    """The training step of lerobot-train's last checkpoint in ``train_dir`` (0 before the first)."""
    return lerobot_compat.last_training_step(train_dir)


def stage_train(task: str, task_dir: Path, dataset: Path, config: BenchmarkConfig, state: TaskState) -> Path:
    """Stage 3: ``lerobot-train``; an interrupted run resumes from its last checkpoint."""
    train_dir = task_dir / "train"
    model = trained_policy_dir(train_dir)
    if state.done("train"):
        return model
    log = task_dir / "train.log"
    steps = config.train_steps
    save_freq = max(1, min(steps, 1000))
    t0 = time.perf_counter()
    done = _last_step(train_dir)
    if done >= steps:
        pass
    elif done > 0:
        run_logged(
            [
                console_script("lerobot-train"),
                f"--config_path={model / 'train_config.json'}",
                "--resume=true",
                f"--steps={steps}",
            ],
            log,
            append=True,
        )
    else:
        shutil.rmtree(train_dir, ignore_errors=True)  # started but no checkpoint yet: start again
        cmd = egoavflow_train_command(task, dataset, train_dir, config, steps, save_freq)
        run_logged(cmd, log, append=True)
    if _last_step(train_dir) < steps:
        raise RuntimeError(f"{log}: lerobot-train stopped at step {_last_step(train_dir)} of {steps}")
    state.mark(
        "train",
        {
            "steps": steps,
            "preset": config.preset,
            "checkpoint": str(model),
            "wall_s": time.perf_counter() - t0,
        },
    )
    return model


def stage_baseline_train(
    task_dir: Path,
    method: str,
    dataset: Path,
    repo_id: str,
    egoavflow_model: Path,
    config: BenchmarkConfig,
    state: TaskState,
) -> Path:
    """Stage 3b: a baseline's ``lerobot-train --policy.type=diffusion``
    (:func:`.baselines.diffusion_train_args`: the observation history and executed steps of the trained
    EgoAVFlow policy), resumable as stage 3."""
    from lerobot_egoavflow.experiments.benchmark.baselines import diffusion_train_args
    from lerobot_egoavflow.policies.egoavflow import EgoAVFlowConfig

    key, train_dir = f"train_{method}", task_dir / f"train_{method}"
    model = trained_policy_dir(train_dir)
    if state.done(key):
        return model
    log = task_dir / f"train_{method}.log"
    steps = config.baseline_train_steps or config.train_steps
    t0 = time.perf_counter()
    done = _last_step(train_dir)
    if done >= steps:
        pass
    elif done > 0:
        cmd = [
            console_script("lerobot-train"),
            f"--config_path={model / 'train_config.json'}",
            "--resume=true",
        ]
        run_logged([*cmd, f"--steps={steps}"], log, append=True)
    else:
        shutil.rmtree(train_dir, ignore_errors=True)
        ego = EgoAVFlowConfig.from_pretrained(egoavflow_model)
        cmd = [
            console_script("lerobot-train"),
            *diffusion_train_args(
                dataset,
                repo_id,
                train_dir,
                inputs=BASELINE_INPUTS[method],
                n_obs_steps=ego.n_obs_steps,
                n_action_steps=ego.n_action_steps,
                down_dims=config.baseline_down_dims,
                image_size=config.baseline_image_size,
                device=config.resolved_device(),
            ),
            *_run_train_args(config, steps, max(1, min(steps, 1000))),
        ]
        run_logged(cmd, log, append=True)
    if _last_step(train_dir) < steps:
        raise RuntimeError(f"{log}: lerobot-train stopped at step {_last_step(train_dir)} of {steps}")
    state.mark(key, {"steps": steps, "checkpoint": str(model), "wall_s": time.perf_counter() - t0})
    return model


def stage_coverage(env, task_dir: Path, config: BenchmarkConfig, state: TaskState) -> dict:
    """Section V-A on one scripted demonstration of the task: ``coverage.npz`` + ``coverage.png``."""
    from lerobot_egoavflow.experiments.coverage import (
        CoverageConfig,
        CoverageResult,
        demonstration_coverage,
        plot_coverage,
    )

    npz, png = task_dir / "coverage.npz", task_dir / "coverage.png"
    if state.done("coverage") and npz.exists():
        result = CoverageResult.load(npz)
    else:
        cov_cfg = CoverageConfig(
            views=config.coverage_views, points=config.coverage_points, max_views=config.coverage_max_views
        )
        result = demonstration_coverage(env, cov_cfg, progress=True)
        result.save(npz)
        state.mark("coverage", {"file": npz.name})
    if not png.exists():
        plot_coverage(result, png)
    return result.summary()


def stage_fixed_view(env, config: BenchmarkConfig, state: TaskState) -> dict:
    """The best fixed view of the library on the calibration seeds (not the evaluation seeds)."""
    if state.done("fixed_view"):
        return state.get("fixed_view")
    from lerobot_egoavflow.sim.oracle import best_fixed_view

    view, score = best_fixed_view(env, config.calibration_seeds)
    info = {
        "view": int(view),
        "score": float(score[view]),
        "calibration_seeds": config.calibration_seeds,
        "T_world_cam": env.library.T_world_cam[view].tolist(),
    }
    state.mark("fixed_view", info)
    return info


def demonstration_start_pose(dataset_root: Path, repo_id: str) -> tuple[np.ndarray, int]:
    """A typical first gripper pose of the demonstrations: the first ``observation.state`` (10-D,
    marker frame) of the episode whose first position is nearest the per-axis median of all first
    positions (a real pose, so its rotation is a valid one), and that episode's index."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_egoavflow.features import STATE

    dataset = LeRobotDataset(repo_id, root=dataset_root)
    starts = np.asarray(dataset.meta.episodes["dataset_from_index"], dtype=int)
    states = np.stack([np.asarray(dataset.hf_dataset[int(i)][STATE], dtype=np.float64) for i in starts])
    k = int(np.argmin(np.linalg.norm(states[:, :3] - np.median(states[:, :3], axis=0), axis=1)))
    return states[k], int(dataset.meta.episodes["episode_index"][k])


def stage_start_pose(task: str, dataset: Path, config: BenchmarkConfig, state: TaskState) -> list | None:
    """Stage 4a: where the WidowX starts every evaluation episode (``None``: its home configuration)."""
    if config.start_pose == "home":
        return None
    if not state.done("start_pose"):
        pose, episode = demonstration_start_pose(dataset, f"egoavflow/sim_{task}")
        state.mark("start_pose", {"gripper_pose": pose.tolist(), "episode": episode})
    return state.data["start_pose"]["gripper_pose"]


def stage_fit(
    runner: PolicyRunner, task: str, dataset: Path, config: BenchmarkConfig, state: TaskState
) -> dict:
    """Stage 4b: :func:`training_fit` of the trained policy (seconds), recorded in ``state.json``."""
    if state.done("fit"):
        return state.data["fit"]
    fit = training_fit(runner, dataset, f"egoavflow/sim_{task}", max_samples=config.fit_samples)
    state.mark("fit", fit)
    return fit


def stage_eval(
    runner: PolicyRunner,
    task_dir: Path,
    method: str,
    config: BenchmarkConfig,
    fixed_view: int,
    robot_policy=None,
) -> list[EpisodeRecord]:
    """Stage 4 for one method: the seeded episodes not yet in ``eval/<method>.jsonl`` (or the
    variant's ``eval_<variant>/``); ``robot_policy`` is a baseline's (:meth:`PolicyRunner.run_episode`)."""
    from tqdm import tqdm

    path = eval_dir(task_dir, config) / f"{method}.jsonl"
    path.parent.mkdir(exist_ok=True)
    stored = read_records(path)
    write_records(path, stored)  # drops a line torn by a crash; episodes of other seeds are kept
    records = [r for r in stored if r["seed"] in config.eval_seeds]
    done = {r["seed"] for r in records}
    todo = [s for s in config.eval_seeds if s not in done]
    for seed in tqdm(todo, desc=f"{runner.env.task} {METHOD_LABELS[method]}", leave=False):
        rec = runner.run_episode(
            seed, method, fixed_view if method == "fixed" else None, robot_policy=robot_policy
        )
        append_record(path, rec)
        records.append(rec)
    return sorted(records, key=lambda r: r["seed"])


def run_benchmark(out: Path, config: BenchmarkConfig, command: str = "", progress: bool = True) -> dict:
    """Run (or resume) every stage of every task and write the outputs; returns ``results.json``'s content."""
    from lerobot_egoavflow.sim.egoavflow_env import EgoAVFlowEnv

    check_config(out, config)
    t_start = time.perf_counter()
    device = config.resolved_device()
    tasks: dict[str, dict] = {}
    all_records: dict[str, list[EpisodeRecord]] = {}
    for task in config.tasks:
        task_dir = out / task
        task_dir.mkdir(parents=True, exist_ok=True)
        state = TaskState(task_dir)
        say = print if progress else (lambda *a, **k: None)
        say(f"[{task}] 1/5 demonstrations ({config.n_demos})")
        raw = stage_demos(task, task_dir, config, state, progress)
        say(f"[{task}] 2/5 conversion")
        dataset = stage_dataset(task, task_dir, raw, state)
        log = task_dir / "train.log"
        say(f"[{task}] 3/5 lerobot-train ({config.preset} preset, {config.train_steps} steps, log {log})")
        model = stage_train(task, task_dir, dataset, config, state)
        baseline_models = {}
        for m in config.baselines:
            say(f"[{task}] 3/5 lerobot-train --policy.type=diffusion for {METHOD_LABELS[m]}")
            source, source_repo = dataset, f"egoavflow/sim_{task}"
            if BASELINE_INPUTS[m] == "images":
                source, source_repo = (
                    stage_image_dataset(task, task_dir, raw, state),
                    f"egoavflow/sim_{task}_images",
                )
            root, repo_id = stage_baseline_dataset(task, task_dir, m, source, source_repo, state)
            baseline_models[m] = stage_baseline_train(task_dir, m, root, repo_id, model, config, state)
        # The coverage demonstration and the calibration run whole episodes of the env's default length.
        env = EgoAVFlowEnv(task, pixels=False)
        say(f"[{task}] 4/5 coverage of fixed views and the best fixed view")
        coverage_summary = stage_coverage(env, task_dir, config, state)
        fixed = stage_fixed_view(env, config, state)
        say(f"[{task}] 5/5 evaluation: {', '.join(METHOD_LABELS[m] for m in config.methods)}")
        start = stage_start_pose(task, dataset, config, state)
        env = EgoAVFlowEnv(
            task,
            pixels=False,
            episode_length=config.episode_length,
            wx_start_pose=start,
            perception=config.perception,
        )
        runner = PolicyRunner(
            model,
            env,
            device=device,
            n_action_steps=config.n_action_steps,
            oracle_tracking=config.oracle_tracking,
        )
        fit = stage_fit(runner, task, dataset, config, state)
        method_results, records = {}, {}
        for m in config.methods:
            robot_policy, method_runner = None, runner
            if m in baseline_models:
                from lerobot_egoavflow.experiments.benchmark.baselines import DiffusionRobotPolicy

                robot_policy = DiffusionRobotPolicy(baseline_models[m], device, config.n_action_steps)
                if robot_policy.uses_images:  # the same episodes, rendered (ray casting: slower steps)
                    method_runner = PolicyRunner(
                        model,
                        EgoAVFlowEnv(
                            task, pixels=True, episode_length=config.episode_length, wx_start_pose=start
                        ),
                        device=device,
                        n_action_steps=config.n_action_steps,
                        oracle_tracking=config.oracle_tracking,
                    )
            records[m] = stage_eval(method_runner, task_dir, m, config, fixed["view"], robot_policy)
            method_results[m] = summarize_method(records[m])
            all_records.setdefault(m, []).extend(records[m])
        successes = {m: r["successes"] for m, r in method_results.items()}
        in_image = {m: r["successes_in_image"] for m, r in method_results.items()}
        seen = {m: r["successes_object_seen"] for m, r in method_results.items()}
        tasks[task] = {
            "coverage": coverage_summary,
            "coverage_png": f"{task}/coverage.png",
            "coverage_npz": f"{task}/coverage.npz",
            "best_fixed_view": fixed,
            "stages": {k: v for k, v in state.data.items() if k not in ("fixed_view", "fit", "start_pose")},
            "baselines": {m: str(p) for m, p in baseline_models.items()},
            "start_pose": state.data.get("start_pose"),
            "fit": fit,
            "methods": method_results,
            "ratio_to_second_best": success_ratio(successes),
            "ratio_to_second_best_in_image": (None if None in in_image.values() else success_ratio(in_image)),
            "ratio_to_second_best_object_seen": None if None in seen.values() else success_ratio(seen),
            "paired": paired_comparisons(records),
            # An evaluation variant against the folder's own evaluation of the same methods.
            "paired_with_main": variant_against_main(task_dir, records) if config.variant else None,
        }
    results = {
        "schema_version": RESULTS_SCHEMA_VERSION,
        "command": command,
        "config": config.to_dict(),
        "variant": config.variant or None,
        "device": device,
        "methods": {
            m: {"label": METHOD_LABELS[m], "view_sampling": METHOD_VIEW_SAMPLING[m]} for m in config.methods
        },
        "tasks": tasks,
        "overall": aggregate(tasks, config.methods),
        "paired_overall": paired_comparisons(all_records),
        "files": {"results_md": "results.md", "r_vis_png": "r_vis.png", "failures_png": "failures.png"},
        "wall_s": time.perf_counter() - t_start,
        "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }
    write_outputs(outputs_dir(out, config), results)
    return results
