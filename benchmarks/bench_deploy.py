"""A deployed tick (perception, replan, IK, send) against the paper's 4 Hz tick (250 ms), with the
replan in line (``replan_lead_steps=None``, Algorithm 1 as written) and in the background (``k``).

A scripted-oracle episode of the simulation is rendered once per resolution (colour, depth, camera
pose, both arms' joints); the timed parts replay it.

1. Live perception per tick, at 320 x 240 and 640 x 480:

   * ``flow``: the tracker's arm mask (both arms' convex covers posed by FK, raycast, every tick:
     ``ArmsMask``) and ``LiveFlow.step`` (support corners, template warp, LK, depth, visibility);
   * ``arm mask``: both arms' posed meshes (FK) raycast with Embree into a depth mask, with the meshes
     the rig steps use (the visuals' convex cover, ``mesh="planning"``) and with the visuals themselves;
   * ``tsdf``: one TSDF integration of the masked depth (1 cm voxels, 1 x 1 x 0.6 m box);
   * ``scene / tick``: mask and TSDF amortised over ``integrate_every`` ticks.

2. Both arms' IK per tick (``RobotKinematics.inverse`` to the recorded poses, warm-started from the
   previous tick's joints; then to the same poses turned upside down, which neither arm reaches), with
   the rig steps' ``DEPLOY_IK`` and with one round of 4 random restarts added, with the position error.

3. ``send``: ``WidowXAI.send_action`` (read, guards, ``set_all_positions``) through the vendor's
   ``trossen_arm`` driver against ``trossen_arm_sim`` on 127.0.0.1 (the real wire protocol), where the
   simulator starts. The Z1's command through its MuJoCo backend is not timed.

4. The control loop at 4 Hz for each preset: every tick runs perception on the next recorded frame
   (the mask and TSDF on every ``integrate_every``-th tick), ``EgoAVFlowPolicy.select_action`` (untrained
   weights on a synthetic dataset's statistics; the cost does not depend on them; a table scene mesh),
   both arms' IK, then sleeps to the next 250 ms boundary; ``send`` is added from 3. Per part p50 / p95
   over the ticks after the first (which makes the episode's first plan in line), the replan's blocking
   part (``select_action``) and background part (each plan's computing time), whether 4 Hz holds (p95
   of the tick under 250 ms) and the ratios of the background loops to the in-line loop of the same run.
   The background loop runs with the plan thread at the control thread's priority (``nice 0``) and at
   ``--nice`` above it (the replanner's default, 10).
   The default preset's replan (tens of seconds on a CPU) is timed once instead of looped; its schedule
   is worked out from that time.

Run: ``python benchmarks/bench_deploy.py [--ticks 12] [--loop-ticks 96] [--lead 4] [--nice 10] [--large]``.
"""

from __future__ import annotations

import argparse
import logging
import math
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
from lerobot_egoavflow.perception.live_perception import ArmsMask, LivePerceptionConfig
from lerobot_egoavflow.perception.live_scene import LiveSceneConfig, robot_mask
from lerobot_egoavflow.planning.scene_reconstruction import TSDFVolume
from lerobot_egoavflow.robots.kinematics import IKConfig, RobotKinematics
from lerobot_egoavflow.sim.egoavflow_env import EgoAVFlowEnv
from lerobot_egoavflow.sim.oracle import ScriptedOracle
from lerobot_egoavflow.sim.scene import T_MARKER_WORLD

TICK_S = 0.25  # the paper's 4 Hz control
PREVIOUS_IK = IKConfig(num_retries=4, rounds=1)  # DEPLOY_IK plus one round of random restarts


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
                "jaw": float(np.mean(data.qpos[env.wx.finger_qpos_adr])),
            }
        )
        env.step(oracle.act())
    return env, frames


