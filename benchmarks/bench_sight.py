"""What hides the object, per manipulation arm: the per-step sight table of the scripted oracle's episodes.

    python benchmarks/bench_sight.py                          # 3 seeds per task, both arms, both cameras
    python benchmarks/bench_sight.py --seeds 1000 1001 --tasks spray towel --cameras fixed

The same seeds, the same gripper plan (the scripted oracle's) and the same cameras run with the
WidowX AI (Trossen's meshes) and with the WidowX 250 (boxes and cylinders). At every step each of
the object's query points is classified by ``EgoAVFlowEnv.object_sight``: visible, outside the
image, or hidden behind the WidowX, the Z1, the static scene or the object itself. Cameras:
``oracle`` (the oracle's planned camera, which avoids occlusion where the library allows) and
``fixed`` (the Z1 held still at one configuration, the same for both arms: the WidowX 250 library's
start view), which shows how much of the view the arm itself takes. The WidowX 250 is the baseline
each share is compared with (``ratio``: WidowX AI share / WidowX 250 share).
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from lerobot_egoavflow.geometry.pose_vector import camera_pose9_from_transform
from lerobot_egoavflow.robots.config import MANIPULATION_ARMS
from lerobot_egoavflow.sim.egoavflow_env import SIGHT_CATEGORIES, EgoAVFlowEnv
from lerobot_egoavflow.sim.oracle import ScriptedOracle
from lerobot_egoavflow.sim.scene import T_MARKER_WORLD
from lerobot_egoavflow.sim.tasks import TASK_NAMES
from lerobot_egoavflow.sim.viewpoints import viewpoint_library


def sight_counts(
    env: EgoAVFlowEnv, camera: str, seed: int, q_z1_fixed: np.ndarray
) -> tuple[np.ndarray, bool]:
    """Point-steps per sight category over one oracle episode, and whether it succeeded."""
    oracle = ScriptedOracle(env, "oracle" if camera == "oracle" else 0)
    options = {} if camera == "oracle" else {"z1_qpos": q_z1_fixed}
    env.reset(seed=seed, options=options)
    oracle.reset()
    counts = np.zeros(len(SIGHT_CATEGORIES), dtype=np.int64)
    cam9 = camera_pose9_from_transform(T_MARKER_WORLD @ env.T_world_cam())
    info: dict = {}
    for _ in range(env._max_episode_steps):
        action = oracle.act()
        if camera != "oracle":
            action[10:] = cam9  # hold the camera where it started
        _, _, terminated, truncated, info = env.step(action)
        counts += np.bincount(env.object_sight(), minlength=len(SIGHT_CATEGORIES))
        if terminated or truncated:
            break
    return counts, bool(info.get("is_success", False))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=list(TASK_NAMES), choices=list(TASK_NAMES))
    parser.add_argument("--seeds", nargs="+", type=int, default=[1000, 1001, 1002])
    parser.add_argument("--cameras", nargs="+", default=["oracle", "fixed"], choices=["oracle", "fixed"])
    args = parser.parse_args()
    torch.set_num_threads(1)
    baseline = "wx250s"
    print(f"seeds {args.seeds}; shares of the object's point-steps; ratio = widowx_ai / {baseline}")
    header = " | ".join(SIGHT_CATEGORIES)
    print(f"| task | camera | arm | point-steps | successes | {header} |")
    print("|---|---|---|---|---|" + "---|" * len(SIGHT_CATEGORIES))
    for task in args.tasks:
        library = viewpoint_library(task, arm=baseline)
        q_z1_fixed = library.q_z1[library.start_view]
        for camera in args.cameras:
            shares = {}
            for arm in MANIPULATION_ARMS:
                env = EgoAVFlowEnv(task, pixels=False, arm=arm)
                total = np.zeros(len(SIGHT_CATEGORIES), dtype=np.int64)
                wins = 0
                for seed in args.seeds:
                    counts, success = sight_counts(env, camera, seed, q_z1_fixed)
                    total += counts
                    wins += success
                env.close()
                shares[arm] = total / max(total.sum(), 1)
                cells = " | ".join(f"{100 * s:.0f} %" for s in shares[arm])
                print(f"| {task} | {camera} | {arm} | {total.sum()} | {wins}/{len(args.seeds)} | {cells} |")
            ratio = [
                f"{a / b:.2f}" if b > 0 else "-"
                for a, b in zip(shares["widowx_ai"], shares[baseline], strict=True)
            ]
            print(f"| {task} | {camera} | ratio | | | {' | '.join(ratio)} |")


if __name__ == "__main__":
    main()
