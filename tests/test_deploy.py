"""The EgoAVFlow policy on the egoavflow_rig: the rig steps of ``processor_egoavflow`` against known
answers (the simulation's own features, forward kinematics), and the whole loop through
``lerobot-rollout`` with the WidowX AI on trossen_arm_sim, the Z1 in MuJoCo and the D435 rendered."""

from __future__ import annotations

import json
import logging
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from lerobot.processor import TransitionKey
from lerobot_egoavflow.policies.egoavflow.processor_egoavflow import (
    RIG_JOINT_FEATURES,
    EgoAVFlowJointTargetsStep,
    EgoAVFlowLivePerceptionStep,
    RigTick,
    finish_rig_tick,
    rig_session,
)

from lerobot_egoavflow.features import CAMERA_POSE, DEPTH, FLOW, STATE
from lerobot_egoavflow.geometry.camera import PinholeCamera
from lerobot_egoavflow.geometry.pose_vector import camera_pose9_from_transform, gripper_pose10_from_transform
from lerobot_egoavflow.geometry.se3 import invert_transform, make_transform
from lerobot_egoavflow.robots import Z1_D435, RobotKinematics, get_robot_config
from lerobot_egoavflow.robots.calibration import RigCalibration

FIXTURE = Path(__file__).parent / "fixtures" / "egoavflow_tiny"


def _nominal_T_flange_cam() -> np.ndarray:
    kin = RobotKinematics(Z1_D435)
    return invert_transform(kin.forward(Z1_D435.home, link="link06")[0]) @ kin.forward(Z1_D435.home)[0]


def _write_calibration(path: Path, T_wx: np.ndarray, T_z1: np.ndarray, T_flange_cam: np.ndarray) -> Path:
    return RigCalibration(T_wx.tolist(), T_z1.tolist(), T_flange_cam.tolist()).save(path)


def test_rig_feature_order_is_the_rigs(tmp_path):
    from lerobot_egoavflow.hardware import EgoAVFlowRig, EgoAVFlowRigConfig

    rig = EgoAVFlowRig(EgoAVFlowRigConfig(calibration_dir=tmp_path, id="lab"))
    scalars = [k for k, v in rig.observation_features.items() if v is float]
    assert tuple(scalars) == RIG_JOINT_FEATURES
    assert tuple(k for k in rig.action_features) == RIG_JOINT_FEATURES


def _rig_observation(env, gripper_m: float) -> dict:
    """What lerobot-rollout hands the preprocessor for the sim env's current frame (the rig's layout)."""
    data = env.scene.data
    q = np.concatenate([data.qpos[env.wx.qpos_adr], [gripper_m], data.qpos[env.z1.qpos_adr]])
    rgb, depth, _ = env._ego.render(data, env.T_world_cam(), env.z1.camera_housing_body)
    depth_mm = np.clip(np.round(depth * 1000.0), 0, 65535).astype(np.uint16)
    return {
        STATE: torch.as_tensor(q, dtype=torch.float32)[None],
        "observation.images.d435": torch.as_tensor(rgb).permute(2, 0, 1)[None].float() / 255.0,
        "observation.images.d435.depth": torch.as_tensor(depth_mm[None, None]),
    }


