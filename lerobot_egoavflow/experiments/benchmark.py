"""``egoavflow-benchmark``: the paper's simulation experiments (section V), resumable, in one folder.

Per task: simulate egocentric human demonstrations -> convert them to a LeRobotDataset ->
``lerobot-train --policy.type=egoavflow`` -> evaluate three view strategies with the same trained
robot policy pi_r on the same seeded episodes:

* ``egoavflow``: pi_v sampled by SVDD with the visibility-aware reward (the paper's method);
* ``hvi``: pi_v sampled by plain DDIM (Human Viewpoint Imitation, section V-B);
* ``fixed``: the camera held at the best fixed view of the viewpoint library, picked on calibration
  seeds by :func:`lerobot_egoavflow.sim.oracle.best_fixed_view` (the policy's camera output is
  replaced; its gripper output is used as is).

It also runs the coverage analysis of section V-A (:mod:`lerobot_egoavflow.experiments.coverage`) and writes
``results.json``, ``results.md`` (Table I in the paper's style with the ratio to the second-best
method, mean R_vis with standard errors, the failure breakdown of section V-D and the logged SVDD
candidates), ``r_vis.png``, ``failures.png`` and ``<task>/coverage.png``.

Every stage is checkpointed under ``<out>/<task>/`` (``state.json`` records finished stages,
``eval/<method>.jsonl`` one line per finished episode, lerobot-train's own checkpoints), so an
interrupted run continues where it stopped when started again with the same arguments.

Evaluation variants (``--n-action-steps``, ``--oracle-tracking``) evaluate the trained policies of a
folder once more under another setting, into ``<task>/eval_<variant>/`` and ``variants/<variant>/``:
the ablations that tell why a method fails (docs/results.md).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shlex
import shutil
import sys
import time
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from lerobot_egoavflow.experiments.paired_comparison import compare_methods, wilson_interval
from lerobot_egoavflow.experiments.stages import console_script, run_logged, warmup_steps
from lerobot_egoavflow.sim.tasks import TASK_NAMES

SCHEMA_VERSION = 1
METHODS = ("egoavflow", "hvi", "fixed")
METHOD_LABELS = {"egoavflow": "EgoAVFlow", "hvi": "HVI", "fixed": "Best fixed view"}
METHOD_VIEW_SAMPLING = {"egoavflow": "svdd", "hvi": "prior", "fixed": "prior"}
FAILURE_CATEGORIES = ("grasp_failure", "out_of_view", "object_pose_failure")  # section V-D, chronological
FAILURE_LABELS = {
    "grasp_failure": "Grasping failure",
    "out_of_view": "Out-of-viewpoint",
    "object_pose_failure": "Object pose failure",
}
TASK_LABELS = {"spray": "Spray", "doll": "Doll", "toilet_paper": "Toilet Paper", "towel": "Towel"}
EVAL_SEED_BASE = 0  # evaluation episode seeds: 0, 1, ... (the same for every method)
CALIBRATION_SEED_BASE = 1000  # best-fixed-view calibration seeds, disjoint from the evaluation seeds


@dataclass
class BenchmarkConfig:
    tasks: tuple[str, ...] = TASK_NAMES  # tasks to run (paper: all four)
    methods: tuple[str, ...] = METHODS  # view strategies to evaluate
    n_demos: int = 150  # simulated egocentric human demonstrations per task (paper: 150)
    demo_seed: int = 0  # seed of the demonstrations
    preset: str = "default"  # policy size preset: "default" (paper size) or "small" (CPU)
    hidden_dim: int | None = None  # override of the preset's transformer width
    num_heads: int | None = None  # override of the preset's attention heads
    relative_actions: bool = False  # pi_r / pi_v predict offsets from the current pose (paper: absolute)
    view_prediction_type: str = "epsilon"  # pi_v's network output: "epsilon" (the policy's) or "sample" (x0)
    train_steps: int = 30_000  # lerobot-train steps
    batch_size: int = 128  # lerobot-train batch size (public code: 128)
    num_workers: int = 4  # lerobot-train data loader workers
    train_seed: int = 0  # lerobot-train seed
    device: str = "auto"  # "auto" (cuda if available), "cpu" or "cuda", for training and evaluation
    n_episodes: int = 25  # evaluation episodes per task and method (paper: 25)
    episode_length: int = 80  # control steps before an episode is cut (20 s at 4 Hz)
    start_pose: str = "demonstrations"  # WidowX start: nearest to a typical first hand pose, or "home"
    fit_samples: int = 100  # training frames pi_r's plans are checked against (training_fit)
    n_calibration: int = 10  # calibration seeds for the best fixed view
    coverage_views: str = "library"  # fixed views of the coverage analysis: "library" or "ring"
    coverage_points: str = "object"  # query points coverage counts: "object" or "all"
    coverage_max_views: int | None = None  # subsample the library views for the coverage analysis
    # Evaluation variants (ablations of a trained folder; each has its own eval_<name>/ and
    # variants/<name>/ outputs, and may differ from the folder's other evaluations):
    n_action_steps: int | None = None  # H, steps executed per plan (None: the trained policy's, paper 12)
    oracle_tracking: bool = False  # the policy observes every query point at its true position, seen
    quick: bool = False  # the small version (set by --quick)

    def __post_init__(self):
        bad = [t for t in self.tasks if t not in TASK_NAMES]
        if bad:
            raise ValueError(f"--tasks: unknown task(s) {bad}; choose from {list(TASK_NAMES)}")
        if self.start_pose not in ("demonstrations", "home"):
            raise ValueError(f"start_pose must be 'demonstrations' or 'home', got {self.start_pose!r}")
        bad = [m for m in self.methods if m not in METHODS]
        if bad:
            raise ValueError(f"--methods: unknown method(s) {bad}; choose from {list(METHODS)}")
        if self.preset not in ("default", "small"):
            raise ValueError(f"--preset must be 'default' or 'small', got {self.preset!r}")
        if self.view_prediction_type not in ("epsilon", "sample"):
            raise ValueError(
                f"--view-prediction-type must be 'epsilon' or 'sample', got {self.view_prediction_type!r}"
            )
        for name in ("n_demos", "train_steps", "batch_size", "n_episodes", "episode_length", "n_calibration"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be at least 1, got {getattr(self, name)}")
        if self.n_action_steps is not None and self.n_action_steps < 1:
            raise ValueError(f"--n-action-steps must be at least 1, got {self.n_action_steps}")

    @property
    def eval_seeds(self) -> list[int]:
        return [EVAL_SEED_BASE + i for i in range(self.n_episodes)]

    @property
    def calibration_seeds(self) -> list[int]:
        return [CALIBRATION_SEED_BASE + i for i in range(self.n_calibration)]

    def resolved_device(self) -> str:
        if self.device != "auto":
            return self.device
        import torch

        return "cuda" if torch.cuda.is_available() else "cpu"

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @property
    def variant(self) -> str:
        """The evaluation variant's name ("" for the benchmark itself): ``H6``, ``oracle``, ``H6_oracle``."""
        parts = [f"H{self.n_action_steps}"] if self.n_action_steps is not None else []
        return "_".join(parts + (["oracle"] if self.oracle_tracking else []))


EVALUATION_VARIANT_FIELDS = ("n_action_steps", "oracle_tracking")


