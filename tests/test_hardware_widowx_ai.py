"""The widowx_ai robot through Trossen's unmodified driver against the trossen_arm_sim simulator.

The simulator serves the controller's protocol on fixed ports (TCP 50001, UDP 50000), bound here to
127.0.0.1 only; a lock file serialises test runs of several checkouts on one machine.
"""

from __future__ import annotations

import fcntl
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("trossen_arm")
pytest.importorskip("trossen_arm_sim")

from lerobot_egoavflow.hardware.widowx_ai import (
    ARM_JOINTS,
    RobotConnectionError,
    WidowXAI,
    WidowXAIConfig,
)

HOST = "127.0.0.1"
TCP_PORT = 50001
START_TIMEOUT_S = 30.0
TOLERANCE_RAD = 0.01  # the driver's position tolerance (get_joint_limits()[i].position_tolerance)


def _port_open(port: int) -> bool:
    try:
        socket.create_connection((HOST, port), timeout=0.2).close()
        return True
    except OSError:
        return False


@pytest.fixture
def simulator(tmp_path):
    """A headless trossen_arm_sim on 127.0.0.1, stopped (killed if need be) after the test."""
    lock = open(Path(tempfile.gettempdir()) / "lerobot_egoavflow_trossen_arm_sim.lock", "w")  # noqa: SIM115
    deadline = time.monotonic() + 120.0
    while True:  # another checkout's test may hold the simulator's fixed ports
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
            break
        except BlockingIOError:
            if time.monotonic() > deadline:
                pytest.fail("trossen_arm_sim ports held by another test run for 120 s")
            time.sleep(0.5)
    if _port_open(TCP_PORT):
        pytest.fail(f"port {TCP_PORT} on {HOST} is taken by another program; the simulator needs it")
    log = open(tmp_path / "sim.log", "w")  # noqa: SIM115
    env = {**os.environ, "MUJOCO_GL": "egl"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "trossen_arm_sim", "--host", HOST, "--ws-port", "0"],
        stdout=log,
        stderr=subprocess.STDOUT,
        env=env,
        start_new_session=True,
    )
    try:
        start = time.monotonic()
        while not _port_open(TCP_PORT):
            if proc.poll() is not None:
                pytest.fail(
                    f"trossen_arm_sim exited with {proc.returncode}: {(tmp_path / 'sim.log').read_text()}"
                )
            if time.monotonic() - start > START_TIMEOUT_S:
                pytest.fail(f"trossen_arm_sim did not open {HOST}:{TCP_PORT} within {START_TIMEOUT_S} s")
            time.sleep(0.1)
        yield proc
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        log.close()
        fcntl.flock(lock, fcntl.LOCK_UN)
        lock.close()


def _robot(tmp_path, **kw) -> WidowXAI:
    cfg = WidowXAIConfig(ip_address=HOST, calibration_dir=tmp_path, goal_time_s=0.5, blocking=True, **kw)
    return WidowXAI(cfg)


def _action(q, gripper):
    return {
        **{f"{j}.pos": float(v) for j, v in zip(ARM_JOINTS, q, strict=True)},
        "gripper.pos": float(gripper),
    }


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
    if _port_open(TCP_PORT):
        pytest.skip("a controller answers on 127.0.0.1")
    start = time.monotonic()
    with pytest.raises(RobotConnectionError, match=r"no WidowX AI controller answers at 127\.0\.0\.1"):
        robot.connect()
    assert time.monotonic() - start < 5.0
