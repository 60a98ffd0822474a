"""A headless trossen_arm_sim on 127.0.0.1 for the hardware tests (a context manager for fixtures).

The simulator serves the WidowX AI controller's protocol on fixed ports (TCP 50001, UDP 50000),
bound here to 127.0.0.1 only; a lock file serialises test runs of several checkouts on one machine.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

HOST = "127.0.0.1"
TCP_PORT = 50001
START_TIMEOUT_S = 30.0
TOLERANCE_RAD = 0.01  # the driver's position tolerance (get_joint_limits()[i].position_tolerance)


def port_open(port: int) -> bool:
    try:
        socket.create_connection((HOST, port), timeout=0.2).close()
        return True
    except OSError:
        return False


@contextlib.contextmanager
def running_simulator(tmp_path: Path):
    """A headless trossen_arm_sim on 127.0.0.1, stopped (killed if need be) on exit."""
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
    if port_open(TCP_PORT):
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
        while not port_open(TCP_PORT):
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