def eval_dir(task_dir: Path, config: BenchmarkConfig) -> Path:
    """Where a task's episode records go: ``eval/``, or ``eval_<variant>/`` for an evaluation variant."""
    return task_dir / (f"eval_{config.variant}" if config.variant else "eval")


def outputs_dir(out: Path, config: BenchmarkConfig) -> Path:
    """Where ``results.json`` and its tables and figures go: ``out``, or ``out/variants/<variant>``."""
    return out / "variants" / config.variant if config.variant else out


def quick_config(tasks: tuple[str, ...] = ("spray",)) -> BenchmarkConfig:
    """The ``--quick`` sizes: a few demos, a few training steps of a tiny model, one short episode."""
    return BenchmarkConfig(
        tasks=tasks,
        n_demos=2,
        preset="small",
        hidden_dim=32,
        num_heads=2,
        train_steps=2,
        batch_size=4,
        num_workers=0,
        device="cpu",
        n_episodes=1,
        episode_length=14,
        n_calibration=1,
        coverage_max_views=60,
        fit_samples=10,
        quick=True,
    )


# ---------------------------------------------------------------------------------------------- state
def _write_json(path: Path, data: Any) -> None:
    """Write atomically: a crash never leaves half a file behind."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, default=_json_default) + "\n")
    tmp.replace(path)


def _json_default(x: Any) -> Any:
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, Path):
        return str(x)
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


class TaskState:
    """``<out>/<task>/state.json``: which stages of a task are finished, with what they produced."""

    def __init__(self, task_dir: Path):
        self.path = task_dir / "state.json"
        self.data: dict = json.loads(self.path.read_text()) if self.path.exists() else {}

    def done(self, stage: str) -> bool:
        return stage in self.data

    def get(self, stage: str) -> dict:
        return self.data[stage]

    def mark(self, stage: str, info: dict) -> None:
        self.data[stage] = info
        _write_json(self.path, self.data)


def check_config(out: Path, config: BenchmarkConfig) -> None:
    """Refuse to mix two configurations in one results folder (resume needs the same arguments)."""
    path = out / "config.json"
    current = config.to_dict()
    defaults = BenchmarkConfig().to_dict()  # a setting added since the folder was made has its default
    if path.exists():
        saved = json.loads(path.read_text())
        # Evaluation sizes may grow on resume (more episodes, more tasks) and evaluation variants have
        # folders of their own; everything else must match.
        growable = {"n_episodes", "tasks", "methods", "device", "num_workers", *EVALUATION_VARIANT_FIELDS}
        # Folders made before pi_v's output was a setting, or while its default was "the policy's
        # prediction_type", trained pi_v with x0.
        if saved.get("view_prediction_type") is None:
            saved["view_prediction_type"] = "sample"
        saved = {**defaults, **saved}
        diff = [k for k in current if k not in growable and saved[k] != current[k]]
        if diff:
            details = ", ".join(f"{k}: saved {saved[k]!r}, now {current[k]!r}" for k in diff)
            raise ValueError(
                f"{path}: this results folder was made with other settings ({details}); "
                "rerun with the same arguments to resume, pass --fresh to start over, or choose another --out"
            )
    out.mkdir(parents=True, exist_ok=True)
    # config.json describes the folder (its training and main evaluation); a variant's settings are
    # in its own results.json.
    _write_json(path, {**current, **{k: defaults[k] for k in EVALUATION_VARIANT_FIELDS}})


# ---------------------------------------------------------------------------------------------- stages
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


def _last_step(train_dir: Path) -> int:
    step_file = train_dir / "checkpoints" / "last" / "training_state" / "training_step.json"
    return json.loads(step_file.read_text())["step"] if step_file.exists() else 0


def stage_train(task: str, task_dir: Path, dataset: Path, config: BenchmarkConfig, state: TaskState) -> Path:
    """Stage 3: ``lerobot-train``; an interrupted run resumes from its last checkpoint."""
    train_dir = task_dir / "train"
    model = train_dir / "checkpoints" / "last" / "pretrained_model"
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
        cmd = [
            console_script("lerobot-train"),
            "--policy.type=egoavflow",
            f"--policy.preset={config.preset}",
            f"--policy.device={config.resolved_device()}",
            "--policy.push_to_hub=false",
            f"--dataset.repo_id=egoavflow/sim_{task}",
            f"--dataset.root={dataset}",
            f"--output_dir={train_dir}",
            f"--steps={steps}",
            f"--save_freq={save_freq}",
            f"--batch_size={config.batch_size}",
            f"--num_workers={config.num_workers}",
            "--env_eval_freq=0",
            f"--log_freq={max(1, min(200, steps // 10))}",
            f"--seed={config.train_seed}",
            "--wandb.enable=false",
            # The public code's 500 warm-up steps are for runs of tens of thousands of steps; a short
            # run would spend most of it warming up.
            f"--policy.scheduler_warmup_steps={warmup_steps(steps)}",
        ]
        if config.hidden_dim is not None:
            cmd.append(f"--policy.hidden_dim={config.hidden_dim}")
        if config.num_heads is not None:
            cmd.append(f"--policy.num_heads={config.num_heads}")
        if config.relative_actions:
            cmd.append("--policy.relative_actions=true")
        cmd.append(f"--policy.view_prediction_type={config.view_prediction_type}")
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


# ---------------------------------------------------------------------------------------------- rollouts
class PolicyRunner:
    """One trained policy with LeRobot's processors, driving an :class:`EgoAVFlowEnv` episode by episode.

    The loop is ``lerobot-eval``'s rollout for one env (``preprocess_observation`` -> env processor ->
    policy preprocessor -> ``select_action`` -> postprocessors), in-process so that per-step infos and
    each replan's plan (``policy.last_plan``) can be logged.
    """

    def __init__(
        self,
        policy_dir: Path,
        env,
        device: str = "cpu",
        scene_mesh: bool = True,
        n_action_steps: int | None = None,
        oracle_tracking: bool = False,
    ):
        """``n_action_steps`` overrides the trained H; ``oracle_tracking`` replaces the policy's flow
        observation by perfect tracking (:meth:`EgoAVFlowEnv.perfect_flow_observation`)."""
        from lerobot.configs import PreTrainedConfig
        from lerobot.envs.factory import make_env_pre_post_processors
        from lerobot.policies.factory import make_pre_post_processors

        from lerobot_egoavflow.envs.configuration_egoavflow_env import EgoAVFlowEnvConfig
        from lerobot_egoavflow.policies.egoavflow import EgoAVFlowPolicy

        policy_cfg = PreTrainedConfig.from_pretrained(policy_dir)
        policy_cfg.device = device
        if n_action_steps is not None:
            if not 1 <= n_action_steps <= policy_cfg.horizon:
                raise ValueError(
                    f"{policy_dir}: n_action_steps must be in [1, horizon={policy_cfg.horizon}], "
                    f"got {n_action_steps}"
                )
            policy_cfg.n_action_steps = n_action_steps
        self.oracle_tracking = oracle_tracking
        self.policy = EgoAVFlowPolicy.from_pretrained(policy_dir, config=policy_cfg)
        self.policy.eval()
        self.preprocessor, self.postprocessor = make_pre_post_processors(
            policy_cfg,
            pretrained_path=str(policy_dir),
            preprocessor_overrides={"device_processor": {"device": device}},
        )
        env_cfg = EgoAVFlowEnvConfig(task=env.task, pixels=False, episode_length=env._max_episode_steps)
        self.env_preprocessor, self.env_postprocessor = make_env_pre_post_processors(env_cfg, policy_cfg)
        self.env = env
        if scene_mesh:
            # The true static scene as M^e (the sim knows it; a real deployment fuses depth instead).
            self.policy.set_scene_mesh(env.static_scene_mesh())

    def _batch(self, obs: dict) -> dict:
        from lerobot.envs.utils import preprocess_observation

        if self.oracle_tracking:
            obs = {**obs, "flow": self.env.perfect_flow_observation()}

        def add_batch_axis(x):
            return (
                {k: add_batch_axis(v) for k, v in x.items()} if isinstance(x, dict) else np.asarray(x)[None]
            )

        batch = preprocess_observation(add_batch_axis(obs))
        batch["task"] = [self.env.task_description]
        batch = self.env_preprocessor(batch)
        return self.preprocessor(batch)

    def run_episode(self, seed: int, method: str, fixed_view: int | None = None, on_step=None) -> dict:
        """One seeded episode; returns its record (see :func:`episode_record`).

        ``on_step(t, obs, info, plan, replanned)`` is called after reset (``t = 0``, ``info`` of the
        reset) and after every step.
        """
        import torch
        from lerobot.utils.constants import ACTION

        from lerobot_egoavflow.geometry.pose_vector import camera_pose9_from_transform
        from lerobot_egoavflow.sim.scene import T_MARKER_WORLD

        env, policy = self.env, self.policy
        if method not in METHODS:
            raise ValueError(f"unknown method {method!r}; choose from {list(METHODS)}")
        if method == "fixed" and fixed_view is None:
            raise ValueError("method 'fixed' needs fixed_view (a library view index)")
        policy.config.view_sampling = METHOD_VIEW_SAMPLING[method]
        options, fixed_cam9 = {}, None
        if method == "fixed":
            options = {"z1_qpos": env.library.q_z1[fixed_view]}
            fixed_cam9 = camera_pose9_from_transform(T_MARKER_WORLD @ env.library.T_world_cam[fixed_view])
        torch.manual_seed(seed)
        policy.reset()
        t0 = time.perf_counter()
        obs, info = env.reset(seed=seed, options=options)
        if on_step is not None:
            on_step(0, obs, info, None, False)
        steps: list[dict] = []
        replans: list[dict] = []
        plan, chunk_start = None, 0
        for t in range(env._max_episode_steps):
            with torch.inference_mode():
                action = policy.select_action(self._batch(obs))
            replanned = policy.last_plan is not plan
            if replanned:
                plan, chunk_start = policy.last_plan, t
                replans.append(plan_record(plan, t))
            action = self.env_postprocessor({ACTION: self.postprocessor(action)})[ACTION]
            a = action[0].detach().cpu().numpy().astype(np.float64)
            if fixed_cam9 is not None:
                a[10:19] = fixed_cam9
            obs, _, terminated, truncated, info = env.step(a)
            steps.append(step_record(env, info, plan, t - chunk_start))
            replans[-1].setdefault("_steps", []).append(steps[-1])
            if on_step is not None:
                on_step(t + 1, obs, info, plan, replanned)
            if terminated or truncated:
                break
        record = episode_record(
            env.task, method, seed, info, steps, replans, time.perf_counter() - t0, fixed_view
        )
        record["in_view_threshold"] = float(env.params.min_visible_fraction)
        record["n_action_steps"] = int(policy.config.n_action_steps)
        record["oracle_tracking"] = self.oracle_tracking
        # Another thread count changes torch's summation order and so the sampled plans in detail.
        record["torch_threads"] = torch.get_num_threads()
        return record


def plan_record(plan, t: int) -> dict:
    """What a replan decided: for SVDD, the chosen trajectory's reward terms and the candidates' rewards."""
    rec: dict[str, Any] = {"t": t, "view_sampling": plan.view_sampling}
    if plan.candidate_rewards is not None:
        rewards = plan.candidate_rewards[:, 0].double().numpy()  # (K, M)
        rec["reward"] = float(plan.reward[0]) if plan.reward is not None else None
        rec["terms"] = {k: float(v[0]) for k, v in plan.reward_terms.items()}
        rec["final_candidate_rewards"] = np.round(rewards[-1], 4).tolist()
        rec["candidate_reward_max"] = np.round(rewards.max(axis=1), 4).tolist()  # per denoising step
        rec["candidate_reward_min"] = np.round(rewards.min(axis=1), 4).tolist()
    return rec


def step_record(env, info: dict, plan, j: int) -> dict:
    """Per step: visibility, IK flags, and the error of the plan's predicted flow at this step."""
    from lerobot_egoavflow.geometry.se3 import transform_points
    from lerobot_egoavflow.sim.egoavflow_env import SIGHT_CATEGORIES
    from lerobot_egoavflow.sim.scene import T_MARKER_WORLD

    rec = {
        "visible_fraction": float(info["visible_fraction"]),
        # The object's query points per SIGHT_CATEGORIES entry: visible, outside the image, or hidden
        # by the WidowX, the Z1, the static scene or the object itself.
        "sight": np.bincount(env.object_sight(), minlength=len(SIGHT_CATEGORIES)).tolist(),
        "r_vis": float(info["r_vis"]),
        "camera_unreachable": bool(info["camera_unreachable"]),
        "gripper_unreachable": bool(info["gripper_unreachable"]),
        "camera_ik_error": float(info["camera_ik_error"]),
    }
    if plan is not None and j < plan.future_flow.shape[1]:
        true_m = transform_points(T_MARKER_WORLD, env.task_spec.points_world(env.object_pose_world()))
        predicted = plan.future_flow[0, j, :, :3].double().numpy()
        rec["flow_error_m"] = float(np.linalg.norm(predicted - true_m, axis=-1).mean())
    return rec


