"""Acceptance on synthetic ground truth, and the written LeRobotDataset (shapes, values, viz, hub call).

Synthetic 640x480 episodes with the board drawn into the frames, noisy depth, HaMeR depth errors and a
non-metric SLAM trajectory in its own world frame (see ``lerobot_egoavflow.sim.synthetic_recording``).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from lerobot_egoavflow.conversion.dataset_writer import convert_raw_dir
from lerobot_egoavflow.conversion.quality import REPORT_FILE
from lerobot_egoavflow.conversion.raw_format import read_raw_episode

from lerobot_egoavflow import features as feat
from lerobot_egoavflow.geometry.pose_vector import camera_pose9_to_transform
from lerobot_egoavflow.geometry.se3 import rotation_angle
from lerobot_egoavflow.sim.synthetic_recording import SyntheticConfig, write_synthetic_raw

N_EPISODES, N_FRAMES = 3, 45
REPO_ID = "test/egoavflow_synthetic"
pytestmark = pytest.mark.slow  # every test here reads one conversion with video (its fixture: ~25 s)


@pytest.fixture(scope="module")
def raw(tmp_path_factory):
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("raw")
    truths = write_synthetic_raw(root, N_EPISODES, N_FRAMES, seed=11, config=SyntheticConfig(slam_scale=0.45))
    return root, truths


@pytest.fixture(scope="module")
def dataset_root(raw, tmp_path_factory):
    root = tmp_path_factory.mktemp("out") / "dataset"
    report = convert_raw_dir(raw[0], REPO_ID, root, progress=False, log=lambda m: None)
    assert report.ok and report.written and len(report.episodes) == N_EPISODES
    return root


@pytest.fixture(scope="module")
def columns(dataset_root):
    """The dataset's non-video columns per episode, as the converter wrote them (float32)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    hf = LeRobotDataset(REPO_ID, root=dataset_root).hf_dataset.with_format("numpy")
    keys = [feat.STATE, feat.FLOW, feat.CAMERA_POSE, feat.ACTION, "episode_index", "frame_index"]
    data = {k: np.asarray(hf[k]) for k in keys}
    return [{k: v[data["episode_index"] == e] for k, v in data.items()} for e in range(N_EPISODES)]


def test_marker_frame_camera_poses_within_5mm_and_half_a_degree(raw, columns):
    _, truths = raw
    for ep, gt in zip(columns, truths, strict=True):
        np.testing.assert_array_equal(ep["frame_index"], np.arange(N_FRAMES))
        T_marker_cam = camera_pose9_to_transform(ep[feat.CAMERA_POSE])
        pos_err = np.linalg.norm(T_marker_cam[:, :3, 3] - gt.T_marker_cam[:, :3, 3], axis=1)
        rot_err = np.rad2deg(rotation_angle(T_marker_cam[:, :3, :3], gt.T_marker_cam[:, :3, :3]))
        assert pos_err.max() < 0.005, (gt.name, pos_err.max())
        assert rot_err.max() < 0.5, (gt.name, rot_err.max())


def test_slam_scale_is_recovered(dataset_root):
    report = json.loads((dataset_root / REPORT_FILE).read_text())
    for e in report["episodes"]:
        assert e["slam_scale_estimated"] and e["slam_scale"] == pytest.approx(1 / 0.45, rel=0.01)


def test_visible_flow_points_within_5mm(raw, columns):
    _, truths = raw
    n_visible = 0
    for ep, gt in zip(columns, truths, strict=True):
        flow = ep[feat.FLOW]
        observed = flow[..., 3] > 0.5
        # Every truly visible point has depth here, so the indicator equals the true visibility.
        np.testing.assert_array_equal(observed, gt.visible)
        err = np.linalg.norm(flow[..., :3] - gt.points, axis=-1)
        assert err[observed].max() < 0.005, (gt.name, err[observed].max())
        n_visible += observed.sum()
        # Hidden points hold their last observed marker-frame position.
        for t, n in zip(*np.nonzero(~observed), strict=True):
            seen = np.flatnonzero(observed[: t + 1, n])
            if len(seen):
                np.testing.assert_array_equal(flow[t, n, :3], flow[seen[-1], n, :3])
    assert n_visible > 0.7 * N_EPISODES * N_FRAMES * 6  # the test saw most points most of the time


