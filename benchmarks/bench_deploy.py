"""Per-tick cost of a deployed tick (perception, replan, IK, send) against the paper's 4 Hz tick (250 ms).

A scripted-oracle episode of the simulation is rendered once per resolution (colour, depth, camera
pose, both arms' joints); the timed parts then replay it:

* ``flow``: ``LiveFlow.step`` (support corners, template warp, LK, depth, visibility);
* ``arm mask``: both arms' posed meshes (FK) raycast with Embree into a depth mask;
* ``tsdf``: one TSDF integration of the masked depth (1 cm voxels, 1 x 1 x 0.6 m box);
* ``scene / tick``: the TSDF cost amortised over ``integrate_every`` ticks.

Then the rest of a tick, on the 320 x 240 episode:

* ``replan``: ``EgoAVFlowPolicy.predict_action_chunk`` (pi_r, f, pi_v with SVDD; untrained weights on a
  synthetic dataset's statistics, the cost does not depend on them) at the ``small`` then the
  ``default`` preset (fewer repeats); it runs on one tick in ``n_action_steps`` (12), so both the
  replanning tick and the amortised share are printed;
* ``ik``: both arms' damped least-squares IK (``ArmIK.solve``) to the recorded poses, warm-started
  from the previous tick's joints;
* ``send``: ``WidowXAI.send_action`` (read, guards, ``set_all_positions``) through the vendor's
  ``trossen_arm`` driver against ``trossen_arm_sim`` on 127.0.0.1 (the real wire protocol), where the
  simulator starts; otherwise the driver's dry run (read and guards only), said in the output. The
  Z1's command through its MuJoCo backend is not timed.

Each figure is printed with its ratio to the 250 ms tick budget and, for 640 x 480, to 320 x 240
measured in the same run.

Run: ``python benchmarks/bench_deploy.py [--ticks 12] [--integrate-every 4] [--threads 2]``.
"""

from __future__ import annotations

import argparse
import logging
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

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


def time_replan(presets: list[str], repeats: dict[str, int], threads: int) -> dict[str, float]:
    """Median ``predict_action_chunk`` time per preset (batch 1, SVDD view sampling, a table scene)."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from bench_reward import table_scene
    from lerobot.datasets import factory
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_policy, make_pre_post_processors
    from lerobot_egoavflow.policies.egoavflow import EgoAVFlowConfig
    from policy_dataset import make_policy_dataset

    from lerobot_egoavflow.features import CAMERA_POSE, FLOW, STATE

    logging.disable(logging.WARNING)
    repo_id = "egoavflow/bench_deploy"
    tmp = Path(tempfile.mkdtemp(prefix="bench_deploy_"))
    out = {}
    try:
        make_policy_dataset(tmp / "ds", n_episodes=2, n_frames=48, repo_id=repo_id)
        meta = LeRobotDataset(repo_id, root=tmp / "ds").meta
        base = EgoAVFlowConfig(preset="small", device="cpu")
        dataset = LeRobotDataset(
            repo_id, root=tmp / "ds", delta_timestamps=factory.resolve_delta_timestamps(base, meta)
        )
        preprocessor, _ = make_pre_post_processors(base, dataset_stats=meta.stats)
        sample = torch.utils.data.default_collate([dataset[0]])
        batch = preprocessor({k: sample[k] for k in (STATE, FLOW, CAMERA_POSE)})
        scene = table_scene()
        for preset in presets:  # small first: default may be slow
            policy = make_policy(EgoAVFlowConfig(preset=preset, device="cpu"), ds_meta=meta).eval()
            policy.set_scene_mesh(scene)
            times = []
            for i in range(repeats[preset] + 1):
                t0 = time.perf_counter()
                policy.predict_action_chunk(dict(batch), generator=torch.Generator().manual_seed(i))
                times.append(time.perf_counter() - t0)
            out[preset] = float(np.median(times[1:]))  # the first call warms up
            out[f"{preset} H"] = int(policy.config.n_action_steps)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return out


def time_ik(env: EgoAVFlowEnv, frames: list[dict]) -> float:
    """Median time of both arms' IK per tick, to the poses of the recorded joints (FK)."""
    arms = [
        (env.wx, env.wx_ik, RobotKinematics(env.wx.config)),
        (env.z1, env.z1_ik, RobotKinematics(env.z1.config)),
    ]
    targets = [
        [kin.forward(f["q"][arm.prefix])[0] for f in frames] for arm, _, kin in arms
    ]  # T_base_tool per tick
    times = []
    for t in range(1, len(frames)):
        t0 = time.perf_counter()
        for (arm, ik, _), T in zip(arms, targets, strict=True):
            ik.solve(T[t], frames[t - 1]["q"][arm.prefix])
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def _port_open(port: int) -> bool:
    try:
        socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
        return True
    except OSError:
        return False