def episode_record(task, method, seed, info, steps, replans, wall_s, fixed_view) -> dict:
    """The JSON line of one episode (``eval/<method>.jsonl``)."""
    from lerobot_egoavflow.sim.egoavflow_env import SIGHT_CATEGORIES

    for rp in replans:
        chunk = rp.pop("_steps", [])
        rp["executed_steps"] = len(chunk)
        rp["realised_r_vis"] = float(np.mean([s["r_vis"] for s in chunk])) if chunk else None
        rp["realised_visible_fraction"] = (
            float(np.mean([s["visible_fraction"] for s in chunk])) if chunk else None
        )
        errors = [s["flow_error_m"] for s in chunk if "flow_error_m" in s]
        rp["flow_error_m"] = float(np.mean(errors)) if errors else None
    n = max(len(steps), 1)
    sight = np.sum([s["sight"] for s in steps], axis=0) if steps else np.zeros(len(SIGHT_CATEGORIES))
    return {
        "task": task,
        "method": method,
        "seed": seed,
        "fixed_view": fixed_view,
        "success": bool(info["is_success"]),
        "success_in_image": bool(info["is_success_in_image"]),  # the paper's wording, occlusion ignored
        "task_achieved": bool(info["task_achieved"]),  # placed, whatever the visibility
        "failure": str(info["failure"]),
        "steps": len(steps),
        "r_vis_mean": float(info["r_vis_mean"]),
        "min_visible_fraction": float(info["min_visible_fraction"]),
        "visible_fraction": [round(s["visible_fraction"], 3) for s in steps],
        "camera_unreachable_share": sum(s["camera_unreachable"] for s in steps) / n,
        "gripper_unreachable_share": sum(s["gripper_unreachable"] for s in steps) / n,
        "camera_ik_error_mean": float(np.mean([s["camera_ik_error"] for s in steps])) if steps else 0.0,
        "sight_counts": {c: int(k) for c, k in zip(SIGHT_CATEGORIES, sight, strict=True)},
        "replans": replans,
        "wall_s": wall_s,
    }