def test_live_perception_step_gives_the_sim_envs_features(tmp_path):
    """On the sim env's frames: state and camera pose equal the env's own (FK + calibration), the flow
    follows the env's truth where the point is visible, and the arm-masked depth goes to the policy."""
    from lerobot_egoavflow.geometry.se3 import transform_points
    from lerobot_egoavflow.sim.egoavflow_env import EgoAVFlowEnv

    env = EgoAVFlowEnv("spray", pixels=False, image_size=(120, 160))
    obs, _ = env.reset(seed=1000)
    calibration = _write_calibration(
        tmp_path / "sim.json", env.wx.T_marker_base, env.z1.T_marker_base, _nominal_T_flange_cam()
    )
    points = env.task_spec.points_world(env.object_pose_world())[: env.task_spec.n_object_points]
    uv, _ = env.camera.project(transform_points(np.linalg.inv(env.T_world_cam()), points))
    cam = env.camera
    step = EgoAVFlowLivePerceptionStep(
        robot_id="deploy-test-sim",
        calibration_path=str(calibration),
        camera=[cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height],
        query_points=uv.tolist(),
        integrate_every=2,
    )
    step.reset()
    errors, depth_ticks = [], []
    for t in range(3):
        out = step({TransitionKey.OBSERVATION: _rig_observation(env, 0.04)})[TransitionKey.OBSERVATION]
        np.testing.assert_allclose(out[STATE][0].numpy(), obs["agent_pos"], atol=1e-4)
        np.testing.assert_allclose(out[CAMERA_POSE][0].numpy(), obs["camera_pose"], atol=1e-4)
        flow = out[FLOW][0].numpy()
        truth = obs["flow"][: len(uv)]
        both = (flow[:, 3] > 0.5) & (truth[:, 3] > 0.5)
        errors += np.linalg.norm(flow[both, :3] - truth[both, :3], axis=1).tolist()
        assert "observation.images.d435" not in out
        depth_ticks.append(DEPTH in out)
        session = rig_session("deploy-test-sim")
        assert session.tick.index == t and session.tick.replan == (t == 0)
        session.tick = None
        # The gripper holds its pose, the camera moves 1 cm sideways per step.
        camera_pose = obs["camera_pose"] + np.r_[0.01, 0.0, 0.0, np.zeros(6)]
        obs, *_ = env.step(np.concatenate([obs["agent_pos"], camera_pose]))
    np.testing.assert_allclose(session.T_link_cam, np.eye(4), atol=1e-9)  # the hand-eye re-expressed
    assert len(errors) >= 6 and np.median(errors) < 0.01
    assert depth_ticks == [True, True, False]  # the first tick, then halfway between replans


def test_steps_pass_training_and_eval_data_through():
    pre, post = (
        EgoAVFlowLivePerceptionStep(robot_id="deploy-test-none"),
        EgoAVFlowJointTargetsStep(robot_id="deploy-test-none"),
    )
    batch = {STATE: torch.zeros(1, 10), FLOW: torch.zeros(1, 5, 4), CAMERA_POSE: torch.zeros(1, 9)}
    assert pre({TransitionKey.OBSERVATION: batch})[TransitionKey.OBSERVATION] is batch
    action = torch.zeros(1, 19)
    assert post({TransitionKey.ACTION: action})[TransitionKey.ACTION] is action


def test_live_perception_step_refuses_a_state_that_is_not_the_rigs():
    step = EgoAVFlowLivePerceptionStep(robot_id="deploy-test-bad", camera=[100, 100, 80, 60, 160, 120])
    obs = {
        STATE: torch.zeros(1, 7),
        "observation.images.d435": torch.zeros(1, 3, 120, 160),
        "observation.images.d435.depth": torch.zeros(1, 1, 120, 160, dtype=torch.uint16),
    }
    with pytest.raises(ValueError, match=r"has 7 values, expected the egoavflow_rig's 13"):
        step({TransitionKey.OBSERVATION: obs})
    obs[STATE] = torch.zeros(1, 13)
    with pytest.raises(ValueError, match="no query points"):
        step({TransitionKey.OBSERVATION: obs})


def _session_with_tick(robot_id: str, tmp_path: Path, q_wx: np.ndarray, q_z1: np.ndarray, T_flange_cam):
    wx, z1 = get_robot_config("widowx_ai"), Z1_D435
    calibration = _write_calibration(
        tmp_path / f"{robot_id}.json", wx.T_marker_base, z1.T_marker_base, T_flange_cam
    )
    step = EgoAVFlowLivePerceptionStep(robot_id=robot_id, calibration_path=str(calibration))
    session = step._session()
    session.tick = RigTick(0, time.perf_counter(), q_wx, q_z1, 0.01, 1.0, True)
    return session


