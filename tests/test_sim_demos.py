"""Simulated egocentric human demonstrations: the hand model, the raw files, and what the converter
recovers from them (known ground truth)."""

import numpy as np
import pytest
import torch
import trimesh
from lerobot_egoavflow.conversion.convert import convert_episode
from lerobot_egoavflow.conversion.hand_to_gripper import gripper_closed, gripper_frame_from_keypoints
from lerobot_egoavflow.conversion.raw_format import read_board, read_raw_episode

from lerobot_egoavflow.geometry import rotation_angle
from lerobot_egoavflow.sim.demos import episode_name, main
from lerobot_egoavflow.sim.human_demos import DemoConfig, HumanDemoGenerator, hand_keypoints

torch.set_num_threads(1)
CONFIG = DemoConfig(image_width=320)


@pytest.mark.parametrize("aperture,tip_x,curl,scale", [(0.04, 0.05, 0.2, 1.0), (0.12, 0.085, 0.8, 0.9)])
def test_hand_model_gives_back_its_frame_and_aperture(aperture, tip_x, curl, scale):
    kp = hand_keypoints(aperture, tip_x, curl, scale)
    np.testing.assert_allclose(gripper_frame_from_keypoints(kp), np.eye(4), atol=1e-9)
    assert np.linalg.norm(kp[4] - kp[8]) == pytest.approx(aperture * scale)
    assert gripper_closed(kp, 0.07) == float(aperture * scale < 0.07)


@pytest.fixture(scope="module")
def episode():
    gen = HumanDemoGenerator("doll", CONFIG)
    raw, truth = gen.generate(np.random.default_rng(3), "doll_0003")
    return gen, raw, truth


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


def test_cli_writes_the_raw_layout_and_resumes(tmp_path):
    argv = ["--task", "towel", "--episodes", "1", "--out", str(tmp_path), "--width", "160", "--quiet"]
    assert main([*argv, "--scene-mesh", str(tmp_path / "scene.ply")]) == 0
    mesh = trimesh.load(tmp_path / "scene.ply", force="mesh")
    assert len(mesh.faces) == 12 * (2 + 3 + 6)  # table, board, shelf (3 boxes), drawer (6 boxes)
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
