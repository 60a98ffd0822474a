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