def test_gripper_state_correct_on_98_percent_of_frames(raw, columns):
    _, truths = raw
    closed = np.concatenate([ep[feat.STATE][:, 9] for ep in columns])
    truth = np.concatenate([gt.closed for gt in truths])
    assert 0.3 < truth.mean() < 0.7  # both states occur
    assert (closed == truth).mean() >= 0.98
    pos_err = np.concatenate(
        [
            np.linalg.norm(ep[feat.STATE][:, :3] - gt.T_marker_gripper[:, :3, 3], axis=1)
            for ep, gt in zip(columns, truths, strict=True)
        ]
    )
    assert np.median(pos_err) < 0.006 and np.percentile(pos_err, 95) < 0.02


def test_actions_are_the_next_state_and_camera_pose_held_at_the_end(columns):
    ep = columns[0]
    np.testing.assert_array_equal(ep[feat.ACTION][:-1, feat.ACTION_GRIPPER], ep[feat.STATE][1:])
    np.testing.assert_array_equal(ep[feat.ACTION][:-1, feat.ACTION_CAMERA], ep[feat.CAMERA_POSE][1:])
    last = np.concatenate([ep[feat.STATE][-1], ep[feat.CAMERA_POSE][-1]])
    np.testing.assert_array_equal(ep[feat.ACTION][-1], last)


def test_dataset_loads_with_the_documented_shapes(dataset_root, raw, columns):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset(REPO_ID, root=dataset_root)
    assert ds.num_episodes == N_EPISODES and len(ds) == N_EPISODES * N_FRAMES
    expected = feat.dataset_features(6, (480, 640), video=True, depth=False)
    for key, spec in expected.items():
        assert tuple(ds.features[key]["shape"]) == tuple(spec["shape"])
    frame = ds[N_FRAMES + 7]  # episode 1, frame 7
    assert frame[feat.STATE].shape == (10,) and frame[feat.FLOW].shape == (6, 4)
    assert frame[feat.CAMERA_POSE].shape == (9,) and frame[feat.ACTION].shape == (19,)
    assert frame[feat.IMAGE].shape == (3, 480, 640)
    assert frame["task"] == SyntheticConfig().task and int(frame["episode_index"]) == 1
    np.testing.assert_array_equal(frame[feat.FLOW].numpy(), columns[1][feat.FLOW][7])
    rgb = read_raw_episode(raw[0] / raw[1][1].name).rgb[7]
    decoded = (frame[feat.IMAGE].permute(1, 2, 0).numpy() * 255).round()
    assert np.abs(decoded - rgb).mean() < 8.0  # lossy AV1, same picture
    # LeRobot's statistics of a (N, 4) feature are per channel (reduced over frames and points).
    flow = np.concatenate([ep[feat.FLOW] for ep in columns]).reshape(-1, 4)
    np.testing.assert_allclose(ds.meta.stats[feat.FLOW]["mean"], flow.mean(axis=0), rtol=1e-4, atol=1e-6)
    report = json.loads((dataset_root / REPORT_FILE).read_text())
    assert [e["episode"] for e in report["episodes"]] == [t.name for t in raw[1]]
    assert all(e["board_detection_rate"] > 0.8 and not e["warnings"] for e in report["episodes"])


def test_lerobot_dataset_viz_runs_on_the_output(dataset_root, tmp_path):
    exe = Path(sys.executable).parent / "lerobot-dataset-viz"
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1"}
    cmd = [str(exe), "--repo-id", REPO_ID, "--root", str(dataset_root), "--episode-index", "0"]
    cmd += ["--mode", "local", "--save", "1", "--output-dir", str(tmp_path), "--num-workers", "0"]
    result = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    rrd = list(tmp_path.glob("*.rrd"))
    assert len(rrd) == 1 and rrd[0].stat().st_size > 10_000


def test_push_to_hub_uses_lerobot(dataset_root, raw, monkeypatch, tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    calls = []
    monkeypatch.setattr(LeRobotDataset, "push_to_hub", lambda self, **kw: calls.append((self.root, kw)))
    root = tmp_path / "copy"
    shutil.copytree(dataset_root, root)
    report = convert_raw_dir(
        raw[0], REPO_ID, root, resume=True, push_to_hub=True, progress=False, log=lambda m: None
    )
    assert report.converted_now == []  # nothing new to convert
    assert len(calls) == 1 and Path(calls[0][0]) == root
