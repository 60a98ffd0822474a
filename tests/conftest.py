"""Shared fixtures."""

import os

# MuJoCo's OpenGL renderer (the rig's simulated D435) headless: chosen when mujoco is first imported.
os.environ.setdefault("MUJOCO_GL", "egl")

import pytest
import torch


@pytest.fixture
def single_thread():
    """One torch intra-op thread for the test (small tensors on a shared 2-core machine), restored after."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="session")
def raw_template(tmp_path_factory):
    """The conversion tests' synthetic raw folder (``raw_template.py``), written once per session.

    Read-only: a test copies episodes out of it (``raw_template.copy_raw``) before changing them."""
    from raw_template import write_raw_template

    return write_raw_template(tmp_path_factory.mktemp("raw_template"))


@pytest.fixture
def simulator(tmp_path):
    """trossen-arm-sim serving the WidowX AI's wire protocol on 127.0.0.1 (tests/hardware_sim.py)."""
    pytest.importorskip("trossen_arm")
    pytest.importorskip("trossen_arm_sim")
    from hardware_sim import running_simulator

    with running_simulator(tmp_path) as proc:
        yield proc