def test_joint_targets_reach_the_planned_poses(tmp_path, caplog):
    """A plan made by FK of known joints: IK from nearby measured joints lands on the planned poses
    (a calibrated hand-eye off the model's mount included); the gripper command maps to the carriages."""
    wx, z1 = get_robot_config("widowx_ai"), Z1_D435
    q_wx_goal = wx.home + np.array([0.10, -0.05, 0.08, 0.05, -0.06, 0.1])
    q_z1_goal = z1.home + np.array([0.05, 0.05, -0.05, 0.05, 0.05, -0.05])
    T_flange_cam = _nominal_T_flange_cam() @ make_transform(np.eye(3), np.array([0.005, -0.003, 0.01]))
    session = _session_with_tick("deploy-test-ik", tmp_path, q_wx_goal + 0.03, q_z1_goal - 0.03, T_flange_cam)
    kin_wx, kin_z1 = RobotKinematics(wx), RobotKinematics(z1)
    T_tool_gripper = make_transform(np.eye(3), np.array([-0.04, 0.0, 0.0]))
    T_marker_gripper = wx.T_marker_base @ kin_wx.forward(q_wx_goal)[0] @ T_tool_gripper
    T_marker_cam = z1.T_marker_base @ kin_z1.forward(q_z1_goal, link="link06")[0] @ T_flange_cam
    action = np.concatenate(
        [gripper_pose10_from_transform(T_marker_gripper, 1.0), camera_pose9_from_transform(T_marker_cam)]
    )
    step = EgoAVFlowJointTargetsStep(robot_id="deploy-test-ik", gripper_closed_m=0.005)
    plan = SimpleNamespace(reward=torch.tensor([0.625]))
    session.step.attach_policy(SimpleNamespace(last_plan=plan))  # as egoavflow-deploy does
    caplog.set_level(logging.INFO, logger="lerobot_egoavflow.policies.egoavflow.processor_egoavflow")
    out = step({TransitionKey.ACTION: torch.as_tensor(action, dtype=torch.float32)[None]})[
        TransitionKey.ACTION
    ]
    q = out[0].double().numpy()
    assert q.shape == (13,) and q[6] == pytest.approx(0.005)
    T_wx = wx.T_marker_base @ kin_wx.forward(q[:6])[0] @ T_tool_gripper
    T_cam = z1.T_marker_base @ kin_z1.forward(q[7:], link="link06")[0] @ T_flange_cam
    for T, T_goal in ((T_wx, T_marker_gripper), (T_cam, T_marker_cam)):
        np.testing.assert_allclose(T[:3, 3], T_goal[:3, 3], atol=2e-3)
        np.testing.assert_allclose(T[:3, :3], T_goal[:3, :3], atol=2e-2)
    assert session.tick.ik_s is not None and session.tick.unreachable == ()
    assert session.gripper_closed == 1.0
    assert "replan at tick 0: plan visibility reward 0.625" in caplog.text
    timing = finish_rig_tick("deploy-test-ik", 0.001, 0.002)
    assert timing["send_s"] == 0.002 and session.tick is None
    assert re.search(
        r"deploy-test-ik tick 0 \(replan\): observe 1 ms, perception 10 ms, .* send 2 ms", caplog.text
    )
    assert finish_rig_tick("deploy-test-ik", 0.001, 0.002) is None  # nothing in flight


def test_the_replan_log_names_the_swapped_plan_and_its_background_time(tmp_path, caplog):
    """With background replanning the replan line is logged at the tick the plan came in (not at
    t mod H = 0) and reads that plan's reward, not the latest one computed."""
    wx, z1 = get_robot_config("widowx_ai"), Z1_D435
    session = _session_with_tick("deploy-test-bg", tmp_path, wx.home, z1.home, _nominal_T_flange_cam())
    session.tick = RigTick(14, time.perf_counter(), wx.home, z1.home, 0.01, 1.0, replan=False)
    replanner = SimpleNamespace(
        plan=SimpleNamespace(reward=torch.tensor([0.75])),
        last={"swapped_tick": 14.0, "started_tick": 7.0, "seconds": 1.23, "late_ticks": 2.0, "waited": 0.0},
    )
    newest = SimpleNamespace(reward=torch.tensor([0.1]))
    session.step.attach_policy(SimpleNamespace(replanner=replanner, last_plan=newest))
    action = np.concatenate(
        [
            gripper_pose10_from_transform(wx.T_marker_base @ RobotKinematics(wx).forward(wx.home)[0], 0.0),
            camera_pose9_from_transform(z1.T_marker_base @ RobotKinematics(z1).forward(z1.home)[0]),
        ]
    )
    caplog.set_level(logging.INFO, logger="lerobot_egoavflow.policies.egoavflow.processor_egoavflow")
    EgoAVFlowJointTargetsStep(robot_id="deploy-test-bg")(
        {TransitionKey.ACTION: torch.as_tensor(action)[None]}
    )
    assert session.tick.replan
    assert (
        "replan at tick 14: plan visibility reward 0.750" in caplog.text
        and "computed in 1.23 s in the background from tick 7, 2 tick(s) late" in caplog.text
    )


