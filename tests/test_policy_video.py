"""Training on a dataset with the egocentric video decodes no frame of it (LeRobot alone: 27 per sample)."""

from __future__ import annotations

import lerobot.datasets.dataset_reader as dataset_reader
import pytest
import torch
from lerobot.configs.default import DatasetConfig
from lerobot.configs.train import TrainPipelineConfig
from lerobot.datasets import factory
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
from lerobot_egoavflow.policies.egoavflow import EgoAVFlowConfig
from policy_dataset import make_policy_dataset

from lerobot_egoavflow.features import FLOW, IMAGE, STATE

REPO_ID = "egoavflow/policy-test"


@pytest.fixture(scope="module")
def video_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("video") / "dataset"
    make_policy_dataset(root, n_episodes=2, n_frames=30, video=True)
    return root


def train_config(root, policy) -> TrainPipelineConfig:
    return TrainPipelineConfig(dataset=DatasetConfig(repo_id=REPO_ID, root=str(root)), policy=policy)


def test_lerobot_alone_would_decode_the_video_for_every_delta(video_root):
    cfg = EgoAVFlowConfig(preset="small", device="cpu")
    meta = LeRobotDataset(REPO_ID, root=video_root).meta
    delta = factory.resolve_delta_timestamps(cfg, meta)
    assert len(delta[IMAGE]) == 27
    item = LeRobotDataset(REPO_ID, root=video_root, delta_timestamps=delta)[5]
    assert item[IMAGE].shape[0] == 27


@pytest.mark.slow
def test_egoavflow_training_dataset_decodes_no_video(video_root, monkeypatch):
    cfg = train_config(video_root, EgoAVFlowConfig(preset="small", device="cpu"))
    dataset = factory.make_dataset(cfg)
    assert dataset.meta.video_keys == [] and IMAGE not in dataset.delta_timestamps

    delta = factory.resolve_delta_timestamps(cfg.policy, dataset.meta)
    reference = [LeRobotDataset(REPO_ID, root=video_root, delta_timestamps=delta)[i] for i in (0, 17, 59)]

    def refuse(*args, **kwargs):
        raise AssertionError("a video frame was decoded")

    monkeypatch.setattr(dataset_reader, "decode_video_frames", refuse)
    for i, expected in zip((0, 17, 59), reference, strict=True):
        item = dataset[i]
        assert IMAGE not in item
        assert item[FLOW].shape == (27, 6, 4)
        assert torch.equal(item[FLOW], expected[FLOW]) and torch.equal(item[STATE], expected[STATE])
    # The stripped metadata travels to DataLoader workers (lerobot-train starts them with "spawn").
    loader = torch.utils.data.DataLoader(
        dataset, batch_size=4, num_workers=1, multiprocessing_context="spawn"
    )
    batch = next(iter(loader))
    assert IMAGE not in batch and batch[FLOW].shape == (4, 27, 6, 4)


def test_other_policies_keep_their_video(video_root):
    dataset = factory.make_dataset(train_config(video_root, DiffusionConfig(device="cpu")))
    assert dataset.meta.video_keys == [IMAGE]
    assert dataset[3][IMAGE].shape[0] == 2
