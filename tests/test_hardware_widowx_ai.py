"""The widowx_ai robot through Trossen's unmodified driver against the trossen_arm_sim simulator."""

from __future__ import annotations

import os
import signal
import time

import numpy as np
import pytest

pytest.importorskip("trossen_arm")
pytest.importorskip("trossen_arm_sim")

from hardware_sim import HOST, TCP_PORT, TOLERANCE_RAD, port_open

from lerobot_egoavflow.hardware.widowx_ai import (
    ARM_JOINTS,
    RobotConnectionError,
    WidowXAI,
    WidowXAIConfig,
)


def _robot(tmp_path, **kw) -> WidowXAI:
    cfg = WidowXAIConfig(ip_address=HOST, calibration_dir=tmp_path, goal_time_s=0.5, blocking=True, **kw)
    return WidowXAI(cfg)


def _action(q, gripper):
    return {
        **{f"{j}.pos": float(v) for j, v in zip(ARM_JOINTS, q, strict=True)},
        "gripper.pos": float(gripper),
    }


@pytest.mark.slow  # a trossen_arm_sim process, serialised across checkouts by a lock
def test_widowx_ai_reaches_targets_grips_and_disconnects(simulator, tmp_path):
    robot = _robot(tmp_path)
    assert set(robot.observation_features) == {*(f"{j}.pos" for j in ARM_JOINTS), "gripper.pos"}
    robot.connect()
    try:
        target = np.array([0.3, 0.6, 0.5, -0.2, 0.3, 0.4])
        assert robot.move_to(target, robot.gripper_target(1.0), duration_s=2.0)
        obs = robot.get_observation()
        q = np.array([obs[f"{j}.pos"] for j in ARM_JOINTS])
        np.testing.assert_allclose(q, target, atol=TOLERANCE_RAD)
        assert obs["gripper.pos"] == pytest.approx(robot.config.gripper_open_m, abs=0.003)
        assert robot.move_to(target, robot.gripper_target(0.0), duration_s=1.0)
        assert robot.get_observation()["gripper.pos"] == pytest.approx(
            robot.config.gripper_closed_m, abs=0.003
        )
        # A target below joint_2's limit (0 .. 3pi/4) is refused: the arm holds the last safe target.
        held = robot.send_action(_action([0.3, 0.6, -0.05, -0.2, 0.3, 0.4], 0.0))
        assert [r.check for r in robot.last_refusals] == ["joint_limits"]
        np.testing.assert_allclose([held[f"{j}.pos"] for j in ARM_JOINTS], target, atol=1e-9)
        obs = robot.get_observation()
        np.testing.assert_allclose([obs[f"{j}.pos"] for j in ARM_JOINTS], target, atol=TOLERANCE_RAD)
    finally:
        robot.disconnect()
    assert not robot.is_connected
    robot.connect()  # a clean disconnect leaves the controller ready for the next client
    robot.disconnect()


@pytest.mark.slow  # a trossen_arm_sim process, serialised across checkouts by a lock
def test_dry_run_logs_and_does_not_move(simulator, tmp_path, caplog):
    robot = _robot(tmp_path, dry_run=True)
    robot.connect()
    try:
        q0 = np.array([robot.get_observation()[f"{j}.pos"] for j in ARM_JOINTS])
        with caplog.at_level("INFO"):
            robot.send_action(_action(q0 + 0.2, 0.02))
        assert "dry run, not sent" in caplog.text
        time.sleep(0.6)
        q1 = np.array([robot.get_observation()[f"{j}.pos"] for j in ARM_JOINTS])
        np.testing.assert_allclose(q1, q0, atol=TOLERANCE_RAD)
    finally:
        robot.disconnect()


@pytest.mark.slow  # a trossen_arm_sim process, serialised across checkouts by a lock
def test_killed_simulator_gives_a_clear_error_quickly(simulator, tmp_path):
    robot = _robot(tmp_path)
    robot.connect()
    q0 = np.array([robot.get_observation()[f"{j}.pos"] for j in ARM_JOINTS])
    os.killpg(simulator.pid, signal.SIGKILL)
    simulator.wait()
    start = time.monotonic()
    with pytest.raises(
        RobotConnectionError, match=r"127\.0\.0\.1: (set positions|read joint positions) failed"
    ):
        for _ in range(10):
            robot.send_action(_action(q0, 0.02))
    assert time.monotonic() - start < 5.0
    robot.disconnect()
    assert not robot.is_connected


def test_no_controller_gives_a_clear_error(tmp_path):
    robot = WidowXAI(WidowXAIConfig(ip_address=HOST, calibration_dir=tmp_path, timeout_s=1.0))
    if port_open(TCP_PORT):
        pytest.skip("a controller answers on 127.0.0.1")
    start = time.monotonic()
    with pytest.raises(RobotConnectionError, match=r"no WidowX AI controller answers at 127\.0\.0\.1"):
        robot.connect()
    assert time.monotonic() - start < 5.0


def test_workspace_box_needs_a_kinematic_model_and_guards_with_it(tmp_path):
    with pytest.raises(ValueError, match="workspace box needs kinematic_model"):
        WidowXAIConfig(workspace_min=(0, 0, 0), workspace_max=(1, 1, 1), kinematic_model=None)
    # The box is checked on the WidowX AI model's FK (its tool point at home is above z = -0.5).
    cfg = WidowXAIConfig(
        calibration_dir=tmp_path,
        workspace_min=(-1, -1, -1),
        workspace_max=(1, 1, -0.5),
    )
    guard = WidowXAI(cfg).arm_guard()
    (r,) = guard.check(guard.robot_config.home)
    assert r.check == "workspace" and "z =" in r.reason