def test_a_rerun_recording_on_request(tmp_path):
    pytest.importorskip("rerun")
    wx, z1 = get_robot_config("widowx_ai"), Z1_D435
    session = _session_with_tick("deploy-test-rerun", tmp_path, wx.home, z1.home, _nominal_T_flange_cam())
    session.step.rerun_path = str(tmp_path / "run.rrd")
    action = np.concatenate(
        [
            gripper_pose10_from_transform(wx.T_marker_base @ RobotKinematics(wx).forward(wx.home)[0], 0.0),
            camera_pose9_from_transform(z1.T_marker_base @ RobotKinematics(z1).forward(z1.home)[0]),
        ]
    )
    EgoAVFlowJointTargetsStep(robot_id="deploy-test-rerun")(
        {TransitionKey.ACTION: torch.as_tensor(action)[None]}
    )
    finish_rig_tick("deploy-test-rerun", 0.001, 0.002)
    session.recording.flush()
    assert (tmp_path / "run.rrd").stat().st_size > 0


def test_joint_targets_stay_under_the_guards_step_cap(tmp_path):
    wx, z1 = get_robot_config("widowx_ai"), Z1_D435
    q_wx_now, q_z1_now = wx.home.copy(), z1.home.copy()
    session = _session_with_tick("deploy-test-cap", tmp_path, q_wx_now, q_z1_now, _nominal_T_flange_cam())
    q_far = wx.home + np.array([1.2, 0.4, -0.3, 0.5, 0.6, -0.8])
    T_marker_gripper = wx.T_marker_base @ RobotKinematics(wx).forward(q_far)[0]
    action = np.concatenate(
        [
            gripper_pose10_from_transform(T_marker_gripper, 0.0),
            camera_pose9_from_transform(z1.T_marker_base @ RobotKinematics(z1).forward(z1.home)[0]),
        ]
    )
    step = EgoAVFlowJointTargetsStep(robot_id="deploy-test-cap")
    q = step({TransitionKey.ACTION: torch.as_tensor(action)[None]})[TransitionKey.ACTION][0].double().numpy()
    cap = 0.8 * 0.25 * np.asarray(wx.velocity_limits)
    assert np.all(np.abs(q[:6] - q_wx_now) <= cap + 1e-6)
    assert np.abs(q[:6] - q_wx_now).max() == pytest.approx(cap.max(), rel=1e-5)  # it did have to cap
    np.testing.assert_allclose(q[7:], q_z1_now, atol=0.02)
    assert q[6] == pytest.approx(0.04) and session.gripper_closed == 0.0


