"""The egoavflow_rig robot: LeRobot-style features, its calibration file, and its CLI configuration."""

from __future__ import annotations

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
