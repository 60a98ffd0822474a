"""Conversion building blocks against known answers: gripper frame, hand depth alignment, board pose,
robust SLAM-to-marker alignment, and the raw format (round trip and the tools' native variants)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch
from lerobot_egoavflow.conversion.hand_to_gripper import (
    HandToGripperConfig,
    align_hand_to_depth,
    gripper_closed,
    gripper_frame_from_keypoints,
    self_occluded,
)
from lerobot_egoavflow.conversion.marker_frame import (
    AlignmentConfig,
    BoardDetector,
    _refine_pose,
    align_world_to_marker,
)
from lerobot_egoavflow.conversion.raw_format import (
    BoardSpec,
    RawFormatError,
    read_board,
    read_raw_episode,
    write_board,
    write_raw_episode,
)

from lerobot_egoavflow.geometry.camera import D435_COLOR
from lerobot_egoavflow.geometry.se3 import (
    invert_transform,
    make_transform,
    matrix_to_quat_xyzw,
    rotation_angle,
    rotvec_to_matrix,
    transform_points,
)
from lerobot_egoavflow.sim.synthetic_recording import (
    SyntheticConfig,
    draw_board,
    hand_keypoints,
    look_at,
    make_synthetic_episode,
)


def _random_pose(rng, n=None):
    shape = () if n is None else (n,)
    return make_transform(rotvec_to_matrix(rng.normal(0, 1.5, (*shape, 3))), rng.normal(0, 0.5, (*shape, 3)))


# ---------------------------------------------------------------------------------------------- hand


def test_gripper_frame_recovers_the_hand_pose_and_points_x_to_the_fingertips():
    rng = np.random.default_rng(0)
    T = _random_pose(rng, 20)
    kp = transform_points(T, np.broadcast_to(hand_keypoints(0.08), (20, 21, 3)))
    G = gripper_frame_from_keypoints(kp)
    np.testing.assert_allclose(G, T, atol=1e-9)
    tips = 0.5 * (kp[:, 4] + kp[:, 8]) - G[:, :3, 3]
    assert np.all(np.sum(G[:, :3, 0] * tips, axis=1) > 0)
    np.testing.assert_allclose(np.linalg.det(G[:, :3, :3]), 1.0)


def test_gripper_closed_threshold():
    kp = np.stack([hand_keypoints(a) for a in (0.03, 0.059, 0.061, 0.1)])
    np.testing.assert_array_equal(gripper_closed(kp, 0.06), [1, 1, 0, 0])
    np.testing.assert_array_equal(gripper_closed(kp, 0.05), [1, 0, 0, 0])


def test_self_occlusion_flags_a_joint_behind_a_bone():
    # A flat hand facing the camera with its five fingers 3 cm apart: no joint hides another.
    kp = np.zeros((1, 21, 3))
    for f in range(5):
        for k in range(4):
            kp[0, 1 + 4 * f + k] = [0.03 * (f - 2), -0.03 - 0.025 * k, 0.5]
    kp[0, 0] = [0.0, 0.0, 0.5]
    uv, z = D435_COLOR.project(kp)
    assert not self_occluded(uv, z, D435_COLOR.fx, 0.009).any()
    kp[0, 20] = 0.5 * (kp[0, 6] + kp[0, 7]) + [0.0, 0.0, 0.03]  # pinky tip 3 cm behind the index finger
    uv, z = D435_COLOR.project(kp)
    occ = self_occluded(uv, z, D435_COLOR.fx, 0.009)[0]
    assert occ[20] and occ.sum() == 1


def test_hand_depth_alignment_recovers_the_scale():
    cam = D435_COLOR
    rng = np.random.default_rng(2)
    T_cam_gripper = make_transform(rotvec_to_matrix(np.array([0.3, -0.2, 0.1])), [0.02, 0.03, 0.55])
    true = transform_points(T_cam_gripper, hand_keypoints(0.09))
    depth = np.zeros((1, cam.height, cam.width))
    uv, z = cam.project(true)
    for (u, v), zi in zip(uv, z, strict=True):  # the skin 8 mm in front of each joint, 5 px discs
        cv2.circle(depth[0], (round(u), round(v)), 5, float(zi - 0.008), -1)
    depth += rng.normal(0, 0.0005, depth.shape) * (depth > 0)
    hamer = true[None] * 1.12  # HaMeR: right in the image, 12 % too far
    aligned, ok = align_hand_to_depth(hamer, np.array([True]), depth, cam, HandToGripperConfig())
    assert ok[0]
    assert np.abs(aligned[0] - true).max() < 0.003
    # Without a depth reading the frame is left alone and reported as not aligned.
    aligned, ok = align_hand_to_depth(
        hamer, np.array([True]), np.zeros_like(depth), cam, HandToGripperConfig()
    )
    assert not ok[0] and np.allclose(aligned, hamer)


# ---------------------------------------------------------------------------------------------- board


def _random_board_view(rng, cam, board):
    """A random head-camera pose looking at the board, and the board drawn from it with pixel noise."""
    target = np.array([0.078, 0.13, 0.0]) + rng.normal(0, 0.02, 3)
    eye = np.array([0.08, -0.25, -0.45]) + rng.normal(0, 0.05, 3)
    T_cam_marker = invert_transform(look_at(eye, target, rng.normal(0, 0.2)))
    img = draw_board(np.full((cam.height, cam.width, 3), 128, np.uint8), cam, T_cam_marker, board)
    return T_cam_marker, np.clip(img + rng.normal(0, 2, img.shape), 0, 255).astype(np.uint8)


def test_board_detection_recovers_the_drawn_pose():
    cam = D435_COLOR
    board = BoardSpec()
    rng = np.random.default_rng(3)
    for _ in range(4):
        T_cam_marker, img = _random_board_view(rng, cam, board)
        det = BoardDetector(board, cam).detect(img)
        assert det is not None and det.n_corners == 8
        assert np.linalg.norm(det.T_cam_marker[:3, 3] - T_cam_marker[:3, 3]) < 0.004
        assert np.rad2deg(rotation_angle(det.T_cam_marker[:3, :3], T_cam_marker[:3, :3])) < 1.0
    assert BoardDetector(board, cam).detect(np.full((cam.height, cam.width, 3), 128, np.uint8)) is None
    # Seen from behind (the board's +z side) nothing is drawn.
    behind = invert_transform(look_at(np.array([0.08, 0.13, 0.5]), np.array([0.08, 0.13, 0.0])))
    blank = np.full((cam.height, cam.width, 3), 128, np.uint8)
    np.testing.assert_array_equal(draw_board(blank, cam, behind, board), blank)


def test_board_search_near_a_previous_pose_gives_the_whole_frame_pose():
    cam = D435_COLOR
    board = BoardSpec()
    rng = np.random.default_rng(4)
    detector = BoardDetector(board, cam)
    for _ in range(4):
        T_cam_marker, img = _random_board_view(rng, cam, board)
        whole = detector.detect(img)
        moved = T_cam_marker.copy()
        moved[:3, 3] += [0.01, -0.005, 0.01]  # the board 1 cm off: searched around, found well inside
        near = detector.detect(img, near=moved)
        far = T_cam_marker.copy()
        far[:3, 3] += [0.25, 0.0, 0.0]  # nowhere near: the region search fails, the whole frame does not
        fallback = detector.detect(img, near=far)
        assert whole is not None and near is not None and fallback is not None
        assert detector._search_region(moved, img.shape) is not None
        np.testing.assert_allclose(near.T_cam_marker, whole.T_cam_marker, atol=1e-6)
        np.testing.assert_array_equal(fallback.T_cam_marker, whole.T_cam_marker)
        assert near.n_corners == whole.n_corners == 8


def test_pose_refinement_matches_opencv_levenberg_marquardt():
    cam = D435_COLOR
    board = BoardSpec()
    cv_board = board.to_cv2()
    rng = np.random.default_rng(5)
    obj = np.asarray(cv_board.getChessboardCorners(), dtype=np.float64)
    for _ in range(5):
        eye = np.array([0.08, -0.25, -0.45]) + rng.normal(0, 0.05, 3)
        T = invert_transform(look_at(eye, np.array([0.078, 0.13, 0.0]), rng.normal(0, 0.3)))
        img = cv2.projectPoints(obj, cv2.Rodrigues(T[:3, :3])[0], T[:3, 3], cam.K, None)[0].reshape(-1, 2)
        img += rng.normal(0, 0.3, img.shape)  # corner noise, so the optimum is not the true pose
        _, rvecs, tvecs, _ = cv2.solvePnPGeneric(obj, img, cam.K, None, flags=cv2.SOLVEPNP_IPPE)
        rvec, tvec = cv2.solvePnPRefineLM(obj, img, cam.K, None, rvecs[0].copy(), tvecs[0].copy())
        R, t, err = _refine_pose(obj, img, cam.K, cv2.Rodrigues(rvecs[0])[0], tvecs[0].reshape(3))
        np.testing.assert_allclose(R, cv2.Rodrigues(rvec)[0], atol=1e-7)
        np.testing.assert_allclose(t, tvec.reshape(3), atol=1e-8)
        proj = cv2.projectPoints(obj, rvec, tvec, cam.K, None)[0].reshape(-1, 2)
        assert err == pytest.approx(np.sqrt(np.mean(np.sum((proj - img) ** 2, axis=1))), rel=1e-6)


# ---------------------------------------------------------------------------------------------- alignment


def _alignment_case(rng, scale, n=60):
    T_marker_cam = np.stack(
        [
            look_at(np.array([0.2, -0.3, -0.45]) + rng.normal(0, 0.06, 3), np.array([0.2, 0.1, 0.0]))
            for _ in range(n)
        ]
    )
    T_world_marker = _random_pose(rng)
    T_world_cam = T_world_marker @ T_marker_cam
    T_world_cam[:, :3, 3] *= scale
    noise = make_transform(
        rotvec_to_matrix(rng.normal(0, np.deg2rad(0.3), (n, 3))), rng.normal(0, 0.002, (n, 3))
    )
    T_cam_marker = invert_transform(T_marker_cam @ noise)  # detections with 2 mm / 0.3 deg noise
    return T_marker_cam, T_world_cam, T_cam_marker


@pytest.mark.parametrize("scale", [1.0, 0.37, 4.2])
def test_alignment_recovers_pose_and_scale_despite_outliers(scale):
    rng = np.random.default_rng(4)
    T_marker_cam, T_world_cam, T_cam_marker = _alignment_case(rng, scale)
    bad = np.array([3, 17, 18, 40, 55])
    # Outliers: a planar-pose flip (rotated 40 deg about the board's x axis) and wild translations.
    flip = make_transform(rotvec_to_matrix(np.array([np.deg2rad(40), 0, 0])), [0, 0, 0])
    T_cam_marker[bad[:3]] = T_cam_marker[bad[:3]] @ flip
    T_cam_marker[bad[3:], :3, 3] += [0.1, -0.05, 0.2]
    a = align_world_to_marker(T_world_cam, T_cam_marker, AlignmentConfig(scale="auto"))
    assert not a.inliers[bad].any() and a.inliers.sum() >= 50
    assert a.scale_estimated and a.scale == pytest.approx(1.0 / scale, rel=0.03)
    est = a.apply(T_world_cam)
    assert np.linalg.norm(est[:, :3, 3] - T_marker_cam[:, :3, 3], axis=1).max() < 0.003
    assert np.rad2deg(rotation_angle(est[:, :3, :3], T_marker_cam[:, :3, :3])).max() < 0.2
    assert a.position_rms_m < 0.004


def test_alignment_metric_mode_and_static_camera():
    rng = np.random.default_rng(5)
    _, T_world_cam, T_cam_marker = _alignment_case(rng, 1.0)
    a = align_world_to_marker(T_world_cam, T_cam_marker, AlignmentConfig(scale="metric"))
    assert a.scale == 1.0 and not a.scale_estimated
    # A camera that never moves: the scale is unobservable, "auto" takes the trajectory as metric.
    still = np.repeat(T_world_cam[:1], 10, axis=0)
    a = align_world_to_marker(still, np.repeat(T_cam_marker[:1], 10, axis=0), AlignmentConfig(scale="auto"))
    assert not a.scale_estimated
    np.testing.assert_allclose(a.apply(still[:1])[0], invert_transform(T_cam_marker[0]), atol=1e-9)


# ---------------------------------------------------------------------------------------------- raw format


@pytest.fixture(scope="module")
def small_episode():
    return make_synthetic_episode(6, seed=7, config=SyntheticConfig(width=320), name="ep")


@pytest.mark.parametrize("rgb_format", ["png", "mp4"])
def test_raw_round_trip(tmp_path, small_episode, rgb_format):
    ep, _ = small_episode
    write_raw_episode(tmp_path / "ep", ep, rgb_format=rgb_format)
    back = read_raw_episode(tmp_path / "ep", threads=2)
    assert back.task == ep.task and back.camera == ep.camera and back.name == "ep"
    np.testing.assert_array_equal(back.depth, ep.depth)
    np.testing.assert_allclose(back.keypoints_3d, ep.keypoints_3d.astype(np.float32), atol=1e-6)
    np.testing.assert_array_equal(back.hand_valid, ep.hand_valid)
    np.testing.assert_allclose(back.tracks, ep.tracks.astype(np.float32))
    np.testing.assert_array_equal(back.visibility, ep.visibility)
    np.testing.assert_allclose(back.T_world_cam, ep.T_world_cam, atol=1e-7)
    if rgb_format == "png":
        np.testing.assert_array_equal(back.rgb, ep.rgb)
    else:
        assert np.abs(back.rgb.astype(int) - ep.rgb).mean() < 3.0


def test_board_file_round_trip_and_errors(tmp_path):
    board = BoardSpec(
        squares_x=5, squares_y=7, square_length=0.03, marker_length=0.022, dictionary="DICT_5X5_100"
    )
    write_board(tmp_path, board)
    assert read_board(tmp_path) == board
    (tmp_path / "board.json").write_text(json.dumps({**board.to_dict(), "dictionary": "DICT_NOPE"}))
    with pytest.raises(RawFormatError, match=r"board\.json: dictionary"):
        read_board(tmp_path)


def test_native_tool_outputs(tmp_path, small_episode):
    """HaMeR per-hand outputs (left hands mirrored), CoTracker's batched .pt, TUM text with timestamps."""
    ep, _ = small_episode
    d = tmp_path / "ep"
    write_raw_episode(d, ep)
    T = ep.num_frames
    is_right = np.array([True, False] * (T // 2))
    cam_t = ep.keypoints_3d[:, 0].copy()
    rel = ep.keypoints_3d - cam_t[:, None]
    rel[~is_right, :, 0] *= -1  # what HaMeR's right-hand model outputs for a (flipped) left hand
    (d / "hamer.npz").unlink()
    np.savez(
        d / "hamer.npz", pred_keypoints_3d=rel, pred_cam_t_full=cam_t, is_right=is_right, valid=ep.hand_valid
    )
    (d / "cotracker.npz").unlink()
    torch.save(
        {
            "pred_tracks": torch.from_numpy(ep.tracks[None]).float(),
            "pred_visibility": torch.from_numpy(np.where(ep.visibility, 0.95, 0.5)[None]).float(),
        },
        d / "cotracker.pt",
    )
    (d / "slam.txt").unlink()
    q = matrix_to_quat_xyzw(ep.T_world_cam[:, :3, :3])
    tum = np.column_stack([np.arange(T) / 30.0 + 1000.0, ep.T_world_cam[:, :3, 3], q])
    np.savetxt(d / "slam.txt", tum, header="timestamp tx ty tz qx qy qz qw")
    back = read_raw_episode(d)
    valid = ep.hand_valid
    np.testing.assert_allclose(back.keypoints_3d[valid], ep.keypoints_3d[valid], atol=1e-9)
    np.testing.assert_array_equal(back.is_right, is_right)
    np.testing.assert_allclose(back.tracks, ep.tracks, atol=1e-4)
    np.testing.assert_array_equal(back.visibility, ep.visibility)  # 0.95 > 0.9 > 0.5
    np.testing.assert_allclose(back.T_world_cam, ep.T_world_cam, atol=1e-6)


@pytest.mark.parametrize("threads", [1, 2])
def test_frames_decode_in_place_including_one_that_starts_with_the_not_decoded_marker(tmp_path, threads):
    """Frames decoded into the episode array equal OpenCV's own decoding, also for a frame whose first
    pixel is the reader's "not decoded" marker (it is checked by decoding that frame again)."""
    from lerobot_egoavflow.conversion.raw_format import _NOT_DECODED, _Reader

    rng = np.random.default_rng(4)
    folder = tmp_path / "rgb"
    folder.mkdir()
    frames = rng.integers(0, 256, size=(5, 12, 16, 3), dtype=np.uint8)
    frames[2, 0, 0] = _NOT_DECODED
    for i, f in enumerate(frames):
        cv2.imwrite(str(folder / f"{i:06d}.png"), cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    reader = _Reader(tmp_path, threads=threads)
    files = reader.frame_files(folder)
    got = reader.load_frames("rgb", files, cv2.IMREAD_COLOR_RGB, (12, 16, 3), np.uint8, lambda img, f: None)
    np.testing.assert_array_equal(got, frames)


def _camera_path_k44(spread_m: float, n: int) -> np.ndarray:
    """Camera poses (marker frame) along a smooth head path whose positions spread by ``spread_m``."""
    t = np.linspace(0.0, 2 * np.pi, n)
    path = np.stack([np.cos(t), np.sin(2 * t), 0.3 * np.sin(t)], axis=1)
    path *= spread_m / np.median(np.linalg.norm(path - np.median(path, axis=0), axis=1))
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, 3] = path + np.array([0.0, -0.3, 0.5])
    return T


@pytest.mark.parametrize(
    ("motion_m", "noise_m", "slam_scale", "refused"),
    [
        (0.012, 0.018, 1.0, False),  # a still head, jittering board poses: the SLAM is right
        (0.060, 0.015, 1.0, False),
        (0.060, 0.002, 1.3, False),  # within the allowed x1.5
        (0.060, 0.015, 0.25, True),  # a trajectory in other units taken as metric
        (0.060, 0.015, 2.5, True),
        (0.012, 0.018, 3.0, True),
    ],
)
def test_camera_motion_check_counts_the_board_poses_noise(motion_m, noise_m, slam_scale, refused):
    """Known answers: the SLAM trajectory is the true path scaled (taken as metric), the board's poses
    the true path plus Gaussian noise; the check refuses exactly the scales outside x1.5, whatever the
    board's noise."""
    from lerobot_egoavflow.conversion.quality import PlausibilityConfig, check_camera_motion

    rng = np.random.default_rng(3)
    T_true = _camera_path_k44(motion_m, 40)
    T_board = T_true.copy()
    T_board[:, :3, 3] += rng.normal(0.0, noise_m / 1.54, size=(40, 3))  # median 3-D norm = noise_m
    T_slam = T_true.copy()
    centre = np.median(T_true[:, :3, 3], axis=0)
    T_slam[:, :3, 3] = centre + slam_scale * (T_true[:, :3, 3] - centre)
    config = PlausibilityConfig()
    if refused:
        with pytest.raises(RawFormatError, match=r"slam.*scale.*follow the SLAM's at x"):
            check_camera_motion("ep", T_board, T_slam, 1.0, False, config)
    else:
        check_camera_motion("ep", T_board, T_slam, 1.0, False, config)
