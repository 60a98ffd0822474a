"""Simulated egocentric human demonstrations: the hand model, the raw files, and what the converter
recovers from them (known ground truth)."""

from dataclasses import replace

import numpy as np
import pytest
import torch
import trimesh
from lerobot_egoavflow.conversion.convert import convert_episode
from lerobot_egoavflow.conversion.hand_to_gripper import gripper_closed, gripper_frame_from_keypoints
from lerobot_egoavflow.conversion.raw_format import read_board, read_raw_episode

from lerobot_egoavflow.geometry import rotation_angle
from lerobot_egoavflow.geometry.se3 import invert_transform
from lerobot_egoavflow.robots.config import Z1_D435
from lerobot_egoavflow.robots.kinematics import RobotKinematics
from lerobot_egoavflow.sim.demos import episode_name, main
from lerobot_egoavflow.sim.human_demos import DemoConfig, HumanDemoGenerator, _min_jerk, hand_keypoints
from lerobot_egoavflow.sim.scene import T_MARKER_WORLD

torch.set_num_threads(1)
CONFIG = DemoConfig(image_width=320)


@pytest.mark.parametrize("aperture,tip_x,curl,scale", [(0.04, 0.05, 0.2, 1.0), (0.12, 0.085, 0.8, 0.9)])
def test_hand_model_gives_back_its_frame_and_aperture(aperture, tip_x, curl, scale):
    kp = hand_keypoints(aperture, tip_x, curl, scale)
    np.testing.assert_allclose(gripper_frame_from_keypoints(kp), np.eye(4), atol=1e-9)
    assert np.linalg.norm(kp[4] - kp[8]) == pytest.approx(aperture * scale)
    assert gripper_closed(kp, 0.07) == float(aperture * scale < 0.07)


def test_min_jerk_profile_stays_within_the_unit_interval():
    # Near s = 1 the polynomial rounds above 1 (0.99999479 gives 1 + 2.2e-16), which Slerp refuses:
    # this stopped the 117th doll demonstration of seed 0.
    s = np.linspace(0.999, 1.0, 200_001)
    raw = s**3 * (10 - 15 * s + 6 * s * s)
    assert (raw > 1.0).any()  # the rounding the clip is for
    profile = _min_jerk(s)
    assert profile.min() >= 0.0 and profile.max() == 1.0
    np.testing.assert_allclose(profile, np.minimum(raw, 1.0), rtol=0, atol=1e-15)
    assert np.all(np.diff(_min_jerk(np.linspace(-0.5, 1.5, 2001))) >= 0)


@pytest.fixture(scope="module")
def episode():
    gen = HumanDemoGenerator("doll", CONFIG)
    raw, truth = gen.generate(np.random.default_rng(3), "doll_0003")
    return gen, raw, truth


@pytest.mark.slow  # renders a whole demonstration (the episode fixture, ~4 s)
def test_episode_is_consistent_and_imperfect(episode):
    _, raw, truth = episode
    T = raw.num_frames
    assert 30 <= T <= 100  # 7.5-25 s at 4 Hz
    assert raw.rgb.shape == (T, 240, 320, 3) and raw.depth.shape == (T, 240, 320)
    assert raw.tracks.shape == (T, 6, 2) and raw.keypoints_3d.shape == (T, 21, 3)
    assert 0.0 < (raw.depth == 0).mean() < 0.9  # holes, but mostly measured
    assert truth.closed.any() and not truth.closed.all()  # the hand grasps and lets go
    assert truth.visible[0, :4].mean() >= 0.75  # the object's points are seen in the first frame
    assert not truth.visible.all()  # ... and lost at times
    assert (raw.visibility <= truth.visible).all() and (raw.visibility != truth.visible).any()  # dropouts
    # SLAM lives in its own world frame.
    assert np.linalg.norm(raw.T_world_cam[0, :3, 3] - truth.T_marker_cam[0, :3, 3]) > 0.05


@pytest.mark.slow  # renders a whole demonstration (the episode fixture, ~4 s)
def test_converter_recovers_the_ground_truth(episode):
    gen, raw, truth = episode
    conv = convert_episode(".", gen.config.board, raw=raw)
    assert conv.quality.board_detection_rate > 0.05
    cam_err = np.linalg.norm(conv.T_marker_cam[:, :3, 3] - truth.T_marker_cam[:, :3, 3], axis=1)
    rot_err = np.degrees(rotation_angle(conv.T_marker_cam[:, :3, :3], truth.T_marker_cam[:, :3, :3]))
    assert np.median(cam_err) < 0.02 and np.median(rot_err) < 1.5
    valid = raw.hand_valid
    grip_err = np.linalg.norm(
        conv.T_marker_gripper[valid, :3, 3] - truth.T_marker_gripper[valid, :3, 3], axis=1
    )
    assert np.median(grip_err) < 0.03
    assert (conv.state[:, 9] == truth.closed).mean() >= 0.9
    seen = conv.flow[..., 3] > 0.5
    flow_err = np.linalg.norm(conv.flow[..., :3] - truth.points, axis=-1)[seen]
    assert seen.mean() > 0.3 and np.median(flow_err) < 0.03