def read_records(path: Path) -> list[dict]:
    """The finished episodes in a ``.jsonl`` (a line cut by a crash is dropped, and redone)."""
    if not path.exists():
        return []
    records = []
    for line in path.read_text().splitlines():
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return records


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


def training_fit(runner: PolicyRunner, dataset_root: Path, repo_id: str, max_samples: int = 100) -> dict:
    """How closely pi_r's sampled gripper plans and f's flow reproduce their own training demonstrations.

    Evidence for the failure breakdown: a policy that cannot replay its training data will not grasp.
    On up to ``max_samples`` evenly spaced training frames, one seeded plan each (``predict_action_chunk``
    with the prior view sampler; pi_v's part is not scored) against the demonstrated chunk:
    mean position error over the chunk and at its first step, and at the first closing step of chunks
    that start open (the grasp moment, against the env's 2 cm grasp tolerance). Baselines: the
    dataset's mean position (an unconditioned model) and holding the current pose.

    f's predicted future flow (conditioned on pi_r's plan, as at test time) is scored the same way:
    mean distance to the recorded future query points the tracker saw, against holding the current
    points still.
    """
    import torch
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_egoavflow.features import ACTION, FLOW, FLOW_INDICATOR, STATE

    policy, cfg = runner.policy, runner.policy.config
    meta = LeRobotDataset(repo_id, root=dataset_root).meta
    dataset = LeRobotDataset(repo_id, root=dataset_root, delta_timestamps=resolve_delta_timestamps(cfg, meta))
    indices = np.unique(np.linspace(0, len(dataset) - 1, min(max_samples, len(dataset))).astype(int))
    view_sampling, cfg.view_sampling = cfg.view_sampling, "prior"
    chunk, first, grasp, mean_base, hold_base, flow_err, flow_hold = [], [], [], [], [], [], []
    h = cfg.n_obs_steps
    mean_position = np.asarray(meta.stats[ACTION]["mean"], dtype=np.float64)[:3]
    try:
        for i in indices:
            item = dataset[int(i)]
            batch = {k: v[None] for k, v in item.items() if isinstance(v, torch.Tensor)}
            batch["task"] = [item["task"]]
            policy.reset()
            with torch.no_grad():
                policy.predict_action_chunk(runner.preprocessor(batch), torch.Generator().manual_seed(int(i)))
            plan_t3 = policy.last_plan.actions[0, :, :3].double().cpu().numpy()
            truth = item[ACTION].double().numpy()
            err_t = np.linalg.norm(plan_t3 - truth[:, :3], axis=1)
            chunk.append(err_t.mean())
            first.append(err_t[0])
            mean_base.append(np.linalg.norm(truth[:, :3] - mean_position, axis=1).mean())
            current = item[STATE][h - 1, :3].double().numpy()  # window: t-h+1 .. t+T
            hold_base.append(np.linalg.norm(truth[:, :3] - current, axis=1).mean())
            closing = np.flatnonzero(truth[:, 9] > 0.5)
            if truth[0, 9] < 0.5 and len(closing):
                grasp.append(err_t[closing[0]])
            future = getattr(policy.last_plan, "future_flow", None)
            if future is not None:
                flow_tn4 = item[FLOW].double().numpy()
                n_future = min(future.shape[1], len(flow_tn4) - h)
                truth_tn4 = flow_tn4[h : h + n_future]
                seen_tn = truth_tn4[..., FLOW_INDICATOR] > 0.5
                if f"{FLOW}_is_pad" in item:
                    seen_tn &= ~item[f"{FLOW}_is_pad"][h : h + n_future].numpy()[:, None]
                if seen_tn.any():
                    truth_tn3 = truth_tn4[..., :3]
                    predicted_tn3 = future[0, :n_future, :, :3].double().cpu().numpy()
                    flow_err.append(np.linalg.norm(predicted_tn3 - truth_tn3, axis=-1)[seen_tn].mean())
                    held_tn3 = np.broadcast_to(flow_tn4[h - 1, :, :3], truth_tn3.shape)  # points held still
                    flow_hold.append(np.linalg.norm(held_tn3 - truth_tn3, axis=-1)[seen_tn].mean())
    finally:
        cfg.view_sampling = view_sampling
        policy.reset()
    return {
        "samples": len(indices),
        "chunk_error_m": float(np.mean(chunk)),
        "first_step_error_m": float(np.mean(first)),
        "grasp_moments": len(grasp),
        "grasp_error_median_m": float(np.median(grasp)) if grasp else None,
        "grasp_within_2cm": float(np.mean(np.asarray(grasp) < 0.02)) if grasp else None,
        "mean_position_baseline_m": float(np.mean(mean_base)),
        "hold_pose_baseline_m": float(np.mean(hold_base)),
        "flow_error_m": float(np.mean(flow_err)) if flow_err else None,
        "flow_hold_baseline_m": float(np.mean(flow_hold)) if flow_hold else None,
    }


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
    runner: PolicyRunner, task_dir: Path, method: str, config: BenchmarkConfig, fixed_view: int
) -> list[dict]:
    """Stage 4 for one method: the seeded episodes not yet in ``eval/<method>.jsonl`` (or the
    variant's ``eval_<variant>/``)."""
    from tqdm import tqdm

    path = eval_dir(task_dir, config) / f"{method}.jsonl"
    path.parent.mkdir(exist_ok=True)
    stored = read_records(path)
    _rewrite_jsonl(path, stored)  # drops a line torn by a crash; episodes of other seeds are kept
    records = [r for r in stored if r["seed"] in config.eval_seeds]
    done = {r["seed"] for r in records}
    todo = [s for s in config.eval_seeds if s not in done]
    for seed in tqdm(todo, desc=f"{runner.env.task} {METHOD_LABELS[method]}", leave=False):
        rec = runner.run_episode(seed, method, fixed_view if method == "fixed" else None)
        with path.open("a") as f:
            f.write(json.dumps(rec, default=_json_default) + "\n")
        records.append(rec)
    return sorted(records, key=lambda r: r["seed"])