class Perception:
    """The rig's perception of one recorded episode: the flow every tick, the arm mask and TSDF on every
    ``integrate_every``-th tick (the rig steps' meshes)."""

    def __init__(self, env: EgoAVFlowEnv, integrate_every: int, mesh: str = "planning"):
        self.env = env
        points = transform_points(T_MARKER_WORLD, env.task_spec.points_world(env._T_obj_start))
        self.flow = LiveFlow(env.camera, points)
        self.arms = [(arm, RobotKinematics(arm.config, mesh=mesh)) for arm in (env.wx, env.z1)]
        self.tracker_mask = ArmsMask(env.wx.config, env.z1.config, env.wx.T_marker_base, env.z1.T_marker_base)
        self.cfg = LiveSceneConfig(integrate_every=integrate_every)
        self.volume = TSDFVolume(
            self.cfg.voxel_size_m, bounds_min=self.cfg.bounds_min, bounds_max=self.cfg.bounds_max
        )

    def flow_step(self, f: dict) -> None:
        q = f["q"]
        mask = self.tracker_mask(
            self.env.camera,
            f["T_marker_cam"],
            f["depth"],
            q[self.env.wx.prefix],
            q[self.env.z1.prefix],
            f["jaw"],
            LivePerceptionConfig().mask_dilate_px,
        )
        self.flow.step(f["rgb"], f["depth"], f["T_marker_cam"], None, mask)

    def mask(self, f: dict) -> np.ndarray:
        meshes = [kin.posed_mesh(f["q"][arm.prefix], arm.T_marker_base)[0] for arm, kin in self.arms]
        cfg = self.cfg
        return robot_mask(
            meshes, self.env.camera, f["T_marker_cam"], f["depth"], cfg.mask_margin_m, cfg.mask_dilate_px
        )

    def fuse(self, f: dict, mask: np.ndarray) -> None:
        self.volume.integrate(np.where(mask, 0.0, f["depth"]), self.env.camera, f["T_marker_cam"])


def time_resolution(size: tuple[int, int], ticks: int, integrate_every: int) -> dict[str, float]:
    env, frames = record(size, ticks)
    perception = Perception(env, integrate_every)
    visual = Perception(env, integrate_every, mesh="visual")
    t_flow, t_mask, t_visual, t_tsdf = [], [], [], []
    for f in frames:
        t0 = time.perf_counter()
        perception.flow_step(f)
        t1 = time.perf_counter()
        mask = perception.mask(f)
        t2 = time.perf_counter()
        perception.fuse(f, mask)
        t3 = time.perf_counter()
        visual.mask(f)
        t4 = time.perf_counter()
        t_flow.append(t1 - t0)
        t_mask.append(t2 - t1)
        t_tsdf.append(t3 - t2)
        t_visual.append(t4 - t3)
    # The first tick only starts the tracker; report medians over the rest.
    out = {
        "flow": float(np.median(t_flow[1:])),
        "arm mask": float(np.median(t_mask[1:])),
        "arm mask (visuals)": float(np.median(t_visual[1:])),
        "tsdf": float(np.median(t_tsdf[1:])),
    }
    out["scene / tick"] = (out["arm mask"] + out["tsdf"]) / integrate_every
    out["perception / tick"] = out["flow"] + out["scene / tick"]
    out["mask tick"] = out["flow"] + out["arm mask"] + out["tsdf"]
    out["mask tick (visuals)"] = out["flow"] + out["arm mask (visuals)"] + out["tsdf"]
    return out


def ik_goals(env: EgoAVFlowEnv, frames: list[dict]) -> list[tuple[RobotKinematics, list[np.ndarray]]]:
    """Per arm: T_base_tool of the recorded joints at every tick."""
    out = []
    for arm in (env.wx, env.z1):
        kin = RobotKinematics(arm.config)
        out.append((arm, [kin.forward(f["q"][arm.prefix])[0] for f in frames]))
    return out


def time_ik(env: EgoAVFlowEnv, frames: list[dict], config: IKConfig, flip: bool) -> tuple[float, float]:
    """Median time of both arms' IK per tick and median position error (m), warm-started from the
    previous tick's joints; ``flip``: the goals turned upside down (unreachable)."""
    times, errors = [], []
    solvers = []
    for arm, goals in ik_goals(env, frames):
        kin = RobotKinematics(arm.config, ik_config=config)
        home = arm.config.home
        kin.inverse(kin.forward(home), home[None])  # the solver's first call builds it
        solvers.append((arm, kin, goals))
    flip_T = np.diag([1.0, -1.0, -1.0, 1.0])
    for t in range(1, len(frames)):
        t0 = time.perf_counter()
        for arm, kin, goals in solvers:
            goal = goals[t] @ flip_T if flip else goals[t]
            result = kin.inverse(goal[None], frames[t - 1]["q"][arm.prefix][None])
            errors.append(float(result.position_error[0]))
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), float(np.median(errors))


