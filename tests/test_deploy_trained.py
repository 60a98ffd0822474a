"""The simulated rig in a sim task's scene: live perception on its frames against the object's truth,
and a policy trained on simulated demonstrations driving it through ``lerobot-rollout``.

The rig: the WidowX AI through ``trossen_arm`` to ``trossen_arm_sim`` on 127.0.0.1 (the controller's
wire protocol), the Z1 in MuJoCo in the ``spray`` task's scene (``--robot.z1.mujoco_task``), the D435
rendered there (``hardware/task_scene.py``)."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from lerobot.processor import TransitionKey
from lerobot_egoavflow.policies.egoavflow.processor_egoavflow import (
    RIG_JOINT_FEATURES,
    EgoAVFlowLivePerceptionStep,
    rig_session,
)
from policy_dataset import tiny_train_args

from lerobot_egoavflow.features import FLOW, STATE
from lerobot_egoavflow.geometry.se3 import invert_transform
from lerobot_egoavflow.robots import Z1_D435, RobotKinematics, get_robot_config
from lerobot_egoavflow.robots.calibration import RigCalibration

TASK = "spray"
SEED = 1000  # the object's start, drawn as the env's reset(seed=SEED) draws it
WIDTH, HEIGHT = 160, 120
# Median error of the live flow against the object's truth while a point is visible: 4.7, 4.9 and 6.2 mm
# in three runs on this scene and oracle episode (the simulator's timing varies the grasp a little);
# the env's own live perception on the same episode: 7.3 mm. Bound: 1 cm, the issue's.
FLOW_ERROR_BOUND_M = 0.01
K = 4  # the bottle's query points (the goal's two lie outside the first frame of the oracle's camera)


def _nominal_T_flange_cam() -> np.ndarray:
    kin = RobotKinematics(Z1_D435)
    return invert_transform(kin.forward(Z1_D435.home, link="link06")[0]) @ kin.forward(Z1_D435.home)[0]


def _scene_calibration(path: Path, task: str = TASK) -> Path:
    """The simulated rig's calibration: the task scene's placements and the D435's nominal mount."""
    from lerobot_egoavflow.sim.tasks import Task

    wx = get_robot_config("widowx_ai").T_marker_base
    z1 = Task(task).T_marker_z1_base
    return RigCalibration(wx.tolist(), z1.tolist(), _nominal_T_flange_cam().tolist()).save(path)


def _policy_observation(obs: dict) -> dict:
    """What lerobot-rollout hands the preprocessor for a rig observation (batch 1)."""
    q = np.array([obs[k] for k in RIG_JOINT_FEATURES], dtype=np.float32)
    return {
        STATE: torch.as_tensor(q)[None],
        "observation.images.d435": torch.as_tensor(obs["d435"]).permute(2, 0, 1)[None].float() / 255.0,
        "observation.images.d435.depth": torch.as_tensor(obs["d435.depth"]).permute(2, 0, 1)[None],
    }


def _query_pixels(scene, camera, n: int | None = None) -> list[list[float]]:
    """The task's first ``n`` query points (default all) as pixels of the D435's current frame (a
    lab's annotation); each must be seen there."""
    from lerobot_egoavflow.geometry.se3 import transform_points
    from lerobot_egoavflow.sim.scene import T_WORLD_MARKER

    points, seen = scene.query_points_marker(camera)
    assert seen[:n].all(), (
        f"query points {np.flatnonzero(~seen[:n]).tolist()} are not seen in the first frame"
    )
    T_cam_marker = invert_transform(scene.T_world_cam()) @ T_WORLD_MARKER
    uv, _ = camera.project(transform_points(T_cam_marker, points[:n]))
    return uv.tolist()


# ------------------------------------------------------------------------ the rig's task scene