@pytest.mark.slow  # renders and writes an episode through the CLI (~3 s)
def test_cli_writes_the_raw_layout_and_resumes(tmp_path):
    argv = ["--task", "towel", "--episodes", "1", "--out", str(tmp_path), "--width", "160", "--quiet"]
    assert main([*argv, "--scene-mesh", str(tmp_path / "scene.ply")]) == 0
    mesh = trimesh.load(tmp_path / "scene.ply", force="mesh")
    assert len(mesh.faces) == 12 * (3 + 3 + 6)  # table, board, Z1 riser, shelf (3 boxes), drawer (6 boxes)
    folder = tmp_path / episode_name("towel", 0)
    ep = read_raw_episode(folder)
    assert (
        ep.camera.width == 160 and ep.fps == 4.0 and ep.task == "put the towel from the shelf into the drawer"
    )
    assert read_board(tmp_path).squares_x == 3
    stamp = (folder / "meta.json").stat().st_mtime_ns
    assert main(argv) == 0  # the existing episode is kept, not rewritten
    assert (folder / "meta.json").stat().st_mtime_ns == stamp
    assert not list(tmp_path.glob(".*.tmp"))
    assert main(["--task", "towel", "--episodes", "0", "--out", str(tmp_path)]) == 1


# Share of head-camera poses the task's Z1 reaches exactly (6-D, by IK). Measured 0.72-0.92 on
# spray, toilet paper and towel (IK's restarts vary with the process's torch RNG state), 0.45 on the
# doll, whose Z1 stands to the side for its oracle views at the price of reach.
MIN_REACHED = {"spray": 0.6, "doll": 0.3, "toilet_paper": 0.6, "towel": 0.6}


@pytest.mark.parametrize("task", sorted(MIN_REACHED))
def test_the_human_head_camera_poses_are_within_the_z1s_reach(task):
    """pi_v learns the human's head-camera poses: the Z1, placed for the task, can execute them
    (IK checked by forward kinematics); from across the table (the old placement) it reaches none."""
    gen = HumanDemoGenerator(task, CONFIG)
    poses = []
    for seed in range(3):
        rng = np.random.default_rng(seed)
        T_world_cam = gen._head(rng, gen._motion(rng))
        poses.append(T_MARKER_WORLD @ T_world_cam[:: max(1, len(T_world_cam) // 12)])
    T_base_cam = invert_transform(gen.task.T_marker_z1_base) @ np.concatenate(poses)
    kin = RobotKinematics(Z1_D435)
    ik = kin.inverse(T_base_cam)
    error_m = np.linalg.norm(kin.forward(ik.q)[:, :3, 3] - T_base_cam[:, :3, 3], axis=1)
    assert np.mean(ik.converged & (error_m < 0.005)) >= MIN_REACHED[task]
    assert np.median(error_m) < 0.01
    across = replace(
        Z1_D435, base_xyz_in_marker=(0.078, 0.62, 0.0), base_rpy_in_marker=(np.pi, 0.0, -np.pi / 2)
    )
    T_across_cam = invert_transform(across.T_marker_base) @ np.concatenate(poses)
    assert not kin.inverse(T_across_cam).converged.any()


@pytest.mark.slow  # renders a whole demonstration (~4 s)
def test_correct_tracks_on_a_textured_object_are_not_read_as_another_resolution():
    """doll demonstration 5 (seed 5): its correct tracks change by about 5 grey levels along the doll's
    texture, while read as 384x384 coordinates they fall on plain regions and change by 0.6. Counting the
    textured samples alone, the tracks read right change less, so they are kept; with no sample counted
    as textured (the all-samples comparison alone) the same tracks are refused as 384x384 ones."""
    from lerobot_egoavflow.conversion.quality import PlausibilityConfig, check_tracks
    from lerobot_egoavflow.conversion.raw_format import RawFormatError

    raw, _ = HumanDemoGenerator("doll", DemoConfig()).generate(np.random.default_rng(5), "doll_0005")
    args = ("doll_0005", "cotracker", raw.tracks, raw.visibility, raw.camera)
    check_tracks(*args, PlausibilityConfig(), raw.rgb)
    with pytest.raises(RawFormatError, match="computed at 384x384, not on this 320x240 video"):
        check_tracks(*args, PlausibilityConfig(track_min_gradient=float("inf")), raw.rgb)