def _rewrite_jsonl(path: Path, records: list[dict]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("".join(json.dumps(r, default=_json_default) + "\n" for r in records))
    tmp.replace(path)


# ---------------------------------------------------------------------------------------------- statistics
def mean_and_se(values: list[float]) -> tuple[float, float]:
    """Mean and its standard error (sample std / sqrt(n); 0 for a single value)."""
    x = np.asarray(values, dtype=np.float64)
    if len(x) == 0:
        return float("nan"), float("nan")
    se = float(x.std(ddof=1) / math.sqrt(len(x))) if len(x) > 1 else 0.0
    return float(x.mean()), se


def summarize_method(records: list[dict]) -> dict:
    """Success count, mean R_vis +- SE, failure counts and the replans' diagnostics of one method."""
    r_vis, r_vis_se = mean_and_se([r["r_vis_mean"] for r in records])
    failures = {c: sum(r["failure"] == c for r in records) for c in FAILURE_CATEGORIES}
    replans = [rp for r in records for rp in r["replans"]]
    svdd = [rp for rp in replans if "terms" in rp]

    def mean_of(values):
        values = [v for v in values if v is not None]
        return float(np.mean(values)) if values else None

    n = len(records)
    successes = sum(r["success"] for r in records)
    # Placed with the object's points inside the image at every step, occlusion ignored (None for
    # records written before this was logged).
    in_image = (
        sum(r["success_in_image"] for r in records)
        if records and all("success_in_image" in r for r in records)
        else None
    )
    out = {
        "episodes": n,
        "successes": successes,
        "success_rate": successes / n if n else None,
        "success_ci95": wilson_interval(successes, n),
        "successes_in_image": in_image,
        "success_in_image_ci95": None if in_image is None else wilson_interval(in_image, n),
        "r_vis_mean": r_vis,
        "r_vis_se": r_vis_se,
        "min_visible_fraction_mean": mean_of([r["min_visible_fraction"] for r in records]),
        # The manipulation alone (object placed, visibility aside) and the share of steps that kept
        # the object in view: how far each method got towards a success.
        "task_achieved": sum(bool(r.get("task_achieved", False)) for r in records),
        "steps_in_view_share": mean_of(
            [
                np.mean(np.asarray(r["visible_fraction"]) >= r["in_view_threshold"])
                for r in records
                if r["visible_fraction"]
            ]
        ),
        "failures": failures,
        "camera_unreachable_share": mean_of([r["camera_unreachable_share"] for r in records]),
        "sight_shares": sight_shares(records),
        "replans": len(replans),
        "realised_r_vis_per_replan": mean_of([rp["realised_r_vis"] for rp in replans]),
        "flow_error_m": mean_of([rp["flow_error_m"] for rp in replans]),
        "seeds": [r["seed"] for r in records],
        # The evaluation's torch thread counts (records written before they were logged: none).
        "torch_threads": sorted({r["torch_threads"] for r in records if "torch_threads" in r}),
        "wall_s": float(sum(r["wall_s"] for r in records)),
    }
    if svdd:
        out["svdd"] = {
            "predicted_r_vis": mean_of([rp["terms"].get("vis") for rp in svdd]),
            "reward": mean_of([rp["reward"] for rp in svdd]),
            # How different the M candidates were: the largest max - min over the denoising steps.
            "candidate_reward_spread": mean_of(
                [max(np.subtract(rp["candidate_reward_max"], rp["candidate_reward_min"])) for rp in svdd]
            ),
            "replans_with_predicted_full_visibility": float(
                np.mean([rp["terms"].get("vis", 0) >= 0.999 for rp in svdd])
            ),
        }
    return out


def sight_shares(records: list[dict]) -> dict[str, float] | None:
    """Share of the object's point-steps per sight category (visible, outside the image, hidden by
    the WidowX, the Z1, the scene, the object itself), pooled over episodes; None for records written
    before it was logged."""
    if not records or not all("sight_counts" in r for r in records):
        return None
    totals = {c: sum(r["sight_counts"].get(c, 0) for r in records) for c in records[0]["sight_counts"]}
    n = sum(totals.values())
    return {c: (k / n if n else 0.0) for c, k in totals.items()}


def success_ratio(successes: dict[str, int], method: str = "egoavflow") -> float | None:
    """``method``'s successes over the best other method's (Table I's ratio); None when undefined."""
    if method not in successes:
        return None
    others = [v for k, v in successes.items() if k != method]
    if not others:
        return None
    best_other = max(others)
    if best_other == 0:
        return None if successes[method] == 0 else float("inf")
    return successes[method] / best_other


def paired_comparisons(records: dict[str, list[dict]], method: str = "egoavflow") -> dict[str, dict]:
    """``method`` against every other method on the same seeded episodes (McNemar's exact test on
    each outcome, Wilcoxon on the per-episode R_vis; :mod:`.paired_comparison`)."""
    if method not in records:
        return {}
    return {m: compare_methods(records[method], r) for m, r in records.items() if m != method}


def variant_against_main(task_dir: Path, records: dict[str, list[dict]]) -> dict[str, dict]:
    """Each method's variant episodes against the same method's episodes in ``task_dir/eval`` (the
    folder's own evaluation, same policy and seeds), where those exist."""
    out = {}
    for m, r in records.items():
        main = read_records(task_dir / "eval" / f"{m}.jsonl")
        if main:
            out[m] = compare_methods(r, main)
    return out


def aggregate(tasks: dict[str, dict], methods: tuple[str, ...]) -> dict:
    """Totals over tasks per method (episodes, successes, failures, R_vis pooled over episodes)."""
    overall = {}
    for m in methods:
        per = [tasks[t]["methods"][m] for t in tasks if m in tasks[t]["methods"]]
        n = sum(p["episodes"] for p in per)
        overall[m] = {
            "episodes": n,
            "successes": sum(p["successes"] for p in per),
            "success_rate": (sum(p["successes"] for p in per) / n) if n else None,
            "successes_in_image": (
                None
                if any(p.get("successes_in_image") is None for p in per)
                else sum(p["successes_in_image"] for p in per)
            ),
            "failures": {c: sum(p["failures"][c] for p in per) for c in FAILURE_CATEGORIES},
            "r_vis_mean_of_tasks": float(np.mean([p["r_vis_mean"] for p in per])) if per else None,
        }
    return overall


# ---------------------------------------------------------------------------------------------- outputs
def _fmt_ratio(ratio: float | None) -> str:
    if ratio is None:
        return "n/a"
    return "×∞" if math.isinf(ratio) else f"×{ratio:.1f}"


def markdown_tables(results: dict) -> str:
    """Table I (success), R_vis, failures, coverage and the SVDD candidates, as Markdown."""
    tasks = list(results["tasks"])
    methods = results["config"]["methods"]
    head = "| Method | " + " | ".join(TASK_LABELS[t] for t in tasks) + " |\n"
    rule = "|---|" + "---|" * len(tasks) + "\n"
    lines = ["### Success (Table I)\n", head, rule]
    for m in [m for m in ("hvi", "fixed", "egoavflow") if m in methods]:
        cells = []
        for t in tasks:
            s = results["tasks"][t]["methods"][m]
            cell = f"{s['successes']}/{s['episodes']}"
            cells.append(f"**{cell}**" if m == "egoavflow" else cell)
        label = f"**{METHOD_LABELS[m]}**" if m == "egoavflow" else METHOD_LABELS[m]
        lines.append(f"| {label} | " + " | ".join(cells) + " |\n")
    if "egoavflow" in methods and len(methods) > 1:
        ratios = [_fmt_ratio(results["tasks"][t]["ratio_to_second_best"]) for t in tasks]
        lines.append("| ratio to second best | " + " | ".join(f"({r})" for r in ratios) + " |\n")
    lines += [
        "\n### Success with the object inside the image (the paper's wording, occlusion ignored)\n",
        head,
        rule,
    ]
    for m in [m for m in ("hvi", "fixed", "egoavflow") if m in methods]:
        cells = []
        for t in tasks:
            s = results["tasks"][t]["methods"][m]
            n = s.get("successes_in_image")
            cells.append("n/a" if n is None else f"{n}/{s['episodes']}")
        lines.append(f"| {METHOD_LABELS[m]} | " + " | ".join(cells) + " |\n")
    if "egoavflow" in methods and len(methods) > 1:
        ratios = [_fmt_ratio(results["tasks"][t].get("ratio_to_second_best_in_image")) for t in tasks]
        lines.append("| ratio to second best | " + " | ".join(f"({r})" for r in ratios) + " |\n")
    lines += [
        "\n### Object placed, visibility aside (and the share of steps with the object in view)\n",
        head,
        rule,
    ]
    for m in methods:
        cells = []
        for t in tasks:
            s = results["tasks"][t]["methods"][m]
            share = s.get("steps_in_view_share")
            cells.append(
                f"{s.get('task_achieved', 0)}/{s['episodes']} ({'n/a' if share is None else f'{share:.0%}'})"
            )
        lines.append(f"| {METHOD_LABELS[m]} | " + " | ".join(cells) + " |\n")
    lines += ["\n### Mean R_vis per episode (± 1 standard error)\n", head, rule]
    for m in methods:
        per_task = [results["tasks"][t]["methods"][m] for t in tasks]
        cells = [f"{s['r_vis_mean']:.3f} ± {s['r_vis_se']:.3f}" for s in per_task]
        lines.append(f"| {METHOD_LABELS[m]} | " + " | ".join(cells) + " |\n")
    lines += paired_table(results)
    lines += [
        "\n### Failure breakdown (all tasks; section V-D)\n",
        "| Method | episodes | success | "
        + " | ".join(FAILURE_LABELS[c] for c in FAILURE_CATEGORIES)
        + " |\n",
        "|---|---|---|" + "---|" * len(FAILURE_CATEGORIES) + "\n",
    ]
    for m in methods:
        o = results["overall"][m]
        lines.append(
            f"| {METHOD_LABELS[m]} | {o['episodes']} | {o['successes']} | "
            + " | ".join(str(o["failures"][c]) for c in FAILURE_CATEGORIES)
            + " |\n"
        )
    lines += [
        "\n### Coverage of fixed views (section V-A)\n",
        "| Task | views | best fixed view C_v | per-step best view C | views visible throughout | "
        "best view changes |\n",
        "|---|---|---|---|---|---|\n",
    ]
    for t in tasks:
        c = results["tasks"][t]["coverage"]
        lines.append(
            f"| {TASK_LABELS[t]} | {c['n_views']} ({c['views']}) | {c['best_fixed_view_coverage']:.2f} | "
            f"{c['per_step_best_coverage']:.2f} | {c['views_full_throughout']} | "
            f"{c['per_step_best_view_changes']} |\n"
        )
    lines += sight_table(results)
    if "egoavflow" in methods:
        lines += [
            "\n### Logged SVDD candidates and plans\n",
            "| Task | replans | predicted R_vis of the chosen plan | realised R_vis | "
            "candidate reward spread | flow error (m) EgoAVFlow / HVI | "
            "camera IK unreachable EgoAVFlow / HVI |\n",
            "|---|---|---|---|---|---|---|\n",
        ]
        for t in tasks:
            ms = results["tasks"][t]["methods"]
            e = ms["egoavflow"]
            h = ms.get("hvi", {})
            sv = e.get("svdd", {})
            lines.append(
                f"| {TASK_LABELS[t]} | {e['replans']} | {_f(sv.get('predicted_r_vis'))} | "
                f"{_f(e['realised_r_vis_per_replan'])} | {_f(sv.get('candidate_reward_spread'))} | "
                f"{_f(e['flow_error_m'])} / {_f(h.get('flow_error_m'))} | "
                f"{_f(e['camera_unreachable_share'])} / {_f(h.get('camera_unreachable_share'))} |\n"
            )
    lines += [
        "\n### pi_r and f on their own training demonstrations (metres; the env grasps within 2 cm)\n",
        "| Task | samples | chunk error | first step | grasp moment (median) | grasps within 2 cm | "
        "baseline: mean position | baseline: hold the pose | f's future flow | baseline: points held |\n",
        "|---|---|---|---|---|---|---|---|---|---|\n",
    ]
    for t in tasks:
        f = results["tasks"][t].get("fit")
        if f:
            lines.append(
                f"| {TASK_LABELS[t]} | {f['samples']} | {_f(f['chunk_error_m'])} | "
                f"{_f(f['first_step_error_m'])} | "
                f"{_f(f['grasp_error_median_m'])} | {_f(f['grasp_within_2cm'])} | "
                f"{_f(f['mean_position_baseline_m'])} | {_f(f['hold_pose_baseline_m'])} | "
                f"{_f(f.get('flow_error_m'))} | {_f(f.get('flow_hold_baseline_m'))} |\n"
            )
    return "".join(lines)


def _pct_interval(ci: list | tuple | None) -> str:
    return "n/a" if ci is None else f"{100 * ci[0]:.0f}-{100 * ci[1]:.0f} %"


def _p(p: float | None) -> str:
    return "n/a" if p is None else f"{p:.3f}" if p >= 0.001 else "<0.001"


def _discordant(c: dict | None) -> str:
    return "n/a" if c is None else f"{c['a_only']} / {c['b_only']} (p {_p(c['p_value'])})"


def _paired_rows(rows: list[tuple[str, str, dict]]) -> list[str]:
    """One Markdown row per (task, what is compared against, :func:`compare_methods`'s result)."""
    lines = [
        "| Task | against | pairs | success | success in the image | placed | grasp failure "
        "| R_vis difference |\n",
        "|---|---|---|---|---|---|---|---|\n",
    ]
    for task, against, c in rows:
        d = c["r_vis"]
        diff = "n/a" if d["mean"] is None else f"{d['mean']:+.3f} ± {d['se']:.3f} (p {_p(d['p_value'])})"
        cells = [_discordant(c.get(k)) for k in ("success", "success_in_image", "placed", "grasp_failure")]
        lines.append(f"| {task} | {against} | {c['pairs']} | " + " | ".join(cells) + f" | {diff} |\n")
    return lines


def paired_table(results: dict) -> list[str]:
    """EgoAVFlow against each other method on the same seeds, per task and pooled over tasks (and a
    variant against the folder's own evaluation); then every method's success rates with 95 %
    Wilson intervals."""
    per_task = [(TASK_LABELS[t], results["tasks"][t].get("paired") or {}) for t in results["tasks"]]
    if len(results["tasks"]) > 1:
        per_task.append(("All tasks", results.get("paired_overall") or {}))
    rows = [(task, METHOD_LABELS[m], c) for task, paired in per_task for m, c in paired.items()]
    lines = []
    if rows:
        lines += [
            "\n### EgoAVFlow against each method on the same seeds (paired, two-sided)\n",
            "Per outcome, the seeds on which only EgoAVFlow / only the other method had it (McNemar's "
            "exact test on those seeds), and the mean over seeds of EgoAVFlow's R_vis minus the other's "
            "(± 1 SE; Wilcoxon signed-rank).\n\n",
            *_paired_rows(rows),
        ]
    main = [
        (TASK_LABELS[t], f"{METHOD_LABELS[m]}, own evaluation", c)
        for t in results["tasks"]
        for m, c in (results["tasks"][t].get("paired_with_main") or {}).items()
    ]
    if main:
        lines += [
            f"\n### Variant `{results.get('variant')}` against the folder's own evaluation (same policy, "
            "same seeds, paired)\n",
            "Per outcome, the seeds on which only the variant / only the folder's evaluation had it, "
            "and the variant's R_vis minus the evaluation's.\n\n",
            *_paired_rows(main),
        ]
    if not lines:
        return []
    head = "| Method | " + " | ".join(TASK_LABELS[t] for t in results["tasks"]) + " |\n"
    lines += [
        "\n### Success rates with 95 % Wilson intervals (strict; in the image)\n",
        head,
        "|---|" + "---|" * len(results["tasks"]) + "\n",
    ]
    for m in results["config"]["methods"]:
        cells = [
            f"{_pct_interval(s.get('success_ci95'))}; {_pct_interval(s.get('success_in_image_ci95'))}"
            for s in (results["tasks"][t]["methods"][m] for t in results["tasks"])
        ]
        lines.append(f"| {METHOD_LABELS[m]} | " + " | ".join(cells) + " |\n")
    return lines


SIGHT_LABELS = {
    "visible": "visible",
    "outside_image": "outside the image",
    "widowx": "behind the WidowX",
    "z1": "behind the Z1",
    "scene": "behind the scene (shelf, table, fixtures)",
    "object": "behind the object itself",
}


def sight_table(results: dict) -> list[str]:
    """Where the object's query points were over every step of every episode: what an out-of-view
    failure comes from."""
    rows = [
        (t, m, results["tasks"][t]["methods"][m].get("sight_shares"))
        for t in results["tasks"]
        for m in results["config"]["methods"]
    ]
    logged = [r for r in rows if r[2]]
    if not logged:
        return []
    categories = list(logged[0][2])
    lines = [
        "\n### Where the object's query points were (share of point-steps over all episodes)\n",
        "| Task | Method | " + " | ".join(SIGHT_LABELS.get(c, c) for c in categories) + " |\n",
        "|---|---|" + "---|" * len(categories) + "\n",
    ]
    for t, m, shares in rows:
        cells = [f"{shares[c]:.0%}" for c in categories] if shares else ["n/a"] * len(categories)
        lines.append(f"| {TASK_LABELS[t]} | {METHOD_LABELS[m]} | " + " | ".join(cells) + " |\n")
    return lines


def timing_table(results: dict) -> str:
    """Wall time of each stage per task (this run's, summed over resumes where a stage was redone)."""
    methods = results["config"]["methods"]
    lines = [
        "\n### Wall time per stage (minutes)\n",
        "| Task | demos | conversion | training | "
        + " | ".join(f"eval {METHOD_LABELS[m]}" for m in methods)
        + " |\n",
        "|---|---|---|---|" + "---|" * len(methods) + "\n",
    ]
    for t, task in results["tasks"].items():
        stages = task["stages"]
        cells = [_minutes(stages.get(k, {}).get("wall_s")) for k in ("demos", "dataset", "train")]
        cells += [_minutes(task["methods"][m].get("wall_s")) for m in methods]
        lines.append(f"| {TASK_LABELS[t]} | " + " | ".join(cells) + " |\n")
    return "".join(lines)


def _minutes(seconds: float | None) -> str:
    return "n/a" if seconds is None else f"{seconds / 60:.1f}"


def _f(x: float | None) -> str:
    return "n/a" if x is None else f"{x:.3f}"


def plot_r_vis(results: dict, path: Path) -> None:
    """The reward figure: mean R_vis per task and method, error bars 1 standard error."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks, methods = list(results["tasks"]), results["config"]["methods"]
    colours = {"egoavflow": "#FBD35A", "hvi": "#7F9FC0", "fixed": "#9A9A9A"}
    width = 0.8 / len(methods)
    fig, ax = plt.subplots(figsize=(1.8 + 1.6 * len(tasks), 3.4), constrained_layout=True)
    for i, m in enumerate(methods):
        mean = [results["tasks"][t]["methods"][m]["r_vis_mean"] for t in tasks]
        se = [results["tasks"][t]["methods"][m]["r_vis_se"] for t in tasks]
        x = np.arange(len(tasks)) + (i - (len(methods) - 1) / 2) * width
        ax.bar(
            x,
            mean,
            width,
            yerr=se,
            capsize=3,
            color=colours[m],
            edgecolor="k",
            lw=0.5,
            label=METHOD_LABELS[m],
        )
    ax.set_xticks(np.arange(len(tasks)))
    ax.set_xticklabels([TASK_LABELS[t] for t in tasks])
    # R_vis is at most 1: the band above it holds the legend in one row, clear of every bar.
    ax.set_ylim(0, 1.15)
    ax.set_yticks(np.linspace(0, 1, 6))
    ax.set_ylabel("mean R_vis per episode")
    n = results["config"]["n_episodes"]
    ax.set_title(f"Visibility reward ({n} episodes per task and method; error bars: 1 SE)", fontsize=9)
    ax.legend(fontsize=8, loc="upper center", ncols=len(methods), frameon=False)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_failures(results: dict, path: Path) -> None:
    """Section V-D's figure: per failure category, each method's share of those failures (with counts)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    methods = results["config"]["methods"]
    colours = {"egoavflow": "#FBD35A", "hvi": "#7F9FC0", "fixed": "#9A9A9A"}
    fig, ax = plt.subplots(figsize=(6.5, 3.2), constrained_layout=True)
    y = np.arange(len(FAILURE_CATEGORIES))
    left = np.zeros(len(FAILURE_CATEGORIES))
    totals = np.array(
        [sum(results["overall"][m]["failures"][c] for m in methods) for c in FAILURE_CATEGORIES]
    )
    for m in methods:
        counts = np.array([results["overall"][m]["failures"][c] for c in FAILURE_CATEGORIES], dtype=float)
        share = np.divide(counts, totals, out=np.zeros_like(counts), where=totals > 0)
        ax.barh(y, share, left=left, color=colours[m], edgecolor="k", lw=0.5, label=METHOD_LABELS[m])
        for yi, (s, c, lft) in enumerate(zip(share, counts, left, strict=True)):
            if c > 0:
                ax.text(lft + s / 2, yi, str(int(c)), ha="center", va="center", fontsize=8)
        left += share
    ax.set_yticks(y)
    ax.set_yticklabels(
        [f"{FAILURE_LABELS[c]} ({int(n)})" for c, n in zip(FAILURE_CATEGORIES, totals, strict=True)]
    )
    ax.invert_yaxis()
    ax.set_xlim(0, 1)
    ax.set_xlabel("share of the category's failures (numbers: episodes)")
    ax.set_title("Failure breakdown over all tasks (categories in chronological order)", fontsize=9)
    ax.legend(fontsize=8, loc="lower right")
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _threads_line(results: dict) -> str:
    """Which torch thread counts the evaluation ran with (they decide the sampled plans in detail)."""
    summaries = [s for task in results["tasks"].values() for s in task["methods"].values()]
    counts = sorted({n for s in summaries for n in s.get("torch_threads", [])})
    if not counts:
        return "Evaluation torch threads: not logged (records written before they were).\n\n"
    unlogged = sum(not s.get("torch_threads") for s in summaries)
    note = f" ({unlogged} task-method evaluations written before it was logged)" if unlogged else ""
    return f"Evaluation torch threads: {', '.join(map(str, counts))}{note}.\n\n"


def variant_line(config: dict) -> str:
    """What an evaluation variant changes, in words ("" for the benchmark itself)."""
    parts = []
    if config.get("n_action_steps") is not None:
        parts.append(f"H = {config['n_action_steps']} executed steps per plan, not the trained policy's own")
    if config.get("oracle_tracking"):
        parts.append(
            "perfect tracking: the policy's flow observation holds every query point at its true "
            "position, flagged seen (the env still scores what the camera sees)"
        )
    if not parts:
        return ""
    return "Evaluation variant of the trained policies: " + "; ".join(parts) + ".\n\n"


def write_outputs(out: Path, results: dict) -> None:
    """``results.json``, ``results.md``, ``r_vis.png`` and ``failures.png`` in ``out`` (the results
    folder, or a variant's ``variants/<name>``)."""
    out.mkdir(parents=True, exist_ok=True)
    plot_r_vis(results, out / "r_vis.png")
    plot_failures(results, out / "failures.png")
    cfg = results["config"]
    variant = results.get("variant")
    to_root = "../../" if variant else ""  # the task folders are in the results folder
    title = f"# EgoAVFlow simulation benchmark{' (--quick)' if cfg['quick'] else ''}"
    md = [
        title + (f", evaluation variant `{variant}`" if variant else "") + "\n\n",
        f"Regenerate: `{results['command']}`\n\n",
        variant_line(cfg),
        f"Episodes per task and method: {cfg['n_episodes']} (seeds {EVAL_SEED_BASE}.."
        f"{EVAL_SEED_BASE + cfg['n_episodes'] - 1}, the same for every method); policy `{cfg['preset']}` "
        f"preset, {cfg['train_steps']} training steps on {cfg['n_demos']} simulated human demonstrations "
        f"per task; this invocation took {results['wall_s'] / 60:.1f} min (a resumed or aggregating "
        "run counts only its own part; the stages' times are in the last table).\n\n",
        _threads_line(results),
        markdown_tables(results),
        timing_table(results),
        "\n![R_vis](r_vis.png)\n\n![failures](failures.png)\n\n",
        *[f"![coverage {t}]({to_root}{t}/coverage.png)\n\n" for t in results["tasks"]],
    ]
    (out / "results.md").write_text("".join(md))
    _write_json(out / "results.json", results)


# ---------------------------------------------------------------------------------------------- main
def run_benchmark(out: Path, config: BenchmarkConfig, command: str = "", progress: bool = True) -> dict:
    """Run (or resume) every stage of every task and write the outputs; returns ``results.json``'s content."""
    from lerobot_egoavflow.sim.egoavflow_env import EgoAVFlowEnv

    check_config(out, config)
    t_start = time.perf_counter()
    device = config.resolved_device()
    tasks: dict[str, dict] = {}
    all_records: dict[str, list[dict]] = {}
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
        # The coverage demonstration and the calibration run whole episodes of the env's default length.
        env = EgoAVFlowEnv(task, pixels=False)
        say(f"[{task}] 4/5 coverage of fixed views and the best fixed view")
        coverage_summary = stage_coverage(env, task_dir, config, state)
        fixed = stage_fixed_view(env, config, state)
        say(f"[{task}] 5/5 evaluation: {', '.join(METHOD_LABELS[m] for m in config.methods)}")
        start = stage_start_pose(task, dataset, config, state)
        env = EgoAVFlowEnv(task, pixels=False, episode_length=config.episode_length, wx_start_pose=start)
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
            records[m] = stage_eval(runner, task_dir, m, config, fixed["view"])
            method_results[m] = summarize_method(records[m])
            all_records.setdefault(m, []).extend(records[m])
        successes = {m: r["successes"] for m, r in method_results.items()}
        in_image = {m: r["successes_in_image"] for m, r in method_results.items()}
        tasks[task] = {
            "coverage": coverage_summary,
            "coverage_png": f"{task}/coverage.png",
            "coverage_npz": f"{task}/coverage.npz",
            "best_fixed_view": fixed,
            "stages": {k: v for k, v in state.data.items() if k not in ("fixed_view", "fit", "start_pose")},
            "start_pose": state.data.get("start_pose"),
            "fit": fit,
            "methods": method_results,
            "ratio_to_second_best": success_ratio(successes),
            "ratio_to_second_best_in_image": (None if None in in_image.values() else success_ratio(in_image)),
            "paired": paired_comparisons(records),
            # An evaluation variant against the folder's own evaluation of the same methods.
            "paired_with_main": variant_against_main(task_dir, records) if config.variant else None,
        }
    results = {
        "schema_version": SCHEMA_VERSION,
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
    p.add_argument("--methods", nargs="+", choices=METHODS, help=f"default: {' '.join(METHODS)}")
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
    return p


def config_from_args(args: argparse.Namespace) -> BenchmarkConfig:
    base = quick_config(tuple(args.tasks) if args.tasks else ("spray",)) if args.quick else BenchmarkConfig()
    overrides = {
        "tasks": tuple(args.tasks) if args.tasks else None,
        "methods": tuple(args.methods) if args.methods else None,
        "n_demos": args.demos,
        "preset": args.preset,
        "hidden_dim": args.hidden_dim,
        "num_heads": args.num_heads,
        "relative_actions": args.relative_actions,
        "view_prediction_type": args.view_prediction_type,
        "train_steps": args.steps,
        "batch_size": args.batch_size,
        "num_workers": args.num_workers,
        "device": args.device,
        "n_episodes": args.episodes,
        "episode_length": args.episode_length,
        "start_pose": args.start_pose,
        "n_calibration": args.calibration,
        "coverage_views": args.coverage_views,
        "coverage_points": args.coverage_points,
        "n_action_steps": args.n_action_steps,
        "oracle_tracking": args.oracle_tracking,
    }
    names = {f.name for f in fields(BenchmarkConfig)}
    return replace(base, **{k: v for k, v in overrides.items() if v is not None and k in names})


def evaluation_threads(threads: int | None) -> int:
    """``--threads``, else ``OMP_NUM_THREADS``, else 1 (the stages' subprocesses' setting)."""
    if threads is None:
        value = os.environ.get("OMP_NUM_THREADS", "1")
        if not value.strip().isdigit():
            raise ValueError(f"OMP_NUM_THREADS={value!r} is not a thread count; pass --threads")
        threads = int(value)
    if threads < 1:
        raise ValueError(f"--threads must be >= 1, got {threads}")
    return threads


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


__all__ = [
    "METHODS",
    "BenchmarkConfig",
    "PolicyRunner",
    "aggregate",
    "eval_dir",
    "main",
    "markdown_tables",
    "mean_and_se",
    "outputs_dir",
    "quick_config",
    "read_records",
    "run_benchmark",
    "success_ratio",
    "summarize_method",
]
