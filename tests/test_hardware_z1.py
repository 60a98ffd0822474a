"""The z1 robot: its MuJoCo backend and camera behind LeRobot's interfaces, and the SDK's absence."""

from __future__ import annotations

import os

import mujoco
import numpy as np
import pytest
from lerobot.cameras import CameraConfig
from lerobot.cameras.utils import make_cameras_from_configs
from lerobot.robots import RobotConfig, make_robot_from_config

from lerobot_egoavflow.hardware import Z1, MujocoCamera, MujocoCameraConfig, Z1Config
from lerobot_egoavflow.plugin import _REGISTERING_MODULES
from lerobot_egoavflow.robots import Z1_D435

os.environ.setdefault("MUJOCO_GL", "egl")


def _action(q):
    return {f"{j}.pos": float(v) for j, v in zip(Z1_D435.joint_names, q, strict=True)}


def test_types_registered_and_built_by_lerobot(tmp_path):
    # The plugin imports lerobot_egoavflow.hardware (as this test module did), which registers them.
    assert "lerobot_egoavflow.hardware" in _REGISTERING_MODULES
    assert {"widowx_ai", "z1"} <= set(RobotConfig.get_known_choices())
    assert "egoavflow_mujoco" in CameraConfig.get_known_choices()
    robot = make_robot_from_config(Z1Config(backend="mujoco", calibration_dir=tmp_path))
    assert isinstance(robot, Z1)
    cams = make_cameras_from_configs({"d435": MujocoCameraConfig()})
    assert isinstance(cams["d435"], MujocoCamera)


def test_missing_sdk_names_it_and_how_to_build(tmp_path):
    robot = Z1(Z1Config(backend="sdk", calibration_dir=tmp_path))
    with pytest.raises(ImportError, match=r"z1_sdk.*unitree_arm_interface.*cmake"):
        robot.connect()
    assert not robot.is_connected


def test_mujoco_backend_reaches_targets_and_refuses_bad_ones(tmp_path):
    robot = Z1(Z1Config(backend="mujoco", calibration_dir=tmp_path))
    robot.connect()
    try:
        obs = robot.get_observation()
        q0 = np.array([obs[f"{j}.pos"] for j in Z1_D435.joint_names])
        np.testing.assert_allclose(q0, Z1_D435.home, atol=1e-6)
        target = Z1_D435.home + np.array([0.3, 0.2, -0.2, 0.1, 0.2, -0.3])
        for s in range(1, 5):
            sent = robot.send_action(_action(Z1_D435.home + (target - Z1_D435.home) * s / 4))
            assert robot.last_refusals == []
        q = np.array([robot.get_observation()[f"{j}.pos"] for j in Z1_D435.joint_names])
        np.testing.assert_allclose(q, target, atol=0.01)
        # joint3 is limited to [-2.88, 0]: a positive target is refused and the last one held.
        sent = robot.send_action(_action([*target[:2], 0.05, *target[3:]]))
        assert [r.check for r in robot.last_refusals] == ["joint_limits"]
        np.testing.assert_allclose([sent[f"{j}.pos"] for j in Z1_D435.joint_names], target)
        # Too fast: 1 rad in one 0.25 s step exceeds 3.14 rad/s.
        robot.send_action(_action(target + np.array([1.0, 0, 0, 0, 0, 0])))
        assert [r.check for r in robot.last_refusals] == ["velocity"]
    finally:
        robot.disconnect()


def test_mujoco_camera_depth_matches_a_ray_cast(tmp_path):
    robot = Z1(Z1Config(backend="mujoco", calibration_dir=tmp_path))
    robot.connect()
    cam = MujocoCamera(MujocoCameraConfig(width=160, height=120))
    try:
        # Tilt the camera down to the floor.
        robot.send_action(_action(Z1_D435.home + np.array([0, 0, 0, 0.6, 0, 0])))
        cam.connect()
        rgb, depth = cam.read(), cam.read_depth()
        assert rgb.shape == (120, 160, 3) and rgb.dtype == np.uint8
        assert depth.shape == (120, 160, 1) and depth.dtype == np.uint16
        model, data, _ = robot.backend.model, robot.backend.data, None
        cam_id = model.camera("d435").id
        origin, R = data.cam_xpos[cam_id].copy(), data.cam_xmat[cam_id].reshape(3, 3)
        geomid = np.zeros(1, dtype=np.int32)
        dist = mujoco.mj_ray(model, data, origin, -R[:, 2], None, 1, -1, geomid)  # along the view axis
        assert 0.1 < dist < 3.0
        centre_mm = depth[59:61, 79:81, 0].astype(float).mean()
        assert centre_mm == pytest.approx(dist * 1000, rel=0.02)
    finally:
        cam.disconnect()
        robot.disconnect()