def _port_open(port: int) -> bool:
    try:
        socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
        return True
    except OSError:
        return False


def time_send(repeats: int) -> tuple[float, str]:
    """Median ``WidowXAI.send_action`` time and what it talked to (NaN when no simulator started)."""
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
        except Exception as err:  # no simulator: the driver cannot be timed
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


class PolicySetup:
    """Policies of each preset on a synthetic dataset's statistics and one normalised observation."""

    def __init__(self) -> None:
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
        from bench_reward import table_scene
        from lerobot.datasets import factory
        from lerobot.datasets.lerobot_dataset import LeRobotDataset
        from lerobot.policies.factory import make_pre_post_processors
        from lerobot_egoavflow.policies.egoavflow import EgoAVFlowConfig
        from policy_dataset import make_policy_dataset

        from lerobot_egoavflow.features import CAMERA_POSE, FLOW, STATE

        repo_id = "egoavflow/bench_deploy"
        self.tmp = Path(tempfile.mkdtemp(prefix="bench_deploy_"))
        make_policy_dataset(self.tmp / "ds", n_episodes=2, n_frames=48, repo_id=repo_id)
        self.meta = LeRobotDataset(repo_id, root=self.tmp / "ds").meta
        base = EgoAVFlowConfig(preset="small", device="cpu")
        dataset = LeRobotDataset(
            repo_id, root=self.tmp / "ds", delta_timestamps=factory.resolve_delta_timestamps(base, self.meta)
        )
        preprocessor, _ = make_pre_post_processors(base, dataset_stats=self.meta.stats)
        sample = torch.utils.data.default_collate([dataset[0]])
        self.history = preprocessor({k: sample[k] for k in (STATE, FLOW, CAMERA_POSE)})
        h = base.n_obs_steps
        self.step = {k: self.history[k][:, h - 1] for k in (STATE, FLOW, CAMERA_POSE)}
        self.scene = table_scene()

    def policy(self, preset: str, lead: int | None):
        from lerobot.policies.factory import make_policy
        from lerobot_egoavflow.policies.egoavflow import EgoAVFlowConfig

        torch.manual_seed(0)
        config = EgoAVFlowConfig(preset=preset, device="cpu", replan_lead_steps=lead)
        policy = make_policy(config, ds_meta=self.meta).eval()
        policy.set_scene_mesh(self.scene)
        return policy

    def close(self) -> None:
        shutil.rmtree(self.tmp, ignore_errors=True)


def control_loop(
    setup: PolicySetup,
    preset: str,
    lead: int | None,
    env: EgoAVFlowEnv,
    frames: list[dict],
    ticks: int,
    integrate_every: int,
    nice: int = 0,
) -> dict[str, np.ndarray | list[float]]:
    """``ticks`` ticks paced at 4 Hz: per tick the seconds of perception, select_action (the replan's
    blocking part) and IK; each background plan's computing time."""
    policy = setup.policy(preset, lead)
    if lead is not None:
        from lerobot_egoavflow.policies.egoavflow.async_replan import BackgroundReplanner

        policy.replanner = BackgroundReplanner(policy, lead, nice=nice)
    perception = Perception(env, integrate_every)
    arms = [
        (arm, RobotKinematics(arm.config, ik_config=_deploy_ik()), goals)
        for arm, goals in ik_goals(env, frames)
    ]
    for _, kin, goals in arms:
        kin.inverse(goals[0][None], np.asarray(kin.config.home)[None])
    policy.reset()
    parts = {"perception": [], "replan (blocking)": [], "ik": []}
    next_tick = time.perf_counter()
    with torch.inference_mode():  # as LeRobot's inference engine calls select_action
        for t in range(ticks):
            f = frames[t % len(frames)]
            t0 = time.perf_counter()
            perception.flow_step(f)
            if t % integrate_every == integrate_every // 2:
                perception.fuse(f, perception.mask(f))
            t1 = time.perf_counter()
            policy.select_action(dict(setup.step))
            t2 = time.perf_counter()
            for arm, kin, goals in arms:
                kin.inverse(goals[t % len(goals)][None], frames[(t - 1) % len(frames)]["q"][arm.prefix][None])
            t3 = time.perf_counter()
            parts["perception"].append(t1 - t0)
            parts["replan (blocking)"].append(t2 - t1)
            parts["ik"].append(t3 - t2)
            next_tick += TICK_S
            time.sleep(max(0.0, next_tick - time.perf_counter()))
            next_tick = max(next_tick, time.perf_counter())
    out: dict[str, np.ndarray | list[float]] = {k: np.asarray(v[1:]) for k, v in parts.items()}
    if policy.replanner is not None:
        replanner = policy.replanner
        if replanner.job is not None:
            replanner.job.wait()
        out["background"] = [h["seconds"] for h in replanner.history[1:]]
        out["late"] = [h["late_ticks"] for h in replanner.history[1:]]
        out["waited"] = [h["waited"] for h in replanner.history[1:]]
        policy.reset()
    return out