def test_the_task_scene_is_the_sim_envs():
    """One definition: the rig's scene has the env's fixtures, object start and arm placements, and a
    rig calibration that disagrees with the scene's placements is refused with the reason."""
    from lerobot_egoavflow.hardware.task_scene import RigTaskScene
    from lerobot_egoavflow.hardware.z1 import Z1, Z1Config
    from lerobot_egoavflow.sim.egoavflow_env import EgoAVFlowEnv

    scene = RigTaskScene(TASK, SEED)
    env = EgoAVFlowEnv(TASK, pixels=False, image_size=(HEIGHT, WIDTH))
    env.reset(seed=SEED)
    np.testing.assert_allclose(scene.scene.object_pose("spray"), env.object_pose_world(), atol=1e-6)
    np.testing.assert_allclose(scene.T_marker_z1_base, env.z1.T_marker_base, atol=1e-12)
    np.testing.assert_allclose(scene.T_marker_widowx_base, env.wx.T_marker_base, atol=1e-12)
    assert scene.model.ngeom == env.scene.model.ngeom
    # The Z1 at the env's joints: the same camera pose, and the same true query points.
    scene.scene.set_arm_qpos(scene.z1, env.z1_start_qpos)
    scene.scene.forward()
    np.testing.assert_allclose(scene.T_world_cam(), env.T_world_cam(), atol=1e-9)
    points, visible = scene.query_points_marker(env.camera)
    np.testing.assert_allclose(points, env.perfect_flow_observation()[:, :3], atol=1e-6)
    assert (
        visible.tolist()
        == env.visibility(env.task_spec.points_world(env.object_pose_world()), env.T_world_cam()).tolist()
    )
    # The WidowX puppet: posed at given joints, its tool where FK puts it.
    q = np.array([0.1, 0.9, 1.0, -0.9, 0.1, 0.2])
    scene.pose_widowx(q, 0.04)
    T_world_tool = scene.scene.body_pose(scene.wx.tool_body)
    kin = RobotKinematics(get_robot_config("widowx_ai"))
    from lerobot_egoavflow.sim.scene import T_WORLD_MARKER

    np.testing.assert_allclose(
        T_world_tool, T_WORLD_MARKER @ scene.T_marker_widowx_base @ kin.forward(q)[0], atol=1e-5
    )
    z1 = Z1(
        Z1Config(backend="mujoco", mujoco_task="doll", T_marker_base=Z1_D435.T_marker_base.ravel().tolist())
    )
    with pytest.raises(ValueError, match="not where the 'doll' task scene stands the Z1"):
        z1.connect()
    z1.disconnect()
    with pytest.raises(ValueError, match="mujoco_task needs backend='mujoco'"):
        Z1Config(mujoco_task=TASK)


def _oracle_joint_plan(task: str, seed: int):
    """The scripted oracle's episode in the sim env: per step both arms' joint targets (the env's IK
    of the oracle's 19-D actions) and the gripper command, with the env's start joints."""
    from lerobot_egoavflow.sim.egoavflow_env import EgoAVFlowEnv
    from lerobot_egoavflow.sim.oracle import ScriptedOracle

    env = EgoAVFlowEnv(task, pixels=False, image_size=(HEIGHT, WIDTH))
    oracle = ScriptedOracle(env)
    env.reset(seed=seed, options=oracle.reset_options())
    oracle.reset()
    start = (env._wx_target.copy(), env._z1_target.copy())
    plan = []
    for _ in range(env._max_episode_steps):
        action = oracle.act()
        _, _, terminated, truncated, info = env.step(action)
        plan.append((env._wx_target.copy(), env._z1_target.copy(), float(action[9] >= 0.5)))
        if terminated or truncated:
            break
    return start, plan, info