def test_new_checkpoints_carry_the_rig_steps_and_they_round_trip(tmp_path):
    from lerobot.processor import PolicyProcessorPipeline
    from lerobot_egoavflow.policies.egoavflow import EgoAVFlowConfig, make_egoavflow_pre_post_processors

    from lerobot_egoavflow.deploy.configure import configure_checkpoint

    cfg = EgoAVFlowConfig(preset="small", n_action_steps=6)
    cfg.input_features = json.loads((FIXTURE / "config.json").read_text())["input_features"]
    pre, post = make_egoavflow_pre_post_processors(cfg)
    assert isinstance(pre.steps[0], EgoAVFlowLivePerceptionStep)
    assert isinstance(post.steps[-1], EgoAVFlowJointTargetsStep)
    assert pre.steps[0].n_action_steps == 6 and pre.steps[0].camera[4:] == [640, 480]
    # An older checkpoint without them gets them from egoavflow-deploy-config.
    ckpt = tmp_path / "ckpt"
    shutil.copytree(FIXTURE, ckpt)
    configure_checkpoint(ckpt, robot_id="lab", query_points=[[10.0, 20.0], [30.0, 40.0]], rerun_path="r.rrd")
    loaded = PolicyProcessorPipeline.from_pretrained(ckpt, config_filename="policy_preprocessor.json")
    step = loaded.steps[0]
    assert isinstance(step, EgoAVFlowLivePerceptionStep)
    assert step.robot_id == "lab" and step.query_points == [[10.0, 20.0], [30.0, 40.0]]
    assert step.n_action_steps == 4 and step.camera[4:] == [32, 24]  # the checkpoint's own settings
    post_json = json.loads((ckpt / "policy_postprocessor.json").read_text())
    assert [s["registry_name"] for s in post_json["steps"]][-1] == "egoavflow_joint_targets"
    configure_checkpoint(ckpt, integrate_every=0)  # a second call edits, keeps the rest
    step = PolicyProcessorPipeline.from_pretrained(ckpt, config_filename="policy_preprocessor.json").steps[0]
    assert step.integrate_every == 0 and step.robot_id == "lab"
    with pytest.raises(ValueError, match="unknown setting"):
        configure_checkpoint(ckpt, query_pointz=[[1, 2]])


def test_egoavflow_deploy_config_sets_the_background_replanning_lead(tmp_path):
    from lerobot.configs import PreTrainedConfig

    from lerobot_egoavflow.deploy.configure import main

    ckpt = tmp_path / "ckpt"
    shutil.copytree(FIXTURE, ckpt)
    main([str(ckpt), "--replan-lead", "2"])
    assert PreTrainedConfig.from_pretrained(ckpt).replan_lead_steps == 2
    # The tiny policy's horizon 8 and H = 4 leave room for a lead of 3 at most: refused, file unchanged.
    with pytest.raises(ValueError, match=r"config.json: field replan_lead_steps = 4 refused"):
        main([str(ckpt), "--replan-lead", "4"])
    assert PreTrainedConfig.from_pretrained(ckpt).replan_lead_steps == 2
    main([str(ckpt), "--replan-lead", "none"])
    assert PreTrainedConfig.from_pretrained(ckpt).replan_lead_steps is None


def test_egoavflow_deploy_takes_lerobot_rollouts_arguments(monkeypatch, capsys):
    from lerobot_egoavflow.deploy import rollout

    monkeypatch.setattr(sys, "argv", ["egoavflow-deploy", "--help"])
    with pytest.raises(SystemExit) as exit_info:
        rollout.deploy()
    assert exit_info.value.code == 0
    assert "--strategy" in capsys.readouterr().out


# ------------------------------------------------------------------------------------ end to end


ROLLOUT_TICKS = re.compile(r"deploy-sim tick (\d+)(?: \(replan\))?:")


