"""The in-process rollout: one trained policy with LeRobot's processors driving the simulated env episode
by episode (:class:`PolicyRunner`), the episode records it writes, and how closely the policy replays its
own training demonstrations (:func:`training_fit`)."""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from lerobot_egoavflow.experiments.benchmark.config import BASELINE_METHODS, METHOD_VIEW_SAMPLING, METHODS
from lerobot_egoavflow.experiments.benchmark.records import SCHEMA_VERSION, EpisodeRecord


def evaluation_policy_config(policy_dir: Path, device: str, n_action_steps: int | None = None):
    """A trained policy's saved config for evaluation on ``device``, with H (the steps executed from
    each plan) overridden when given: at most what one plan holds, the whole horizon for EgoAVFlow,
    the horizon past the observation window's last step for LeRobot's ``diffusion``."""
    from lerobot.configs import PreTrainedConfig

    cfg = PreTrainedConfig.from_pretrained(policy_dir)
    cfg.device = device
    if n_action_steps is not None:
        if cfg.type == "diffusion":
            longest, what = (
                cfg.horizon - cfg.n_obs_steps + 1,
                (f"horizon {cfg.horizon}, {cfg.n_obs_steps} observation steps"),
            )
        else:
            longest, what = cfg.horizon, f"horizon {cfg.horizon}"
        if not 1 <= n_action_steps <= longest:
            raise ValueError(
                f"{policy_dir}: n_action_steps must be in [1, {longest}] for this {cfg.type} policy "
                f"({what}), got {n_action_steps}"
            )
        cfg.n_action_steps = n_action_steps
    return cfg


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
        from lerobot.envs.factory import make_env_pre_post_processors
        from lerobot.policies.factory import make_pre_post_processors

        from lerobot_egoavflow.envs.configuration_egoavflow_env import EgoAVFlowEnvConfig
        from lerobot_egoavflow.policies.egoavflow import EgoAVFlowPolicy

        policy_cfg = evaluation_policy_config(policy_dir, device, n_action_steps)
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

        obs = {k: v for k, v in obs.items() if k != "pixels"}  # the image baseline's; pi_r reads none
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

    def run_episode(
        self, seed: int, method: str, fixed_view: int | None = None, on_step=None, robot_policy=None
    ) -> EpisodeRecord:
        """One seeded episode; returns its record (see :func:`episode_record`).

        ``on_step(t, obs, info, plan, replanned)`` is called after reset (``t = 0``, ``info`` of the
        reset) and after every step. A robot-policy baseline (``method`` in ``BASELINE_METHODS``) needs
        ``robot_policy``, an object with ``reset()`` and ``gripper_target(obs) -> (10,)``
        (:class:`~lerobot_egoavflow.experiments.benchmark.baselines.DiffusionRobotPolicy`): its target
        replaces pi_r's, the camera follows this policy's plan as for ``egoavflow``.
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
        if (method in BASELINE_METHODS) != (robot_policy is not None):
            raise ValueError(
                f"method {method!r}: a robot_policy is needed by, and only by, {list(BASELINE_METHODS)}"
            )
        policy.config.view_sampling = METHOD_VIEW_SAMPLING[method]
        options, fixed_cam9 = {}, None
        if method == "fixed":
            options = {"z1_qpos": env.library.q_z1[fixed_view]}
            fixed_cam9 = camera_pose9_from_transform(T_MARKER_WORLD @ env.library.T_world_cam[fixed_view])
        torch.manual_seed(seed)
        policy.reset()
        if robot_policy is not None:
            robot_policy.reset()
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
            if robot_policy is not None:
                a[:10] = robot_policy.gripper_target(obs)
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
    """The JSON line of one episode (``eval/<method>.jsonl``) but the policy's settings, which
    :meth:`PolicyRunner.run_episode` adds."""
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
    visible_points = [s["sight"][SIGHT_CATEGORIES.index("visible")] for s in steps]
    sight = np.sum([s["sight"] for s in steps], axis=0) if steps else np.zeros(len(SIGHT_CATEGORIES))
    return {
        "schema_version": SCHEMA_VERSION,
        "task": task,
        "method": method,
        "seed": seed,
        "fixed_view": fixed_view,
        "success": bool(info["is_success"]),
        "success_in_image": bool(info["is_success_in_image"]),  # the paper's wording, occlusion ignored
        "success_object_seen": object_seen_success(bool(info["task_achieved"]), visible_points),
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


def object_seen_success(task_achieved: bool, visible_points_per_step: list[int]) -> bool:
    """The paper's "the object remains visible throughout the episode" read literally: placed, and at
    every step at least one of the object's query points visible (inside the image and unoccluded),
    with no share of the points required (the strict criterion asks for ``min_visible_fraction``)."""
    return bool(task_achieved and all(k > 0 for k in visible_points_per_step))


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
