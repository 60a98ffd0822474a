"""egoavflow-calibrate on rendered board images: the real detector, the solve, the file the rig reads."""

from __future__ import annotations

import json

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from lerobot_egoavflow.board import BoardSpec, draw_board
from lerobot_egoavflow.geometry import make_transform
from lerobot_egoavflow.geometry.camera import PinholeCamera
from lerobot_egoavflow.geometry.se3 import invert_transform, rotation_angle
from lerobot_egoavflow.hardware.calibrate_cli import main
from lerobot_egoavflow.robots import RobotKinematics, get_robot_config
from lerobot_egoavflow.robots.calibration import RigCalibration

CAMERA = PinholeCamera(615.0, 615.0, 320.0, 240.0, 640, 480)


def _write_views(folder, n_views: int, rng: np.random.Generator) -> dict:
    """Board images from Z1 poses looking at it, with a camera mount and bases off the nominal ones."""
    z1, wx = get_robot_config("z1_d435"), get_robot_config("wx250s")
    kin = RobotKinematics(z1)
    T_flange_cam = invert_transform(kin.forward(z1.home, link="link06")[0]) @ kin.forward(z1.home)[0]
    T_flange_cam = T_flange_cam @ make_transform(
        Rotation.from_euler("xyz", [1, -1, 2], degrees=True).as_matrix(), [0.004, -0.003, 0.002]
    )
    T_marker_z1 = z1.T_marker_base @ make_transform(
        Rotation.from_euler("z", 2, degrees=True).as_matrix(), [0.01, -0.02, 0.005]
    )
    board = BoardSpec()
    centre = np.array([*board.size_m, 0.0]) / 2
    az, el, r = rng.uniform(-0.6, 0.6, 60), rng.uniform(0.7, 1.2, 60), rng.uniform(0.35, 0.5, 60)
    eyes = centre + r[:, None] * np.stack([np.sin(az) * np.cos(el), -np.cos(az) * np.cos(el), -np.sin(el)], 1)
    goals = []
    for eye in eyes:
        zc = (centre - eye) / np.linalg.norm(centre - eye)
        xc = np.cross(zc, [0.0, 0.0, -1.0])
        xc /= np.linalg.norm(xc)
        R = (
            np.column_stack([xc, np.cross(zc, xc), zc])
            @ Rotation.from_rotvec(rng.normal(scale=0.12, size=3)).as_matrix()
        )
        goals.append(invert_transform(z1.T_marker_base) @ make_transform(R, eye))
    ik = kin.inverse(np.stack(goals), q_init_bd=np.repeat(z1.home[None], len(goals), axis=0))
    views = []
    for q in ik.q[ik.converged][:n_views]:
        T_cam_marker = invert_transform(T_marker_z1 @ kin.forward(q, link="link06")[0] @ T_flange_cam)
        rgb = draw_board(np.full((480, 640, 3), 128, np.uint8), CAMERA, T_cam_marker, board)
        rgb = np.clip(rgb + rng.normal(scale=3.0, size=rgb.shape), 0, 255).astype(np.uint8)  # sensor noise
        name = f"z1_{len(views):03d}.png"
        cv2.imwrite(str(folder / name), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        views.append({"image": name, "q": q.tolist()})
    # WidowX: its tool point touched to the board's inner corners, from IK at those points.
    kin_wx = RobotKinematics(wx)
    T_marker_wx = wx.T_marker_base @ make_transform(
        Rotation.from_euler("z", -3, degrees=True).as_matrix(), [0.02, 0.01, 0.0]
    )
    p_marker = board.to_cv2().getChessboardCorners().astype(np.float64)
    T_goal = np.repeat(kin_wx.forward(wx.home), len(p_marker), axis=0)
    T_goal[:, :3, 3] = (p_marker - T_marker_wx[:3, 3]) @ T_marker_wx[:3, :3]
    ik_wx = kin_wx.inverse(T_goal, q_init_bd=np.repeat(wx.home[None], len(p_marker), axis=0))
    touches = [
        {"q": q.tolist(), "board_point": p.tolist()}
        for q, p, ok in zip(ik_wx.q, p_marker, ik_wx.converged, strict=True)
        if ok
    ]
    assert len(touches) >= 4
    (folder / "views.json").write_text(
        json.dumps({"camera": CAMERA.to_dict(), "z1_views": views, "widowx_touches": touches})
    )
    return {
        "T_flange_cam": T_flange_cam,
        "T_marker_z1": T_marker_z1,
        "T_marker_wx": T_marker_wx,
        "n": len(views),
    }


def _err(T_est, T_true):
    d = invert_transform(T_true) @ T_est
    return np.linalg.norm(d[:3, 3]) * 1000, np.degrees(rotation_angle(d[:3, :3]))


def test_calibrate_cli_recovers_the_rig_and_writes_the_file(tmp_path, capsys):
    truth = _write_views(tmp_path, 16, np.random.default_rng(11))
    assert truth["n"] == 16
    out = tmp_path / "rig.json"
    assert main([str(tmp_path), "--output", str(out), "--widowx-model", "wx250s"]) == 0
    report = capsys.readouterr().out
    assert "z1_hand_eye: 16 views: RMS" in report and f"saved {out}" in report
    calib = RigCalibration.load(out)
    for name, key, tol in (
        ("T_flange_cam", "T_flange_cam", (2.0, 0.2)),
        ("T_marker_z1_base", "T_marker_z1", (2.0, 0.2)),
        ("T_marker_widowx_base", "T_marker_wx", (2.0, 0.2)),
    ):
        mm, deg = _err(calib.transform(name), truth[key])
        assert mm < tol[0] and deg < tol[1], (name, mm, deg)


def test_calibrate_cli_refuses_too_few_views(tmp_path, capsys):
    _write_views(tmp_path, 5, np.random.default_rng(12))
    out = tmp_path / "rig.json"
    assert main([str(tmp_path), "--output", str(out), "--widowx-model", "wx250s"]) == 2
    err = capsys.readouterr().err
    assert "refused: " in err and "views given, at least 8 are needed" in err
    assert not out.exists()


def test_calibrate_cli_bad_views_file(tmp_path, capsys):
    (tmp_path / "views.json").write_text(json.dumps({"camera": CAMERA.to_dict()}))
    assert main([str(tmp_path), "--output", str(tmp_path / "rig.json")]) == 2
    assert "views.json: field z1_views is missing" in capsys.readouterr().err
