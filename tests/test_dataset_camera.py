"""The camera travels with the data: a dataset recorded with a camera other than the D435's 640 x 480
colour stream states it in its metadata, LeRobot's metadata reader brings it back, and the policy made
from that dataset by ``make_policy`` scores viewpoints with it and keeps it in its checkpoint."""

from __future__ import annotations

import json

import pytest
import torch
from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
from lerobot_egoavflow.conversion.dataset_camera import (
    CAMERAS_FILE,
    EpisodeCamera,
    dataset_camera,
    read_cameras,
    write_cameras,
)
from lerobot_egoavflow.conversion.dataset_writer import convert_raw_dir

from lerobot_egoavflow.geometry.camera import D435_COLOR, PinholeCamera
from lerobot_egoavflow.sim.synthetic_recording import SyntheticConfig, write_synthetic_raw

REPO_ID = "test/egoavflow_camera"


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    torch.set_num_threads(1)
    raw = tmp_path_factory.mktemp("raw")
    cfg = SyntheticConfig(width=320, timeline=(0.1, 0.5))
    write_synthetic_raw(raw, 2, 16, seed=3, config=cfg)
    root = tmp_path_factory.mktemp("out") / "dataset"
    report = convert_raw_dir(raw, REPO_ID, root, video=False, progress=False, log=lambda m: None)
    assert report.ok
    return root, cfg.camera


def test_each_episode_camera_is_in_the_metadata_and_read_back_by_lerobot(dataset):
    root, camera = dataset
    assert camera != D435_COLOR
    cams = read_cameras(root)
    assert [c.episode_index for c in cams] == [0, 1]
    assert all(c.camera == camera and c.depth_scale == 0.001 for c in cams)
    meta = LeRobotDatasetMetadata(REPO_ID, root=root)
    assert dataset_camera(meta) == camera


def test_the_cameras_survive_push_to_hub_and_the_metadata_download(dataset, monkeypatch, tmp_path):
    """LeRobot's own push_to_hub (its Hub calls recorded instead of sent) uploads the file, and the
    ``meta/`` download LeRobotDatasetMetadata does from the Hub fetches it."""
    import shutil

    from huggingface_hub import HfApi
    from huggingface_hub.repocard import RepoCard
    from huggingface_hub.utils import filter_repo_objects
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root, camera = dataset
    uploads = []
    monkeypatch.setattr(HfApi, "create_repo", lambda self, **kw: None)
    monkeypatch.setattr(HfApi, "upload_folder", lambda self, **kw: uploads.append(kw))
    monkeypatch.setattr(HfApi, "delete_tag", lambda self, *a, **kw: None)
    monkeypatch.setattr(HfApi, "create_tag", lambda self, *a, **kw: None)
    monkeypatch.setattr(RepoCard, "push_to_hub", lambda self, *a, **kw: None)
    LeRobotDataset(REPO_ID, root=root).push_to_hub()
    (kw,) = uploads
    files = [str(p.relative_to(root)) for p in root.rglob("*") if p.is_file()]
    uploaded = list(
        filter_repo_objects(files, allow_patterns=kw["allow_patterns"], ignore_patterns=kw["ignore_patterns"])
    )
    assert CAMERAS_FILE in uploaded
    fetched = list(filter_repo_objects(uploaded, allow_patterns="meta/"))  # what LeRobotDatasetMetadata pulls
    assert CAMERAS_FILE in fetched
    hub = tmp_path / "from_hub"
    for f in fetched:
        (hub / f).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(root / f, hub / f)
    assert dataset_camera(LeRobotDatasetMetadata(REPO_ID, root=hub)) == camera


def test_policy_made_from_the_dataset_uses_its_camera_and_keeps_it(dataset, tmp_path):
    from lerobot.policies.factory import make_policy
    from lerobot_egoavflow.policies.egoavflow.configuration_egoavflow import EgoAVFlowConfig

    root, camera = dataset
    meta = LeRobotDatasetMetadata(REPO_ID, root=root)
    cfg = EgoAVFlowConfig(preset="small", horizon=4, n_action_steps=2, device="cpu", use_robot_mesh=False)
    assert cfg.reward_camera() == D435_COLOR  # without a dataset: the default
    policy = make_policy(cfg, ds_meta=meta)
    assert policy.config.reward_camera() == camera and policy.camera == camera
    assert policy.config.camera_source == f"dataset: {REPO_ID}"
    # The visibility reward the view policy's SVDD sampler scores with is built with that camera.
    import numpy as np

    gripper = np.zeros((1, cfg.horizon, 10))
    gripper[..., 3], gripper[..., 7] = 1.0, 1.0  # identity rotation in the 6D encoding
    points = np.full((1, cfg.horizon, 2, 3), 0.5) * np.array([0.0, 0.0, 1.0])
    policy.planner.reward(points, gripper)
    assert policy.planner.camera == camera and policy.planner._rewards[0].camera == camera
    policy.save_pretrained(tmp_path / "ckpt")
    saved = json.loads((tmp_path / "ckpt" / "config.json").read_text())
    assert (saved["camera_fx"], saved["camera_width"]) == (camera.fx, camera.width)
    loaded = type(policy).from_pretrained(tmp_path / "ckpt")
    assert loaded.camera == camera


def test_episodes_with_different_cameras_are_refused_with_one_error(tmp_path):
    other = PinholeCamera(400.0, 400.0, 319.5, 239.5, 640, 480)
    write_cameras(
        tmp_path,
        [
            EpisodeCamera(0, "a", D435_COLOR, 0.001),
            EpisodeCamera(1, "b", other, 0.001),
            EpisodeCamera(2, "c", D435_COLOR, 0.001),
        ],
    )
    with pytest.raises(
        ValueError, match=r"egoavflow_cameras\.json: camera: .*2 different cameras.*episodes 0, 2.*episodes 1"
    ):
        dataset_camera(tmp_path)
    assert dataset_camera(tmp_path / "none") is None  # a dataset without the file states no camera
