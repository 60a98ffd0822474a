"""Per-tick cost of live perception at 320 x 240 and 640 x 480, against the paper's 4 Hz tick (250 ms).

A scripted-oracle episode of the simulation is rendered once per resolution (colour, depth, camera
pose, both arms' joints); the timed parts then replay it:

* ``flow``: ``LiveFlow.step`` (support corners, template warp, LK, depth, visibility);
* ``arm mask``: both arms' posed meshes (FK) raycast with Embree into a depth mask;
* ``tsdf``: one TSDF integration of the masked depth (1 cm voxels, 1 x 1 x 0.6 m box);
* ``scene / tick``: the TSDF cost amortised over ``integrate_every`` ticks.

Each figure is printed with its ratio to the 250 ms tick budget and, for 640 x 480, to 320 x 240
measured in the same run. The replan part of a tick is in ``benchmarks/bench_replan.py``.

Run: ``python benchmarks/bench_deploy.py [--ticks 12] [--integrate-every 4]``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from lerobot_egoavflow.geometry.se3 import transform_points
from lerobot_egoavflow.perception.live_flow import LiveFlow
from lerobot_egoavflow.perception.live_scene import LiveSceneConfig, robot_mask
from lerobot_egoavflow.planning.scene_reconstruction import TSDFVolume
from lerobot_egoavflow.robots.kinematics import RobotKinematics
from lerobot_egoavflow.sim.egoavflow_env import EgoAVFlowEnv
from lerobot_egoavflow.sim.oracle import ScriptedOracle
from lerobot_egoavflow.sim.scene import T_MARKER_WORLD

TICK_S = 0.25  # the paper's 4 Hz control


def record(size: tuple[int, int], ticks: int) -> tuple[EgoAVFlowEnv, list[dict]]:
    env = EgoAVFlowEnv("spray", image_size=size, pixels=False, perception="live")
    oracle = ScriptedOracle(env, "oracle")
    env.reset(seed=1000, options=oracle.reset_options())
    oracle.reset()
    frames = []
    for _ in range(ticks):
        data = env.scene.data
        T_world_cam = env.T_world_cam()
        rgb, depth, _ = env._ego.render(data, T_world_cam, env.z1.camera_housing_body)
        frames.append(
            {
                "rgb": rgb,
                "depth": depth,
                "T_marker_cam": T_MARKER_WORLD @ T_world_cam,
                "q": {arm.prefix: data.qpos[arm.qpos_adr].copy() for arm in (env.wx, env.z1)},
            }
        )
        env.step(oracle.act())
    return env, frames


def time_resolution(size: tuple[int, int], ticks: int, integrate_every: int) -> dict[str, float]:
    env, frames = record(size, ticks)
    points = transform_points(T_MARKER_WORLD, env.task_spec.points_world(env._T_obj_start))
    flow = LiveFlow(env.camera, points)
    arms = [(arm, RobotKinematics(arm.config)) for arm in (env.wx, env.z1)]
    cfg = LiveSceneConfig(integrate_every=integrate_every)
    volume = TSDFVolume(cfg.voxel_size_m, bounds_min=cfg.bounds_min, bounds_max=cfg.bounds_max)
    t_flow, t_mask, t_tsdf = [], [], []
    for f in frames:
        t0 = time.perf_counter()
        flow.step(f["rgb"], f["depth"], f["T_marker_cam"])
        t1 = time.perf_counter()
        meshes = [kin.posed_mesh(f["q"][arm.prefix], arm.T_marker_base)[0] for arm, kin in arms]
        mask = robot_mask(
            meshes, env.camera, f["T_marker_cam"], f["depth"], cfg.mask_margin_m, cfg.mask_dilate_px
        )
        t2 = time.perf_counter()
        volume.integrate(np.where(mask, 0.0, f["depth"]), env.camera, f["T_marker_cam"])
        t3 = time.perf_counter()
        t_flow.append(t1 - t0)
        t_mask.append(t2 - t1)
        t_tsdf.append(t3 - t2)
    # The first tick only starts the tracker; report medians over the rest.
    out = {
        "flow": float(np.median(t_flow[1:])),
        "arm mask": float(np.median(t_mask[1:])),
        "tsdf": float(np.median(t_tsdf[1:])),
    }
    out["scene / tick"] = (out["arm mask"] + out["tsdf"]) / integrate_every
    out["perception / tick"] = out["flow"] + out["scene / tick"]
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--ticks", type=int, default=12, help="ticks of the scripted episode to replay")
    parser.add_argument("--integrate-every", type=int, default=4, help="TSDF fusion every k-th tick")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (FK)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    results = {
        size: time_resolution(size, args.ticks, args.integrate_every) for size in ((240, 320), (480, 640))
    }
    small, large = results[(240, 320)], results[(480, 640)]
    print(f"live perception per tick, median of {args.ticks - 1} ticks (tick budget {TICK_S * 1e3:.0f} ms)")
    print(f"{'part':<18} {'320x240 ms':>11} {'/tick':>6} {'640x480 ms':>11} {'/tick':>6} {'640/320':>8}")
    for part in small:
        a, b = small[part], large[part]
        print(f"{part:<18} {a * 1e3:11.1f} {a / TICK_S:6.2f} {b * 1e3:11.1f} {b / TICK_S:6.2f} {b / a:8.2f}")


if __name__ == "__main__":
    main()
