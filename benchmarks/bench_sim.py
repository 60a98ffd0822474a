"""Simulation benchmark: env speed, demo generation speed, scripted-oracle success per task.

    python benchmarks/bench_sim.py                 # speeds + oracle on 10 seeds per task
    python benchmarks/bench_sim.py --seeds 50      # the acceptance numbers (about 25 minutes on 2 cores)
    python benchmarks/bench_sim.py --no-oracle     # speeds only
    python benchmarks/bench_sim.py --no-speed --seeds 50 --tasks spray towel   # oracle on two tasks

Speeds are ratios against a baseline measured in the same run: the bare physics of one control
step (125 MuJoCo steps) for the env, real time at the recording rate for the demos.
"""

from __future__ import annotations

import argparse
import time

import mujoco
import numpy as np
import torch

from lerobot_egoavflow.geometry.pose_vector import camera_pose9_from_transform, gripper_pose10_from_transform
from lerobot_egoavflow.sim.egoavflow_env import T_TOOL_GRIPPER, EgoAVFlowEnv
from lerobot_egoavflow.sim.human_demos import DemoConfig, HumanDemoGenerator
from lerobot_egoavflow.sim.oracle import ScriptedOracle, best_fixed_view, run_episode
from lerobot_egoavflow.sim.scene import T_MARKER_WORLD
from lerobot_egoavflow.sim.tasks import TASK_NAMES


def _hold(env: EgoAVFlowEnv) -> np.ndarray:
    T_gripper = T_MARKER_WORLD @ env.scene.body_pose(env.wx.tool_body) @ T_TOOL_GRIPPER
    T_cam = T_MARKER_WORLD @ env.T_world_cam()
    return np.concatenate(
        [gripper_pose10_from_transform(T_gripper, 0.0), camera_pose9_from_transform(T_cam)]
    ).astype(np.float32)


def bench_env(steps: int) -> None:
    print(f"== env (spray), {steps} control steps each, 4 Hz control = 125 physics steps per control step")
    env = EgoAVFlowEnv("spray", pixels=False)
    env.reset(seed=0)
    m, d = env.scene.model, env.scene.data
    start = time.perf_counter()
    for _ in range(steps):
        mujoco.mj_step(m, d, nstep=125)
    physics = steps / (time.perf_counter() - start)
    print(f"  baseline, physics only           {physics:8.1f} steps/s")
    for label, kwargs in (
        ("flow + state, no image", dict(pixels=False)),
        ("with 240x320 RGB observation", dict(pixels=True)),
        ("with RGB + depth observation", dict(pixels=True, depth=True)),
    ):
        env = EgoAVFlowEnv("spray", **kwargs)
        env.reset(seed=0)
        rng = np.random.default_rng(0)
        a0 = _hold(env)
        start = time.perf_counter()
        for _ in range(steps):
            a = a0.copy()
            a[:3] += rng.normal(0.0, 0.02, 3).astype(np.float32)
            a[10:13] += rng.normal(0.0, 0.02, 3).astype(np.float32)
            env.step(a)
        rate = steps / (time.perf_counter() - start)
        print(f"  {label:32s} {rate:8.1f} steps/s  ({rate / physics:.2f} x physics only)")
    start = time.perf_counter()
    for _ in range(steps):
        env.render()
    rate = steps / (time.perf_counter() - start)
    print(f"  render() 240x640 video frame     {rate:8.1f} frames/s")


def bench_demos(episodes: int) -> None:
    print(f"== human demonstrations (spray), {episodes} episodes")
    for width in (320, 640):
        config = DemoConfig(image_width=width)
        gen = HumanDemoGenerator("spray", config)
        frames = 0
        start = time.perf_counter()
        for i in range(episodes):
            episode, _ = gen.generate(np.random.default_rng(i))
            frames += episode.num_frames
        rate = frames / (time.perf_counter() - start)
        size = f"{width}x{width * 3 // 4}"
        print(f"  {size}: {rate:6.1f} frames/s  ({rate / config.fps:.2f} x real time at {config.fps:g} fps)")


def bench_oracle(seeds: int, calibration: int, tasks: tuple[str, ...] = TASK_NAMES) -> None:
    print(f"== scripted oracle, seeds 0..{seeds - 1}; best fixed camera chosen on {calibration} other seeds")
    header = ("task", "oracle", "fixed cam", "fixed: out of view", "R_vis oracle/fixed", "fixed, in image")
    widths = (13, 8, 10, 19, 19, 16)
    cells = (f"{h:{'' if i == 0 else '>'}{w}s}" for i, (h, w) in enumerate(zip(header, widths, strict=True)))
    print("  " + " ".join(cells))
    for task in tasks:
        env = EgoAVFlowEnv(task, pixels=False)
        oracle = [run_episode(env, ScriptedOracle(env, "oracle"), s) for s in range(seeds)]
        view, _ = best_fixed_view(env, calibration_seeds=list(range(10_000, 10_000 + calibration)))
        fixed = [run_episode(env, ScriptedOracle(env, view), s) for s in range(seeds)]
        ok_o = np.mean([r.success for r in oracle])
        ok_f = np.mean([r.success for r in fixed])
        oov = np.mean([r.failure == "out_of_view" for r in fixed])
        rv_o = np.mean([r.r_vis_mean for r in oracle])
        rv_f = np.mean([r.r_vis_mean for r in fixed])
        # Success by the paper's wording (the object inside the image, occlusion ignored).
        in_image_f = np.mean([r.success_in_image for r in fixed])
        print(
            f"  {task:13s} {ok_o:8.0%} {ok_f:10.0%} {oov:19.0%} {rv_o:12.2f} / {rv_f:.2f} {in_image_f:16.0%}"
        )
        failures = [(r.seed, r.failure) for r in oracle if not r.success]
        if failures:
            print(f"    oracle failures: {failures}")


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--steps", type=int, default=60, help="control steps per env speed measurement")
    parser.add_argument("--episodes", type=int, default=2, help="demo episodes per speed measurement")
    parser.add_argument("--seeds", type=int, default=10, help="oracle episodes per task")
    parser.add_argument(
        "--calibration-seeds", type=int, default=5, help="seeds that pick the best fixed camera"
    )
    parser.add_argument(
        "--tasks", nargs="+", choices=TASK_NAMES, default=list(TASK_NAMES), help="oracle tasks"
    )
    parser.add_argument("--no-oracle", action="store_true")
    parser.add_argument("--no-speed", action="store_true", help="skip the env and demo speed measurements")
    args = parser.parse_args()
    torch.set_num_threads(1)
    if not args.no_speed:
        bench_env(args.steps)
        bench_demos(args.episodes)
    if not args.no_oracle:
        bench_oracle(args.seeds, args.calibration_seeds, tuple(args.tasks))


if __name__ == "__main__":
    main()