@pytest.mark.slow
@pytest.mark.timeout(420)
def test_lerobot_rollout_drives_the_simulated_rig(simulator, tmp_path):
    """``lerobot-rollout --robot.type=egoavflow_rig``: the tiny policy (trained on simulated
    demonstrations' features), perception live on the rendered D435, both arms commanded every tick
    within the guards; then the rig refuses a bad command."""
    from lerobot_egoavflow.deploy.configure import configure_checkpoint
    from lerobot_egoavflow.hardware import (
        EgoAVFlowRig,
        EgoAVFlowRigConfig,
        MujocoCameraConfig,
        WidowXAIConfig,
        Z1Config,
    )

    calibration_dir = tmp_path / "calibration"
    wx = get_robot_config("widowx_ai")
    _write_calibration(
        calibration_dir / "deploy-sim.json", wx.T_marker_base, Z1_D435.T_marker_base, _nominal_T_flange_cam()
    )
    ckpt = tmp_path / "ckpt"
    shutil.copytree(FIXTURE, ckpt)
    width, height = 160, 120
    # The MuJoCo D435 (hardware/z1.py): vertical field of view 2 atan(240 / 615), centred.
    f = 0.5 * height * 615.0 / 240.0
    cam = PinholeCamera(f, f, width / 2, height / 2, width, height)
    # Five points on the floor (the simulated Z1's MuJoCo scene holds the arm and a plain floor), in view
    # from the ready pose below, 0.4-0.8 m away.
    uv = [[40.0, 60.0], [80.0, 60.0], [120.0, 60.0], [60.0, 90.0], [100.0, 90.0]]
    configure_checkpoint(
        ckpt,
        robot_id="deploy-sim",
        calibration_path=str(calibration_dir / "deploy-sim.json"),
        camera=[cam.fx, cam.fy, cam.cx, cam.cy, width, height],
        query_points=uv,
        slow_tick_s=10.0,
    )
    cameras = json.dumps({"d435": {"type": "egoavflow_mujoco", "width": width, "height": height}})
    # The first replan builds the policy's view planner (several seconds on two busy cores).
    duration_s = 60
    cmd = [
        shutil.which("lerobot-rollout", path=os.path.dirname(sys.executable)) or "lerobot-rollout",
        "--robot.type=egoavflow_rig",
        "--robot.id=deploy-sim",
        f"--robot.calibration_dir={calibration_dir}",
        "--robot.widowx.ip_address=127.0.0.1",
        "--robot.z1.backend=mujoco",
        "--robot.z1_ready_qpos=[0.0,0.785,-0.261,0.277,0.0,0.0]",
        f"--robot.cameras={cameras}",
        f"--policy.path={ckpt}",
        "--strategy.type=base",
        "--inference.type=sync",
        "--fps=4",
        f"--duration={duration_s}",
        "--device=cpu",
        "--return_to_initial_position=false",
    ]
    env = {**os.environ, "MUJOCO_GL": "egl", "OMP_NUM_THREADS": "1"}
    try:
        run = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env)
    except subprocess.TimeoutExpired as e:
        pytest.fail(f"lerobot-rollout did not finish in 300 s: {(e.stderr or b'')[-3000:]}")
    log = run.stdout + run.stderr
    assert run.returncode == 0, log[-4000:]
    ticks = [int(t) for t in ROLLOUT_TICKS.findall(log)]
    assert len(ticks) >= 6 and ticks == list(range(len(ticks))), log[-4000:]
    assert "(replan)" in log and "replan at tick 4" in log
    phases = ("observe", "perception", "policy", "IK", "send", "total")
    ms = np.array(re.findall(", ".join(rf"{p} (\d+) ms" for p in phases), log), dtype=float)
    print("median tick, ms:", dict(zip(phases, np.median(ms[1:], axis=0).tolist(), strict=True)))
    # No safe command is refused: the joint targets are within the limits and under the step cap by
    # construction. The tiny policy's plans may bring the arms too close: those the rig refuses, with
    # the distance it measured.
    refusals = re.findall(r"refused: ([\w+]+): (\w+): ([^\n]*)", log)
    assert [r for r in refusals if r[1] != "clearance"] == []
    for _, _, reason in refusals:
        apart, minimum = map(
            float, re.match(r"arms (-?[\d.]+) mm apart, minimum ([\d.]+) mm", reason).groups()
        )
        assert apart < minimum
    # The guards still hold on the same simulated rig: a Z1 target past its joint limit is refused.
    rig = EgoAVFlowRig(
        EgoAVFlowRigConfig(
            calibration_dir=calibration_dir,
            id="deploy-sim",
            widowx=WidowXAIConfig(ip_address="127.0.0.1"),
            z1=Z1Config(backend="mujoco"),
            cameras={"d435": MujocoCameraConfig(width=width, height=height)},
        )
    )
    rig.connect()
    try:
        obs = rig.get_observation()
        bad = {k: float(obs[k]) for k in RIG_JOINT_FEATURES}
        for j, lo, hi in zip(wx.joint_names, wx.lower, wx.upper, strict=True):  # the measured rest pose
            bad[f"widowx.{j}.pos"] = float(np.clip(bad[f"widowx.{j}.pos"], lo, hi))  # may sit 1e-4 outside
        bad["z1.joint3.pos"] = 0.3
        rig.send_action(bad)
        assert [(r.arm, r.check) for r in rig.last_refusals] == [("z1", "joint_limits")]
    finally:
        rig.disconnect()
