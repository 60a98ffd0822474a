"""Extrinsic calibration: known hand-eye and base transforms recovered from noisy board detections."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lerobot_egoavflow.board import BoardSpec
from lerobot_egoavflow.geometry import make_transform
from lerobot_egoavflow.geometry.se3 import invert_transform, rotation_angle
from lerobot_egoavflow.robots import RobotKinematics, get_robot_config
from lerobot_egoavflow.robots.calibration import (
    BoardObservations,
    CalibrationError,
    RigCalibration,
    calibrate_base_from_points,
    calibrate_robot_world,
    check_views,
)

K = np.array([[615.0, 0.0, 320.0], [0.0, 615.0, 240.0], [0.0, 0.0, 1.0]])  # a D435's colour camera
FLANGE = "link06"


def _perturbed(T: np.ndarray, rng: np.random.Generator, metres: float, degrees: float) -> np.ndarray:
    dR = Rotation.from_rotvec(rng.normal(size=3) / np.sqrt(3) * np.radians(degrees)).as_matrix()
    return T @ make_transform(dR, rng.normal(size=3) / np.sqrt(3) * metres)


def _errors(T_est: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    """Translation (mm) and rotation (deg) between two poses."""
    d = invert_transform(T_true) @ T_est
    return float(np.linalg.norm(d[:3, 3]) * 1000), float(np.degrees(rotation_angle(d[:3, :3])))


@pytest.fixture(scope="module")
def z1_scene():
    """A Z1 whose true base and camera mount differ from the nominal ones, and views of the board."""
    cfg = get_robot_config("z1_d435")
    kin = RobotKinematics(cfg)
    rng = np.random.default_rng(7)
    T_flange_cam_nominal = invert_transform(kin.forward(cfg.home, link=FLANGE)[0]) @ kin.forward(cfg.home)[0]
    T_flange_cam = _perturbed(T_flange_cam_nominal, rng, 0.005, 2.0)
    T_marker_base = _perturbed(cfg.T_marker_base, rng, 0.02, 2.0)
    board = BoardSpec()
    corners_k3 = board.to_cv2().getChessboardCorners().astype(np.float64)
    # Camera poses looking at the board centre from above its near side, reached by IK (with the
    # nominal mount, so the true camera looks slightly off-centre); kept where all corners are seen.
    centre = np.array([*board.size_m, 0.0]) / 2
    T_base_marker = invert_transform(cfg.T_marker_base)
    n = 60
    az, el, r = rng.uniform(-0.6, 0.6, n), rng.uniform(0.6, 1.2, n), rng.uniform(0.35, 0.55, n)
    eye_n3 = centre + r[:, None] * np.stack(
        [np.sin(az) * np.cos(el), -np.cos(az) * np.cos(el), -np.sin(el)], axis=1
    )
    goals = []
    for eye in eye_n3:
        z = (centre - eye) / np.linalg.norm(centre - eye)
        x = np.cross(z, [0.0, 0.0, -1.0])
        x /= np.linalg.norm(x)
        R_marker_cam = np.column_stack([x, np.cross(z, x), z])
        R_marker_cam = R_marker_cam @ Rotation.from_rotvec(rng.normal(scale=0.15, size=3)).as_matrix()
        goals.append(T_base_marker @ make_transform(R_marker_cam, eye))
    ik = kin.inverse(np.stack(goals), q_init_bd=np.repeat(cfg.home[None], n, axis=0))
    views_bf, views_cm, pixels = [], [], []
    for q in ik.q[ik.converged]:
        if len(views_bf) == 20:
            break
        T_bf = kin.forward(q, link=FLANGE)[0]
        T_cam_marker = invert_transform(T_marker_base @ T_bf @ T_flange_cam)
        p = corners_k3 @ T_cam_marker[:3, :3].T + T_cam_marker[:3, 3]
        if np.any(p[:, 2] < 0.15):
            continue
        uv = p[:, :2] / p[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2]
        if np.any(uv < 0) or np.any(uv > [640, 480]):
            continue
        uv_noisy = uv + rng.normal(scale=0.3, size=uv.shape)  # corner detection noise, pixels
        ok, rvec, tvec = cv2.solvePnP(corners_k3, uv_noisy, K, np.zeros(5), flags=cv2.SOLVEPNP_IPPE)
        assert ok
        rvec, tvec = cv2.solvePnPRefineLM(corners_k3, uv_noisy, K, np.zeros(5), rvec, tvec)
        views_bf.append(T_bf)
        views_cm.append(make_transform(cv2.Rodrigues(rvec)[0], tvec.reshape(3)))
        pixels.append(uv_noisy)
    assert len(views_bf) == 20
    return {
        "T_flange_cam": T_flange_cam,
        "T_marker_base": T_marker_base,
        "T_base_flange": np.stack(views_bf),
        "T_cam_marker": np.stack(views_cm),
        "corners": BoardObservations(K, [corners_k3] * len(pixels), pixels),
    }


def test_hand_eye_and_base_recovered_within_2mm_and_0p2deg(z1_scene):
    result = calibrate_robot_world(
        z1_scene["T_base_flange"], z1_scene["T_cam_marker"], corners=z1_scene["corners"]
    )
    mm, deg = _errors(result.T_flange_sensor, z1_scene["T_flange_cam"])
    assert mm < 2.0 and deg < 0.2, (mm, deg)
    mm, deg = _errors(result.T_marker_base, z1_scene["T_marker_base"])
    assert mm < 2.0 and deg < 0.2, (mm, deg)
    # The residual report explains the views to the noise level of the detections, not exactly.
    assert 0.0 < result.residuals.rms_mm < 5.0
    assert "20 views" in result.residuals.report()


def test_too_few_views_refused(z1_scene):
    with pytest.raises(CalibrationError, match="5 views given, at least 8"):
        calibrate_robot_world(z1_scene["T_base_flange"][:5], z1_scene["T_cam_marker"][:5])


def test_too_similar_views_refused(z1_scene):
    T = z1_scene["T_base_flange"]
    same = np.repeat(T[:1], 10, axis=0)
    same[:, :3, 3] += np.linspace(0, 0.2, 10)[:, None]  # translations only
    with pytest.raises(CalibrationError, match=r"rotations differ by at most 0\.0 deg"):
        check_views(same)
    one_axis = np.stack(
        [
            T[0] @ make_transform(Rotation.from_euler("z", a).as_matrix(), [0, 0, 0])
            for a in np.linspace(0, 1.0, 10)
        ]
    )
    one_axis[:, :3, 3] += np.linspace(0, 0.2, 10)[:, None]
    with pytest.raises(CalibrationError, match="about one axis only"):
        check_views(one_axis)


def test_base_from_touched_points():
    rng = np.random.default_rng(3)
    T_true = _perturbed(get_robot_config("wx250s").T_marker_base, rng, 0.02, 3.0)
    board = BoardSpec()
    p_marker = board.to_cv2().getChessboardCorners().astype(np.float64)
    p_base = (p_marker - T_true[:3, 3]) @ T_true[:3, :3]  # T_true^-1 applied to the points
    fit = calibrate_base_from_points(p_base + rng.normal(scale=0.0005, size=p_base.shape), p_marker)
    # The board points come back to within their touch noise; the base origin, 0.2 m off the
    # board's plane, is less determined (an in-plane fit's rotation error acts on that lever).
    p_fit = p_base @ fit.T_marker_base[:3, :3].T + fit.T_marker_base[:3, 3]
    assert np.abs(p_fit - p_marker).max() < 1.5e-3
    mm, deg = _errors(fit.T_marker_base, T_true)
    assert mm < 5.0 and deg < 0.5, (mm, deg)
    assert max(fit.residuals_mm) < 2.0
    with pytest.raises(CalibrationError, match="too close to a line"):
        calibrate_base_from_points(p_base[[0, 2, 4, 6]], p_marker[[0, 2, 4, 6]])


def test_rig_calibration_round_trip_and_bad_file(tmp_path):
    eye = np.eye(4).tolist()
    calib = RigCalibration(eye, eye, eye, residuals={"z1": "ok"})
    path = calib.save(tmp_path / "rig.json")
    assert RigCalibration.load(path) == calib
    bad = tmp_path / "bad.json"
    bad.write_text(path.read_text().replace('"T_flange_cam": [', '"T_flange_cam": [[2, 0, 0, 0], '))
    with pytest.raises(CalibrationError, match=r"bad.json: field T_flange_cam is not a 4x4 rigid transform"):
        RigCalibration.load(bad)
