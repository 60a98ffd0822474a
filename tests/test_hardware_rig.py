"""The egoavflow_rig robot: LeRobot-style features, its calibration file, and its CLI configuration."""

from __future__ import annotations

import time

import numpy as np
import pytest
from lerobot.robots import make_robot_from_config

from lerobot_egoavflow.hardware import EgoAVFlowRig, EgoAVFlowRigConfig, MujocoCameraConfig, Z1Config
from lerobot_egoavflow.robots.calibration import RigCalibration


def test_features_follow_lerobot_conventions(tmp_path):
    rig = make_robot_from_config(EgoAVFlowRigConfig(calibration_dir=tmp_path, id="lab"))
    assert isinstance(rig, EgoAVFlowRig)
    obs = rig.observation_features
    assert obs["d435"] == (480, 640, 3) and obs["d435.depth"] == (480, 640, 1)
    scalars = [k for k, v in obs.items() if v is float]
    assert all(k.endswith(".pos") for k in scalars) and len(scalars) == 7 + 6
    assert set(rig.action_features) == set(scalars)
    assert not rig.is_calibrated


def test_reads_its_calibration_from_lerobots_calibration_file(tmp_path):
    T_wx = np.eye(4)
    T_wx[:3, 3] = [0.1, -0.2, 0.0]
    T_z1 = np.eye(4)
    T_z1[:3, 3] = [0.05, -0.7, -0.25]
    RigCalibration(T_wx.tolist(), T_z1.tolist(), np.eye(4).tolist()).save(tmp_path / "lab.json")
    cfg = EgoAVFlowRigConfig(
        calibration_dir=tmp_path,
        id="lab",
        z1=Z1Config(backend="mujoco"),
        cameras={"d435": MujocoCameraConfig()},
    )
    rig = EgoAVFlowRig(cfg)
    assert rig.is_calibrated
    np.testing.assert_allclose(np.reshape(rig.widowx.config.T_marker_base, (4, 4)), T_wx)
    np.testing.assert_allclose(np.reshape(rig.z1.config.T_marker_base, (4, 4)), T_z1)
    np.testing.assert_allclose(rig.T_flange_cam(), np.eye(4))


def test_cli_style_configuration_parses():
    import draccus

    from lerobot_egoavflow.plugin import _REGISTERING_MODULES

    assert "lerobot_egoavflow.hardware" in _REGISTERING_MODULES
    cfg = draccus.parse(
        EgoAVFlowRigConfig,
        args=[
            "--widowx.ip_address=10.0.0.5",
            "--z1.backend=mujoco",
            "--dry_run=true",
            "--min_clearance_m=0.08",
        ],
    )
    assert cfg.widowx.ip_address == "10.0.0.5" and cfg.z1.backend == "mujoco" and cfg.dry_run
    assert cfg.min_clearance_m == pytest.approx(0.08)


@pytest.mark.slow  # two trossen_arm_sim processes, serialised across checkouts by a lock
def test_rig_drives_both_arms_and_holds_both_on_a_refusal(simulator, tmp_path, monkeypatch):
    from lerobot_egoavflow.hardware import WidowXAIConfig
    from lerobot_egoavflow.hardware.widowx_ai import ARM_JOINTS
    from lerobot_egoavflow.robots import Z1_D435

    monkeypatch.setenv("MUJOCO_GL", "egl")
    cfg = EgoAVFlowRigConfig(
        calibration_dir=tmp_path,
        id="sim",
        widowx=WidowXAIConfig(ip_address="127.0.0.1", blocking=True, goal_time_s=0.25),
        z1=Z1Config(backend="mujoco"),
        cameras={"d435": MujocoCameraConfig(width=160, height=120)},
    )
    rig = EgoAVFlowRig(cfg)
    rig.connect()
    try:
        obs = rig.get_observation()
        assert set(obs) == set(rig.observation_features)
        assert obs["d435"].shape == (120, 160, 3) and obs["d435.depth"].shape == (120, 160, 1)
        q_wx = np.array([obs[f"widowx.{j}.pos"] for j in ARM_JOINTS])
        q_z1 = np.array([obs[f"z1.{j}.pos"] for j in Z1_D435.joint_names])
        action = {
            **{f"widowx.{j}.pos": float(v) for j, v in zip(ARM_JOINTS, q_wx + 0.1, strict=True)},
            "widowx.gripper.pos": 0.02,
            **{f"z1.{j}.pos": float(v) for j, v in zip(Z1_D435.joint_names, q_z1 + 0.05, strict=True)},
        }
        rig.send_action(action)
        assert rig.last_refusals == []
        time.sleep(1.0)  # the simulated controller settles after the 0.25 s move
        obs = rig.get_observation()
        np.testing.assert_allclose([obs[f"widowx.{j}.pos"] for j in ARM_JOINTS], q_wx + 0.1, atol=0.01)
        np.testing.assert_allclose([obs[f"z1.{j}.pos"] for j in Z1_D435.joint_names], q_z1 + 0.05, atol=0.01)
        # A Z1 target beyond its joint3 limit: refused, and both arms hold their last safe targets.
        bad = {**action, "z1.joint3.pos": 0.3, "widowx.joint_0.pos": float(q_wx[0] + 0.2)}
        sent = rig.send_action(bad)
        assert [(r.arm, r.check) for r in rig.last_refusals] == [("z1", "joint_limits")]
        assert sent["widowx.joint_0.pos"] == pytest.approx(q_wx[0] + 0.1)
        assert sent["z1.joint3.pos"] == pytest.approx(q_z1[2] + 0.05)
    finally:
        rig.disconnect()
    assert not rig.is_connected