def _deploy_ik() -> IKConfig:
    from lerobot_egoavflow.policies.egoavflow.processor_egoavflow import DEPLOY_IK

    return DEPLOY_IK


def time_replan(setup: PolicySetup, preset: str, repeats: int, warm_up: bool) -> float:
    """Median ``predict_action_chunk`` time (batch 1, SVDD view sampling, a table scene)."""
    policy = setup.policy(preset, None)
    times = []
    for i in range(repeats + int(warm_up)):
        t0 = time.perf_counter()
        policy.predict_action_chunk(dict(setup.history), generator=torch.Generator().manual_seed(i))
        times.append(time.perf_counter() - t0)
    return float(np.median(times[int(warm_up) :]))


def _p(values, q: float) -> float:
    return float(np.percentile(values, q)) if len(values) else float("nan")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--ticks", type=int, default=12, help="ticks of the scripted episode to replay")
    parser.add_argument("--integrate-every", type=int, default=4, help="TSDF fusion every k-th tick")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument("--presets", nargs="+", default=["small", "default"], help="policy presets, in order")
    parser.add_argument("--loop-ticks", type=int, default=48, help="ticks of the 4 Hz loop per mode (small)")
    parser.add_argument("--lead", type=int, default=4, help="replan_lead_steps of the background loop")
    parser.add_argument(
        "--nice", type=int, default=10, help="also loop with the plan thread this much nicer (0: not)"
    )
    parser.add_argument("--default-replans", type=int, default=1, help="timed replans of the default preset")
    parser.add_argument("--large", action="store_true", help="also time perception at 640 x 480")
    parser.add_argument("--sends", type=int, default=20, help="timed WidowX AI commands")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    logging.disable(logging.WARNING)

    sizes = [(240, 320)] + ([(480, 640)] if args.large else [])
    results = {size: time_resolution(size, args.ticks, args.integrate_every) for size in sizes}
    small = results[(240, 320)]
    print(f"1. live perception, median of {args.ticks - 1} ticks (tick budget {TICK_S * 1e3:.0f} ms)")
    header = f"{'part':<22} {'320x240 ms':>11} {'/tick':>6}"
    if args.large:
        header += f" {'640x480 ms':>11} {'/tick':>6} {'640/320':>8}"
    print(header)
    for part in small:
        a = small[part]
        line = f"{part:<22} {a * 1e3:11.1f} {a / TICK_S:6.2f}"
        if args.large:
            b = results[(480, 640)][part]
            line += f" {b * 1e3:11.1f} {b / TICK_S:6.2f} {b / a:8.2f}"
        print(line)
    print(
        f"   arm mask: cover / visuals {small['arm mask'] / small['arm mask (visuals)']:.2f}; "
        f"mask tick {small['mask tick'] / small['mask tick (visuals)']:.2f}"
    )

    env, frames = record((240, 320), args.ticks)
    print("\n2. IK, both arms per tick (median), warm start from the previous tick's joints")
    print(f"{'goals':<12} {'config':<26} {'ms':>7} {'pos err mm':>11}")
    ik = {}
    for flip in (False, True):
        for name, config in (("DEPLOY_IK", _deploy_ik()), ("+ 1 restart round (4)", PREVIOUS_IK)):
            ik[(flip, name)] = time_ik(env, frames, config, flip)
            t, err = ik[(flip, name)]
            print(f"{'unreachable' if flip else 'reachable':<12} {name:<26} {t * 1e3:7.1f} {err * 1e3:11.2f}")
        a, b = ik[(flip, "DEPLOY_IK")][0], ik[(flip, "+ 1 restart round (4)")][0]
        print(f"{'':<12} {'ratio DEPLOY_IK / previous':<26} {a / b:7.2f}")

    send, where = time_send(args.sends)
    print(f"\n3. send (WidowX AI): {send * 1e3:.1f} ms median, {where}")
    send = 0.0 if math.isnan(send) else send

    setup = PolicySetup()
    try:
        for preset in args.presets:
            if preset != "small":
                t = time_replan(setup, preset, args.default_replans, warm_up=False)
                fixed = small["perception / tick"] + ik[(False, "DEPLOY_IK")][0] + send
                # A plan started with `lead` steps left is due lead + 1 ticks later; the previous plan's
                # T - H further steps run before a tick must wait for it.
                cover = args.lead + 1 + 24 - 12
                wait = max(0.0, t - cover * TICK_S)
                print(f"\n4. {preset}: one replan {t:.1f} s ({t / TICK_S:.0f} ticks)")
                print(f"   in line: the replanning tick takes {t + fixed:.1f} s, every {12} ticks")
                print(
                    f"   background (lead {args.lead}): the previous plan covers {cover} ticks "
                    f"({cover * TICK_S:.2f} s), then a tick waits {wait:.1f} s per plan: "
                    f"4 Hz {'holds' if wait == 0 else 'fails'}"
                )
                continue
            modes = [("in line", None, 0), ("bg, nice 0", args.lead, 0)]
            if args.nice:
                modes.append((f"bg, nice +{args.nice}", args.lead, args.nice))
            loops = {
                mode: control_loop(
                    setup, preset, lead, env, frames, args.loop_ticks, args.integrate_every, nice
                )
                for mode, lead, nice in modes
            }
            print(
                f"\n4. {preset}: the 4 Hz loop, {args.loop_ticks - 1} ticks per mode, {args.threads} torch "
                f"thread(s), lead {args.lead}; send {send * 1e3:.1f} ms added (ms; p50 / p95)"
            )
            others = [m for m in loops if m != "in line"]
            print(
                f"{'part':<20} {'in line':>15}"
                + "".join(f" {m:>15} {'ratio p50':>9} {'ratio p95':>9}" for m in others)
            )
            totals = {}
            for mode, r in loops.items():
                totals[mode] = r["perception"] + r["replan (blocking)"] + r["ik"] + send
            rows = [(k, {m: loops[m][k] for m in loops}) for k in ("perception", "replan (blocking)", "ik")]
            rows.append(("tick total", totals))
            for name, values in rows:
                a = values["in line"]
                line = f"{name:<20} {_p(a, 50) * 1e3:7.1f} {_p(a, 95) * 1e3:7.1f}"
                for m in others:
                    b = values[m]
                    line += (
                        f" {_p(b, 50) * 1e3:7.1f} {_p(b, 95) * 1e3:7.1f}"
                        f" {_p(b, 50) / _p(a, 50):9.2f} {_p(b, 95) / _p(a, 95):9.2f}"
                    )
                print(line)
            for m in others:
                bg = loops[m]
                print(
                    f"   replan in the background ({m}): per plan "
                    f"p50 {_p(bg['background'], 50) * 1e3:.0f} ms, "
                    f"p95 {_p(bg['background'], 95) * 1e3:.0f} ms; {len(bg['background'])} plans, "
                    f"{int(sum(x > 0 for x in bg['late']))} late, {int(sum(bg['waited']))} waited"
                )
            for mode, total in totals.items():
                worst = float(np.max(total))
                print(
                    f"   {mode}: p95 {_p(total, 95) * 1e3:.0f} ms, max {worst * 1e3:.0f} ms: 4 Hz "
                    f"{'holds' if _p(total, 95) <= TICK_S else 'fails'}"
                    f" ({int(np.sum(total > TICK_S))} of {len(total)} ticks over {TICK_S * 1e3:.0f} ms)"
                )
    finally:
        setup.close()


if __name__ == "__main__":
    main()