@pytest.mark.slow
@pytest.mark.timeout(400)
def test_live_perception_on_the_rigs_frames_follows_the_objects_truth(simulator, tmp_path):
    """The scripted oracle's episode replayed on the simulated rig (the WidowX through trossen_arm_sim,
    the Z1 in the task scene): the WidowX grasps and carries the bottle in the rig's scene, and the
    live perception step on the rig's rendered frames follows the query points' true positions."""
    from lerobot_egoavflow.hardware import (
        EgoAVFlowRig,
        EgoAVFlowRigConfig,
        MujocoCameraConfig,
        WidowXAIConfig,
        Z1Config,
    )
    from lerobot_egoavflow.hardware.task_scene import RigTaskScene

    (wx_start, z1_start), plan, info = _oracle_joint_plan(TASK, SEED)
    assert info["task_achieved"], info  # the oracle's episode places the bottle in the env
    calibration_dir = tmp_path / "calibration"
    calibration = _scene_calibration(calibration_dir / "scene-flow.json")
    rig = EgoAVFlowRig(
        EgoAVFlowRigConfig(
            calibration_dir=calibration_dir,
            id="scene-flow",
            widowx=WidowXAIConfig(ip_address="127.0.0.1", blocking=True),
            z1=Z1Config(backend="mujoco", mujoco_task=TASK, mujoco_task_seed=SEED),
            cameras={"d435": MujocoCameraConfig(width=WIDTH, height=HEIGHT)},
            widowx_ready_qpos=wx_start.tolist(),
            z1_ready_qpos=z1_start.tolist(),
        )
    )
    rig.connect()
    try:
        scene = rig.z1.task_scene
        camera = RigTaskScene.camera(WIDTH, HEIGHT)
        step = EgoAVFlowLivePerceptionStep(
            robot_id="scene-flow",
            calibration_path=str(calibration),
            camera=[camera.fx, camera.fy, camera.cx, camera.cy, WIDTH, HEIGHT],
            query_points=_query_pixels(scene, camera, K),
            integrate_every=0,
            holding_from_jaws=False,  # trossen_arm_sim's jaws close fully: the scene's weld holds the bottle
        )
        step.reset()
        caps = {name: guard.max_step for name, guard in rig.safe.guard.arms.items()}
        errors, agree, held, start_points = [], [], [], None
        false_seen = lost = 0
        for wx_q, z1_q, closed in plan:
            obs = rig.get_observation()
            truth, seen_truth = (a[:K] for a in scene.query_points_marker(camera))
            start_points = truth if start_points is None else start_points
            flow = step({TransitionKey.OBSERVATION: _policy_observation(obs)})[TransitionKey.OBSERVATION][
                FLOW
            ]
            flow = flow[0].numpy()
            seen = flow[:, 3] > 0.5
            both = seen & seen_truth
            errors += np.linalg.norm(flow[both, :3] - truth[both], axis=1).tolist()
            agree += (seen == seen_truth).tolist()
            false_seen += int(np.sum(seen & ~seen_truth))
            lost += int(np.sum(~seen & seen_truth))
            held.append(scene.holding)
            rig_session("scene-flow").gripper_closed = closed  # what the joint-target step records
            # The env's targets are speed-clipped from its previous targets; the guards measure the step
            # from the joints read now, which trail the targets a little: clip under the guards' cap.
            q_now = rig._joints()
            wx_q, z1_q = (
                q_now[arm] + np.clip(q - q_now[arm], -0.95 * caps[arm], 0.95 * caps[arm])
                for arm, q in (("widowx", wx_q), ("z1", z1_q))
            )
            action = {f"widowx.joint_{i}.pos": float(v) for i, v in enumerate(wx_q)}
            action["widowx.gripper.pos"] = 0.0 if closed else rig.config.widowx.gripper_open_m
            action.update({f"z1.{j}.pos": float(v) for j, v in zip(Z1_D435.joint_names, z1_q, strict=True)})
            rig.send_action(action)
            assert rig.last_refusals == []
        carried = np.linalg.norm(truth - start_points, axis=1).min()
    finally:
        rig.disconnect()
    print(
        f"live flow on the rig's task scene: median error {1000 * np.median(errors):.1f} mm over "
        f"{len(errors)} visible points, 90th percentile {1000 * np.percentile(errors, 90):.1f} mm, "
        f"indicator agreement {np.mean(agree):.3f} (seen but hidden {false_seen}, visible but lost "
        f"{lost}); carried {100 * carried:.1f} cm, held {sum(held)} ticks"
    )
    assert sum(held) >= 5 and carried > 0.1  # the rig's WidowX took the bottle out of the shelf
    assert len(errors) >= K * len(plan) // 2
    assert np.median(errors) < FLOW_ERROR_BOUND_M