def time_send(frames: list[dict], wx_prefix: str, repeats: int) -> tuple[float, str]:
    """Median ``WidowXAI.send_action`` time and what it talked to (the simulator, or a dry run)."""
    from lerobot_egoavflow.hardware.widowx_ai import ARM_JOINTS, WidowXAI, WidowXAIConfig

    proc = None
    where = "trossen_arm_sim on 127.0.0.1"
    if not _port_open(50001):  # the simulator's fixed TCP port; another run's simulator is left alone
        proc = subprocess.Popen(
            [sys.executable, "-m", "trossen_arm_sim", "--host", "127.0.0.1", "--ws-port", "0"],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,
        )
        deadline = time.monotonic() + 30.0
        while not _port_open(50001) and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.1)
    tmp = Path(tempfile.mkdtemp(prefix="bench_deploy_send_"))
    try:
        robot = WidowXAI(WidowXAIConfig(ip_address="127.0.0.1", calibration_dir=tmp, timeout_s=2.0))
        try:
            robot.connect()
        except Exception as err:  # no simulator: the driver cannot be timed, a dry run stands in
            return float("nan"), f"not timed ({err})"
        q0 = np.asarray(robot._read()[: len(ARM_JOINTS)])
        times = []
        for i in range(repeats + 1):
            # Small moves from the arm's pose (the guards' step cap passes them), one per tick.
            q = q0 + 0.01 * abs(np.sin(i)) * np.ones(len(ARM_JOINTS))  # inside the limits from home
            action = {
                **{f"{j}.pos": float(v) for j, v in zip(ARM_JOINTS, q, strict=True)},
                "gripper.pos": 0.02,
            }
            t0 = time.perf_counter()
            robot.send_action(action)
            times.append(time.perf_counter() - t0)
        robot.disconnect()
        return float(np.median(times[1:])), where
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
        if proc is not None:
            proc.terminate()
            try:
                proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                proc.kill()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--ticks", type=int, default=12, help="ticks of the scripted episode to replay")
    parser.add_argument("--integrate-every", type=int, default=4, help="TSDF fusion every k-th tick")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (FK, the policy)")
    parser.add_argument("--presets", nargs="+", default=["small", "default"], help="policy presets, in order")
    parser.add_argument("--replans", type=int, default=5, help="timed replans of the small preset ...")
    parser.add_argument("--default-replans", type=int, default=2, help="... and of the default preset")
    parser.add_argument("--sends", type=int, default=20, help="timed WidowX AI commands")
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

    env, frames = record((240, 320), args.ticks)
    ik = time_ik(env, frames)
    send, where = time_send(frames, env.wx.prefix, args.sends)
    repeats = {p: (args.replans if p == "small" else args.default_replans) for p in args.presets}
    replan = time_replan(args.presets, repeats, args.threads)
    perception = small["perception / tick"]
    print(f"\na tick at 320 x 240, {args.threads} torch thread(s); send: {where}")
    print(f"{'part':<34} {'ms':>9} {'/tick':>6}")
    rows = [("perception", perception), ("ik (both arms)", ik), ("send (WidowX AI)", send)]
    for name, t in rows:
        print(f"{name:<34} {t * 1e3:9.1f} {t / TICK_S:6.2f}")
    fixed = perception + ik + (0.0 if np.isnan(send) else send)
    for preset in args.presets:
        t, h = replan[preset], replan[f"{preset} H"]
        print(f"{'replan ' + preset + ' (replanning tick)':<34} {t * 1e3:9.1f} {t / TICK_S:6.2f}")
        print(f"{'replan ' + preset + f' (amortised, H={h})':<34} {t / h * 1e3:9.1f} {t / h / TICK_S:6.2f}")
        worst = fixed + t
        print(
            f"{'tick total ' + preset + ' (replanning tick)':<34} {worst * 1e3:9.1f} {worst / TICK_S:6.2f}"
            f"  {'holds' if worst <= TICK_S else 'overruns'} 4 Hz"
        )


if __name__ == "__main__":
    main()