# ------------------------------------------------------------------------ trained on simulated demos

DEMOS = 3  # simulated demonstrations of TASK (the converter may reject one: its checks are a human's)
TRAIN_STEPS = 50
N_ACTION_STEPS = 4  # replans every fourth tick, so that a short rollout replans several times


@pytest.fixture(scope="session")
def sim_trained_policy(tmp_path_factory):
    """A tiny egoavflow policy trained by ``lerobot-train`` on simulated demonstrations of TASK
    (``egoavflow-sim-demos`` -> ``convert_raw_dir`` -> ``lerobot-train``), once per session.

    Returns ``(pretrained_model folder, dataset root, repo id)``; read-only, copy before editing. The
    sizes are the benchmark's ``--quick`` ones (small preset, 32 wide, two heads): under a minute on
    one core."""
    from lerobot_egoavflow.conversion.dataset_writer import convert_raw_dir

    from lerobot_egoavflow import lerobot_compat
    from lerobot_egoavflow.experiments.stages import console_script, run_logged
    from lerobot_egoavflow.sim.demos import generate_demos

    out = tmp_path_factory.mktemp("sim_trained_policy")
    generate_demos(TASK, DEMOS, out / "raw", seed=0, progress=False)
    repo_id = f"egoavflow/sim_{TASK}"
    report = convert_raw_dir(out / "raw", repo_id, out / "dataset", video=False, progress=False)
    assert report.written, report.failures
    train_dir = out / "train"
    run_logged(
        [
            console_script("lerobot-train"),
            *tiny_train_args(
                out / "dataset",
                train_dir,
                steps=TRAIN_STEPS,
                repo_id=repo_id,
                log_freq=10,
                extra=(
                    f"--policy.n_action_steps={N_ACTION_STEPS}",
                    "--seed=0",
                    "--policy.scheduler_warmup_steps=5",
                ),
            ),
        ],
        out / "train.log",
    )
    assert lerobot_compat.last_training_step(train_dir) == TRAIN_STEPS
    return lerobot_compat.pretrained_model_dir(train_dir), out / "dataset", repo_id


def _view_seeing_every_point(task: str, seed: int, q_widowx: np.ndarray) -> np.ndarray:
    """Z1 joints of the task's viewpoint library from which the D435 sees all N query points at the
    object's start, each with a depth reading at its pixel (the lab's ready pose: every query point
    is annotated in the first frame), the nearest such view."""
    from lerobot_egoavflow.flow3d import robust_depth_at
    from lerobot_egoavflow.hardware.task_scene import RigTaskScene
    from lerobot_egoavflow.sim.viewpoints import viewpoint_library

    scene = RigTaskScene(task, seed)
    scene.pose_widowx(q_widowx, get_robot_config("widowx_ai").gripper_range[1])
    camera = RigTaskScene.camera(WIDTH, HEIGHT)
    best, best_d = None, np.inf
    for q in viewpoint_library(task, arm="widowx_ai").q_z1:
        scene.scene.set_arm_qpos(scene.z1, q)
        scene.scene.forward()
        points, seen = scene.query_points_marker(camera)
        d = float(np.linalg.norm(scene.T_world_cam()[:3, 3] - points.mean(axis=0)))
        if not seen.all() or d >= best_d:
            continue
        _, depth = scene.render(WIDTH, HEIGHT)
        uv = np.asarray(_query_pixels(scene, camera))
        if np.all(np.isfinite(robust_depth_at(np.round(depth * 1000.0)[None] / 1000.0, uv[None])[0])):
            best, best_d = q, d
    assert best is not None, f"no library view of {task} sees every query point"
    return best


JOINT_LINE = re.compile(
    r"deploy-trained widowx joints: target \[([^\]]*)\], sent \[([^\]]*)\], measured \[([^\]]*)\]"
)
TRAINED_TICKS = re.compile(r"deploy-trained tick (\d+)(?: \(replan\))?:")


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_a_policy_trained_on_simulated_demos_drives_the_rig(simulator, sim_trained_policy, tmp_path):
    """The issue's acceptance: a policy trained on simulated demonstrations drives the simulated rig
    through ``lerobot-rollout`` (the WidowX AI through trossen_arm -> trossen_arm_sim on 127.0.0.1, the
    Z1 in MuJoCo in the task's scene, the D435 rendered there, perception live): the ticks complete in
    order, replans are logged, the guards refuse nothing safe, and the WidowX's joints in the
    simulator follow the plan's IK targets."""
    from lerobot_egoavflow.deploy.configure import configure_checkpoint
    from lerobot_egoavflow.experiments.benchmark.stages import demonstration_start_pose
    from lerobot_egoavflow.hardware.task_scene import RigTaskScene
    from lerobot_egoavflow.sim.egoavflow_env import EgoAVFlowEnv

    model, dataset, repo_id = sim_trained_policy
    ckpt = tmp_path / "ckpt"
    shutil.copytree(model, ckpt)
    # The WidowX starts where the benchmark starts it: nearest a typical first hand pose of the demos.
    env = EgoAVFlowEnv(TASK, pixels=False, image_size=(HEIGHT, WIDTH))
    q_wx_ready = env.wx_start_from_pose(demonstration_start_pose(dataset, repo_id)[0])
    # The IK may end on a joint limit (pi/2), which the command line below writes to 5 decimals, just
    # outside it: the rig's guard would refuse that ready pose. A lab's ready pose sits inside the limits.
    wx = get_robot_config("widowx_ai")
    q_wx_ready = np.clip(q_wx_ready, wx.lower + 1e-4, wx.upper - 1e-4)
    q_z1_ready = _view_seeing_every_point(TASK, SEED, q_wx_ready)
    scene = RigTaskScene(TASK, SEED)
    scene.pose_widowx(q_wx_ready, wx.gripper_range[1])
    scene.scene.set_arm_qpos(scene.z1, q_z1_ready)
    scene.scene.forward()
    camera = RigTaskScene.camera(WIDTH, HEIGHT)
    calibration_dir = tmp_path / "calibration"
    _scene_calibration(calibration_dir / "deploy-trained.json")
    configure_checkpoint(
        ckpt,
        robot_id="deploy-trained",
        calibration_path=str(calibration_dir / "deploy-trained.json"),
        camera=[camera.fx, camera.fy, camera.cx, camera.cy, WIDTH, HEIGHT],
        query_points=_query_pixels(scene, camera),
        slow_tick_s=10.0,
        holding_from_jaws=False,  # trossen_arm_sim's jaws close fully: the scene's weld holds the bottle
    )
    cameras = json.dumps({"d435": {"type": "egoavflow_mujoco", "width": WIDTH, "height": HEIGHT}})
    cmd = [
        shutil.which("lerobot-rollout", path=os.path.dirname(sys.executable)) or "lerobot-rollout",
        "--robot.type=egoavflow_rig",
        "--robot.id=deploy-trained",
        f"--robot.calibration_dir={calibration_dir}",
        "--robot.widowx.ip_address=127.0.0.1",
        "--robot.z1.backend=mujoco",
        f"--robot.z1.mujoco_task={TASK}",
        f"--robot.z1.mujoco_task_seed={SEED}",
        f"--robot.widowx_ready_qpos=[{','.join(f'{v:.5f}' for v in q_wx_ready)}]",
        f"--robot.z1_ready_qpos=[{','.join(f'{v:.5f}' for v in q_z1_ready)}]",
        "--robot.log_joints=true",
        f"--robot.cameras={cameras}",
        f"--policy.path={ckpt}",
        "--strategy.type=base",
        "--inference.type=sync",
        "--fps=4",
        "--duration=60",
        "--device=cpu",
        "--return_to_initial_position=false",
        f"--task={env.task_description}",
    ]
    run_env = {**os.environ, "MUJOCO_GL": "egl", "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1"}
    try:
        run = subprocess.run(cmd, capture_output=True, text=True, timeout=360, env=run_env)
    except subprocess.TimeoutExpired as e:
        pytest.fail(f"lerobot-rollout did not finish in 360 s: {(e.stderr or b'')[-3000:]}")
    log = run.stdout + run.stderr
    (tmp_path / "rollout.log").write_text(log)
    assert run.returncode == 0, log[-4000:]
    ticks = [int(t) for t in TRAINED_TICKS.findall(log)]
    assert len(ticks) >= 2 * N_ACTION_STEPS + 1 and ticks == list(range(len(ticks))), log[-4000:]
    assert f"replan at tick {N_ACTION_STEPS}:" in log and f"replan at tick {2 * N_ACTION_STEPS}:" in log
    # The guards refuse nothing safe. Every refusal is checked here from the logged numbers: a plan that
    # brings the arms too close (the distance measured), or a step over the speed cap from where the
    # arm is when the command is sent. The joint targets are within the joint limits and under the
    # cap from the joints measured at the observation by construction; a WidowX that the untrained
    # plans press against trossen_arm_sim's floor (its table) gets pushed away from there during a
    # tick, and the step from where it then is can exceed the cap: refused, as it should be.
    refusals = re.findall(r"refused: ([\w+]+): (\w+): ([^\n]*)", log)
    assert {check for _, check, _ in refusals} <= {"clearance", "velocity"}, refusals
    for _, check, reason in refusals:
        if check == "clearance":
            apart, minimum = map(
                float, re.search(r"arms (-?[\d.]+) mm apart, minimum ([\d.]+) mm", reason).groups()
            )
            assert apart < minimum
    lines = [[np.array(json.loads(f"[{x}]")) for x in groups] for groups in JOINT_LINE.findall(log)]
    assert len(lines) >= len(ticks)  # one per command the rig sent
    targets, sent, measured = (np.stack(a) for a in zip(*lines, strict=True))  # measured: at the send
    cap = 0.25 * np.asarray(get_robot_config("widowx_ai").velocity_limits)  # goal_time_s x the limits
    refused = ~np.all(sent == targets, axis=1)
    too_fast = np.any(np.abs(targets - measured) > cap + 1e-3, axis=1)
    if any(arm == "widowx" and check == "velocity" for arm, check, _ in refusals):
        assert too_fast.any()
    assert not np.any(too_fast & ~refused)  # nothing too fast went through
    # The WidowX in trossen_arm_sim follows the commands that went through: its waist (which no table
    # stops) gets to each target within the tick, and over all joints the arm ends each tick nearer
    # the target than it started.
    passed = ~refused[:-1]
    step = targets[:-1] - measured[:-1]
    moved = measured[1:] - measured[:-1]
    waist = passed & (np.abs(step[:, 0]) > 0.05)
    before = np.linalg.norm(step, axis=1)
    after = np.linalg.norm(targets[:-1] - measured[1:], axis=1)
    moving = passed & (before > 0.02)
    print(
        f"trained policy on the rig: {len(ticks)} ticks, {refused.sum()} commands refused "
        f"({len(refusals)} refusal lines); WidowX waist progress per tick "
        f"{np.median(moved[waist, 0] / step[waist, 0]):.2f} "
        f"({waist.sum()} ticks); distance to the IK targets {np.median(before[moving]):.3f} rad when "
        f"sent, {np.median(after[moving]):.3f} rad a tick later ({moving.sum()} commands); "
        f"log {tmp_path / 'rollout.log'}"
    )
    assert waist.sum() >= 3 and moving.sum() >= 3, "the policy's plans never moved the WidowX"
    # The waist moves the commanded way over the run (how much of a step lands within one tick
    # depends on when the command reaches the simulator, so only the direction is asserted).
    assert np.sum(moved[waist, 0] * np.sign(step[waist, 0])) > 0
    assert np.median(after[moving]) < np.median(before[moving])
    assert np.abs(measured - measured[0]).max() > 0.05
